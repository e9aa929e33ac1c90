"""Painted examples of an evaluation: a few frames with the model's detections (box, class,
score, distance) over the ground truth, so a reader sees what the numbers mean.

The detections are those the evaluator scored (same decode, same NMS), kept above a display
threshold: the evaluator counts every detection above eval.score_threshold (0.05 by
default, as the paper's protocol), far more boxes than a picture can show legibly.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from distinajax.files import atomic_write_bytes
from distinajax.inference.detections import Detections, GroundTruth
from distinajax.inference.draw import draw_detections

DISPLAY_SCORE = 0.3  # as predict.py's default --score
EXAMPLES = "examples"  # the folder of painted frames in an evaluation folder


def shown(det: Detections, score: float = DISPLAY_SCORE) -> Detections:
    """The detections at or above `score`."""
    keep = det.scores >= score
    return Detections(det.boxes[keep], det.scores[keep], det.labels[keep], det.distances[keep],
                      det.levels[keep] if det.levels is not None else None,
                      det.sigmas[keep] if det.sigmas is not None else None)  # fmt: skip


def paint_examples(examples: Sequence[tuple[str, Detections, GroundTruth]],
                   class_names: Sequence[str], out_dir: str | Path, *,
                   score: float = DISPLAY_SCORE) -> list[Path]:  # fmt: skip
    """Writes `<out_dir>/<image stem>.png` for each (image path, detections, ground truth);
    returns the files written. An image that cannot be read is skipped (it was read for the
    evaluation moments before, so this only happens when it vanished meanwhile)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    for image_path, det, gt in examples:
        image = cv2.imread(str(image_path), cv2.IMREAD_COLOR)
        if image is None:
            continue
        painted = draw_detections(image, shown(det, score), class_names, ground_truth=gt)
        ok, png = cv2.imencode(".png", painted)
        if not ok:
            continue
        target = out / f"{Path(image_path).stem}.png"
        atomic_write_bytes(target, np.asarray(png).tobytes())
        written.append(target)
    return written
