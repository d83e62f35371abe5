import doctest
import subprocess
import sys

import torch

import epc_ops
import epc_ops.ops


def test_docstring_examples_run():
    result = doctest.testmod(epc_ops.ops, raise_on_error=False)
    assert result.attempted >= 5 and result.failed == 0


def test_every_operator_and_its_backward_is_registered():
    for name in ["warp", "splat", "cost_volume", "rigid_flow"]:
        assert hasattr(torch.ops.epc, name) and hasattr(torch.ops.epc, name + "_backward")


def test_broken_build_fails_with_rebuild_instructions(tmp_path):
    # A copy of the package without its compiled library.
    package = tmp_path / "epc_ops"
    package.mkdir()
    for source in ["__init__.py", "ops.py", "reference.py", "_checks.py"]:
        (package / source).write_text((__import__("pathlib").Path(epc_ops.__file__).parent / source).read_text())
    result = subprocess.run([sys.executable, "-c", "import epc_ops"], cwd=tmp_path, capture_output=True, text=True)
    assert result.returncode != 0
    assert "pip install --no-build-isolation ." in result.stderr


def test_benchmark_runs_for_one_operator(capsys):
    from epc_ops import bench

    bench.main(["--op", "rigid_flow", "--repeats", "1", "--small"])
    out = capsys.readouterr().out
    assert "rigid_flow" in out and "monodepth2" in out


def test_the_distribution_declares_its_command_lines_and_version():
    from importlib.metadata import distribution

    import epc

    dist = distribution("epcpp")
    scripts = {ep.name: ep.value for ep in dist.entry_points if ep.group == "console_scripts"}
    assert scripts == {"epc-train": "epc.train:main", "epc-eval": "epc.eval:main", "epc-predict": "epc.predict:main",
                       "epc-bench": "epc.bench:main", "epc-export": "epc.export:main"}
    assert dist.version == epc.__version__
    assert "License :: OSI Approved :: MIT License" in dist.metadata.get_all("Classifier")
    assert dist.metadata["Requires-Python"] == ">=3.10"


def test_torch_is_pinned_for_the_build_and_a_tested_range_at_run_time():
    # The set-up installs the pinned wheel and builds against it; the installed package accepts the
    # same minor release only (the extension's C++ ABI is that of the torch it was compiled against).
    import os

    import pytest
    from packaging.requirements import Requirement

    tomllib = pytest.importorskip("tomllib")   # Python 3.11+

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    with open(os.path.join(root, "pyproject.toml"), "rb") as f:
        project = tomllib.load(f)
    with open(os.path.join(root, "requirements.txt")) as f:
        pinned = [line.strip() for line in f if line.startswith("torch")]

    def torch_spec(requirements):
        return [str(Requirement(r).specifier) for r in requirements if Requirement(r).name == "torch"]

    assert pinned == ["torch==2.13.0"]
    assert torch_spec(project["build-system"]["requires"]) == ["==2.13.0"]
    (runtime,) = torch_spec(project["project"]["dependencies"])
    assert sorted(runtime.split(",")) == ["<2.14", ">=2.13"]
    assert Requirement(f"torch{runtime}").specifier.contains(torch.__version__.split("+")[0])
    assert "tqdm" in project["project"]["dependencies"]
