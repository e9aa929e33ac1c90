"""Evaluation: VOC-style AP and distance errors (numpy), text tables and PNG plots.

The plot functions import matplotlib only when first used.
"""

from __future__ import annotations

from typing import Any

from distinajax.evaluation.metrics import (
    DISTANCE_METRICS,
    DetectionEvaluator,
    Detections,
    GroundTruth,
    average_precision,
    box_ioa,
    box_iou,
    distance_metrics,
    evaluate,
    format_table,
    match_image,
    precision_recall,
    voc_ap,
)

_PLOTS = ("plot_pr_curves", "plot_mae_by_distance", "plot_mae_by_level")

__all__ = [
    "DISTANCE_METRICS",
    "DetectionEvaluator",
    "Detections",
    "GroundTruth",
    "average_precision",
    "box_ioa",
    "box_iou",
    "distance_metrics",
    "evaluate",
    "format_table",
    "match_image",
    "precision_recall",
    "voc_ap",
    *_PLOTS,
]


def __getattr__(name: str) -> Any:
    if name in _PLOTS:
        from distinajax.evaluation import plots

        return getattr(plots, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
