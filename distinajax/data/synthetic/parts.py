"""The 3D parts each class is built from, in object-local coordinates.

An object is a list of convex parts: `_Hexa` (a hexahedron with a material per face and
decals such as windows, lights and tyres), `_Disc` (wheels), `_Ball` (heads) and `_Rod`
(frames, arms). Local coordinates: x forward along the object's length, y down, z to its
left; the origin is the bottom centre. `_BUILDERS[cls](obj, camera_local)` gives the parts
in drawing order for a camera at `camera_local`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from distinajax.data.synthetic.scene import SceneObject

# Faces of a hexahedron with corners 0-3 bottom (x0z0, x1z0, x1z1, x0z1) and 4-7 top: bottom,
# top, side z0, front x1, side z1, rear x0. Side faces list [A, B, C, D]: A-B bottom, D-C top.
_FACES = np.array([[0, 1, 2, 3], [4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6],
                   [3, 0, 4, 7]])  # fmt: skip
BOTTOM, TOP, SIDE0, FRONT, SIDE1, REAR = range(6)


@dataclasses.dataclass
class _Hexa:
    """A convex part: corners [8, 3] local, a material per face (None: never drawn) and decals
    (face index, [N, 3] local polygon on that face, material) drawn when the face is."""

    corners: np.ndarray
    mats: tuple[str | None, ...]
    decals: list[tuple[int, np.ndarray, str]] = dataclasses.field(default_factory=list)


@dataclasses.dataclass
class _Disc:
    """A two-sided circle in a local vertical plane (wheels): filled, or a ring of `ring` m."""

    centre: np.ndarray
    axis_a: np.ndarray
    axis_b: np.ndarray
    radius: float
    mat: str
    ring: float = 0.0


@dataclasses.dataclass
class _Ball:
    centre: np.ndarray
    radius: float
    mat: str


@dataclasses.dataclass
class _Rod:
    a: np.ndarray
    b: np.ndarray
    radius: float
    mat: str


def _hexa(xb: Sequence[float], zb: Sequence[float], yb: float, xt: Sequence[float],
          zt: Sequence[float], yt: float) -> np.ndarray:  # fmt: skip
    """[8, 3] corners: bottom rectangle xb x zb at height yb, top xt x zt at yt (y down)."""
    return np.array([
        [xb[0], yb, zb[0]], [xb[1], yb, zb[0]], [xb[1], yb, zb[1]], [xb[0], yb, zb[1]],
        [xt[0], yt, zt[0]], [xt[1], yt, zt[0]], [xt[1], yt, zt[1]], [xt[0], yt, zt[1]],
    ])  # fmt: skip


def _box(x0: float, x1: float, z0: float, z1: float, y0: float, y1: float) -> np.ndarray:
    return _hexa((x0, x1), (z0, z1), y0, (x0, x1), (z0, z1), y1)


def _face_quad(corners: np.ndarray, face: int, s0: float, s1: float, t0: float, t1: float,
               rear_to_front: bool = True) -> np.ndarray:  # fmt: skip
    """[4, 3] sub-rectangle of a face in bilinear coordinates s (along) and t (bottom to top).

    On the side faces s runs from the rear (0) to the front (1) when rear_to_front."""
    if face == SIDE1 and rear_to_front:
        s0, s1 = 1 - s1, 1 - s0
    weights = [[(1 - t) * (1 - s), (1 - t) * s, t * s, t * (1 - s)]
               for s, t in ((s0, t0), (s1, t0), (s1, t1), (s0, t1))]  # A B C D of the face
    return np.asarray(weights) @ corners[_FACES[face]]


_UNIT = {n: np.stack([np.cos(t), np.sin(t), np.zeros(n)], 1)
         for n in (8, 12) for t in [np.linspace(0, 2 * math.pi, n, endpoint=False)]}


def _circle_on_side(x: float, y: float, zside: float, r: float, n: int = 12) -> np.ndarray:
    """[n, 3] circle of radius r around (x, y) in the plane z = zside."""
    return _UNIT[n] * r + (x, y, zside)


def _wheels(hexa: _Hexa, xs: Sequence[float], r: float, w: float) -> None:
    """Tyres and hubs painted on both side faces of a vehicle body."""
    for side, zs in ((SIDE0, -w / 2 - 0.005), (SIDE1, w / 2 + 0.005)):
        for x in xs:
            hexa.decals.append((side, _circle_on_side(x, -r, zs, r), "tyre"))
            hexa.decals.append((side, _circle_on_side(x, -r, zs, 0.55 * r, 8), "hub"))


def _lights(hexa: _Hexa, lo: float, hi: float, band: float) -> None:
    """Tail lights, plate and bumper on the rear face, head lights and grille on the front."""
    c = hexa.corners
    for face, lamp in ((REAR, "tail"), (FRONT, "head")):
        hexa.decals.append((face, _face_quad(c, face, 0, 1, 0, band), "trim"))
        hexa.decals.append((face, _face_quad(c, face, 0.03, 0.2, lo, hi), lamp))
        hexa.decals.append((face, _face_quad(c, face, 0.8, 0.97, lo, hi), lamp))
    hexa.decals.append((REAR, _face_quad(c, REAR, 0.38, 0.62, band + 0.08, band + 0.3), "plate"))
    hexa.decals.append((FRONT, _face_quad(c, FRONT, 0.3, 0.7, lo - 0.05, hi), "trim"))


def _car_parts(o: SceneObject, cam: np.ndarray) -> list:
    h, w, l = o.h, o.w, o.l  # noqa: E741
    hb_frac, base, roof = [
        (0.56, (-0.37, 0.20), (-0.27, 0.00)),  # saloon
        (0.55, (-0.46, 0.19), (-0.44, -0.03)),  # hatchback
        (0.59, (-0.47, 0.22), (-0.46, 0.06)),  # estate / SUV
    ][o.variant % 3]
    hb = hb_frac * h
    body = _Hexa(_hexa((-l / 2, l / 2), (-w / 2, w / 2), 0.0, (-0.48 * l, 0.47 * l),
                       (-0.48 * w, 0.48 * w), -hb), (None, "paint", "paint", "paint", "paint",
                                                      "paint"))  # fmt: skip
    for side in (SIDE0, SIDE1):
        body.decals.append((side, _face_quad(body.corners, side, 0, 1, 0, 0.2), "trim"))
    _lights(body, 0.62, 0.85, 0.2)
    _wheels(body, (-0.31 * l, 0.32 * l), min(0.34, 0.22 * h), w)
    cabin = _Hexa(_hexa((base[0] * l, base[1] * l), (-0.45 * w, 0.45 * w), -hb,
                        (roof[0] * l, roof[1] * l), (-0.39 * w, 0.39 * w), -h),
                  (None, "paint", "paint", "paint", "paint", "paint"))  # fmt: skip
    for face in (SIDE0, SIDE1):
        cabin.decals.append((face, _face_quad(cabin.corners, face, 0.07, 0.93, 0.1, 0.88),
                             "glass"))  # fmt: skip
    for face in (FRONT, REAR):
        cabin.decals.append((face, _face_quad(cabin.corners, face, 0.05, 0.95, 0.06, 0.92),
                             "glass"))  # fmt: skip
    return [body, cabin]  # the camera is always above the body: body first


def _van_parts(o: SceneObject, cam: np.ndarray) -> list:
    h, w, l = o.h, o.w, o.l  # noqa: E741
    hb = 0.42 * h
    body = _Hexa(_box(-l / 2, l / 2, -w / 2, w / 2, 0.0, -hb), (None,) + ("paint",) * 5)
    for side in (SIDE0, SIDE1):
        body.decals.append((side, _face_quad(body.corners, side, 0, 1, 0, 0.22), "trim"))
    _lights(body, 0.6, 0.85, 0.22)
    _wheels(body, (-0.33 * l, 0.3 * l), min(0.36, 0.17 * h), w)
    upper = _Hexa(_hexa((-0.5 * l, 0.41 * l), (-0.49 * w, 0.49 * w), -hb,
                        (-0.49 * l, 0.31 * l), (-0.46 * w, 0.46 * w), -h),
                  (None,) + ("paint",) * 5)  # fmt: skip
    s0 = 0.05 if o.variant == 0 else 0.74  # minibus: windows all along; panel van: cab only
    for face in (SIDE0, SIDE1):
        upper.decals.append((face, _face_quad(upper.corners, face, s0, 0.97, 0.3, 0.85), "glass"))
    upper.decals.append((FRONT, _face_quad(upper.corners, FRONT, 0.05, 0.95, 0.08, 0.92),
                         "glass"))  # fmt: skip
    if o.variant == 0:
        upper.decals.append((REAR, _face_quad(upper.corners, REAR, 0.08, 0.92, 0.35, 0.85),
                             "glass"))  # fmt: skip
    return [body, upper]


def _truck_parts(o: SceneObject, cam: np.ndarray) -> list:
    h, w, l = o.h, o.w, o.l  # noqa: E741
    cab_len = min(2.4, 0.3 * l)
    split = l / 2 - cab_len
    cab = _Hexa(_hexa((split, l / 2), (-w / 2, w / 2), 0.0, (split, l / 2 - 0.15),
                      (-0.47 * w, 0.47 * w), -h), (None,) + ("paint",) * 5)  # fmt: skip
    cab.decals.append((FRONT, _face_quad(cab.corners, FRONT, 0.05, 0.95, 0.5, 0.78), "glass"))
    cab.decals.append((FRONT, _face_quad(cab.corners, FRONT, 0, 1, 0, 0.18), "trim"))
    cab.decals.append((FRONT, _face_quad(cab.corners, FRONT, 0.04, 0.18, 0.2, 0.3), "head"))
    cab.decals.append((FRONT, _face_quad(cab.corners, FRONT, 0.82, 0.96, 0.2, 0.3), "head"))
    for face in (SIDE0, SIDE1):
        cab.decals.append((face, _face_quad(cab.corners, face, 0.45, 0.92, 0.5, 0.78), "glass"))
        cab.decals.append((face, _face_quad(cab.corners, face, 0, 1, 0, 0.16), "trim"))
    r = min(0.5, 0.15 * h)
    _wheels(cab, (l / 2 - cab_len / 2,), r, w)
    cargo = _Hexa(_box(-l / 2, split - 0.12, -w / 2, w / 2, 0.0, -h), (None,) + ("cargo",) * 5)
    for face in (SIDE0, SIDE1, REAR):
        cargo.decals.append((face, _face_quad(cargo.corners, face, 0, 1, 0, 0.16), "trim"))
    cargo.decals.append((REAR, _face_quad(cargo.corners, REAR, 0.04, 0.16, 0.17, 0.24), "tail"))
    cargo.decals.append((REAR, _face_quad(cargo.corners, REAR, 0.84, 0.96, 0.17, 0.24), "tail"))
    cargo.decals.append((REAR, _face_quad(cargo.corners, REAR, 0.497, 0.503, 0.16, 0.98), "trim"))
    _wheels(cargo, (-l / 2 + 1.0, -l / 2 + 2.1), r, w)
    # The plane x = split separates the two boxes: the one on the camera's side goes last.
    return [cargo, cab] if cam[0] > split else [cab, cargo]


def _tram_parts(o: SceneObject, cam: np.ndarray) -> list:
    h, w, l = o.h, o.w, o.l  # noqa: E741
    body = _Hexa(_hexa((-l / 2, l / 2), (-w / 2, w / 2), 0.0, (-l / 2 + 0.2, l / 2 - 0.2),
                       (-0.46 * w, 0.46 * w), -h), (None, "trim", "paint", "paint", "paint",
                                                     "paint"))  # fmt: skip
    n_win = max(2, int(l / 2.2))
    for face in (SIDE0, SIDE1):
        body.decals.append((face, _face_quad(body.corners, face, 0, 1, 0, 0.12), "trim"))
        for k in range(n_win):
            s0 = 0.03 + 0.94 * k / n_win
            body.decals.append((face, _face_quad(body.corners, face, s0, s0 + 0.8 * 0.94 / n_win,
                                                 0.42, 0.8), "glass"))  # fmt: skip
    for face in (FRONT, REAR):
        body.decals.append((face, _face_quad(body.corners, face, 0.06, 0.94, 0.42, 0.85), "glass"))
        body.decals.append((face, _face_quad(body.corners, face, 0.08, 0.2, 0.2, 0.28), "head"))
        body.decals.append((face, _face_quad(body.corners, face, 0.8, 0.92, 0.2, 0.28), "head"))
    return [body]


def _misc_parts(o: SceneObject, cam: np.ndarray) -> list:
    h, w, l = o.h, o.w, o.l  # noqa: E741
    body = _Hexa(_box(-l / 2, l / 2, -w / 2, w / 2, 0.0, -h), (None,) + ("paint",) * 5)
    for face in (SIDE0, FRONT, SIDE1, REAR):
        body.decals.append((face, _face_quad(body.corners, face, 0, 1, 0, 0.12), "trim"))
        if o.variant == 1:  # a trailer / container look: a band of second colour
            body.decals.append((face, _face_quad(body.corners, face, 0, 1, 0.45, 0.6), "cloth2"))
    if o.variant == 2 and h > 1.0:
        _wheels(body, (-0.2 * l, 0.2 * l), min(0.35, 0.2 * h), w)
    return [body]


def _by_distance(parts: list, cam: np.ndarray) -> list:
    """Parts sorted far to near from the camera (painter's order for small limbs)."""

    def dist(p: Any) -> float:
        if isinstance(p, _Hexa):
            c = p.corners.mean(0)
        elif isinstance(p, _Rod):
            c = (p.a + p.b) / 2
        else:
            c = p.centre
        return -float(np.sum((c - cam) ** 2))

    return sorted(parts, key=dist)


def _limb(p0: Sequence[float], p1: Sequence[float], r0: float, r1: float, depth: float
          ) -> np.ndarray:  # fmt: skip
    """A slanted box from p0=(x, y, z) (bottom) to p1 (top): widths 2r in z, depth in x."""
    (x0, y0, z0), (x1, y1, z1) = p0, p1
    return _hexa((x0 - depth / 2, x0 + depth / 2), (z0 - r0, z0 + r0), y0,
                 (x1 - depth / 2, x1 + depth / 2), (z1 - r1, z1 + r1), y1)  # fmt: skip


def _pedestrian_parts(o: SceneObject, cam: np.ndarray) -> list:
    h, w, l = o.h, o.w, o.l  # noqa: E741
    stride = (0.25 + 0.75 * o.style[0]) * max(0.02, l / 2 - 0.08)
    hip, shoulder = 0.5 * h, 0.81 * h
    rh = 0.065 * h
    half_w = min(0.2, 0.3 * w)
    legs, cloth = "cloth2", "cloth"
    mats = (None, legs, legs, legs, legs, legs)
    parts: list = [
        _Hexa(_limb((stride, 0, -0.09), (0.03, -hip, -0.08), 0.06, 0.075, 0.14), mats),
        _Hexa(_limb((-stride, 0, 0.09), (-0.03, -hip, 0.08), 0.06, 0.075, 0.14), mats),
        _Hexa(_hexa((-0.1, 0.1), (-half_w + 0.03, half_w - 0.03), -hip + 0.03, (-0.12, 0.12),
                    (-half_w, half_w), -shoulder), (None,) + (cloth,) * 5),  # fmt: skip
    ]
    swing = 0.6 * stride
    for zs, sx in ((-1, -swing), (1, swing)):
        z = zs * (half_w + 0.045)
        parts.append(_Hexa(_limb((sx, -0.47 * h, z), (0.0, -shoulder + 0.02, z), 0.04, 0.045,
                                 0.08), (None,) + (cloth,) * 5))  # fmt: skip
    parts.append(_Ball(np.array([0.0, -(h - rh), 0.0]), rh, "hair" if o.style[1] < 0.5
                       else "skin"))  # fmt: skip
    return _by_distance(parts, cam)


def _sitting_parts(o: SceneObject, cam: np.ndarray) -> list:
    h, w, l = o.h, o.w, o.l  # noqa: E741
    seat = 0.36 * h
    rh = 0.09 * h
    knee = l / 2 - 0.06
    half_w = min(0.2, 0.3 * w)
    mats2 = (None,) + ("cloth2",) * 5
    mats = (None,) + ("cloth",) * 5
    parts: list = [
        _Hexa(_box(-l / 2, -0.05, -half_w, half_w, 0.0, -seat + 0.05), (None,) + ("trim",) * 5),
        _Hexa(_box(-0.05, knee, -half_w + 0.02, half_w - 0.02, -seat + 0.05, -seat - 0.1), mats2),
        _Hexa(_box(knee - 0.12, knee + 0.06, -half_w + 0.02, half_w - 0.02, 0.0, -seat + 0.05),
              mats2),
        _Hexa(_hexa((-0.3, -0.08), (-half_w, half_w), -seat - 0.05, (-0.25, -0.05),
                    (-half_w, half_w), -(h - 2 * rh)), mats),  # fmt: skip
    ]
    parts.append(_Ball(np.array([-0.15, -(h - rh), 0.0]), rh, "hair" if o.style[1] < 0.5
                       else "skin"))  # fmt: skip
    return _by_distance(parts, cam)


def _cyclist_parts(o: SceneObject, cam: np.ndarray) -> list:
    h, w, l = o.h, o.w, o.l  # noqa: E741
    rw = min(0.35, 0.22 * l)
    xr, xf = -l / 2 + rw, l / 2 - rw
    seat = np.array([xr + 0.35 * (xf - xr), -0.5 * h, 0.0])
    crank = np.array([xr + 0.45 * (xf - xr), -rw, 0.0])
    bar = np.array([xf - 0.12, -0.58 * h, 0.0])
    ex, ey = np.array([1.0, 0, 0]), np.array([0, 1.0, 0])
    rh = 0.065 * h
    shoulder = np.array([seat[0] + 0.35, -0.8 * h, 0.0])
    half_w = min(0.18, 0.3 * w)
    cloth = (None,) + ("cloth",) * 5
    legs = (None,) + ("cloth2",) * 5
    parts: list = [
        _Disc(np.array([xr, -rw, 0.0]), ex, ey, rw, "tyre", ring=0.05),
        _Disc(np.array([xf, -rw, 0.0]), ex, ey, rw, "tyre", ring=0.05),
        _Rod(np.array([xr, -rw, 0.0]), seat, 0.02, "frame"),
        _Rod(seat, crank, 0.02, "frame"),
        _Rod(crank, np.array([xr, -rw, 0.0]), 0.02, "frame"),
        _Rod(seat, bar, 0.02, "frame"),
        _Rod(bar, np.array([xf, -rw, 0.0]), 0.02, "frame"),
        _Hexa(_limb((crank[0] + 0.08, -rw + 0.05, -0.1), (seat[0], seat[1], -0.1), 0.05, 0.06,
                    0.12), legs),  # fmt: skip
        _Hexa(_limb((crank[0] - 0.08, -rw - 0.1, 0.1), (seat[0], seat[1], 0.1), 0.05, 0.06, 0.12),
              legs),
        _Hexa(_hexa((seat[0] - 0.12, seat[0] + 0.12), (-half_w + 0.03, half_w - 0.03),
                    seat[1], (shoulder[0] - 0.11, shoulder[0] + 0.11), (-half_w, half_w),
                    shoulder[1]), cloth),  # fmt: skip
        _Rod(shoulder + np.array([0, 0.05, -half_w]), bar + np.array([0, 0, -0.2]), 0.04,
             "cloth"),
        _Rod(shoulder + np.array([0, 0.05, half_w]), bar + np.array([0, 0, 0.2]), 0.04, "cloth"),
        _Ball(np.array([shoulder[0] + 0.05, -(h - rh), 0.0]), rh, "helmet"),
    ]
    return _by_distance(parts, cam)


_BUILDERS: dict[str, Callable[[SceneObject, np.ndarray], list]] = {
    "Car": _car_parts, "Van": _van_parts, "Truck": _truck_parts, "Tram": _tram_parts,
    "Misc": _misc_parts, "Pedestrian": _pedestrian_parts, "Person_sitting": _sitting_parts,
    "Cyclist": _cyclist_parts,
}  # fmt: skip
