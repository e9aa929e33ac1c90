"""`Predictor`: a restored run for batched inference on images of any size, and the
JSON records of its detections. The library behind predict.py (its files and videos:
`inference.media`; its command line: `commands.predict`); `Predictor(workdir).predict(images)`
works without them."""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from distinajax.data.focal_sources import read_sidecar_focal
from distinajax.data.pipeline import preprocess_image
from distinajax.inference.detections import Detections, GroundTruth
from distinajax.inference.postprocess import to_detections
from distinajax.inference.program import camera_to_metres, make_decode, make_predict_fn
from distinajax.nms import resolve_nms
from distinajax.runs.folder import restore_run
from distinajax.runtime import RuntimeOptions


class Predictor:
    """A restored run, ready for batched inference on RGB images of any size.

    predict_batch(images) -> Detections per image (boxes in that image's pixels).
    """

    def __init__(
        self,
        workdir: str | Path,
        checkpoint: str | int = "best",
        *,
        score_threshold: float = 0.3,
        nms_iou: float = 0.5,
        max_detections: int = 100,
        batch_size: int | None = None,
        nms: str | None = None,
        runtime: RuntimeOptions | None = None,
    ):
        """runtime: how the forward pass compiles (default: the environment's choices,
        `RuntimeOptions.from_env`)."""
        self.config, model, variables, self.step = restore_run(workdir, checkpoint)
        self.checkpoint = checkpoint
        self.class_names = list(self.config.data.classes)
        self.canvas = tuple(self.config.data.canvas)
        self.batch_size = int(batch_size or self.config.eval.batch_size)
        if self.batch_size < 1:
            raise ValueError(f"batch_size={self.batch_size} must be >= 1")
        self.score_threshold = float(score_threshold)
        self.nms_iou = float(nms_iou)
        self.max_detections = int(max_detections)
        self._variables = variables
        self.camera_aware = bool(self.config.model.camera_aware)
        self._to_metres = camera_to_metres(self.config)  # None for a plain run
        runtime = runtime or RuntimeOptions.from_env()
        # Compiled now, while the run's recorded convolution forms are the tuner's
        # (conv_impl=auto): a later run in this process starts the tuner afresh. One shape:
        # predict_batch pads every batch to batch_size.
        canvas = jax.ShapeDtypeStruct((self.batch_size, *self.canvas, 3), jnp.float32)
        self._forward = make_predict_fn(model, runtime.xla_scheduler, runtime.xla_ynnpack
                                        ).lower(variables, canvas).compile()
        # nms: 'auto' | 'device' | 'host', default the run's eval.nms (distinajax.nms).
        self.nms = resolve_nms(nms or self.config.eval.nms)
        self._decode = make_decode(self.config, nms=self.nms,
                                   score_threshold=self.score_threshold,
                                   iou_threshold=self.nms_iou,
                                   max_detections=self.max_detections)

    def preprocess(self, image_rgb: np.ndarray) -> tuple[np.ndarray, float]:
        """[h, w, 3] uint8 RGB -> ([H, W, 3] float32 canvas, scale): the eval transform."""
        return preprocess_image(image_rgb, self.config.data)

    def predict_batch(self, images_rgb: Sequence[np.ndarray],
                      focals: Sequence[float] | None = None) -> list[Detections]:
        """Up to `batch_size` RGB uint8 images -> their Detections (original pixels).

        focals: each image's focal length in its own pixels; required by a camera-aware
        run (ValueError without), ignored by a plain one. The batch is padded to
        `batch_size` with blank canvases so one compiled shape serves every call.
        """
        n = len(images_rgb)
        if not 0 < n <= self.batch_size:
            raise ValueError(f"predict_batch takes 1..{self.batch_size} images, got {n}")
        if self.camera_aware and (focals is None or len(focals) != n
                                  or not all(f and f > 0 for f in focals)):
            raise ValueError("this run is camera-aware (model.camera_aware): give each "
                             "image's focal length in pixels (predict_batch(images, focals); "
                             "on the command line --focal F or a <stem>.json sidecar)")
        h, w = self.canvas
        canvas = np.zeros((self.batch_size, h, w, 3), np.float32)
        scales = np.ones((self.batch_size,), np.float32)
        sizes = np.tile(np.asarray([[h, w]], np.int32), (self.batch_size, 1))
        focal_px = np.zeros((self.batch_size,), np.float32)  # network-input px; 0: padding
        for i, img in enumerate(images_rgb):
            canvas[i], scales[i] = self.preprocess(img)
            sizes[i] = img.shape[:2]
            if self.camera_aware:
                focal_px[i] = float(focals[i]) * scales[i]  # the resize scales the focal too
        outputs = self._forward(self._variables, jnp.asarray(canvas))
        if self._to_metres is not None:
            outputs = self._to_metres(outputs, jnp.asarray(focal_px))
        decoded = jax.device_get(self._decode(outputs))
        dets = to_detections(
            {k: np.asarray(v)[:n] for k, v in decoded.items()}, scales[:n], sizes[:n],
            score_threshold=self.score_threshold, iou_threshold=self.nms_iou,
            max_detections=self.max_detections,
        )  # fmt: skip
        return dets

    def predict(self, images_rgb: Iterable[np.ndarray], focal: float | None = None
                ) -> Iterator[Detections]:  # fmt: skip
        """Any number of RGB images, in batches -> Detections, in order (focal: px, the
        same for every image; required by a camera-aware run)."""
        for chunk in chunks(images_rgb, self.batch_size):
            yield from self.predict_batch(chunk, None if focal is None else [focal] * len(chunk))

    def input_focal(self, path: Path, given: float | None = None) -> float | None:
        """The focal length (px of the file) for one input of a camera-aware run: `given`
        (--focal), the `<stem>.json` sidecar, the KITTI calib ../calib/<stem>.txt, the run's
        data.default_focal; None when there is none. A plain run: None."""
        if not self.camera_aware:
            return None
        if given is not None:
            return float(given)
        focal = read_sidecar_focal(path)
        if focal is not None:
            return focal
        calib = path.parent.parent / "calib" / f"{path.stem}.txt"
        if calib.is_file():
            from distinajax.data.kitti import read_calib_p2

            return float(read_calib_p2(calib)[0, 0])
        return float(self.config.data.default_focal) or None


