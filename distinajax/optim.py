"""Optimiser and learning-rate schedule from an OptimConfig (optax throughout)."""

from __future__ import annotations

import jax
import optax

from distinajax.config import OptimConfig


def make_schedule(cfg: OptimConfig, total_steps: int) -> optax.Schedule:
    """Constant or cosine decay, each with an optional linear warm-up from 0."""
    warm = max(int(cfg.warmup_steps), 0)
    if cfg.schedule == "cosine":
        return optax.warmup_cosine_decay_schedule(
            init_value=0.0 if warm else cfg.learning_rate,
            peak_value=cfg.learning_rate,
            warmup_steps=warm,
            decay_steps=max(total_steps, warm + 1),
            end_value=cfg.learning_rate * 0.01,
        )
    if warm:
        return optax.join_schedules(
            [optax.linear_schedule(0.0, cfg.learning_rate, warm),
             optax.constant_schedule(cfg.learning_rate)],
            [warm],
        )
    return optax.constant_schedule(cfg.learning_rate)


def _decay_mask(params):
    """Weight decay on conv/dense kernels only, never on norms or biases."""
    return jax.tree_util.tree_map_with_path(
        lambda path, _: getattr(path[-1], "key", None) == "kernel", params
    )


def make_optimizer(cfg: OptimConfig, total_steps: int):
    """-> (optax transformation, schedule). Global-norm clipping (0.1, the reference) + Adam."""
    schedule = make_schedule(cfg, total_steps)
    parts = []
    if cfg.clip_norm > 0:
        parts.append(optax.clip_by_global_norm(cfg.clip_norm))
    if cfg.weight_decay > 0:
        parts.append(optax.adamw(schedule, weight_decay=cfg.weight_decay, mask=_decay_mask))
    else:
        parts.append(optax.adam(schedule))
    return optax.chain(*parts), schedule
