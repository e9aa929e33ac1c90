"""The scene generator's command line: python -m distinajax.data.synthetic --out DIR
--frames N [--seed 16] [--mix kitti|quickstart] [--layouts CSV] [--workers N] [--overwrite]
[camera: --focal F | --focal-scale K, --principal-point CX,CY, --image-size HxW].
Exit status 1: foreign folder;
2: bad input. The work is distinajax.data.synthetic (`generate`)."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence

from distinajax.data.records import DataFormatError
from distinajax.data.synthetic.cache import ForeignFolderError, generate
from distinajax.data.synthetic.camera import camera_from_args
from distinajax.data.synthetic.layout import MIXES
from distinajax.errors import cli_entry

PROG = "python -m distinajax.data.synthetic"


@cli_entry(PROG)
def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog=PROG,
        description="Writes synthetic KITTI-format road scenes (image_2, label_2, calib, splits).",
    )
    ap.add_argument("--out", required=True,
                    help="output folder (KITTI training layout): new, empty, or made by an "
                         "earlier run of this command; any other folder is refused")
    ap.add_argument("--frames", type=int, default=600)
    ap.add_argument("--seed", type=int, default=16)
    ap.add_argument("--layouts", default=None,
                    help="KITTI label CSV: render its layouts (class, size, location, yaw)")
    ap.add_argument("--mix", default="kitti", choices=sorted(MIXES),
                    help="the objects: kitti (KITTI's classes, distances and counts; default) "
                         "or quickstart (60 %% cars, 20 %% each pedestrians and cyclists, "
                         "at 4-32 m)")
    ap.add_argument("--workers", type=int, default=0, help="processes (0: this one)")
    ap.add_argument("--overwrite", action="store_true",
                    help="regenerate even when a complete set with these settings exists "
                         "(only in a folder this command made)")
    cam = ap.add_argument_group("camera (default: KITTI's P2, 1242x375; the scenes stay those "
                                "of --seed, only the rendering changes)")
    focal = cam.add_mutually_exclusive_group()
    focal.add_argument("--focal", type=float, default=None, help="focal length, pixels")
    focal.add_argument("--focal-scale", type=float, default=None,
                       help="KITTI's focal length (721.5377 px) times this factor")
    cam.add_argument("--principal-point", default=None, metavar="CX,CY",
                     help="pixels (default KITTI's 609.5593,172.854)")
    cam.add_argument("--image-size", default=None, metavar="HxW", help="default 375x1242")
    args = ap.parse_args(argv)
    try:
        camera = camera_from_args(args.focal, args.focal_scale, args.principal_point,
                                  args.image_size)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    try:
        stats = generate(args.out, args.frames, seed=args.seed, layouts_csv=args.layouts,
                         workers=args.workers, overwrite=args.overwrite, log=print,
                         camera=camera, mix=args.mix)  # fmt: skip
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
