"""Average precision: the precision-recall curve of a ranked list and VOC's all-point AP.

AP is VOC's all-point interpolated AP: precision is made monotone (running maximum from the
right) and the area under that step curve is summed over every recall change. A class
without GT has AP ``None`` (undefined), one with GT and no (kept) detections AP 0.
"""

from __future__ import annotations

import numpy as np


def voc_ap(recall: np.ndarray, precision: np.ndarray) -> float:
    """VOC all-point interpolated AP.

    recall [K], precision [K]: the values after each ranked detection (recall non-decreasing).
    The precision envelope p_interp(r) = max_{r' >= r} p(r') is integrated as a step function
    over every point where recall changes. K = 0 gives 0.
    """
    mrec = np.concatenate([[0.0], np.asarray(recall, np.float64), [1.0]])
    mpre = np.concatenate([[0.0], np.asarray(precision, np.float64), [0.0]])
    mpre = np.maximum.accumulate(mpre[::-1])[::-1]  # running max from the right
    steps = np.flatnonzero(mrec[1:] != mrec[:-1])
    return float(np.sum((mrec[steps + 1] - mrec[steps]) * mpre[steps + 1]))


def precision_recall(
    scores: np.ndarray, is_tp: np.ndarray, num_gt: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rank detections and build the PR curve.

    scores [K], is_tp [K] bool (ignored detections already removed), num_gt >= 0.
    Returns ``precision`` [K], ``recall`` [K] (all NaN when num_gt == 0) and ``order`` [K], the
    stable descending-score ranking used.
    """
    scores = np.asarray(scores, np.float64).reshape(-1)
    is_tp = np.asarray(is_tp, bool).reshape(-1)
    order = np.argsort(-scores, kind="stable")
    tp_cum = np.cumsum(is_tp[order]).astype(np.float64)
    ranks = np.arange(1, scores.size + 1, dtype=np.float64)
    precision = tp_cum / ranks
    recall = tp_cum / num_gt if num_gt > 0 else np.full_like(tp_cum, np.nan)
    return precision, recall, order


def average_precision(scores: np.ndarray, is_tp: np.ndarray, num_gt: int) -> float | None:
    """AP of one class: scores [K], is_tp [K] bool. ``None`` when num_gt == 0 (undefined)."""
    if num_gt <= 0:
        return None
    precision, recall, _ = precision_recall(scores, is_tp, num_gt)
    return voc_ap(recall, precision)
