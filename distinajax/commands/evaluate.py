"""evaluate.py's command line: a trained run, the checkpoint and split, --data and the --set
a trained run allows, the runtime choices; the work is `evaluation.runner.evaluate_run`."""

from __future__ import annotations

import argparse
from collections.abc import Sequence

from distinajax.commands import common
from distinajax.errors import cli_entry


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="evaluate.py", description="Evaluate a trained run.")
    common.add_workdir(p, required=True, note="written by train.py or convert")
    common.add_checkpoint(p)
    p.add_argument("--split", default="test", help="train, val or test")
    common.add_data(p, note="instead of the run's own data")
    common.add_set(p, note=common.TRAINED_SET_NOTE)
    p.add_argument("--out", default=None,
                   help="output folder (default RUN/eval_<split>; one holding another "
                        "evaluation's results is kept, and FOLDER_1, _2, ... used)")
    common.add_runtime(p)
    return p


@cli_entry("evaluate.py")
def evaluate_main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    runtime = common.runtime_options(args)
    runtime.enable_compile_cache()
    from distinajax.evaluation.runner import evaluate_run

    evaluate_run(args.workdir, checkpoint=args.checkpoint, split=args.split,
                 data_root=args.data, overrides=common.overrides(args), out_dir=args.out,
                 runtime=runtime)
    return 0
