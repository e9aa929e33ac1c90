"""Less memory for a run: the heap that compiling left behind goes back to the operating
system, and the train step compiles with the memory-optimised scheduler on CPU.

XLA's compiler allocates hundreds of MiB while it compiles a train step and frees them when it
is done, but glibc keeps freed heap in its arenas: the process's resident memory stays at the
compile's high-water mark for the whole run. Measured on the 2-core development CPU
(ResNet-18, 320x1024, batch 1, `benchmarks/bench_process.py`): RSS after compiling 1644 MiB,
840 MiB after `malloc_trim(0)`; the train step's peak went from 2402 to 1551 MiB.

XLA's CPU compiler orders a program's operations with one of three schedulers. The memory-
optimised one keeps fewer buffers live at once: on the same CPU the train step's XLA
temporaries fell from 641 to 438 MiB (ResNet-18) and from 1807 to 1433 MiB (ResNet-101),
with the same loss and steps no slower (docs/performance.md).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
from typing import Any

# --xla-scheduler (distinajax.runtime) -> the CPU compiler's `xla_cpu_scheduler_type`
# (None: XLA's default)
CPU_SCHEDULERS = {
    "memory": "CPU_SCHEDULER_TYPE_MEMORY_OPTIMIZED",
    "concurrency": "CPU_SCHEDULER_TYPE_CONCURRENCY_OPTIMIZED",
    "default": None,
}


@functools.cache
def _malloc_trim():
    name = ctypes.util.find_library("c")
    if name is None:
        return None
    try:
        return ctypes.CDLL(name).malloc_trim
    except (OSError, AttributeError):  # not glibc (musl, macOS): nothing to hand back
        return None


def release_freed_memory() -> bool:
    """glibc's malloc_trim(0): return freed heap pages to the OS. True where it ran (and
    released something); False elsewhere or when there was nothing to release."""
    trim = _malloc_trim()
    return bool(trim(0)) if trim is not None else False


def xla_scheduler_options(scheduler: str, backend: str | None = None) -> dict[str, Any] | None:
    """Compiler options (for `jax.jit(compiler_options=...)`) that pick the CPU scheduler
    `scheduler` names (runtime.XLA_SCHEDULERS): "auto" is "memory" on CPU. None where there
    is nothing to set: "default", or a backend other than CPU (whose compiler has no such
    option). backend: jax.default_backend() when not given."""
    if scheduler != "auto" and scheduler not in CPU_SCHEDULERS:
        raise ValueError(f"xla_scheduler={scheduler!r}; valid: {['auto', *CPU_SCHEDULERS]}")
    if backend is None:
        import jax  # the base layer imports no jax at module level

        backend = jax.default_backend()
    if backend != "cpu":
        return None
    value = CPU_SCHEDULERS["memory" if scheduler == "auto" else scheduler]
    return None if value is None else {"xla_cpu_scheduler_type": value}
