"""The in-memory form of one annotated frame, shared by every reader and the pipeline."""

from __future__ import annotations

import dataclasses

import numpy as np

from distinajax.errors import UserError


class DatasetError(UserError, RuntimeError):
    """A dataset root or split that cannot be used; the message says what to change."""


class DataFormatError(UserError, ValueError):
    """Bad input data. Names the file, the 1-based line (0 when not line-bound) and the field."""

    def __init__(self, path: str, line: int, field: str, message: str):
        self.path = str(path)
        self.line = int(line)
        self.field = field
        self.message = message
        where = f"{self.path}:{self.line}" if self.line else self.path
        super().__init__(f"{where}: field {field!r}: {message}")


@dataclasses.dataclass
class FrameAnnotation:
    """One image and its objects.

    boxes:        [M, 4] float32, x1 y1 x2 y2 in pixels of the original image (clipped).
    labels:       [M] int32, index into the configured class list.
    distances:    [M] float32, metres (location z or Euclidean norm, by config).
    ignore_boxes: [D, 4] float32, DontCare regions and classes mapped to "ignore".
    image_size:   (height, width) of the original image, pixels.
    calib_p2:     [3, 4] float64 camera projection matrix, or None.
    truncation:   [M] float64, KITTI's `truncated` (0 = inside the image .. 1 = outside) as
                  written; NaN where the value is not a finite number. None: the format has
                  no truncation (the CSV format), so KITTI's difficulty levels are unknown.
    occlusion:    [M] int32, KITTI's `occluded` (0 fully visible, 1 partly, 2 largely, 3
                  unknown) as written; 3 where the value is not a whole number. None: the
                  format has none. The box height that the levels also need is in `boxes`.
    focal:        focal length in pixels of the original image (the CSV `focal` column),
                  or None: then calib_p2[0, 0] when there is a calib (`data.focal`).
    """

    frame_id: str
    image_path: str
    image_size: tuple[int, int]
    boxes: np.ndarray
    labels: np.ndarray
    distances: np.ndarray
    ignore_boxes: np.ndarray
    calib_p2: np.ndarray | None = None
    truncation: np.ndarray | None = None
    occlusion: np.ndarray | None = None
    focal: float | None = None

    @property
    def num_objects(self) -> int:
        return int(self.boxes.shape[0])
