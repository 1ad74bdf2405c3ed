"""The package's layering: every import (in-function ones included) points down a layer, and no cycle exists.

Run alone as `pytest tests/test_layers.py`; the layers are the README's pipeline map, bottom first.
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "seqrl"
LAYERS = [  # module prefixes, bottom first; a module may import its own layer or any below
    ("seqrl", "seqrl.errors", "seqrl.files", "seqrl.config", "seqrl.envs"),
    ("seqrl.data",),
    ("seqrl.models",),
    ("seqrl.policies",),
    ("seqrl.heads",),
    ("seqrl.hub",),
    ("seqrl.evaluation",),
    ("seqrl.training",),
    ("seqrl.diagnostics",),
    ("seqrl.cli", "seqrl.__main__"),
]


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def layer_of(module: str) -> int:
    best, layer = -1, None
    for i, prefixes in enumerate(LAYERS):
        for p in prefixes:
            inside = module == p or (p != "seqrl" and module.startswith(p + "."))  # the bare package: itself only
            if inside and len(p) > best:
                best, layer = len(p), i
    assert layer is not None, f"{module} is in no layer"
    return layer


def imports() -> dict[str, set[str]]:
    """module -> the seqrl modules it imports anywhere in its body."""
    modules = {module_name(p): p for p in PACKAGE.rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        found = set()
        for node in ast.walk(ast.parse(path.read_text())):
            targets = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                targets = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
            for t in targets:
                if t.split(".")[0] == "seqrl":
                    while t not in modules and "." in t:  # `from seqrl.x import name`: the module is seqrl.x
                        t = t.rsplit(".", 1)[0]
                    if t in modules and t != name:
                        found.add(t)
        graph[name] = found
    return graph


def test_every_import_points_down_a_layer():
    wrong = [f"{m} (layer {layer_of(m)}) imports {t} (layer {layer_of(t)})"
             for m, targets in imports().items() for t in sorted(targets) if layer_of(t) > layer_of(m)]
    assert not wrong, "\n".join(wrong)


def test_no_import_cycle():
    graph = imports()
    state: dict[str, int] = {}  # 1: on the current path, 2: done

    def visit(m: str, path: list[str]) -> None:
        state[m] = 1
        for t in sorted(graph[m]):
            assert state.get(t) != 1, "import cycle: " + " -> ".join(path[path.index(t):] + [t])
            if t not in state:
                visit(t, path + [t])
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])


def test_the_walker_sees_in_function_imports():
    """cli imports the trainer inside cmd_train (so `seqrl eval --help` stays light): the graph must hold it."""
    assert "seqrl.training.trainer" in imports()["seqrl.cli"]
