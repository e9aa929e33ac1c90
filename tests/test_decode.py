"""The device decode (decode.py): top-k and box decode against numpy, the top-k cap, no
distance output, sigma carried through decode and NMS, then host NMS on its output."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from distinajax.anchors import AnchorGenerator
from distinajax.boxes import BOX_STDS, DWH_CLAMP
from distinajax.decode import make_decode_fn
from distinajax.evaluation.metrics import box_iou
from distinajax.inference.postprocess import to_detections
from distinajax.nms import apply_nms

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


def test_decode_nms_and_postprocess_carry_sigma():
    anchors = np.array([[0, 0, 10, 10], [50, 50, 70, 70], [0, 0, 11, 11]], np.float32)
    decode = make_decode_fn(anchors, np.array([3, 3, 4]), (100, 100), pre_nms_topk=3)
    out = {"cls_logits": jnp.array([[[2.0], [1.0], [0.0]]]),
           "box_deltas": jnp.zeros((1, 3, 4)),
           "distance": jnp.array([[10.0, 20.0, 30.0]]),
           "distance_log_scale": jnp.array([[math.log(2.0), 20.0, math.log(0.5)]])}
    dec = decode(out)
    # sorted by score; the log-scale of 20 is clamped to ln 150 (as the loss sees it)
    np.testing.assert_allclose(np.asarray(dec["sigmas"][0]), [2.0, 150.0, 0.5], rtol=1e-5)
    assert "sigmas" not in decode({k: v for k, v in out.items() if k != "distance_log_scale"})
    kept = apply_nms(dec, score_threshold=0.05, iou_threshold=0.5, max_detections=4)
    # the third box overlaps the first (IoU 0.83) and goes; padding holds sigma 0
    np.testing.assert_allclose(np.asarray(kept["sigmas"][0]), [2.0, 150.0, 0.0, 0.0], rtol=1e-5)
    host = to_detections(jax.device_get(dec), np.array([0.5]), np.array([[200, 200]]))
    np.testing.assert_allclose(host[0].sigmas, [2.0, 150.0], rtol=1e-5)
    dev = to_detections(jax.device_get(kept), np.array([0.5]), np.array([[200, 200]]))
    np.testing.assert_allclose(dev[0].sigmas, [2.0, 150.0], rtol=1e-5)
