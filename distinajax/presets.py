"""Where a config comes from: a preset `distinajax.configs.<name>` (the checkout's top-level
`configs/` folder, installed as that subpackage), or a `.py` file given by path, each with a
`get_config()` (`config.load_preset` checks what it returns).

A config file is the user's code, not this project's: one that does not compile, raises,
or has no `get_config()` ends in one line naming the file and line (`PresetError`, raised
on as a ConfigError), never a traceback.
"""

from __future__ import annotations

import importlib
import importlib.resources
import importlib.util
import reprlib
import traceback
from pathlib import Path
from typing import Any

from distinajax.errors import UsageError, UserError

PRESET_PACKAGE = "distinajax.configs"


class PresetError(UsageError):
    """A preset or config file that gives no config; the message names it."""


def known_presets() -> list[str]:
    """Names of the presets shipped in the `distinajax.configs` package."""
    root = importlib.resources.files(PRESET_PACKAGE)
    return sorted(p.name[:-3] for p in root.iterdir()
                  if p.name.endswith(".py") and not p.name.startswith("_"))


def get_config_value(name_or_path: str) -> tuple[Any, str]:
    """-> (what `get_config()` of the preset or file returns, how to name its source)."""
    path = Path(name_or_path)
    if path.suffix == ".py":
        if not path.exists():
            raise PresetError(f"config file {path} not found")
        return _run_config_file(path), str(path)
    full = f"{PRESET_PACKAGE}.{name_or_path}"
    try:
        module = importlib.import_module(full)
    except ModuleNotFoundError as e:
        if e.name not in (full, PRESET_PACKAGE) and not (
                e.name and full.startswith(e.name + ".")):
            raise  # the preset exists but imports something missing: a real error
        raise PresetError(f"config preset {name_or_path!r} not found; known presets: "
                          f"{known_presets()} (or give a path to a .py file)") from None
    if not callable(getattr(module, "get_config", None)):
        raise PresetError(f"config {name_or_path!r} has no get_config() function")
    return module.get_config(), f"config preset {name_or_path!r}"


def _run_config_file(path: Path) -> Any:
    spec = importlib.util.spec_from_file_location(f"distinajax_preset_{path.stem}", path)
    assert spec and spec.loader
    module = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(module)
        get_config = getattr(module, "get_config", None)
        if not callable(get_config):
            raise PresetError(f"{path} has no get_config() function: define one that returns "
                              "a distinajax.config.Config")
        return get_config()
    except PresetError:
        raise
    except UserError as e:  # e.g. a ConfigError of a replace() in get_config: its message
        raise PresetError(f"{_line_in(path, e)}: {e}") from None
    except SyntaxError as e:  # IndentationError too; may be in a file the config imports
        name = e.filename or str(path)
        if Path(name).absolute() == path.absolute():
            name = str(path)  # as the user wrote it
        where = f"{name}:{e.lineno}" if e.lineno else name
        text = f" in {short_repr((e.text or '').strip())}" if (e.text or "").strip() else ""
        raise PresetError(f"{where}: syntax error ({e.msg}{text})") from None
    except Exception as e:  # noqa: BLE001 - anything the user's code raises
        raise PresetError(f"{_line_in(path, e)}: {type(e).__name__}: {e} (raised while "
                          "running the config file)") from None


def _line_in(path: Path, exc: BaseException) -> str:
    """`path:line` of the innermost frame of `exc`'s traceback in the file `path`."""
    target = path.absolute()
    lines = [f.lineno for f in traceback.extract_tb(exc.__traceback__)
             if Path(f.filename).absolute() == target]
    return f"{path}:{lines[-1]}" if lines else str(path)


def short_repr(value: Any, limit: int = 80) -> str:
    """repr(value) cut to about `limit` characters, for a message."""
    shortener = reprlib.Repr()
    shortener.maxstring = shortener.maxother = limit // 2
    text = shortener.repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."
