"""The public API: what ``import epc`` exposes, and type hints on every public function and method
of every module of the package (parameters other than self/cls/*args/**kwargs, and the return)."""
import importlib
import inspect
import json
import os
import pkgutil
import subprocess
import sys

import epc

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))   # the checkout, not an installed copy

EXPORTS = ["DepthNet", "MotionNet", "OptFlowNet", "parse_motion", "ParsedMotion", "snippet_losses", "LossWeights",
           "LossTerms", "structural_cost", "load_run", "load_networks", "load_weights", "Networks", "preset", "TrainConfig",
           "metrics", "training", "__version__"]


def epc_modules():
    yield epc
    for info in pkgutil.walk_packages(epc.__path__, prefix="epc."):
        # ``__main__`` modules run their work on import.
        if info.name.rsplit(".", 1)[-1] != "__main__":
            yield importlib.import_module(info.name)


def missing_annotations(func):
    """The names of ``func``'s unannotated parameters, plus "return" when its return is unannotated."""
    signature = inspect.signature(func)
    missing = [name for i, (name, p) in enumerate(signature.parameters.items())
               if p.annotation is inspect.Parameter.empty
               and p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)
               and not (i == 0 and name in ("self", "cls"))]
    if signature.return_annotation is inspect.Signature.empty:
        missing.append("return")
    return missing


def public_functions(module):
    """(qualified name, function) for the public functions and methods defined in ``module`` itself."""
    for name, obj in vars(module).items():
        if name.startswith("_") or getattr(obj, "__module__", None) != module.__name__:
            continue
        if inspect.isfunction(obj):
            yield f"{module.__name__}.{name}", obj
        elif inspect.isclass(obj):
            for attr, member in vars(obj).items():
                if attr.startswith("_") and attr != "__init__":
                    continue
                if isinstance(member, (staticmethod, classmethod)):
                    member = member.__func__
                elif isinstance(member, property):
                    member = member.fget
                # Generated methods (a dataclass's __init__) are not the package's code.
                if inspect.isfunction(member) and member.__module__ == module.__name__ \
                        and member.__qualname__.startswith(obj.__qualname__ + "."):
                    yield f"{module.__name__}.{name}.{attr}", member


FRESH_IMPORT = """
import inspect, json, sys
import epc
names = json.loads(sys.argv[1])
print(json.dumps({n: inspect.isfunction(getattr(epc, n, None)) or inspect.isclass(getattr(epc, n, None))
                  for n in names}))
print(json.dumps([epc.__version__, inspect.ismodule(epc.metrics)]))
"""


def test_import_epc_exposes_the_entry_points():
    # A fresh interpreter: what `import epc` alone gives, before any test imports a submodule.
    callables = [n for n in EXPORTS if n not in ("metrics", "training", "__version__")]
    out = subprocess.run([sys.executable, "-c", FRESH_IMPORT, json.dumps(callables)], capture_output=True,
                         text=True, check=True, cwd=ROOT).stdout.splitlines()
    found = json.loads(out[0])
    assert sorted(found) == sorted(callables) and all(found.values()), [n for n, ok in found.items() if not ok]
    version, metrics_is_module = json.loads(out[1])
    assert version == epc.__version__ and len(version.split(".")) == 3 and metrics_is_module
    assert callable(epc.metrics.eval_depth_kitti)


def test_the_checker_sees_missing_hints():
    def bare(a, b: int = 1, *args, c, **kwargs):
        return a

    def hinted(a: int, *args: int, c: str = "", **kwargs: float) -> int:
        return a

    assert missing_annotations(bare) == ["a", "c", "return"]
    assert missing_annotations(hinted) == []
    names = [name for name, _ in public_functions(epc.losses)]
    assert "epc.losses.snippet_losses" in names and "epc.losses.invert_transform" not in names


def test_every_public_function_and_method_is_annotated():
    modules = list(epc_modules())
    assert {"epc.data.synthetic.render", "epc.metrics.depth", "epc.protocols.checkpoint", "epc.train"} \
        <= {m.__name__ for m in modules}
    unannotated = {name: missing for module in modules for name, func in public_functions(module)
                   if (missing := missing_annotations(func))}
    assert not unannotated, "\n".join(f"{name}: {', '.join(missing)}" for name, missing in sorted(unannotated.items()))
