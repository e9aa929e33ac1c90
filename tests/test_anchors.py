"""Anchors: counts per level, order, boxes computed by hand, the config's sizes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from distinajax.anchors import AnchorGenerator, base_anchors, grid_size
from distinajax.config import AnchorConfig

RATIOS = (0.5, 1.0, 2.0)
SCALES = (1.0, 2 ** (1 / 3), 2 ** (2 / 3))


def hand_anchor(cx: float, cy: float, size: float, ratio: float, scale: float) -> list[float]:
    """ratio = h / w at area (size * scale)^2: w = sqrt(area / ratio), h = w * ratio."""
    w = math.sqrt((size * scale) ** 2 / ratio)
    h = w * ratio
    return [cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2]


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
