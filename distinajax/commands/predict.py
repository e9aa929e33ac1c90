"""predict.py's command line: a trained run over images, folders, globs or videos; the
annotated copies and DIR/predictions.jsonl (format: distinajax.inference.media).

    python predict.py --workdir RUN [--checkpoint best] INPUTS... --out DIR
        [--score 0.3] [--nms-iou 0.5] [--max-detections 100] [--nms auto|device|host]
        [--batch N] [--show-gt] [--max-frames N] [--jsonl predictions.jsonl] [--focal F]
        [--xla-scheduler ...] [--xla-ynnpack ...] [--compile-cache DIR|off]
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from distinajax.commands import common
from distinajax.config import NMS_SETTINGS
from distinajax.data.records import DataFormatError
from distinajax.errors import cli_entry
from distinajax.files import atomic_write
from distinajax.inference.media import (
    IMAGE_SUFFIXES,
    VIDEO_SUFFIXES,
    OutputNames,
    collect_inputs,
    is_image,
    is_video,
    predict_images,
    predict_video,
    predictions_file,
    resolve_focals,
)
from distinajax.inference.predictor import Predictor

PROG = "python -m distinajax.predict"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG,
        description="Detect objects and their distances in images or videos with a trained run.")
    p.add_argument("inputs", nargs="+", metavar="INPUT",
                   help="image files, folders, glob patterns or video files")
    common.add_workdir(p, required=True, note="written by train.py or convert")
    common.add_checkpoint(p)
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--score", type=float, default=0.3, help="score threshold (default 0.3)")
    p.add_argument("--nms-iou", type=float, default=0.5, help="NMS IoU threshold (default 0.5)")
    p.add_argument("--max-detections", type=int, default=100,
                   help="detections kept per image after NMS (default 100)")
    p.add_argument("--nms", choices=NMS_SETTINGS, default=None,
                   help="where NMS runs (default: the run's eval.nms; auto: per backend, "
                        "whichever measured faster)")
    p.add_argument("--batch", type=int, default=None,
                   help="images per forward pass (default: the run's eval.batch_size)")
    p.add_argument("--max-frames", type=int, default=0,
                   help="frames read from each video (0: all)")
    p.add_argument("--show-gt", action="store_true",
                   help="also draw the KITTI ground truth found at ../label_2/<id>.txt")
    p.add_argument("--jsonl", default="predictions.jsonl",
                   help="name of the JSON-lines file in --out (default predictions.jsonl)")
    p.add_argument("--focal", default=None, metavar="PIXELS",
                   help="focal length of every input, pixels of the file (camera-aware runs; "
                        "else a <stem>.json sidecar {\"focal\": F}, ../calib/<stem>.txt or "
                        "the run's data.default_focal)")
    common.add_runtime(p)
    return p


@cli_entry("predict")
def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    runtime = common.runtime_options(args)
    try:
        paths = collect_inputs(args.inputs)
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if not paths:
        print(f"error: {', '.join(args.inputs)}: no images ({', '.join(IMAGE_SUFFIXES)}) or "
              f"videos ({', '.join(VIDEO_SUFFIXES)}) in {'it' if len(args.inputs) == 1 else 'them'}"
              "; give image or video files, a folder of them or a quoted glob pattern",
              file=sys.stderr)
        return 2
    checkpoint: str | int = int(args.checkpoint) if args.checkpoint.isdigit() else args.checkpoint
    runtime.enable_compile_cache()
    t0 = time.perf_counter()  # the rate below counts loading and compiling the run too
    try:
        predictor = Predictor(args.workdir, checkpoint, score_threshold=args.score,
                              nms_iou=args.nms_iou, max_detections=args.max_detections,
                              batch_size=args.batch, nms=args.nms, runtime=runtime)
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.focal is not None and not predictor.camera_aware:
        print("note: --focal is ignored: this run is not camera-aware (model.camera_aware)",
              file=sys.stderr)
    try:
        focals = resolve_focals(predictor, paths, args.focal)
    except (DataFormatError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    names = OutputNames(out_dir)
    warn = lambda msg: print(msg, file=sys.stderr)  # noqa: E731
    jsonl_path = predictions_file(out_dir, names, args.jsonl, log=warn)
    images = [p for p in paths if is_image(p)]
    videos = [p for p in paths if is_video(p)]
    n_frames = n_det = 0
    errors: list[str] = []
    interrupted: KeyboardInterrupt | None = None
    # Written to a temporary file and renamed when done: a kill never leaves a cut line.
    # Ctrl-C (or SIGTERM) keeps the complete records written so far (exit 130 / 143).
    with atomic_write(jsonl_path) as jsonl:
        try:
            if images:
                done, det, errs = predict_images(predictor, images, jsonl, names,
                                                 show_gt=args.show_gt, log=warn, focals=focals)
                n_frames, n_det, errors = n_frames + done, n_det + det, errors + errs
            for v in videos:
                try:
                    done, det = predict_video(predictor, v, names(v, ".mp4"), jsonl,
                                              max_frames=args.max_frames,
                                              focal=focals.get(v))
                except OSError as e:
                    errors.append(str(e))
                    warn(f"warning: {e}; skipped")
                    continue
                n_frames, n_det = n_frames + done, n_det + det
        except KeyboardInterrupt as e:
            interrupted = e
    if interrupted is not None:
        err = KeyboardInterrupt(f"interrupted: the predictions made so far are in {jsonl_path}")
        err.exit_code = getattr(interrupted, "exit_code", 130)  # 143 after a SIGTERM
        raise err
    dt = time.perf_counter() - t0
    print(f"{predictor.config.name} @ step {predictor.step}: {n_frames} frames "
          f"({len(images)} images, {len(videos)} videos), {n_det} detections with score > "
          f"{args.score}, {dt:.1f} s ({n_frames / max(dt, 1e-9):.1f} frames/s incl. loading, "
          f"compile and I/O); wrote {jsonl_path}")
    if errors:
        print(f"{len(errors)} input(s) failed:\n  " + "\n  ".join(errors), file=sys.stderr)
        return 1
    return 0
