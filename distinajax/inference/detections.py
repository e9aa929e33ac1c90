"""What the evaluator takes per image: the detections and the ground truth, validated."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np


def as_boxes(x: Any) -> np.ndarray:
    """Anything array-like -> [N, 4] float32 ([0, 4] when empty); raises on another shape."""
    arr = np.asarray(x, dtype=np.float32)
    if arr.size == 0:
        return np.zeros((0, 4), np.float32)
    if arr.ndim != 2 or arr.shape[1] != 4:
        raise ValueError(f"boxes must have shape [N, 4], got {arr.shape}")
    return arr


def as_vector(x: Any, n: int, dtype: type, name: str) -> np.ndarray:
    """-> [n] of `dtype`; raises when the length is not the number of boxes."""
    arr = np.asarray(x, dtype=dtype).reshape(-1)
    if arr.shape[0] != n:
        raise ValueError(f"{name} has {arr.shape[0]} entries but there are {n} boxes")
    return arr


@dataclasses.dataclass
class Detections:
    """The detections of one image (after NMS).

    boxes:     [N, 4] float32, x1 y1 x2 y2 in pixels of the original image.
    scores:    [N] float32, confidence.
    labels:    [N] int32, class index.
    distances: [N] float32, predicted distance in metres.
    levels:    [N] int32, FPN level (3..7) the detection came from, -1 when unknown.
               ``None`` means all unknown.
    sigmas:    [N] float32, predicted distance sigma in metres (b for Laplace, s for
               Gaussian; `model.distance_uncertainty`), or ``None`` for a model without.
    """

    boxes: np.ndarray
    scores: np.ndarray
    labels: np.ndarray
    distances: np.ndarray
    levels: np.ndarray | None = None
    sigmas: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.boxes = as_boxes(self.boxes)
        n = self.boxes.shape[0]
        self.scores = as_vector(self.scores, n, np.float32, "scores")
        self.labels = as_vector(self.labels, n, np.int32, "labels")
        self.distances = as_vector(self.distances, n, np.float32, "distances")
        if self.levels is None:
            self.levels = np.full((n,), -1, np.int32)
        self.levels = as_vector(self.levels, n, np.int32, "levels")
        if self.sigmas is not None:
            self.sigmas = as_vector(self.sigmas, n, np.float32, "sigmas")

    def __len__(self) -> int:
        return int(self.boxes.shape[0])


@dataclasses.dataclass
class GroundTruth:
    """The annotated objects of one image.

    boxes:        [M, 4] float32, x1 y1 x2 y2 in pixels of the original image.
    labels:       [M] int32, class index.
    distances:    [M] float32, metres.
    ignore_boxes: [D, 4] float32, DontCare regions (``None``: none).
    truncation:   [M] float64, KITTI's truncation 0..1 (NaN: unknown for that object).
    occlusion:    [M] int32, KITTI's occlusion level 0..3.
                  Either ``None``: unknown for the whole image (a format without them), so
                  KITTI's difficulty levels cannot be evaluated when the image has objects.
    """

    boxes: np.ndarray
    labels: np.ndarray
    distances: np.ndarray
    ignore_boxes: np.ndarray | None = None
    truncation: np.ndarray | None = None
    occlusion: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.boxes = as_boxes(self.boxes)
        m = self.boxes.shape[0]
        self.labels = as_vector(self.labels, m, np.int32, "labels")
        self.distances = as_vector(self.distances, m, np.float32, "distances")
        self.ignore_boxes = as_boxes([] if self.ignore_boxes is None else self.ignore_boxes)
        if self.truncation is not None:
            self.truncation = as_vector(self.truncation, m, np.float64, "truncation")
        if self.occlusion is not None:
            self.occlusion = as_vector(self.occlusion, m, np.int32, "occlusion")

    @classmethod
    def from_annotation(cls, frame: Any) -> GroundTruth:
        """From anything with ``boxes``, ``labels``, ``distances``, ``ignore_boxes`` and
        optionally ``truncation`` / ``occlusion`` (e.g. a
        ``distinajax.data.records.FrameAnnotation``)."""
        return cls(
            frame.boxes,
            frame.labels,
            frame.distances,
            frame.ignore_boxes,
            getattr(frame, "truncation", None),
            getattr(frame, "occlusion", None),
        )

    @property
    def heights(self) -> np.ndarray:
        """[M] float64 box heights y2 - y1, pixels of the original image (KITTI's height)."""
        return self.boxes[:, 3].astype(np.float64) - self.boxes[:, 1].astype(np.float64)

    @property
    def difficulty_known(self) -> bool:
        """Whether truncation and occlusion are given (an image without objects needs none)."""
        return len(self) == 0 or (self.truncation is not None and self.occlusion is not None)

    def __len__(self) -> int:
        return int(self.boxes.shape[0])
