"""Boxes: IoU and IoA by hand (jax and numpy twins) and the box coder."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from distinajax.boxes import (
    BOX_STDS,
    DWH_CLAMP,
    BoxCoder,
    box_area,
    box_area_np,
    pairwise_ioa,
    pairwise_ioa_np,
    pairwise_iou,
    pairwise_iou_np,
)


def test_pairwise_iou_by_hand() -> None:
    a = jnp.array([[0, 0, 10, 10], [0, 0, 0, 0]], jnp.float32)  # the second has zero area
    b = jnp.array([[0, 0, 10, 10], [5, 0, 15, 10], [20, 20, 30, 30], [0, 0, 0, 0]],
                  jnp.float32)
    iou = np.asarray(pairwise_iou(a, b))
    np.testing.assert_allclose(iou[0], [1.0, 50 / 150, 0.0, 0.0], rtol=1e-6)
    np.testing.assert_array_equal(iou[1], [0, 0, 0, 0])  # empty unions give 0, not NaN
    np.testing.assert_allclose(box_area(b), [100, 100, 100, 0])


def test_pairwise_ioa_by_hand() -> None:
    a = jnp.array([[0, 0, 10, 10], [2, 2, 4, 4], [0, 0, 0, 5]], jnp.float32)
    b = jnp.array([[5, 0, 15, 10], [0, 0, 100, 100]], jnp.float32)
    ioa = np.asarray(pairwise_ioa(a, b))  # over the area of the first box
    np.testing.assert_allclose(ioa, [[0.5, 1.0], [0.0, 1.0], [0.0, 0.0]], rtol=1e-6)
    np.testing.assert_allclose(pairwise_ioa_np(a, b), ioa)


def test_numpy_twins_match_the_jax_overlaps() -> None:
    """Training (jax, float32) and evaluation (numpy, float64) share one formula: random
    boxes, a fifth of them of zero width or height, give the same IoU, IoA and areas."""
    rng = np.random.default_rng(16)

    def boxes(n: int) -> np.ndarray:
        xy = rng.uniform(0, 300, (n, 2))
        wh = rng.uniform(0, 80, (n, 2)) * (rng.random((n, 2)) > 0.1)
        return np.concatenate([xy, xy + wh], 1).astype(np.float32)

    a, b = boxes(60), boxes(40)
    iou_np, ioa_np = pairwise_iou_np(a, b), pairwise_ioa_np(a, b)
    assert iou_np.dtype == np.float64 and iou_np.shape == (60, 40)
    assert 0 < np.count_nonzero(iou_np) < iou_np.size  # overlapping and disjoint pairs
    np.testing.assert_allclose(np.asarray(pairwise_iou(a, b)), iou_np, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(np.asarray(pairwise_ioa(a, b)), ioa_np, rtol=1e-5, atol=1e-7)
    np.testing.assert_array_equal(box_area_np(a), np.asarray(box_area(a)))
    assert box_area_np(a).dtype == np.float32  # the boxes' own dtype
    np.testing.assert_allclose(pairwise_iou_np(b, a), iou_np.T)  # IoU is symmetric


# -------------------------------------------------------------------------------- BoxCoder


def test_encode_by_hand() -> None:
    anchor = jnp.array([0.0, 0.0, 10.0, 20.0])  # w 10, h 20, centre (5, 10)
    box = jnp.array([2.0, 4.0, 22.0, 24.0])  # w 20, h 20, centre (12, 14)
    d = np.asarray(BoxCoder().encode(box, anchor))
    want = [(12 - 5) / 10 / 0.1, (14 - 10) / 20 / 0.1, math.log(20 / 10) / 0.2,
            math.log(20 / 20) / 0.2]
    np.testing.assert_allclose(d, want, rtol=1e-5, atol=1e-6)
    assert BOX_STDS == (0.1, 0.1, 0.2, 0.2)


def test_encode_decode_round_trip() -> None:
    k1, k2, k3, k4 = jax.random.split(jax.random.key(16), 4)
    anchors_xy = jax.random.uniform(k1, (200, 2), minval=0, maxval=300)
    anchors_wh = jax.random.uniform(k2, (200, 2), minval=8, maxval=200)
    anchors = jnp.concatenate([anchors_xy, anchors_xy + anchors_wh], -1)
    boxes_xy = jax.random.uniform(k3, (200, 2), minval=0, maxval=300)
    boxes_wh = jax.random.uniform(k4, (200, 2), minval=4, maxval=300)
    boxes = jnp.concatenate([boxes_xy, boxes_xy + boxes_wh], -1)
    coder = BoxCoder()
    back = coder.decode(coder.encode(boxes, anchors), anchors)
    np.testing.assert_allclose(back, boxes, rtol=1e-4, atol=1e-3)
    # Batched leading dims broadcast as the loss uses them: [B, A, 4] against [1, A, 4].
    batched = coder.encode(jnp.stack([boxes, boxes]), anchors[None])
    assert batched.shape == (2, 200, 4)


def test_decode_clamps_huge_dw_dh() -> None:
    anchor = jnp.array([[0.0, 0.0, 16.0, 32.0]])  # w 16, h 32, centre (8, 16)
    coder = BoxCoder()
    assert math.isclose(DWH_CLAMP, math.log(1000 / 16))
    out = np.asarray(coder.decode(jnp.array([[0.0, 0.0, 1e4, 1e4]]), anchor))
    assert np.all(np.isfinite(out))
    w, h = out[0, 2] - out[0, 0], out[0, 3] - out[0, 1]
    np.testing.assert_allclose([w, h], [math.exp(math.log(1000 / 16)) * 16,
                                        math.exp(math.log(1000 / 16)) * 32], rtol=1e-5)
    # Below the clamp nothing changes: raw dw = 10 means exp(10 * 0.2) = exp(2).
    out = np.asarray(coder.decode(jnp.array([[0.0, 0.0, 10.0, -10.0]]), anchor))
    np.testing.assert_allclose(out[0, 2] - out[0, 0], math.exp(2.0) * 16, rtol=1e-5)
    np.testing.assert_allclose(out[0, 3] - out[0, 1], math.exp(-2.0) * 32, rtol=1e-5)
    np.testing.assert_allclose(0.5 * (out[0, :2] + out[0, 2:]), [8, 16], atol=1e-5)


def test_decode_clips_to_canvas_h_w() -> None:
    # A non-square canvas (H 50, W 120) catches swapped axes.
    anchors = jnp.array([[-20.0, -20.0, 20.0, 20.0], [100.0, 30.0, 140.0, 70.0]])
    out = np.asarray(BoxCoder().decode(jnp.zeros((2, 4)), anchors, canvas=(50, 120)))
    np.testing.assert_allclose(out, [[0, 0, 20, 20], [100, 30, 120, 50]])
    unclipped = np.asarray(BoxCoder().decode(jnp.zeros((2, 4)), anchors))
    np.testing.assert_allclose(unclipped, anchors)
