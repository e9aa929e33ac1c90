"""2D draw operations and shading: everything is drawn through these.

Each part becomes draw operations first (convex polygons, circles, rings and lines in
cv2's fixed-point pixel coordinates, colour last), so that one object's operations can be
replayed into the image, into the object-id buffer and into its own silhouette mask.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import cv2
import numpy as np

from distinajax.data.synthetic.camera import (
    CAMERA_CENTRE,
    IMAGE_H,
    IMAGE_W,
    KITTI,
    Z_NEAR,
    Camera,
    _clip_near,
    project,
)
from distinajax.data.synthetic.parts import _FACES
from distinajax.data.synthetic.scene import Color, Scene

_Op = tuple  # ("poly", [N, 2] px, color) | ("circle", (u, v), r, color) | ("line", ...)


_SHIFT = 4
_ONE = 1 << _SHIFT


def _fix(pts: np.ndarray) -> np.ndarray:
    """Float pixel coordinates [N, 2] -> int32 fixed point for cv2's `shift`."""
    return np.rint(np.asarray(pts) * _ONE).astype(np.int32)


# Draw operations hold fixed-point coordinates, so replaying them (image, id buffer, own
# silhouette) costs no conversions: ("poly", [N, 2]), ("circle", [2], r), ("ring", [N, 2],
# thickness), ("line", [2, 2], thickness); the colour is always last.
def _poly(pts: np.ndarray, color: Any) -> _Op:
    return ("poly", _fix(pts), color)


def _circle(centre: np.ndarray, radius: float, color: Any) -> _Op:
    return ("circle", _fix(centre), max(1, round(radius * _ONE)), color)


def _line(ab: np.ndarray, thickness: int, color: Any) -> _Op:
    return ("line", _fix(ab), thickness, color)


def _replay(ops: Sequence[_Op], target: np.ndarray, value: Any = None,
            offset: tuple[int, int] = (0, 0), aa: bool = True) -> None:  # fmt: skip
    """Draws ops into target; value None: each op's colour, else that value (id / mask)."""
    line = cv2.LINE_AA if aa else cv2.LINE_8
    off = np.array(offset, np.int32) * _ONE
    shifted = bool(offset[0] or offset[1])
    for op in ops:
        kind = op[0]
        color = op[-1] if value is None else value
        pts = op[1] - off if shifted else op[1]
        if kind == "poly":
            cv2.fillConvexPoly(target, pts, color, line, _SHIFT)
        elif kind == "circle":
            cv2.circle(target, (int(pts[0]), int(pts[1])), op[2], color, -1, line, _SHIFT)
        elif kind == "ring":
            cv2.polylines(target, [pts], True, color, op[2], line, _SHIFT)
        elif kind == "line":
            a, b = pts.tolist()
            cv2.line(target, a, b, color, op[2], line, _SHIFT)


