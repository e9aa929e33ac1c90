"""Several processes with jax.distributed: the launch variables, the per-process data shards,
and two CPU processes on 127.0.0.1 that train the tiny config like one process does, write
one run folder, and leave a checkpoint that one process resumes."""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import numpy as np
import pytest

from distinajax import config as config_lib
from distinajax.config import ConfigError
from distinajax.data import pipeline as P
from distinajax.data.datasets import load_splits
from distinajax.parallel import (
    any_process,
    check_batch_divides,
    distributed_settings,
    main_process_first,
    main_process_value,
    make_mesh,
    process_local,
    to_process_local,
)
from distinajax.runs.checkpoint import Checkpointer
from distinajax.runs.folder import restore_train_state
from distinajax.training.logs import read_metrics
from distinajax.training.loop import train_and_evaluate

ROOT = Path(__file__).resolve().parents[1]

ENV = {"JAX_COORDINATOR_ADDRESS": "10.0.0.1:1234", "JAX_NUM_PROCESSES": "4",
       "JAX_PROCESS_ID": "3"}


# ----------------------------------------------------------------------------- launch variables


def test_settings_from_the_environment():
    assert distributed_settings({}) is None  # nothing set: one process
    assert distributed_settings(ENV) == {"coordinator_address": "10.0.0.1:1234",
                                         "num_processes": 4, "process_id": 3}
    assert distributed_settings({**ENV, "JAX_NUM_PROCESSES": "1", "JAX_PROCESS_ID": "0"}) \
        is None  # a cluster of one is a single process
    # Slurm / Open MPI: JAX detects everything itself
    assert distributed_settings({"SLURM_NTASKS": "2"}) == {}
    assert distributed_settings({"OMPI_COMM_WORLD_SIZE": "1"}) is None
    assert distributed_settings({"SLURM_NTASKS": "8", "JAX_COORDINATOR_ADDRESS": "n1:99"}) \
        == {"coordinator_address": "n1:99"}


@pytest.mark.parametrize("env, match", [
    ({"JAX_COORDINATOR_ADDRESS": "10.0.0.1:1234"}, "JAX_NUM_PROCESSES and JAX_PROCESS_ID"),
    ({**ENV, "JAX_PROCESS_ID": ""}, "JAX_PROCESS_ID not; set"),
    ({"JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": "0"}, "JAX_COORDINATOR_ADDRESS is not"),
    ({**ENV, "JAX_COORDINATOR_ADDRESS": "10.0.0.1"}, "is not host:port"),
    ({**ENV, "JAX_PROCESS_ID": "4"}, "0 <= JAX_PROCESS_ID < JAX_NUM_PROCESSES"),
    ({**ENV, "JAX_NUM_PROCESSES": "two"}, "JAX_NUM_PROCESSES='two' is not an integer"),
])
def test_incomplete_settings_name_the_variable(env, match):
    with pytest.raises(ConfigError, match=match):
        distributed_settings(env)


