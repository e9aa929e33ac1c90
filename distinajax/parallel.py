"""Parallelism: the device mesh, batch sharding and multi-process start-up.

Data parallel over every visible device: a 1-D `jax.make_mesh` mesh named "data", the batch
split over it and parameters replicated; plain `jax.jit` propagates the shardings. With
several processes (`jax.distributed`) each process feeds its own rows of the global batch.
"""

from __future__ import annotations

import os

import jax
import numpy as np
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from distinajax.config import ConfigError

DEVICE_KEYS = ("image", "boxes", "labels", "distances", "box_valid", "ignore_boxes",
               "ignore_valid", "valid")


def maybe_initialize_distributed() -> None:
    """Multi-host: join the cluster when a coordinator is configured in the environment."""
    cluster = bool(os.environ.get("JAX_COORDINATOR_ADDRESS")) or (
        int(os.environ.get("SLURM_NTASKS", "1")) > 1
    )
    if cluster and not getattr(maybe_initialize_distributed, "_done", False):
        jax.distributed.initialize()
        maybe_initialize_distributed._done = True  # type: ignore[attr-defined]


def make_mesh() -> jax.sharding.Mesh:
    # Auto axes: XLA propagates the batch sharding through the model (explicit sharding
    # types would demand an out_sharding on every reshape).
    return jax.make_mesh(
        (jax.device_count(),), ("data",), axis_types=(jax.sharding.AxisType.Auto,)
    )


def shard_batch(batch: dict[str, np.ndarray], mesh) -> dict[str, jax.Array]:
    """Host batch (this process's rows) -> global arrays split over the "data" axis."""
    sharding = NamedSharding(mesh, P("data"))
    return {
        k: jax.make_array_from_process_local_data(sharding, np.asarray(batch[k]))
        for k in DEVICE_KEYS if k in batch
    }


def check_batch_divides(batch_size: int, what: str) -> None:
    n = jax.device_count()
    if batch_size % n:
        raise ConfigError(
            f"{what}={batch_size} does not divide over {n} devices; use a multiple of {n}"
        )
