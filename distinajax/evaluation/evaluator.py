"""The streaming evaluator: match each image as it comes, compute the dataset result once.

Per image `match_image` (the VOC rule), per class `average_precision`, on the TPs
`distance_metrics` (pooled, per class, by GT-distance bin and by FPN level). mAP is the mean
AP over the classes that have at least one GT.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

from distinajax.evaluation.ap import average_precision, precision_recall
from distinajax.evaluation.detections import Detections, GroundTruth
from distinajax.evaluation.distance_metrics import distance_metrics
from distinajax.evaluation.matching import IGNORED, TP, match_image
from distinajax.matching import DONTCARE_IOF_THRESHOLD

UNKNOWN_LEVEL = "unknown"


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
