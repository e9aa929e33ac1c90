"""A user variant run in the same sweep with no library change: a scale-invariant log loss.

Command:  python -m distinajax.sweep table5 --scale quick --out runs/sweeps \\
              --extra configs/experiments/user_variant.py
Expected: one more row, "SILog", in Table V's output, with "–" in the paper columns (the
paper has no such row: its third element is None).
"""

import jax.numpy as jnp


def silog_loss(pred: jnp.ndarray, target: jnp.ndarray) -> jnp.ndarray:
    """|log d_hat - log d| per anchor: errors relative to the distance (d_hat kept > 0)."""
    return jnp.abs(jnp.log(jnp.maximum(pred, 1e-2)) - jnp.log(jnp.maximum(target, 1e-2)))


def get_rows() -> list[tuple[str, dict, None]]:
    """(name, overrides, paper=None): the row `--extra` adds to the table."""
    loss = "distinajax.configs.experiments.user_variant:silog_loss"
    return [("SILog", {"loss": {"distance_loss": loss}}, None)]
