"""The command line: python -m distinajax.data.synthetic --out DIR --frames N [--seed 16]
[--layouts CSV] [--workers N] [--overwrite] [camera: --focal F | --focal-scale K,
--principal-point CX,CY, --image-size HxW]. Exit status 1: foreign folder; 2: bad input."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from collections.abc import Sequence

from distinajax.data.records import DataFormatError
from distinajax.data.synthetic.cache import ForeignFolderError, generate
from distinajax.data.synthetic.camera import KITTI, Camera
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
                         camera=camera)  # fmt: skip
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


def camera_from_args(focal: float | None = None, focal_scale: float | None = None,
                     principal_point: str | None = None, image_size: str | None = None
                     ) -> Camera:  # fmt: skip
    """The Camera of the command-line options (None: KITTI's value). Raises ValueError
    naming the option and the expected form."""
    values: dict = {}
    if focal is not None:
        values["focal"] = float(focal)
    if focal_scale is not None:
        if not focal_scale > 0:
            raise ValueError(f"--focal-scale {focal_scale}: must be > 0")
        values["focal"] = KITTI.focal * float(focal_scale)
    if principal_point is not None:
        try:
            values["cx"], values["cy"] = (float(v) for v in principal_point.split(","))
        except ValueError:
            raise ValueError(f"--principal-point {principal_point!r}: expected CX,CY in "
                             "pixels, e.g. 609.5,172.9") from None
    if image_size is not None:
        try:
            values["height"], values["width"] = (int(v) for v in image_size.lower().split("x"))
        except ValueError:
            raise ValueError(f"--image-size {image_size!r}: expected HxW in pixels, e.g. "
                             "375x1242") from None
    try:
        return Camera(**{**dataclasses.asdict(KITTI), **values})
    except ValueError as e:
        raise ValueError(f"camera options: {e}") from None
