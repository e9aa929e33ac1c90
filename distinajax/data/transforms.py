"""Pure numpy/OpenCV image and box transforms used by the input pipeline.

Everything here is a plain numpy/OpenCV function of its arguments (no grain, no JAX
arrays, no global state besides constants), so the same code serves the training pipeline,
evaluation and single-image prediction. Images are HWC; boxes are [N, 4] float32 x1 y1 x2
y2 in pixels; box areas are `distinajax.boxes`' numpy formula.

Conventions:
- Decoded images stay uint8 until `normalize_into`, which writes float32 straight into the
  fixed canvas with one fused multiply-add per pixel: (x / 255 - mean) / std.
- Padding is bottom/right with 0 *after* normalisation, i.e. the padded area equals the
  ImageNet mean colour, as a mean-subtracted network expects.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from distinajax.boxes import box_area_np
from distinajax.data.records import DataFormatError

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)
# (x / 255 - mean) / std == x * _NORM_MUL + _NORM_ADD, for x in [0, 255] RGB.
_NORM_MUL = (1.0 / (255.0 * IMAGENET_STD)).astype(np.float32)
_NORM_ADD = (-IMAGENET_MEAN / IMAGENET_STD).astype(np.float32)
# The same map tabulated for uint8 input: [1, 256, 3] float32 for cv2.LUT, which is ~7x
# faster than the broadcast multiply-add and gives bit-identical values.
_NORM_LUT = (np.arange(256, dtype=np.float32)[:, None] * _NORM_MUL + _NORM_ADD).reshape(1, 256, 3)

# Photometric jitter strengths: each factor is drawn uniformly from [1 - s, 1 + s].
BRIGHTNESS = 0.2
CONTRAST = 0.2
SATURATION = 0.2


def decode_image_bgr(path: str) -> np.ndarray:
    """Reads an image file with OpenCV. Returns [h, w, 3] uint8 in OpenCV's BGR order.

    Raises DataFormatError(path, 0, "image", ...) when the file is missing or undecodable.
    Grayscale and 16-bit files are converted to 3-channel 8-bit by IMREAD_COLOR.
    """
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise DataFormatError(str(path), 0, "image", "cannot read or decode the image file")
    return image


def bgr_to_rgb(image: np.ndarray) -> np.ndarray:
    """[h, w, 3] BGR -> RGB (a new contiguous array)."""
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def resize_scale(
    height: int,
    width: int,
    min_side: int,
    max_side: int,
    canvas: tuple[int, int],
    jitter: float = 1.0,
) -> float:
    """The factor mapping original pixels to canvas pixels.

    As the reference resizer: min(min_side / short side, max_side / long side), then
    multiplied by `jitter` (scale augmentation). If the result would not fit the canvas
    (H, W) it is reduced to the largest scale that does, so the whole image is always
    kept (never cropped). For KITTI at the default canvas (320, 1024) the long side
    already fills the canvas width, so a jitter > 1 is clamped back to the base scale.
    """
    short, long = min(height, width), max(height, width)
    scale = min(min_side / short, max_side / long) * jitter
    canvas_h, canvas_w = canvas
    return float(min(scale, canvas_h / height, canvas_w / width))


def resized_size(height: int, width: int, scale: float, canvas: tuple[int, int]) -> tuple[int, int]:
    """(h', w') = round(size * scale) as the reference, never exceeding the canvas."""
    canvas_h, canvas_w = canvas
    new_h = max(1, min(round(height * scale), canvas_h))
    new_w = max(1, min(round(width * scale), canvas_w))
    return new_h, new_w


def resize_image(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Bilinear resize of [h, w, C] to size (h', w'); returned as is when already that size."""
    new_h, new_w = size
    if image.shape[:2] == (new_h, new_w):
        return image
    return cv2.resize(image, (new_w, new_h), interpolation=cv2.INTER_LINEAR)


def hflip_image(image: np.ndarray) -> np.ndarray:
    """Mirrors [h, w, C] left-right into a new contiguous array (cheaper downstream than a
    negative-stride view)."""
    return cv2.flip(image, 1)


def hflip_boxes(boxes: np.ndarray, width: float) -> np.ndarray:
    """Mirrors [N, 4] boxes in an image of `width` pixels: x1' = width - x2, x2' = width - x1."""
    out = boxes.copy()
    out[:, 0] = width - boxes[:, 2]
    out[:, 2] = width - boxes[:, 0]
    return out


