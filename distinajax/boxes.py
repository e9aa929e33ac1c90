"""Box utilities: IoU and the anchor box coder. Boxes are x1y1x2y2 in pixels."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

BOX_STDS = (0.1, 0.1, 0.2, 0.2)
# torchvision's clamp: exp() of a larger dw/dh would make boxes of > 1000/16 anchors.
DWH_CLAMP = math.log(1000.0 / 16)


def box_area(boxes: jax.Array) -> jax.Array:
    """[..., 4] -> [...]"""
    return jnp.clip(boxes[..., 2] - boxes[..., 0], 0) * jnp.clip(boxes[..., 3] - boxes[..., 1], 0)


def pairwise_iou(a: jax.Array, b: jax.Array) -> jax.Array:
    """IoU of [N, 4] and [M, 4] boxes -> [N, M]; 0 where the union is empty."""
    lt = jnp.maximum(a[:, None, :2], b[None, :, :2])
    rb = jnp.minimum(a[:, None, 2:], b[None, :, 2:])
    wh = jnp.clip(rb - lt, 0)
    inter = wh[..., 0] * wh[..., 1]
    union = box_area(a)[:, None] + box_area(b)[None, :] - inter
    return jnp.where(union > 0, inter / jnp.where(union > 0, union, 1.0), 0.0)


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
