"""Rerun a table of the paper: `python -m distinajax.sweep TABLE [--scale paper|quick] ...`.

Each row is trained and evaluated (paper protocol, test split) in OUT/TABLE/ROW; a row whose
results exist is skipped and an interrupted row resumes from its checkpoint, so the sweep
survives a crash. The table is written as Markdown and CSV in the paper's columns, each
metric of ours beside the paper's published value (configs/experiments/tables.py).
`--render CSV` re-renders a table written before (e.g. docs/results/table4.csv) with the
current paper values and layout, without training.

`--scale quick` shrinks every row the same way (generated data, small canvas, ResNet-18,
narrow heads, short schedule); the shrink is printed in the table's header.
"""

from __future__ import annotations

import csv
import functools
import hashlib
import importlib.util
import json
import re
import time
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any

from distinajax import config as config_lib
from distinajax.config import Config
from distinajax.files import atomic_write, atomic_write_text
from distinajax.runs.run_folder import RunFolder
from distinajax.runtime import FORMER_CONFIG_FIELDS, RuntimeOptions

# Config fields added after sweep tables were written, with the value every earlier row had:
# left out of a row's key at that value, so earlier rows keep their keys.
LATER_FIELDS = {"data.synthetic_mix": "kitti", "model.distance_output_scale": 1.0,
                "model.distance_level_factor": 1.0, "model.backbone_width": 64,
                "model.distance_position": "none", "anchors.ignore_iof": 0.5}

COLUMNS = ("mAP", "MAE", "MRE", "RMSE", "RMSLE")

# The one shrink applied to every row at --scale quick (on top of the row's own change).
QUICK_SHRINK: dict[str, dict[str, Any]] = {
    "model": {"depth": 18, "norm": "group", "zero_init_residual": True, "fpn_channels": 64,
              "head_channels": 64, "head_convs": 2, "distance_bias_init": 25.0,
              "conv_impl": "xla",  # measured no faster with matmul_wgrad at this size
              "backbone_weights": ""},  # from scratch: no download, group norm
    "anchors": {"size_factor": 3.0},
    "data": {"dataset": "synthetic", "cache_dir": "cache/synthetic_sweep",
             "synthetic_frames": 300, "min_side": 128, "max_side": 416, "canvas": (128, 416),
             "max_boxes": 24, "workers": 0},
    "optim": {"learning_rate": 1e-3, "schedule": "cosine", "warmup_steps": 30},
    "train": {"batch_size": 4, "epochs": 6, "patience": 3, "log_every": 10,
              "progress": False},
    "eval": {"batch_size": 4},
}


@functools.cache
def _tables_module() -> ModuleType:
    return importlib.import_module("distinajax.configs.experiments.tables")


def load_tables() -> dict[str, dict]:
    """configs/experiments/tables.py's TABLES: {table: {title, base, rows, ...}}."""
    return _tables_module().TABLES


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
    """The row's config: base, then (quick) the shrink, then --data as train.py reads it
    (config.with_data_root: a KITTI root, or a .csv file), then the row's own change."""
    cfg = config_lib.replace(base, **QUICK_SHRINK) if scale == "quick" else base
    if data_root:
        cfg = config_lib.with_data_root(cfg, data_root)
    changes = _merge({"train": {"epochs": epochs}} if epochs else {}, overrides)
    return config_lib.replace(cfg, **changes)


def _row_dir(out: Path, table: str, row: str) -> Path:
    safe = "".join(c if c.isalnum() or c in "-_.=+" else "_" for c in row)
    return out / table / safe


def config_key(cfg: Config) -> str:
    """A row's identity: its whole config but the name (rows of different tables that train
    the same thing, e.g. the ablation base, share a key)."""
    data = config_lib.to_dict(cfg)
    data.pop("name", None)
    # the fields that left the config for distinajax.runtime, at the values every row had
    # (auto): the keys of rows written before stay theirs
    for path in FORMER_CONFIG_FIELDS:
        section, key = path.split(".")
        data[section][key] = "auto"
    # fields added later, at the value every earlier row had: not in the key
    for path, value in LATER_FIELDS.items():
        section, key = path.split(".")
        if data[section].get(key) == value:
            del data[section][key]
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:16]


