"""The data commands' command line (`python -m distinajax.data ...`).

    python -m distinajax.data check ROOT [--classes a,b,...] [--class-map src:tgt,...]
                                         [--distance z|euclidean] [--no-verify]
    python -m distinajax.data check ANNOTATIONS.csv --csv-classes CLASSES.csv [--no-verify]
    python -m distinajax.data split ROOT [--out DIR] [--seed 16] [--fractions 0.7,0.1,0.2]
    python -m distinajax.data anchors [ROOT] [--config NAME] [--set K=V] [--grid 2:5:0.25]

`check` reads everything in collect mode (decoding every image), prints the summary and exits
1 when anything was rejected or there was nothing to read, 0 when clean. `split` writes
train.txt / val.txt / test.txt (default: into ROOT).
`anchors` prints the share of objects some anchor covers at IoU >= anchors.fg_iou (by class,
box height and distance) and the anchors.size_factor that maximises it (data/coverage.py).
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from pathlib import Path

from distinajax.commands import common
from distinajax.config import DISTANCE_TARGETS, KITTI_CLASSES
from distinajax.data import coverage
from distinajax.data.csv_format import read_csv_dataset
from distinajax.data.kitti import list_frame_ids, read_kitti
from distinajax.data.records import DataFormatError
from distinajax.data.splits import make_split, write_split
from distinajax.errors import cli_entry
from distinajax.files import move_aside


def _names(text: str) -> tuple[str, ...]:
    return tuple(t.strip() for t in text.split(",") if t.strip())


def _class_map(text: str) -> tuple[tuple[str, str], ...]:
    pairs = []
    for item in _names(text):
        source, sep, target = item.partition(":")
        if not sep or not source or not target:
            raise argparse.ArgumentTypeError(f"class map entry {item!r} must be source:target")
        pairs.append((source, target))
    return tuple(pairs)


def _fractions(text: str) -> tuple[float, ...]:
    try:
        return tuple(float(t) for t in _names(text))
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"fractions {text!r}: {e}") from e


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m distinajax.data",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    commands = parser.add_subparsers(dest="command", required=True)

    check = commands.add_parser("check", help="read a dataset strictly and print a summary")
    check.add_argument("root", help="KITTI root (image_2/, label_2/, calib/) or a CSV file")
    check.add_argument(
        "--classes",
        type=_names,
        default=KITTI_CLASSES,
        help="comma-separated class names (default: the 8 KITTI classes)",
    )
    check.add_argument(
        "--class-map",
        type=_class_map,
        default=(),
        help="comma-separated source:target, target a class, ignore or drop",
    )
    check.add_argument("--distance", choices=DISTANCE_TARGETS, default="z")
    check.add_argument(
        "--no-verify",
        action="store_true",
        help="read image headers only; do not decode every image",
    )
    check.add_argument("--csv-classes", help="class list file (CSV format only)")

    split = commands.add_parser("split", help="write train/val/test split files")
    split.add_argument("root", help="KITTI root; ids are the label_2/*.txt names")
    split.add_argument("--out", help="folder for the split files (default: ROOT)")
    split.add_argument("--seed", type=int, default=16)
    split.add_argument(
        "--fractions",
        type=_fractions,
        default=(0.7, 0.1, 0.2),
        help="train,val,test fractions (default 0.7,0.1,0.2)",
    )
    split.add_argument("--overwrite", action="store_true",
                       help="replace existing split files (the old ones are kept as "
                            "NAME.txt.replaced-TIME)")
    _add_anchors(commands)
    return parser


def _add_anchors(commands: argparse._SubParsersAction) -> None:
    """The `anchors` subcommand (distinajax.data.coverage.command runs it)."""
    p = commands.add_parser(
        "anchors", help="anchor coverage of a dataset and the best anchors.size_factor",
        description=coverage.__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("root", nargs="?", default=None,
                   help="KITTI root (image_2/, label_2/) or a CSV annotations file "
                        "(default: the config's data; generated scenes are made once)")
    common.add_config(p, default="quickstart",
                      note="default quickstart: its canvas, resize, anchors and levels")
    common.add_set(p)
    p.add_argument("--csv-classes", default=None, help="class list file (CSV format)")
    p.add_argument("--grid", type=coverage.parse_grid,
                   default=coverage.parse_grid(coverage.DEFAULT_GRID),
                   help=f"size factors to try: start:stop:step or a,b,c (default "
                        f"{coverage.DEFAULT_GRID})")


def _check(args: argparse.Namespace) -> int:
    verify = not args.no_verify
    if args.root.endswith(".csv"):
        if not args.csv_classes:
            print("error: a CSV dataset needs --csv-classes CLASSES.csv", file=sys.stderr)
            return 2
        if args.classes != KITTI_CLASSES or args.class_map or args.distance != "z":
            # The class list file defines the classes and the CSV holds the distance itself.
            print("error: --classes/--class-map/--distance apply to KITTI only", file=sys.stderr)
            return 2
        _, summary = read_csv_dataset(
            args.root, args.csv_classes, on_error="collect", verify_images=verify
        )
    else:
        _, summary = read_kitti(
            args.root,
            classes=args.classes,
            class_map=args.class_map,
            distance_target=args.distance,
            on_error="collect",
            verify_images=verify,
        )
    print(summary.format(max_problems=200))
    if not summary.frames and not summary.rejected_frames and not summary.problems:
        # "OK on 0 frames" would pass a wrong path (or an empty label_2/) as a clean dataset.
        where = args.root if args.root.endswith(".csv") else f"{args.root}/label_2"
        print(f"error: {where} holds no frames to check: give a dataset root with "
              "labelled frames (KITTI: ROOT/label_2/XXXXXX.txt beside ROOT/image_2/)",
              file=sys.stderr)
        return 1
    return 0 if summary.ok else 1


def _split(args: argparse.Namespace) -> int:
    ids = list_frame_ids(args.root)
    if not ids:
        print(f"error: {args.root}/label_2 holds no label files (XXXXXX.txt): no split written",
              file=sys.stderr)
        return 1
    given = f"--fractions {','.join(f'{f:g}' for f in args.fractions)}"
    try:
        split = make_split(ids, seed=args.seed, fractions=args.fractions)
    except ValueError as e:
        print(f"error: {given}: {e}; nothing was written", file=sys.stderr)
        return 2
    empty = [name for name, part in split.items() if not part]
    if empty:  # training refuses an empty split file: refuse it here, before writing one
        least = math.ceil(1000 / len(ids)) / 1000  # rounded up: floor(n x least) >= 1
        fix = (f"give every split a fraction of at least {least:g} (one frame)"
               if len(ids) >= 3 else "three splits need at least 3 frames: add frames")
        print(f"error: {given} leaves {' and '.join(empty)} empty for the {len(ids)} frames of "
              f"{args.root} (val and test get floor(frames x fraction) each, train the rest); "
              f"{fix}; nothing was written", file=sys.stderr)
        return 2
    out = Path(args.out or args.root)
    present = [out / f"{name}.txt" for name in split if (out / f"{name}.txt").exists()]
    if present and not args.overwrite:
        # runs trained on this root may read these files: replacing them would change those
        # runs' splits (their folders keep a copy since 2026-12-20; older ones do not)
        print(f"error: {', '.join(str(p) for p in present)} already exist: pass --overwrite "
              "to replace them (the old files are kept beside them), or --out DIR for new "
              "split files elsewhere; nothing was written", file=sys.stderr)
        return 1
    for p in present:
        print(f"kept the old {p.name} as {move_aside(p)}")
    for path in write_split(out, split):
        print(f"{path}: {len(split[path.stem])} frames")
    return 0


@cli_entry("python -m distinajax.data")
def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        if args.command == "anchors":
            return coverage.command(args)
        return _check(args) if args.command == "check" else _split(args)
    except DataFormatError as e:  # fatal: e.g. no label_2 folder, unreadable class list
        print(f"error: {e}", file=sys.stderr)
        return 1
    except (ValueError, OSError) as e:  # a bad option value (class map, fractions, ...)
        print(f"error: {e}", file=sys.stderr)
        return 2

