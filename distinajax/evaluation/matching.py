"""Matching one image's detections to its ground truth (the paper protocol's VOC rule).

Not the training-time anchor matcher (`distinajax.matching`), though both apply the same
DontCare rule (intersection over the box's own area >= `DONTCARE_IOF_THRESHOLD`).

* Per class, detections in descending score order (stable: ties keep their input order) each
  look only at the ground truth (GT) of their class and take the GT of maximum IoU (first one
  on a tie), matched or not. IoU >= ``iou_threshold`` and that GT unmatched: true positive
  (TP), the GT becomes matched; that GT already matched: a duplicate, i.e. a false positive
  (FP), even if another unmatched GT overlaps enough. Below the threshold: FP. Areas are
  (x2 - x1) * (y2 - y1), without VOC's "+1 pixel".
* A detection that is not a TP and whose overlap with some ignore region is >=
  ``ignore_threshold`` is IGNORED (neither TP nor FP). The overlap is, by default
  (``ignore_criterion="iof"``), the intersection over the *detection's own area*, as the KITTI
  devkit does: DontCare regions usually cover a whole group of far objects, so a single
  detection inside one has a small IoU with it. ``ignore_criterion="iou"`` uses plain IoU.
"""

from __future__ import annotations

import numpy as np

from distinajax.boxes import pairwise_ioa_np, pairwise_iou_np
from distinajax.evaluation.detections import as_boxes
from distinajax.matching import DONTCARE_IOF_THRESHOLD


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of every pair. a: [N, 4], b: [M, 4] x1y1x2y2 (float32, as detections are stored)
    -> [N, M] float64 (0 where the union is empty)."""
    return pairwise_iou_np(as_boxes(a), as_boxes(b))


def box_ioa(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Intersection over the area of the *first* box. a: [N, 4], b: [M, 4] -> [N, M]."""
    return pairwise_ioa_np(as_boxes(a), as_boxes(b))


# Per-detection match status.
FP, TP, IGNORED = 0, 1, 2


def match_image(
    det_boxes: np.ndarray,
    det_scores: np.ndarray,
    det_labels: np.ndarray,
    gt_boxes: np.ndarray,
    gt_labels: np.ndarray,
    ignore_boxes: np.ndarray | None = None,
    iou_threshold: float = 0.5,
    ignore_threshold: float = DONTCARE_IOF_THRESHOLD,
    ignore_criterion: str = "iof",
) -> tuple[np.ndarray, np.ndarray]:
    """Match one image's detections to its GT with the VOC rule (see the module docstring).

    det_boxes [N, 4], det_scores [N], det_labels [N]; gt_boxes [M, 4], gt_labels [M];
    ignore_boxes [D, 4].
    Returns ``status`` [N] int (FP=0, TP=1, IGNORED=2) and ``gt_index`` [N] int (the matched GT
    of a TP, -1 otherwise), both in the detections' original order.
    """
    if ignore_criterion not in ("iof", "iou"):
        raise ValueError(f"ignore_criterion must be 'iof' or 'iou', got {ignore_criterion!r}")
    det_boxes, gt_boxes = as_boxes(det_boxes), as_boxes(gt_boxes)
    n = det_boxes.shape[0]
    det_scores = np.asarray(det_scores).reshape(-1)
    det_labels = np.asarray(det_labels).reshape(-1)
    gt_labels = np.asarray(gt_labels).reshape(-1)
    status = np.full((n,), FP, np.int64)
    gt_index = np.full((n,), -1, np.int64)
    for c in np.unique(det_labels):
        d_idx = np.flatnonzero(det_labels == c)
        # Stable descending sort: equal scores keep their input order.
        d_idx = d_idx[np.argsort(-det_scores[d_idx], kind="stable")]
        g_idx = np.flatnonzero(gt_labels == c)
        if g_idx.size == 0:
            continue
        ious = pairwise_iou_np(det_boxes[d_idx], gt_boxes[g_idx])
        matched = np.zeros(g_idx.size, bool)
        for row, di in enumerate(d_idx):
            j = int(np.argmax(ious[row]))  # VOC: the max-IoU GT only, matched or not
            if ious[row, j] >= iou_threshold and not matched[j]:
                matched[j] = True
                status[di] = TP
                gt_index[di] = g_idx[j]
    ignore_boxes = as_boxes([] if ignore_boxes is None else ignore_boxes)
    not_tp = np.flatnonzero(status != TP)
    if ignore_boxes.shape[0] and not_tp.size:
        overlap_fn = pairwise_ioa_np if ignore_criterion == "iof" else pairwise_iou_np
        overlap = overlap_fn(det_boxes[not_tp], ignore_boxes).max(axis=1)
        status[not_tp[overlap >= ignore_threshold]] = IGNORED
    return status, gt_index
