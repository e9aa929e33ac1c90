"""The DistinaNet evaluation protocol (VOC-style AP plus distance errors), in plain numpy.

This module states the protocol and gathers its names; each step lives in a module of its own:
`inference.detections` (the per-image inputs), `voc_matching` (one image, the VOC rule and
DontCare), `ap` (precision-recall and AP), `distance_metrics` (errors of matched pairs),
`evaluator` (the streaming dataset-level result) and `table` (the text report).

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

from distinajax.evaluation.ap import average_precision, precision_recall, voc_ap
from distinajax.evaluation.distance_metrics import DISTANCE_METRICS, distance_metrics
from distinajax.evaluation.evaluator import UNKNOWN_LEVEL, DetectionEvaluator, evaluate
from distinajax.evaluation.table import format_table
from distinajax.evaluation.voc_matching import FP, IGNORED, TP, box_ioa, box_iou, match_image
from distinajax.inference.detections import Detections, GroundTruth
from distinajax.matching import DONTCARE_IOF_THRESHOLD

__all__ = [
    "DISTANCE_METRICS",
    "DONTCARE_IOF_THRESHOLD",
    "FP",
    "IGNORED",
    "TP",
    "UNKNOWN_LEVEL",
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
]
