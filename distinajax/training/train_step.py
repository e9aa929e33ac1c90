"""The jitted train step over fixed shapes (evaluation steps: `evaluation/eval_step.py`).

The model, loss and matcher are closed over, so a step is `(state, batch) -> (state, metrics)`:
compiled once per run, with the state donated.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import optax

from distinajax.boxes import BoxCoder
from distinajax.matching import Matcher, assign_targets
from distinajax.runs.state import TrainState
from distinajax.xla_options import compiler_options, model_dtype

LOSS_TERMS = ("cls", "box", "distance")


def _apply(model, params, batch_stats, images, train: bool):
    variables = {"params": params}
    if batch_stats:
        variables["batch_stats"] = batch_stats
    if train and batch_stats:
        out, updated = model.apply(variables, images, train=True, mutable=["batch_stats"])
        return out, updated["batch_stats"]
    return model.apply(variables, images, train=train), batch_stats


def make_train_step(
    model,
    tx: optax.GradientTransformation,
    schedule: optax.Schedule,
    loss_fn: Callable,
    anchors: jax.Array,
    matcher: Matcher,
    *,
    skip_nonfinite: bool = False,
    donate: bool = True,
    to_metres: Callable[[dict, jax.Array], dict] | None = None,
    xla_scheduler: str = "auto",
    xla_ynnpack: str = "auto",
) -> Callable[[TrainState, dict], tuple[TrainState, dict]]:
    """Builds the jitted step: value_and_grad of the total loss, clip + Adam update.

    to_metres: `distinajax.camera.make_to_metres` of a camera-aware model, applied to the
    outputs with the batch's `focal` [B] before the loss (so the loss is in metres); None
    for a plain model (the outputs go to the loss untouched).

    xla_scheduler: runtime.XLA_SCHEDULERS (--xla-scheduler), the CPU compiler's operation
    order (`distinajax.memory.xla_scheduler_options`; "auto": memory-optimised on CPU).
    xla_ynnpack: runtime.XLA_YNNPACK (--xla-ynnpack), whether the CPU backend's kernels are
    YNNPACK's (`distinajax.xla_options`; "auto": the convolutions on XLA's own).

    Returned metrics: loss, cls, box, distance (0 for a model without a distance output,
    `model.variant=retinanet`), num_pos, grad_norm, learning_rate, and
    `finite` (1.0 when every term and the gradient norm are finite). With `skip_nonfinite`
    a non-finite step leaves the state unchanged but for the step counter.
    """
    anchors = jnp.asarray(anchors)
    coder = BoxCoder()

    def step(state: TrainState, batch: dict) -> tuple[TrainState, dict]:
        targets = assign_targets(anchors, batch, matcher, coder)

        def objective(params):
            outputs, new_stats = _apply(
                model, params, state.batch_stats, batch["image"], train=True
            )
            if to_metres is not None:
                outputs = to_metres(outputs, batch["focal"])
            loss, terms = loss_fn(outputs, targets)
            return loss, (terms, new_stats)

        (_, (terms, new_stats)), grads = jax.value_and_grad(objective, has_aux=True)(
            state.params
        )
        grad_norm = optax.tree.norm(grads)
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        finite = jnp.isfinite(grad_norm)
        for k in ("loss", *LOSS_TERMS):
            finite &= jnp.isfinite(terms[k])
        new_state = state.replace(
            step=state.step + 1, params=params, batch_stats=new_stats, opt_state=opt_state
        )
        if skip_nonfinite:
            keep = lambda new, old: jnp.where(finite, new, old)  # noqa: E731
            new_state = state.replace(
                step=state.step + 1,
                params=jax.tree.map(keep, params, state.params),
                batch_stats=jax.tree.map(keep, new_stats, state.batch_stats),
                opt_state=jax.tree.map(keep, opt_state, state.opt_state),
            )
        metrics = dict(terms)
        metrics.update(
            grad_norm=grad_norm,
            learning_rate=jnp.asarray(schedule(state.step), jnp.float32),
            finite=finite.astype(jnp.float32),
        )
        return new_state, metrics

    return jax.jit(step, donate_argnums=(0,) if donate else (),
                   compiler_options=compiler_options(xla_scheduler, xla_ynnpack, "train",
                                                     dtype=model_dtype(model)))
