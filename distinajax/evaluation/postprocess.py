"""Post-processing: decode on the device (sigmoid, top-k, box decode), NMS on the host.

The device part is jitted and batched with fixed sizes: of the A*K (anchor, class) scores
of each image the `pre_nms_topk` best are kept and decoded. Class-wise NMS then runs per
image with OpenCV's `cv2.dnn.NMSBoxesBatched`, and boxes are mapped back to the original
image's pixels (`canvas px / scale`, clipped to the image).
"""

from __future__ import annotations

from collections.abc import Callable

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from distinajax.boxes import BoxCoder
from distinajax.evaluation.metrics import Detections


def make_decode_fn(
    anchors: np.ndarray,
    anchor_levels: np.ndarray,
    canvas: tuple[int, int],
    *,
    pre_nms_topk: int = 1000,
) -> Callable[[dict[str, jax.Array]], dict[str, jax.Array]]:
    """-> jitted fn(outputs) -> {boxes [B, T, 4] canvas px, scores [B, T], labels [B, T],
    distances [B, T], levels [B, T]}, T = min(pre_nms_topk, A * K), sorted by score.
    Outputs without `distance` (a RetinaNet) decode to NaN distances: the metrics leave
    non-finite pairs out (None), predict writes null and paints '? m'."""
    anchors_j = jnp.asarray(anchors)
    levels_j = jnp.asarray(anchor_levels)
    coder = BoxCoder()

    @jax.jit
    def decode(outputs: dict[str, jax.Array]) -> dict[str, jax.Array]:
        logits = outputs["cls_logits"].astype(jnp.float32)  # [B, A, K]
        b, a, k = logits.shape
        t = min(pre_nms_topk, a * k)
        # top-k on logits: sigmoid is monotone, so only the kept ones need it.
        top, idx = jax.lax.top_k(logits.reshape(b, a * k), t)
        anchor_idx, label = idx // k, idx % k
        deltas = jnp.take_along_axis(outputs["box_deltas"], anchor_idx[..., None], axis=1)
        boxes = coder.decode(deltas, anchors_j[anchor_idx], canvas)
        if "distance" in outputs:
            dist = jnp.take_along_axis(outputs["distance"], anchor_idx, axis=1)
        else:
            dist = jnp.full(anchor_idx.shape, jnp.nan, jnp.float32)
        return {
            "boxes": boxes,
            "scores": jax.nn.sigmoid(top),
            "labels": label.astype(jnp.int32),
            "distances": dist.astype(jnp.float32),
            "levels": levels_j[anchor_idx],
        }

    return decode


def nms_image(
    boxes: np.ndarray,
    scores: np.ndarray,
    labels: np.ndarray,
    *,
    score_threshold: float = 0.05,
    iou_threshold: float = 0.5,
    max_detections: int = 100,
) -> np.ndarray:
    """Class-wise NMS of one image -> kept indices, highest score first (<= max_detections).

    boxes [T, 4] x1y1x2y2, scores [T], labels [T].
    """
    keep = np.flatnonzero(scores > score_threshold)
    if keep.size == 0:
        return keep
    b = boxes[keep].astype(np.float64)
    xywh = np.stack([b[:, 0], b[:, 1], b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]], axis=1)
    picked = cv2.dnn.NMSBoxesBatched(
        xywh.tolist(), scores[keep].astype(float).tolist(), labels[keep].tolist(),
        score_threshold, iou_threshold,
    )
    picked = keep[np.asarray(picked, np.int64).reshape(-1)]
    order = np.argsort(-scores[picked], kind="stable")
    return picked[order][:max_detections]


def to_detections(
    decoded: dict[str, np.ndarray],
    scales: np.ndarray,
    image_sizes: np.ndarray,
    *,
    score_threshold: float = 0.05,
    iou_threshold: float = 0.5,
    max_detections: int = 100,
) -> list[Detections]:
    """Host side for a batch: NMS per image, boxes back to original pixels.

    decoded: the decode_fn output as numpy; scales [B]; image_sizes [B, 2] (h, w).
    """
    out = []
    for i in range(decoded["scores"].shape[0]):
        idx = nms_image(
            decoded["boxes"][i], decoded["scores"][i], decoded["labels"][i],
            score_threshold=score_threshold, iou_threshold=iou_threshold,
            max_detections=max_detections,
        )
        h, w = (float(x) for x in image_sizes[i])
        boxes = decoded["boxes"][i][idx] / float(scales[i])
        boxes = np.clip(boxes, 0.0, [w, h, w, h]).astype(np.float32)
        out.append(Detections(
            boxes=boxes,
            scores=decoded["scores"][i][idx],
            labels=decoded["labels"][i][idx],
            distances=decoded["distances"][i][idx],
            levels=decoded["levels"][i][idx],
        ))
    return out
