"""Box utilities: areas, IoU and intersection over area, and the anchor box coder.

Boxes are x1y1x2y2 in pixels. Each overlap formula is written once against an array module
(`xp`: `jax.numpy` or `numpy`) so training (jax: anchor matching, anchor coverage) and
evaluation (numpy, float64: the paper protocol, the input pipeline's box sizes) compute
exactly the same thing, in the same order of operations.
"""

from __future__ import annotations

import math
from types import ModuleType
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

BOX_STDS = (0.1, 0.1, 0.2, 0.2)
# torchvision's clamp: exp() of a larger dw/dh would make boxes of > 1000/16 anchors.
DWH_CLAMP = math.log(1000.0 / 16)


def _area(xp: ModuleType, boxes: Any) -> Any:
    """[..., 4] -> [...]; degenerate boxes have area 0."""
    return xp.clip(boxes[..., 2] - boxes[..., 0], 0, None) * xp.clip(
        boxes[..., 3] - boxes[..., 1], 0, None)


def _intersection(xp: ModuleType, a: Any, b: Any) -> Any:
    """[N, 4] x [M, 4] -> [N, M] intersection areas."""
    lt = xp.maximum(a[:, None, :2], b[None, :, :2])
    rb = xp.minimum(a[:, None, 2:], b[None, :, 2:])
    wh = xp.clip(rb - lt, 0, None)
    return wh[..., 0] * wh[..., 1]


def _ratio(xp: ModuleType, num: Any, den: Any) -> Any:
    """num / den where den > 0, else 0 (never NaN: the inner `where` keeps 0/0 out)."""
    return xp.where(den > 0, num / xp.where(den > 0, den, 1.0), 0.0)


def _iou(xp: ModuleType, a: Any, b: Any) -> Any:
    inter = _intersection(xp, a, b)
    union = _area(xp, a)[:, None] + _area(xp, b)[None, :] - inter
    return _ratio(xp, inter, union)


def _ioa(xp: ModuleType, a: Any, b: Any) -> Any:
    return _ratio(xp, _intersection(xp, a, b), _area(xp, a)[:, None])


def box_area(boxes: jax.Array) -> jax.Array:
    """[..., 4] -> [...]"""
    return _area(jnp, boxes)


def pairwise_iou(a: jax.Array, b: jax.Array) -> jax.Array:
    """IoU of [N, 4] and [M, 4] boxes -> [N, M]; 0 where the union is empty."""
    return _iou(jnp, a, b)


def pairwise_ioa(a: jax.Array, b: jax.Array) -> jax.Array:
    """Intersection over the area of the *first* box: [N, 4] x [M, 4] -> [N, M]; 0 where a
    box of `a` has no area (the DontCare rule of training and evaluation)."""
    return _ioa(jnp, a, b)


def box_area_np(boxes: np.ndarray) -> np.ndarray:
    """numpy twin of `box_area`, in the boxes' own dtype: [..., 4] -> [...]."""
    return _area(np, np.asarray(boxes))


def pairwise_iou_np(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """numpy twin of `pairwise_iou`, in float64: [N, 4] x [M, 4] -> [N, M]."""
    return _iou(np, np.asarray(a, np.float64), np.asarray(b, np.float64))


def pairwise_ioa_np(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """numpy twin of `pairwise_ioa`, in float64: [N, 4] x [M, 4] -> [N, M]."""
    return _ioa(np, np.asarray(a, np.float64), np.asarray(b, np.float64))


class BoxCoder:
    """Encodes boxes as (dx, dy, dw, dh) offsets from anchors, divided by `stds`.

    dx = (cx - cx_a) / w_a, dw = log(w / w_a), as the reference (widths are x2 - x1).
    """

    def __init__(self, stds: tuple[float, float, float, float] = BOX_STDS,
                 clamp: float = DWH_CLAMP):
        self.stds = stds
        self.clamp = clamp

    def encode(self, boxes: jax.Array, anchors: jax.Array) -> jax.Array:
        """boxes, anchors [..., 4] -> deltas [..., 4]."""
        aw = anchors[..., 2] - anchors[..., 0]
        ah = anchors[..., 3] - anchors[..., 1]
        ax = anchors[..., 0] + 0.5 * aw
        ay = anchors[..., 1] + 0.5 * ah
        # Degenerate (zero-size) ground truth would give log(0): keep widths >= 1 px.
        w = jnp.maximum(boxes[..., 2] - boxes[..., 0], 1.0)
        h = jnp.maximum(boxes[..., 3] - boxes[..., 1], 1.0)
        x = 0.5 * (boxes[..., 0] + boxes[..., 2])
        y = 0.5 * (boxes[..., 1] + boxes[..., 3])
        d = jnp.stack([(x - ax) / aw, (y - ay) / ah, jnp.log(w / aw), jnp.log(h / ah)], -1)
        return d / jnp.asarray(self.stds, d.dtype)

    def decode(
        self, deltas: jax.Array, anchors: jax.Array, canvas: tuple[int, int] | None = None
    ) -> jax.Array:
        """deltas, anchors [..., 4] -> boxes [..., 4], clipped to canvas (H, W) when given."""
        d = deltas * jnp.asarray(self.stds, deltas.dtype)
        aw = anchors[..., 2] - anchors[..., 0]
        ah = anchors[..., 3] - anchors[..., 1]
        ax = anchors[..., 0] + 0.5 * aw
        ay = anchors[..., 1] + 0.5 * ah
        x = ax + d[..., 0] * aw
        y = ay + d[..., 1] * ah
        w = jnp.exp(jnp.minimum(d[..., 2], self.clamp)) * aw
        h = jnp.exp(jnp.minimum(d[..., 3], self.clamp)) * ah
        boxes = jnp.stack([x - 0.5 * w, y - 0.5 * h, x + 0.5 * w, y + 0.5 * h], -1)
        if canvas is not None:
            hi = jnp.asarray([canvas[1], canvas[0], canvas[1], canvas[0]], boxes.dtype)
            boxes = jnp.clip(boxes, 0.0, hi)
        return boxes
