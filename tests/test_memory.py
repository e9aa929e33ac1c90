"""memory.release_freed_memory: glibc's malloc_trim hands freed heap back to the OS."""

from __future__ import annotations

import ctypes
import ctypes.util
import json
import subprocess
import sys

import pytest

# Run in a fresh interpreter: a long-lived test worker's heap (other tests' freed memory,
# reused by the allocations below) would hide the rise this measures.
_PROBE = r'''
import ctypes, ctypes.util, json
from distinajax.memory import release_freed_memory

def rss():
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0

libc = ctypes.CDLL(ctypes.util.find_library("c"))
libc.malloc.restype = ctypes.c_void_p
libc.free.argtypes = [ctypes.c_void_p]
release_freed_memory()
base = rss()
blocks = [libc.malloc(64 * 1024) for _ in range(4000)]  # 250 MiB of 64 KiB blocks
for b in blocks:
    ctypes.memset(b, 1, 64 * 1024)  # touch: resident
keep = libc.malloc(16)  # a live block above them stops glibc's own top-of-heap trim
for b in blocks:
    libc.free(b)
held = rss()
released = release_freed_memory()
print(json.dumps({"base": base, "held": held, "after": rss(), "released": released}))
libc.free(keep)
'''


@pytest.mark.skipif(ctypes.util.find_library("c") is None, reason="no C library found")
def test_freed_small_blocks_go_back():
    """Many small blocks (below glibc's mmap threshold, so on the heap, as a compiler's are)
    freed: RSS stays up until the trim, which brings it down."""
    if not hasattr(ctypes.CDLL(ctypes.util.find_library("c")), "malloc_trim"):
        pytest.skip("not glibc: malloc_trim absent, release_freed_memory returns False")
    out = subprocess.run([sys.executable, "-c", _PROBE], capture_output=True, text=True,
                         check=True, timeout=120)
    r = json.loads(out.stdout.strip().splitlines()[-1])
    assert r["held"] - r["base"] > 150, r  # glibc kept the freed heap
    assert r["released"] is True, r
    assert r["after"] - r["base"] < 0.3 * (r["held"] - r["base"]), r


def test_without_malloc_trim_nothing_happens(monkeypatch):
    """musl, macOS: no malloc_trim; the call is a no-op that says so (False), never an error."""
    from distinajax import memory

    monkeypatch.setattr(memory, "_malloc_trim", lambda: None)
    assert memory.release_freed_memory() is False
