"""The NMS-free distance evaluation: fully jitted, vmapped over the batch, no host round trip.

For every valid ground-truth object, the anchors the matcher assigns to it (IoU >= fg_iou)
are candidates; the one with the highest score for the object's class gives the predicted
distance. Sums of absolute, squared, relative and squared-log errors are accumulated on the
device and reduced to MAE, RMSE, MRE and RMSLE at the end. Objects with no assigned anchor
are counted apart (`missed`): their share is the anchor recall, not a distance error.
Objects without a usable reference distance (not finite, or <= 0) are in neither count.
A model without a distance output (`model.variant=retinanet`) still gets `count`, `missed`
and the anchor recall; its distance metrics are None (`pairs` = 0), never numbers.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from distinajax.matching import Matcher

STAT_KEYS = ("count", "missed", "pairs", "abs", "sq", "rel", "sqlog", "delta1")


def per_object_predictions(
    outputs: dict[str, jax.Array],
    batch: dict[str, jax.Array],
    anchors: jax.Array,
    matcher: Matcher,
) -> tuple[jax.Array, jax.Array]:
    """-> (pred [B, M] distance of the best assigned anchor, has_anchor [B, M] bool).
    pred is NaN everywhere when `outputs` has no distance (a RetinaNet)."""
    matches = matcher.batched(
        anchors, batch["boxes"], batch["box_valid"],
        batch.get("ignore_boxes"), batch.get("ignore_valid"),
    )  # [B, A]
    m = batch["boxes"].shape[1]
    scores = jax.nn.sigmoid(outputs["cls_logits"].astype(jnp.float32))  # [B, A, K]
    labels = jnp.maximum(batch["labels"], 0)  # [B, M]

    def one(match, score, dist, label):
        assigned = match[:, None] == jnp.arange(m)[None, :]  # [A, M]
        s = jnp.take(score, label, axis=1)  # [A, M]: each anchor's score for object m's class
        s = jnp.where(assigned, s, -jnp.inf)
        best = jnp.argmax(s, axis=0)  # [M]
        return dist[best], jnp.any(assigned, axis=0)

    dist = outputs.get("distance")
    if dist is None:
        dist = jnp.full(scores.shape[:2], jnp.nan, jnp.float32)
    return jax.vmap(one)(matches, scores, dist.astype(jnp.float32), labels)


def distance_stats(
    outputs: dict[str, jax.Array],
    batch: dict[str, jax.Array],
    anchors: jax.Array,
    matcher: Matcher,
) -> dict[str, jax.Array]:
    """Sums over one batch (add them across batches, then `reduce_stats`). `count`: objects
    with an assigned anchor; `pairs`: those whose errors are in the sums (= count, or 0 for
    a model without a distance output)."""
    pred, has = per_object_predictions(outputs, batch, anchors, matcher)
    valid = batch["box_valid"]
    if "valid" in batch:  # padding images of the last evaluation batch
        valid = valid & batch["valid"][:, None]
    target = batch["distances"].astype(jnp.float32)
    # Only objects with a usable reference distance count, as in the paper protocol; the
    # same filter on `missed` keeps anchor_recall = count / (count + missed) over one set.
    valid = valid & (target > 0) & jnp.isfinite(target)
    use = valid & has
    found = jnp.sum(use.astype(jnp.float32))
    if "distance" not in outputs:
        use = jnp.zeros_like(use)  # nothing to compare: no error sums, `pairs` 0
    w = use.astype(jnp.float32)
    safe_t = jnp.where(use, target, 1.0)
    p = jnp.where(use, pred, 1.0)
    err = p - safe_t
    pc = jnp.maximum(p, 0.0)
    ratio = jnp.maximum(pc / safe_t, safe_t / jnp.maximum(pc, 1e-6))
    return {
        "count": found,
        "missed": jnp.sum((valid & ~has).astype(jnp.float32)),
        "pairs": jnp.sum(w),
        "abs": jnp.sum(jnp.abs(err) * w),
        "sq": jnp.sum(err**2 * w),
        "rel": jnp.sum(jnp.abs(err) / safe_t * w),
        "sqlog": jnp.sum((jnp.log1p(pc) - jnp.log1p(safe_t)) ** 2 * w),
        "delta1": jnp.sum((ratio < 1.25).astype(jnp.float32) * w),
    }


def add_stats(a: dict | None, b: dict) -> dict:
    return dict(b) if a is None else {k: a[k] + b[k] for k in a}


def reduce_stats(stats: dict) -> dict[str, float | None]:
    """Sums -> {MAE, RMSE, MRE, RMSLE, delta1, count, missed, anchor_recall}. The distance
    metrics are None without a pair (no object, or no distance output), anchor_recall
    without an object."""
    s = {k: float(np.asarray(v)) for k, v in stats.items()}
    total = s["count"] + s["missed"]
    out: dict[str, float | None] = {
        "count": s["count"],
        "missed": s["missed"],
        "anchor_recall": (s["count"] / total) if total else None,
    }
    n = s.get("pairs", s["count"])
    if n == 0:
        out.update(MAE=None, RMSE=None, MRE=None, RMSLE=None, delta1=None)
        return out
    out.update(
        MAE=s["abs"] / n,
        RMSE=float(np.sqrt(s["sq"] / n)),
        MRE=s["rel"] / n,
        RMSLE=float(np.sqrt(s["sqlog"] / n)),
        delta1=s["delta1"] / n,
    )
    return out
