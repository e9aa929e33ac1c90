"""Parallelism: the device mesh, batch sharding and multi-process start-up.

Data parallel over every visible device: a 1-D `jax.make_mesh` mesh named "data", the batch
split over it and parameters replicated; plain `jax.jit` propagates the shardings.

Several processes (one per machine, or one per GPU) run the same program through
`jax.distributed`, started from the environment by `maybe_initialize_distributed`:

    JAX_COORDINATOR_ADDRESS  host:port of process 0 (the same value on every process)
    JAX_NUM_PROCESSES        how many processes take part
    JAX_PROCESS_ID           this process's rank, 0 .. JAX_NUM_PROCESSES - 1

(or nothing at all under Slurm or Open MPI, where JAX reads its own variables). Each
process feeds only its own rows of every global batch (`shard_batch`); process 0 writes the
run's files (`is_main_process`); the helpers below keep the processes in step where a
decision must be the same on all of them.
"""

from __future__ import annotations

import contextlib
import contextvars
import os
from collections.abc import Iterator, Mapping
from typing import Any

import jax
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from distinajax.config import ConfigError
from distinajax.errors import UserError

# "focal" is read by camera-aware models only; jit drops it from a plain model's program
# (keep_unused=False), so the plain computation is the same.
DEVICE_KEYS = ("image", "boxes", "labels", "distances", "box_valid", "ignore_boxes",
               "ignore_valid", "valid", "focal")

ENV_COORDINATOR = "JAX_COORDINATOR_ADDRESS"
ENV_NUM_PROCESSES = "JAX_NUM_PROCESSES"
ENV_PROCESS_ID = "JAX_PROCESS_ID"

class DistributedError(UserError, RuntimeError):
    """The processes lost each other (one stopped, or cannot be reached) at a meeting point."""


# True inside `process_local()`: meshes and batch checks use this process's devices only.
_LOCAL: contextvars.ContextVar[bool] = contextvars.ContextVar("process_local", default=False)


def _int_env(environ: Mapping[str, str], name: str) -> int | None:
    raw = environ.get(name, "").strip()
    if not raw:
        return None
    try:
        return int(raw)
    except ValueError:
        raise ConfigError(f"environment variable {name}={raw!r} is not an integer; set it to "
                          "a whole number (see README, 'Several GPUs and several machines')"
                          ) from None


def distributed_settings(environ: Mapping[str, str] = os.environ) -> dict[str, Any] | None:
    """The `jax.distributed.initialize` arguments the environment asks for.

    -> None for a single process; {} under a cluster JAX detects itself (Slurm, Open MPI);
    else {coordinator_address, num_processes, process_id}. ConfigError (naming the
    variable) for an incomplete or inconsistent set.
    """
    address = environ.get(ENV_COORDINATOR, "").strip()
    n = _int_env(environ, ENV_NUM_PROCESSES)
    rank = _int_env(environ, ENV_PROCESS_ID)
    managed = _int_env(environ, "SLURM_NTASKS") or _int_env(environ, "OMPI_COMM_WORLD_SIZE")
    if not address and n is None and rank is None:
        return {} if (managed or 1) > 1 else None
    if not address:
        raise ConfigError(f"{ENV_NUM_PROCESSES}/{ENV_PROCESS_ID} are set but "
                          f"{ENV_COORDINATOR} is not; set it to host:port of process 0 on "
                          "every process")
    host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise ConfigError(f"{ENV_COORDINATOR}={address!r} is not host:port; give process 0's "
                          "address and a free port, e.g. 10.0.0.1:12345")
    if n is None or rank is None:
        if managed:  # Slurm / Open MPI fill in what is missing
            return {"coordinator_address": address}
        missing = [v for v, x in ((ENV_NUM_PROCESSES, n), (ENV_PROCESS_ID, rank)) if x is None]
        raise ConfigError(f"{ENV_COORDINATOR} is set but {' and '.join(missing)} not; set "
                          f"{ENV_NUM_PROCESSES} (the same on every process) and "
                          f"{ENV_PROCESS_ID} (0 on the coordinator, 1, 2, ... elsewhere)")
    if n < 1 or not 0 <= rank < n:
        raise ConfigError(f"{ENV_PROCESS_ID}={rank} with {ENV_NUM_PROCESSES}={n}: need "
                          f"{ENV_NUM_PROCESSES} >= 1 and 0 <= {ENV_PROCESS_ID} < "
                          f"{ENV_NUM_PROCESSES}")
    if n == 1:
        return None
    return {"coordinator_address": address, "num_processes": n, "process_id": rank}


