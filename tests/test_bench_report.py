"""benchmarks/report.py: the side-by-side table of --rounds pools every round's timed runs
and divides the pooled medians (no JAX or torch run: JSON files as the benchmarks write
them)."""

from __future__ import annotations

import importlib.util
import json
import os
import runpy
import sys
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent


def _report():
    spec = importlib.util.spec_from_file_location("report", HERE.parent / "benchmarks/report.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


META = {"cpu": "test CPU", "cpus": 2, "jax": "0.0", "device": "cpu", "date": "d",
        "load_start": [0, 0, 0], "command": "c", "peak_gflop_s": {}}


def _jax_row(impl, dtype, train, infer):
    return {"depth": 18, "canvas": "320x1024", "batch": 1, "dtype": dtype, "conv_impl": impl,
            "train_runs": train, "infer_runs": infer}


def test_rounds_table(tmp_path):
    rep = _report()
    rounds = [([1.0, 1.2, 1.1], [0.5, 0.5, 0.6]), ([1.3, 1.4, 1.5], [0.7, 0.6, 0.6])]
    for i, (train, infer) in enumerate(rounds):
        (tmp_path / f"model_r{i}.json").write_text(json.dumps(
            {"meta": META, "rows": [_jax_row("auto", "float32", train, infer),
                                    _jax_row("auto", "bfloat16", [3.0] * 3, [1.0] * 3)]}))
        for v, t in (("float32", 2.0 + i), ("bfloat16-cl", 1.0)):
            (tmp_path / f"torch_{v}_r{i}.json").write_text(json.dumps({"meta": {}, "rows": [
                {"depth": 18, "canvas": "320x1024", "batch": 1, "train_runs": [t] * 3,
                 "infer_runs": [t / 2] * 3, "process_peak_rss_mib": 1000.0 + i}]}))
    lines = rep.render_rounds(tmp_path)
    head = next(row for row in lines if row.startswith("| backbone"))
    assert "torch float32 train s" in head and "torch bfloat16-cl train s" in head
    # header columns == separator columns
    sep = lines[lines.index(head) + 1]
    assert sep.count("---") == head.count("|") - 1
    f32 = next(row for row in lines if "| float32 | auto |" in row)
    cells = [c.strip() for c in f32.split("|")[1:-1]]
    # train: median of all six runs 1.25; per-round medians 1.1 and 1.4
    assert cells[5] == "1.250 (1.100–1.400)"
    # torch float32: runs 2.0 x3 and 3.0 x3 -> pooled median 2.5; ratio 1.25 / 2.5
    assert cells[6] == "2.500 (2.000–3.000)" and cells[7] == "0.50x"
    assert cells[9] == "1.25x"  # against torch bfloat16-cl at 1.0
    assert cells[-1] == "1000"  # torch bfloat16-cl peak RSS, median of 1000 and 1001 -> 1000
    bf16 = next(row for row in lines if "| bfloat16 | auto |" in row)
    assert "3.000 (3.000–3.000)" in bf16 and "1.20x" in bf16  # 3.0 / 2.5
    assert rep._torch_args("bfloat16-cl") == ["--dtype", "bfloat16", "--channels-last"]
    assert rep._torch_args("float32") == ["--dtype", "float32"]
    assert rep.render_rounds(tmp_path / "nothing") == []


def _module(name):
    spec = importlib.util.spec_from_file_location(name, HERE.parent / f"benchmarks/{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_process_table_ratio_is_step_peak_over_torch():
    """bench_process: the warm and cold runs' phases, the step's own peak (not the compile's)
    against the torch process's peak."""
    proc = _module("bench_process")
    run = {"import_s": 3.0, "init_s": 7.0, "compile_s": 27.0, "first_step_s": 5.0,
           "to_first_step_done_s": 42.0, "step_runs": [4.0, 4.2, 4.4],
           "process_peak_rss_mib": 1700.0, "step_peak_rss_mib": 1500.0,
           "xla_memory": {"temp_mib": 640.0}}
    row = {"depth": 18, "canvas": "320x1024", "batch": 1, "conv_impl": "auto", "remat": "none",
           "cold": run, "warm": {**run, "compile_s": 8.0, "step_peak_rss_mib": 1400.0},
           "torch": {"peak_rss_mib": 1000.0}}
    line = proc.markdown([row]).splitlines()[-1]
    assert "| 3.0 / 7.0 / 27.0 / 5.0 | 42.0 | 7.0 / 8.0 / 5.0 |" in line
    assert "| 1700 | 1500 | 640 | 1000 | 1.50x |" in line
    row["torch"] = {"error": "batch norm needs more than 1 value"}
    assert proc.markdown([row]).splitlines()[-1].endswith("| 640 | – | – |")


_CONV = ("ROOT %convolution.1 = f32[1,8,8,16]{3,2,1,0} convolution(%param_0, %param_1), "
         "window={size=3x3 pad=1_1x1_1}, dim_labels=b01f_01io->b01f, metadata={op_name="
         '"jit(step)/transpose(jvp(DistinaNet))/fpn/P3_2/conv_general_dilated"}')
_DOT = ("%dot_general.7 = f32[64,16]{1,0} dot(%a, %b), lhs_contracting_dims={1}, "
        'rhs_contracting_dims={0}, metadata={op_name="jit(step)/jvp(DistinaNet)/head/while/'
        'body/dot_general"}')
HLO = "\n".join([
    "%fused_computation (param_0: f32[1,8,8,4], param_1: f32[3,3,4,16]) -> f32[1,8,8,16] {",
    "  %param_0 = f32[1,8,8,4]{3,2,1,0} parameter(0)",
    "  %param_1 = f32[3,3,4,16]{3,2,1,0} parameter(1)",
    "  " + _CONV,
    "}",
    "",
    "ENTRY %main (p0: f32[1,8,8,4], p1: f32[3,3,4,16], a: f32[64,4], b: f32[4,16]) -> x {",
    "  %p0 = f32[1,8,8,4]{3,2,1,0} parameter(0)",
    "  %p1 = f32[3,3,4,16]{3,2,1,0} parameter(1)",
    "  %a = f32[64,4]{1,0} parameter(2)",
    "  %b = f32[4,16]{1,0} parameter(3)",
    "  " + _DOT,
    "  ROOT %ynn_fusion.3 = f32[1,8,8,16]{3,2,1,0} fusion(%p0, %p1), kind=kCustom, "
    "calls=%fused_computation",
    "}",
])


def test_profile_step_names_and_counts_each_thunk():
    """profile_step: a fusion's convolution FLOPs and layer from its called computation; a
    bare dot inside a scan from its operands' shapes."""
    prof = _module("profile_step")
    comps, inst = prof.parse_hlo(HLO)
    flops, layer, what = prof.thunk_work("ynn_fusion.3", comps, inst)
    assert flops == 2 * (8 * 8 * 16) * (3 * 3 * 4)
    assert layer == "transpose(jvp(DistinaNet))/fpn/P3_2/conv_general_dilated"
    assert prof.kind_of("ynn_fusion.3", layer, what) == "backward convolutions / products"
    flops, layer, what = prof.thunk_work("dot_general.7", comps, inst)
    assert flops == 2 * 64 * 16 * 4
    assert prof.kind_of("dot_general.7", layer, what) == "products inside scans (per-tap forms)"
    assert prof.kind_of("copy.1", "", "") == "other (elementwise, norms, loss, copies)"


def test_bench_model_runs_under_the_callers_allocator(monkeypatch):
    """bench_model.py no longer re-executes itself with MALLOC_MMAP_THRESHOLD_ (which made its
    steps 31-51 % slower than train.py's): run as a script it restarts only as train.py
    does (memory.restart_with_hugepages), keeps the environment it was given otherwise, and
    its meta records the allocator variables that are set."""
    from distinajax import memory

    script = HERE.parent / "benchmarks/bench_model.py"
    for k in ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "MALLOC_ARENA_MAX",
              "MALLOC_TOP_PAD_", "GLIBC_TUNABLES"):
        monkeypatch.delenv(k, raising=False)

    def no_exec(*a, **k):
        raise AssertionError(f"bench_model.py re-executed itself: {a}")

    restarts = []
    monkeypatch.setattr(memory, "restart_with_hugepages", lambda: restarts.append(1))
    monkeypatch.setattr(os, "execv", no_exec)
    monkeypatch.setattr(os, "execve", no_exec)
    monkeypatch.setattr(sys, "argv", [str(script), "--help"])
    monkeypatch.syspath_prepend(str(script.parent))
    with pytest.raises(SystemExit) as exit_:
        runpy.run_path(str(script), run_name="__main__")
    assert exit_.value.code == 0
    assert restarts == [1]  # train.py's restart, once, first
    assert "MALLOC_MMAP_THRESHOLD_" not in os.environ
    mod = runpy.run_path(str(script), run_name="bench_model_under_test")
    assert mod["malloc_env"]() == {}
    monkeypatch.setenv("MALLOC_ARENA_MAX", "2")
    assert mod["malloc_env"]() == {"MALLOC_ARENA_MAX": "2"}


def _layer(x, k, cout, s, p, count, jax_ms, plan="xla/xla/taps/xla", infer_ms=None):
    """One bench_model --layers row: every pass in every form (ms), auto's plan."""
    row = {"x": x, "k": k, "cout": cout, "s": s, "p": p, "count": count,
           "measured_plan": plan}
    for part in ("fwd", "dx", "dw"):
        for form in ("xla", "im2col", "taps"):
            row[f"{part}_{form}_ms"] = jax_ms[part] * (1.0 if form in plan else 9.0)
    if infer_ms is not None:
        for form in ("xla", "im2col", "taps"):
            row[f"infer_{form}_ms"] = infer_ms
    return row


def test_layers_table_joins_shapes_and_sorts_by_gap(tmp_path):
    """report --layers: each shape's passes in auto's plan forms against PyTorch's same
    shape, times its uses; rows sorted by the train gap; totals and ratios; an old layers
    file without inference timings falls back to the forward's."""
    rep = _report()
    big = _layer([1, 40, 128, 256], 3, 256, 1, 1, 11, {"fwd": 60, "dx": 50, "dw": 60},
                 infer_ms=55.0)
    small = _layer([1, 5, 16, 256], 3, 256, 1, 1, 10, {"fwd": 1, "dx": 2, "dw": 1},
                   plan="taps/taps/im2col/taps")  # no infer_* keys: forward's (1.0)
    (tmp_path / "layers.json").write_text(json.dumps({"meta": META, "layers": [
        {"depth": 18, "canvas": "320x1024", "batch": 1, "dtype": "float32",
         "compiler_options": {"train": {}, "inference": {"k": ""}},
         "layers": [small, big]}]}))
    torch_rows = [{"x": [1, 40, 128, 256], "k": 3, "cout": 256, "s": 1, "p": 1, "count": 11,
                   "fwd_ms": 50.0, "dx_ms": 45.0, "dw_ms": 65.0},
                  {"x": [1, 5, 16, 256], "k": 3, "cout": 256, "s": 1, "p": 1, "count": 10,
                   "fwd_ms": 1.0, "dx_ms": 1.0, "dw_ms": 1.5}]
    (tmp_path / "torch_layers.json").write_text(json.dumps({"meta": {"threads": 2}, "layers": [
        {"depth": 18, "canvas": "320x1024", "batch": 1, "rows": torch_rows}]}))
    lines = rep.render_layers(tmp_path)
    head = next(i for i, row in enumerate(lines) if row.startswith("| input"))
    assert lines[head + 1].count("---") == lines[head].count("|") - 1
    first, second, total = lines[head + 2], lines[head + 3], lines[head + 4]
    # big: JAX (60 + 50 + 60) x 11 = 1870, torch 160 x 11 = 1760, gap +110 -> first
    assert "| (1, 40, 128, 256) |" in first and "| 60.0 / 50.0 / 60.0 |" in first
    assert "| 1870.0 | 1760.0 | +110.0 | 605.0 | 550.0 | +55.0 |" in first
    # small: (1 + 2 + 1) x 10 = 40 against 35 -> +5; inference falls back to fwd 1.0
    assert "| 40.0 | 35.0 | +5.0 | 10.0 | 10.0 | +0.0 |" in second
    assert "**1910**" in total and "**1795**" in total and "**+115**" in total
    assert "**615**" in total and "**560**" in total
    assert any("train 1.06x, inference forward 1.10x" in row for row in lines)
    assert any("inference `k=''`" in row for row in lines)
    # without the torch side: JAX columns only, and the report says so
    (tmp_path / "torch_layers.json").unlink()
    lines = rep.render_layers(tmp_path)
    assert "No PyTorch side (run with --torch-python)." in lines
    assert "**1910** | **–** |" in lines[next(i for i, r in enumerate(lines)
                                              if r.startswith("| **total**"))]
    assert rep.render_layers(tmp_path / "nothing") == []


def test_layers_table_auto_takes_each_pass_fastest_form_and_matches_dtype(tmp_path):
    """report --layers under auto: per pass the form measured fastest in that row (what the
    tuner picks), not the fitted rule's; a bfloat16 group is joined to PyTorch's bfloat16
    rows, never to its float32 ones."""
    rep = _report()
    row = _layer([1, 40, 128, 256], 3, 256, 1, 1, 2, {"fwd": 60, "dx": 50, "dw": 60},
                 plan="xla/xla/taps/xla", infer_ms=55.0)
    row["dw_ctaps_ms"] = 20.0  # faster than the rule's taps
    row["fwd_im2col_ms"] = 30.0  # faster than the rule's xla
    groups = [{"depth": 18, "canvas": "320x1024", "batch": 1, "dtype": d, "layers": [row]}
              for d in ("float32", "bfloat16")]
    (tmp_path / "layers.json").write_text(json.dumps({"meta": META, "layers": groups}))
    trow = {"x": [1, 40, 128, 256], "k": 3, "cout": 256, "s": 1, "p": 1, "count": 2,
            "dx_ms": 45.0, "dw_ms": 65.0}
    (tmp_path / "torch_layers.json").write_text(json.dumps({"meta": {"threads": 2}, "layers": [
        {"depth": 18, "canvas": "320x1024", "batch": 1, "dtype": d,
         "rows": [dict(trow, fwd_ms=f)]} for d, f in (("float32", 50.0), ("bfloat16", 10.0))]}))
    lines = rep.render_layers(tmp_path)
    rows = [r for r in lines if r.startswith("| (1, 40, 128, 256)")]
    assert len(rows) == 2
    for r, torch_fwd in zip(rows, ("50.0", "10.0"), strict=True):
        assert "| im2col/xla/ctaps/xla | 30.0 / 50.0 / 20.0 |" in r
        assert f"| {torch_fwd} / 45.0 / 65.0 |" in r
    # the fitted rule's plan where asked for it
    assert any("| xla/xla/taps/xla | 60.0 / 50.0 / 60.0 |" in r
               for r in rep.render_layers(tmp_path, impl="rule"))


def test_bench_dtypes_alternates_both_dtypes_of_one_model():
    """bench_dtypes.py: both train steps of a tiny model timed in turns, and the ratio."""
    import types

    sys.path.insert(0, str(HERE.parent / "benchmarks"))
    try:
        mod = _module("bench_dtypes")
        rec = mod.bench_depth(18, (64, 128), 1, "xla", 2,
                              types.SimpleNamespace(preset="tiny", set=[]))
    finally:
        sys.path.remove(str(HERE.parent / "benchmarks"))
    assert set(rec["train_s"]) == {"float32", "bfloat16"}
    assert all(len(t) == 2 and min(t) > 0 for t in rec["train_s"].values())
    m = rec["median_s"]
    assert rec["bf16_over_f32"] == m["bfloat16"] / m["float32"]


def test_bench_forms_replaces_only_the_dropped_forms_by_the_next_fastest(tmp_path, monkeypatch):
    """bench_forms.py's second planner: the tuner's plan, each pass that chose a dropped form
    moved to the fastest other form of that pass's own timings, the rest untouched."""
    from distinajax.models import conv_tuner
    from distinajax.models.conv_impl import Geometry, Plan

    monkeypatch.setenv(conv_tuner.TUNING_ENV, "on")
    ms = {"fwd": {"xla": 3.0, "im2col": 4.0, "taps": 2.0, "wino": 1.0},
          "dx": {"xla": 1.0, "im2col": 4.0, "taps": 2.0, "wino": 3.0},
          "dw": {"xla": 5.0, "im2col": 4.0, "taps": 3.0, "ctaps": 2.5, "gcol": 2.0, "s2d": 2.0,
                 "wino": 1.0}}
    tuner = conv_tuner.Tuner(cache_dir=tmp_path, timer=lambda p, f, g: ms[p][f] / 1e3)
    sys.path.insert(0, str(HERE.parent / "benchmarks"))
    try:
        mod = _module("bench_forms")
    finally:
        sys.path.remove(str(HERE.parent / "benchmarks"))
    without = mod.WithoutForms(tuner, {"wino"})
    g = Geometry(1, (16, 24), (3, 3), 8, 16, (1, 1), "float32")
    assert tuner.plan(g) == Plan("wino", "xla", "wino")
    assert without.plan(g) == Plan("taps", "xla", "gcol")
    assert without.changed == {conv_tuner.geometry_key(g): ["fwd wino -> taps",
                                                            "dw wino -> gcol"]}
    strided = g._replace(strides=(2, 2))  # no wino timed: nothing changes
    assert without.plan(strided) == tuner.plan(strided)


def test_bench_stages_cuts_the_step_after_each_stage():
    """bench_stages.py: the backbone cut's gradient reaches the backbone and nothing after it,
    the FPN cut the FPN too, the heads cut the heads; the table's stages are differences."""
    import jax
    import numpy as np

    from distinajax import config as config_lib

    sys.path.insert(0, str(HERE.parent / "benchmarks"))
    try:
        mod = _module("bench_stages")
        bm = mod.bm
        cfg = config_lib.replace(config_lib.load_preset("tiny"), data={"canvas": (64, 128)},
                                 train={"batch_size": 1})
        batch = jax.device_put(bm.synthetic_batch(cfg, 1))
        step = bm.Setup(cfg, "xla", batch, False, 0)
        grads = {s: mod.Cut(step, cfg, s, None).train_once() for s in mod.STAGES[:-1]}
    finally:
        sys.path.remove(str(HERE.parent / "benchmarks"))

    def reached(g, part):
        return any(np.any(np.asarray(v) != 0) for v in jax.tree.leaves(g[part]))

    heads = [k for k in grads["+ heads"] if k not in ("backbone", "fpn")]
    assert heads and reached(grads["+ heads"], "backbone")
    assert reached(grads["backbone"], "backbone") and not reached(grads["backbone"], "fpn")
    assert not any(reached(grads["backbone"], h) or reached(grads["+ FPN"], h) for h in heads)
    assert reached(grads["+ FPN"], "fpn") and reached(grads["+ heads"], "fpn")
    # (the box head's output layer starts at zero, so a mean square of it has no gradient)
    assert reached(grads["+ heads"], "classification")
    times = {"backbone": [0.1, 0.1], "+ FPN": [0.15, 0.15], "+ heads": [0.4, 0.4],
             "train step": [0.5, 0.5]}
    torch_times = {k: [v[0] / 2] for k, v in times.items()}
    rows = mod.table(times, torch_times).splitlines()
    assert rows[2] == "| backbone | 100.0 | 50.0 | +50.0 | 2.00x |"
    assert rows[4].startswith("| heads | 250.0 | 125.0 |")
    assert rows[-1] == "| train step | 500.0 | 250.0 | +250.0 | 2.00x |"
    assert rows[1].count("---") == rows[0].count("|") - 1
