"""The run folder: the files a train.py run keeps, and the rules for writing them.

    RUN/config.json          the config the run trains (written once setup has worked)
    RUN/checkpoints/<step>/  orbax steps (runs/checkpoint.py)
    RUN/metrics.jsonl        one JSON record per logged step and validation
    RUN/summary.json         the end of training (steps, best step, last validation)
    RUN/train.txt, val.txt, test.txt   the split the run read (kept for evaluate.py)
    RUN/eval_<split>/        evaluate.py's results
    RUN/conv_plans.json      model.conv_impl=auto: the convolution forms the run compiled
                             (models/conv_tuner.py), reused by resume, evaluate and export
    RUN/train.lock           held by the one process that trains the run

One process trains a folder at a time: `RunFolder.lock()` takes an advisory lock on
`train.lock` (fcntl.flock, released by the kernel when the process dies) and writes the
holder's pid, host and start time into it, so that a second `train.py` on the same folder
fails at once with one line naming the holder. The file is removed when the lock ends; one
left by a dead process is taken over (and says so). evaluate.py and predict.py never take
it: they read the latest complete checkpoint of a run that is training and write only their
own outputs.

Files a user keeps are written atomically (`distinajax.files`).
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import socket
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from distinajax.errors import UsageError
from distinajax.files import aside_name, atomic_write_text

CONFIG = "config.json"
CHECKPOINTS = "checkpoints"
METRICS = "metrics.jsonl"
SUMMARY = "summary.json"
LOCK = "train.lock"
SPLIT_FILES = ("train.txt", "val.txt", "test.txt")
RESULTS = "results.json"  # in eval_<split>/


class RunLockedError(UsageError, RuntimeError):
    """Another live process trains this run folder."""


class RunFolder:
    """A train.py run directory: its file names, its lock and its atomic writes."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._lock_fd: int | None = None
        self._created: list[Path] = []  # what acquire() made: removed by release(discard)

    def __repr__(self) -> str:
        return f"RunFolder({str(self.path)!r})"

    # ------------------------------------------------------------------ names
    @property
    def config(self) -> Path:
        return self.path / CONFIG

    @property
    def checkpoints(self) -> Path:
        return self.path / CHECKPOINTS

    @property
    def metrics(self) -> Path:
        return self.path / METRICS

    @property
    def summary(self) -> Path:
        return self.path / SUMMARY

    @property
    def lock_path(self) -> Path:
        return self.path / LOCK

    def eval_dir(self, split: str) -> Path:
        return self.path / f"eval_{split}"

    def eval_results(self, split: str = "test") -> Path:
        """RUN/eval_<split>/results.json: what evaluate.py wrote (train.py: the test split)."""
        return self.eval_dir(split) / RESULTS

    def holds_run(self) -> bool:
        """A train.py run lives here: its config, its metrics or any checkpoint step."""
        ckpt = self.checkpoints
        return (self.config.exists() or self.metrics.exists()
                or (ckpt.is_dir() and any(p.name.isdigit() for p in ckpt.iterdir())))

    def read_summary(self) -> dict | None:
        """summary.json, or None when absent or unreadable (a run that never ended)."""
        try:
            data = json.loads(self.summary.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError):
            return None
        return data if isinstance(data, dict) else None

    # ----------------------------------------------------------------- writes
    def write_json(self, name: str, value: Any) -> Path:
        """RUN/name as indented JSON, atomically."""
        return atomic_write_text(self.path / name,
                                 json.dumps(value, indent=2, default=str) + "\n")

    def move_run_aside(self) -> Path:
        """--overwrite: moves every entry of the folder except the lock (which this process
        holds, so nobody starts training between the move and the new run) into
        `<folder>.replaced-<time>`; -> that folder."""
        entries = [p for p in self.path.iterdir() if p.name != LOCK]
        target = aside_name(self.path)
        target.mkdir(parents=True)
        for p in entries:
            p.rename(target / p.name)
        return target

    # ------------------------------------------------------------------- lock
    @contextlib.contextmanager
    def lock(self, log: Callable[[str], None] = print, *, command: str = "train.py"
             ) -> Iterator[RunFolder]:
        """Holds the folder's training lock for the block; RunLockedError when a live
        process holds it (the message names the holder)."""
        self.acquire(log, command=command)
        try:
            yield self
        except BaseException:
            # a command that failed before the folder held a run leaves no folder it
            # created: a mistyped path stays absent
            self.release(discard=not self.holds_run())
            raise
        self.release()

    def acquire(self, log: Callable[[str], None] = print, *, command: str = "train.py") -> None:
        if self._lock_fd is not None:
            return
        self._created = [p for p in (*reversed(self.path.parents), self.path)
                         if not p.exists()]
        self.path.mkdir(parents=True, exist_ok=True)
        while True:
            fd = os.open(self.lock_path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as e:
                os.close(fd)
                if e.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                    raise
                holder = _describe_holder(self.lock_path)
                raise RunLockedError(
                    f"{self.path} is being trained by {holder} (lock {self.lock_path}); wait "
                    "for it to end, or train into another --workdir (evaluate.py and "
                    "predict.py may read the run meanwhile)") from None
            # The holder before us may have removed the file (a start that failed): a lock
            # on that unlinked file guards nothing, so take the one now at the path.
            try:
                same = os.fstat(fd).st_ino == os.stat(self.lock_path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        previous = _read_holder(fd)
        if previous and not _same_process(previous):
            log(f"note: took over the lock of {self.path} from {_format_holder(previous)}, "
                "which is no longer running")
        record = {"pid": os.getpid(), "host": socket.gethostname(),
                  "since": time.strftime("%Y-%m-%d %H:%M:%S"), "command": command}
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(record) + "\n").encode(), 0)
        os.fsync(fd)
        self._lock_fd = fd

    def release(self, *, discard: bool = False) -> None:
        """Ends the lock and removes the lock file (a file left behind names a holder that
        died). discard: also remove the folders that `acquire` created, when empty, as
        after a command that failed before writing anything."""
        if self._lock_fd is None:
            return
        fd, self._lock_fd = self._lock_fd, None
        with contextlib.suppress(OSError):
            os.ftruncate(fd, 0)
        with contextlib.suppress(OSError):
            # while still held: a process waiting on this file sees it gone and takes the
            # one at the path (acquire's inode check)
            self.lock_path.unlink()
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)
        if discard:
            for folder in reversed(self._created):
                with contextlib.suppress(OSError):
                    folder.rmdir()  # only when empty
        self._created = []

    @property
    def locked_here(self) -> bool:
        return self._lock_fd is not None


def _read_holder(fd: int) -> dict | None:
    try:
        text = os.pread(fd, 4096, 0).decode("utf-8", "replace").strip()
        rec = json.loads(text) if text else None
    except (OSError, json.JSONDecodeError):
        return None
    return rec if isinstance(rec, dict) else None


def _describe_holder(path: Path) -> str:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return "another process"
    try:
        rec = _read_holder(fd)
    finally:
        os.close(fd)
    return _format_holder(rec) if rec else "another process"


def _format_holder(rec: dict) -> str:
    return (f"{rec.get('command', 'a process')} (pid {rec.get('pid', '?')} on host "
            f"{rec.get('host', '?')}, since {rec.get('since', '?')})")


def _same_process(rec: dict) -> bool:
    return rec.get("pid") == os.getpid() and rec.get("host") == socket.gethostname()
