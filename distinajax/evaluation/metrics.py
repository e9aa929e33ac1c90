"""The DistinaNet evaluation protocol (VOC-style AP plus distance errors), in plain numpy.

Protocol, per class:

* Detections of the class, over all images, are ranked by score (stable descending sort: ties
  keep the order in which images were added, then the order inside the image).
* Matching follows the PASCAL VOC rule: each detection, in rank order, looks only at the
  ground truth (GT) of its class in its image and takes the GT of maximum IoU (first one on a
  tie), matched or not. If that IoU >= ``iou_threshold`` and the GT is still unmatched, the
  detection is a true positive (TP) and the GT becomes matched; if that GT is already matched
  the detection is a duplicate, i.e. a false positive (FP), even if another unmatched GT
  overlaps it enough. Below the threshold it is an FP. Boxes are continuous coordinates: areas
  are (x2 - x1) * (y2 - y1), without VOC's "+1 pixel".
* DontCare: a detection that is not a TP (plain FP or duplicate) and whose overlap with some
  ignore region is >= ``ignore_threshold`` is dropped from the ranked list (neither TP nor FP).
  The overlap is, by default (``ignore_criterion="iof"``), the intersection over the
  *detection's own area*, as the KITTI devkit does: DontCare regions usually cover a whole
  group of far objects, so a single detection inside one has a small IoU with it.
  ``ignore_criterion="iou"`` uses plain IoU instead.
* AP is VOC's all-point interpolated AP: precision is made monotone (running maximum from the
  right) and the area under that step curve is summed over every recall change.
* mAP is the mean AP over the classes that have at least one GT. A class without GT has AP
  ``None``, is left out of mAP and is listed in ``classes_without_gt``. A class with GT and no
  (kept) detections has AP 0.

Distance errors use the TPs only: the detection's predicted distance d_hat against the
distance d of the GT it matched. Pairs where either value is not finite, or d <= 0, have no
usable reference and are left out of the distance metrics (``count`` says how many pairs were
used, ``num_tp`` how many TPs there were).

Undefined values (AP of a class without GT, any distance metric over zero pairs, mAP when no
class has GT) are ``None`` everywhere in the result dict, never NaN, so the dict passes
``json.dumps(..., allow_nan=False)``. All numbers are Python ``float``/``int``.
"""

from __future__ import annotations

import dataclasses
import math
from collections import Counter
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

from distinajax.matching import DONTCARE_IOF_THRESHOLD

DISTANCE_METRICS = ("MAE", "RMSE", "MRE", "RMSLE", "delta1")
# d_hat is clamped to this before the ratio test of delta1 (avoids dividing by 0 or a negative).
_DELTA_EPS = 1e-6
UNKNOWN_LEVEL = "unknown"


def _as_boxes(x: Any) -> np.ndarray:
    arr = np.asarray(x, dtype=np.float32)
    if arr.size == 0:
        return np.zeros((0, 4), np.float32)
    if arr.ndim != 2 or arr.shape[1] != 4:
        raise ValueError(f"boxes must have shape [N, 4], got {arr.shape}")
    return arr


def _as_vector(x: Any, n: int, dtype: type, name: str) -> np.ndarray:
    arr = np.asarray(x, dtype=dtype).reshape(-1)
    if arr.shape[0] != n:
        raise ValueError(f"{name} has {arr.shape[0]} entries but there are {n} boxes")
    return arr


@dataclasses.dataclass
class Detections:
    """The detections of one image (after NMS).

    boxes:     [N, 4] float32, x1 y1 x2 y2 in pixels of the original image.
    scores:    [N] float32, confidence.
    labels:    [N] int32, class index.
    distances: [N] float32, predicted distance in metres.
    levels:    [N] int32, FPN level (3..7) the detection came from, -1 when unknown.
               ``None`` means all unknown.
    """

    boxes: np.ndarray
    scores: np.ndarray
    labels: np.ndarray
    distances: np.ndarray
    levels: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.boxes = _as_boxes(self.boxes)
        n = self.boxes.shape[0]
        self.scores = _as_vector(self.scores, n, np.float32, "scores")
        self.labels = _as_vector(self.labels, n, np.int32, "labels")
        self.distances = _as_vector(self.distances, n, np.float32, "distances")
        if self.levels is None:
            self.levels = np.full((n,), -1, np.int32)
        self.levels = _as_vector(self.levels, n, np.int32, "levels")

    def __len__(self) -> int:
        return int(self.boxes.shape[0])


