"""The run folder (distinajax/runs/run_folder.py): one trainer per folder, a lock left by a
dead process taken over, --overwrite keeping the lock (the atomic writes: test_files.py;
checkpoint saves: test_checkpoint.py)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from distinajax import config as config_lib
from distinajax.errors import describe
from distinajax.runs.run_folder import LOCK, RunFolder, RunLockedError

ROOT = Path(__file__).resolve().parents[1]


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
    from distinajax.commands.train import train_main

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
