"""The errors of weight import: a checkpoint that does not fit, a bad file, a failed download.

All are `distinajax.errors.UserError`s (the command-line front ends print their message as
one line, no traceback) and `ValueError`s (what callers caught before).
"""

from __future__ import annotations

from collections.abc import Sequence

from distinajax.errors import UserError


class WeightImportError(UserError, ValueError):
    """A checkpoint does not fit the model. Carries the lists, never a silent skip.

    missing: torch keys the model needs that the checkpoint lacks; unexpected: checkpoint
    keys nothing uses; mis_shaped: (torch key, checkpoint shape, expected torch shape);
    bad_values: (torch key, why) for arrays that cannot be weights (NaN/inf, an integer or
    bool dtype where floats belong, a negative BatchNorm variance).
    """

    def __init__(self, missing: Sequence[str] = (), unexpected: Sequence[str] = (),
                 mis_shaped: Sequence[tuple[str, tuple, tuple]] = (), *, source: str = "",
                 hints: Sequence[str] = (), bad_values: Sequence[tuple[str, str]] = (),
                 message: str | None = None):
        self.missing = list(missing)
        self.unexpected = list(unexpected)
        self.mis_shaped = list(mis_shaped)
        self.bad_values = list(bad_values)
        self.hints = list(hints)
        self.source = source
        if message is not None:
            super().__init__(message)
            return

        def block(title: str, items: list[str], limit: int = 25) -> str:
            if not items:
                return ""
            shown = "\n".join(f"    {s}" for s in items[:limit])
            more = f"\n    ... and {len(items) - limit} more" if len(items) > limit else ""
            return f"\n  {title} ({len(items)}):\n{shown}{more}"

        shaped = [f"{k}: checkpoint {list(a)} vs model {list(b)}" for k, a, b in self.mis_shaped]
        counts = (f"{len(self.missing)} missing, {len(self.unexpected)} unexpected, "
                  f"{len(self.mis_shaped)} mis-shaped")
        if self.bad_values:
            counts += f", {len(self.bad_values)} bad values"
        msg = (f"weights {source or ''} do not fit the model: {counts}"
               + block("missing", self.missing) + block("unexpected", self.unexpected)
               + block("mis-shaped", shaped)
               + block("bad values", [f"{k}: {why}" for k, why in self.bad_values]))
        if self.hints:
            msg += "\n  hints:\n" + "\n".join(f"    - {h}" for h in self.hints)
        super().__init__(msg)


class WeightFileError(WeightImportError):
    """A weights file that cannot be read as weights (damaged, empty, another format, or a
    pickle that holds more than tensors). One line: `weights file PATH: what; what to do`."""

    def __init__(self, path: object, what: str):
        self.path = str(path)
        super().__init__(source=self.path, message=f"weights file {path}: {what}")


class WeightDownloadError(WeightImportError):
    """Weights could not be downloaded or failed verification; nothing was left in the cache.
    The message names the URL, where the file belongs and how to place it by hand."""

    def __init__(self, url: str, message: str):
        self.url = url
        super().__init__(source=url, message=message)


# The old name of the error raised for a `.pth` without torch installed. `.pth` files no
# longer need torch (`distinajax.interop.pth`); the alias keeps callers' except clauses valid.
MissingTorchError = WeightFileError
