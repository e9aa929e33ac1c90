"""The inference program, built in one place for evaluate.py, predict.py and the export.

    outputs of the network (a camera-aware model: metres at the image's own focal length)
        -> device decode: sigmoid, top-k T = min(eval.pre_nms_topk, anchors * classes),
           box decode against the canvas's anchors           (distinajax.decode)
        -> the class-wise device NMS, padded with `valid`     (distinajax.nms), or the
           top-k alone, for the host NMS of `postprocess.to_detections`

`make_predict_fn(model)` is the jitted forward pass alone, `make_decode(config)` the chain
from the network's outputs; `make_inference_fn(config)` puts the forward pass in front of
the decode and the NMS in one program (what `jax.export` serialises).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax

from distinajax.anchors import AnchorGenerator
from distinajax.camera import make_to_metres
from distinajax.config import Config
from distinajax.data.focal_sources import reference_focal
from distinajax.decode import make_decode_fn
from distinajax.nms import apply_nms, resolve_nms, with_device_nms
from distinajax.xla_options import compiler_options, model_dtype

Decode = Callable[[dict], dict]


def make_predict_fn(model, xla_scheduler: str = "auto", xla_ynnpack: str = "auto"
                    ) -> Callable:
    """Jitted forward pass in inference mode: (variables, images) -> outputs (compiled with
    the CPU scheduler and kernel library these name: `xla_options.compiler_options`)."""
    return jax.jit(lambda variables, images: model.apply(variables, images, train=False),
                   compiler_options=compiler_options(xla_scheduler, xla_ynnpack, "inference",
                                                     dtype=model_dtype(model)))


def camera_to_metres(config: Config) -> Callable | None:
    """(outputs, focal [B] network px) -> outputs in metres for a camera-aware model
    (distinajax.camera); None for a plain one."""
    if not config.model.camera_aware:
        return None
    return make_to_metres(True, reference_focal(config.model, config.data))


def make_decode(config: Config, *, nms: str | None = None,
                score_threshold: float | None = None, iou_threshold: float | None = None,
                max_detections: int | None = None) -> Decode:
    """Network outputs -> detections on the canvas: jitted fn(outputs) -> {boxes [B, D, 4],
    scores, labels, distances, levels, (sigmas), valid [B, D]} after the device NMS, or the
    top-k [B, T] before it when `nms` resolves to "host" (`resolve_nms`; default
    eval.nms). Thresholds default to the config's eval section."""
    ec, canvas = config.eval, tuple(config.data.canvas)
    anchors = AnchorGenerator.from_config(config.anchors, config.model.levels)(canvas)
    decode = make_decode_fn(anchors.boxes, anchors.levels, canvas,
                            pre_nms_topk=ec.pre_nms_topk)
    if resolve_nms(nms or ec.nms) != "device":
        return decode
    return with_device_nms(
        decode,
        score_threshold=ec.score_threshold if score_threshold is None else score_threshold,
        iou_threshold=ec.nms_iou if iou_threshold is None else iou_threshold,
        max_detections=ec.max_detections if max_detections is None else max_detections)


def make_inference_fn(config: Config, model: Any = None) -> Callable:
    """-> fn(variables, images [B, H, W, 3]) -> detections after the device NMS at the
    config's eval thresholds; camera-aware: fn(variables, images, focal [B] network px)."""
    from distinajax.models import build_model

    model = model or build_model(config.model, config.anchors.num_anchors)
    ec = config.eval
    decode = make_decode(config, nms="host")  # the NMS below, inside the same program

    def detect(outputs: dict) -> dict:
        return apply_nms(decode(outputs), score_threshold=ec.score_threshold,
                         iou_threshold=ec.nms_iou, max_detections=ec.max_detections)

    to_metres = camera_to_metres(config)
    if to_metres is None:
        return lambda variables, images: detect(model.apply(variables, images, train=False))

    def infer_camera(variables, images, focal):
        return detect(to_metres(model.apply(variables, images, train=False), focal))

    return infer_camera
