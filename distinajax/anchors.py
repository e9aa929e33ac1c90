"""Anchor generation (numpy, computed once per canvas), in the PyTorch reference's order."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np


def base_anchors(size: float, ratios: Sequence[float], scales: Sequence[float]) -> np.ndarray:
    """[R*S, 4] anchors centred on 0, x1y1x2y2; ratio-major, scale-minor; ratio = h / w."""
    out = []
    for r in ratios:
        for s in scales:
            area = (size * s) ** 2
            w = math.sqrt(area / r)
            h = w * r
            out.append((-w / 2, -h / 2, w / 2, h / 2))
    return np.asarray(out, np.float32)


def grid_size(canvas: tuple[int, int], level: int) -> tuple[int, int]:
    """The feature map size of a level: ceil(dim / 2^level), as the conv stack produces."""
    stride = 2**level
    return (-(-canvas[0] // stride), -(-canvas[1] // stride))


@dataclasses.dataclass(frozen=True)
class Anchors:
    """boxes [N, 4] float32 x1y1x2y2 canvas pixels; levels [N] int32; one entry per anchor."""

    boxes: np.ndarray
    levels: np.ndarray
    counts: tuple[int, ...]  # anchors per level, in level order

    @property
    def num(self) -> int:
        return int(self.boxes.shape[0])


class AnchorGenerator:
    """Anchors for levels 3..7: stride 2^l, size factor * 2^l, centres (i + 0.5) * stride."""

    def __init__(
        self,
        levels: Sequence[int] = (3, 4, 5, 6, 7),
        ratios: Sequence[float] = (0.5, 1.0, 2.0),
        scales: Sequence[float] = (1.0, 2 ** (1 / 3), 2 ** (2 / 3)),
        size_factor: float = 4.0,
    ):
        self.levels = tuple(levels)
        self.ratios = tuple(ratios)
        self.scales = tuple(scales)
        self.size_factor = size_factor

    @classmethod
    def from_config(cls, anchor_cfg, levels: Sequence[int]) -> AnchorGenerator:
        return cls(levels, anchor_cfg.ratios, anchor_cfg.scales, anchor_cfg.size_factor)

    @property
    def num_per_location(self) -> int:
        return len(self.ratios) * len(self.scales)

    def __call__(self, canvas: tuple[int, int]) -> Anchors:
        boxes, levels, counts = [], [], []
        for lv in self.levels:
            stride = 2**lv
            base = base_anchors(self.size_factor * stride, self.ratios, self.scales)
            gh, gw = grid_size(canvas, lv)
            cy = (np.arange(gh, dtype=np.float32) + 0.5) * stride
            cx = (np.arange(gw, dtype=np.float32) + 0.5) * stride
            cyy, cxx = np.meshgrid(cy, cx, indexing="ij")  # row-major positions
            shifts = np.stack([cxx, cyy, cxx, cyy], axis=-1).reshape(-1, 1, 4)
            level_boxes = (shifts + base[None]).reshape(-1, 4)
            boxes.append(level_boxes)
            levels.append(np.full(level_boxes.shape[0], lv, np.int32))
            counts.append(level_boxes.shape[0])
        return Anchors(
            np.concatenate(boxes).astype(np.float32), np.concatenate(levels), tuple(counts)
        )
