"""The train state and its creation (initialised under jit: one compile, no eager op storm)."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from distinajax.config import Config
from distinajax.memory import release_freed_memory
from distinajax.models import build_model


class TrainState(struct.PyTreeNode):
    """Everything a step changes. `batch_stats` is {} for models without running averages."""

    step: jax.Array
    params: Any
    batch_stats: Any
    opt_state: Any

    def variables(self) -> dict:
        v = {"params": self.params}
        if self.batch_stats:
            v["batch_stats"] = self.batch_stats
        return v


def create_train_state(config: Config, tx: optax.GradientTransformation, rng: jax.Array,
                       init_variables: dict | None = None):
    """-> (model, state). `init_variables` (e.g. converted ImageNet weights) replaces the
    random initialisation where given."""
    model = build_model(config.model, config.anchors.num_anchors)
    dummy = jnp.zeros((1, *config.data.canvas, 3), jnp.float32)

    @jax.jit
    def init(key):
        variables = model.init(key, dummy, train=False)
        params = variables["params"]
        return TrainState(
            step=jnp.zeros((), jnp.int32),
            params=params,
            batch_stats=variables.get("batch_stats", {}),
            opt_state=tx.init(params),
        )

    # Initialisation runs once: compiling it without XLA's backend optimisations cuts its
    # compile time by more than half and costs well under a second of run time.
    if isinstance(rng, jax.core.Tracer):  # under eval_shape / an outer jit
        state = init(rng)
    else:
        compiled = init.lower(rng).compile(
            compiler_options={"xla_backend_optimization_level": 0})
        state = compiled(rng)
        release_freed_memory()  # the compiler's freed heap back to the OS
    if init_variables is None:
        return model, state
    params = init_variables.get("params", state.params)
    return model, state.replace(
        params=params,
        batch_stats=init_variables.get("batch_stats", state.batch_stats),
        opt_state=tx.init(params),
    )
