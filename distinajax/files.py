"""Writing files a user keeps: atomically, and never over something else.

Every file the project writes that a user keeps (results, summaries, config.json, metrics
after a resume, split files, predictions, manifests) goes through `atomic_write` /
`atomic_write_text`: the content is written to a temporary file in the same folder,
flushed to disk and renamed over the target. A kill or a full disk at any instant leaves
either the complete earlier file or the complete new one, never a truncated one; the
temporary file is removed when the write fails, and the error names the target.

`move_aside` is how every `--overwrite` keeps what it replaces.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import IO


def _read_umask() -> int:
    # os.umask can only be read by setting it: done once, before any thread writes files
    mask = os.umask(0)
    os.umask(mask)
    return mask


_UMASK = _read_umask()


@contextlib.contextmanager
def atomic_write(path: str | Path, mode: str = "w", *, encoding: str | None = "utf-8",
                 newline: str | None = None) -> Iterator[IO]:
    """`with atomic_write(p) as f: f.write(...)`: `p` appears complete when the block ends
    without an exception, and is untouched when it raises (or the process dies)."""
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_write mode must be 'w' or 'wb', not {mode!r}")
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        kwargs = {} if "b" in mode else {"encoding": encoding, "newline": newline}
        with os.fdopen(fd, mode, **kwargs) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        with contextlib.suppress(OSError):  # mkstemp makes 0600; keep the usual mode
            os.chmod(tmp, 0o666 & ~_UMASK)
        os.replace(tmp, path)
    except BaseException as e:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(e, OSError) and e.errno is not None and not e.filename:
            # a write() that fails (a full disk) names no file: name the one being written
            raise OSError(e.errno, e.strerror or str(e), str(path)) from e
        raise


def atomic_write_text(path: str | Path, text: str, *, encoding: str = "utf-8") -> Path:
    """Writes `text` to `path` atomically (see `atomic_write`); -> path."""
    with atomic_write(path, "w", encoding=encoding) as f:
        f.write(text)
    return Path(path)


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Writes `data` to `path` atomically (see `atomic_write`); -> path."""
    with atomic_write(path, "wb") as f:
        f.write(data)
    return Path(path)


def aside_name(path: str | Path) -> Path:
    """`<path>.replaced-<time>`, numbered when taken: where --overwrite keeps `path`."""
    path = Path(path)
    aside = path.with_name(f"{path.name}.replaced-{time.strftime('%Y%m%d-%H%M%S')}")
    base, n = aside.name, 1
    while aside.exists():
        aside = aside.with_name(f"{base}-{n}")
        n += 1
    return aside


def move_aside(path: str | Path) -> Path:
    """Renames `path` (file or folder) to `aside_name(path)` and returns the new path: how
    every --overwrite keeps what it replaces."""
    aside = aside_name(path)
    shutil.move(str(path), str(aside))
    return aside
