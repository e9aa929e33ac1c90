"""benchmarks/report.py: the side-by-side table of --rounds pools every round's timed runs
and divides the pooled medians (no JAX or torch run: JSON files as the benchmarks write
them)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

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
