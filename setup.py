"""Builds the C++ extension epc_ops._C (see README, "Set-up", and docs/operators.md).

Environment variables:
  EPC_PORTABLE=1   no -march=native (for a binary that must run on other CPUs); such a build
                   is not copied into the source tree's epc_ops/ (build it with --inplace to
                   put it there), so that it can sit beside the native one, e.g. for
                   `python -m epc_ops.bench --portable DIR`
  EPC_SANITIZE=1   AddressSanitizer + UndefinedBehaviorSanitizer build (-O1 -g), for
                   .ci/sanitize; it needs the ASan runtime preloaded (docs/operators.md, "Determinism, memory, sanitizers")
  EIGEN_INCLUDE_DIR  where Eigen lives, if not /usr/include/eigen3
"""
import glob
import os
import shutil
import sys

from setuptools import setup

try:
    from torch.utils.cpp_extension import BuildExtension, CppExtension
except ImportError:
    sys.exit(
        "epc: torch must be installed before building the extension:\n"
        "    pip install torch==2.13.0\n"
        "then build with: pip install --no-build-isolation ."
    )

HERE = os.path.dirname(os.path.abspath(__file__))


def find_eigen():
    candidates = [os.environ.get("EIGEN_INCLUDE_DIR"), "/usr/include/eigen3", "/usr/local/include/eigen3"]
    for path in candidates:
        if path and os.path.isfile(os.path.join(path, "Eigen", "Dense")):
            return path
    sys.exit(
        "epc: Eigen was not found (looked for Eigen/Dense in "
        + ", ".join(p for p in candidates if p)
        + ").\nInstall it with:  apt-get update && apt-get install -y libeigen3-dev\n"
        "or point EIGEN_INCLUDE_DIR at an Eigen 3 include directory."
    )


# Every check aborts at the first report (no recovery), so a report is a failed run.
# float-cast-overflow is not part of "undefined" in GCC; the kernels convert sample
# coordinates to int and must keep them in range. -fno-wrapv undoes Python's -fwrapv, which
# would define signed overflow and so switch its check off; -UNDEBUG and
# _GLIBCXX_ASSERTIONS turn on Eigen's and libstdc++'s bounds assertions. (GCC 12 warns
# -Wmaybe-uninitialized inside its own AVX-512 headers at -O1: a false positive.)
SANITIZE_FLAGS = ["-fsanitize=address,undefined,float-cast-overflow", "-fno-sanitize-recover=all",
                  "-fno-omit-frame-pointer", "-g"]
SANITIZE_COMPILE_ONLY = ["-O1", "-fno-wrapv", "-UNDEBUG", "-D_GLIBCXX_ASSERTIONS", "-Wno-maybe-uninitialized"]


def compile_flags():
    """(compile flags, link flags)."""
    # -fopenmp: at::parallel_for is inline OpenMP code; without it every kernel runs on one thread.
    # -fno-trapping-math: no kernel reads floating-point exception flags, and without it GCC
    # will not turn a comparison-guarded select (a clamp, a mask) into vector code. It changes
    # no value.
    flags = ["-fopenmp", "-fno-math-errno", "-fno-trapping-math", "-Wall", "-Wno-psabi"]
    link = ["-fopenmp"]
    if os.environ.get("EPC_SANITIZE") == "1":
        flags += SANITIZE_COMPILE_ONLY + SANITIZE_FLAGS   # -O1: readable stacks, fast enough for tests
        link += SANITIZE_FLAGS
    else:
        flags.append("-O3")
    if os.environ.get("EPC_PORTABLE") != "1":
        flags.append("-march=native")
    return flags, link


class BuildAndCopyInPlace(BuildExtension):
    """Also copies the built library into the source tree's epc_ops/.

    Without it, `python -m epc.train` run from a checkout would import the
    checkout's epc_ops/ (the current directory comes first on sys.path),
    which has no compiled library, instead of the installed one. A sanitized
    build (EPC_SANITIZE=1) or a portable one (EPC_PORTABLE=1) is never copied: it
    stays where --build-lib puts it.
    """

    def run(self):
        super().run()
        if os.environ.get("EPC_SANITIZE") == "1":
            return  # a sanitized library loads only with the ASan runtime preloaded: keep it out of the tree
        if os.environ.get("EPC_PORTABLE") == "1":
            return  # kept beside the native library (see the module docstring)
        for ext in self.extensions:
            built = self.get_ext_fullpath(ext.name)
            target = os.path.join(HERE, *ext.name.split(".")[:-1], os.path.basename(built))
            if os.path.abspath(built) != os.path.abspath(target) and os.access(os.path.dirname(target), os.W_OK):
                shutil.copyfile(built, target)


cxx_flags, link_flags = compile_flags()
# -isystem: Eigen's own headers warn under -Wall; they are not ours to fix.
cxx_flags = ["-isystem", find_eigen()] + cxx_flags
setup(
    ext_modules=[
        CppExtension(
            "epc_ops._C",
            sorted(glob.glob("csrc/*.cpp")),
            include_dirs=[os.path.join(HERE, "csrc")],
            extra_compile_args={"cxx": cxx_flags},
            extra_link_args=link_flags,
        )
    ],
    cmdclass={"build_ext": BuildAndCopyInPlace},
)
