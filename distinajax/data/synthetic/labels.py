"""Labels from the rendering: 2D boxes, truncation, occlusion levels, DontCare, KITTI lines.

An object's 2D box is the extent of its visible pixels in the object-id buffer, `occluded`
comes from the visible share of its own silhouette, `truncated` from the share of its
projected 3D box outside the frame. Objects too small, mostly hidden or beside the camera
become `DontCare` regions.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import cv2
import numpy as np

from distinajax.data.synthetic.camera import KITTI, Camera, _clip_near, project
from distinajax.data.synthetic.draw import _Op, _ops_bounds, _replay
from distinajax.data.synthetic.parts import _FACES
from distinajax.data.synthetic.scene import SceneObject, _round2

MIN_BOX_HEIGHT = 12.0  # px: visible boxes lower than this become DontCare
MIN_VISIBLE = 0.2  # visible share of the silhouette below which an object is DontCare
MIN_DEPTH = 1.0  # m: objects nearer than this (beside the camera) are DontCare
FULLY_VISIBLE = 0.98  # visible share for occluded = 0; >= 0.5 gives 1, below gives 2


@dataclasses.dataclass
class Label:
    """One KITTI label line. DontCare lines keep only type and box."""

    type: str
    truncated: float
    occluded: int
    alpha: float
    box: tuple[float, float, float, float]
    dims: tuple[float, float, float]  # h w l
    loc: tuple[float, float, float]  # x y z (bottom centre, camera coordinates)
    ry: float
    visible: float = 1.0  # visible share of the silhouette (not written)
    index: int = -1  # the object's index in the rendered layout (not written)

    def line(self) -> str:
        x1, y1, x2, y2 = self.box
        if self.type == "DontCare":
            return (f"DontCare -1 -1 -10 {x1:.2f} {y1:.2f} {x2:.2f} {y2:.2f} "
                    "-1 -1 -1 -1000 -1000 -1000 -10")  # fmt: skip
        h, w, l = self.dims  # noqa: E741
        x, y, z = self.loc
        return (f"{self.type} {self.truncated:.2f} {self.occluded:d} {self.alpha:.2f} "
                f"{x1:.2f} {y1:.2f} {x2:.2f} {y2:.2f} {h:.2f} {w:.2f} {l:.2f} "
                f"{x:.2f} {y:.2f} {z:.2f} {self.ry:.2f}")  # fmt: skip


def _label(o: SceneObject, index: int, box: tuple[float, float, float, float], visible: float,
           truncated: float) -> Label:  # fmt: skip
    x1, y1, x2, y2 = box
    small = (y2 - y1) < MIN_BOX_HEIGHT or (x2 - x1) < 2
    dontcare = small or visible < MIN_VISIBLE or o.z < MIN_DEPTH
    occluded = 0 if visible >= FULLY_VISIBLE else (1 if visible >= 0.5 else 2)
    return Label(
        type="DontCare" if dontcare else o.cls, truncated=_round2(truncated), occluded=occluded,
        alpha=_round2(o.alpha), box=box, dims=(o.h, o.w, o.l), loc=(o.x, o.y, o.z), ry=o.ry,
        visible=visible, index=index,
    )  # fmt: skip


def _box_truncation(o: SceneObject, camera: Camera = KITTI) -> float:
    """Share of the projected (near-clipped) 3D box's area that lies outside the frame."""
    corners = o.corners()
    pts = []
    for face in _FACES:
        poly = _clip_near(corners[face])
        if poly is not None:
            pts.append(project(poly, camera))
    if not pts:
        return 1.0
    hull = cv2.convexHull(np.concatenate(pts).astype(np.float32))
    area = cv2.contourArea(hull)
    if area <= 0:
        return 1.0
    w, h = camera.width, camera.height
    frame = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]],
                     np.float32)
    inside, _ = cv2.intersectConvexConvex(hull, frame)
    return float(min(1.0, max(0.0, 1.0 - inside / area)))


def label_objects(objects: Sequence[SceneObject], all_ops: Sequence[Sequence[_Op]],
                  ids: np.ndarray, camera: Camera = KITTI) -> list[Label]:  # fmt: skip
    """Labels of the objects with at least one visible pixel, in the order of `objects`.

    all_ops: each object's draw operations; ids: the object-id buffer [H, W] of `camera`'s
    image ([375, 1242] for KITTI's) after all objects are drawn (0 background, k + 1 object k).
    """
    labels: list[Label] = []
    for k, (o, ops) in enumerate(zip(objects, all_ops, strict=True)):
        bounds = _ops_bounds(ops, ids.shape[:2])
        if bounds is None:
            continue
        x0, y0, x1, y1 = bounds
        own = np.zeros((y1 - y0, x1 - x0), np.uint8)
        _replay(ops, own, value=1, offset=(x0, y0), aa=False)
        n_own = int(own.sum())
        vis = ids[y0:y1, x0:x1] == k + 1
        n_vis = int(vis.sum())
        if n_vis == 0 or n_own == 0:
            continue  # entirely hidden or outside the frame: no label, as in KITTI
        cols = np.flatnonzero(vis.any(0))
        rows = np.flatnonzero(vis.any(1))
        if cols[-1] == cols[0] or rows[-1] == rows[0]:
            continue  # a sliver one pixel wide or high: a box of no area, not labelled
        box = (float(x0 + cols[0]), float(y0 + rows[0]), float(x0 + cols[-1]),
               float(y0 + rows[-1]))  # fmt: skip
        labels.append(_label(o, k, box, min(1.0, n_vis / n_own), _box_truncation(o, camera)))
    return labels
