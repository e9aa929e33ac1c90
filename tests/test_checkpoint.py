"""The checkpoints (runs/checkpoint.py): tied validations keep the earliest best step, a save
on a full disk is one line and leaves no partial step (also in training on a 3 MB tmpfs)."""

from __future__ import annotations

import errno
import subprocess
import sys
import time
from pathlib import Path

import jax.numpy as jnp
import pytest

ROOT = Path(__file__).resolve().parents[1]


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


QUIET_SCRIPT = """
import errno, warnings
from distinajax.runs.checkpoint import Checkpointer, _QuietDiskFull
import jax.numpy as jnp
from distinajax.runs.state import TrainState
state = TrainState(step=jnp.zeros((), jnp.int32), params={"w": jnp.ones(3)}, batch_stats={},
                   opt_state={})
ckpt = Checkpointer(r"DIR", metric="val/mAP", mode="max")
ckpt.save(2, state, {"step": 2})  # no metrics: a step between validations
ckpt.close()
try:
    with _QuietDiskFull():
        raise OSError(errno.ENOSPC, "No space left on device")
except OSError:
    pass
async def write_fragment():
    pass
pending = write_fragment()
del pending  # collected unawaited, as orbax's failed writes are at exit
warnings.warn("another warning still shows", RuntimeWarning)
"""


def test_saves_between_validations_and_a_full_disk_print_no_library_noise(tmp_path):
    """orbax's 'did not provide metrics' warning on each save between validations, and the
    'coroutine ... was never awaited' warnings after a full disk, are dropped; an unrelated
    warning is not."""
    proc = subprocess.run([sys.executable, "-c", QUIET_SCRIPT.replace("DIR", str(tmp_path / "c"))],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "tracked_metric" not in proc.stderr, proc.stderr
    assert "never awaited" not in proc.stderr and "tracemalloc" not in proc.stderr, proc.stderr
    assert "another warning still shows" in proc.stderr, proc.stderr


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
        # nothing but that line: no traceback, no orbax warning, no unawaited coroutine
        assert proc.stderr.splitlines() == err, proc.stderr[-3000:]
        assert not list((mnt / "run").rglob("*.orbax-checkpoint-tmp*"))
    finally:
        for _ in range(10):
            if subprocess.run(["umount", str(mnt)], capture_output=True).returncode == 0:
                break
            time.sleep(0.5)
