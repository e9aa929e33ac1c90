"""Post-processing: device decode (top-k, box decode) against numpy, host NMS, mapping back."""

from __future__ import annotations

import numpy as np
import pytest

from distinajax.anchors import AnchorGenerator
from distinajax.boxes import BOX_STDS, DWH_CLAMP
from distinajax.decode import make_decode_fn
from distinajax.evaluation.metrics import box_iou
from distinajax.inference.postprocess import nms_image, to_detections

CANVAS = (64, 128)
K = 8  # classes
B = 2
TOPK = 300


@pytest.fixture(scope="module")
def anchors():
    return AnchorGenerator()(CANVAS)


@pytest.fixture(scope="module")
def outputs(anchors):
    """Random network outputs: cls_logits [B, A, K], box_deltas [B, A, 4], distance [B, A]."""
    rng = np.random.default_rng(0)
    a = anchors.num
    return {
        "cls_logits": rng.normal(-2.0, 1.5, (B, a, K)).astype(np.float32),
        "box_deltas": rng.normal(0.0, 1.0, (B, a, 4)).astype(np.float32),
        "distance": rng.uniform(1.0, 80.0, (B, a)).astype(np.float32),
    }


@pytest.fixture(scope="module")
def decoded(anchors, outputs):
    decode = make_decode_fn(anchors.boxes, anchors.levels, CANVAS, pre_nms_topk=TOPK)
    return {k: np.asarray(v) for k, v in decode(outputs).items()}


def numpy_decode(deltas: np.ndarray, anchors: np.ndarray, canvas: tuple[int, int]) -> np.ndarray:
    """Independent BoxCoder.decode: deltas, anchors [N, 4] -> boxes [N, 4] clipped (float64)."""
    d = deltas.astype(np.float64) * np.asarray(BOX_STDS)
    a = anchors.astype(np.float64)
    aw, ah = a[:, 2] - a[:, 0], a[:, 3] - a[:, 1]
    cx, cy = a[:, 0] + aw / 2 + d[:, 0] * aw, a[:, 1] + ah / 2 + d[:, 1] * ah
    w = np.exp(np.minimum(d[:, 2], DWH_CLAMP)) * aw
    h = np.exp(np.minimum(d[:, 3], DWH_CLAMP)) * ah
    boxes = np.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], 1)
    return np.clip(boxes, 0, [canvas[1], canvas[0], canvas[1], canvas[0]])


def test_decode_topk_matches_numpy(anchors, outputs, decoded):
    assert decoded["boxes"].shape == (B, TOPK, 4)
    for key in ("scores", "labels", "distances", "levels"):
        assert decoded[key].shape == (B, TOPK)
    for i in range(B):
        scores = 1.0 / (1.0 + np.exp(-outputs["cls_logits"][i].astype(np.float64)))  # [A, K]
        flat = scores.reshape(-1)
        order = np.argsort(-flat, kind="stable")[:TOPK]
        a_idx, label = order // K, order % K
        np.testing.assert_array_equal(decoded["labels"][i], label)
        np.testing.assert_allclose(decoded["scores"][i], flat[order], rtol=1e-6)
        assert np.all(np.diff(decoded["scores"][i]) <= 0)  # sorted, best first
        np.testing.assert_allclose(decoded["distances"][i], outputs["distance"][i][a_idx])
        np.testing.assert_array_equal(decoded["levels"][i], anchors.levels[a_idx])
        ref = numpy_decode(outputs["box_deltas"][i][a_idx], anchors.boxes[a_idx], CANVAS)
        np.testing.assert_allclose(decoded["boxes"][i], ref, rtol=1e-5, atol=1e-3)


def test_decode_topk_capped_by_number_of_scores(anchors):
    small = (32, 32)
    anc = AnchorGenerator(levels=(5,))(small)  # 1 x 1 grid x 9 anchors
    decode = make_decode_fn(anc.boxes, anc.levels, small, pre_nms_topk=1000)
    out = decode({
        "cls_logits": np.zeros((1, anc.num, 2), np.float32),
        "box_deltas": np.zeros((1, anc.num, 4), np.float32),
        "distance": np.ones((1, anc.num), np.float32),
    })  # fmt: skip
    assert out["scores"].shape == (1, anc.num * 2)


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


def test_end_to_end_decode_then_nms(decoded):
    """Device decode + host NMS: per image no two kept boxes of a class overlap > nms_iou."""
    dets = to_detections(decoded, np.ones(B), np.tile([[CANVAS[0], CANVAS[1]]], (B, 1)),
                         score_threshold=0.05, iou_threshold=0.5, max_detections=20)
    for det in dets:
        assert 0 < len(det) <= 20
        assert np.all(np.diff(det.scores) <= 0)
        for c in np.unique(det.labels):
            b = det.boxes[det.labels == c]
            iou = box_iou(b, b)
            np.fill_diagonal(iou, 0.0)
            assert iou.max(initial=0.0) <= 0.5 + 1e-6


def test_decode_without_distance_output_gives_nan_distances(anchors, outputs, decoded):
    """A RetinaNet's outputs (no `distance`): the same boxes, scores and labels, NaN
    distances, which the evaluator leaves out of every distance metric (None)."""
    from distinajax.evaluation.metrics import GroundTruth, evaluate

    decode = make_decode_fn(anchors.boxes, anchors.levels, CANVAS, pre_nms_topk=TOPK)
    plain = {k: v for k, v in outputs.items() if k != "distance"}
    got = {k: np.asarray(v) for k, v in decode(plain).items()}
    for key in ("boxes", "scores", "labels", "levels"):
        np.testing.assert_array_equal(got[key], decoded[key], err_msg=key)
    assert got["distances"].dtype == np.float32 and np.all(np.isnan(got["distances"]))
    dets = to_detections(got, np.ones(B), np.tile([[CANVAS[0], CANVAS[1]]], (B, 1)))
    # Ground truth = the detections themselves: every one a TP, no distance pair usable.
    gts = [GroundTruth(d.boxes, d.labels, np.full(len(d), 10.0)) for d in dets]
    res = evaluate(dets, gts, num_classes=K, include_curves=False)
    assert res["mAP"] == pytest.approx(1.0) and res["num_tp"] == sum(len(d) for d in dets)
    assert res["distance"]["pooled"]["MAE"] is None and res["distance"]["pooled"]["count"] == 0
