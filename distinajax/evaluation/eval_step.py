"""Jitted evaluation steps: validation losses + NMS-free sums (+ decode) from one forward
pass, and the plain inference forward pass."""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

from distinajax.boxes import BoxCoder
from distinajax.evaluation.nms_free import distance_stats
from distinajax.matching import Matcher, assign_targets
from distinajax.xla_options import compiler_options, model_dtype


def make_eval_step(
    model, loss_fn: Callable, anchors: jax.Array, matcher: Matcher,
    decode_fn: Callable | None = None, to_metres: Callable | None = None,
    xla_scheduler: str = "auto", xla_ynnpack: str = "auto",
) -> Callable[[dict, dict], tuple]:
    """Jitted validation step: per-image losses (padding images weighted 0) and the sums of
    the NMS-free distance metrics -> (loss sums, distance sums[, decoded]). Divide loss sums
    by `images`, reduce distance sums with `nms_free.reduce_stats`. With `decode_fn`
    (decode.make_decode_fn) the same forward pass also returns the top-k detections.
    to_metres: a camera-aware model's `distinajax.camera.make_to_metres`, applied with the
    batch's `focal` [B] before everything else: losses, distances and sigmas in metres.
    xla_scheduler, xla_ynnpack: the CPU compiler's operation order and kernel library
    (`xla_options.compiler_options`, as a program without gradients)."""
    anchors = jnp.asarray(anchors)
    coder = BoxCoder()

    def step(variables: dict, batch: dict) -> tuple[dict, dict]:
        outputs = model.apply(variables, batch["image"], train=False)
        if to_metres is not None:
            outputs = to_metres(outputs, batch["focal"])
        targets = assign_targets(anchors, batch, matcher, coder)

        def per_image(out, tgt):
            add_b = lambda t: jax.tree.map(lambda x: x[None], t)  # noqa: E731
            return loss_fn(add_b(out), add_b(tgt))[1]

        terms = jax.vmap(per_image)(outputs, targets)  # each [B]
        valid = batch.get("valid", jnp.ones(batch["image"].shape[:1], bool)).astype(jnp.float32)
        has_pos = (terms["num_pos"] > 0).astype(jnp.float32) * valid
        sums = {
            "images": jnp.sum(valid),
            "images_with_objects": jnp.sum(has_pos),
            "cls": jnp.sum(terms["cls"] * valid),
            "box": jnp.sum(terms["box"] * valid),
            "distance": jnp.sum(terms["distance"] * has_pos),
        }
        stats = distance_stats(outputs, batch, anchors, matcher)
        if decode_fn is None:
            return sums, stats
        return sums, stats, decode_fn(outputs)

    return jax.jit(step, compiler_options=compiler_options(
        xla_scheduler, xla_ynnpack, "inference", dtype=model_dtype(model)))
