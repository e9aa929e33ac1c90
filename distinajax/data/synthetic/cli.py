"""The command line: python -m distinajax.data.synthetic --out DIR --frames N [--seed 16]
[--layouts CSV] [--workers N] [--overwrite]. Exit status 1: foreign folder; 2: bad input."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence

from distinajax.data.records import DataFormatError
from distinajax.data.synthetic.cache import ForeignFolderError, generate
from distinajax.errors import cli_entry


@cli_entry("python -m distinajax.data.synthetic")
def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m distinajax.data.synthetic",
        description="Writes synthetic KITTI-format road scenes (image_2, label_2, calib, splits).",
    )
    ap.add_argument("--out", required=True,
                    help="output folder (KITTI training layout): new, empty, or made by an "
                         "earlier run of this command; any other folder is refused")
    ap.add_argument("--frames", type=int, default=600)
    ap.add_argument("--seed", type=int, default=16)
    ap.add_argument("--layouts", default=None,
                    help="KITTI label CSV: render its layouts (class, size, location, yaw)")
    ap.add_argument("--workers", type=int, default=0, help="processes (0: this one)")
    ap.add_argument("--overwrite", action="store_true",
                    help="regenerate even when a complete set with these settings exists "
                         "(only in a folder this command made)")
    args = ap.parse_args(argv)
    try:
        stats = generate(args.out, args.frames, seed=args.seed, layouts_csv=args.layouts,
                         workers=args.workers, overwrite=args.overwrite, log=print)  # fmt: skip
    except ForeignFolderError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    except (DataFormatError, ValueError, OSError) as e:  # bad --layouts, --frames, disk
        print(f"error: {e}", file=sys.stderr)
        return 2
    if stats.get("cached"):
        print(f"{args.out}: complete set of {args.frames} frames already there (seed "
              f"{args.seed}); use --overwrite to regenerate")  # fmt: skip
    print(json.dumps({k: v for k, v in stats.items() if k != "cached"}, indent=1))
    if not stats.get("cached"):
        print(f"{stats['frames']} frames in {stats['seconds']:.1f} s: "
              f"{stats['frames_per_second']:.1f} frames/s")  # fmt: skip
    return 0