def _ops_bounds(ops: Sequence[_Op], size: tuple[int, int] = (IMAGE_H, IMAGE_W)
                ) -> tuple[int, int, int, int] | None:  # fmt: skip
    """Pixel bounds (x0, y0, x1, y1), exclusive end, of the ops clipped to a frame of
    `size` (height, width)."""
    lo, hi = [math.inf, math.inf], [-math.inf, -math.inf]
    for op in ops:
        pts = np.asarray(op[1]).reshape(-1, 2)
        if op[0] == "poly":
            pad = _ONE
        elif op[0] == "circle":
            pad = op[2] + _ONE
        else:
            pad = (op[2] + 1) * _ONE
        mn, mx = pts.min(0), pts.max(0)
        lo = [min(lo[0], mn[0] - pad), min(lo[1], mn[1] - pad)]
        hi = [max(hi[0], mx[0] + pad), max(hi[1], mx[1] + pad)]
    if not math.isfinite(lo[0]):
        return None
    x0, y0 = max(0, int(lo[0]) // _ONE), max(0, int(lo[1]) // _ONE)
    x1 = min(size[1], -(-int(hi[0]) // _ONE) + 1)
    y1 = min(size[0], -(-int(hi[1]) // _ONE) + 1)
    if x0 >= x1 or y0 >= y1:
        return None
    return x0, y0, x1, y1


class _Shader:
    """Lambertian shading with sky light and distance haze, colours in BGR 0..255. It also
    carries the camera the frame is rendered with (everything that shades, projects)."""

    def __init__(self, scene: Scene, camera: Camera = KITTI):
        self.camera = camera
        self.sun = tuple(float(v) for v in scene.sun)
        self.ambient, self.diffuse = scene.ambient, scene.diffuse
        self.haze = tuple(float(v) for v in scene.colors["haze"])
        self.sky = tuple(float(v) for v in scene.colors["sky_hor"])
        self.fog = scene.fog

    def light(self, normal: Sequence[float], dist: float) -> tuple[float, float, float]:
        """(diffuse factor, glass factor, haze weight) of a surface; plain floats, as this
        runs thousands of times a frame."""
        nx, ny, nz = (float(v) for v in normal)
        up = -ny if ny < 0 else 0.0
        lam = max(0.0, nx * self.sun[0] + ny * self.sun[1] + nz * self.sun[2])
        k = 255 * (self.ambient + self.diffuse * lam + 0.12 * up)
        return k, 0.12 + 0.3 * up, 1.0 - math.exp(-dist / self.fog)

    def color(self, albedo: Sequence[float], light: tuple[float, float, float],
              glass: bool = False) -> Color:  # fmt: skip
        k, sky, fa = light
        if glass:  # dark, and reflecting the sky more the more it faces up
            kg = 255 * (0.5 + 0.3 * self.diffuse)
            c = [a * kg + s * sky for a, s in zip(albedo, self.sky, strict=True)]
        else:
            c = [a * k for a in albedo]
        return tuple(min(255.0, max(0.0, ci * (1 - fa) + hi * fa))
                     for ci, hi in zip(c, self.haze, strict=True))  # fmt: skip

    def __call__(self, albedo: Sequence[float], normal: Sequence[float], dist: float,
                 glass: bool = False) -> Color:  # fmt: skip
        return self.color(albedo, self.light(normal, dist), glass)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product over the last axis (np.cross is slow for small arrays)."""
    return np.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
                     a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                     a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], -1)  # fmt: skip


def _hexa_ops(corners: np.ndarray, mats: Sequence[str | None], decals: Sequence,
              albedo: dict[str, Color], shade: _Shader, ops: list[_Op],
              to_world: Callable[[np.ndarray], np.ndarray] | None) -> None:  # fmt: skip
    """Appends the visible faces (and their decals) of one convex part, world corners given."""
    centre = corners.mean(0)
    quads = corners[_FACES]  # [6, 4, 3]
    fc = quads.mean(1)
    normals = _cross(quads[:, 1] - quads[:, 0], quads[:, 3] - quads[:, 0])
    norm = np.sqrt(np.einsum("ij,ij->i", normals, normals))
    # Degenerate faces (a limb's zero-length edge) fall back to the diagonals.
    bad = norm < 1e-9
    if bad.any():
        normals[bad] = _cross(quads[bad, 2] - quads[bad, 0], quads[bad, 3] - quads[bad, 1])
        norm = np.sqrt(np.einsum("ij,ij->i", normals, normals))
    normals /= np.maximum(norm, 1e-12)[:, None]
    normals *= np.sign(np.einsum("ij,ij->i", normals, fc - centre) + 1e-12)[:, None]
    visible = (np.einsum("ij,ij->i", normals, fc - CAMERA_CENTRE) < 0).tolist()
    shown = [f for f in range(6) if visible[f] and mats[f] is not None]
    if not shown:
        return
    dist = math.sqrt(float(centre @ centre))
    mine = [(face, local, dmat) for face, local, dmat in decals if visible[face]]
    # All points of the part (corners, then decals) in one transform and one projection.
    sizes = [len(d[1]) for d in mine]
    pts = corners
    if mine and to_world is not None:
        pts = np.concatenate([corners, to_world(np.concatenate([d[1] for d in mine]))])
    else:
        mine = []
    near_ok = bool(pts[:, 2].min() >= Z_NEAR)
    if near_ok:
        fixed = _fix(project(pts, shade.camera))
    starts = np.cumsum([8] + sizes).tolist()
    for f in shown:
        mat = mats[f]
        if near_ok:
            poly = fixed[_FACES[f]]
        else:  # partly behind the camera: clip each polygon
            clipped = _clip_near(quads[f])
            if clipped is None:
                continue
            poly = _fix(project(clipped, shade.camera))
        light = shade.light(normals[f], dist)
        ops.append(("poly", poly, shade.color(albedo[mat], light, mat == "glass")))
        colors: dict[str, Color] = {}
        for k, (face, _, dmat) in enumerate(mine):
            if face != f:
                continue
            if near_ok:
                dpoly = fixed[starts[k] : starts[k + 1]]
            else:
                clipped = _clip_near(pts[starts[k] : starts[k + 1]])
                if clipped is None:
                    continue
                dpoly = _fix(project(clipped, shade.camera))
            if dmat not in colors:
                colors[dmat] = shade.color(albedo[dmat], light, dmat == "glass")
            ops.append(("poly", dpoly, colors[dmat]))
