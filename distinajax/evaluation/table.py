"""The text report of an evaluation result: the paper's summary row, a per-class table,
KITTI's difficulty levels beside them, and the model's distance errors beside the NMS-free
path and the pinhole prior."""

from __future__ import annotations

import math
from typing import Any


def _fmt(x: float | None, digits: int = 4) -> str:
    return "n/a" if x is None or not math.isfinite(x) else f"{x:.{digits}f}"


def _table(header: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    line = lambda r: "  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in
                               enumerate(zip(r, widths, strict=True)))  # fmt: skip
    sep = "  ".join("-" * w for w in widths)
    return "\n".join([line(header), sep, *[line(r) for r in rows]])


def format_table(results: dict[str, Any], mit_seconds: float | None = None) -> str:
    """The paper's summary row (mAP, MAE, MRE, RMSE, RMSLE, MIT), a per-class table and
    KITTI's difficulty levels (`format_difficulty_table`).

    MAE and RMSE are in metres, MRE and RMSLE unitless, MIT in seconds per image ("n/a" when
    not given). Undefined values print as "n/a".
    """
    pooled = results["distance"]["pooled"]
    summary = _table(
        ["mAP", "MAE", "MRE", "RMSE", "RMSLE", "MIT"],
        [[
            _fmt(results["mAP"]), _fmt(pooled["MAE"]), _fmt(pooled["MRE"]),
            _fmt(pooled["RMSE"]), _fmt(pooled["RMSLE"]),
            "n/a" if mit_seconds is None else f"{mit_seconds:.4f}",
        ]],
    )  # fmt: skip
    rows = [
        [name, _fmt(pc["AP"]), _fmt(pc["MAE"]), str(pc["num_tp"]), str(pc["num_gt"])]
        for name, pc in results["per_class"].items()
    ]
    per_class = _table(["class", "AP", "MAE", "TPs", "GT"], rows)
    notes = ""
    if results.get("classes_without_gt"):
        notes = "\nleft out of mAP (no GT): " + ", ".join(results["classes_without_gt"])
    if results.get("distance_note"):  # e.g. a RetinaNet: no distance output at all
        notes += f"\ndistance metrics {results['distance_note']}"
    difficulty = format_difficulty_table(results)
    calibration = format_calibration(results)
    return (f"{summary}\n\n{per_class}{notes}" + (f"\n\n{difficulty}" if difficulty else "")
            + (f"\n\n{calibration}" if calibration else ""))


def format_calibration(results: dict[str, Any]) -> str:
    """The distance sigmas' calibration on the matched objects: coverage of the central
    50 % and 90 % intervals (nominal beside), Spearman(sigma, |error|), mean and median sigma.
    "" for a result without ``calibration`` (a model without distance uncertainty)."""
    cal = results.get("calibration")
    if not cal:
        return ""
    cov = cal["coverage"]
    row = [cal["distribution"], _fmt(cov.get("50"), 3), _fmt(cov.get("90"), 3),
           _fmt(cal.get("spearman"), 3), _fmt(cal.get("mean_sigma"), 2),
           _fmt(cal.get("median_sigma"), 2), str(cal["count"])]
    header = ["distance sigma", "in 50% int.", "in 90% int.", "Spearman(sigma,|err|)",
              "mean sigma", "median sigma", "TPs"]
    return (_table(header, [row]) + "\nshare of matched objects whose |error| lies inside "
            "the predicted central interval (calibrated: 0.500 / 0.900); sigma in metres")


def format_difficulty_table(results: dict[str, Any]) -> str:
    """KITTI's easy / moderate / hard beside the paper protocol ("all"): one row each with
    mAP, the distance metrics on its TPs, TPs and GTs, then AP per class and level.

    "" for a result without a ``difficulty`` entry (one computed before levels existed);
    one line with the reason when the levels are not available.
    """
    info = results.get("difficulty")
    if not info:
        return ""
    if not info.get("available"):
        return f"KITTI difficulty levels: n/a ({info.get('note')})"
    levels = info["levels"]
    protocols = [("all (paper)", results), *levels.items()]
    rows = []
    for name, r in protocols:
        pooled = r["distance"]["pooled"]
        rows.append([
            name, _fmt(r["mAP"]), _fmt(pooled["MAE"]), _fmt(pooled["MRE"]), _fmt(pooled["RMSE"]),
            _fmt(pooled["RMSLE"]), str(r["num_tp"]), str(r["num_gt"]),
            str(r.get("num_gt_outside", 0)),
        ])  # fmt: skip
    header = ["KITTI level", "mAP", "MAE", "MRE", "RMSE", "RMSLE", "TPs", "GT", "GT ignored"]
    by_level = _table(header, rows)
    names = list(results["per_class"])
    ap_rows = [[c, *(_fmt(r["AP"][c]) for _, r in protocols)] for c in names]
    per_class = _table(["class", *(name for name, _ in protocols)], ap_rows)
    join = lambda key, spec: "/".join(format(v[key], spec) for v in levels.values())  # noqa: E731
    rule = (f"{'/'.join(levels)}: min box height {join('min_height', 'g')} px (original "
            f"image), max occlusion {join('max_occlusion', 'd')}, max truncation "
            f"{join('max_truncation', '.2f')};\nGTs outside a level, and detections lower than "
            "its min height that match no GT, are neither TP nor FP for it")  # fmt: skip
    return f"{by_level}\n{rule}\n\nAP by KITTI level\n{per_class}"


def _fmt_short(x: float | None, spec: str = ".3f") -> str:
    return "n/a" if x is None else format(x, spec)


def format_distance_comparison(results: dict[str, Any]) -> str:
    """The model's pooled distance metrics next to the NMS-free path and the pinhole prior."""
    rows = [("model (paper protocol, matched TPs)", results["distance"]["pooled"])]
    if results.get("pinhole_baseline"):
        rows.append(("pinhole f*H/h (same TPs)", results["pinhole_baseline"]["distance"]["pooled"]))
    nf = results.get("nms_free")
    if nf:
        rows.append(("NMS-free (best assigned anchor per GT)", nf))
    lines = ["", f"{'distance metrics':40s} {'MAE':>7s} {'RMSE':>7s} {'MRE':>7s} {'RMSLE':>7s} "
             f"{'d<1.25':>7s} {'count':>7s}"]
    for name, m in rows:
        lines.append(f"{name:40s} {_fmt_short(m.get('MAE')):>7s} {_fmt_short(m.get('RMSE')):>7s} "
                     f"{_fmt_short(m.get('MRE')):>7s} {_fmt_short(m.get('RMSLE')):>7s} "
                     f"{_fmt_short(m.get('delta1')):>7s} {_fmt_short(m.get('count'), '.0f'):>7s}")
    t = results.get("timing")
    if t:
        dev = t["platform"] if t["device"] == t["platform"] else f"{t['platform']} {t['device']}"
        lines.append(f"inference {t['mean_seconds_per_image'] * 1000:.1f} ms/image "
                     f"(batch {t['batch_size']}, {dev}; {t['what']})")
    return "\n".join(lines)