def chunks(items: Iterable[Any], size: int) -> Iterator[list[Any]]:
    """`items` in lists of `size` (the last one shorter)."""
    chunk: list[Any] = []
    for item in items:
        chunk.append(item)
        if len(chunk) == size:
            yield chunk
            chunk = []
    if chunk:
        yield chunk


# ------------------------------------------------------------------------------- records


def r(x: float, digits: int) -> float | None:
    """`x` rounded to `digits`, None where it is not finite."""
    # None, not NaN: the lines stay valid JSON even if a model outputs NaN.
    x = float(x)
    return round(x, digits) if np.isfinite(x) else None


def detection_records(det: Detections, class_names: Sequence[str]) -> list[dict[str, Any]]:
    """One JSON-ready dict per detection, highest score first."""
    out = []
    for i in np.argsort(-det.scores, kind="stable"):
        label = int(det.labels[i])
        out.append({
            "box": [r(v, 2) for v in det.boxes[i]],
            "class": class_names[label] if 0 <= label < len(class_names) else str(label),
            "label": label,
            "score": r(det.scores[i], 4),
            "distance": r(det.distances[i], 3),
            "level": int(det.levels[i]),
        })  # fmt: skip
        if det.sigmas is not None:  # model.distance_uncertainty: b (Laplace) / s (Gaussian)
            out[-1]["sigma"] = r(det.sigmas[i], 3)
    return out


def ground_truth_records(gt: GroundTruth, class_names: Sequence[str]) -> list[dict[str, Any]]:
    return [
        {"box": [r(v, 2) for v in b], "class": class_names[int(c)], "label": int(c),
         "distance": r(d, 3)}
        for b, c, d in zip(gt.boxes, gt.labels, gt.distances, strict=True)
    ]
