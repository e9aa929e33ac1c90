"""Camera-aware distance (`model.camera_aware`): raw distance outputs -> metres per image.

A pinhole camera with focal length f (pixels) images an object of height H at distance d
with h = f H / d pixels; the same object through a camera of focal k f looks like one at
d / k through the first. So a network that reads distance off appearance predicts metres of
*the camera it was trained with*. The camera-aware model makes that camera explicit: its
distance output `raw` is metres in a reference camera of focal `f_ref` (pixels of the
network input), and

    metres = raw * focal_scale,   focal_scale = f_eff / f_ref   [B]

with f_eff the image's own focal length in network-input pixels (calib focal x the resize
factor the pipeline applied: `focal` of the batch). Horizontal focal (KITTI P2[0, 0]); the
resize is isotropic, so one factor serves both axes. A predicted sigma (log-scale output)
scales by the same factor. The factor is applied outside the Flax module, before the loss
and the decode, so the loss stays in metres (loss.distance_weight means what it means in
the plain model) and any distance loss works unchanged. Where f comes from, and f_ref:
`distinajax.data.focal_sources`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def focal_scale(focal: jax.Array, reference_focal: float) -> jax.Array:
    """focal [B] network-input px (0 where unknown: padding images) -> [B] float32 factor.
    Unknown focals give 1, so padding elements stay finite (they carry no weight). An image
    with exactly the reference focal gets exactly 1: XLA turns a division by a constant into
    a multiply by its rounded reciprocal (0.99999994 here), which would make a KITTI-
    calibrated run differ from the plain model by round-off."""
    focal = jnp.asarray(focal, jnp.float32)
    ref = jnp.float32(reference_focal)
    return jnp.where((focal > 0) & (focal != ref), focal / ref, 1.0)


def to_metres(outputs: dict[str, jax.Array], scale: jax.Array) -> dict[str, jax.Array]:
    """The model outputs with `distance` [B, A] (and `distance_log_scale` [B, A], sigma
    log-metres) turned from the reference camera into metres of each image: distance *
    scale[b], log-scale + log(scale[b]). scale [B] from `focal_scale`. Other keys pass."""
    if "distance" not in outputs:
        return outputs
    out = dict(outputs)
    s = jnp.asarray(scale, jnp.float32)[:, None]
    out["distance"] = outputs["distance"].astype(jnp.float32) * s
    if "distance_log_scale" in outputs:
        out["distance_log_scale"] = outputs["distance_log_scale"].astype(jnp.float32) \
            + jnp.log(s)
    return out


def make_to_metres(camera_aware: bool, reference_focal: float):
    """-> fn(outputs, batch_focal [B]) -> outputs in metres; the identity (not even a
    multiply by 1) for a plain model, so its numbers stay bit for bit what they were."""
    if not camera_aware:
        return lambda outputs, focal: outputs
    if not reference_focal > 0:
        raise ValueError(f"reference focal {reference_focal!r} must be > 0 (px)")
    return lambda outputs, focal: to_metres(outputs, focal_scale(focal, reference_focal))
