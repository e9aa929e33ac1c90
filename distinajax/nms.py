"""Class-wise NMS on the device: jitted, batched, fixed size (padded, with a `valid` mask).

Input is the output of `distinajax.decode.make_decode_fn` (boxes [B, T, 4], scores, labels,
distances, levels [B, T], and sigmas [B, T] with `model.distance_uncertainty`); output
holds the same keys with D = `max_detections` entries per image, highest score first, plus
`valid` [B, D]. It runs inside the exported function (`interop.export`) and, where it
measured at least as fast as the host NMS, in evaluation and predict (`resolve_nms`).

Greedy NMS as OpenCV's `cv2.dnn.NMSBoxesBatched` does it (`inference/postprocess.py`, the
reference it is tested against), one kept box per loop step instead of one candidate:

- candidates: score > `score_threshold` (strict) and area > 0 (see DEGENERATE_AREA);
- each step keeps the best remaining candidate of every image; ties in score go to the
  lower index (`argmax` returns the first maximum; OpenCV stable-sorts by score, so it
  visits equal scores in index order too);
- it suppresses the remaining candidates of the same label with IoU > `iou_threshold`
  (strict; IoU exactly at the threshold survives, as in OpenCV);
- the loop stops after D steps or when no image has a candidate left.

Class-wise by a label mask on the IoU, which is what the coordinate offset of OpenCV
(`label * (max coordinate + 1)`) computes, without float32 losing the low bits of the
coordinates to an offset of up to 8 * 1025 px. Measured in `benchmarks/bench_nms.py` (CPU):
the offset variant is no faster, one loop per class is 2x slower at 100 kept per image.

IoU is float32 here and float64 in OpenCV: a pair whose IoU lies within float32 rounding
(~1e-7) of the threshold can be decided differently; integer boxes never are.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from distinajax.boxes import box_area, pairwise_iou
from distinajax.config import NMS_SETTINGS

# A box of area <= this (float64 epsilon) is no candidate: OpenCV's IoU treats two such
# boxes as fully overlapping whatever their class and position, and a box without area can
# never match an object. Both NMS paths drop them.
DEGENERATE_AREA = float(np.finfo(np.float64).eps)

# eval.nms=auto: the NMS path per JAX backend that measured at least as fast
# (benchmarks/bench_nms.py; docs/performance.md, "NMS on the device vs the host").
# cpu, 2026-12-15, 2-core Xeon development machine (load 3.5-4.8 from other jobs), 320x1024
# canvas, top-1000 decode, 8 classes, median of 30, ms per batch from the network outputs
# to Detections, decode included (decode alone 2.8 ms at batch 1):
#   trained-like scores, 12 kept/img:  batch 1  device 3.06  host 3.51
#                                      batch 8  device 24.5  host 28.4
#   uniform scores, 100 kept/img:      batch 1  device 5.28  host 10.35
#                                      batch 8  device 28.1  host 63.0
# Backends not measured yet (gpu, tpu) keep the host NMS until a measurement says otherwise.
AUTO_NMS = {"cpu": "device"}


def resolve_nms(setting: str, backend: str | None = None) -> str:
    """eval.nms ('auto' | 'device' | 'host') -> 'device' or 'host' for `backend` (default:
    jax.default_backend()); 'auto' follows AUTO_NMS."""
    if setting not in NMS_SETTINGS:
        raise ValueError(f"nms={setting!r} is not valid; choose one of {list(NMS_SETTINGS)}")
    if setting != "auto":
        return setting
    return AUTO_NMS.get(backend or jax.default_backend(), "host")


def _iou_one_to_many(box: jax.Array, boxes: jax.Array) -> jax.Array:
    """box [B, 4], boxes [B, T, 4] -> IoU [B, T] (boxes.pairwise_iou, per image)."""
    return jax.vmap(lambda a, b: pairwise_iou(a[None], b)[0])(box, boxes)


def nms_indices(
    boxes: jax.Array,
    scores: jax.Array,
    labels: jax.Array,
    *,
    score_threshold: float = 0.05,
    iou_threshold: float = 0.5,
    max_detections: int = 100,
) -> tuple[jax.Array, jax.Array]:
    """Class-wise greedy NMS of a batch -> (indices [B, D] int32 into T, valid [B, D] bool).

    boxes [B, T, 4] x1y1x2y2 (x1 <= x2, y1 <= y2), scores [B, T], labels [B, T] int.
    Kept indices come highest score first; the invalid tail holds -1. Traceable (jit,
    jax.export with a symbolic B); the loop runs at most D steps.
    """
    b, t = scores.shape
    d = int(max_detections)
    scores = scores.astype(jnp.float32)
    alive = (scores > score_threshold) & (box_area(boxes) > DEGENERATE_AREA)
    positions = jnp.arange(t, dtype=jnp.int32)

    def cond(carry):
        i, alive, _ = carry
        return (i < d) & jnp.any(alive)

    def body(carry):
        i, alive, keep = carry
        has = jnp.any(alive, axis=1)  # [B]
        best = jnp.argmax(jnp.where(alive, scores, -jnp.inf), axis=1).astype(jnp.int32)
        box = jnp.take_along_axis(boxes, best[:, None, None], axis=1)[:, 0]  # [B, 4]
        label = jnp.take_along_axis(labels, best[:, None], axis=1)  # [B, 1]
        over = (_iou_one_to_many(box, boxes) > iou_threshold) & (labels == label)
        alive = alive & ~over & (positions != best[:, None])
        keep = jax.lax.dynamic_update_slice(
            keep, jnp.where(has, best, -1)[:, None], (jnp.int32(0), i))
        return i + 1, alive, keep

    keep = jnp.full((b, d), -1, jnp.int32)
    _, _, keep = jax.lax.while_loop(cond, body, (jnp.int32(0), alive, keep))
    return keep, keep >= 0


# What an invalid (padding) entry holds, per key; other keys pad with 0.
_PAD = {"labels": -1, "levels": -1}


def apply_nms(
    decoded: dict[str, jax.Array],
    *,
    score_threshold: float = 0.05,
    iou_threshold: float = 0.5,
    max_detections: int = 100,
) -> dict[str, jax.Array]:
    """decode output -> the same keys with D = max_detections entries per image ([B, D, 4]
    boxes, [B, D] the rest), highest score first, plus `valid` [B, D]. Padding entries
    hold 0 (labels and levels -1). Traceable; `make_nms_fn` is the jitted form."""
    idx, valid = nms_indices(decoded["boxes"], decoded["scores"], decoded["labels"],
                             score_threshold=score_threshold, iou_threshold=iou_threshold,
                             max_detections=max_detections)
    safe = jnp.maximum(idx, 0)
    out: dict[str, jax.Array] = {}
    for key, x in decoded.items():
        gather = safe.reshape(safe.shape + (1,) * (x.ndim - 2))
        got = jnp.take_along_axis(x, gather, axis=1)
        mask = valid.reshape(valid.shape + (1,) * (x.ndim - 2))
        out[key] = jnp.where(mask, got, jnp.asarray(_PAD.get(key, 0), x.dtype))
    out["valid"] = valid
    return out


def make_nms_fn(
    *, score_threshold: float = 0.05, iou_threshold: float = 0.5, max_detections: int = 100,
) -> Callable[[dict[str, jax.Array]], dict[str, jax.Array]]:
    """-> jitted fn(decoded) -> `apply_nms` output."""
    return jax.jit(lambda decoded: apply_nms(
        decoded, score_threshold=score_threshold, iou_threshold=iou_threshold,
        max_detections=max_detections))


def with_device_nms(
    decode_fn: Callable[[dict[str, jax.Array]], dict[str, jax.Array]],
    *, score_threshold: float = 0.05, iou_threshold: float = 0.5, max_detections: int = 100,
) -> Callable[[dict[str, jax.Array]], dict[str, jax.Array]]:
    """decode_fn (make_decode_fn) then the device NMS, as one jitted fn(outputs)."""
    return jax.jit(lambda outputs: apply_nms(
        decode_fn(outputs), score_threshold=score_threshold, iou_threshold=iou_threshold,
        max_detections=max_detections))
