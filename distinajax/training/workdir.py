"""Run folders from the training side: may this folder take a new run, or resume the one it
holds with this config? And the metrics log trimmed to the resumed step."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

from distinajax import config as config_lib
from distinajax.config import Config, ConfigError
from distinajax.errors import UsageError
from distinajax.files import atomic_write_text
from distinajax.runs.run_folder import RunFolder


class RunExistsError(UsageError, RuntimeError):
    """The workdir already holds a run and neither resume nor overwrite was asked for."""


# Fields that may differ between a run's config.json and the config given with --resume:
# they change how long or how verbosely the run goes on, not what it trains (how its steps
# compile is no config field: distinajax.runtime's flags may change on any resume). Changing
# the length recomputes the learning-rate schedule for the new total (logged). Not
# `data.workers`: grain's iterator state is laid out per worker (a 2-worker state does not
# restore into a 0-worker iterator), so the data position needs the same worker count.
SAFE_ON_RESUME = (
    "train.epochs", "train.max_steps", "train.patience", "train.progress", "train.log_every",
    "data.worker_buffer", "eval.batch_size", "eval.nms",
    "data.allow_split_overlap",  # a run of before trained on shared frames: say so, go on
)


def config_differences(saved: Config, given: Config) -> list[str]:
    """'section.key' of every field that differs (and 'name')."""
    a, b = config_lib.to_dict(saved), config_lib.to_dict(given)
    out = ["name"] if a.get("name") != b.get("name") else []
    for section in config_lib.SECTIONS:
        for key in sorted(set(a[section]) | set(b[section])):
            if a[section].get(key) != b[section].get(key):
                out.append(f"{section}.{key}")
    return out


def run_exists(workdir: Path) -> bool:
    """A train.py run lives here: its config, its metrics or any checkpoint step."""
    return RunFolder(workdir).holds_run()


def prepare_workdir(workdir: Path, config: Config | None, *, resume: bool, overwrite: bool,
                    log: Callable[[str], None]) -> Config:
    """Guards a run folder and returns the config to train with.

    - a new run never writes into a folder holding another run (RunExistsError), unless
      `overwrite`, which moves the old run aside to `<workdir>.replaced-<time>` (the
      folder's lock, held by this process when it trains, stays);
    - `resume` needs a run (ConfigError otherwise: a mistyped path must not start afresh)
      and trains the run's own config; a given config may differ only in SAFE_ON_RESUME.
    """
    folder = RunFolder(workdir)
    cfg_path = folder.config
    if resume:
        if not cfg_path.exists():
            raise ConfigError(f"--resume: {workdir} holds no run (no config.json); check the "
                              "path, or drop --resume to start a new run there")
        saved = config_lib.load(cfg_path)
        if config is None:
            return saved
        diff = config_differences(saved, config)
        unsafe = [k for k in diff if k not in SAFE_ON_RESUME]
        if unsafe:
            raise ConfigError(
                f"--resume: the given config differs from the run's ({cfg_path}) in "
                f"{', '.join(unsafe)}; resume without --config/--set to continue the run as it "
                f"was, or start a new --workdir. Changeable on resume: {', '.join(SAFE_ON_RESUME)}")
        if diff:
            log(f"resuming with changed {', '.join(diff)} (the learning-rate schedule follows "
                "the new length)")
        return config
    if config is None:
        raise ConfigError("no config given for a new run")
    if folder.holds_run():
        if not overwrite:
            raise RunExistsError(
                f"{workdir} already holds a run; continue it with --resume, train into another "
                "--workdir, or pass --overwrite to move the old run aside (nothing is deleted)")
        aside = folder.move_run_aside()
        log(f"--overwrite: moved the previous run to {aside}")
    return config


def truncate_metrics(path: Path, last_step: int) -> None:
    """After a resume at `last_step`, drop the records of steps that will be trained again
    (and a line cut by a kill), so metrics.jsonl holds each step once."""
    if not path.exists():
        return
    keep = []
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue
        if int(rec.get("step", 0)) <= last_step:
            keep.append(line)
    atomic_write_text(path, "".join(k + "\n" for k in keep))
