"""Host post-processing (inference/postprocess.py): OpenCV NMS per class and the mapping back
to original pixels (the device decode before it: test_decode.py)."""

from __future__ import annotations

import numpy as np
import pytest

from distinajax.evaluation.metrics import box_iou
from distinajax.inference.postprocess import nms_image, to_detections


def _sq(x: float, y: float = 0.0, s: float = 10.0) -> list[float]:
    return [x, y, x + s, y + s]


def test_nms_same_class_overlap_keeps_best():
    boxes = np.array([_sq(0), _sq(1), _sq(50)], np.float32)  # IoU(0, 1) = 90 / 110
    scores = np.array([0.6, 0.9, 0.5], np.float32)
    keep = nms_image(boxes, scores, np.zeros(3, np.int32), iou_threshold=0.5)
    np.testing.assert_array_equal(keep, [1, 2])  # best first, the overlapped 0 suppressed


def test_nms_different_classes_both_kept():
    boxes = np.array([_sq(0), _sq(1)], np.float32)
    scores = np.array([0.6, 0.9], np.float32)
    keep = nms_image(boxes, scores, np.array([0, 1], np.int32), iou_threshold=0.5)
    np.testing.assert_array_equal(keep, [1, 0])


def test_nms_threshold_uses_continuous_iou():
    # IoU = 48 / 104 = 0.4615 with fractional coordinates (0.40 if they were truncated).
    boxes = np.array([[0.0, 0.0, 10.4, 10.0], [5.6, 0.0, 10.4, 10.0]], np.float32)
    assert box_iou(boxes[:1], boxes[1:])[0, 0] == pytest.approx(0.4615, abs=1e-4)
    scores = np.array([0.9, 0.8], np.float32)
    labels = np.zeros(2, np.int32)
    assert nms_image(boxes, scores, labels, iou_threshold=0.47).tolist() == [0, 1]
    assert nms_image(boxes, scores, labels, iou_threshold=0.45).tolist() == [0]


def test_nms_score_threshold_and_max_detections():
    rng = np.random.default_rng(1)
    n = 12
    boxes = np.array([_sq(20.0 * i) for i in range(n)], np.float32)  # disjoint
    scores = rng.permutation(np.linspace(0.01, 0.99, n)).astype(np.float32)
    labels = rng.integers(0, 3, n).astype(np.int32)
    keep = nms_image(boxes, scores, labels, score_threshold=0.5, max_detections=100)
    assert set(keep.tolist()) == set(np.flatnonzero(scores > 0.5).tolist())
    assert np.all(np.diff(scores[keep]) < 0)
    keep3 = nms_image(boxes, scores, labels, score_threshold=0.05, max_detections=3)
    np.testing.assert_array_equal(keep3, np.argsort(-scores)[:3])
    # The threshold is strict, and nothing above it gives an empty result.
    assert nms_image(boxes, scores, labels, score_threshold=float(scores.max())).size == 0


def test_to_detections_maps_back_and_clips():
    # Canvas px = original px * scale. Image 0: scale 0.5, 100 x 60 (h, w) original.
    boxes = np.array([[
        [10.0, 10.0, 20.0, 30.0],  # -> [20, 20, 40, 60]
        [25.0, 40.0, 45.0, 70.0],  # -> [50, 80, 90, 140] -> clipped to w=60, h=100
        [100.0, 0.0, 110.0, 5.0],  # suppressed by the score threshold
    ]], np.float32)
    decoded = {
        "boxes": np.concatenate([boxes, boxes * 2.0]),  # image 1: scale 2, same originals
        "scores": np.array([[0.9, 0.8, 0.01], [0.9, 0.8, 0.01]], np.float32),
        "labels": np.array([[0, 1, 0], [0, 1, 0]], np.int32),
        "distances": np.array([[5.0, 7.0, 9.0], [5.0, 7.0, 9.0]], np.float32),
        "levels": np.array([[3, 4, 5], [3, 4, 5]], np.int32),
    }
    dets = to_detections(decoded, np.array([0.5, 2.0]), np.array([[100, 60], [100, 60]]),
                         score_threshold=0.05)
    assert len(dets) == 2
    for det, expect in zip(dets, [
        [[20, 20, 40, 60], [50, 80, 60, 100]],
        [[10, 10, 20, 30], [25, 40, 45, 70]],
    ], strict=True):  # fmt: skip
        np.testing.assert_allclose(det.boxes, expect, rtol=1e-6)
        np.testing.assert_array_equal(det.labels, [0, 1])
        np.testing.assert_allclose(det.scores, [0.9, 0.8])
        np.testing.assert_allclose(det.distances, [5.0, 7.0])
        np.testing.assert_array_equal(det.levels, [3, 4])
        assert det.boxes.dtype == np.float32
