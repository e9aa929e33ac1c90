"""Helpers for tests of the command lines."""

from __future__ import annotations


def one_error_line(capsys) -> str:
    """The one non-empty stderr line a command ended with (asserting no traceback)."""
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    return lines[0]
