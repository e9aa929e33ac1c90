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

KITTI's difficulty levels (``KITTI_LEVELS``, reported beside the paper protocol, whose
numbers they leave unchanged). The KITTI object devkit (``evaluate_object.cpp``:
``cleanData`` and ``computeStatistics``) evaluates each class at three levels:

* easy: box height >= 40 px, occlusion <= 0, truncation <= 0.15; moderate: >= 25 px, <= 1,
  <= 0.30; hard: >= 25 px, <= 2, <= 0.50. Heights are y2 - y1 of the label's box in pixels
  of the original image; the levels are nested (an easy object is also moderate and hard),
  and KITTI's occlusion 3 ("unknown") is in none.
* A GT outside the level is IGNORED for it: it does not count in the recall denominator,
  and a detection assigned to it is neither TP nor FP.
* A detection whose box is lower than the level's minimum height is never an FP: not
  assigned, it is ignored; assigned to a GT, the pair counts as neither TP nor FN (for each
  GT a detection of sufficient height is preferred). The devkit truncates the detection's
  height to an integer first, which with integer minimum heights compares the same.
* Detections not assigned to any GT that lie in a DontCare region are neither TP nor FP.

Here the assignment is the paper protocol's own (the VOC rule above, done once, with every
GT of the class matchable, ignored or not, as in the devkit), and each level only relabels
it (``level_status``): a TP whose GT is outside the level -> IGNORED; a plain FP or
duplicate lower than the minimum height -> IGNORED; DontCare as above. So AP, the ranking
and the distance metrics (on the TPs that remain) are computed exactly as for the paper
protocol, on a subset. Where this differs from the devkit, on purpose:

* Matching: the devkit goes GT by GT and takes the detection of largest overlap (preferring
  one that is not too small), re-running the matching at each of its score thresholds; here
  detections go in score order and take their max-IoU GT (VOC), once.
* IoU: the devkit needs IoU > 0.7 for Car (> 0.5 for Pedestrian and Cyclist); here
  IoU >= ``iou_threshold`` (the paper's 0.5) for every class.
* AP: the devkit samples precision at 11 (until 2019) or 40 recall points; here VOC's
  all-point AP, as the paper protocol.
* A detection below the minimum height that is assigned to a GT of the level is a TP here;
  the devkit drops that pair (neither TP nor FN) when no detection of sufficient height
  overlaps the GT.
* Neighbouring classes: the devkit ignores Van GTs when it evaluates Car (and
  Person_sitting for Pedestrian), and evaluates only Car, Pedestrian and Cyclist; here every
  class is its own, as in the paper protocol.
* DontCare: intersection over the detection's area >= ``ignore_threshold`` (0.5), where the
  devkit uses > the class's IoU threshold (0.7 for Car).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from distinajax.boxes import pairwise_ioa_np, pairwise_iou_np
from distinajax.inference.detections import as_boxes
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


@dataclasses.dataclass(frozen=True)
class DifficultyLevel:
    """One KITTI difficulty level: the GTs it evaluates (see the module docstring)."""

    name: str
    min_height: float  # pixels of the original image, box y2 - y1
    max_occlusion: int  # KITTI's occlusion level 0..3
    max_truncation: float  # 0..1

    def as_dict(self) -> dict[str, float | int | str]:
        return dataclasses.asdict(self)


KITTI_LEVELS = (
    DifficultyLevel("easy", 40.0, 0, 0.15),
    DifficultyLevel("moderate", 25.0, 1, 0.30),
    DifficultyLevel("hard", 25.0, 2, 0.50),
)


def gt_in_level(
    heights: np.ndarray, truncation: np.ndarray, occlusion: np.ndarray, level: DifficultyLevel
) -> np.ndarray:
    """Which GTs the level evaluates: heights [M] px, truncation [M], occlusion [M] -> [M] bool.

    Inclusive bounds, as the devkit (it ignores a GT when occlusion > max, truncation > max or
    height < min); a NaN truncation is in no level.
    """
    heights = np.asarray(heights, np.float64).reshape(-1)
    truncation = np.asarray(truncation, np.float64).reshape(-1)
    occlusion = np.asarray(occlusion).reshape(-1)
    return (
        (heights >= level.min_height)
        & (occlusion <= level.max_occlusion)
        & (truncation <= level.max_truncation)
    )


def level_status(
    status: np.ndarray,
    gt_index: np.ndarray,
    det_boxes: np.ndarray,
    in_level: np.ndarray,
    min_height: float,
) -> np.ndarray:
    """One level's per-detection status from the paper protocol's match (`match_image`).

    status [N] (FP/TP/IGNORED), gt_index [N] (-1 when not a TP), det_boxes [N, 4] pixels of
    the original image, in_level [M] bool (`gt_in_level`) -> status [N]: a TP on a GT outside
    the level and an FP lower than `min_height` become IGNORED; the rest is unchanged.
    """
    status = np.asarray(status).reshape(-1)
    gt_index = np.asarray(gt_index).reshape(-1)
    det_boxes = as_boxes(det_boxes)
    in_level = np.asarray(in_level, bool).reshape(-1)
    out = status.copy()
    tp = status == TP
    outside = np.zeros_like(tp)
    outside[tp] = ~in_level[gt_index[tp]]
    heights = det_boxes[:, 3].astype(np.float64) - det_boxes[:, 1].astype(np.float64)
    out[outside | ((status == FP) & (heights < min_height))] = IGNORED
    return out
