"""The streaming evaluator: match each image as it comes, compute the dataset result once.

Per image `match_image` (the VOC rule), per class `average_precision`, on the TPs
`distance_metrics` (pooled, per class, by GT-distance bin and by FPN level). mAP is the mean
AP over the classes that have at least one GT. Beside it, the same for each of KITTI's
difficulty levels (`matching.KITTI_LEVELS`, rules and differences from the devkit in
`voc_matching`'s docstring), from the same per-image match.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

from distinajax.evaluation.ap import average_precision, precision_recall
from distinajax.evaluation.distance_metrics import (
    UNCERTAINTY_KINDS,
    calibration_metrics,
    distance_metrics,
)
from distinajax.evaluation.voc_matching import (
    IGNORED,
    KITTI_LEVELS,
    TP,
    DifficultyLevel,
    gt_in_level,
    level_status,
    match_image,
)
from distinajax.inference.detections import Detections, GroundTruth
from distinajax.matching import DONTCARE_IOF_THRESHOLD

UNKNOWN_LEVEL = "unknown"


def _cat(parts: list[np.ndarray], dtype: type) -> np.ndarray:
    return np.concatenate(parts).astype(dtype) if parts else np.zeros((0,), dtype)


class _Tally:
    """One protocol's running counts (the paper's, or one difficulty level's): per class the
    kept detections' scores and TP flags, the GT count, the ignored count; one row per TP."""

    def __init__(self, num_classes: int):
        self.num_classes = num_classes
        self.scores: list[list[np.ndarray]] = [[] for _ in range(num_classes)]
        self.is_tp: list[list[np.ndarray]] = [[] for _ in range(num_classes)]
        self.num_gt = np.zeros(num_classes, np.int64)
        self.num_gt_outside = 0  # GTs ignored by this protocol (a level's outside ones)
        self.num_ignored = np.zeros(num_classes, np.int64)
        # One row per TP: class, predicted distance, GT distance, level.
        self.tp_class: list[np.ndarray] = []
        self.tp_pred: list[np.ndarray] = []
        self.tp_gt: list[np.ndarray] = []
        self.tp_level: list[np.ndarray] = []
        self.tp_sigma: list[np.ndarray] = []  # NaN for a detection without a sigma

    def add(
        self,
        det: Detections,
        gt: GroundTruth,
        status: np.ndarray,
        gt_index: np.ndarray,
        counted_gt: np.ndarray,
    ) -> None:
        """One image: status [N] and gt_index [N] from matching; counted_gt [M] bool, the GTs
        in the recall denominator."""
        self.num_gt += np.bincount(gt.labels[counted_gt], minlength=self.num_classes)
        self.num_gt_outside += int(np.count_nonzero(~counted_gt))
        kept = status != IGNORED
        self.num_ignored += np.bincount(det.labels[~kept], minlength=self.num_classes)
        for c in np.unique(det.labels[kept]):
            sel = kept & (det.labels == c)  # original order, so the global stable sort is
            self.scores[c].append(det.scores[sel])  # by (image order, index in image)
            self.is_tp[c].append(status[sel] == TP)
        tp = np.flatnonzero(status == TP)
        if tp.size:
            self.tp_class.append(det.labels[tp])
            self.tp_pred.append(det.distances[tp])
            self.tp_gt.append(gt.distances[gt_index[tp]])
            self.tp_level.append(det.levels[tp])
            self.tp_sigma.append(det.sigmas[tp] if det.sigmas is not None
                                 else np.full(tp.size, np.nan, np.float32))

    def tp_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        return (
            _cat(self.tp_class, np.int64),
            _cat(self.tp_pred, np.float64),
            _cat(self.tp_gt, np.float64),
            _cat(self.tp_level, np.int64),
        )

    def summarise(self, class_names: Sequence[str], include_curves: bool) -> dict[str, Any]:
        """mAP, AP, classes_without_gt, per_class, distance, the totals and (with
        include_curves) pr_curves, as in DetectionEvaluator.compute."""
        tp_class, tp_pred, tp_gt, _ = self.tp_arrays()

        def dist(mask: np.ndarray) -> dict[str, Any]:
            out = distance_metrics(tp_pred[mask], tp_gt[mask])
            out["num_tp"] = int(mask.sum())
            return out

        ap: dict[str, float | None] = {}
        per_class: dict[str, dict[str, Any]] = {}
        dist_per_class: dict[str, dict[str, Any]] = {}
        curves: dict[str, dict[str, list[float]]] = {}
        total_tp = total_fp = 0
        for c, name in enumerate(class_names):
            scores = np.concatenate(self.scores[c]) if self.scores[c] else np.zeros(0)
            is_tp = np.concatenate(self.is_tp[c]) if self.is_tp[c] else np.zeros(0, bool)
            num_gt = int(self.num_gt[c])
            ap[name] = average_precision(scores, is_tp, num_gt)
            n_tp = int(is_tp.sum())
            n_fp = int(is_tp.size - n_tp)
            total_tp, total_fp = total_tp + n_tp, total_fp + n_fp
            dist_per_class[name] = dist(tp_class == c)
            per_class[name] = {
                "AP": ap[name],
                "has_gt": num_gt > 0,
                "num_gt": num_gt,
                "num_detections": int(is_tp.size + self.num_ignored[c]),
                "num_tp": n_tp,
                "num_fp": n_fp,
                "num_ignored": int(self.num_ignored[c]),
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
        out: dict[str, Any] = {
            "mAP": float(np.mean(valid_ap)) if valid_ap else None,
            "AP": ap,
            "classes_without_gt": [n for n in class_names if ap[n] is None],
            "per_class": per_class,
            "distance": {"pooled": dist(np.ones(tp_class.size, bool)), "per_class": dist_per_class},
            "num_gt": int(self.num_gt.sum()),
            "num_detections": int(total_tp + total_fp + self.num_ignored.sum()),
            "num_tp": int(total_tp),
            "num_fp": int(total_fp),
            "num_ignored": int(self.num_ignored.sum()),
        }
        if include_curves:
            out["pr_curves"] = curves
        return out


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
      difficulty          KITTI's levels beside the above (which they leave unchanged):
                          {available: bool, note: str | None, levels: {name: L}}, where
                          L = {name, min_height, max_occlusion, max_truncation, mAP, AP,
                          classes_without_gt, per_class, distance, num_gt, num_gt_outside,
                          num_detections, num_tp, num_fp, num_ignored}, the same fields as
                          above for the GTs in the level (num_gt_outside: those ignored).
                          ``levels`` is {} and ``note`` says why when an image with objects
                          has no truncation/occlusion (the CSV format) or none were asked.
      pr_curves           {class: {precision: [...], recall: [...]}} (only with
                          ``include_curves=True``; empty lists for a class without GT or
                          detections)

      calibration         only with ``distance_uncertainty`` laplace|gaussian: the TPs'
                          predicted sigmas against their errors,
                          distance_metrics.calibration_metrics (coverage of the central
                          50 / 90 % intervals, reliability, Spearman(sigma, |error|))

    ``difficulties``: the levels to report (default KITTI's easy / moderate / hard; ``()``
    reports none). ``distance_uncertainty``: "none" (no calibration entry), "laplace" or
    "gaussian" (the distribution the detections' ``sigmas`` describe).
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
        difficulties: Sequence[DifficultyLevel] = KITTI_LEVELS,
        distance_uncertainty: str = "none",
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
        if distance_uncertainty not in ("none", *UNCERTAINTY_KINDS):
            raise ValueError(f"distance_uncertainty={distance_uncertainty!r}; valid: "
                             f"{['none', *UNCERTAINTY_KINDS]}")
        self.distance_uncertainty = distance_uncertainty
        difficulties = tuple(difficulties)
        if len({d.name for d in difficulties}) != len(difficulties):
            raise ValueError(f"difficulty level names must be unique: {difficulties}")
        self.num_classes = int(num_classes)
        self.class_names = [str(n) for n in names]
        self.iou_threshold = float(iou_threshold)
        self.distance_bin = float(distance_bin)
        self.levels = tuple(int(lv) for lv in levels)
        self.ignore_threshold = float(ignore_threshold)
        self.ignore_criterion = ignore_criterion
        self.difficulties = difficulties
        self.reset()

    def reset(self) -> None:
        """Forget everything added so far."""
        self.num_images = 0
        self._all = _Tally(self.num_classes)
        self._by_difficulty = {d.name: _Tally(self.num_classes) for d in self.difficulties}
        self._images_without_difficulty = 0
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
        self._all.add(det, gt, status, gt_index, np.ones(len(gt), bool))
        if not gt.difficulty_known:
            self._images_without_difficulty += 1
        elif self._images_without_difficulty == 0:  # once unknown, the levels are not reported
            n = len(gt)
            truncation = gt.truncation if n else np.zeros(0)
            occlusion = gt.occlusion if n else np.zeros(0, np.int32)
            for d in self.difficulties:
                in_level = gt_in_level(gt.heights, truncation, occlusion, d)
                st = level_status(status, gt_index, det.boxes, in_level, d.min_height)
                self._by_difficulty[d.name].add(det, gt, st, gt_index, in_level)
        valid_d = gt.distances[np.isfinite(gt.distances) & (gt.distances >= 0)]
        self._gt_per_bin.update(self._bin_of(valid_d).tolist())

    def add_batch(self, pairs: Iterable[tuple[Detections, GroundTruth]]) -> None:
        """``add`` each (detections, ground_truth) pair."""
        for det, gt in pairs:
            self.add(det, gt)

    def compute(self, include_curves: bool = True) -> dict[str, Any]:
        """The result dict (see the class docstring). Can be called any number of times."""
        _, tp_pred, tp_gt, tp_level = self._all.tp_arrays()
        summary = self._all.summarise(self.class_names, include_curves)
        curves = summary.pop("pr_curves", None)

        def dist(mask: np.ndarray) -> dict[str, Any]:
            out = distance_metrics(tp_pred[mask], tp_gt[mask])
            out["num_tp"] = int(mask.sum())
            return out

        # The keys in their order before the levels existed (results.json stays comparable).
        head = ("mAP", "AP", "classes_without_gt", "per_class", "distance")
        totals = ("num_gt", "num_detections", "num_tp", "num_fp", "num_ignored")
        result: dict[str, Any] = {
            **{k: summary[k] for k in head},
            "by_distance_bin": self._by_bin(tp_pred, tp_gt),
            "by_level": self._by_level(tp_level, dist),
            "num_images": int(self.num_images),
            **{k: summary[k] for k in totals},
            "settings": {
                "iou_threshold": self.iou_threshold,
                "ignore_threshold": self.ignore_threshold,
                "ignore_criterion": self.ignore_criterion,
                "distance_bin": self.distance_bin,
                "levels": list(self.levels),
                "class_names": list(self.class_names),
            },
            "difficulty": self._difficulty(),
        }
        if self.distance_uncertainty != "none":
            tp_sigma = _cat(self._all.tp_sigma, np.float64)
            result["calibration"] = calibration_metrics(tp_pred, tp_gt, tp_sigma,
                                                        self.distance_uncertainty)
        if include_curves:
            result["pr_curves"] = curves
        return result

    def _difficulty(self) -> dict[str, Any]:
        if not self.difficulties:
            return {"available": False, "note": "no difficulty levels requested", "levels": {}}
        if self._images_without_difficulty:
            return {
                "available": False,
                "note": (f"{self._images_without_difficulty} of {self.num_images} images have "
                         "objects without truncation/occlusion (e.g. the CSV format); KITTI's "
                         "levels need both (read the data in KITTI's layout)"),
                "levels": {},
            }  # fmt: skip
        levels = {}
        for d in self.difficulties:
            tally = self._by_difficulty[d.name]
            levels[d.name] = {**d.as_dict(), **tally.summarise(self.class_names, False),
                              "num_gt_outside": tally.num_gt_outside}  # fmt: skip
        return {"available": True, "note": None, "levels": levels}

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