def find_same_config(out: Path, key: str) -> Path | None:
    """A finished row anywhere under `out` with this config key."""
    for f in sorted(out.glob("*/*/row_key.txt")):
        if f.read_text().strip() == key and RunFolder(f.parent).eval_results("test").exists():
            return f.parent
    return None


def run_row(cfg: Config, workdir: Path, log: Callable[[str], None],
            runtime: RuntimeOptions | None = None) -> dict:
    from distinajax.evaluation.runner import evaluate_run
    from distinajax.training.loop import train_and_evaluate

    results_file = RunFolder(workdir).eval_results("test")
    key, key_file = config_key(cfg), workdir / "row_key.txt"
    old = key_file.read_text().strip() if key_file.exists() else key
    if old != key:
        # The row's folder holds a run of another config (other --epochs or --scale, an
        # edited row): reusing or resuming it would report that run under this config.
        # Moved aside whole, so nothing is lost and find_same_config still finds it.
        aside = workdir.with_name(f"{workdir.name}.{old}")
        n = 1
        while aside.exists():
            aside, n = workdir.with_name(f"{workdir.name}.{old}.{n}"), n + 1
        workdir.rename(aside)
        log(f"  {workdir.name}: its folder held a run of another config (key {old}); "
            f"moved it to {aside}, training this config anew")
    workdir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(key_file, key + "\n")
    if results_file.exists():
        log(f"  {workdir.name}: done before, reusing {results_file}")
        return json.loads(results_file.read_text())
    t0 = time.time()
    resume = RunFolder(workdir).checkpoints.exists()
    train_and_evaluate(cfg, workdir, resume=resume, log=log, runtime=runtime)
    results = evaluate_run(workdir, checkpoint="best", split="test", log=log, runtime=runtime)
    results["wall_seconds"] = time.time() - t0
    atomic_write_text(results_file, json.dumps(
        {k: v for k, v in results.items() if k != "pr_curves"}, indent=2) + "\n")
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


MISSING_PAPER = "–"  # Markdown cell of a value the paper does not give (empty in the CSV)
EXTRA = ("NMS-free MAE", "pinhole MAE")  # ours only, not in the paper


def table_columns(spec: dict) -> list[str]:
    """The CSV/Markdown header: each metric of ours followed by the paper's, then ours only."""
    cols = list(COLUMNS) + (["MIT"] if spec.get("mit") else [])
    paired = [name for c in cols for name in (c, f"paper {c}")]
    return ["row", *paired, "TPs", *EXTRA, "wall min", "note"]


def _row_cells(name: str, vals: dict, paper: dict | None, spec: dict) -> list[str]:
    """One row's cells in `table_columns` order; paper values missing -> ""."""
    cols = list(COLUMNS) + (["MIT"] if spec.get("mit") else [])
    paired = [cell for c in cols for cell in (_fmt(vals.get(c)), _fmt((paper or {}).get(c)))]
    tps = "" if vals.get("TPs") is None else f"{vals['TPs']:.0f}"
    wall_min = "" if vals.get("wall min") is None else f"{vals['wall min']:.1f}"
    notes = []
    if vals.get("same_as"):
        notes.append(f"same config as {vals['same_as']}")
    if paper and paper.get("row") not in (None, name):
        notes.append(f"paper row: {paper['row']}")
    return [name, *paired, tps, *[_fmt(vals.get(c)) for c in EXTRA], wall_min,
            "; ".join(notes)]


def _md_row(cells: list[str], header: list[str]) -> str:
    shown = [MISSING_PAPER if h.startswith("paper ") and not c else c
             for h, c in zip(header, cells, strict=True)]
    return "| " + " | ".join(shown) + " |"


