"""memory.release_freed_memory: glibc's malloc_trim hands freed heap back to the OS."""

from __future__ import annotations

import ctypes
import ctypes.util
import json
import subprocess
import sys

import pytest
from conftest import FUSION_EMITTERS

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
blocks = [libc.malloc(64 * 1024) for _ in range(4001)]  # 250 MiB of 64 KiB blocks
for b in blocks:
    ctypes.memset(b, 1, 64 * 1024)  # touch: resident
# The last one stays live: above the others (a small block could land in an older hole
# below them), it stops glibc's own top-of-heap trim.
keep = blocks.pop()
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


# ------------------------------------------------------------------ --xla-scheduler
def test_scheduler_options_per_choice_and_backend():
    from distinajax.memory import xla_scheduler_options

    memory = {"xla_cpu_scheduler_type": "CPU_SCHEDULER_TYPE_MEMORY_OPTIMIZED"}
    assert xla_scheduler_options("auto", "cpu") == memory
    assert xla_scheduler_options("memory", "cpu") == memory
    assert xla_scheduler_options("concurrency", "cpu") == {
        "xla_cpu_scheduler_type": "CPU_SCHEDULER_TYPE_CONCURRENCY_OPTIMIZED"}
    assert xla_scheduler_options("default", "cpu") is None
    for choice in ("auto", "memory", "concurrency"):  # a CPU compiler option only
        assert xla_scheduler_options(choice, "gpu") is None
    with pytest.raises(ValueError, match="xla_scheduler='fast'"):
        xla_scheduler_options("fast", "cpu")


def test_runtime_choices_match_the_options():
    from distinajax.memory import CPU_SCHEDULERS
    from distinajax.runtime import XLA_SCHEDULERS, RuntimeOptionError, RuntimeOptions

    assert set(XLA_SCHEDULERS) == {"auto", *CPU_SCHEDULERS}
    assert RuntimeOptions().xla_scheduler == "auto"
    with pytest.raises(RuntimeOptionError, match=r"--xla-scheduler 'fast' is not valid; "
                                                 r"choose one of \['auto', 'memory'"):
        RuntimeOptions(xla_scheduler="fast")


@pytest.mark.slow
def test_memory_scheduler_same_step_fewer_temporaries(tiny_config):
    """The real train step (tiny config, BatchNorm + bottleneck head) compiled with "auto"
    (memory-optimised on CPU) and with XLA's default: the same loss, parameters, optimiser
    state and batch statistics, bit for bit, and fewer XLA temporaries."""
    import jax
    import numpy as np

    from distinajax import config as config_lib
    from distinajax.anchors import AnchorGenerator
    from distinajax.losses import make_detection_loss
    from distinajax.matching import Matcher
    from distinajax.optim import make_optimizer
    from distinajax.runs.state import create_train_state
    from distinajax.training.train_step import make_train_step

    if jax.default_backend() != "cpu":
        pytest.skip("the scheduler option is the CPU compiler's")
    cfg = config_lib.replace(tiny_config, model={"norm": "batch",
                                                 "distance_head": "bottleneck"})
    tx, schedule = make_optimizer(cfg.optim, 10)
    anchors = AnchorGenerator.from_config(cfg.anchors, cfg.model.levels)(cfg.data.canvas)
    model, state = create_train_state(cfg, tx, jax.random.key(16))
    rng = np.random.default_rng(0)
    h, w = cfg.data.canvas
    boxes = np.zeros((2, cfg.data.max_boxes, 4), np.float32)
    boxes[:, :2] = [[20, 10, 80, 60], [150, 20, 260, 90]]
    valid = np.zeros((2, cfg.data.max_boxes), bool)
    valid[:, :2] = True
    batch = {
        "image": rng.normal(size=(2, h, w, 3)).astype(np.float32),
        "boxes": boxes, "box_valid": valid,
        "labels": np.ones((2, cfg.data.max_boxes), np.int32),
        "distances": np.full((2, cfg.data.max_boxes), 20.0, np.float32),
        "ignore_boxes": np.zeros((2, cfg.data.max_ignore, 4), np.float32),
        "ignore_valid": np.zeros((2, cfg.data.max_ignore), bool),
        "valid": np.ones((2,), bool),
    }
    out = {}
    for choice in ("auto", "default"):
        step = make_train_step(model, tx, schedule, make_detection_loss(cfg.loss),
                               anchors.boxes, Matcher.from_config(cfg.anchors), donate=False,
                               xla_scheduler=choice)
        # With the fusion emitters users compile with (tests/conftest.py turns them off for
        # compile time): the older emitters' round-off depends on the operation order.
        compiled = step.lower(state, batch).compile(compiler_options=FUSION_EMITTERS)
        new_state, metrics = compiled(state, batch)
        out[choice] = (compiled.memory_analysis().temp_size_in_bytes,
                       jax.device_get((new_state, metrics)))
    (temp_auto, got), (temp_default, want) = out["auto"], out["default"]
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        np.testing.assert_array_equal(a, b)
    assert got[1]["num_pos"] > 0  # the step trained on real matches
    # 11.2-11.7 against 13.8-14.4 MiB (jax 0.10.2; the ratio moves with the model's code,
    # 0.48 when written); a scheduler that did nothing would tie
    assert temp_auto < 0.9 * temp_default, (temp_auto, temp_default)


