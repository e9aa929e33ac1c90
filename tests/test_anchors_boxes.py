"""Anchors (counts, order, hand-computed boxes), IoU and the box coder."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from distinajax.anchors import AnchorGenerator, base_anchors, grid_size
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
from distinajax.config import AnchorConfig

RATIOS = (0.5, 1.0, 2.0)
SCALES = (1.0, 2 ** (1 / 3), 2 ** (2 / 3))


def hand_anchor(cx: float, cy: float, size: float, ratio: float, scale: float) -> list[float]:
    """ratio = h / w at area (size * scale)^2: w = sqrt(area / ratio), h = w * ratio."""
    w = math.sqrt((size * scale) ** 2 / ratio)
    h = w * ratio
    return [cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2]


# ---------------------------------------------------------------------------------- anchors


@pytest.mark.parametrize("canvas", [(64, 128), (70, 100), (33, 65), (320, 1024)])
def test_per_level_counts_are_ceil_grid_times_nine(canvas: tuple[int, int]) -> None:
    anchors = AnchorGenerator()(canvas)
    h, w = canvas
    expected = [math.ceil(h / 2**lv) * math.ceil(w / 2**lv) * 9 for lv in (3, 4, 5, 6, 7)]
    assert list(anchors.counts) == expected
    assert anchors.num == sum(expected) == anchors.boxes.shape[0]
    assert anchors.boxes.dtype == np.float32 and anchors.boxes.shape[1] == 4
    # levels[] is a per-anchor tag in level order, matching the counts.
    want_levels = np.repeat(np.arange(3, 8), expected)
    np.testing.assert_array_equal(anchors.levels, want_levels)
    for lv in (3, 4, 5, 6, 7):
        assert grid_size(canvas, lv) == (math.ceil(h / 2**lv), math.ceil(w / 2**lv))


def test_first_level3_anchors_by_hand() -> None:
    anchors = AnchorGenerator(levels=(3,))((64, 128))
    # Level 3: stride 8, size 4 * 8 = 32, the first position is centred at (4, 4).
    w = math.sqrt(32**2 / 0.5)  # ratio 0.5, scale 1
    h = w * 0.5
    np.testing.assert_allclose(
        anchors.boxes[0], [4 - w / 2, 4 - h / 2, 4 + w / 2, 4 + h / 2], rtol=1e-6
    )
    np.testing.assert_allclose(anchors.boxes[0], [-18.627417, -7.3137085, 26.627417, 15.313708],
                               rtol=1e-6)
    # The nine anchors of the first position: ratio-major, scale-minor.
    want = [hand_anchor(4, 4, 32, r, s) for r in RATIOS for s in SCALES]
    np.testing.assert_allclose(anchors.boxes[:9], want, rtol=1e-5, atol=1e-5)


def test_order_ratio_major_scale_minor_and_positions_row_major() -> None:
    canvas = (64, 128)
    anchors = AnchorGenerator(levels=(3, 4))(canvas)
    b = anchors.boxes
    wh = np.stack([b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]], -1)
    # Index 1 is ratio 0.5 at the second scale; index 3 is ratio 1 at the first scale.
    np.testing.assert_allclose(wh[1], [math.sqrt((32 * SCALES[1]) ** 2 / 0.5),
                                       math.sqrt((32 * SCALES[1]) ** 2 / 0.5) * 0.5], rtol=1e-5)
    np.testing.assert_allclose(wh[3], [32, 32], rtol=1e-5)
    np.testing.assert_allclose(wh[8, 1] / wh[8, 0], 2.0, rtol=1e-5)  # last: ratio 2 (h / w)
    centres = 0.5 * (b[:, :2] + b[:, 2:])
    gh, gw = grid_size(canvas, 3)
    # Row-major: the second position moves along x, the row below comes after gw positions.
    np.testing.assert_allclose(centres[9], [12, 4], atol=1e-4)
    np.testing.assert_allclose(centres[9 * gw], [4, 12], atol=1e-4)
    np.testing.assert_allclose(centres[9 * (gh * gw) - 1], [(gw - 0.5) * 8, (gh - 0.5) * 8],
                               atol=1e-4)
    # Level 4 starts right after level 3: stride 16, size 64, centred at (8, 8).
    first4 = anchors.counts[0]
    assert anchors.levels[first4] == 4 and anchors.levels[first4 - 1] == 3
    np.testing.assert_allclose(b[first4 : first4 + 9], [hand_anchor(8, 8, 64, r, s)
                                                        for r in RATIOS for s in SCALES],
                               rtol=1e-5, atol=1e-4)


def test_base_anchors_and_from_config() -> None:
    base = base_anchors(32, RATIOS, SCALES)
    assert base.shape == (9, 4)
    np.testing.assert_allclose(base[:, :2], -base[:, 2:], atol=1e-6)  # centred on 0
    areas = (base[:, 2] - base[:, 0]) * (base[:, 3] - base[:, 1])
    np.testing.assert_allclose(areas, [(32 * s) ** 2 for _ in RATIOS for s in SCALES], rtol=1e-5)
    gen = AnchorGenerator.from_config(AnchorConfig(), (3, 5))
    assert gen.levels == (3, 5) and gen.num_per_location == 9
    direct = AnchorGenerator(levels=(3, 5))((70, 100))
    np.testing.assert_array_equal(gen((70, 100)).boxes, direct.boxes)


# ------------------------------------------------------------------------------------- IoU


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