def render_header(spec: dict, scale: str, wall: float | None) -> list[str]:
    """Title, the shrink (quick scale) and the total wall time, as Markdown lines."""
    header = [f"# {spec['title']} (`--scale {scale}`)", ""]
    if scale == "quick":
        shrink = "; ".join(f"{s}: " + ", ".join(f"{k}={v}" for k, v in d.items())
                           for s, d in QUICK_SHRINK.items())
        header += [f"**Shrunk setting, not the paper's**: {shrink}.", ""]
    return header + [f"Total wall time: {wall / 60:.1f} min." if wall is not None
                     else "Total wall time: not recorded.", ""]


def render_table(spec: dict, rows: list[tuple[str, dict, dict | None]], scale: str,
                 wall: float | None, header: list[str] | None = None,
                 ) -> tuple[str, list[list[str]]]:
    """-> (Markdown text, CSV rows with the header first). rows: (name, our values, paper).

    Our values are `_row_values`' keys (and `same_as`); the paper's are a `PAPER` entry of
    configs/experiments/tables.py (None: the paper has no such row). `header`: Markdown
    lines to print above the table instead of `render_header`'s.
    """
    header_cols = table_columns(spec)
    header = list(header) if header is not None else render_header(spec, scale, wall)
    lines = ["| " + " | ".join(header_cols) + " |", "|" + "---|" * len(header_cols)]
    csv_rows = [header_cols]
    for name, vals, paper in rows:
        cells = _row_cells(name, vals, paper, spec)
        lines.append(_md_row(cells, header_cols))
        csv_rows.append(cells)
    source = _tables_module().PAPER_SOURCE
    footer = ["", f"paper X: the published value ({source}; copied into "
              "configs/experiments/tables.py), beside ours; "
              f"{MISSING_PAPER}: the paper gives none (or has no such row)."]
    if scale == "quick":
        footer[-1] += (" Ours are at the shrunk setting above: compare trends across rows, "
                       "not values with the paper's.")
    if spec.get("footnote"):
        footer[-1] += " " + spec["footnote"]
    footer[-1] += (" MIT in seconds per image (ours blank where the run did not record it). "
                   "mAP and the distance columns follow the paper's protocol (test split, "
                   "matched detections, TPs = their count). "
                   "NMS-free MAE: the distance head on each test object's best-matching "
                   "anchor; pinhole MAE: f * H_class / h_box on the same TPs. Both are ours, "
                   "not the paper's.")
    others = spec.get("paper_only") or []
    if others:
        cols = list(COLUMNS) + (["MIT"] if spec.get("mit") else [])
        footer += ["", "The paper's other rows of this table (other methods, not rerun here):",
                   "", "| paper row | " + " | ".join(cols) + " |", "|" + "---|" * (len(cols) + 1)]
        footer += ["| " + " | ".join([p["row"]] + [_fmt(p.get(c)) or MISSING_PAPER
                                                    for c in cols]) + " |" for p in others]
    return "\n".join(header + lines + footer) + "\n", csv_rows


def write_rendered(md_text: str, csv_rows: list[list[str]], md: Path, csv_path: Path) -> None:
    md.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(md, md_text)
    with atomic_write(csv_path, "w", newline="") as f:
        csv.writer(f).writerows(csv_rows)


def write_table(table: str, spec: dict, rows: list[tuple[str, dict, dict | None]],
                scale: str, out: Path, wall: float) -> tuple[Path, Path]:
    md, csv_path = out / table / f"{table}.md", out / table / f"{table}.csv"
    write_rendered(*render_table(spec, rows, scale, wall), md, csv_path)
    return md, csv_path


def _number(text: str, where: str) -> float | None:
    if text.strip() in ("", "n/r", MISSING_PAPER):
        return None
    try:
        return float(text)
    except ValueError:
        raise ValueError(f"{where}: {text!r} is not a number; fix the cell or re-run the "
                         "sweep") from None


