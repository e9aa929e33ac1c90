"""Command-line front ends of train.py and evaluate.py (thin: the work is in the library)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from distinajax import config as config_lib
from distinajax.errors import cli_entry
from distinajax.runs.run_folder import RunFolder


def _resolve_config(args: argparse.Namespace) -> config_lib.Config:
    run_cfg = RunFolder(args.workdir or "").config
    if args.config:
        cfg = config_lib.load_preset(args.config)
    elif getattr(args, "resume", False) and args.workdir and run_cfg.exists():
        # --resume --set train.epochs=N: the run's own config with the change, whatever
        # preset it was made from (not quickstart's, which differs from most runs)
        cfg = config_lib.load(run_cfg)
    else:
        cfg = config_lib.load_preset("quickstart")
    if getattr(args, "data", None):
        cfg = config_lib.with_data_root(cfg, args.data)
    cfg = config_lib.apply_overrides(cfg, args.set or [])
    from distinajax.data.datasets import classes_from_data

    # a CSV class list sets data.classes and num_classes; a num_classes given with --set
    # must agree with them (whatever its value, so the default's 8 too)
    given = any(item.split("=", 1)[0].strip() == "model.num_classes" for item in args.set or [])
    return classes_from_data(cfg, num_classes_given=given or None)


@cli_entry("train.py")
def train_main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="train.py", description="Train DistinaNet.")
    p.add_argument("--config", default=None,
                   help="preset in configs/ or a .py path (default quickstart; with --resume "
                        "the run's own config.json, with any --set applied to it)")
    p.add_argument("--workdir", default=None, help="run directory (default runs/<config>)")
    p.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE",
                   help="override a config field (repeatable)")
    p.add_argument("--data", default=None,
                   help="dataset root (KITTI layout), or a .csv annotations file (read with "
                        "data.dataset=csv; the class list from data.csv_classes)")
    p.add_argument("--resume", action="store_true",
                   help="continue the run in --workdir from its latest checkpoint")
    p.add_argument("--overwrite", action="store_true",
                   help="--workdir holds a run: move it aside and start a new one")
    p.add_argument("--print-config", action="store_true", help="print the config and exit")
    p.add_argument("--no-eval", action="store_true",
                   help="skip the final test-split evaluation")
    args = p.parse_args(argv)
    if args.resume and args.overwrite:
        p.error("--resume and --overwrite exclude each other")
    # --resume alone continues the run as it was; anything given is checked against it.
    given = not args.resume or args.config or args.set or args.data
    cfg = _resolve_config(args) if given else None
    if args.print_config:
        shown = cfg or config_lib.load(RunFolder(args.workdir or "runs/quickstart").config)
        print(json.dumps(config_lib.to_dict(shown), indent=2))
        return 0
    if args.resume and not args.workdir and cfg is None:
        p.error("--resume needs --workdir (the run to continue)")
    workdir = Path(args.workdir or f"runs/{cfg.name}")
    enable_compilation_cache()
    from distinajax.training.loop import train_and_evaluate

    summary = train_and_evaluate(cfg, workdir, resume=args.resume, overwrite=args.overwrite)
    import jax

    if jax.process_index() > 0:  # several processes: process 0 reports
        return 0
    if summary.get("already_finished"):
        results = RunFolder(workdir).eval_results("test")
        if args.no_eval or results.exists():  # nothing trained: nothing to evaluate anew
            return 0
    v = summary.get("last_validation", {})
    best = summary["best"]
    print(f"done: {summary['steps']} steps; last validation mAP {v.get('val/mAP')}, "
          f"MAE {v.get('val/protocol_mae')} m (matched detections); best "
          f"{best.get('best')} at step {best.get('best_step')}")
    if not args.no_eval and jax.process_count() > 1:
        # evaluate.py is a one-process tool; the test split is small next to training.
        print(f"several processes: evaluate the test split with one process: python "
              f"evaluate.py --workdir {workdir} --checkpoint best --split test")
    elif not args.no_eval:
        from distinajax.evaluation.runner import evaluate_run

        evaluate_run(workdir, checkpoint="best", split="test")
    return 0


@cli_entry("evaluate.py")
def evaluate_main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="evaluate.py", description="Evaluate a trained run.")
    p.add_argument("--workdir", required=True, help="the run directory of train.py")
    p.add_argument("--checkpoint", default="best", help="best, latest or a step number")
    p.add_argument("--split", default="test", help="train, val or test")
    p.add_argument("--data", default=None,
                   help="override the dataset root (KITTI layout, or a .csv annotations file)")
    p.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE",
                   help="override an eval.* field or where the data is (data.root, "
                        "data.split_dir, ...; config.EVAL_OVERRIDES), repeatable")
    p.add_argument("--out", default=None,
                   help="output folder (default RUN/eval_<split>; one holding another "
                        "evaluation's results is kept, and FOLDER_1, _2, ... used)")
    args = p.parse_args(argv)
    enable_compilation_cache()
    from distinajax.evaluation.runner import evaluate_run

    evaluate_run(args.workdir, checkpoint=args.checkpoint, split=args.split,
                 data_root=args.data, overrides=args.set or [], out_dir=args.out)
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
