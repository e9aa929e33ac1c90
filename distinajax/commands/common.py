"""The arguments the command lines share, defined once: --config, --set, --workdir, --data
and --checkpoint read the same way in every command that has them (the same help, the same
errors, the same coercion through distinajax.config), and every command that compiles
takes the runtime choices of distinajax.runtime (--xla-scheduler, --xla-ynnpack,
--compile-cache). A command adds a note to an argument's help where its use differs (a
default, what a trained run may change), never another text for the same thing."""

from __future__ import annotations

import argparse

from distinajax import config as config_lib
from distinajax.config import Config
from distinajax.runs.run_folder import RunFolder
from distinajax.runtime import ENV, XLA_SCHEDULERS, XLA_YNNPACK, RuntimeOptions

CONFIG_HELP = "preset in configs/ (e.g. quickstart, tiny, distinanet) or a .py file's get_config()"
SET_HELP = "override a config field, the value read as the field's type (repeatable)"
WORKDIR_HELP = "run folder (config.json, checkpoints/)"
DATA_HELP = ("dataset root (KITTI layout), or a .csv annotations file (read with "
             "data.dataset=csv; the class list from data.csv_classes)")
CHECKPOINT_HELP = "best, latest or a step number"
# what a trained run's --set may change (evaluate.py, convert export)
TRAINED_SET_NOTE = ("a trained run changes only eval.* and where the data is (data.root, "
                    "data.split_dir, ...; config.EVAL_OVERRIDES)")
RUNTIME_HELP = ("how this machine compiles and runs the programs, not part of a run's "
                "config.json: a flag not given is read from the environment variable its "
                "help names, else it takes its default")


def _help(base: str, note: str) -> str:
    return f"{base}; {note}" if note else base


def add_config(parser: argparse.ArgumentParser, *, default: str | None,
               note: str = "") -> None:
    """--config NAME|PATH (`preset_config` reads it)."""
    parser.add_argument("--config", default=default, metavar="NAME|PATH",
                        help=_help(CONFIG_HELP, note))


def add_set(parser: argparse.ArgumentParser, *, note: str = "") -> None:
    """--set SECTION.KEY=VALUE, repeatable (`overrides` lists them, [] when none)."""
    parser.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                        help=_help(SET_HELP, note))


def add_workdir(parser: argparse.ArgumentParser, *, required: bool, note: str = "") -> None:
    parser.add_argument("--workdir", required=required, default=None, metavar="RUN",
                        help=_help(WORKDIR_HELP, note))


def add_data(parser: argparse.ArgumentParser, *, note: str = "") -> None:
    """--data ROOT|CSV (`with_data_and_sets` applies it as config.with_data_root)."""
    parser.add_argument("--data", default=None, metavar="ROOT|CSV",
                        help=_help(DATA_HELP, note))


def add_checkpoint(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", default="best", help=CHECKPOINT_HELP)


def add_runtime(parser: argparse.ArgumentParser, *, cache: bool = True) -> None:
    """The runtime choices (`runtime_options` reads them): flags over the environment."""
    g = parser.add_argument_group("runtime choices", RUNTIME_HELP)
    g.add_argument("--xla-scheduler", choices=XLA_SCHEDULERS, default=None,
                   help="the order XLA's CPU compiler gives each program's operations: "
                        "memory (fewest live buffers), concurrency, default (XLA's own); "
                        "auto: memory on CPU, the backend's own elsewhere "
                        f"(default auto; ${ENV['xla_scheduler']})")
    g.add_argument("--xla-ynnpack", choices=XLA_YNNPACK, default=None,
                   help="which programs run on YNNPACK's CPU kernels: auto (none of the "
                        "programs without gradients; the train step's products and "
                        "reductions, not its convolutions), on (XLA's default: everything), "
                        f"off (nothing) (default auto; ${ENV['xla_ynnpack']})")
    if cache:
        g.add_argument("--compile-cache", default=None, metavar="DIR|off",
                       help="folder of the persistent compilation cache: a second run of the "
                            "same program skips compiling (default ~/.cache/distinajax/jax, "
                            f"${ENV['compile_cache']}; off: none)")


def overrides(args: argparse.Namespace) -> list[str]:
    """The --set items, in the order given."""
    return list(getattr(args, "set", None) or [])


def runtime_options(args: argparse.Namespace) -> RuntimeOptions:
    """The runtime choices of `add_runtime`'s flags, the environment's where none is given
    (a bad environment value is a UsageError naming the variable)."""
    return RuntimeOptions.resolve(**{name: getattr(args, name, None) for name in
                                     ("xla_scheduler", "xla_ynnpack", "compile_cache")})


def preset_config(args: argparse.Namespace, default: str | None) -> Config:
    """--config (a preset or a .py file), else the preset `default`, else the built-in
    defaults (`Config()`)."""
    name = getattr(args, "config", None) or default
    return config_lib.load_preset(name) if name else Config()


def with_data_and_sets(config: Config, args: argparse.Namespace) -> Config:
    """--data (config.with_data_root), then every --set (config.apply_overrides)."""
    if getattr(args, "data", None):
        config = config_lib.with_data_root(config, args.data)
    return config_lib.apply_overrides(config, overrides(args))


def trained_run_config(args: argparse.Namespace, tool: str) -> Config:
    """The config.json of the run in --workdir with --data and the --set items a trained
    run allows (config.check_eval_overrides; any other is a ConfigError naming `tool`)."""
    config = config_lib.load(RunFolder(args.workdir).config)
    config_lib.check_eval_overrides(overrides(args), tool)
    return with_data_and_sets(config, args)