def test_hugepage_env_only_where_a_restart_changes_something():
    """The restart's environment: the tunable added (after any the user set), and None where
    glibc or the kernel would ignore it, where it is turned off, or where it is already set
    (so a restarted process does not restart again)."""
    from distinajax import memory

    env = memory.hugepage_env({"A": "1"}, "madvise", (2, 36))
    assert env == {"A": "1", "GLIBC_TUNABLES": memory.HUGEPAGE_TUNABLE}
    mine = {"GLIBC_TUNABLES": "glibc.malloc.arena_max=2"}
    assert memory.hugepage_env(mine, "madvise", (2, 35))["GLIBC_TUNABLES"] == (
        f"glibc.malloc.arena_max=2:{memory.HUGEPAGE_TUNABLE}")
    assert memory.hugepage_env(env, "madvise", (2, 36)) is None  # already restarted
    assert memory.hugepage_env({memory.HUGEPAGES_ENV: "0"}, "madvise", (2, 36)) is None
    assert memory.hugepage_env({}, "madvise", (2, 34)) is None  # no such tunable yet
    assert memory.hugepage_env({}, "madvise", None) is None  # not glibc
    for mode in ("always", "never", None):
        assert memory.hugepage_env({}, mode, (2, 36)) is None


def test_kernel_mode_and_glibc_version_are_read(tmp_path, monkeypatch):
    from distinajax import memory

    f = tmp_path / "enabled"
    f.write_text("always [madvise] never\n")
    assert memory.transparent_hugepage_mode(str(f)) == "madvise"
    f.write_text("[never]\n")
    assert memory.transparent_hugepage_mode(str(f)) == "never"
    assert memory.transparent_hugepage_mode(str(tmp_path / "missing")) is None
    for text, want in (("glibc 2.36", (2, 36)), ("glibc 2.39.1", (2, 39)), ("musl", None),
                       ("", None)):
        monkeypatch.setattr(memory.os, "confstr", lambda name, t=text: t)
        assert memory.glibc_version() == want


def test_restart_runs_the_same_command_line_with_the_tunable(monkeypatch):
    from distinajax import memory

    calls = []
    monkeypatch.setattr(memory, "transparent_hugepage_mode", lambda: "madvise")
    monkeypatch.setattr(memory, "glibc_version", lambda: (2, 36))
    monkeypatch.setattr(memory.os, "execve", lambda *a: calls.append(a))
    monkeypatch.setattr(memory.sys, "orig_argv", ["python3", "-u", "train.py", "--no-eval"])
    monkeypatch.delenv("GLIBC_TUNABLES", raising=False)
    monkeypatch.delenv(memory.HUGEPAGES_ENV, raising=False)
    memory.restart_with_hugepages()
    (exe, argv, env), = calls
    assert exe == sys.executable and argv == [sys.executable, "-u", "train.py", "--no-eval"]
    assert env["GLIBC_TUNABLES"] == memory.HUGEPAGE_TUNABLE
    monkeypatch.setenv(memory.HUGEPAGES_ENV, "0")
    memory.restart_with_hugepages()
    assert len(calls) == 1
    monkeypatch.delenv(memory.HUGEPAGES_ENV)

    def cannot(*a):
        raise PermissionError("not executable")

    monkeypatch.setattr(memory.os, "execve", cannot)
    memory.restart_with_hugepages()  # goes on as started


def test_a_command_restarts_once_with_huge_pages(tmp_path):
    """For real, where this machine's glibc and kernel take the tunable: a script that calls
    the restart first runs its body once, with the tunable set, in the same process id."""
    import os

    from distinajax import memory

    if memory.hugepage_env({}, memory.transparent_hugepage_mode(),
                           memory.glibc_version()) is None:
        pytest.skip(f"this machine's glibc ({memory.glibc_version()}) or kernel (transparent "
                    f"huge pages: {memory.transparent_hugepage_mode()}) takes no restart")
    script = tmp_path / "cmd.py"
    script.write_text("import os, sys\n"
                      "print('start', os.getpid(), flush=True)\n"
                      "from distinajax.memory import restart_with_hugepages\n"
                      "restart_with_hugepages()\n"
                      "print('body', os.getpid(), os.environ['GLIBC_TUNABLES'], sys.argv[1:])\n")
    env = {k: v for k, v in os.environ.items()
           if k not in ("GLIBC_TUNABLES", memory.HUGEPAGES_ENV)}
    out = subprocess.run([sys.executable, str(script), "--flag"], capture_output=True,
                         text=True, env=env, timeout=120, check=True)
    lines = out.stdout.split("\n")
    starts = [ln for ln in lines if ln.startswith("start")]
    bodies = [ln for ln in lines if ln.startswith("body")]
    assert len(starts) == 2 and len(bodies) == 1, out.stdout
    pid = starts[0].split()[1]
    assert bodies[0] == f"body {pid} {memory.HUGEPAGE_TUNABLE} ['--flag']"
    assert out.stderr == ""  # silent
