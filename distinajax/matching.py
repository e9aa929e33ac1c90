"""Anchor-to-ground-truth matching, pure and vmapped over the batch.

Convention as torchvision's `Matcher`: a match index >= 0 names a ground-truth box,
`BACKGROUND` (-1) is a negative, `IGNORE` (-2) contributes to no loss.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from distinajax.boxes import BoxCoder, pairwise_ioa, pairwise_iou

BACKGROUND = -1
IGNORE = -2
# A non-positive anchor (and, in evaluation, a non-TP detection) covering at least this share
# of its own area with a DontCare/ignore region is ignored: one rule for training and metrics.
DONTCARE_IOF_THRESHOLD = 0.5


def first_max(x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """x [N, M] -> (its maximum over M [N], the first column holding it [N] int32):
    jnp.max and jnp.argmax over the last axis for arrays without NaN, as two plain
    reductions. XLA's CPU code for the argmax (a reduction over value and index pairs) took
    8.2 ms for the IoUs of one 320x1024 image (61416 anchors, 32 boxes) against 1.6 for
    this. M = 0 gives (-1, 0): no box, background."""
    if x.shape[-1] == 0:
        return jnp.full(x.shape[:-1], -1.0, x.dtype), jnp.zeros(x.shape[:-1], jnp.int32)
    best = jnp.max(x, axis=-1)
    cols = jnp.arange(x.shape[-1], dtype=jnp.int32)
    return best, jnp.min(jnp.where(x == best[..., None], cols, x.shape[-1]), axis=-1)


class Matcher:
    """IoU >= fg_iou: positive; < bg_iou: background; between: ignored.

    DontCare (and every other ignore region, e.g. objects beyond `data.max_boxes`): an
    anchor that is not positive and whose intersection with some ignore region covers at
    least `ignore_iof` of the *anchor's own area* is ignored, never a negative (0: never).
    That is the evaluator's rule for detections (`evaluation.voc_matching`, criterion
    "iof", threshold `DONTCARE_IOF_THRESHOLD`), so what evaluation would not count as a
    false positive is not trained as background either: a small anchor inside a large
    DontCare region has a tiny IoU with it but an intersection-over-own-area of 1.
    `allow_low_quality`: each ground truth also claims the anchors of its highest IoU
    (torchvision's rule; off by default, as in the reference).
    """

    def __init__(self, fg_iou: float = 0.5, bg_iou: float = 0.4,
                 allow_low_quality: bool = False,
                 ignore_iof: float = DONTCARE_IOF_THRESHOLD):
        if not 0 < bg_iou <= fg_iou <= 1:
            raise ValueError(f"need 0 < bg_iou <= fg_iou <= 1, got {bg_iou}, {fg_iou}")
        if not 0 <= ignore_iof <= 1:
            raise ValueError(f"need 0 <= ignore_iof <= 1 (0: no ignore rule), got {ignore_iof}")
        self.fg_iou, self.bg_iou, self.allow_low_quality = fg_iou, bg_iou, allow_low_quality
        self.ignore_iof = ignore_iof

    @classmethod
    def from_config(cls, anchor_cfg) -> Matcher:
        return cls(anchor_cfg.fg_iou, anchor_cfg.bg_iou, anchor_cfg.allow_low_quality,
                   anchor_cfg.ignore_iof)

    def __call__(
        self,
        anchors: jax.Array,
        gt_boxes: jax.Array,
        gt_valid: jax.Array,
        ignore_boxes: jax.Array | None = None,
        ignore_valid: jax.Array | None = None,
    ) -> jax.Array:
        """One image. anchors [A, 4], gt_boxes [M, 4], gt_valid [M] bool,
        ignore_boxes [D, 4], ignore_valid [D] -> matches [A] int32."""
        iou = pairwise_iou(anchors, gt_boxes)  # [A, M]
        iou = jnp.where(gt_valid[None, :], iou, -1.0)
        best, idx = first_max(iou)
        matches = jnp.where(
            best >= self.fg_iou, idx,
            jnp.where(best < self.bg_iou, BACKGROUND, IGNORE),
        ).astype(jnp.int32)
        if self.allow_low_quality and iou.shape[1]:
            per_gt_best = jnp.max(iou, axis=0)  # [M]
            is_best = (iou == per_gt_best[None, :]) & (per_gt_best[None, :] > 0) & gt_valid[None]
            matches = jnp.where(jnp.any(is_best, axis=1), idx, matches)
        if ignore_boxes is not None and ignore_boxes.shape[0] and self.ignore_iof > 0:
            dc = pairwise_ioa(anchors, ignore_boxes)  # [A, D] over the anchor's area
            if ignore_valid is not None:
                dc = jnp.where(ignore_valid[None, :], dc, 0.0)
            dontcare = (matches < 0) & (jnp.max(dc, axis=1) >= self.ignore_iof)
            matches = jnp.where(dontcare, IGNORE, matches)
        return matches

    def batched(
        self,
        anchors: jax.Array,
        gt_boxes: jax.Array,
        gt_valid: jax.Array,
        ignore_boxes: jax.Array | None = None,
        ignore_valid: jax.Array | None = None,
    ) -> jax.Array:
        """anchors [A, 4] shared; gt_boxes [B, M, 4] ... -> matches [B, A]."""
        if ignore_boxes is None:
            return jax.vmap(lambda g, v: self(anchors, g, v))(gt_boxes, gt_valid)
        return jax.vmap(lambda g, v, ib, iv: self(anchors, g, v, ib, iv))(
            gt_boxes, gt_valid, ignore_boxes, ignore_valid
        )


def assign_targets(
    anchors: jax.Array,
    batch: dict[str, jax.Array],
    matcher: Matcher,
    coder: BoxCoder | None = None,
) -> dict[str, jax.Array]:
    """Per-anchor training targets for a batch.

    batch: boxes [B, M, 4], labels [B, M], distances [B, M], box_valid [B, M],
    optional ignore_boxes [B, D, 4], ignore_valid [B, D].
    Returns matches [B, A] (>= 0, -1, -2), labels [B, A] (class id, -1 background,
    -2 ignore), box [B, A, 4] encoded deltas, distance [B, A] metres. The box and distance
    targets of non-positive anchors are placeholders (their loss weight is 0).
    """
    coder = coder or BoxCoder()
    matches = matcher.batched(
        anchors, batch["boxes"], batch["box_valid"],
        batch.get("ignore_boxes"), batch.get("ignore_valid"),
    )
    boxes, gt_labels, distances = batch["boxes"], batch["labels"], batch["distances"]
    if boxes.shape[1] == 0:
        # No box slots at all (max_boxes = 0): the gathers below need one row to read. Every
        # anchor is background or ignored then, so the placeholder never reaches a loss.
        b = boxes.shape[0]
        boxes = jnp.zeros((b, 1, 4), boxes.dtype)
        gt_labels = jnp.zeros((b, 1), gt_labels.dtype)
        distances = jnp.zeros((b, 1), distances.dtype)
    safe = jnp.maximum(matches, 0)
    take = jax.vmap(lambda x, i: x[i])
    labels = jnp.where(matches >= 0, take(gt_labels, safe), matches).astype(jnp.int32)
    gt = take(boxes, safe)  # [B, A, 4]
    return {
        "matches": matches,
        "labels": labels,
        "box": coder.encode(gt, anchors[None]),
        "distance": take(distances, safe).astype(jnp.float32),
    }
