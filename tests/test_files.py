"""The atomic writes (distinajax/files.py): nothing half-written after a failure or a full
disk mid-write, the usual permissions, the evaluation's plots written the same way."""

from __future__ import annotations

import errno
import os

import pytest

from distinajax import files
from distinajax.errors import describe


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
