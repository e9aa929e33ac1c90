"""PNG plots of a ``DetectionEvaluator.compute()`` result.

Figures are drawn on matplotlib's Agg canvas directly (no pyplot), so nothing touches the global
backend or needs a display, and no figure is left open.
"""

from __future__ import annotations

import os
from typing import Any

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from distinajax.files import atomic_write

_DPI = 120


def _save(fig: Figure, path: str | os.PathLike[str]) -> str:
    path = os.fspath(path)
    parent = os.path.dirname(path)
    if parent:
        os.makedirs(parent, exist_ok=True)
    FigureCanvasAgg(fig)
    with atomic_write(path, "wb") as f:  # a kill or a full disk never leaves half a PNG
        fig.savefig(f, dpi=_DPI, format="png")
    return path


def _mae_bars(ax: Any, labels: list[str], maes: list[float | None], counts: list[int]) -> None:
    """Bars of MAE with the TP count on top; bins without TPs get an 'n=0' mark at 0."""
    x = list(range(len(labels)))
    heights = [0.0 if m is None else m for m in maes]
    bars = ax.bar(x, heights, color="tab:blue", edgecolor="black", linewidth=0.5)
    top = max(heights, default=0.0) or 1.0
    for bar, m, n in zip(bars, maes, counts, strict=True):
        text = f"n={n}" if m is None else f"{m:.2f}\nn={n}"
        ax.annotate(text, (bar.get_x() + bar.get_width() / 2, bar.get_height() + 0.01 * top),
                    ha="center", va="bottom", fontsize=7)  # fmt: skip
    ax.set_xticks(x)
    ax.set_xticklabels(labels, rotation=45 if len(labels) > 8 else 0, ha="center", fontsize=8)
    ax.set_ylim(0, top * 1.25)
    ax.set_ylabel("MAE (m)")
    ax.grid(axis="y", alpha=0.3)


def plot_pr_curves(results: dict[str, Any], path: str | os.PathLike[str]) -> str:
    """Precision-recall curve (raw and VOC envelope) of each class with GT. Needs
    ``results['pr_curves']`` (``compute(include_curves=True)``). Returns the path written."""
    if "pr_curves" not in results:
        raise ValueError("results have no 'pr_curves'; use compute(include_curves=True)")
    fig = Figure(figsize=(6.4, 5.0))
    ax = fig.add_subplot()
    colors = [f"C{i}" for i in range(10)]
    drawn = 0
    for i, (name, curve) in enumerate(results["pr_curves"].items()):
        ap = results["AP"].get(name)
        if ap is None:
            continue  # no GT: recall undefined
        rec, prec = list(curve["recall"]), list(curve["precision"])
        color = colors[i % len(colors)]
        label = f"{name} (AP {ap:.3f})"
        if not rec:
            ax.plot([], [], color=color, label=label + ", no detections")
            drawn += 1
            continue
        env = prec[:]
        for k in range(len(env) - 2, -1, -1):  # running max from the right, as in VOC AP
            env[k] = max(env[k], env[k + 1])
        ax.plot(rec, prec, color=color, alpha=0.35, linewidth=1)
        # "pre" steps from recall 0: the area under the drawn envelope is exactly the VOC AP.
        ax.step([0.0, *rec], [env[0], *env], where="pre", color=color, linewidth=1.8,
                label=label)  # fmt: skip
        drawn += 1
    m_ap = results.get("mAP")
    title = "Precision-recall" + ("" if m_ap is None else f" (mAP {m_ap:.3f})")
    ax.set_title(title)
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.set_xlim(0, 1.0)
    ax.set_ylim(0, 1.05)
    ax.grid(alpha=0.3)
    if drawn:
        ax.legend(loc="lower left", fontsize=8)
    else:
        ax.text(0.5, 0.5, "no class has ground truth", ha="center", transform=ax.transAxes)
    fig.tight_layout()
    return _save(fig, path)


def plot_mae_by_distance(results: dict[str, Any], path: str | os.PathLike[str]) -> str:
    """MAE of the TPs per GT-distance bin, with each bin's TP count. Returns the path."""
    rows = results["by_distance_bin"]
    fig = Figure(figsize=(max(6.4, 0.45 * len(rows) + 2), 4.4))
    ax = fig.add_subplot()
    labels = [f"{r['lo']:g}-{r['hi']:g}" for r in rows]
    _mae_bars(ax, labels, [r["MAE"] for r in rows], [r["count"] for r in rows])
    ax.set_xlabel("ground-truth distance (m)")
    ax.set_title("Distance MAE by ground-truth distance")
    if not rows:
        ax.text(0.5, 0.5, "no ground truth", ha="center", transform=ax.transAxes)
    fig.tight_layout()
    return _save(fig, path)


def plot_mae_by_level(results: dict[str, Any], path: str | os.PathLike[str]) -> str:
    """MAE of the TPs per FPN level of the detection (the paper's Fig. 5). The 'unknown'
    column is drawn only when it holds TPs. Returns the path."""
    by_level = results["by_level"]
    keys = [k for k in by_level if k != "unknown" or by_level[k]["num_tp"] > 0]
    fig = Figure(figsize=(6.4, 4.4))
    ax = fig.add_subplot()
    labels = [k if k == "unknown" else f"P{k}" for k in keys]
    _mae_bars(ax, labels, [by_level[k]["MAE"] for k in keys],
              [by_level[k]["count"] for k in keys])  # fmt: skip
    ax.set_xlabel("FPN level of the detection")
    ax.set_title("Distance MAE by FPN level")
    fig.tight_layout()
    return _save(fig, path)


def plot_reliability(results: dict[str, Any], path: str | os.PathLike[str]) -> str:
    """Reliability of the predicted distance sigmas: nominal coverage of the central
    interval (0.1..0.9) against the share of matched objects inside it, with the diagonal
    of a calibrated model. Needs ``results['calibration']`` (an evaluator with
    ``distance_uncertainty``). Returns the path written."""
    cal = results.get("calibration")
    if not cal:
        raise ValueError("results have no 'calibration'; evaluate a model with "
                         "model.distance_uncertainty=laplace|gaussian")
    rel = cal["reliability"]
    fig = Figure(figsize=(4.8, 4.8))
    ax = fig.add_subplot()
    ax.plot([0, 1], [0, 1], color="grey", linestyle="--", linewidth=1, label="calibrated")
    pairs = [(n, o) for n, o in zip(rel["nominal"], rel["observed"], strict=True)
             if o is not None]
    if pairs:
        ax.plot([n for n, _ in pairs], [o for _, o in pairs], marker="o", color="tab:blue",
                label=f"{cal['distribution']} (n={cal['count']})")
    else:
        ax.text(0.5, 0.5, "no matched objects with a sigma", ha="center",
                transform=ax.transAxes)
    rho = cal.get("spearman")
    ax.set_title("Distance interval coverage" + ("" if rho is None else
                                                 f" (Spearman sigma-|err| {rho:.2f})"))
    ax.set_xlabel("nominal coverage of the central interval")
    ax.set_ylabel("observed share of matched objects inside")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    return _save(fig, path)
