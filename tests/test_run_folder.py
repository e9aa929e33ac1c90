"""The run folder (distinajax/runs/run_folder.py) and the atomic writes (distinajax/files.py):
one trainer per folder, a lock left by a dead process taken over, nothing half-written
after a failure mid-write, a checkpoint save on a full disk removed and named."""

from __future__ import annotations

import errno
import json
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import jax.numpy as jnp
import pytest

from distinajax import config as config_lib
from distinajax import files
from distinajax.errors import describe
from distinajax.runs.run_folder import LOCK, RunFolder, RunLockedError

ROOT = Path(__file__).resolve().parents[1]


# ------------------------------------------------------------------------ atomic writes


def test_a_failure_mid_write_keeps_the_earlier_file_and_leaves_no_temporary(tmp_path):
    target = tmp_path / "results.json"
    target.write_text('{"mAP": 0.5}\n')
    with pytest.raises(RuntimeError, match="killed"), files.atomic_write(target) as f:
        f.write('{"mAP": 0.')
        raise RuntimeError("killed mid-write")
    assert target.read_text() == '{"mAP": 0.5}\n'
    assert sorted(p.name for p in tmp_path.iterdir()) == ["results.json"]
    files.atomic_write_text(target, "new\n")
    assert target.read_text() == "new\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["results.json"]


def test_a_full_disk_mid_write_names_the_file_and_keeps_the_earlier_one(tmp_path, monkeypatch):
    target = tmp_path / "summary.json"
    target.write_text("complete\n")

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(files.os, "fsync", full)
    with pytest.raises(OSError) as info:
        files.atomic_write_text(target, "x" * 10_000)
    assert info.value.filename == str(target)
    message, code = describe(info.value)
    assert str(target) in message and "disk is full" in message and code == 1
    assert target.read_text() == "complete\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["summary.json"]


def test_the_written_file_keeps_the_usual_permissions(tmp_path):
    path = files.atomic_write_text(tmp_path / "a.txt", "a")
    umask = os.umask(0)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask


def test_plots_and_results_are_written_atomically(tmp_path, monkeypatch):
    """The evaluation's PNGs go through atomic_write: a failing write keeps the old one."""
    from distinajax.evaluation import plots

    result = {"AP": [0.5], "class_names": ["Car"], "by_distance_bin": [], "by_level": []}
    png = tmp_path / "mae_by_distance.png"
    plots.plot_mae_by_distance(result, png)
    before = png.read_bytes()

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(files.os, "fsync", full)
    with pytest.raises(OSError) as info:
        plots.plot_mae_by_distance(result, png)
    assert info.value.filename == str(png)
    assert png.read_bytes() == before


# -------------------------------------------------------------------------------- lock

_HOLDER = textwrap.dedent("""
    import sys, time
    from distinajax.runs.run_folder import RunFolder
    RunFolder(sys.argv[1]).acquire(log=print, command="train.py")
    print("holding", flush=True)
    time.sleep(120)
""")


def _hold(folder: Path) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-c", _HOLDER, str(folder)], cwd=ROOT,
                         stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "holding"
    return p


def test_a_second_trainer_is_refused_naming_the_holder_and_a_dead_ones_lock_is_taken(tmp_path):
    run = tmp_path / "run"
    holder = _hold(run)
    try:
        with pytest.raises(RunLockedError) as info:
            RunFolder(run).acquire(log=lambda s: None)
        text = str(info.value)
        assert f"pid {holder.pid}" in text and str(run / LOCK) in text
        assert "another --workdir" in text and describe(info.value)[1] == 2
    finally:
        holder.kill()
        holder.wait()
    # SIGKILL: the kernel dropped the lock; the file still names the dead holder
    assert json.loads((run / LOCK).read_text())["pid"] == holder.pid
    lines: list[str] = []
    folder = RunFolder(run)
    with folder.lock(lines.append):
        assert folder.locked_here
        assert len(lines) == 1 and f"pid {holder.pid}" in lines[0]
        assert "no longer running" in lines[0]
        assert json.loads((run / LOCK).read_text())["pid"] == os.getpid()
    assert not (run / LOCK).exists()  # released: the next one takes it without a note
    lines.clear()
    with RunFolder(run).lock(lines.append):
        pass
    assert lines == []


def test_train_py_on_a_folder_being_trained_is_one_line_and_writes_nothing(tmp_path, capsys):
    from distinajax.cli import train_main

    run = tmp_path / "run"
    holder = _hold(run)
    try:
        code = train_main(["--config", "tiny", "--workdir", str(run), "--set",
                           "train.max_steps=2"])
    finally:
        holder.kill()
        holder.wait()
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1, err
    assert err[0].startswith("train.py: error: ") and f"pid {holder.pid}" in err[0]
    assert sorted(p.name for p in run.iterdir()) == [LOCK]  # the holder's, untouched
    assert json.loads((run / LOCK).read_text())["pid"] == holder.pid


