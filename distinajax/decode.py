"""Decoding on the device: sigmoid, top-k over (anchor, class) and box decode.

Jitted and batched with fixed sizes, so it runs inside an exported function too. What it
keeps goes to NMS (`distinajax.nms` on the device, or `inference/postprocess.py` on the
host).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from distinajax.boxes import BoxCoder
from distinajax.losses import sigma_from_log_scale


def make_decode_fn(
    anchors: np.ndarray,
    anchor_levels: np.ndarray,
    canvas: tuple[int, int],
    *,
    pre_nms_topk: int = 1000,
) -> Callable[[dict[str, jax.Array]], dict[str, jax.Array]]:
    """-> jitted fn(outputs) -> {boxes [B, T, 4] canvas px, scores [B, T], labels [B, T],
    distances [B, T], levels [B, T]}, T = min(pre_nms_topk, A * K), sorted by score, and
    sigmas [B, T] (metres: b for Laplace, s for Gaussian) when the outputs hold
    distance_log_scale (`model.distance_uncertainty`).
    Outputs without `distance` (a RetinaNet) decode to NaN distances: the metrics leave
    non-finite pairs out (None), predict writes null and paints '? m'."""
    anchors_j = jnp.asarray(anchors)
    levels_j = jnp.asarray(anchor_levels)
    coder = BoxCoder()

    @jax.jit
    def decode(outputs: dict[str, jax.Array]) -> dict[str, jax.Array]:
        logits = outputs["cls_logits"].astype(jnp.float32)  # [B, A, K]
        b, a, k = logits.shape
        t = min(pre_nms_topk, a * k)
        # top-k on logits: sigmoid is monotone, so only the kept ones need it.
        top, idx = jax.lax.top_k(logits.reshape(b, a * k), t)
        anchor_idx, label = idx // k, idx % k
        deltas = jnp.take_along_axis(outputs["box_deltas"], anchor_idx[..., None], axis=1)
        boxes = coder.decode(deltas, anchors_j[anchor_idx], canvas)
        if "distance" in outputs:
            dist = jnp.take_along_axis(outputs["distance"], anchor_idx, axis=1)
        else:
            dist = jnp.full(anchor_idx.shape, jnp.nan, jnp.float32)
        out = {
            "boxes": boxes,
            "scores": jax.nn.sigmoid(top),
            "labels": label.astype(jnp.int32),
            "distances": dist.astype(jnp.float32),
            "levels": levels_j[anchor_idx],
        }
        if "distance_log_scale" in outputs:  # the same clamp as the loss: one meaning of sigma
            log_s = jnp.take_along_axis(outputs["distance_log_scale"], anchor_idx, axis=1)
            out["sigmas"] = sigma_from_log_scale(log_s.astype(jnp.float32))
        return out

    return decode
