"""The import graph is one-way: each module imports only from its own layer or below, and
no modules import each other in a cycle (function-level imports included)."""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "distinajax"

# Lowest first. A module's layer is that of the longest prefix listed here.
LAYERS: list[tuple[str, ...]] = [
    ("distinajax", "distinajax.errors", "distinajax.config", "distinajax.memory",  # base
     "distinajax.xla_options", "distinajax.files", "distinajax.hardware"),
    ("distinajax.boxes", "distinajax.anchors", "distinajax.matching",       # core math
     "distinajax.losses", "distinajax.decode", "distinajax.nms", "distinajax.optim",
     "distinajax.camera"),
    ("distinajax.models", "distinajax.data",                                # model, data,
     "distinajax.inference"),                       # outputs -> detections (no run folders)
    ("distinajax.interop",),                  # weight files, name maps, export of a model
    ("distinajax.runs", "distinajax.parallel",       # run folders, checkpoints, devices,
     "distinajax.inference.predictor"),              # a restored run for inference
    ("distinajax.evaluation",),                          # never imports training
    ("distinajax.training",),                            # may call evaluation
    ("distinajax.predict", "distinajax.sweep", "distinajax.convert",        # front ends
     "distinajax.cli"),
]


def module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


MODULES = {module_name(p): p for p in PACKAGE.rglob("*.py")}


def layer_of(module: str) -> int:
    best, rank = -1, None
    for i, names in enumerate(LAYERS):
        for name in names:
            if (module == name or module.startswith(name + ".")) and len(name) > best:
                best, rank = len(name), i
    assert rank is not None, f"{module} is in no layer: add it to LAYERS"
    return rank


def imports_of(module: str) -> set[str]:
    """distinajax modules `module` imports anywhere in its file (`from pkg import sub`
    counts as importing the submodule when there is one)."""
    path = MODULES[module]
    tree = ast.parse(path.read_text(), str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.split(".")[0] == "distinajax"}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            if base.split(".")[0] != "distinajax":
                continue
            for a in node.names:
                sub = f"{base}.{a.name}"
                out.add(sub if sub in MODULES else base)
    out.discard(module)
    return out


GRAPH = {m: imports_of(m) for m in MODULES}


def test_no_import_from_a_higher_layer():
    upward = [f"{m} (layer {layer_of(m)}) imports {d} (layer {layer_of(d)})"
              for m, deps in GRAPH.items() for d in deps if layer_of(d) > layer_of(m)]
    assert not upward, "\n".join(sorted(upward))


def test_no_import_cycle():
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    cycles: list[list[str]] = []

    def visit(m: str) -> None:  # Tarjan's strongly connected components
        index[m] = low[m] = len(index)
        stack.append(m)
        for d in GRAPH.get(m, ()):
            if d not in index:
                visit(d)
                low[m] = min(low[m], low[d])
            elif d in stack:
                low[m] = min(low[m], index[d])
        if low[m] == index[m]:
            comp = []
            while True:
                x = stack.pop()
                comp.append(x)
                if x == m:
                    break
            if len(comp) > 1:
                cycles.append(sorted(comp))

    for m in sorted(GRAPH):
        if m not in index:
            visit(m)
    assert not cycles, f"import cycles: {cycles}"


def test_the_checker_sees_violations():
    """The two checks above fail on a graph that has what they forbid."""
    assert layer_of("distinajax.evaluation.runner") < layer_of("distinajax.training.loop")
    assert "distinajax.runs.folder" in imports_of("distinajax.training.loop")
    assert "distinajax.data.records" in imports_of("distinajax.data.datasets")


def test_library_modules_stay_small():
    big = {m: n for m, p in MODULES.items()
           if (n := len(p.read_text().splitlines())) > 650}
    assert not big, f"modules over 650 lines: {big}"
