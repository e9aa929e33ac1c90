"""train.py's command line: the config from --config (or the run's own on --resume), --data
and --set, the runtime choices, then `training.loop.train_and_evaluate` and the test-split
evaluation of the best checkpoint."""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Sequence
from pathlib import Path

from distinajax import config as config_lib
from distinajax.commands import common
from distinajax.errors import cli_entry
from distinajax.runs.run_folder import RunFolder


def resolve_config(args: argparse.Namespace) -> config_lib.Config:
    """--config, else on --resume the run's own config.json (whatever preset it was made
    from, not quickstart's), else quickstart; then --data and --set; then the classes a CSV
    class list names."""
    run_cfg = RunFolder(args.workdir or "").config
    if not args.config and args.resume and args.workdir and run_cfg.exists():
        cfg = config_lib.load(run_cfg)
    else:
        cfg = common.preset_config(args, default="quickstart")
    cfg = common.with_data_and_sets(cfg, args)
    from distinajax.data.datasets import classes_from_data

    # a CSV class list sets data.classes and num_classes; a num_classes given with --set
    # must agree with them (whatever its value, so the default's 8 too)
    given = any(item.split("=", 1)[0].strip() == "model.num_classes"
                for item in common.overrides(args))
    return classes_from_data(cfg, num_classes_given=given or None)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="train.py", description="Train DistinaNet.")
    common.add_config(p, default=None, note="default quickstart; with --resume the run's own "
                                            "config.json, with any --set applied to it")
    common.add_workdir(p, required=False, note="where the run is written (default "
                                               "runs/<config name>)")
    common.add_set(p)
    common.add_data(p)
    p.add_argument("--resume", action="store_true",
                   help="continue the run in --workdir from its latest checkpoint")
    p.add_argument("--overwrite", action="store_true",
                   help="--workdir holds a run: move it aside and start a new one")
    p.add_argument("--print-config", action="store_true", help="print the config and exit")
    p.add_argument("--no-eval", action="store_true",
                   help="skip the final test-split evaluation")
    common.add_runtime(p)
    return p


@cli_entry("train.py")
def train_main(argv: Sequence[str] | None = None) -> int:
    start = time.perf_counter()
    p = build_parser()
    args = p.parse_args(argv)
    if args.resume and args.overwrite:
        p.error("--resume and --overwrite exclude each other")
    runtime = common.runtime_options(args)
    # --resume alone continues the run as it was; anything given is checked against it.
    given = not args.resume or args.config or args.set or args.data
    cfg = resolve_config(args) if given else None
    if args.print_config:
        shown = cfg or config_lib.load(RunFolder(args.workdir or "runs/quickstart").config)
        print(json.dumps(config_lib.to_dict(shown), indent=2))
        return 0
    if args.resume and not args.workdir and cfg is None:
        p.error("--resume needs --workdir (the run to continue)")
    workdir = Path(args.workdir or f"runs/{cfg.name}")
    runtime.enable_compile_cache()
    if runtime.changed():  # config.json does not record them
        print("runtime choices: " + ", ".join(f"{k} {v}" for k, v in runtime.changed().items()))
    from distinajax.training.logs import fmt_number
    from distinajax.training.loop import train_and_evaluate

    summary = train_and_evaluate(cfg, workdir, resume=args.resume, overwrite=args.overwrite,
                                 runtime=runtime)
    import jax

    if jax.process_index() > 0:  # several processes: process 0 reports
        return 0
    if summary.get("already_finished"):
        results = RunFolder(workdir).eval_results("test")
        if args.no_eval or results.exists():  # nothing trained: nothing to evaluate anew
            return 0
    v = summary.get("last_validation", {})
    best = summary["best"]
    print(f"done: {summary['steps']} steps; last validation mAP {fmt_number(v.get('val/mAP'))}, "
          f"MAE {fmt_number(v.get('val/protocol_mae'))} m (matched detections); best "
          f"{fmt_number(best.get('best'))} at step {best.get('best_step')}")
    results = None
    if not args.no_eval and jax.process_count() > 1:
        # evaluate.py is a one-process tool; the test split is small next to training.
        print(f"several processes: evaluate the test split with one process: python "
              f"evaluate.py --workdir {workdir} --checkpoint best --split test")
        return 0
    if not args.no_eval:
        from distinajax.evaluation.runner import evaluate_run

        results = evaluate_run(workdir, checkpoint="best", split="test", runtime=runtime)
    from distinajax.training.closing import closing_summary

    run_cfg = cfg or config_lib.load(RunFolder(workdir).config)
    print(closing_summary(run_cfg, workdir, summary, results, time.perf_counter() - start))
    return 0
