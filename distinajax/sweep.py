"""Rerun a table of the paper: `python -m distinajax.sweep TABLE [--scale paper|quick] ...`.

Each row is trained and evaluated (paper protocol, test split) in OUT/TABLE/ROW; a row whose
results exist is skipped and an interrupted row resumes from its checkpoint, so the sweep
survives a crash. The table is written as Markdown and CSV in the paper's columns, with the
paper's published numbers beside ours where we have them on record.

`--scale quick` shrinks every row the same way (generated data, small canvas, ResNet-18,
narrow heads, short schedule); the shrink is printed in the table's header.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import importlib.util
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from distinajax import config as config_lib
from distinajax.config import Config

COLUMNS = ("mAP", "MAE", "MRE", "RMSE", "RMSLE")

# The one shrink applied to every row at --scale quick (on top of the row's own change).
QUICK_SHRINK: dict[str, dict[str, Any]] = {
    "model": {"depth": 18, "norm": "group", "zero_init_residual": True, "fpn_channels": 64,
              "head_channels": 64, "head_convs": 2, "distance_bias_init": 25.0,
              "conv_impl": "xla"},  # measured no faster with matmul_wgrad at this size
    "anchors": {"size_factor": 3.0},
    "data": {"dataset": "synthetic", "cache_dir": "cache/synthetic_sweep",
             "synthetic_frames": 300, "min_side": 128, "max_side": 416, "canvas": (128, 416),
             "max_boxes": 24, "workers": 0},
    "optim": {"learning_rate": 1e-3, "schedule": "cosine", "warmup_steps": 30},
    "train": {"batch_size": 4, "epochs": 6, "patience": 3, "log_every": 10,
              "progress": False},
    "eval": {"batch_size": 4},
}


def load_tables() -> dict[str, dict]:
    path = Path(__file__).resolve().parent.parent / "configs" / "experiments" / "tables.py"
    spec = importlib.util.spec_from_file_location("distinajax_tables", path)
    assert spec and spec.loader
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.TABLES


def load_extra_rows(path: str | Path) -> list[tuple]:
    spec = importlib.util.spec_from_file_location("distinajax_extra_rows", Path(path))
    if spec is None or spec.loader is None:
        raise FileNotFoundError(f"cannot load rows from {path}")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return list(module.get_rows())


def _merge(a: dict, b: dict) -> dict:
    out = {k: dict(v) for k, v in a.items()}
    for section, values in b.items():
        out.setdefault(section, {}).update(values)
    return out


def row_config(base: Config, overrides: dict, scale: str, data_root: str | None,
               epochs: int | None = None) -> Config:
    """The row's config: base, then (quick) the shrink, then the row's own change."""
    changes: dict[str, dict] = {}
    if scale == "quick":
        changes = _merge(changes, QUICK_SHRINK)
        if data_root:
            changes = _merge(changes, {"data": {"dataset": "kitti", "root": data_root}})
    elif data_root:
        changes = _merge(changes, {"data": {"root": data_root}})
    if epochs:
        changes = _merge(changes, {"train": {"epochs": epochs}})
    changes = _merge(changes, overrides)
    return config_lib.replace(base, **changes)


def _row_dir(out: Path, table: str, row: str) -> Path:
    safe = "".join(c if c.isalnum() or c in "-_.=+" else "_" for c in row)
    return out / table / safe


def config_key(cfg: Config) -> str:
    """A row's identity: its whole config but the name (rows of different tables that train
    the same thing, e.g. the ablation base, share a key)."""
    data = config_lib.to_dict(cfg)
    data.pop("name", None)
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:16]


def find_same_config(out: Path, key: str) -> Path | None:
    """A finished row anywhere under `out` with this config key."""
    for f in sorted(out.glob("*/*/row_key.txt")):
        if f.read_text().strip() == key and (f.parent / "eval_test" / "results.json").exists():
            return f.parent
    return None


def run_row(cfg: Config, workdir: Path, log: Callable[[str], None]) -> dict:
    from distinajax.evaluation.runner import evaluate_run
    from distinajax.training.loop import train_and_evaluate

    results_file = workdir / "eval_test" / "results.json"
    workdir.mkdir(parents=True, exist_ok=True)
    (workdir / "row_key.txt").write_text(config_key(cfg) + "\n")
    if results_file.exists():
        log(f"  {workdir.name}: done before, reusing {results_file}")
        return json.loads(results_file.read_text())
    t0 = time.time()
    resume = (workdir / "checkpoints").exists()
    train_and_evaluate(cfg, workdir, resume=resume, log=log)
    results = evaluate_run(workdir, checkpoint="best", split="test", log=log)
    results["wall_seconds"] = time.time() - t0
    (workdir / "eval_test" / "results.json").write_text(
        json.dumps({k: v for k, v in results.items() if k != "pr_curves"}, indent=2) + "\n")
    return results


def _row_values(results: dict) -> dict[str, float | None]:
    pooled = results["distance"]["pooled"]
    vals: dict[str, float | None] = {"mAP": results.get("mAP")}
    for k in COLUMNS[1:]:
        vals[k] = pooled.get(k)
    t = results.get("timing") or {}
    vals["MIT"] = t.get("mean_seconds_per_image")
    vals["TPs"] = pooled.get("count")
    # Ours only (not in the paper): the distance head alone, on every test object's best
    # anchor (no detector in the way), and the pinhole prior on the same TPs as MAE.
    vals["NMS-free MAE"] = (results.get("nms_free") or {}).get("MAE")
    base = (results.get("pinhole_baseline") or {}).get("distance", {}).get("pooled", {})
    vals["pinhole MAE"] = base.get("MAE")
    vals["wall min"] = (results["wall_seconds"] / 60) if results.get("wall_seconds") else None
    return vals


def _fmt(x: float | None) -> str:
    return "" if x is None else f"{x:.3f}"


def write_table(table: str, spec: dict, rows: list[tuple[str, dict, dict | None]],
                scale: str, out: Path, wall: float) -> tuple[Path, Path]:
    cols = list(COLUMNS) + (["MIT"] if spec.get("mit") else [])
    header = [f"# {spec['title']} (`--scale {scale}`)", ""]
    if scale == "quick":
        shrink = "; ".join(f"{s}: " + ", ".join(f"{k}={v}" for k, v in d.items())
                           for s, d in QUICK_SHRINK.items())
        header += [f"**Shrunk setting, not the paper's**: {shrink}.", ""]
    header += [f"Total wall time: {wall / 60:.1f} min.", ""]
    extra = ["NMS-free MAE", "pinhole MAE"]
    names = ["row"] + cols + ["TPs"] + [f"paper {c}" for c in cols] + extra + ["wall min",
                                                                                "note"]
    lines = ["| " + " | ".join(names) + " |", "|" + "---|" * len(names)]
    csv_rows = [names]
    for name, vals, paper in rows:
        ours = [_fmt(vals.get(c)) for c in cols] + [
            "" if vals.get("TPs") is None else f"{vals['TPs']:.0f}"]
        theirs = [_fmt((paper or {}).get(c)) or "n/r" for c in cols]
        more = [_fmt(vals.get(c)) for c in extra]
        wall_min = "" if vals.get("wall min") is None else f"{vals['wall min']:.1f}"
        note = f"same config as {vals['same_as']}" if vals.get("same_as") else ""
        cells = [name, *ours, *theirs, *more, wall_min, note]
        lines.append("| " + " | ".join(cells) + " |")
        csv_rows.append(cells)
    footer = ["", "n/r: the paper's value is not recorded here (only Table I's DistinaNet row "
              "is); MIT in seconds per image. mAP and the distance columns follow the paper's "
              "protocol (test split, matched detections, TPs = their count). NMS-free MAE: "
              "the distance head on each test object's best-matching anchor; pinhole MAE: "
              "f * H_class / h_box on the same TPs. Both are ours, not the paper's."]
    md = out / table / f"{table}.md"
    md.parent.mkdir(parents=True, exist_ok=True)
    md.write_text("\n".join(header + lines + footer) + "\n")
    csv_path = out / table / f"{table}.csv"
    with csv_path.open("w", newline="") as f:
        csv.writer(f).writerows(csv_rows)
    return md, csv_path


def run_sweep(table: str, *, scale: str = "quick", data_root: str | None = None,
              out: str | Path = "runs/sweeps", extra: str | None = None,
              only: list[str] | None = None, epochs: int | None = None,
              log: Callable[[str], None] = print) -> Path:
    tables = load_tables()
    if table not in tables:
        raise SystemExit(f"unknown table {table!r}; choose one of {sorted(tables)}")
    if scale == "paper" and not data_root:
        raise SystemExit("--scale paper needs --data ROOT (the KITTI training folder)")
    spec = tables[table]
    base = spec["base"]()
    rows = list(spec["rows"]) + (load_extra_rows(extra) if extra else [])
    if only:
        rows = [r for r in rows if r[0] in only]
    out = Path(out)
    t0 = time.time()
    done = []
    for name, overrides, paper in rows:
        cfg = row_config(base, overrides, scale, data_root, epochs)
        cfg = config_lib.replace(cfg, name=f"{table}/{name}")
        log(f"[{table}] row {name}")
        workdir = _row_dir(out, table, name)
        same = find_same_config(out, config_key(cfg))
        if same is not None and same != workdir:  # trained already under another table
            log(f"  same config as {same.parent.name}/{same.name}: reusing its results")
            results = json.loads((same / "eval_test" / "results.json").read_text())
            vals = dict(_row_values(results), same_as=f"{same.parent.name}/{same.name}")
        else:
            vals = _row_values(run_row(cfg, workdir, log))
        done.append((name, vals, paper))
        write_table(table, spec, done, scale, out, time.time() - t0)  # progress on disk
    md, _ = write_table(table, spec, done, scale, out, time.time() - t0)
    log(md.read_text())
    return md


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m distinajax.sweep", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("table", help="table1 .. table5")
    p.add_argument("--data", default=None, help="KITTI root (needed for --scale paper)")
    p.add_argument("--scale", choices=("paper", "quick"), default="quick")
    p.add_argument("--out", default="runs/sweeps")
    p.add_argument("--extra", default=None, help="a .py file with get_rows() adding rows")
    p.add_argument("--rows", default=None, help="comma-separated subset of row names")
    p.add_argument("--epochs", type=int, default=None, help="override every row's epochs")
    args = p.parse_args(argv)
    from distinajax.cli import enable_compilation_cache

    enable_compilation_cache()
    if str(Path.cwd()) not in sys.path:  # lets "configs.experiments.x:fn" paths import
        sys.path.insert(0, str(Path.cwd()))
    run_sweep(args.table, scale=args.scale, data_root=args.data, out=args.out,
              extra=args.extra, only=args.rows.split(",") if args.rows else None,
              epochs=args.epochs)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