@dataclasses.dataclass
class GroundTruth:
    """The annotated objects of one image.

    boxes:        [M, 4] float32, x1 y1 x2 y2 in pixels of the original image.
    labels:       [M] int32, class index.
    distances:    [M] float32, metres.
    ignore_boxes: [D, 4] float32, DontCare regions (``None``: none).
    """

    boxes: np.ndarray
    labels: np.ndarray
    distances: np.ndarray
    ignore_boxes: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.boxes = _as_boxes(self.boxes)
        m = self.boxes.shape[0]
        self.labels = _as_vector(self.labels, m, np.int32, "labels")
        self.distances = _as_vector(self.distances, m, np.float32, "distances")
        self.ignore_boxes = _as_boxes([] if self.ignore_boxes is None else self.ignore_boxes)

    @classmethod
    def from_annotation(cls, frame: Any) -> GroundTruth:
        """From anything with ``boxes``, ``labels``, ``distances``, ``ignore_boxes`` (e.g. a
        ``distinajax.data.records.FrameAnnotation``)."""
        return cls(frame.boxes, frame.labels, frame.distances, frame.ignore_boxes)

    def __len__(self) -> int:
        return int(self.boxes.shape[0])


# ---------------------------------------------------------------------------------------------
# Pure functions
# ---------------------------------------------------------------------------------------------


def _intersection(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a: [N, 4], b: [M, 4] -> [N, M] intersection areas (float64)."""
    a = a.astype(np.float64)[:, None, :]
    b = b.astype(np.float64)[None, :, :]
    w = np.clip(np.minimum(a[..., 2], b[..., 2]) - np.maximum(a[..., 0], b[..., 0]), 0, None)
    h = np.clip(np.minimum(a[..., 3], b[..., 3]) - np.maximum(a[..., 1], b[..., 1]), 0, None)
    return w * h


def _area(boxes: np.ndarray) -> np.ndarray:
    """boxes: [N, 4] -> [N] areas (float64; degenerate boxes have area 0)."""
    b = boxes.astype(np.float64)
    return np.clip(b[:, 2] - b[:, 0], 0, None) * np.clip(b[:, 3] - b[:, 1], 0, None)


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of every pair. a: [N, 4], b: [M, 4] x1y1x2y2 -> [N, M] float64 (0 where the union
    is empty)."""
    a, b = _as_boxes(a), _as_boxes(b)
    inter = _intersection(a, b)
    union = _area(a)[:, None] + _area(b)[None, :] - inter
    return np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)