def test_train_py_refuses_an_incomplete_cluster_in_one_line(tmp_path):
    env = dict(os.environ, JAX_COORDINATOR_ADDRESS="127.0.0.1:1", JAX_PLATFORMS="cpu")
    for key in ("JAX_NUM_PROCESSES", "JAX_PROCESS_ID", "SLURM_NTASKS", "OMPI_COMM_WORLD_SIZE"):
        env.pop(key, None)
    out = subprocess.run([sys.executable, str(ROOT / "train.py"), "--config", "tiny",
                          "--workdir", str(tmp_path / "run")], env=env, cwd=ROOT,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2, out.stderr[-2000:]
    assert "Traceback" not in out.stderr
    lines = [ln for ln in out.stderr.splitlines() if "JAX_NUM_PROCESSES" in ln]
    assert len(lines) == 1 and "JAX_PROCESS_ID" in lines[0], out.stderr[-2000:]
    assert not (tmp_path / "run").exists()  # refused before anything was written


def test_one_process_helpers_are_identities():
    with main_process_first("x"):
        pass
    assert any_process(True) and not any_process(False)
    assert main_process_value(True) and not main_process_value(False)
    tree = {"a": jax.numpy.ones(3)}
    assert to_process_local(tree) is tree
    with process_local():
        assert make_mesh().devices.size == len(jax.local_devices())
        check_batch_divides(len(jax.local_devices()), "eval.batch_size")


# ------------------------------------------------------------------------------- data shards


def test_process_shards_stack_into_the_single_process_batch(tiny_config):
    """Process s of N reads batches s, s+N, ... of the stream with the per-process batch size:
    the processes' batches k, stacked in process order, are the one-process batch k, row for
    row (augmentation included), and the iterator states agree across process counts."""
    splits, _ = load_splits(tiny_config.data, seed=16, splits=("train",), log=lambda s: None)
    frames = splits["train"]
    aug = config_lib.replace(tiny_config, data={"hflip_prob": 0.5,
                                                "scale_jitter": (0.8, 1.2)}).data
    whole = P.make_iterator(P.build_train_dataset(frames, aug, seed=16, batch_size=4))
    parts = [P.make_iterator(P.build_train_dataset(frames, aug, seed=16, batch_size=2,
                                                   shard_index=s, shard_count=2))
             for s in (0, 1)]
    for _ in range(3):
        want = next(whole)
        got = [next(it) for it in parts]
        for key, value in want.items():
            np.testing.assert_array_equal(np.concatenate([g[key] for g in got]), value,
                                          err_msg=key)
    assert parts[0].get_state() == parts[1].get_state() == whole.get_state()


HELPERS = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    import jax
    jax.config.update("jax_platforms", "cpu")
    from distinajax import parallel
    parallel.maybe_initialize_distributed()
    rank, flag = jax.process_index(), Path(sys.argv[1])
    # a Ctrl-C on process 1 only, a decision of process 0 only: the same answer on both
    print("ANY", parallel.any_process(rank == 1), "MAIN", parallel.main_process_value(rank == 1))
    with parallel.main_process_first("make"):
        if rank == 0:
            time.sleep(1.0)  # process 1 must wait for this
            flag.write_text("made by 0")
        print("SEES", flag.exists())
""")


def test_two_processes_agree_and_process_0_goes_first(tmp_path):
    port = _free_port()
    procs = [subprocess.Popen(
        [sys.executable, "-c", HELPERS, str(tmp_path / "flag")], cwd=ROOT, text=True,
        env=dict(os.environ, JAX_PLATFORMS="cpu", JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{port}",
                 JAX_NUM_PROCESSES="2", JAX_PROCESS_ID=str(rank)),
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT) for rank in (0, 1)]
    try:
        outs = [p.communicate(timeout=180)[0] for p in procs]
    finally:
        for p in procs:
            with contextlib.suppress(ProcessLookupError):
                p.kill()
    for p, out in zip(procs, outs, strict=True):
        assert p.returncode == 0, out[-3000:]
        assert "ANY True MAIN False" in out and "SEES True" in out, out[-3000:]


# ---------------------------------------------------------------------- two processes, one run

WORKER = textwrap.dedent("""
    import sys
    import jax
    jax.config.update("jax_platforms", "cpu")
    jax.config.update("jax_num_cpu_devices", int(sys.argv[3]))
    from distinajax import config as config_lib
    from distinajax.training.loop import train_and_evaluate
    cfg = config_lib.load(sys.argv[1])
    summary = train_and_evaluate(cfg, sys.argv[2], stop_after_steps=int(sys.argv[4]) or None)
    print("WORKER", jax.process_index(), jax.process_count(), jax.device_count(),
          summary["steps"], flush=True)
""")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(cfg_path: Path, run: Path, devices: int, steps: int, **env: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-c", WORKER, str(cfg_path), str(run), str(devices), str(steps)],
        env=dict(os.environ, JAX_PLATFORMS="cpu", **env), cwd=ROOT, text=True,
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT)


@pytest.mark.slow
def test_two_processes_train_like_one_and_one_process_resumes(tiny_config, tmp_path):
    """2 processes x 1 CPU device (jax.distributed, gloo collectives) against 1 process x 2
    devices: the same SPMD program on the same global batch, so the parameters must be
    equal bit for bit (tolerance 0: each gradient element is the sum of the two devices'
    parts, a + b, and float addition of two terms does not depend on the order). Against
    one device they are not: one device reduces the batch in one pass, float32 round-off
    (~1e-7 relative) then makes a few near-zero gradients change sign, and Adam turns each
    into a +-lr step; the losses still agree to 1e-4, which is what the resumed part checks.
    """
    cfg = config_lib.replace(tiny_config, train={
        "max_steps": 4, "log_every": 1, "eval_every_steps": 2, "checkpoint_every_steps": 2})
    cfg_path = tmp_path / "config.json"
    config_lib.save(cfg, cfg_path)
    run, ref = tmp_path / "two_processes", tmp_path / "one_process"
    port = _free_port()
    procs = [_start(cfg_path, run, 1, 2, JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{port}",
                    JAX_NUM_PROCESSES="2", JAX_PROCESS_ID=str(rank)) for rank in (0, 1)]
    procs.append(_start(cfg_path, ref, 2, 0))  # the whole 4 steps, one process, 2 devices
    try:
        outs = [p.communicate(timeout=400)[0] for p in procs]
    finally:
        for p in procs:
            with contextlib.suppress(ProcessLookupError):
                p.kill()
    for p, out in zip(procs, outs, strict=True):
        assert p.returncode == 0, out[-4000:]
    assert "WORKER 0 2 2 2" in outs[0] and "WORKER 1 2 2 2" in outs[1]
    assert "WORKER 0 1 2 4" in outs[2]
    # Process 0 tells the story once; process 1 logs nothing of the run.
    assert "training tiny" in outs[0] and "[val] step 2" in outs[0]
    assert "training tiny" not in outs[1] and "[val]" not in outs[1]

    # One run folder, written once: one checkpoint step, one record per step and kind.
    ckpt = Checkpointer(run / "checkpoints", metric=cfg.train.early_stop_metric)
    assert ckpt.steps() == [2]
    ckpt.close()
    assert config_lib.load(run / "config.json") == config_lib.load(ref / "config.json")
    recs = read_metrics(run / "metrics.jsonl")
    assert [r["step"] for r in recs if "train/loss" in r] == [1, 2]
    assert [r["step"] for r in recs if "val/mae" in r] == [2]

    # The 2-process checkpoint restores in this one process and equals the 1-process run.
    _, two, step = restore_train_state(run, 2)
    _, one, _ = restore_train_state(ref, 2)
    assert step == 2
    for a, b in zip(jax.tree.leaves(two), jax.tree.leaves(one), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    ref_recs = read_metrics(ref / "metrics.jsonl")
    for key in ("train/loss", "val/loss", "val/mae", "val/mAP"):
        got = [r[key] for r in recs if key in r]
        want = [r[key] for r in ref_recs if key in r and r["step"] <= 2]
        if key == "train/loss":
            assert got == want, key
        else:
            # The validation sums cross the processes through gloo, not XLA's in-process
            # reduction: on the AMD EPYC (2026-12-19) val/loss came out 2.25906539 against
            # 2.25906545, a float32 ulp, while every parameter stayed bitwise equal. The
            # Xeon of earlier sessions gave equal bits.
            np.testing.assert_allclose(got, want, rtol=1e-6, err_msg=key)

    # One process (one device) continues the run where the two processes stopped: the next
    # batches (the data position came from the 2-process checkpoint) and the same losses.
    summary = train_and_evaluate(None, run, resume=True, log=lambda s: None)
    assert summary["steps"] == 4
    recs = read_metrics(run / "metrics.jsonl")
    assert [r["step"] for r in recs if "train/loss" in r] == [1, 2, 3, 4]
    for key in ("train/loss", "val/loss", "val/mae"):
        got = [r[key] for r in recs if key in r]
        want = [r[key] for r in ref_recs if key in r]
        np.testing.assert_allclose(got, want, rtol=1e-4, err_msg=key)


LOST = textwrap.dedent("""
    import jax
    jax.config.update("jax_platforms", "cpu")
    from distinajax.parallel import maybe_initialize_distributed
    maybe_initialize_distributed()
    raise SystemExit("process 1: stopped after start-up (its own error)")
""")


@pytest.mark.slow
def test_a_process_that_stops_ends_the_others_in_one_line(tiny_config, tmp_path):
    """Process 1 joins and dies (a bad path on its machine, say); process 0 does not hang:
    it stops at its next meeting point with one line that says what happened."""
    cfg_path = tmp_path / "config.json"
    config_lib.save(config_lib.replace(tiny_config, train={"max_steps": 2}), cfg_path)
    preset = tmp_path / "preset.py"
    preset.write_text("from distinajax import config as config_lib\n"
                      f"def get_config():\n    return config_lib.load({str(cfg_path)!r})\n")
    port = _free_port()
    env = dict(os.environ, JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{port}", JAX_NUM_PROCESSES="2",
               JAX_PLATFORMS="cpu")
    lost = subprocess.Popen([sys.executable, "-c", LOST], env={**env, "JAX_PROCESS_ID": "1"},
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        out = subprocess.run([sys.executable, str(ROOT / "train.py"), "--config", str(preset),
                              "--workdir", str(tmp_path / "run"), "--no-eval"],
                             env={**env, "JAX_PROCESS_ID": "0"}, cwd=ROOT, capture_output=True,
                             text=True, timeout=240)
    finally:
        lost.kill()
    assert out.returncode == 1, out.stderr[-3000:]
    assert "Traceback" not in out.stderr, out.stderr[-3000:]
    line = [ln for ln in out.stderr.splitlines() if "lost the others" in ln]
    assert len(line) == 1 and "process 0 of 2" in line[0] and "another process" in line[0]
