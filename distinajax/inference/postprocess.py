"""Post-processing on the host: class-wise NMS of what `distinajax.decode` kept.

Of the A*K (anchor, class) scores of each image the decoder keeps the `pre_nms_topk` best
(`distinajax.decode.make_decode_fn`, jitted, on the device). Class-wise NMS then runs per
image with OpenCV's `cv2.dnn.NMSBoxesBatched` (the reference `distinajax.nms` is tested
against: boxes with score > threshold and area > 0, visited by score, equal scores in index
order; IoU > iou_threshold suppresses), and boxes are mapped back to the original image's
pixels (`canvas px / scale`, clipped to the image). When the device NMS already ran
(`distinajax.nms`, a `valid` mask in the input) only the mapping back is done here.
"""

from __future__ import annotations

import cv2
import numpy as np

from distinajax.inference.detections import Detections
from distinajax.nms import DEGENERATE_AREA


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
    # Boxes without area are no candidates: OpenCV would treat any two of them as one box,
    # whatever their classes (its IoU of two empty boxes is 1). distinajax.nms does the same.
    area = np.prod(np.clip(boxes[:, 2:] - boxes[:, :2], 0, None).astype(np.float64), axis=1)
    keep = np.flatnonzero((scores > score_threshold) & (area > DEGENERATE_AREA))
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

    decoded: the decode_fn output as numpy, or the device NMS's output (`distinajax.nms`,
    with `valid` [B, D]): NMS already ran there with its own thresholds, so the threshold
    arguments are not used and only the valid entries are mapped back.
    scales [B]; image_sizes [B, 2] (h, w).
    """
    out = []
    valid = decoded.get("valid")
    for i in range(decoded["scores"].shape[0]):
        if valid is not None:
            idx = np.flatnonzero(valid[i])
        else:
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
            sigmas=decoded["sigmas"][i][idx] if "sigmas" in decoded else None,
        ))
    return out
