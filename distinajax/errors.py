"""The failures a user can cause, and the one handler every command-line front end uses.

An expected failure (bad config, missing or damaged data, a run folder in the way, a
damaged checkpoint or weight file, a full or read-only disk) ends in one line that names
the file and what to do, with exit code 2 (usage and config) or 1 (data, files, disk).
Anything else is a bug and keeps its traceback. Ctrl-C ends with one line and code 130;
SIGTERM (`kill`, a job scheduler) is handled as Ctrl-C is, and ends with code 143.
"""

from __future__ import annotations

import errno
import functools
import signal
import sys
import threading
from collections.abc import Callable, Sequence
from typing import TypeVar


class UserError(Exception):
    """Base of the errors whose message tells the user what to do (no traceback needed)."""

    exit_code = 1


class UsageError(UserError):
    """A wrong command, option or config value (exit code 2)."""

    exit_code = 2


# OSErrors that are the environment's, not the program's: the message is enough.
_ENV_ERRNOS = {errno.ENOSPC, errno.EROFS, errno.EDQUOT, errno.EACCES, errno.EPERM,
               errno.ENOENT, errno.EISDIR, errno.ENOTDIR, errno.EEXIST, errno.ENOTEMPTY}
_ENV_HINTS = {
    errno.ENOSPC: "the disk is full: free space or choose another folder",
    errno.EDQUOT: "the disk quota is exhausted: free space or choose another folder",
    errno.EROFS: "the file system is read-only: choose a writable folder",
    errno.EACCES: "permission denied: choose a folder you can write to",
    errno.EPERM: "operation not permitted: choose a folder you can write to",
}


def describe(exc: BaseException) -> tuple[str, int] | None:
    """(one-line message, exit code) for an expected failure, None for a bug."""
    if isinstance(exc, UserError):
        return str(exc), getattr(exc, "exit_code", 1)
    if isinstance(exc, KeyboardInterrupt):
        return (str(exc) or "interrupted"), getattr(exc, "exit_code", 130)
    if isinstance(exc, OSError) and exc.errno is None and isinstance(
            exc, FileNotFoundError | FileExistsError | PermissionError | NotADirectoryError
            | IsADirectoryError):
        return str(exc), 1  # raised by this project with a message that names the path
    if isinstance(exc, OSError) and exc.errno in _ENV_ERRNOS:
        where = " ".join(str(f) for f in (exc.filename, exc.filename2) if f)
        hint = _ENV_HINTS.get(exc.errno, "")
        text = f"{exc.strerror or exc}: {where}" if where else str(exc)
        return (f"{text}; {hint}" if hint else text), 1
    return None


class Terminated(KeyboardInterrupt):
    """SIGTERM turned into an interrupt, so a command keeps what Ctrl-C keeps (the complete
    predictions so far, a training's checkpoint at its step) instead of dying mid-write."""

    exit_code = 128 + signal.SIGTERM


def _raise_terminated(signum, frame) -> None:
    raise Terminated("terminated (SIGTERM)")


F = TypeVar("F", bound=Callable[..., int])


def cli_entry(prog: str) -> Callable[[F], F]:
    """Wraps a `main(argv) -> int`: expected failures print `prog: error: ...` and return
    their exit code; anything else propagates with its traceback."""

    def wrap(main: F) -> F:
        @functools.wraps(main)
        def run(argv: Sequence[str] | None = None) -> int:
            old = None
            if threading.current_thread() is threading.main_thread():
                old = signal.signal(signal.SIGTERM, _raise_terminated)
            try:
                return main(argv)
            except BaseException as e:  # noqa: BLE001 - SystemExit passes through below
                if isinstance(e, SystemExit):
                    raise
                known = describe(e)
                if known is None:
                    raise
                message, code = known
                label = "stopped" if isinstance(e, KeyboardInterrupt) else "error"
                print(f"{prog}: {label}: {message}", file=sys.stderr)
                return code
            finally:
                if old is not None:
                    signal.signal(signal.SIGTERM, old)

        return run  # type: ignore[return-value]

    return wrap