def test_overwrite_moves_the_run_aside_but_keeps_the_lock(tmp_path):
    from distinajax.training.workdir import prepare_workdir

    cfg = config_lib.load_preset("tiny")
    run = tmp_path / "run"
    run.mkdir()
    config_lib.save(cfg, run / "config.json")
    (run / "metrics.jsonl").write_text('{"step": 1}\n')
    folder = RunFolder(run)
    with folder.lock(lambda s: None):
        lines: list[str] = []
        prepare_workdir(run, cfg, resume=False, overwrite=True, log=lines.append)
        assert sorted(p.name for p in run.iterdir()) == [LOCK]
        aside = [p for p in tmp_path.iterdir() if p.name.startswith("run.replaced-")]
        assert len(aside) == 1 and str(aside[0]) in lines[0]
        assert sorted(p.name for p in aside[0].iterdir()) == ["config.json", "metrics.jsonl"]
        assert folder.locked_here


# --------------------------------------------------------------------- checkpoints


def _tiny_state(value: float):
    from distinajax.runs.state import TrainState

    return TrainState(step=jnp.zeros((), jnp.int32), params={"w": jnp.full((3,), value)},
                      batch_stats={}, opt_state={"m": jnp.zeros((3,))})


def test_tied_validation_keeps_and_names_the_earliest_best_step(tmp_path):
    """All validations tie (mAP 0.0 early in a run): the best step named is the earliest,
    and it is the one kept on disk (orbax's policy alone kept the latest tie)."""
    from distinajax.runs.checkpoint import Checkpointer

    ckpt = Checkpointer(tmp_path / "checkpoints", metric="val/mAP", mode="max", keep_latest=2)
    try:
        for step in (2, 4, 6, 8):
            ckpt.save(step, _tiny_state(step), {"step": step}, metrics={"val/mAP": 0.0})
        assert ckpt.best()["step"] == 2
        assert ckpt.steps() == [2, 6, 8]
        assert ckpt.resolve("best") == 2
        ckpt.save(10, _tiny_state(10), {"step": 10}, metrics={"val/mAP": 0.1})
        assert ckpt.best()["step"] == 10 and 2 not in ckpt.steps()
    finally:
        ckpt.close()


def test_a_checkpoint_save_on_a_full_disk_is_one_line_and_leaves_no_partial_step(
        tmp_path, monkeypatch):
    from distinajax.runs.checkpoint import Checkpointer, CheckpointError

    ckpt = Checkpointer(tmp_path / "checkpoints", metric="val/mAP", mode="max")
    try:
        ckpt.save(2, _tiny_state(1.0), {"step": 2})
        real_save = ckpt.manager.save

        def full(step, **kwargs):
            (tmp_path / "checkpoints" / f"{step}.orbax-checkpoint-tmp-123").mkdir()
            try:
                raise OSError(errno.ENOSPC, "No space left on device")
            except OSError as e:  # as tensorstore reports it: the errno only in the text
                raise ValueError("RESOURCE_EXHAUSTED: write failed: "
                                 "[OS error 28: No space left on device]") from e

        monkeypatch.setattr(ckpt.manager, "save", full)
        with pytest.raises(CheckpointError) as info:
            ckpt.save(4, _tiny_state(2.0), {"step": 4})
        text = str(info.value)
        assert "no space left on device" in text and str(tmp_path / "checkpoints") in text
        assert "from step 2 with --resume" in text
        assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == ["2"]
        monkeypatch.setattr(ckpt.manager, "save", real_save)
        assert ckpt.steps() == [2]
    finally:
        ckpt.close()


def test_disk_full_during_training_on_a_small_tmpfs(tmp_path, tiny_config):
    """The user's report, on a real 3 MB file system (root may mount one; skipped where
    mounting is not allowed): one error line naming the path, no temporary step left."""
    mnt = tmp_path / "small"
    mnt.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs", str(mnt)],
                      capture_output=True).returncode != 0:
        pytest.skip("mounting a 3 MB tmpfs is not allowed here (needs root)")
    try:
        # A process of its own: orbax's threads log through handlers made at import, which
        # capsys would not see; before, they printed 148 tracebacks in 1,100 lines.
        proc = subprocess.run(
            [sys.executable, "train.py", "--config", "tiny", "--data", tiny_config.data.root,
             "--workdir", str(mnt / "run"), "--no-eval", "--set", "train.max_steps=4",
             "--set", "train.checkpoint_every_steps=1", "--set", "train.eval_every_steps=0",
             "--set", "train.progress=false"], cwd=ROOT, capture_output=True, text=True,
            timeout=300)
        err = [line for line in proc.stderr.splitlines() if "error:" in line]
        assert proc.returncode == 1 and len(err) == 1, proc.stderr[-3000:]
        assert str(mnt / "run") in err[0] and "no space left" in err[0].lower(), err[0]
        assert "Traceback" not in proc.stderr and len(proc.stderr.splitlines()) <= 3, \
            proc.stderr[-3000:]
        assert not list((mnt / "run").rglob("*.orbax-checkpoint-tmp*"))
    finally:
        for _ in range(10):
            if subprocess.run(["umount", str(mnt)], capture_output=True).returncode == 0:
                break
            time.sleep(0.5)