def box_ioa(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Intersection over the area of the *first* box. a: [N, 4], b: [M, 4] -> [N, M]."""
    a, b = _as_boxes(a), _as_boxes(b)
    inter = _intersection(a, b)
    area = _area(a)[:, None]
    return np.divide(inter, area, out=np.zeros_like(inter), where=area > 0)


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
    det_boxes, gt_boxes = _as_boxes(det_boxes), _as_boxes(gt_boxes)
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
        ious = box_iou(det_boxes[d_idx], gt_boxes[g_idx])
        matched = np.zeros(g_idx.size, bool)
        for row, di in enumerate(d_idx):
            j = int(np.argmax(ious[row]))  # VOC: the max-IoU GT only, matched or not
            if ious[row, j] >= iou_threshold and not matched[j]:
                matched[j] = True
                status[di] = TP
                gt_index[di] = g_idx[j]
    ignore_boxes = _as_boxes([] if ignore_boxes is None else ignore_boxes)
    not_tp = np.flatnonzero(status != TP)
    if ignore_boxes.shape[0] and not_tp.size:
        overlap_fn = box_ioa if ignore_criterion == "iof" else box_iou
        overlap = overlap_fn(det_boxes[not_tp], ignore_boxes).max(axis=1)
        status[not_tp[overlap >= ignore_threshold]] = IGNORED
    return status, gt_index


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


def _none_if_nan(x: float) -> float | None:
    return None if not math.isfinite(x) else float(x)


def distance_metrics(pred: np.ndarray, gt: np.ndarray) -> dict[str, float | int | None]:
    """Distance errors over matched pairs. pred [K] d_hat, gt [K] d, metres.

    MAE   = mean |d_hat - d|
    RMSE  = sqrt(mean (d_hat - d)^2)
    MRE   = mean |d_hat - d| / d                (relative to the GT distance)
    RMSLE = sqrt(mean (log(1 + max(d_hat, 0)) - log(1 + d))^2)
    delta1 = share of pairs with max(d_hat / d, d / d_hat) < 1.25 (d_hat clamped to 1e-6)
    Pairs with a non-finite value or d <= 0 are left out; ``count`` is the number used. With
    count 0 every metric is ``None``.
    """
    pred = np.asarray(pred, np.float64).reshape(-1)
    gt = np.asarray(gt, np.float64).reshape(-1)
    if pred.shape != gt.shape:
        raise ValueError(f"pred {pred.shape} and gt {gt.shape} differ in length")
    keep = np.isfinite(pred) & np.isfinite(gt) & (gt > 0)
    pred, gt = pred[keep], gt[keep]
    count = int(pred.size)
    if count == 0:
        return {**{k: None for k in DISTANCE_METRICS}, "count": 0}
    err = pred - gt
    log_err = np.log1p(np.maximum(pred, 0.0)) - np.log1p(gt)
    pos = np.maximum(pred, _DELTA_EPS)
    ratio = np.maximum(pos / gt, gt / pos)
    return {
        "MAE": float(np.mean(np.abs(err))),
        "RMSE": float(np.sqrt(np.mean(err**2))),
        "MRE": float(np.mean(np.abs(err) / gt)),
        "RMSLE": float(np.sqrt(np.mean(log_err**2))),
        "delta1": float(np.mean(ratio < 1.25)),
        "count": count,
    }


# ---------------------------------------------------------------------------------------------
# Streaming evaluator
# ---------------------------------------------------------------------------------------------


class DetectionEvaluator:
    """Accumulates per-image matches; ``compute()`` gives the dataset-level result dict.

    Matching is done in ``add`` (it only needs one image; the per-image stable score order is
    the global one restricted to that image), so memory holds one score/flag per kept
    detection and one record per TP, not the boxes.

    Result dict of ``compute()`` (JSON-serialisable; undefined values are ``None``):
      mAP                 float | None, mean AP over classes with GT
      AP                  {class: float | None}
      classes_without_gt  [class, ...] (left out of mAP)
      per_class           {class: {AP, has_gt, num_gt, num_detections, num_tp, num_fp,
                          num_ignored, MAE, count}}
      distance            {pooled: M, per_class: {class: M}}, where M =
                          {MAE, RMSE, MRE, RMSLE, delta1, count, num_tp}
      by_distance_bin     [{bin, lo, hi, num_gt, num_tp, recall, MAE, RMSE, MRE, count}, ...]
                          by the GT distance, bins [k*w, (k+1)*w) from 0 to the last non-empty
      by_level            {"3": M, ..., "7": M, "unknown": M}, by the TP's FPN level
      num_images, num_gt, num_detections (all scored, incl. ignored), num_tp, num_fp,
      num_ignored         int
      settings            {iou_threshold, ignore_threshold, ignore_criterion, distance_bin,
                          levels, class_names}
      pr_curves           {class: {precision: [...], recall: [...]}} (only with
                          ``include_curves=True``; empty lists for a class without GT or
                          detections)
    """

    def __init__(
        self,
        num_classes: int,
        class_names: Sequence[str] | None = None,
        iou_threshold: float = 0.5,
        distance_bin: float = 5.0,
        levels: Sequence[int] = (3, 4, 5, 6, 7),
        ignore_threshold: float = DONTCARE_IOF_THRESHOLD,
        ignore_criterion: str = "iof",
    ):
        if num_classes < 1:
            raise ValueError(f"num_classes={num_classes} must be >= 1")
        names = [str(i) for i in range(num_classes)] if class_names is None else list(class_names)
        if len(names) != num_classes:
            raise ValueError(f"{len(names)} class names given for {num_classes} classes")
        if len(set(names)) != len(names):
            raise ValueError(f"class names must be unique: {names}")
        if distance_bin <= 0:
            raise ValueError(f"distance_bin={distance_bin} must be > 0")
        if ignore_criterion not in ("iof", "iou"):
            raise ValueError(f"ignore_criterion must be 'iof' or 'iou', got {ignore_criterion!r}")
        self.num_classes = int(num_classes)
        self.class_names = [str(n) for n in names]
        self.iou_threshold = float(iou_threshold)
        self.distance_bin = float(distance_bin)
        self.levels = tuple(int(lv) for lv in levels)
        self.ignore_threshold = float(ignore_threshold)
        self.ignore_criterion = ignore_criterion
        self.reset()

    def reset(self) -> None:
        """Forget everything added so far."""
        self.num_images = 0
        self._scores: list[list[np.ndarray]] = [[] for _ in range(self.num_classes)]
        self._is_tp: list[list[np.ndarray]] = [[] for _ in range(self.num_classes)]
        self._num_gt = np.zeros(self.num_classes, np.int64)
        self._num_ignored = np.zeros(self.num_classes, np.int64)
        # One row per TP: class, predicted distance, GT distance, level.
        self._tp_class: list[np.ndarray] = []
        self._tp_pred: list[np.ndarray] = []
        self._tp_gt: list[np.ndarray] = []
        self._tp_level: list[np.ndarray] = []
        self._gt_per_bin: Counter[int] = Counter()

    def _check_labels(self, labels: np.ndarray, what: str) -> None:
        if labels.size and (labels.min() < 0 or labels.max() >= self.num_classes):
            raise ValueError(
                f"{what} labels must lie in [0, {self.num_classes}), got "
                f"{labels.min()}..{labels.max()}"
            )

    def _bin_of(self, d: np.ndarray) -> np.ndarray:
        return np.floor(d / self.distance_bin).astype(np.int64)

    def add(self, detections: Detections, ground_truth: GroundTruth) -> None:
        """Match one image's detections to its GT and keep what compute() needs."""
        det, gt = detections, ground_truth
        self._check_labels(det.labels, "detection")
        self._check_labels(gt.labels, "ground-truth")
        status, gt_index = match_image(
            det.boxes, det.scores, det.labels, gt.boxes, gt.labels, gt.ignore_boxes,
            iou_threshold=self.iou_threshold, ignore_threshold=self.ignore_threshold,
            ignore_criterion=self.ignore_criterion,
        )  # fmt: skip
        self.num_images += 1
        self._num_gt += np.bincount(gt.labels, minlength=self.num_classes)
        kept = status != IGNORED
        self._num_ignored += np.bincount(det.labels[~kept], minlength=self.num_classes)
        for c in np.unique(det.labels[kept]):
            sel = kept & (det.labels == c)  # original order, so the global stable sort is
            self._scores[c].append(det.scores[sel])  # by (image order, index in image)
            self._is_tp[c].append(status[sel] == TP)
        tp = np.flatnonzero(status == TP)
        if tp.size:
            self._tp_class.append(det.labels[tp])
            self._tp_pred.append(det.distances[tp])
            self._tp_gt.append(gt.distances[gt_index[tp]])
            self._tp_level.append(det.levels[tp])
        valid_d = gt.distances[np.isfinite(gt.distances) & (gt.distances >= 0)]
        self._gt_per_bin.update(self._bin_of(valid_d).tolist())

    def add_batch(self, pairs: Iterable[tuple[Detections, GroundTruth]]) -> None:
        """``add`` each (detections, ground_truth) pair."""
        for det, gt in pairs:
            self.add(det, gt)

    def _tp_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        def cat(parts: list[np.ndarray], dtype: type) -> np.ndarray:
            return np.concatenate(parts).astype(dtype) if parts else np.zeros((0,), dtype)

        return (
            cat(self._tp_class, np.int64),
            cat(self._tp_pred, np.float64),
            cat(self._tp_gt, np.float64),
            cat(self._tp_level, np.int64),
        )

    def compute(self, include_curves: bool = True) -> dict[str, Any]:
        """The result dict (see the class docstring). Can be called any number of times."""
        tp_class, tp_pred, tp_gt, tp_level = self._tp_arrays()

        def dist(mask: np.ndarray) -> dict[str, Any]:
            out = distance_metrics(tp_pred[mask], tp_gt[mask])
            out["num_tp"] = int(mask.sum())
            return out

        ap: dict[str, float | None] = {}
        per_class: dict[str, dict[str, Any]] = {}
        dist_per_class: dict[str, dict[str, Any]] = {}
        curves: dict[str, dict[str, list[float]]] = {}
        total_tp = total_fp = 0
        for c, name in enumerate(self.class_names):
            scores = np.concatenate(self._scores[c]) if self._scores[c] else np.zeros(0)
            is_tp = np.concatenate(self._is_tp[c]) if self._is_tp[c] else np.zeros(0, bool)
            num_gt = int(self._num_gt[c])
            ap[name] = average_precision(scores, is_tp, num_gt)
            n_tp = int(is_tp.sum())
            n_fp = int(is_tp.size - n_tp)
            total_tp, total_fp = total_tp + n_tp, total_fp + n_fp
            dist_per_class[name] = dist(tp_class == c)
            per_class[name] = {
                "AP": ap[name],
                "has_gt": num_gt > 0,
                "num_gt": num_gt,
                "num_detections": int(is_tp.size + self._num_ignored[c]),
                "num_tp": n_tp,
                "num_fp": n_fp,
                "num_ignored": int(self._num_ignored[c]),
                "MAE": dist_per_class[name]["MAE"],
                "count": dist_per_class[name]["count"],
            }
            if include_curves:
                if num_gt > 0 and scores.size:
                    precision, recall, _ = precision_recall(scores, is_tp, num_gt)
                    curves[name] = {"precision": precision.tolist(), "recall": recall.tolist()}
                else:
                    curves[name] = {"precision": [], "recall": []}
        valid_ap = [v for v in ap.values() if v is not None]
        result: dict[str, Any] = {
            "mAP": float(np.mean(valid_ap)) if valid_ap else None,
            "AP": ap,
            "classes_without_gt": [n for n in self.class_names if ap[n] is None],
            "per_class": per_class,
            "distance": {"pooled": dist(np.ones(tp_class.size, bool)), "per_class": dist_per_class},
            "by_distance_bin": self._by_bin(tp_pred, tp_gt),
            "by_level": self._by_level(tp_level, dist),
            "num_images": int(self.num_images),
            "num_gt": int(self._num_gt.sum()),
            "num_detections": int(total_tp + total_fp + self._num_ignored.sum()),
            "num_tp": int(total_tp),
            "num_fp": int(total_fp),
            "num_ignored": int(self._num_ignored.sum()),
            "settings": {
                "iou_threshold": self.iou_threshold,
                "ignore_threshold": self.ignore_threshold,
                "ignore_criterion": self.ignore_criterion,
                "distance_bin": self.distance_bin,
                "levels": list(self.levels),
                "class_names": list(self.class_names),
            },
        }
        if include_curves:
            result["pr_curves"] = curves
        return result

    def _by_bin(self, tp_pred: np.ndarray, tp_gt: np.ndarray) -> list[dict[str, Any]]:
        # Bins are by the GT distance; pairs without a usable GT distance fall out here too.
        ok = np.isfinite(tp_gt) & (tp_gt > 0) & np.isfinite(tp_pred)
        tp_bins = self._bin_of(tp_gt[ok])
        pred, gt = tp_pred[ok], tp_gt[ok]
        # num_tp counts every TP whose GT distance lies in the bin (even with a bad prediction).
        all_ok = np.isfinite(tp_gt) & (tp_gt >= 0)
        all_bins = self._bin_of(tp_gt[all_ok])
        last = max([*self._gt_per_bin.keys(), *all_bins.tolist(), -1])
        rows = []
        for k in range(last + 1):
            m = distance_metrics(pred[tp_bins == k], gt[tp_bins == k])
            num_gt = int(self._gt_per_bin.get(k, 0))
            num_tp = int(np.sum(all_bins == k))
            rows.append({
                "bin": k,
                "lo": k * self.distance_bin,
                "hi": (k + 1) * self.distance_bin,
                "num_gt": num_gt,
                "num_tp": num_tp,
                "recall": num_tp / num_gt if num_gt else None,
                "MAE": m["MAE"],
                "RMSE": m["RMSE"],
                "MRE": m["MRE"],
                "count": m["count"],
            })  # fmt: skip
        return rows

    def _by_level(self, tp_level: np.ndarray, dist: Any) -> dict[str, dict[str, Any]]:
        out = {str(lv): dist(tp_level == lv) for lv in self.levels}
        out[UNKNOWN_LEVEL] = dist(~np.isin(tp_level, self.levels))
        return out


def evaluate(
    detections: Iterable[Detections],
    ground_truths: Iterable[GroundTruth],
    num_classes: int,
    class_names: Sequence[str] | None = None,
    include_curves: bool = True,
    **kwargs: Any,
) -> dict[str, Any]:
    """One-shot: evaluate paired per-image lists. ``kwargs`` go to ``DetectionEvaluator``."""
    ev = DetectionEvaluator(num_classes, class_names, **kwargs)
    dets, gts = list(detections), list(ground_truths)
    if len(dets) != len(gts):
        raise ValueError(f"{len(dets)} detection sets for {len(gts)} ground-truth sets")
    ev.add_batch(zip(dets, gts, strict=True))
    return ev.compute(include_curves=include_curves)


# ---------------------------------------------------------------------------------------------
# Text report
# ---------------------------------------------------------------------------------------------


def _fmt(x: float | None, digits: int = 4) -> str:
    return "n/a" if x is None or not math.isfinite(x) else f"{x:.{digits}f}"


def _table(header: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    line = lambda r: "  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in
                               enumerate(zip(r, widths, strict=True)))  # fmt: skip
    sep = "  ".join("-" * w for w in widths)
    return "\n".join([line(header), sep, *[line(r) for r in rows]])


def format_table(results: dict[str, Any], mit_seconds: float | None = None) -> str:
    """The paper's summary row (mAP, MAE, MRE, RMSE, RMSLE, MIT) and a per-class table.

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
    return f"{summary}\n\n{per_class}{notes}"
