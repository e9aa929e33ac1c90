"""The import graph is one-way: each module imports only from its own layer or below, and
no modules import each other in a cycle (function-level imports included). And the tests
mirror the modules: every test file is named after what it tests, or listed as cross-cutting.
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "distinajax"

# Lowest first. A module's layer is that of the longest prefix listed here.
LAYERS: list[tuple[str, ...]] = [
    ("distinajax", "distinajax.errors", "distinajax.config", "distinajax.memory",  # base
     "distinajax.xla_options", "distinajax.runtime", "distinajax.files", "distinajax.hardware"),
    ("distinajax.boxes", "distinajax.anchors", "distinajax.matching",       # core math
     "distinajax.losses", "distinajax.decode", "distinajax.nms", "distinajax.optim",
     "distinajax.camera"),
    ("distinajax.models", "distinajax.data",                                # model, data,
     "distinajax.inference"),                       # outputs -> detections (no run folders)
    ("distinajax.interop",),                  # weight files, name maps, export of a model
    ("distinajax.runs", "distinajax.parallel",       # run folders, checkpoints, devices,
     "distinajax.inference.predictor",               # a restored run for inference,
     "distinajax.inference.media"),                  # images and videos through it
    ("distinajax.evaluation",),                          # never imports training
    ("distinajax.training",),                            # may call evaluation
    ("distinajax.commands",                    # every command line (nothing imports it)
     "distinajax.predict", "distinajax.sweep", "distinajax.convert"),  # its `python -m` shims
]

# Entry points below the top layer that import a command line, and only that one: what
# `python -m distinajax.data(.synthetic)` runs, and the synthetic package's `main` (its API),
# which imports the command when called. Nothing imports these modules back.
ENTRY_POINTS: dict[str, set[str]] = {
    "distinajax.data.__main__": {"distinajax.commands.data"},
    "distinajax.data.synthetic.__main__": {"distinajax.commands.synthetic"},
    "distinajax.data.synthetic.cli": {"distinajax.commands.synthetic"},
}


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
              for m, deps in GRAPH.items() for d in deps
              if layer_of(d) > layer_of(m) and d not in ENTRY_POINTS.get(m, ())]
    assert not upward, "\n".join(sorted(upward))


def test_entry_point_exemptions_stay_narrow():
    """Each exempted module exists and imports exactly what it is exempted for among the
    upper layers; only the synthetic package imports one of them (its `main`, by name);
    only entry points import a command."""
    for m, allowed in ENTRY_POINTS.items():
        assert m in GRAPH, f"{m} is exempted but does not exist: drop it from ENTRY_POINTS"
        upward = {d for d in GRAPH[m] if layer_of(d) > layer_of(m)}
        assert upward == allowed, f"{m} imports {upward} above its layer, exempted {allowed}"
    importers = {(m, d) for m, deps in GRAPH.items() for d in deps & set(ENTRY_POINTS)}
    assert importers <= {("distinajax.data.synthetic", "distinajax.data.synthetic.cli")}, \
        importers
    into_commands = {m for m, deps in GRAPH.items()
                     if any(d.startswith("distinajax.commands") for d in deps)
                     and layer_of(m) < layer_of("distinajax.commands")}
    assert into_commands <= set(ENTRY_POINTS), into_commands - set(ENTRY_POINTS)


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


# ------------------------------------------------------------------ tests mirror the modules

TESTS = Path(__file__).resolve().parent

# The tests of distinajax/<pkg>/<mod>.py live in tests/test_<mod>.py; where two modules share
# a name, a package's module has tests/test_<pkg>_<mod>.py (a top-level module keeps
# test_<mod>.py); a package tested as a whole has tests/test_<pkg>.py. The files below test
# behaviour across many modules instead, each for the reason given.
CROSS_CUTTING: dict[str, str] = {
    "test_layers.py": "this file: the import graph and module sizes of the whole package "
                      "(models/layers.py is tested in test_models_layers.py)",
    "test_overfit.py": "learning: the tiny model, targets and loss together fit one batch",
    "test_real_fit.py": "learning: 2 real KITTI frames through the train and inference paths",
    "test_distributed.py": "several processes with jax.distributed: launch, shards, one run",
    "test_run_safety.py": "the front ends end to end: run folders kept, one-line failures",
    "test_bench_report.py": "benchmarks/report.py and the benchmark scripts (not the package)",
    "test_gpu_check.py": "benchmarks/gpu_check.sh and its driver (not the package)",
    "test_conv_levels.py": "one kernel over the pyramid levels: winograd, conv_impl, conv_tuner, "
                           "layers.Conv and the heads together",
}


def named_stems() -> set[str]:
    """The <name>s a tests/test_<name>.py may have: each module's <mod> and <pkg>_<mod>, and
    each package's <pkg> (not the top-level package, nor a `__main__`)."""
    names: set[str] = set()
    for path in PACKAGE.rglob("*.py"):
        *packages, mod = path.relative_to(PACKAGE).with_suffix("").parts
        if mod == "__init__":
            names.update(packages[-1:])
        elif mod != "__main__":
            names.add(mod)
            names.update(f"{pkg}_{mod}" for pkg in packages[-1:])
    return names


def test_every_test_file_is_named_after_a_module_or_cross_cutting():
    names = named_stems()
    assert {"anchors", "models_layers", "synthetic", "synthetic_camera"} <= names
    assert not {"anchors_boxes", "distinajax", "__main__", "data___main__"} & names
    files = sorted(p.name for p in TESTS.glob("test_*.py"))
    unnamed = [f for f in files if f not in CROSS_CUTTING
               and f.removeprefix("test_").removesuffix(".py") not in names]
    assert not unnamed, (
        f"named after no module or package of distinajax: {', '.join(unnamed)}. Name a test file "
        "after the module its tests exercise (test_<mod>.py, or test_<pkg>_<mod>.py where two "
        "modules share a name), move its tests into that module's file, or list it in "
        "CROSS_CUTTING (tests/test_layers.py) with the reason")
    stale = sorted(set(CROSS_CUTTING) - set(files))
    assert not stale, f"CROSS_CUTTING lists test files that do not exist: {stale}"
    assert all(why.strip() and "\n" not in why for why in CROSS_CUTTING.values())
