"""Painting detections (box, class, score, distance) and ground truth on images with OpenCV.

Everything works on BGR uint8 images in original pixels (what cv2.imread / VideoCapture
give and cv2.imwrite / VideoWriter take) and returns a new image; nothing opens a window.
Sizes (line width, font) follow the image size so that labels stay readable on both a
320 px thumbnail and a 1242 px KITTI frame.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from distinajax.inference.detections import Detections, GroundTruth

FONT = cv2.FONT_HERSHEY_SIMPLEX
GT_COLOR = (255, 255, 255)  # BGR white: ground truth, thin, label under the box

# BGR colours per class index (Okabe-Ito, colour-blind friendly; cycled past its length),
# in the order of the KITTI class list.
PALETTE: tuple[tuple[int, int, int], ...] = (
    (0, 159, 230),  # Car: orange
    (233, 180, 86),  # Van: sky blue
    (115, 158, 0),  # Truck: bluish green
    (66, 228, 240),  # Pedestrian: yellow
    (0, 94, 213),  # Person_sitting: vermillion
    (167, 121, 204),  # Cyclist: reddish purple
    (178, 114, 0),  # Tram: blue
    (160, 160, 160),  # Misc: grey
)


def class_color(label: int) -> tuple[int, int, int]:
    """The BGR colour of class index `label`."""
    return PALETTE[int(label) % len(PALETTE)]


PLUS_MINUS = "\u00b1"


def format_distance(metres: float, sigma: float | None = None) -> str:
    """12.34 -> '12.3 m' (non-finite -> '? m'); with a sigma 1.06 -> '12.3 ± 1.1 m' (a
    non-finite sigma is left out)."""
    if not np.isfinite(metres):
        return "? m"
    if sigma is None or not np.isfinite(sigma):
        return f"{metres:.1f} m"
    return f"{metres:.1f} {PLUS_MINUS} {sigma:.1f} m"


def detection_text(name: str, score: float, metres: float, sigma: float | None = None) -> str:
    """The label painted above a detection: 'Car 0.87 12.3 m', or with the predicted
    sigma (model.distance_uncertainty) 'Car 0.87 12.3 ± 1.1 m'."""
    return f"{name} {score:.2f} {format_distance(metres, sigma)}"


def _ascii(text: str) -> str:
    # OpenCV's Hershey fonts are ASCII only ("±" would paint as "??"): measure and write a
    # "+", and _paint_label underlines it into a "±".
    return text.replace(PLUS_MINUS, "+")


def _style(image_shape: tuple[int, ...]) -> tuple[float, int, int]:
    """(font scale, text thickness, box thickness) for an image of this size."""
    h, w = image_shape[:2]
    side = float(min(h, w * 0.5))  # KITTI frames are ~3.3:1; lean on the height
    font_scale = float(np.clip(side / 700.0, 0.35, 1.2))
    text_t = 1 if font_scale < 0.8 else 2
    box_t = max(1, round(side / 180.0))
    return font_scale, text_t, box_t


def _text_color(bg: tuple[int, int, int]) -> tuple[int, int, int]:
    # Black on light backgrounds, white on dark ones (luma of the BGR colour).
    b, g, r = bg
    return (0, 0, 0) if 0.114 * b + 0.587 * g + 0.299 * r > 140 else (255, 255, 255)


def _label_rect(
    image_shape: tuple[int, ...], text: str, anchor: tuple[int, int], below: bool,
    font_scale: float, thickness: int, shift: int = 0,
) -> tuple[int, int, int, int]:
    """(x1, y1, x2, y2) of the filled label box attached at `anchor` (see `put_label`),
    moved `shift` label heights into the box, kept inside the image."""
    h, w = image_shape[:2]
    (tw, th), base = cv2.getTextSize(_ascii(text), FONT, font_scale, thickness)
    pad = max(1, thickness)
    box_w, box_h = tw + 2 * pad, th + base + 2 * pad
    x, y = int(anchor[0]), int(anchor[1])
    x = int(np.clip(x, 0, max(w - box_w, 0)))
    if below:
        top = y if y + box_h <= h else y - box_h  # no room under the box: go inside it
        top -= shift * box_h
    else:
        top = y - box_h if y - box_h >= 0 else y  # no room above the box: go inside it
        top += shift * box_h
    top = int(np.clip(top, 0, max(h - box_h, 0)))
    return x, top, x + box_w, top + box_h


def _overlaps(a: tuple[int, int, int, int], b: tuple[int, int, int, int]) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def _paint_label(image: np.ndarray, text: str, rect: tuple[int, int, int, int],
                 color: tuple[int, int, int], font_scale: float, thickness: int) -> None:
    x1, y1, x2, y2 = rect
    plain = _ascii(text)
    (_, th), _ = cv2.getTextSize(plain, FONT, font_scale, thickness)
    pad = max(1, thickness)
    cv2.rectangle(image, (x1, y1), (x2 - 1, y2 - 1), color, cv2.FILLED)
    base_y = y1 + pad + th
    cv2.putText(image, plain, (x1 + pad, base_y), FONT, font_scale, _text_color(color),
                thickness, cv2.LINE_AA)
    at = text.find(PLUS_MINUS)
    while at >= 0:  # the bar under each "+" that stands for a "±"
        (start, _), _ = cv2.getTextSize(plain[:at], FONT, font_scale, thickness)
        (end, _), _ = cv2.getTextSize(plain[:at + 1], FONT, font_scale, thickness)
        inset = max(1, (end - start) // 5)  # the glyph's side bearings
        cv2.line(image, (x1 + pad + start + inset, base_y), (x1 + pad + end - inset, base_y),
                 _text_color(color), thickness, cv2.LINE_AA)
        at = text.find(PLUS_MINUS, at + 1)


def put_label(
    image: np.ndarray,
    text: str,
    anchor: tuple[int, int],
    color: tuple[int, int, int],
    *,
    below: bool = False,
    font_scale: float | None = None,
    thickness: int | None = None,
) -> tuple[int, int, int, int]:
    """Writes `text` on a filled box of `color`, in place, kept inside the image.

    anchor: (x, y) of the box corner the label attaches to: its top-left corner (label
    drawn above it, or just inside when there is no room above), or with `below` its
    bottom-left corner (label drawn under it, or just inside at the image bottom).
    Returns the label's (x1, y1, x2, y2).
    """
    fs, tt, _ = _style(image.shape)
    fs = fs if font_scale is None else font_scale
    tt = tt if thickness is None else thickness
    rect = _label_rect(image.shape, text, anchor, below, fs, tt)
    _paint_label(image, text, rect, color, fs, tt)
    return rect


class _Labels:
    """Places labels so they do not cover each other where a free spot is near.

    Each label tries its preferred spot, then spots moved 1..`tries` label heights into
    its box; when all are taken it keeps the preferred one. Place the most important labels
    first; `paint` draws them in reverse order so those stay on top of any overlap.
    """

    def __init__(self, image_shape: tuple[int, ...], tries: int = 3):
        self.shape = image_shape
        self.tries = tries
        self.items: list[tuple[str, tuple[int, int, int, int], tuple[int, int, int], float,
                               int]] = []

    def place(self, text: str, anchor: tuple[int, int], color: tuple[int, int, int], *,
              below: bool = False, font_scale: float, thickness: int) -> None:
        rects = [_label_rect(self.shape, text, anchor, below, font_scale, thickness, k)
                 for k in range(self.tries + 1)]
        taken = [r for _, r, *_ in self.items]
        rect = next((r for r in rects if not any(_overlaps(r, t) for t in taken)), rects[0])
        self.items.append((text, rect, color, font_scale, thickness))

    def paint(self, image: np.ndarray) -> None:
        for text, rect, color, fs, tt in reversed(self.items):
            _paint_label(image, text, rect, color, fs, tt)


def draw_ground_truth(
    image_bgr: np.ndarray, gt: GroundTruth, class_names: Sequence[str]
) -> np.ndarray:
    """A copy of the image with GT boxes (white, thin) and 'GT Car 12.3 m' under each box;
    DontCare regions are outlined in grey."""
    out = image_bgr.copy()
    labels = _Labels(out.shape)
    _draw_gt_boxes(out, gt, class_names, labels)
    labels.paint(out)
    return out


def _name(class_names: Sequence[str], label: int) -> str:
    return class_names[label] if 0 <= label < len(class_names) else str(label)


def _draw_gt_boxes(image: np.ndarray, gt: GroundTruth, class_names: Sequence[str],
                   labels: _Labels) -> None:
    fs, tt, bt = _style(image.shape)
    for box in gt.ignore_boxes:
        x1, y1, x2, y2 = (round(float(v)) for v in box)
        cv2.rectangle(image, (x1, y1), (x2, y2), (110, 110, 110), 1)
    for box, label, d in zip(gt.boxes, gt.labels, gt.distances, strict=True):
        x1, y1, x2, y2 = (round(float(v)) for v in box)
        cv2.rectangle(image, (x1, y1), (x2, y2), GT_COLOR, max(1, bt - 1))
        labels.place(f"GT {_name(class_names, int(label))} {format_distance(float(d))}",
                     (x1, y2), GT_COLOR, below=True, font_scale=fs * 0.85, thickness=tt)


def draw_detections(
    image_bgr: np.ndarray,
    detections: Detections,
    class_names: Sequence[str],
    *,
    ground_truth: GroundTruth | None = None,
) -> np.ndarray:
    """A copy of the image with every detection's box and 'Class score distance' label
    ('Car 0.87 12.3 ± 1.1 m' when the detections carry sigmas).

    image_bgr: [h, w, 3] uint8, original pixels (the space of `detections.boxes`).
    All boxes are drawn before any label, so no line crosses a label; labels avoid each
    other where they can, and the best-scored ones stay on top. With `ground_truth`, GT
    boxes (white) are drawn too, their labels under the boxes (see `draw_ground_truth`).
    """
    if image_bgr.ndim != 3 or image_bgr.shape[2] != 3 or image_bgr.dtype != np.uint8:
        raise ValueError(f"expected an [h, w, 3] uint8 BGR image, got {image_bgr.shape} "
                         f"{image_bgr.dtype}")
    out = image_bgr.copy()
    fs, tt, bt = _style(out.shape)
    labels = _Labels(out.shape)
    order = np.argsort(-detections.scores, kind="stable")  # best first: best label spots
    for i in order[::-1]:  # boxes: best drawn last, on top
        x1, y1, x2, y2 = (round(float(v)) for v in detections.boxes[i])
        # Plain (not anti-aliased) lines: crisp for axis-aligned boxes, exact colours.
        cv2.rectangle(out, (x1, y1), (x2, y2), class_color(int(detections.labels[i])), bt)
    for i in order:
        x1, y1 = (round(float(v)) for v in detections.boxes[i][:2])
        label = int(detections.labels[i])
        sigma = None if detections.sigmas is None else float(detections.sigmas[i])
        text = detection_text(_name(class_names, label), float(detections.scores[i]),
                              float(detections.distances[i]), sigma)
        labels.place(text, (x1 - bt // 2, y1 - bt // 2), class_color(label), font_scale=fs,
                     thickness=tt)
    if ground_truth is not None:
        gt_boxes = out.copy()
        _draw_gt_boxes(gt_boxes, ground_truth, class_names, labels)
        # GT lines under the detections' lines: paint GT where the detections left pixels.
        untouched = np.all(out == image_bgr, axis=-1)
        out[untouched] = gt_boxes[untouched]
    labels.paint(out)
    return out