def _recorded_header(md: Path) -> list[str] | None:
    """The lines above the table of an earlier rendering (title, the shrink as it was then,
    the total wall time), or None when there is no such Markdown file."""
    if not md.exists():
        return None
    lines = md.read_text().splitlines()
    end = next((i for i, line in enumerate(lines) if line.startswith("| row |")), None)
    return lines[:end] if end else None


def render_from_csv(table: str, csv_path: str | Path, *, scale: str = "quick",
                    extra: str | None = None) -> Path:
    """Re-renders a table the sweep wrote (CSV, any earlier column layout) with the current
    paper values and layout, without training: our numbers come from the CSV's own columns,
    the paper's from configs/experiments/tables.py. Rewrites CSV and the Markdown beside it
    (same stem), keeping the header that Markdown recorded (the shrink as it was when the
    rows ran, the total wall time). Returns the Markdown."""
    tables = load_tables()
    if table not in tables:
        raise SystemExit(f"unknown table {table!r}; choose one of {sorted(tables)}")
    spec = tables[table]
    known = {r[0]: r[2] for r in list(spec["rows"]) + (load_extra_rows(extra) if extra else [])}
    csv_path = Path(csv_path)
    with csv_path.open(newline="") as f:
        reader = csv.DictReader(f)
        records = list(reader)
    if "row" not in (reader.fieldnames or []):
        raise ValueError(f"{csv_path}:1: no 'row' column: not a table written by the sweep")
    rows = []
    for line, rec in enumerate(records, start=2):  # line 1 is the header
        name = rec.get("row") or ""
        if name not in known:
            raise ValueError(f"{csv_path}:{line}: row {name!r} is not a row of {table}; pass "
                             "--extra FILE with the file that defined it")
        where = f"{csv_path}:{line}"
        vals: dict[str, Any] = {c: _number(rec.get(c) or "", f"{where}: {c}")
                                for c in (*COLUMNS, "MIT", "TPs", *EXTRA, "wall min")}
        note = rec.get("note") or ""
        same = re.search(r"same config as ([^;]+)", note)
        vals["same_as"] = same.group(1).strip() if same else None
        rows.append((name, vals, known[name]))
    md = csv_path.with_suffix(".md")
    text, csv_rows = render_table(spec, rows, scale, None, header=_recorded_header(md))
    write_rendered(text, csv_rows, md, csv_path)
    return md


def run_sweep(table: str, *, scale: str = "quick", data_root: str | None = None,
              out: str | Path = "runs/sweeps", extra: str | None = None,
              only: list[str] | None = None, epochs: int | None = None,
              log: Callable[[str], None] = print,
              runtime: RuntimeOptions | None = None) -> Path:
    """Trains and evaluates the rows of `table` (those named in `only`) under `out`,
    writing the table after each row; -> its Markdown file. runtime: how the rows' programs
    compile (default: the environment's, `RuntimeOptions.from_env`)."""
    tables = load_tables()
    if table not in tables:
        raise SystemExit(f"unknown table {table!r}; choose one of {sorted(tables)}")
    if scale == "paper" and not data_root:
        raise SystemExit("--scale paper needs --data ROOT (the KITTI training folder)")
    spec = tables[table]
    base = spec["base"]()
    rows = list(spec["rows"]) + (load_extra_rows(extra) if extra else [])
    if only:
        unknown = sorted(set(only) - {r[0] for r in rows})
        if unknown:
            raise SystemExit(f"--rows: {', '.join(unknown)} not in {table}; its rows are "
                             f"{', '.join(r[0] for r in rows)} (add rows with --extra FILE)")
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
            results = json.loads(RunFolder(same).eval_results("test").read_text())
            vals = dict(_row_values(results), same_as=f"{same.parent.name}/{same.name}")
        else:
            vals = _row_values(run_row(cfg, workdir, log, runtime))
        done.append((name, vals, paper))
        write_table(table, spec, done, scale, out, time.time() - t0)  # progress on disk
    md, _ = write_table(table, spec, done, scale, out, time.time() - t0)
    log(md.read_text())
    return md