def clip_boxes(boxes: np.ndarray, height: float, width: float) -> np.ndarray:
    """Clips [N, 4] boxes to [0, width] x [0, height]. Degenerate boxes are kept."""
    out = boxes.copy()
    np.clip(out[:, 0::2], 0.0, width, out=out[:, 0::2])
    np.clip(out[:, 1::2], 0.0, height, out=out[:, 1::2])
    return out


@dataclasses.dataclass(frozen=True)
class PhotometricFactors:
    """Multiplicative factors; 1.0 leaves the image unchanged."""

    brightness: float = 1.0
    contrast: float = 1.0
    saturation: float = 1.0

    @classmethod
    def draw(cls, rng: np.random.Generator) -> PhotometricFactors:
        b, c, s = rng.uniform(-1.0, 1.0, size=3)
        return cls(1.0 + BRIGHTNESS * b, 1.0 + CONTRAST * c, 1.0 + SATURATION * s)


def photometric_jitter(image_rgb: np.ndarray, factors: PhotometricFactors) -> np.ndarray:
    """Brightness, contrast then saturation, as torchvision's ColorJitter (fixed order).

    image_rgb: [h, w, 3] uint8 or float RGB in [0, 255]. Returns [h, w, 3] float32 in
    [0, 255] (clipped after each step, like the uint8 reference would saturate).
    Grayscale (ITU-R 601 luma) comes from cv2.cvtColor: several times faster than a numpy
    dot over the channel axis.
    """
    x = image_rgb.astype(np.float32)  # always a copy: the input is never modified
    if factors.brightness != 1.0:
        x *= np.float32(factors.brightness)
        np.clip(x, 0.0, 255.0, out=x)
    if factors.contrast != 1.0:
        c = np.float32(factors.contrast)
        mean = np.float32(cv2.mean(cv2.cvtColor(x, cv2.COLOR_RGB2GRAY))[0])
        x *= c  # (x - mean) * c + mean
        x += (np.float32(1.0) - c) * mean
        np.clip(x, 0.0, 255.0, out=x)
    if factors.saturation != 1.0:
        s = float(factors.saturation)
        gray = cv2.cvtColor(cv2.cvtColor(x, cv2.COLOR_RGB2GRAY), cv2.COLOR_GRAY2RGB)
        x = cv2.addWeighted(x, s, gray, 1.0 - s, 0.0)  # gray + (x - gray) * s
        np.clip(x, 0.0, 255.0, out=x)
    return x


def normalize_into(image_rgb: np.ndarray, canvas: tuple[int, int]) -> np.ndarray:
    """ImageNet normalisation of an RGB image written into the top-left of a zero canvas.

    image_rgb: [h, w, 3] uint8 (or float in [0, 255]) with h <= H, w <= W.
    Returns [H, W, 3] float32; the bottom/right padding is 0 (= the mean colour).
    """
    canvas_h, canvas_w = canvas
    h, w = image_rgb.shape[:2]
    if h > canvas_h or w > canvas_w:
        raise ValueError(f"image {h}x{w} does not fit the canvas {canvas_h}x{canvas_w}")
    out = np.zeros((canvas_h, canvas_w, 3), dtype=np.float32)
    view = out[:h, :w]
    if image_rgb.dtype == np.uint8:
        # Table look-up written straight into the canvas view (row-strided is fine).
        result = cv2.LUT(np.ascontiguousarray(image_rgb), _NORM_LUT, dst=view)
        if result is not view:  # OpenCV declined the view: copy its result instead
            view[...] = result
        return out
    # Float input (after photometric jitter): two in-place passes, no float temporary.
    np.multiply(image_rgb, _NORM_MUL, out=view, casting="unsafe")
    view += _NORM_ADD
    return out


def box_areas(boxes: np.ndarray) -> np.ndarray:
    """[N, 4] -> [N] areas in the boxes' dtype, 0 for degenerate boxes."""
    return box_area_np(boxes)


def select_largest(boxes: np.ndarray, limit: int) -> np.ndarray:
    """Indices of the `limit` largest boxes (by area), in their original order.

    boxes: [N, 4]. Returns [min(N, limit)] int64. Ties keep the earlier box.
    """
    n = boxes.shape[0]
    if n <= limit:
        return np.arange(n)
    order = np.argsort(-box_areas(boxes), kind="stable")[:limit]
    return np.sort(order)


def pad_rows(array: np.ndarray, rows: int, fill: float | int) -> np.ndarray:
    """Pads (or requires) the leading axis to exactly `rows`: [N, ...] -> [rows, ...]."""
    n = array.shape[0]
    if n > rows:
        raise ValueError(f"{n} rows do not fit {rows}")
    out = np.full((rows, *array.shape[1:]), fill, dtype=array.dtype)
    out[:n] = array
    return out
