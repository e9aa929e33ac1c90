"""Input-pipeline throughput at the KITTI canvas (320x1024) from PNGs at KITTI size.

Uses ../shared/data/kitti_sample/image_2 when present (frames repeated), else writes
1242x375 noise PNGs to a temporary folder. Reports a per-stage profile of one frame
(decode / resize / colour / normalise / targets) and samples/s of the training pipeline
for each worker count (worker start-up excluded, reported separately).

    .venv/bin/python benchmarks/bench_pipeline.py --workers 0 2 --batches 30
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from distinajax.data import pipeline as P
from distinajax.data import transforms as T
from distinajax.data.records import FrameAnnotation

SAMPLE = Path(__file__).resolve().parents[1].parent / "shared/data/kitti_sample/image_2"


def _frames(count: int, tmp: Path) -> tuple[list[FrameAnnotation], str]:
    rng = np.random.default_rng(0)
    paths = sorted(SAMPLE.glob("*.png")) if SAMPLE.is_dir() else []
    source = f"{len(paths)} KITTI frames from {SAMPLE}"
    if not paths:
        source = "generated 1242x375 noise PNGs"
        for i in range(8):
            path = tmp / f"{i:06d}.png"
            cv2.imwrite(str(path), rng.integers(0, 256, (375, 1242, 3), dtype=np.uint8))
            paths.append(path)
    sizes = {p: cv2.imread(str(p), cv2.IMREAD_UNCHANGED).shape[:2] for p in paths}
    frames = []
    for i in range(count):
        p = paths[i % len(paths)]
        h, w = sizes[p]
        n = 8
        xy = np.sort(rng.uniform(0, 1, (n, 2, 2)) * np.array([w, h]), axis=1)
        frames.append(
            FrameAnnotation(
                f"{i:06d}",
                str(p),
                (h, w),
                xy.reshape(n, 4).astype(np.float32),
                np.zeros(n, np.int32),
                np.full(n, 20.0, np.float32),
                np.zeros((0, 4), np.float32),
            )
        )
    return frames, source


def _profile(frame: FrameAnnotation, params: P.PipelineParams, repeats: int = 20) -> None:
    def timed(fn, *args):
        fn(*args)
        t = time.perf_counter()
        for _ in range(repeats):
            out = fn(*args)
        return out, (time.perf_counter() - t) / repeats * 1e3

    bgr, t_dec = timed(T.decode_image_bgr, frame.image_path)
    h, w = bgr.shape[:2]
    scale = T.resize_scale(h, w, params.min_side, params.max_side, params.canvas)
    size = T.resized_size(h, w, scale, params.canvas)
    small, t_res = timed(T.resize_image, bgr, size)
    rgb, t_cvt = timed(T.bgr_to_rgb, small)
    _, t_flip = timed(lambda x: T.normalize_into(T.hflip_image(x), params.canvas), rgb)
    _, t_norm = timed(T.normalize_into, rgb, params.canvas)
    _, t_pho = timed(T.photometric_jitter, rgb, T.PhotometricFactors(1.1, 0.9, 1.1))
    _, t_all = timed(P.load_example, frame, params)
    prof = {"decode_ms": t_dec, "resize_ms": t_res, "bgr_to_rgb_ms": t_cvt,
            "normalise_ms": t_norm, "flip_normalise_ms": t_flip, "photometric_ms": t_pho,
            "load_example_ms": t_all}
    print(
        f"per frame (ms, 1 thread={cv2.getNumThreads() == 1}): decode {t_dec:.2f}  "
        f"resize {t_res:.2f}  bgr->rgb {t_cvt:.2f}  normalise {t_norm:.2f}  "
        f"flip+normalise {t_flip:.2f}  photometric {t_pho:.2f}  load_example {t_all:.2f}"
    )
    return prof


def _throughput(frames, params, workers: int, batch_size: int, batches: int, threads: int):
    ds = P.build_train_dataset(frames, params, seed=16, batch_size=batch_size, read_threads=threads)
    t0 = time.perf_counter()
    it = P.make_iterator(ds, workers=workers, buffer=2)
    next(it)  # start-up: worker spawn and the first batch
    t1 = time.perf_counter()
    for _ in range(batches):
        batch = next(it)
    t2 = time.perf_counter()
    assert batch["image"].shape == (batch_size, *params.canvas, 3)
    if hasattr(it, "close"):
        it.close()
    return batches * batch_size / (t2 - t1), t1 - t0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--workers", type=int, nargs="+", default=[0, 2])
    parser.add_argument(
        "--threads", type=int, default=P.DEFAULT_READ_THREADS, help="grain read threads per process"
    )
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--batches", type=int, default=30)
    parser.add_argument("--photometric", action="store_true")
    parser.add_argument("--canvas", default="320x1024", help="HxW")
    parser.add_argument("--out", default="", help="JSON file for the results")
    args = parser.parse_args()
    canvas = tuple(int(v) for v in args.canvas.lower().split("x"))
    params = P.PipelineParams(photometric=args.photometric, hflip_prob=0.5, canvas=canvas,
                              min_side=canvas[0], max_side=canvas[1])
    with tempfile.TemporaryDirectory() as tmp:
        frames, source = _frames(120, Path(tmp))
        print(
            f"source: {source}; canvas {params.canvas}; batch {args.batch_size}; "
            f"photometric={params.photometric}; read_threads={args.threads}"
        )
        record = {"source": source, "canvas": list(params.canvas), "batch": args.batch_size,
                  "photometric": params.photometric, "read_threads": args.threads,
                  "load_start": list(os.getloadavg())}
        record["per_frame"] = _profile(frames[0], params)
        record["throughput"] = []
        for workers in args.workers:
            rate, startup = _throughput(
                frames, params, workers, args.batch_size, args.batches, args.threads
            )
            print(
                f"workers={workers}: {rate:.1f} samples/s (start-up + first batch {startup:.1f} s)"
            )
            record["throughput"].append(
                {"workers": workers, "samples_s": rate, "startup_s": startup})
        record["load_end"] = list(os.getloadavg())
    if args.out:
        Path(args.out).write_text(json.dumps(record, indent=1) + "\n")


if __name__ == "__main__":  # spawned grain workers re-import this module
    main()