def maybe_initialize_distributed(environ: Mapping[str, str] = os.environ) -> None:
    """Joins the cluster the environment describes (module docstring); once per process,
    before anything touches a device. No variables set: a single process, nothing done."""
    settings = distributed_settings(environ)
    if settings is None or jax.distributed.is_initialized():
        return
    try:
        # The coordinator waits this long for every process to join before it gives up.
        jax.distributed.initialize(**settings, initialization_timeout=300)
        jax.devices()  # every process's devices meet here, not in the middle of a run
    except RuntimeError as e:  # jax's errors, JaxRuntimeError included
        first = (str(e).strip().splitlines() or [""])[0][:200]
        who = (f"process {settings['process_id']} of {settings['num_processes']}"
               if "process_id" in settings else "this process")
        where = settings.get("coordinator_address", "the cluster's coordinator")
        raise DistributedError(
            f"{who} could not meet the others at {where} ({first}); start the same command "
            f"on every process with the same {ENV_COORDINATOR} and {ENV_NUM_PROCESSES}, "
            f"{ENV_PROCESS_ID} 0, 1, ..., and check that the address and port can be reached"
        ) from e


def is_main_process() -> bool:
    """Process 0: the one that logs and writes the run's files (checkpoints: all, via orbax)."""
    return jax.process_index() == 0


@contextlib.contextmanager
def _meeting(name: str) -> Iterator[None]:
    # A process that stopped (its own error says why) leaves the others waiting at the next
    # collective until JAX gives up (gloo: 30 s): say that in one line, not a traceback.
    try:
        yield
    except jax.errors.JaxRuntimeError as e:
        first = (str(e).strip().splitlines() or [""])[0][:200]
        raise DistributedError(
            f"process {jax.process_index()} of {jax.process_count()} lost the others at "
            f"{name!r} ({first}): another process stopped (see its output) or cannot be "
            "reached; fix that and start every process again") from e


def sync_processes(name: str) -> None:
    """A barrier across all processes (nothing with one process)."""
    if jax.process_count() > 1:
        with _meeting(name):
            multihost_utils.sync_global_devices(name)


@contextlib.contextmanager
def main_process_first(name: str) -> Iterator[None]:
    """Process 0 runs the block first (it may create or move files), then the others run it
    and see its result; nobody goes on until all have finished the block.

    A failure on process 0 still releases the others, which then meet the same files and
    (for a deterministic error) stop with the same message.
    """
    if jax.process_count() == 1:
        yield
        return
    main = is_main_process()
    if not main:
        sync_processes(f"{name}: process 0 done")
    try:
        yield
    finally:
        if main:
            sync_processes(f"{name}: process 0 done")
    sync_processes(f"{name}: all done")


def any_process(flag: bool) -> bool:
    """True on every process when `flag` is True on any (e.g. a Ctrl-C that reached one)."""
    if jax.process_count() == 1:
        return bool(flag)
    with _meeting("any_process"):
        return bool(np.any(multihost_utils.process_allgather(np.asarray(flag, np.bool_))))


def main_process_value(flag: bool) -> bool:
    """Process 0's `flag` on every process: one decision (stop or go on) for all."""
    if jax.process_count() == 1:
        return bool(flag)
    with _meeting("main_process_value"):
        return bool(multihost_utils.broadcast_one_to_all(np.asarray(flag, np.bool_)))


def mesh_devices() -> list:
    """The devices a mesh spans: all of them, or this process's inside `process_local()`."""
    return jax.local_devices() if _LOCAL.get() else jax.devices()


def make_mesh() -> jax.sharding.Mesh:
    devices = mesh_devices()
    # Auto axes: XLA propagates the batch sharding through the model (explicit sharding
    # types would demand an out_sharding on every reshape).
    return jax.make_mesh(
        (len(devices),), ("data",), axis_types=(jax.sharding.AxisType.Auto,), devices=devices
    )


@contextlib.contextmanager
def process_local() -> Iterator[None]:
    """Inside: `make_mesh`, `check_batch_divides` (and so evaluation) use only this
    process's devices, so each process computes alone on what it loaded itself."""
    token = _LOCAL.set(True)
    try:
        yield
    finally:
        _LOCAL.reset(token)


def to_process_local(tree: Any) -> Any:
    """Replicated global arrays -> the same values replicated over this process's devices
    (for `process_local()` computations). With one process: `tree` itself."""
    if jax.process_count() == 1:
        return tree
    with process_local():
        local = NamedSharding(make_mesh(), P())

    def one(x: Any) -> Any:
        if not isinstance(x, jax.Array) or x.is_fully_addressable:
            return x
        if not x.is_fully_replicated:
            raise ValueError(f"to_process_local: an array of shape {x.shape} is sharded "
                             f"({x.sharding}); only replicated arrays have a local copy")
        return jax.device_put(x.addressable_data(0), local)

    return jax.tree.map(one, tree)


def shard_batch(batch: dict[str, np.ndarray], mesh) -> dict[str, jax.Array]:
    """Host batch (this process's rows) -> global arrays split over the "data" axis.

    batch: {key: [b, ...]} with b = global batch / process count; the global array stacks
    the processes' rows in process order.
    """
    sharding = NamedSharding(mesh, P("data"))
    return {
        k: jax.make_array_from_process_local_data(sharding, np.asarray(batch[k]))
        for k in DEVICE_KEYS if k in batch
    }


def check_batch_divides(batch_size: int, what: str) -> None:
    n = len(mesh_devices())
    if batch_size % n:
        raise ConfigError(
            f"{what}={batch_size} does not divide over {n} devices; use a multiple of {n}"
        )
