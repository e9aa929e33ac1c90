"""Command-line front ends of train.py and evaluate.py (thin: the work is in the library)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from distinajax import config as config_lib
from distinajax.config import ConfigError


def _resolve_config(args: argparse.Namespace) -> config_lib.Config:
    cfg = config_lib.load_preset(args.config)
    if getattr(args, "data", None):
        kind = cfg.data.dataset
        if kind == "synthetic":  # a real root given to a synthetic preset means KITTI
            kind = "kitti"
        cfg = config_lib.replace(cfg, data={"root": args.data, "dataset": kind})
    return config_lib.apply_overrides(cfg, args.set or [])


def train_main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="train.py", description="Train DistinaNet.")
    p.add_argument("--config", default="quickstart", help="preset in configs/ or a .py path")
    p.add_argument("--workdir", default=None, help="run directory (default runs/<config>)")
    p.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE",
                   help="override a config field (repeatable)")
    p.add_argument("--data", default=None, help="dataset root (KITTI layout or CSV file)")
    p.add_argument("--resume", action="store_true", help="continue from the latest checkpoint")
    p.add_argument("--print-config", action="store_true", help="print the config and exit")
    p.add_argument("--no-eval", action="store_true",
                   help="skip the final test-split evaluation")
    args = p.parse_args(argv)
    try:
        cfg = _resolve_config(args)
    except ConfigError as e:
        print(f"config error: {e}", file=sys.stderr)
        return 2
    if args.print_config:
        print(json.dumps(config_lib.to_dict(cfg), indent=2))
        return 0
    workdir = Path(args.workdir or f"runs/{cfg.name}")
    enable_compilation_cache()
    from distinajax.interop.torch_import import MissingTorchError, WeightImportError
    from distinajax.training.loop import train_and_evaluate

    try:
        summary = train_and_evaluate(cfg, workdir, resume=args.resume)
    except (ConfigError, FileNotFoundError, WeightImportError, MissingTorchError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    v = summary.get("last_validation", {})
    print(f"done: {summary['steps']} steps; last validation MAE {v.get('val/mae')} m, "
          f"RMSE {v.get('val/rmse')}; best {summary['best']}")
    if not args.no_eval:
        from distinajax.evaluation.runner import evaluate_run

        evaluate_run(workdir, checkpoint="best", split="test")
    return 0


def evaluate_main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="evaluate.py", description="Evaluate a trained run.")
    p.add_argument("--workdir", required=True, help="the run directory of train.py")
    p.add_argument("--checkpoint", default="best", help="best, latest or a step number")
    p.add_argument("--split", default="test", help="train, val or test")
    p.add_argument("--data", default=None, help="override the dataset root")
    p.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE",
                   help="override an evaluation/data field (repeatable)")
    p.add_argument("--out", default=None, help="output folder (default RUN/eval_<split>)")
    args = p.parse_args(argv)
    enable_compilation_cache()
    from distinajax.evaluation.runner import evaluate_run

    try:
        evaluate_run(args.workdir, checkpoint=args.checkpoint, split=args.split,
                     data_root=args.data, overrides=args.set or [], out_dir=args.out)
    except (ConfigError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


def enable_compilation_cache() -> None:
    """Persistent XLA cache (default ~/.cache/distinajax/jax): a second run of the same
    config skips compilation. JAX_COMPILATION_CACHE_DIR overrides the folder."""
    import os

    import jax

    path = os.environ.get("JAX_COMPILATION_CACHE_DIR") or str(
        Path.home() / ".cache" / "distinajax" / "jax")
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
