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

XLA's CPU runtime allocates a program's temporaries afresh for every execution (999 MiB for
ResNet-50's train step at 320x1024); glibc hands an allocation that large out as a new
`mmap`, so the kernel faults in every 4 KiB page of it again on each step: 261k page faults
per ResNet-50 step, about 2 us each on a 2-core AMD Zen 5 VM. With glibc's
`glibc.malloc.hugetlb=1` tunable, malloc asks for transparent huge pages (2 MiB) for such
mappings: about 1k faults per step, and the step 15-18 % faster there (three process pairs,
docs/performance.md). glibc reads tunables only at start-up, so the commands restart
themselves once with it set (`restart_with_hugepages`).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import os
import sys
from collections.abc import Mapping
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


HUGEPAGE_TUNABLE = "glibc.malloc.hugetlb=1"
HUGEPAGES_ENV = "DISTINAJAX_HUGEPAGES"  # "0": no restart, glibc's defaults
THP_MODE_FILE = "/sys/kernel/mm/transparent_hugepage/enabled"


def _hugetlb_setting(environ: Mapping[str, str]) -> str | None:
    """The value GLIBC_TUNABLES gives `glibc.malloc.hugetlb` (the last one wins, as in glibc),
    None where it is not set."""
    value = None
    for item in environ.get("GLIBC_TUNABLES", "").split(":"):
        key, _, v = item.partition("=")
        if key.strip() == "glibc.malloc.hugetlb":
            value = v.strip()
    return value


def malloc_hugetlb(environ: Mapping[str, str] | None = None) -> str:
    """The value of glibc's `glibc.malloc.hugetlb` tunable this process runs with ("0" when
    not set): timings of large buffers depend on it (page faults), so the convolution
    tuner's cache is keyed by it."""
    return _hugetlb_setting(os.environ if environ is None else environ) or "0"


def transparent_hugepage_mode(path: str = THP_MODE_FILE) -> str | None:
    """The kernel's transparent huge page mode, the bracketed word of `path`: "always",
    "madvise" or "never"; None where the file is missing (not Linux, no THP)."""
    try:
        with open(path) as f:
            text = f.read()
    except OSError:
        return None
    start, end = text.find("["), text.find("]")
    return text[start + 1:end] if 0 <= start < end else None


def glibc_version() -> tuple[int, int] | None:
    """(major, minor) of the C library when it is glibc, else None (musl, macOS)."""
    try:
        name = os.confstr("CS_GNU_LIBC_VERSION") or ""
    except (AttributeError, ValueError, OSError):
        return None
    lib, _, version = name.partition(" ")
    parts = version.split(".")
    if lib != "glibc" or len(parts) < 2 or not all(p.isdigit() for p in parts[:2]):
        return None
    return int(parts[0]), int(parts[1])


def hugepage_env(environ: Mapping[str, str], thp_mode: str | None,
                 glibc: tuple[int, int] | None) -> dict[str, str] | None:
    """The environment to restart with so that malloc maps large blocks on transparent huge
    pages (GLIBC_TUNABLES plus HUGEPAGE_TUNABLE), or None where a restart would change
    nothing: turned off (DISTINAJAX_HUGEPAGES=0), glibc older than 2.35 (no such tunable)
    or not glibc, a kernel whose mode is not "madvise" ("always" gives huge pages without
    asking, "never" none), or the tunable already set (so a restarted process never
    restarts again)."""
    if environ.get(HUGEPAGES_ENV, "1") == "0":
        return None
    if glibc is None or glibc < (2, 35) or thp_mode != "madvise":
        return None
    if _hugetlb_setting(environ) is not None:  # the user's choice, or already restarted
        return None
    tunables = environ.get("GLIBC_TUNABLES", "")
    joined = f"{tunables}:{HUGEPAGE_TUNABLE}" if tunables else HUGEPAGE_TUNABLE
    return {**environ, "GLIBC_TUNABLES": joined}


def restart_with_hugepages() -> None:
    """Re-executes this Python process, same interpreter and command line, with
    `hugepage_env` where it says so (then it does not return); returns at once otherwise.
    Call it first in a command's `__main__` block, before anything is loaded.
    DISTINAJAX_HUGEPAGES=0 turns it off."""
    env = hugepage_env(os.environ, transparent_hugepage_mode(), glibc_version())
    if env is None or not sys.executable:
        return
    # Silent: the same process id, output and exit status; README and docs/performance.md
    # say that it happens and how to turn it off.
    sys.stdout.flush()
    sys.stderr.flush()
    try:
        os.execve(sys.executable, [sys.executable, *sys.orig_argv[1:]], env)
    except OSError:  # the interpreter cannot be run again: go on as started
        return
