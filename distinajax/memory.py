"""Hand the heap that compiling left behind back to the operating system.

XLA's compiler allocates hundreds of MiB while it compiles a train step and frees them when it
is done, but glibc keeps freed heap in its arenas: the process's resident memory stays at the
compile's high-water mark for the whole run. Measured on the 2-core development CPU
(ResNet-18, 320x1024, batch 1, `benchmarks/bench_process.py`): RSS after compiling 1644 MiB,
840 MiB after `malloc_trim(0)`; the train step's peak went from 2402 to 1551 MiB.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools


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
