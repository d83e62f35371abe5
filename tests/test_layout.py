"""The package's layers import one way: the command lines on top, then the run machinery, then
the method and its metrics, then the configuration, geometry, pictures and data. Read from the
source: every import statement of every module (function-level ones too), so a lazy import cannot
hide a circle."""
import ast
import os
import sys

import pytest

ROOT = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "epc")

# Lower layers first; a module may import its own layer and the ones below, never above.
LAYERS = [
    ("foundation", ["epc.atomic", "epc.config", "epc.geometry", "epc.visualize", "epc.progress", "epc.data"]),
    ("method", ["epc.models", "epc.hmp", "epc.losses", "epc.metrics"]),
    ("runs", ["epc.runs", "epc.training", "epc.protocols", "epc.prediction", "epc.profiling"]),
    ("command lines", ["epc.train", "epc.eval", "epc.predict", "epc.bench", "epc.export"]),
]
COMMAND_LINES = dict(LAYERS)["command lines"]
MAX_COMMAND_LINE_LINES = 200


def module_files():
    for folder, _, files in os.walk(ROOT):
        for f in sorted(files):
            if f.endswith(".py"):
                path = os.path.join(folder, f)
                rel = os.path.relpath(path, os.path.dirname(ROOT))[:-3].replace(os.sep, ".")
                yield (rel[: -len(".__init__")] if rel.endswith(".__init__") else rel), path


MODULES = dict(module_files())


def layer_of(module):
    for rank, (_, prefixes) in enumerate(LAYERS):
        if any(module == p or module.startswith(p + ".") for p in prefixes):
            return rank
    return None


def imports_of(module, path):
    """The epc modules that `module` imports (a `from X import name` counts as X.name where that
    is a module, else X)."""
    tree = ast.parse(open(path).read(), path)
    package = module if path.endswith("__init__.py") else module.rpartition(".")[0]
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                base = ".".join(parts[: len(parts) - node.level + 1] + ([base] if base else []))
            names = [f"{base}.{a.name}" if f"{base}.{a.name}" in MODULES else base for a in node.names]
        else:
            continue
        found.update(n for n in names if n == "epc" or n.startswith("epc."))
    found.discard(module)
    return found


GRAPH = {m: imports_of(m, p) for m, p in MODULES.items()}


def test_every_module_has_a_layer():
    assert [m for m in MODULES if m != "epc" and layer_of(m) is None] == []


def test_no_import_reaches_a_higher_layer():
    upward = [f"{m} ({LAYERS[layer_of(m)][0]}) imports {d} ({LAYERS[layer_of(d)][0]})"
              for m, deps in GRAPH.items() if m != "epc" for d in deps
              if d == "epc" or layer_of(d) > layer_of(m)]
    assert upward == []


def test_no_import_circle():
    state, circles = {}, []

    def visit(m, path):
        state[m] = "open"
        for d in sorted(GRAPH[m] & GRAPH.keys()):
            if state.get(d) == "open":
                circles.append(" -> ".join(path[path.index(d):] + [d]))
            elif d not in state:
                visit(d, path + [d])
        state[m] = "done"

    for m in sorted(GRAPH):
        if m not in state:
            visit(m, [m])
    assert circles == []


def test_command_lines_are_thin_and_imported_by_nobody():
    for m in COMMAND_LINES:
        if m in MODULES:
            lines = len(open(MODULES[m]).read().splitlines())
            assert lines <= MAX_COMMAND_LINE_LINES, f"{m} has {lines} lines"
    users = [f"{m} imports {d}" for m, deps in GRAPH.items() for d in deps if d in COMMAND_LINES]
    assert users == []


@pytest.mark.parametrize("case", ["upward", "circle"])
def test_the_checks_see_a_bad_import(case, monkeypatch):
    # The checks themselves: a method module importing the trainer, and a circle through two modules.
    bad = {m: set(d) for m, d in GRAPH.items()}
    if case == "upward":
        bad["epc.hmp"].add("epc.training")
        monkeypatch.setattr(sys.modules[__name__], "GRAPH", bad)
        with pytest.raises(AssertionError, match="epc.hmp .method. imports epc.training"):
            test_no_import_reaches_a_higher_layer()
    else:
        bad["epc.geometry"].add("epc.visualize")
        bad["epc.visualize"].add("epc.geometry")
        monkeypatch.setattr(sys.modules[__name__], "GRAPH", bad)
        with pytest.raises(AssertionError, match="epc.geometry -> epc.visualize -> epc.geometry"):
            test_no_import_circle()


MAX_FUNCTION_LINES = 80


def long_functions(paths):
    """'module.function: N lines' of every function (methods and nested ones too) longer than
    MAX_FUNCTION_LINES, from its def line to its last."""
    found = []
    for module, path in paths:
        for node in ast.walk(ast.parse(open(path).read(), path)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                length = node.end_lineno - node.lineno + 1
                if length > MAX_FUNCTION_LINES:
                    found.append(f"{module}.{node.name}: {length} lines")
    return found


def test_no_function_is_longer_than_80_lines():
    ops = os.path.join(os.path.dirname(ROOT), "epc_ops")
    paths = list(MODULES.items()) + [(f"epc_ops.{f[:-3]}", os.path.join(ops, f))
                                     for f in sorted(os.listdir(ops)) if f.endswith(".py")]
    assert long_functions(paths) == []


def test_the_length_check_sees_a_long_function(tmp_path):
    path = tmp_path / "long.py"
    path.write_text("def long():\n" + "    x = 1\n" * MAX_FUNCTION_LINES + "\n\ndef short():\n    pass\n")
    assert long_functions([("long", str(path))]) == [f"long.long: {MAX_FUNCTION_LINES + 1} lines"]
