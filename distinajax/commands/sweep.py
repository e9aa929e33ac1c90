"""The sweep's command line (`python -m distinajax.sweep TABLE ...`): which table, rows,
scale and data, the runtime choices; the work is distinajax.training.sweep."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from distinajax.commands import common
from distinajax.errors import cli_entry
from distinajax.training import sweep as sweep_lib

PROG = "python -m distinajax.sweep"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=sweep_lib.__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("table", help="table1 .. table5")
    common.add_data(p, note="every row reads it (needed for --scale paper: the KITTI "
                            "training folder)")
    p.add_argument("--scale", choices=("paper", "quick"), default="quick")
    p.add_argument("--out", default="runs/sweeps")
    p.add_argument("--extra", default=None, help="a .py file with get_rows() adding rows")
    p.add_argument("--rows", default=None, help="comma-separated subset of row names")
    p.add_argument("--epochs", type=int, default=None, help="override every row's epochs")
    p.add_argument("--render", default=None, metavar="CSV",
                   help="re-render this table's CSV (and the .md beside it) with the paper's "
                        "values; trains nothing")
    common.add_runtime(p)
    return p


@cli_entry(PROG)
def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.render:
        try:
            md = sweep_lib.render_from_csv(args.table, args.render, scale=args.scale,
                                           extra=args.extra)
        except (OSError, ValueError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        print(f"wrote {md} and {args.render}")
        return 0
    runtime = common.runtime_options(args)
    runtime.enable_compile_cache()
    if str(Path.cwd()) not in sys.path:  # lets "configs.experiments.x:fn" paths import
        sys.path.insert(0, str(Path.cwd()))
    sweep_lib.run_sweep(args.table, scale=args.scale, data_root=args.data, out=args.out,
                        extra=args.extra, only=args.rows.split(",") if args.rows else None,
                        epochs=args.epochs, runtime=runtime)
    return 0
