"""How this machine runs a program, apart from what the run is: the XLA CPU compiler's
operation order and kernel library, and the persistent compilation cache.

None of these changes a run's parameters, and its numbers at most by float32 round-off, so
they are not part of a run's config.json: one run may train on one machine with one choice
and be evaluated on another machine with another. Every command that compiles (train.py,
evaluate.py, predict.py, the sweep) reads them from its flags, else from the environment:

    --xla-scheduler auto|memory|concurrency|default   DISTINAJAX_XLA_SCHEDULER
    --xla-ynnpack auto|on|off                         DISTINAJAX_XLA_YNNPACK
    --compile-cache DIR|off                           JAX_COMPILATION_CACHE_DIR

`auto`, the default of both compiler choices, compiles the programs every earlier version
compiled: the memory-optimised scheduler on CPU; nothing on YNNPACK for programs without
gradients, and the train step's convolutions on XLA's own kernels (`distinajax.xla_options`,
docs/performance.md). The cache defaults to ~/.cache/distinajax/jax.
"""

from __future__ import annotations

import dataclasses
import logging
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from distinajax.errors import UsageError
from distinajax.memory import CPU_SCHEDULERS
from distinajax.xla_options import YNNPACK_CHOICES, compiler_options

# the CPU compiler's scheduler (distinajax.memory.xla_scheduler_options); auto: memory on
# CPU, the backend's own elsewhere
XLA_SCHEDULERS = ("auto", *CPU_SCHEDULERS)
# which programs run on YNNPACK's kernels (distinajax.xla_options.ynnpack_options)
XLA_YNNPACK = YNNPACK_CHOICES
CACHE_OFF = "off"
FIELDS = ("xla_scheduler", "xla_ynnpack", "compile_cache")
FLAGS = {"xla_scheduler": "--xla-scheduler", "xla_ynnpack": "--xla-ynnpack",
         "compile_cache": "--compile-cache"}
ENV = {"xla_scheduler": "DISTINAJAX_XLA_SCHEDULER", "xla_ynnpack": "DISTINAJAX_XLA_YNNPACK",
       "compile_cache": "JAX_COMPILATION_CACHE_DIR"}
CHOICES = {"xla_scheduler": XLA_SCHEDULERS, "xla_ynnpack": XLA_YNNPACK}
# Config fields of earlier versions that are runtime choices now: `--set` of one is an error
# naming the flag (`moved_field_message`), and a config.json holding one loads without it.
FORMER_CONFIG_FIELDS = {"train.xla_scheduler": "xla_scheduler",
                        "train.xla_ynnpack": "xla_ynnpack"}


log = logging.getLogger(__name__)
_NOTED: set[str] = set()  # the config files `note_former_fields` spoke of


class RuntimeOptionError(UsageError, ValueError):
    """An unknown runtime choice (a flag or an environment variable); the message names it
    and lists the valid values."""


def default_compile_cache() -> Path:
    return Path.home() / ".cache" / "distinajax" / "jax"


@dataclasses.dataclass(frozen=True)
class RuntimeOptions:
    """The runtime choices of one process (see the module docstring). compile_cache: a
    folder, "" for the default one, or "off"."""

    xla_scheduler: str = "auto"
    xla_ynnpack: str = "auto"
    compile_cache: str = ""

    def __post_init__(self) -> None:
        for name, choices in CHOICES.items():
            if getattr(self, name) not in choices:
                raise RuntimeOptionError(f"{FLAGS[name]} {getattr(self, name)!r} is not valid; "
                                         f"choose one of {list(choices)}")

    @classmethod
    def resolve(cls, environ: Mapping[str, str] | None = None,
                **given: str | None) -> RuntimeOptions:
        """Each field from `given` (a flag's value; None: not given), else from its
        environment variable (ENV), else the default. A bad environment value is a
        RuntimeOptionError naming the variable."""
        env = os.environ if environ is None else environ
        unknown = set(given) - set(FIELDS)
        if unknown:
            raise TypeError(f"unknown runtime option(s) {sorted(unknown)}; valid: {FIELDS}")
        values: dict[str, str] = {}
        for name in FIELDS:
            if given.get(name) is not None:
                values[name] = str(given[name])
                continue
            text = env.get(ENV[name], "").strip()
            if not text:
                continue
            if name in CHOICES:
                text = text.lower()
                if text not in CHOICES[name]:
                    raise RuntimeOptionError(f"{ENV[name]}={text!r} is not valid; choose one of "
                                             f"{list(CHOICES[name])} (or unset it)")
            values[name] = text
        return cls(**values)

    @classmethod
    def from_env(cls, environ: Mapping[str, str] | None = None) -> RuntimeOptions:
        """The environment's choices (what a library call without options runs with)."""
        return cls.resolve(environ)

    def compiler_options(self, program: str, backend: str | None = None,
                         dtype: str = "float32") -> dict[str, Any] | None:
        """The XLA compiler options of `program` ("train" | "inference") of a model
        computing in `dtype` under these choices (`distinajax.xla_options.compiler_options`)."""
        return compiler_options(self.xla_scheduler, self.xla_ynnpack, program, backend, dtype)

    def cache_folder(self) -> Path | None:
        """Where compiled programs are cached; None when the cache is off."""
        if self.compile_cache.strip().lower() == CACHE_OFF:
            return None
        return Path(self.compile_cache).expanduser() if self.compile_cache \
            else default_compile_cache()

    def enable_compile_cache(self) -> Path | None:
        """Points JAX's persistent compilation cache at `cache_folder()` (programs that took
        a second or more to compile), so a second run of the same config skips compiling;
        with "off" JAX caches nothing. Call before the first compile. -> the folder or None."""
        import jax  # the base layer imports no jax at module level

        folder = self.cache_folder()
        jax.config.update("jax_enable_compilation_cache", folder is not None)
        if folder is not None:
            jax.config.update("jax_compilation_cache_dir", str(folder))
            jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
        return folder

    def changed(self) -> dict[str, str]:
        """The choices that differ from the defaults, by flag (for a run's log)."""
        default = RuntimeOptions()
        return {FLAGS[f]: getattr(self, f) for f in ("xla_scheduler", "xla_ynnpack")
                if getattr(self, f) != getattr(default, f)}


def moved_field_message(path: str, value: str | None = None) -> str:
    """The one-line error for a former config field (FORMER_CONFIG_FIELDS) given as a
    config override: it names the flag and the environment variable that replace it."""
    name = FORMER_CONFIG_FIELDS[path]
    shown = value if value not in (None, "") else "VALUE"
    given = f"--set {path}={value}: " if value is not None else ""
    return (f"{given}{path} is not a config field any more: how this machine compiles is not "
            f"part of a run; pass {FLAGS[name]} {shown} to train.py, evaluate.py, predict.py "
            f"or the sweep, or set {ENV[name]}={shown}")


def note_former_fields(source: str, dropped: Mapping[str, Any]) -> None:
    """One log line (once per `source`, a config.json of an earlier version) when former
    config fields that `config.from_dict` dropped held other than the default: the run
    compiled with them, and a command now runs with its own flags instead."""
    changed = {path: value for path, value in dropped.items() if value != "auto"}
    if not changed or source in _NOTED:
        return
    _NOTED.add(source)
    flags = " ".join(f"{FLAGS[FORMER_CONFIG_FIELDS[path]]} {value}"
                     for path, value in changed.items())
    log.warning("%s: %s ignored: how this machine compiles is no longer part of a run's "
                "config; pass %s to compile as the run did", source,
                ", ".join(f"{path}={value!r}" for path, value in changed.items()), flags)
