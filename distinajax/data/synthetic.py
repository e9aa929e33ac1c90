"""Synthetic KITTI-format road scenes: the project's embedded default dataset.

Every frame is a pinhole rendering with KITTI's P2 (1242x375) of a flat-ground world seen
from a camera 1.65 m above the road (KITTI camera coordinates: x right, y down, z forward,
ground at y = +1.65). A frame holds a road with lanes, markings, kerbs and sidewalks, sky,
a distant skyline, buildings or trees beside the road, and about five objects of KITTI's
classes and sizes (cars as body + cabin with wheels, vans, trucks, trams, pedestrians,
cyclists ...), shaded per face, standing on the ground with KITTI-like distances.

Labels follow from the rendering, never the other way round: objects are drawn far to
near into the image and into an object-id buffer; each object's 2D box is the extent of
its visible pixels, `occluded` comes from the visible share of its own silhouette,
`truncated` from the share of its projected 3D box outside the frame. Objects that end up
too small or mostly hidden stay in the image and are written as `DontCare` regions.

Frame i depends only on `np.random.default_rng([seed, i])`, so frames are independent,
parallel and byte-identical on rerun.

    python -m distinajax.data.synthetic --out DIR --frames N --seed 16 [--layouts CSV]

writes DIR/image_2/XXXXXX.png, DIR/label_2/XXXXXX.txt, DIR/calib/XXXXXX.txt,
DIR/{train,val,test}.txt and DIR/synthetic.json, the manifest: written first with
"complete": false, rewritten last as complete (see `is_complete`); it lists every file the
generator wrote. DIR must be new, empty or made by the generator: a folder holding any other
file is refused before anything is written (`check_output_folder`), and only files listed
in the manifest are ever replaced or deleted.

Python API:
    generate(out_dir, frames, seed=16, layouts_csv=None, workers=0) -> stats dict
    is_complete(out_dir, frames, seed=16, layouts_csv=None) -> bool
    check_output_folder(out_dir) -> files it wrote earlier; ForeignFolderError otherwise
    render_frame(seed, index, layout=None) -> (image [375, 1242, 3] BGR, labels, objects)
    sample_layout(seed, index) -> (scene, objects)     # the layout of a frame, no rendering
    load_kitti_layouts(csv_path) -> [(filename, objects)]
    box_corners(h, w, l, x, y, z, ry) / project(points) / observation_angle(ry, x, z)
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from distinajax.data.datasets import DatasetError
from distinajax.data.records import DataFormatError

GENERATOR_VERSION = 1  # bump when the rendering changes: older caches are then regenerated
MANIFEST = "synthetic.json"
GENERATOR = "distinajax.data.synthetic"  # the manifest's mark of who wrote the folder
IMAGE_H, IMAGE_W = 375, 1242
CAMERA_HEIGHT = 1.65  # metres above the ground; the ground plane is y = +1.65
# Huffman-only PNG with the SUB filter: sensor noise defeats LZ matching anyway, and this
# encodes 2-4x faster than the defaults at about KITTI's file size (~650 KB a frame).
PNG_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY,
              cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY, cv2.IMWRITE_PNG_FILTER,
              cv2.IMWRITE_PNG_FILTER_SUB]

# KITTI's rectified calibration of the 2011_09_26 drive (P2 is the left colour camera).
CALIB: dict[str, tuple[float, ...]] = {
    "P0": (721.5377, 0, 609.5593, 0, 0, 721.5377, 172.854, 0, 0, 0, 1, 0),
    "P1": (721.5377, 0, 609.5593, -387.5744, 0, 721.5377, 172.854, 0, 0, 0, 1, 0),
    "P2": (721.5377, 0, 609.5593, 44.85728, 0, 721.5377, 172.854, 0.2163791, 0, 0, 1,
           0.002745884),
    "P3": (721.5377, 0, 609.5593, -339.5242, 0, 721.5377, 172.854, 2.199936, 0, 0, 1,
           0.002729905),
    "R0_rect": (0.9999239, 0.00983776, -0.007445048, -0.009869795, 0.9999421, -0.004278459,
                0.007402527, 0.004351614, 0.9999631),
    "Tr_velo_to_cam": (0.007533745, -0.9999714, -0.000616602, -0.004069766, 0.01480249,
                       0.0007280733, -0.9998902, -0.07631618, 0.9998621, 0.00752379,
                       0.01480755, -0.2717806),
    "Tr_imu_to_velo": (0.9999976, 0.0007553071, -0.002035826, -0.8086759, -0.0007854027,
                       0.9998898, -0.01482298, 0.3195559, 0.002024406, 0.01482454, 0.9998881,
                       -0.7997231),
}  # fmt: skip
P2 = np.asarray(CALIB["P2"], np.float64).reshape(3, 4)
FOCAL = float(P2[0, 0])
# Centre of camera 2 in rectified coordinates: P2 = K [I | -C].
CAMERA_CENTRE = -np.linalg.solve(P2[:, :3], P2[:, 3])
Z_NEAR = 0.3  # polygons are clipped to z >= Z_NEAR before projection

# Class sizes measured on KITTI's 40,570 training objects: (h, w, l) mean, std, min, max.
CLASS_DIMS: dict[str, tuple[tuple[float, float, float], ...]] = {
    "Car": ((1.53, 1.63, 3.88), (0.14, 0.10, 0.43), (1.14, 1.14, 2.19), (2.48, 2.04, 6.67)),
    "Van": ((2.21, 1.90, 5.08), (0.32, 0.17, 0.83), (1.65, 1.52, 3.18), (2.91, 2.52, 6.91)),
    "Truck": ((3.25, 2.59, 10.11), (0.45, 0.22, 2.86), (2.32, 2.06, 5.42), (4.2, 3.01, 16.79)),
    "Pedestrian": ((1.76, 0.66, 0.84), (0.11, 0.14, 0.23), (1.14, 0.30, 0.30), (2.01, 1.2, 1.44)),
    "Person_sitting": ((1.27, 0.59, 0.80), (0.11, 0.08, 0.22), (1.05, 0.48, 0.50),
                       (1.64, 0.78, 1.33)),
    "Cyclist": ((1.74, 0.60, 1.76), (0.09, 0.12, 0.18), (1.41, 0.34, 1.19), (2.09, 0.93, 2.17)),
    "Tram": ((3.53, 2.54, 16.09), (0.18, 0.22, 7.85), (2.99, 2.05, 8.0), (3.84, 2.81, 30.0)),
    "Misc": ((1.91, 1.51, 3.58), (0.81, 0.67, 2.86), (0.76, 0.40, 0.77), (3.91, 2.68, 12.6)),
}  # fmt: skip
# KITTI's object counts per class: the class mix of sampled layouts.
CLASS_COUNTS = {
    "Car": 28742, "Pedestrian": 4487, "Van": 2914, "Cyclist": 1627, "Truck": 1094,
    "Misc": 973, "Tram": 511, "Person_sitting": 222,
}  # fmt: skip
# KITTI's distance (location z) quantiles, (percent, metres); the ends are clamped to 3-85 m.
Z_QUANTILES = (
    (0, 3.0), (2.5, 4.05), (5, 5.86), (10, 8.13), (15, 10.07), (20, 12.14), (25, 14.2),
    (30, 16.26), (35, 18.34), (40, 20.35), (45, 22.48), (50, 24.52), (55, 26.9), (60, 29.4),
    (65, 32.14), (70, 34.95), (75, 38.33), (80, 42.18), (85, 46.92), (90, 52.74), (95, 61.8),
    (97.5, 69.81), (99, 75.91), (100, 85.0),
)  # fmt: skip
# How many frames of KITTI hold 0, 1, ..., 22 objects (DontCare not counted).
COUNT_HIST = (0, 988, 940, 857, 831, 792, 659, 544, 411, 379, 271, 218, 152, 126, 118, 86, 50,
              25, 13, 10, 7, 3, 1)  # fmt: skip

MIN_BOX_HEIGHT = 12.0  # px: visible boxes lower than this become DontCare
MIN_VISIBLE = 0.2  # visible share of the silhouette below which an object is DontCare
MIN_DEPTH = 1.0  # m: objects nearer than this (beside the camera) are DontCare
FULLY_VISIBLE = 0.98  # visible share for occluded = 0; >= 0.5 gives 1, below gives 2
EGO_BOX = (-1.1, 1.1, -5.0, 2.0)  # x0 x1 z0 z1 of the camera car; objects keep out of it

Color = tuple[float, float, float]


# ---------------------------------------------------------------------------------------------
# Geometry


def rotation_y(ry: float) -> np.ndarray:
    """[3, 3] rotation about the camera y axis (KITTI convention: heading (cos ry, 0, -sin ry))."""
    c, s = math.cos(ry), math.sin(ry)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def box_corners(h: float, w: float, l: float, x: float, y: float, z: float,  # noqa: E741
                ry: float) -> np.ndarray:  # fmt: skip
    """[8, 3] corners of a KITTI 3D box; (x, y, z) is its bottom centre, 4 bottom then 4 top."""
    xs = np.array([1, 1, -1, -1, 1, 1, -1, -1]) * (l / 2)
    ys = np.array([0, 0, 0, 0, -1, -1, -1, -1]) * h
    zs = np.array([1, -1, -1, 1, 1, -1, -1, 1]) * (w / 2)
    return np.stack([xs, ys, zs], 1) @ rotation_y(ry).T + np.array([x, y, z])


def project(points: np.ndarray, p2: np.ndarray = P2) -> np.ndarray:
    """[N, 3] camera points -> [N, 2] pixel coordinates (pixel centres at integers)."""
    uvw = points @ p2[:, :3].T + p2[:, 3]
    return uvw[:, :2] / uvw[:, 2:3]


def wrap_angle(a: float) -> float:
    """a wrapped to [-pi, pi)."""
    return (a + math.pi) % (2 * math.pi) - math.pi


def observation_angle(ry: float, x: float, z: float) -> float:
    """KITTI's alpha = rotation_y - arctan2(x, z), wrapped to [-pi, pi)."""
    return wrap_angle(ry - math.atan2(x, z))


def _clip_near(poly: np.ndarray) -> np.ndarray | None:
    """Sutherland-Hodgman clip of a [N, 3] convex polygon to z >= Z_NEAR; None if nothing left."""
    inside = poly[:, 2] >= Z_NEAR
    if inside.all():
        return poly
    if not inside.any():
        return None
    out = []
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        if inside[i]:
            out.append(a)
        if inside[i] != inside[(i + 1) % n]:
            t = (Z_NEAR - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.asarray(out) if len(out) >= 3 else None


def _footprint(x: float, z: float, l: float, w: float, ry: float,  # noqa: E741
               margin: float = 0.0) -> np.ndarray:  # fmt: skip
    """[4, 2] (x, z) corners of a ground footprint."""
    c, s = math.cos(ry), math.sin(ry)
    hl, hw = l / 2 + margin, w / 2 + margin
    local = np.array([[hl, hw], [hl, -hw], [-hl, -hw], [-hl, hw]])
    return np.stack([c * local[:, 0] + s * local[:, 1] + x,
                     -s * local[:, 0] + c * local[:, 1] + z], 1)  # fmt: skip


def _separating_axis(a: np.ndarray, b: np.ndarray) -> tuple[float, float] | None:
    """An axis that separates two convex [N, 2] polygons, or None when they overlap."""
    pa, pb = a.tolist(), b.tolist()  # plain floats: this runs thousands of times a frame
    for poly in (pa, pb):
        n = len(poly)
        for i in range(n):
            (x0, y0), (x1, y1) = poly[i], poly[(i + 1) % n]
            nx, ny = y0 - y1, x1 - x0
            da = [nx * x + ny * y for x, y in pa]
            db = [nx * x + ny * y for x, y in pb]
            if max(da) < min(db) or max(db) < min(da):
                return nx, ny
    return None


def _in_front(a: np.ndarray, b: np.ndarray, cam: np.ndarray) -> int:
    """+1 if footprint a can occlude b from cam (a nearer), -1 if b can occlude a, 0 unknown."""
    n = _separating_axis(a, b)
    if n is None:
        return 0
    axis = np.asarray(n)
    pa, pb, pc = a @ axis, b @ axis, float(cam @ axis)
    a_low = pa.max() < pb.min()
    if a_low:
        return 1 if pc < pa.max() else (-1 if pc > pb.min() else 0)
    return 1 if pc > pa.min() else (-1 if pc < pb.max() else 0)


# ---------------------------------------------------------------------------------------------
# Scene and objects


@dataclasses.dataclass
class SceneObject:
    """One object: KITTI 3D box (bottom centre x y z, dims h w l, yaw ry) plus its looks.

    color / color2: BGR albedo in 0..1 (body or jacket / cargo, trousers or bike);
    variant: shape variant; style: [4] uniforms for pose details (stride, lean ...).
    """

    cls: str
    h: float
    w: float
    l: float  # noqa: E741 - KITTI's name
    x: float
    y: float
    z: float
    ry: float
    color: Color = (0.5, 0.5, 0.5)
    color2: Color = (0.3, 0.3, 0.3)
    variant: int = 0
    style: tuple[float, ...] = (0.5, 0.5, 0.5, 0.5)

    def corners(self) -> np.ndarray:
        return box_corners(self.h, self.w, self.l, self.x, self.y, self.z, self.ry)

    @property
    def alpha(self) -> float:
        return observation_angle(self.ry, self.x, self.z)

    def footprint(self, margin: float = 0.0) -> np.ndarray:
        return _footprint(self.x, self.z, self.l, self.w, self.ry, margin)


@dataclasses.dataclass
class Scene:
    """Road layout and look of one frame. Lateral positions d are relative to the road's
    centre line (between the two directions), positive to the right."""

    kind: str  # urban | suburban | rural
    lane_w: float
    n_same: int  # lanes in the camera's direction (right of the centre line)
    n_onc: int  # oncoming lanes (left)
    park_r: float  # parking lane widths, 0 when absent
    park_l: float
    walk_r: float  # sidewalk widths, 0 when absent
    walk_l: float
    x0: float  # x of the centre line at z = 0
    curv: float  # 1/m; centre line x(z) = x0 + curv z^2 / 2
    side_r: str  # buildings | trees | open
    side_l: str
    sun: np.ndarray  # [3] unit vector towards the sun
    ambient: float
    diffuse: float
    shadow: float  # darkening of object shadows, 0..1
    colors: dict[str, np.ndarray]  # BGR 0..255
    fog: float  # m, distance of e^-1 haze
    dash: tuple[float, float]  # lane dash length, period (m)
    edge_lines: bool
    centre_solid: bool

    @property
    def road_r(self) -> float:
        return self.n_same * self.lane_w + self.park_r

    @property
    def road_l(self) -> float:
        return -(self.n_onc * self.lane_w + self.park_l)

    def centre_x(self, z: np.ndarray | float) -> np.ndarray | float:
        return self.x0 + 0.5 * self.curv * np.square(z)

    def heading(self, z: float) -> float:
        """Angle of the road tangent from the z axis towards +x at depth z."""
        return math.atan(self.curv * z)


def _jitter(rng: np.random.Generator, base: Sequence[float], amount: float) -> np.ndarray:
    return np.clip(np.asarray(base, np.float64) + rng.uniform(-amount, amount, 3), 0, 255)


def sample_scene(rng: np.random.Generator, straight: bool = False) -> Scene:
    """Road layout, lighting and colours of one frame."""
    kind = str(rng.choice(["urban", "suburban", "rural"], p=[0.5, 0.3, 0.2]))
    lane_w = rng.uniform(2.9, 3.7)
    if kind == "rural":
        n_same, n_onc = int(rng.choice([1, 2], p=[0.6, 0.4])), int(rng.choice([1, 2]))
        park_r = park_l = 0.0
        walk_r = walk_l = 0.0
    else:
        n_same = int(rng.choice([1, 2], p=[0.7, 0.3]))
        n_onc = int(rng.choice([0, 1, 2], p=[0.15, 0.65, 0.2]))
        park_r = rng.uniform(2.0, 2.6) if rng.random() < 0.55 else 0.0
        park_l = rng.uniform(2.0, 2.6) if rng.random() < 0.45 else 0.0
        walk_r, walk_l = rng.uniform(1.8, 4.5), rng.uniform(1.8, 4.5)
    ego = int(rng.integers(n_same))
    x0 = -(lane_w * (ego + 0.5) + rng.uniform(-0.3, 0.3))
    curv = 0.0 if straight or rng.random() < 0.5 else rng.uniform(-1, 1) / 600.0
    if kind == "urban":
        side_r, side_l = "buildings", str(rng.choice(["buildings", "trees"], p=[0.8, 0.2]))
    elif kind == "suburban":
        side_r, side_l = (str(s) for s in rng.choice(["buildings", "trees"], 2))
    else:
        side_r, side_l = (str(s) for s in rng.choice(["trees", "open"], 2, p=[0.6, 0.4]))
    overcast = rng.random() < 0.35
    elev = math.radians(rng.uniform(25, 65))
    azim = rng.uniform(-math.pi, math.pi)
    sun = np.array([math.cos(elev) * math.sin(azim), -math.sin(elev),
                    math.cos(elev) * math.cos(azim)])  # fmt: skip
    if overcast:
        ambient, diffuse, shadow = rng.uniform(0.6, 0.75), rng.uniform(0.15, 0.3), 0.25
        sky_top = _jitter(rng, (200, 195, 190), 15)
        sky_hor = _jitter(rng, (225, 222, 220), 10)
    else:
        ambient, diffuse, shadow = rng.uniform(0.4, 0.55), rng.uniform(0.45, 0.65), 0.5
        sky_top = _jitter(rng, (215, 150, 90), 25)
        sky_hor = _jitter(rng, (245, 225, 205), 12)
    grey = rng.uniform(75, 120)
    colors = {
        "sky_top": sky_top,
        "sky_hor": sky_hor,
        "haze": 0.5 * sky_hor + 0.5 * np.array([200.0, 200, 200]),
        "asphalt": _jitter(rng, (grey + 4, grey, grey - 2), 6),
        "marking": _jitter(rng, (225, 228, 230), 15),
        "curb": _jitter(rng, (170, 172, 175), 20),
        "walk": (_jitter(rng, (150, 155, 160), 25) if rng.random() < 0.7
                 else _jitter(rng, (110, 120, 160), 20)),
        "verge": (_jitter(rng, (60, 125, 95), 20) if rng.random() < 0.7
                  else _jitter(rng, (90, 120, 140), 20)),
        "band": (_jitter(rng, (70, 105, 85), 20) if rng.random() < 0.6
                 else _jitter(rng, (150, 150, 155), 25)),
    }  # fmt: skip
    return Scene(
        kind=kind, lane_w=lane_w, n_same=n_same, n_onc=n_onc, park_r=park_r, park_l=park_l,
        walk_r=walk_r, walk_l=walk_l, x0=x0, curv=curv, side_r=side_r, side_l=side_l,
        sun=sun, ambient=ambient, diffuse=diffuse, shadow=shadow, colors=colors,
        fog=rng.uniform(150, 400), dash=(rng.uniform(2.5, 4.0), rng.uniform(8.0, 12.0)),
        edge_lines=bool(rng.random() < 0.5), centre_solid=bool(rng.random() < 0.3),
    )  # fmt: skip


_CAR_PAINTS = (  # BGR albedo, weight: KITTI's streets are mostly white, silver, grey, black
    ((0.90, 0.90, 0.90), 0.22), ((0.70, 0.70, 0.70), 0.18), ((0.42, 0.42, 0.44), 0.15),
    ((0.09, 0.09, 0.10), 0.15), ((0.45, 0.22, 0.10), 0.08), ((0.12, 0.12, 0.62), 0.07),
    ((0.10, 0.08, 0.35), 0.04), ((0.22, 0.35, 0.20), 0.03), ((0.45, 0.68, 0.80), 0.04),
    ((0.75, 0.55, 0.35), 0.04),
)  # fmt: skip
_CLOTHES = (
    (0.12, 0.12, 0.12), (0.25, 0.22, 0.20), (0.45, 0.30, 0.15), (0.15, 0.15, 0.55),
    (0.70, 0.70, 0.70), (0.30, 0.45, 0.35), (0.55, 0.35, 0.25), (0.20, 0.40, 0.65),
    (0.85, 0.85, 0.85), (0.35, 0.25, 0.45),
)  # fmt: skip


def _paint(rng: np.random.Generator) -> Color:
    colors, weights = zip(*_CAR_PAINTS, strict=True)
    base = np.asarray(colors[rng.choice(len(colors), p=np.asarray(weights) / sum(weights))])
    return tuple(np.clip(base + rng.uniform(-0.04, 0.04, 3), 0.02, 0.98).tolist())


def _cloth(rng: np.random.Generator) -> Color:
    base = np.asarray(_CLOTHES[rng.integers(len(_CLOTHES))])
    return tuple(np.clip(base + rng.uniform(-0.05, 0.05, 3), 0.02, 0.95).tolist())


def dress(rng: np.random.Generator, obj: SceneObject) -> SceneObject:
    """Fills in colours, variant and pose style of an object (its geometry stays)."""
    cls = obj.cls
    if cls in ("Car", "Van"):
        color, color2 = _paint(rng), (0.1, 0.1, 0.1)
    elif cls == "Truck":
        color = _paint(rng)
        color2 = _paint(rng) if rng.random() < 0.5 else (0.85, 0.85, 0.85)
    elif cls == "Tram":
        color = tuple(_jitter(rng, [(40, 40, 200), (230, 230, 230), (40, 180, 230)][
            int(rng.integers(3))], 15) / 255.0)  # fmt: skip
        color2 = (0.2, 0.2, 0.2)
    elif cls == "Misc":
        color, color2 = _paint(rng), _cloth(rng)
    else:
        color, color2 = _cloth(rng), _cloth(rng)
    variant = int(rng.integers(3))
    style = tuple(rng.random(4).tolist())
    return dataclasses.replace(obj, color=color, color2=color2, variant=variant, style=style)


def _sample_dims(rng: np.random.Generator, cls: str) -> np.ndarray:
    mean, std, lo, hi = (np.asarray(v) for v in CLASS_DIMS[cls])
    return np.clip(mean + std * np.clip(rng.standard_normal(3), -2.0, 2.0), lo, hi)


def _sample_z(rng: np.random.Generator) -> float:
    q, z = np.asarray(Z_QUANTILES).T
    return float(np.interp(rng.uniform(0, 100), q, z))


# Where each class goes: (slot, weight). Slots are resolved against the scene in _slot().
_CLASS_SLOTS: dict[str, tuple[tuple[str, float], ...]] = {
    "Car": (("same", 3.0), ("onc", 2.5), ("park", 3.0), ("cross", 0.4)),
    "Van": (("same", 3.0), ("onc", 2.0), ("park", 2.0)),
    "Truck": (("same", 3.0), ("onc", 2.0), ("park", 0.6)),
    "Tram": (("same", 1.0), ("onc", 1.0)),
    "Misc": (("park", 1.0), ("walk", 1.0), ("verge", 1.0)),
    "Pedestrian": (("walk", 6.0), ("verge", 1.0), ("cross", 0.8)),
    "Person_sitting": (("walk", 1.0), ("verge", 0.3)),
    "Cyclist": (("bike", 4.0), ("walk", 1.0), ("onc_bike", 1.0)),
}  # fmt: skip


def _slot(rng: np.random.Generator, scene: Scene, slot: str, cls: str, z: float
          ) -> tuple[float, float] | None:  # fmt: skip
    """(lateral d, yaw relative to the road direction) for a slot, None if the scene lacks it."""
    along, onc = -math.pi / 2, math.pi / 2  # ry of heading forward / towards the camera
    if slot == "same":
        lane = int(rng.integers(scene.n_same))
        return scene.lane_w * (lane + 0.5) + rng.normal(0, 0.25), along + rng.normal(0, 0.04)
    if slot == "onc":
        if not scene.n_onc:
            return None
        lane = int(rng.integers(scene.n_onc))
        return -scene.lane_w * (lane + 0.5) + rng.normal(0, 0.25), onc + rng.normal(0, 0.04)
    if slot == "park":
        sides = [s for s, wd in ((1, scene.park_r), (-1, scene.park_l)) if wd > 0]
        if not sides:
            return None
        side = sides[int(rng.integers(len(sides)))]
        d = scene.road_r - scene.park_r / 2 if side > 0 else scene.road_l + scene.park_l / 2
        yaw = along if rng.random() < 0.75 else onc
        return d + rng.normal(0, 0.12), yaw + rng.normal(0, 0.08)
    if slot == "cross":
        if cls != "Pedestrian" and z < 12:
            return None
        d = rng.uniform(scene.road_l + 0.5, scene.road_r - 0.5)
        return d, (0.0 if rng.random() < 0.5 else math.pi) + rng.normal(0, 0.15)
    if slot == "walk":
        sides = [s for s, wd in ((1, scene.walk_r), (-1, scene.walk_l)) if wd > 0]
        if not sides:
            return _slot(rng, scene, "verge", cls, z)
        side = sides[int(rng.integers(len(sides)))]
        width = scene.walk_r if side > 0 else scene.walk_l
        edge = scene.road_r if side > 0 else -scene.road_l
        d = side * (edge + 0.2 + rng.uniform(0.4, max(0.5, width - 0.4)))
        yaw = (along if rng.random() < 0.5 else onc) if rng.random() < 0.6 else rng.uniform(
            -math.pi, math.pi)  # fmt: skip
        return d, yaw + rng.normal(0, 0.15)
    if slot == "verge":
        side = 1 if rng.random() < 0.5 else -1
        edge = (scene.road_r + scene.walk_r) if side > 0 else (-scene.road_l + scene.walk_l)
        d = side * (edge + 0.2 + rng.uniform(0.5, 2.5))
        return d, rng.uniform(-math.pi, math.pi)
    if slot == "bike":
        d = scene.n_same * scene.lane_w - rng.uniform(0.5, 0.9)
        return d, along + rng.normal(0, 0.05)
    if slot == "onc_bike":
        if not scene.n_onc:
            return None
        return -scene.n_onc * scene.lane_w + rng.uniform(0.5, 0.9), onc + rng.normal(0, 0.05)
    raise ValueError(slot)


def _round2(v: float) -> float:
    return round(float(v), 2) + 0.0  # + 0.0 turns -0.0 into 0.0


def sample_objects(rng: np.random.Generator, scene: Scene) -> list[SceneObject]:
    """A KITTI-like layout: count, classes, sizes and distances drawn from KITTI's statistics,
    positions in lanes, parking lanes and sidewalks, no two footprints overlapping.

    Values are rounded to the label precision (0.01) before rendering, so the labels describe
    the rendered geometry exactly.
    """
    counts = np.asarray(COUNT_HIST, np.float64)
    n = int(rng.choice(len(counts), p=counts / counts.sum()))
    names = list(CLASS_COUNTS)
    class_p = np.asarray([CLASS_COUNTS[c] for c in names], np.float64)
    class_p /= class_p.sum()
    ego = np.array([[EGO_BOX[0], EGO_BOX[2]], [EGO_BOX[1], EGO_BOX[2]],
                    [EGO_BOX[1], EGO_BOX[3]], [EGO_BOX[0], EGO_BOX[3]]])  # fmt: skip
    placed: list[SceneObject] = []
    prints: list[np.ndarray] = []
    screens: list[tuple[np.ndarray, float]] = []
    for _ in range(n):
        cls = names[int(rng.choice(len(names), p=class_p))]
        h, w, l = _sample_dims(rng, cls)  # noqa: E741
        slots, weights = zip(*_CLASS_SLOTS[cls], strict=True)
        wp = np.asarray(weights) / sum(weights)
        z = _sample_z(rng)
        for attempt in range(24):
            if attempt and attempt % 6 == 0:
                z = _sample_z(rng)  # this depth has no free slot: try another one
            pos = _slot(rng, scene, slots[int(rng.choice(len(slots), p=wp))], cls, z)
            if pos is None:
                continue
            d, yaw = pos
            x = float(scene.centre_x(z)) + d
            ry = wrap_angle(yaw + scene.heading(z))
            obj = SceneObject(cls, *(_round2(v) for v in (h, w, l, x, CAMERA_HEIGHT, z)),
                              ry=_round2(ry))  # fmt: skip
            u = project(np.array([[obj.x, obj.y - obj.h / 2, obj.z]]))[0, 0]
            if not -0.06 * IMAGE_W < u < 1.06 * IMAGE_W:
                continue  # keep objects in (or just at the edge of) the field of view
            margin = 0.25 if cls in ("Pedestrian", "Cyclist", "Person_sitting") else 0.4
            fp = obj.footprint(margin)
            if _separating_axis(fp, ego) is None:
                continue
            if any(_separating_axis(fp, other) is None for other in prints):
                continue
            sbox = _screen_box(obj)
            if _hidden(sbox, obj.z, screens):
                continue
            placed.append(dress(rng, obj))
            prints.append(fp)
            screens.append((sbox, obj.z))
            break
    return placed


def _screen_box(o: SceneObject) -> np.ndarray:
    """[4] frame-clipped image extent of an object's 3D box (depths clamped at 0.5 m)."""
    c = o.corners()
    c[:, 2] = np.maximum(c[:, 2], 0.5)
    uv = project(c)
    lo = np.maximum(uv.min(0), 0.0)
    hi = np.minimum(uv.max(0), (IMAGE_W - 1.0, IMAGE_H - 1.0))
    return np.concatenate([lo, hi])


def _covered(a: np.ndarray, b: np.ndarray) -> float:
    """Share of box a covered by box b."""
    iw = min(a[2], b[2]) - max(a[0], b[0])
    ih = min(a[3], b[3]) - max(a[1], b[1])
    area = (a[2] - a[0]) * (a[3] - a[1])
    return 0.0 if iw <= 0 or ih <= 0 or area <= 0 else iw * ih / area


def _hidden(box: np.ndarray, z: float, others: Sequence[tuple[np.ndarray, float]],
            limit: float = 0.85) -> bool:  # fmt: skip
    """Would a new object (or one already placed) be almost entirely behind another one?

    KITTI labels what can be seen; a layout of objects that hide each other completely would
    give fewer labels and a nearer distance mix than KITTI's."""
    for other, oz in others:
        if oz < z and _covered(box, other) > limit:
            return True
        if z < oz and _covered(other, box) > limit:
            return True
    return False


def sample_layout(seed: int, index: int) -> tuple[Scene, list[SceneObject]]:
    """The scene and objects of frame `index` of a generated set, without rendering.

    Draws from the same generator, in the same order, as `render_frame(seed, index)`.
    """
    rng = np.random.default_rng([seed, index])
    scene = sample_scene(rng)
    return scene, sample_objects(rng, scene)


def load_kitti_layouts(csv_path: str | Path) -> list[tuple[str, list[SceneObject]]]:
    """Layouts from a KITTI label CSV (filename, label, ..., dim_*, loc_*, rotation_y).

    Returns [(source filename, objects)] sorted by filename; DontCare rows are skipped.
    Objects get neutral looks; `render_frame` dresses them from the frame's generator.
    """
    groups: dict[str, list[SceneObject]] = {}
    columns = ("filename", "label", "dim_height", "dim_width", "dim_length", "loc_x", "loc_y",
               "loc_z", "rotation_y")  # fmt: skip
    name = str(csv_path)
    try:
        f = open(csv_path, newline="", encoding="utf-8")  # noqa: SIM115 - closed below
    except OSError as e:
        raise DataFormatError(name, 0, "file", f"cannot read layouts CSV: {e}") from e
    with f:
        reader = csv.DictReader(f)
        try:
            missing = [c for c in columns if c not in (reader.fieldnames or ())]
            if missing:
                raise DataFormatError(name, 1, missing[0], f"layouts CSV lacks the columns "
                                      f"{missing}; expected KITTI's label CSV header")  # fmt: skip
            for row in reader:
                cls = row["label"]
                if cls not in CLASS_DIMS:
                    continue
                vals = []
                for k in columns[2:]:
                    try:
                        vals.append(float(row[k]))
                    except (TypeError, ValueError):
                        raise DataFormatError(name, reader.line_num, k,
                                              f"{row[k]!r} is not a number") from None
                if min(vals[:3]) <= 0:
                    continue
                frame = str(row["filename"]).strip()
                frame = frame.zfill(6) if frame.isdigit() else frame
                groups.setdefault(frame, []).append(
                    SceneObject(cls, *(_round2(v) for v in vals[:6]), ry=_round2(vals[6]))
                )
        except (UnicodeDecodeError, csv.Error) as e:
            raise DataFormatError(name, reader.line_num, "row", f"unreadable CSV: {e}") from e
    return sorted(groups.items())


# ---------------------------------------------------------------------------------------------
# Drawing: everything becomes 2D draw operations first, so an object can be replayed into its
# own silhouette mask.

# Faces of a hexahedron with corners 0-3 bottom (x0z0, x1z0, x1z1, x0z1) and 4-7 top: bottom,
# top, side z0, front x1, side z1, rear x0. Side faces list [A, B, C, D]: A-B bottom, D-C top.
_FACES = np.array([[0, 1, 2, 3], [4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6],
                   [3, 0, 4, 7]])  # fmt: skip
BOTTOM, TOP, SIDE0, FRONT, SIDE1, REAR = range(6)

_Op = tuple  # ("poly", [N, 2] px, color) | ("circle", (u, v), r, color) | ("line", ...)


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


class _Shader:
    """Lambertian shading with sky light and distance haze, colours in BGR 0..255."""

    def __init__(self, scene: Scene):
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


_FIXED_MATERIALS: dict[str, Color] = {
    "trim": (0.08, 0.08, 0.09), "tyre": (0.05, 0.05, 0.05), "hub": (0.45, 0.45, 0.47),
    "glass": (0.16, 0.14, 0.13), "tail": (0.10, 0.10, 0.75), "head": (0.80, 0.88, 0.92),
    "plate": (0.85, 0.88, 0.90), "skin": (0.45, 0.55, 0.72), "hair": (0.08, 0.1, 0.14),
    "frame": (0.15, 0.15, 0.2),
}  # fmt: skip


def _materials(o: SceneObject) -> dict[str, Color]:
    return {"paint": o.color, "cargo": o.color2, "cloth": o.color, "cloth2": o.color2,
            "helmet": o.color2, **_FIXED_MATERIALS}  # fmt: skip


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
        fixed = _fix(project(pts))
    starts = np.cumsum([8] + sizes).tolist()
    for f in shown:
        mat = mats[f]
        if near_ok:
            poly = fixed[_FACES[f]]
        else:  # partly behind the camera: clip each polygon
            clipped = _clip_near(quads[f])
            if clipped is None:
                continue
            poly = _fix(project(clipped))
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
                dpoly = _fix(project(clipped))
            if dmat not in colors:
                colors[dmat] = shade.color(albedo[dmat], light, dmat == "glass")
            ops.append(("poly", dpoly, colors[dmat]))


def _object_ops(o: SceneObject, shade: _Shader) -> list[_Op]:
    """2D draw operations of one object in painter's order (within the object)."""
    rot = rotation_y(o.ry)
    loc = np.array([o.x, o.y, o.z])

    def to_world(p: np.ndarray) -> np.ndarray:
        return p @ rot.T + loc

    cam_local = (CAMERA_CENTRE - loc) @ rot  # R^T (cam - loc)
    albedo = _materials(o)
    ops: list[_Op] = []
    dist = float(np.linalg.norm(loc))
    facing = (-(loc - CAMERA_CENTRE) / max(dist, 1e-6)).tolist()
    for part in _BUILDERS[o.cls](o, cam_local):
        if isinstance(part, _Hexa):
            _hexa_ops(to_world(part.corners), part.mats, part.decals, albedo, shade, ops, to_world)
        elif isinstance(part, _Disc):
            t = np.linspace(0, 2 * math.pi, 18, endpoint=False)[:, None]
            pts = to_world(part.centre + part.radius * (np.cos(t) * part.axis_a
                                                        + np.sin(t) * part.axis_b))  # fmt: skip
            if pts[:, 2].min() < Z_NEAR:
                continue
            px = FOCAL * part.ring / float(pts[:, 2].mean())
            ops.append(("ring", _fix(project(pts)), max(1, round(px)),
                        shade(albedo[part.mat], facing, dist)))  # fmt: skip
        elif isinstance(part, _Ball):
            c = to_world(part.centre[None])
            if c[0, 2] < Z_NEAR + part.radius:
                continue
            ops.append(_circle(project(c)[0], FOCAL * part.radius / float(c[0, 2]),
                               shade(albedo[part.mat], facing, dist)))  # fmt: skip
        elif isinstance(part, _Rod):
            ab = to_world(np.stack([part.a, part.b]))
            if ab[:, 2].min() < Z_NEAR:
                continue
            px = FOCAL * 2 * part.radius / float(ab[:, 2].mean())
            ops.append(_line(project(ab), max(1, round(px)), shade(albedo[part.mat], facing,
                                                                    dist)))  # fmt: skip
    return ops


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


def _ops_bounds(ops: Sequence[_Op]) -> tuple[int, int, int, int] | None:
    """Pixel bounds (x0, y0, x1, y1), exclusive end, of the ops clipped to the frame."""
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
    x1 = min(IMAGE_W, -(-int(hi[0]) // _ONE) + 1)
    y1 = min(IMAGE_H, -(-int(hi[1]) // _ONE) + 1)
    if x0 >= x1 or y0 >= y1:
        return None
    return x0, y0, x1, y1


def _box_truncation(o: SceneObject) -> float:
    """Share of the projected (near-clipped) 3D box's area that lies outside the frame."""
    corners = o.corners()
    pts = []
    for face in _FACES:
        poly = _clip_near(corners[face])
        if poly is not None:
            pts.append(project(poly))
    if not pts:
        return 1.0
    hull = cv2.convexHull(np.concatenate(pts).astype(np.float32))
    area = cv2.contourArea(hull)
    if area <= 0:
        return 1.0
    frame = np.array([[-0.5, -0.5], [IMAGE_W - 0.5, -0.5], [IMAGE_W - 0.5, IMAGE_H - 0.5],
                      [-0.5, IMAGE_H - 0.5]], np.float32)  # fmt: skip
    inside, _ = cv2.intersectConvexConvex(hull, frame)
    return float(min(1.0, max(0.0, 1.0 - inside / area)))


def _draw_order(objects: Sequence[SceneObject]) -> list[int]:
    """Painter's order, far to near: a topological sort of 'can occlude' relations between
    footprints (separating planes), ties and cycles broken by distance."""
    n = len(objects)
    cam = CAMERA_CENTRE[[0, 2]]
    prints = [o.footprint() for o in objects]
    dist = [math.hypot(o.x, o.z) for o in objects]
    before: list[set[int]] = [set() for _ in range(n)]  # before[j]: must be drawn before j
    for i in range(n):
        for j in range(i + 1, n):
            rel = _in_front(prints[i], prints[j], cam)
            if rel > 0:
                before[i].add(j)
            elif rel < 0:
                before[j].add(i)
    order: list[int] = []
    left = set(range(n))
    while left:
        ready = [i for i in left if not (before[i] & left)]
        pick = max(ready or left, key=lambda i: (dist[i], -i))
        order.append(pick)
        left.remove(pick)
    return order


# ---------------------------------------------------------------------------------------------
# Background


_CACHE: dict[str, Any] = {}


def _camera_maps() -> tuple[np.ndarray, np.ndarray]:
    """Per-process constants [H, W + 256, 3] uint8 from a fixed seed: sensor noise split in
    a part to add and a part to subtract; the subtracted part also darkens the corners
    (vignetting), which saves a per-pixel multiplication."""
    if "noise" not in _CACHE:
        g = np.random.default_rng(12345)
        n = np.round(g.normal(0, 1.8, (IMAGE_H, IMAGE_W + 256, 3))).astype(np.int16)
        yy, xx = np.mgrid[0:IMAGE_H, 0:IMAGE_W + 256].astype(np.float32)
        cx = (IMAGE_W + 256) / 2
        r2 = ((xx - cx) / (IMAGE_W / 2)) ** 2 + ((yy - IMAGE_H / 2) / IMAGE_W) ** 2
        vig = np.round(14.0 * r2).astype(np.int16)[..., None]
        _CACHE["noise"] = (np.maximum(n, 0).astype(np.uint8),
                           np.clip(np.maximum(-n, 0) + vig, 0, 255).astype(np.uint8))  # fmt: skip
    return _CACHE["noise"]


_JOINT = (np.arange(256) % 5) == 0  # paving joints every 0.5 m (texture cells are 0.1 m)


def _ground_texture() -> np.ndarray:
    """[256 * 256] float32 ground texture (smooth blotches plus grain), one per process."""
    if "ground" not in _CACHE:
        g = np.random.default_rng(54321)
        tex = _smooth_noise(g, (256, 256), 2.0) + 0.5 * g.standard_normal((256, 256))
        _CACHE["ground"] = tex.astype(np.float32).ravel()
    return _CACHE["ground"]


def _smooth_noise(rng: np.random.Generator, shape: tuple[int, int], sigma: float) -> np.ndarray:
    """Gaussian-blurred white noise, unit std, float32 [shape]."""
    n = rng.standard_normal(shape).astype(np.float32)
    n = cv2.GaussianBlur(n, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)
    return n / max(float(n.std()), 1e-6)


def _draw_sky(img: np.ndarray, scene: Scene, rng: np.random.Generator) -> int:
    """Sky gradient with soft clouds and a distant skyline band; returns the horizon row."""
    horizon = int(math.floor(P2[1, 2]))
    rows = horizon + 1
    # The sky is smooth: shade it at 1/8 resolution and upscale.
    sh, sw = rows // 8 + 1, IMAGE_W // 8
    t = (np.arange(sh, dtype=np.float32) / (sh - 1))[:, None, None] ** 0.7
    sky = scene.colors["sky_top"] * (1 - t) + scene.colors["sky_hor"] * t  # [sh, 1, 3]
    clouds = cv2.resize(_smooth_noise(rng, (6, 20), 1.0), (sw, sh))
    cover = rng.uniform(0.0, 0.8)
    k = np.clip(clouds - (1.2 - cover), 0, 1)[..., None] * 0.8
    sky = sky * (1 - k) + np.array([245.0, 245, 245]) * k
    sky = cv2.resize(np.clip(sky, 0, 255).astype(np.uint8), (IMAGE_W, rows))
    # Skyline: trees / far buildings as a noisy band just above the horizon.
    prof = cv2.resize(_smooth_noise(rng, (1, 60), 1.5), (IMAGE_W, 1))[0]
    fine = cv2.resize(_smooth_noise(rng, (1, 400), 1.0), (IMAGE_W, 1))[0]
    height = np.clip(rng.uniform(4, 22) + 9 * prof + 3 * fine, 1, 60)
    band = np.arange(rows, dtype=np.float32)[:, None] >= (P2[1, 2] - height)[None, :]
    shade = 0.85 + 0.15 * _smooth_noise(rng, (rows // 2, IMAGE_W // 6), 0.8)
    col = scene.colors["band"] * 0.6 + scene.colors["haze"] * 0.4
    band_img = cv2.resize(np.clip(col * shade[..., None], 0, 255).astype(np.uint8),
                          (IMAGE_W, rows), interpolation=cv2.INTER_NEAREST)  # fmt: skip
    img[:rows] = cv2.copyTo(band_img, band.view(np.uint8), sky)
    return horizon


def _draw_ground(img: np.ndarray, scene: Scene, rng: np.random.Generator, horizon: int) -> None:
    """Per-pixel ray cast onto the ground plane y = 1.65: road, markings, kerbs, sidewalks."""
    f, cx, cy = FOCAL, P2[0, 2], P2[1, 2]
    t0, t1, t2 = P2[:, 3]
    v = np.arange(horizon + 1, IMAGE_H, dtype=np.float64)
    zz = np.minimum((f * CAMERA_HEIGHT + t1 - v * t2) / np.maximum(v - cy, 1e-3), 2000.0)
    # x = (u (z + t2) - cx z - t0) / f, and d = x - centre(z): d = u a - b per row.
    a = ((zz + t2) / f).astype(np.float32)[:, None]
    b = ((cx * zz + t0) / f + scene.centre_x(zz)).astype(np.float32)[:, None]
    # Half horizontal resolution (columns at u = 2k + 0.5), upscaled at the end: the final
    # blur hides it and it halves the cost.
    u = np.arange(IMAGE_W // 2, dtype=np.float32) * 2 + 0.5
    d = u[None, :] * a - b  # [R, W/2] lateral offset, m
    rl, rr = scene.road_l, scene.road_r
    kerb = 0.2
    edges = (rl - kerb - scene.walk_l, rl - kerb, rl, rr, rr + kerb, rr + kerb + scene.walk_r)
    region = np.zeros(d.shape, np.uint8)  # 0 verge, 1 walk, 2 kerb, 3 road, 4 kerb, 5 walk,
    for e in edges:  # 6 verge, 7 marking
        region += d > e
    # Lane markings (0.14 m wide): dashed between lanes, solid at the edges.
    dash_len, period = scene.dash
    dash = ((zz + rng.uniform(0, period)) % period < dash_len)[:, None]
    lines: list[tuple[float, bool]] = []
    if scene.n_onc:
        lines.append((0.0, scene.centre_solid))
    lines += [(k * scene.lane_w, False) for k in range(1, scene.n_same)]
    lines += [(-k * scene.lane_w, False) for k in range(1, scene.n_onc)]
    if scene.edge_lines:
        lines += [(scene.n_same * scene.lane_w - 0.25 * (not scene.park_r), True)]
        if scene.n_onc:
            lines += [(-scene.n_onc * scene.lane_w + 0.25 * (not scene.park_l), True)]
    for pos, solid in lines:
        on = np.abs(d - pos) < 0.07
        region[(on if solid else on & dash)] = 7
    c = scene.colors
    # Texture in ground coordinates (10 cells a metre), so it shrinks with distance; a
    # per-process tile, shifted per frame.
    tex = _ground_texture()
    oz, ox = (int(v) for v in rng.integers(256, size=2))
    iz = ((zz * 10).astype(np.int32) + oz) & 255
    ix = ((d * 10).astype(np.int32) + ox) & 255
    tval = np.take(tex, (iz * 256)[:, None] + ix)
    fade = np.clip(30.0 / zz, 0.15, 1.0).astype(np.float32)[:, None]  # far texture aliases
    strength = np.array([0.22, 0.08, 0.05, 0.07, 0.05, 0.08, 0.22, 0.08], np.float32)
    mult = np.take(strength, region)
    mult *= tval
    mult *= fade
    mult += 1.0
    if scene.walk_r or scene.walk_l:  # paving joints every 0.5 m
        walk = (region == 1) | (region == 5)
        joints = walk & (np.take(_JOINT, ix) | np.take(_JOINT, iz)[:, None])
        mult -= 0.12 * joints * fade
    fog = (1.0 - np.exp(-zz / scene.fog)).astype(np.float32)[:, None]
    palette = np.stack([c["verge"], c["walk"], c["curb"], c["asphalt"], c["curb"], c["walk"],
                        c["verge"], c["marking"]]).astype(np.float32)  # fmt: skip
    mult *= 1 - fog
    col = np.take(palette, region, axis=0)  # [R, W, 3]; np.take is much faster than indexing
    # cv2 does the per-pixel arithmetic several times faster than numpy broadcasting.
    col = cv2.multiply(col, cv2.merge([mult, mult, mult]))
    haze = fog * c["haze"].astype(np.float32)[None, :]  # [R, 3]
    col = cv2.add(col, np.ascontiguousarray(np.broadcast_to(haze[:, None, :], col.shape)))
    col = cv2.convertScaleAbs(col)  # values are >= 0: a saturating cast
    img[horizon + 1 :] = cv2.resize(col, (IMAGE_W, col.shape[0]), interpolation=cv2.INTER_LINEAR)


def _side_geometry(scene: Scene, objects: Sequence[SceneObject]) -> tuple[float, float]:
    """Lateral offsets (|d|) beyond which scenery may stand on the right and left side.

    Scenery is drawn before the objects, so it must stay laterally outside all of them."""
    right = scene.road_r + 0.2 + scene.walk_r
    left = -scene.road_l + 0.2 + scene.walk_l
    for o in objects:
        d = o.x - float(scene.centre_x(o.z))
        reach = abs(d) + 0.5 * math.hypot(o.l, o.w) + 0.5
        if d >= 0:
            right = max(right, reach)
        else:
            left = max(left, reach)
    return right, left


_WALLS = ((0.80, 0.85, 0.88), (0.62, 0.72, 0.80), (0.88, 0.88, 0.86), (0.55, 0.58, 0.60),
          (0.35, 0.42, 0.62), (0.60, 0.70, 0.75), (0.45, 0.55, 0.70), (0.72, 0.78, 0.74))


def _building_ops(scene: Scene, rng: np.random.Generator, side: int, start: float,
                  shade: _Shader) -> list[tuple[float, list[_Op]]]:  # fmt: skip
    """Rows of box buildings with window grids along one side: [(distance, ops)]."""
    out = []
    z = rng.uniform(-15, 0)
    facade = SIDE1 if side > 0 else SIDE0  # a building's local +z points left of the road
    win = (0.20, 0.18, 0.16)
    while z < 170:
        length = rng.uniform(8, 26)
        if rng.random() < 0.3:
            z += rng.uniform(2, 10)  # a gap between buildings
        zm = z + length / 2
        z += length
        setback = rng.uniform(0.0, 2.5) if scene.kind == "urban" else rng.uniform(1.0, 8.0)
        depth = 12.0
        height = rng.uniform(6, 20) if scene.kind == "urban" else rng.uniform(5, 10)
        col = np.asarray(_WALLS[int(rng.integers(len(_WALLS)))]) + rng.uniform(-0.05, 0.05, 3)
        spacing, ww = rng.uniform(2.4, 3.6), rng.uniform(0.35, 0.6)
        shop = rng.random() < 0.7
        loc = np.array([float(scene.centre_x(zm)) + side * (start + setback + depth / 2),
                        CAMERA_HEIGHT, zm])  # fmt: skip
        rot = rotation_y(scene.heading(zm) - math.pi / 2)
        corners = _box(-length / 2, length / 2, -depth / 2, depth / 2, 0.0, -height)
        world = corners @ rot.T + loc
        if world[:, 2].max() < Z_NEAR:
            continue
        uz = np.maximum(world[:, 2], Z_NEAR)
        u = (FOCAL * world[:, 0] + P2[0, 2] * uz + P2[0, 3]) / (uz + P2[2, 3])
        if u.min() > IMAGE_W or u.max() < 0:
            continue  # outside the field of view
        ops: list[_Op] = []
        _hexa_ops(world, (None, "wall", "wall", "wall", "wall", "wall"), (),
                  {"wall": tuple(np.clip(col, 0, 1).tolist())}, shade, ops, None)  # fmt: skip
        dist = float(np.hypot(loc[0], zm))
        quad = world[_FACES[facade]]
        normal = _cross(quad[1] - quad[0], quad[3] - quad[0])
        if np.dot(normal, quad.mean(0) - CAMERA_CENTRE) > 0:
            normal = -normal
        if np.dot(normal, quad.mean(0) - CAMERA_CENTRE) < 0:  # facade visible: windows
            n_floor, n_col = int(height // 3.0), max(1, int(length // spacing))
            fl, k = np.meshgrid(np.arange(1, n_floor), np.arange(n_col), indexing="ij")
            s0 = ((k + 0.5 - ww / 2) / n_col).ravel()
            s1 = s0 + ww / n_col
            t0 = ((fl * 3.0 + 0.9) / height).ravel()
            t1 = np.minimum(0.97, t0 + 1.4 / height)
            if shop:
                s0, s1 = np.append(s0, 0.1), np.append(s1, 0.9)
                t0, t1 = np.append(t0, 0.02), np.append(t1, min(0.5, 2.4 / height))
            a_, b_, c_, d_ = quad
            s = np.stack([s0, s1, s1, s0], 1)[..., None]  # [K, 4, 1]
            t = np.stack([t0, t0, t1, t1], 1)[..., None]
            pts = (1 - t) * ((1 - s) * a_ + s * b_) + t * ((1 - s) * d_ + s * c_)  # [K, 4, 3]
            ok = pts[..., 2].min(1) >= Z_NEAR
            if ok.any():
                uv = project(pts[ok].reshape(-1, 3)).reshape(-1, 4, 2)
                big = (uv[..., 1].max(1) - uv[..., 1].min(1)) > 1.0  # skip sub-pixel windows
                color = shade(win, (normal / np.linalg.norm(normal)).tolist(), dist, True)
                ops += [("poly", q, color) for q in _fix(uv[big])]
        out.append((dist, ops))
    return out


_GREENS = ((0.15, 0.35, 0.22), (0.12, 0.30, 0.25), (0.18, 0.40, 0.30), (0.10, 0.25, 0.18))


def _tree_ops(scene: Scene, rng: np.random.Generator, side: int, start: float, shade: _Shader,
              spacing: tuple[float, float]) -> list[tuple[float, list[_Op]]]:  # fmt: skip
    """Trees (trunk + a cluster of crown discs) along one side: [(distance, ops)]."""
    out = []
    n = int(170 / spacing[0]) + 2
    # All random numbers of the row at once: fewer generator calls.
    steps = rng.uniform(*spacing, n)
    radius = rng.uniform(1.5, 3.5, n)
    inset = rng.uniform(0.3, 2.5, n)
    trunk = rng.uniform(1.5, 3.5, n)
    kind = rng.integers(len(_GREENS), size=n)
    offsets = rng.normal(0, 1, (n, 6, 3)) * np.array([0.45, 0.27, 0.14])
    sizes = rng.uniform(0.55, 0.85, (n, 6))
    tint = rng.uniform(0.8, 1.25, (n, 6))
    zs = rng.uniform(-5, 8) + np.cumsum(steps)
    haze = np.asarray(shade.haze)
    # Lower crown discs face the camera, upper ones the sky.
    k_front, _, _ = shade.light((0.0, 0.29, -0.96), 0.0)
    k_top, _, _ = shade.light((0.0, -1.0, 0.0), 0.0)
    k_disc = np.array([k_front] * 3 + [k_top] * 3)[:, None]
    greens = np.asarray(_GREENS)
    for i in np.flatnonzero((zs < 160) & (zs > Z_NEAR + radius + 0.5)).tolist():
        z, r = float(zs[i]), float(radius[i])
        x = float(scene.centre_x(z)) + side * (start + r * 0.7 + inset[i])
        u = (FOCAL * x + P2[0, 2] * z + P2[0, 3]) / (z + P2[2, 3])
        if not -FOCAL * 2 * r / z < u < IMAGE_W + FOCAL * 2 * r / z:
            continue  # outside the field of view
        dist = math.hypot(x, z)
        ybot, ytop = CAMERA_HEIGHT, CAMERA_HEIGHT - trunk[i] - r * 0.5
        base = np.array([[x - 0.15, ybot, z], [x + 0.15, ybot, z], [x + 0.12, ytop, z],
                         [x - 0.12, ytop, z]])  # fmt: skip
        ops: list[_Op] = [_poly(project(base), shade((0.12, 0.18, 0.25), (0, 0, -1.0), dist))]
        centres = np.array([x, CAMERA_HEIGHT - trunk[i] - r, z]) + offsets[i] * r
        keep = centres[:, 2] > Z_NEAR + r
        fixed = _fix(project(centres)).tolist()
        radii = np.maximum(1, np.rint(FOCAL * r * sizes[i] / centres[:, 2] * _ONE)).astype(int)
        fa = 1.0 - math.exp(-dist / shade.fog)
        cols = np.clip(greens[kind[i]] * tint[i][:, None] * k_disc * (1 - fa) + haze * fa, 0, 255)
        for k, col in enumerate(cols.tolist()):
            if keep[k]:
                ops.append(("circle", fixed[k], int(radii[k]), tuple(col)))
        out.append((dist, ops))
    return out


def _pole_ops(scene: Scene, rng: np.random.Generator, side: int, start: float, shade: _Shader
              ) -> list[tuple[float, list[_Op]]]:  # fmt: skip
    """Street lamps: a pole and an arm over the road, every 20-40 m."""
    out = []
    z = rng.uniform(3, 20)
    spacing = rng.uniform(20, 40)
    height = rng.uniform(6, 9)
    while z < 150:
        x = float(scene.centre_x(z)) + side * (start + 0.3)
        pts = np.array([[x, CAMERA_HEIGHT, z], [x, CAMERA_HEIGHT - height, z],
                        [x - side * 1.2, CAMERA_HEIGHT - height + 0.2, z]])  # fmt: skip
        uv = project(pts)
        dist = math.hypot(x, z)
        col = shade((0.35, 0.36, 0.38), (0, 0, -1.0), dist)
        th = max(1, round(FOCAL * 0.14 / z))
        out.append((dist, [_line(uv[:2], th, col), _line(uv[1:], th, col)]))
        z += spacing
    return out


def _wall_ops(scene: Scene, side: int, start: float, shade: _Shader, height: float,
              color: Color) -> list[tuple[float, list[_Op]]]:  # fmt: skip
    """A low wall / guard rail along one side, in straight 10 m pieces."""
    out = []
    for z0 in np.arange(-10.0, 160.0, 10.0):
        zm = z0 + 5
        loc = np.array([float(scene.centre_x(zm)) + side * (start + 0.1), CAMERA_HEIGHT, zm])
        rot = rotation_y(scene.heading(zm) - math.pi / 2)
        corners = _box(-5.02, 5.02, -0.1, 0.1, -0.25 * (height < 1), -height)
        ops: list[_Op] = []
        _hexa_ops(corners @ rot.T + loc, (None, "wall", "wall", "wall", "wall", "wall"), (),
                  {"wall": color}, shade, ops, None)  # fmt: skip
        out.append((float(np.hypot(loc[0], zm)), ops))
    return out


def _draw_scenery(img: np.ndarray, scene: Scene, objects: Sequence[SceneObject],
                  rng: np.random.Generator, shade: _Shader) -> None:  # fmt: skip
    right, left = _side_geometry(scene, objects)
    buildings: list[tuple[float, list[_Op]]] = []
    others: list[tuple[float, list[_Op]]] = []
    for side, kind, start in ((1, scene.side_r, right), (-1, scene.side_l, left)):
        if kind == "buildings":
            gap = 0.0 if scene.kind == "urban" else rng.uniform(3, 6)
            buildings += _building_ops(scene, rng, side, start + gap, shade)
            if gap:
                others += _tree_ops(scene, rng, side, start, shade, (8, 20))
        elif kind == "trees":
            others += _tree_ops(scene, rng, side, start, shade, (4, 12))
            if rng.random() < 0.4:
                buildings += _building_ops(scene, rng, side, start + rng.uniform(8, 15), shade)
        elif rng.random() < 0.6:
            others += _wall_ops(scene, side, start, shade, rng.uniform(0.6, 0.8),
                                (0.70, 0.72, 0.74))  # fmt: skip
        if scene.kind != "rural" and rng.random() < 0.6:
            others += _pole_ops(scene, rng, side, start, shade)
    # Buildings stand behind trees and poles of the same side: draw them first, far to near.
    for group in (buildings, others):
        for _, ops in sorted(group, key=lambda t: -t[0]):
            _replay(ops, img)


def _draw_shadows(img: np.ndarray, scene: Scene, objects: Sequence[SceneObject]) -> None:
    """Soft ground shadows: each footprint swept along the sun direction, darkened."""
    mask = np.zeros(img.shape[:2], np.uint8)
    sun = scene.sun
    reach = -sun[[0, 2]] / max(1e-3, -sun[1])  # ground offset per metre of height
    ground = np.full((8, 1), CAMERA_HEIGHT)
    for o in objects:
        fp = o.footprint(0.05)
        top = fp + reach * o.h * 0.9
        hull = cv2.convexHull(np.concatenate([fp, top]).astype(np.float32))[:, 0].astype(float)
        for poly in (hull, fp):  # the swept shadow, and darker right under the object
            p3 = _clip_near(np.concatenate([poly[:, :1], ground[: len(poly)], poly[:, 1:]], 1))
            if p3 is not None:
                _replay([_poly(project(p3), 255)], mask)
    x, y, w, h = cv2.boundingRect(mask)
    if not w or not h:
        return
    x0, y0, x1, y1 = max(0, x - 3), max(0, y - 3), min(IMAGE_W, x + w + 3), min(IMAGE_H, y + h + 3)
    roi = cv2.GaussianBlur(mask[y0:y1, x0:x1], (5, 5), 0)
    keep = cv2.merge([255 - cv2.multiply(roi, scene.shadow)] * 3)
    img[y0:y1, x0:x1] = cv2.multiply(img[y0:y1, x0:x1], keep, scale=1 / 255)


# ---------------------------------------------------------------------------------------------
# Labels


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


# ---------------------------------------------------------------------------------------------
# Frames


def render_scene(scene: Scene, objects: Sequence[SceneObject], rng: np.random.Generator,
                 ids_out: list[np.ndarray] | None = None) -> tuple[np.ndarray, list[Label]]:
    """Renders one frame. Returns the BGR image [375, 1242, 3] uint8 and its labels, one per
    object with at least one visible pixel, in the order of `objects` (Label.index).

    ids_out: when given, the object-id buffer [375, 1242] (0 background, k + 1 object k) is
    appended to it."""
    img = np.empty((IMAGE_H, IMAGE_W, 3), np.uint8)
    shade = _Shader(scene)
    horizon = _draw_sky(img, scene, rng)
    _draw_ground(img, scene, rng, horizon)
    _draw_shadows(img, scene, objects)
    _draw_scenery(img, scene, objects, rng, shade)
    ids = np.zeros((IMAGE_H, IMAGE_W), np.uint8 if len(objects) < 255 else np.uint16)
    all_ops = [_object_ops(o, shade) for o in objects]
    for k in _draw_order(objects):
        _replay(all_ops[k], img)
        _replay(all_ops[k], ids, value=k + 1, aa=False)
    labels: list[Label] = []
    for k, (o, ops) in enumerate(zip(objects, all_ops, strict=True)):
        bounds = _ops_bounds(ops)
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
        box = (float(x0 + cols[0]), float(y0 + rows[0]), float(x0 + cols[-1]),
               float(y0 + rows[-1]))  # fmt: skip
        labels.append(_label(o, k, box, min(1.0, n_vis / n_own), _box_truncation(o)))
    _finish(img, rng)
    if ids_out is not None:
        ids_out.append(ids)
    return img, labels


def _finish(img: np.ndarray, rng: np.random.Generator) -> None:
    """Camera look: slight blur, white balance and exposure, vignetting, sensor noise."""
    pos, neg = _camera_maps()
    cv2.GaussianBlur(img, (3, 3), rng.uniform(0.5, 0.9), dst=img)
    gain = rng.uniform(0.9, 1.1) * (1 + rng.uniform(-0.04, 0.04, 3))
    lut = np.clip(np.arange(256)[:, None] * gain[None, :], 0, 255).astype(np.uint8)
    cv2.LUT(img, lut[:, None, :], dst=img)
    off = int(rng.integers(256))  # the noise maps are wider than the frame: a random window
    cv2.add(img, pos[:, off : off + IMAGE_W], img)  # saturating uint8 arithmetic
    cv2.subtract(img, neg[:, off : off + IMAGE_W], img)


def fit_road(scene: Scene, objects: Sequence[SceneObject], limit: float = 20.0) -> Scene:
    """Widens a straight road's parking lanes so that given vehicles (KITTI layouts) stand on
    asphalt rather than on the verge; vehicles beyond `limit` m to a side stay off-road."""
    right, left = scene.road_r, -scene.road_l
    for o in objects:
        if o.cls in ("Pedestrian", "Cyclist", "Person_sitting", "Misc"):
            continue
        d = o.x - scene.x0
        reach = abs(d) + 0.5 * max(o.w, o.l * abs(math.cos(o.ry))) + 0.3
        if reach > limit:
            continue
        if d >= 0:
            right = max(right, reach)
        else:
            left = max(left, reach)
    return dataclasses.replace(scene, park_r=scene.park_r + right - scene.road_r,
                               park_l=scene.park_l + left + scene.road_l)  # fmt: skip


def render_frame(seed: int, index: int, layout: Sequence[SceneObject] | None = None
                 ) -> tuple[np.ndarray, list[Label], list[SceneObject]]:  # fmt: skip
    """Frame `index` of the set made with `seed`: (image, labels, objects).

    layout: objects (e.g. from `load_kitti_layouts`) to render instead of sampled ones; they
    are dressed with colours from the frame's generator, on a straight road.
    """
    rng = np.random.default_rng([seed, index])
    if layout is None:
        scene = sample_scene(rng)
        objects = sample_objects(rng, scene)
    else:
        scene = fit_road(sample_scene(rng, straight=True), layout)
        objects = [dress(rng, o) for o in layout]
    image, labels = render_scene(scene, objects, rng)
    return image, labels, objects


def calib_text() -> str:
    """The calib file of every frame, in KITTI's format."""
    lines = [f"{k}: " + " ".join(f"{float(v):.12e}" for v in vals) for k, vals in CALIB.items()]
    return "\n".join(lines) + "\n\n"


def frame_id(index: int) -> str:
    return f"{index:06d}"


def _write_frame(out: Path, seed: int, index: int, layout: Sequence[SceneObject] | None
                 ) -> dict[str, Any]:  # fmt: skip
    image, labels, _ = render_frame(seed, index, layout)
    fid = frame_id(index)
    ok, png = cv2.imencode(".png", image, PNG_PARAMS)
    if not ok:
        raise RuntimeError(f"PNG encoding failed for frame {fid}")
    (out / "image_2" / f"{fid}.png").write_bytes(png.tobytes())
    text = "".join(lab.line() + "\n" for lab in labels)
    (out / "label_2" / f"{fid}.txt").write_text(text, encoding="utf-8")
    (out / "calib" / f"{fid}.txt").write_text(calib_text(), encoding="utf-8")
    return {
        "classes": [lab.type for lab in labels],
        "z": [lab.loc[2] for lab in labels if lab.type != "DontCare"],
    }


def _write_chunk(args: tuple[str, int, list[int], list | None]) -> list[dict[str, Any]]:
    out, seed, indices, layouts = args
    cv2.setNumThreads(1)
    return [_write_frame(Path(out), seed, i, None if layouts is None else layouts[j])
            for j, i in enumerate(indices)]  # fmt: skip


def _manifest_key(frames: int, seed: int, layouts_csv: str | Path | None) -> dict[str, Any]:
    key: dict[str, Any] = {"generator_version": GENERATOR_VERSION, "frames": int(frames),
                           "seed": int(seed), "layouts_csv": None}  # fmt: skip
    if layouts_csv is not None:
        p = Path(layouts_csv)
        key["layouts_csv"] = {"name": p.name, "bytes": p.stat().st_size}
    return key


def read_manifest(out_dir: str | Path) -> dict[str, Any] | None:
    """The manifest of a generated set, or None when absent, unreadable or not ours."""
    try:
        manifest = json.loads((Path(out_dir) / MANIFEST).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    key = manifest.get("key") if isinstance(manifest, dict) else None
    if not isinstance(key, dict) or "generator_version" not in key:
        return None  # a file of that name that this generator did not write
    return manifest


def is_complete(out_dir: str | Path, frames: int, seed: int = 16,
                layouts_csv: str | Path | None = None) -> bool:  # fmt: skip
    """True when out_dir holds a finished set made with these settings (a generation in
    progress, or one interrupted, has a manifest with "complete": false)."""
    manifest = read_manifest(out_dir)
    if manifest is None or manifest.get("key") != _manifest_key(frames, seed, layouts_csv):
        return False
    if manifest.get("complete", True) is not True:  # manifests before v2 were written last
        return False
    out = Path(out_dir)
    last = frame_id(frames - 1) if frames else None
    return last is None or all(
        (out / sub / f"{last}{ext}").is_file()
        for sub, ext in (("image_2", ".png"), ("label_2", ".txt"), ("calib", ".txt"))
    )


_FRAME_DIRS = (("image_2", ".png"), ("label_2", ".txt"), ("calib", ".txt"))
_SPLIT_FILES = ("train.txt", "val.txt", "test.txt")
_MANIFEST_TMP = MANIFEST + ".tmp"


class ForeignFolderError(DatasetError):
    """The output folder holds something the generator did not write: nothing is written.

    folder: the folder; first: the first foreign entry (relative path, "" for the folder).
    """

    def __init__(self, folder: Path, first: str, message: str):
        self.folder = folder
        self.first = first
        super().__init__(message)


def frame_files(frames: int) -> list[str]:
    """Relative paths (posix) of every file a set of `frames` frames consists of, except the
    manifest: image_2/XXXXXX.png, label_2/XXXXXX.txt, calib/XXXXXX.txt and the split files."""
    files = [f"{sub}/{frame_id(i)}{ext}" for sub, ext in _FRAME_DIRS for i in range(frames)]
    return files + list(_SPLIT_FILES)


def owned_files(manifest: dict[str, Any] | None) -> set[str]:
    """The files a manifest says this generator wrote (relative posix paths)."""
    if manifest is None:
        return set()
    files = manifest.get("files")
    if isinstance(files, list) and all(isinstance(f, str) for f in files):
        return set(files)
    frames = manifest["key"].get("frames")  # manifests before the file list: derive it
    return set(frame_files(frames)) if isinstance(frames, int) and frames > 0 else set()


def check_output_folder(out_dir: str | Path) -> set[str]:
    """The files of out_dir that the generator wrote earlier (and may replace or delete).

    Accepts a missing folder, an empty one (empty subfolders are fine) and one holding only
    files listed in its own manifest; anything else raises `ForeignFolderError` naming the
    first foreign file. Reads only: nothing in out_dir is created or changed.
    """
    out = Path(out_dir)
    if not out.exists() and not out.is_symlink():
        return set()
    pick = "pick an empty or new folder"
    if not out.is_dir():
        raise ForeignFolderError(out, "", f"{out} is a file, not a folder: {pick}; "
                                          "nothing was written")  # fmt: skip
    owned = owned_files(read_manifest(out))
    allowed = owned | {MANIFEST, _MANIFEST_TMP} if owned else {_MANIFEST_TMP}
    for top, dirs, files in os.walk(out):
        dirs.sort()
        rel_top = Path(top).relative_to(out)
        # A linked folder or file could lead outside: never write through one.
        entries = [(d, os.path.islink(os.path.join(top, d))) for d in dirs]
        entries += [(f, True) for f in sorted(files)]
        for name, check in entries:
            rel = (rel_top / name).as_posix()
            if check and rel not in allowed:
                raise ForeignFolderError(
                    out, rel,
                    f"{out} holds files the scene generator did not write (first: {rel}); it "
                    f"writes only into an empty folder or one it made itself: {pick}; "
                    "nothing was written",
                )  # fmt: skip
    return owned


def _write_manifest(out: Path, manifest: dict[str, Any]) -> None:
    tmp = out / _MANIFEST_TMP
    tmp.write_text(json.dumps(manifest, indent=1) + "\n", encoding="utf-8")
    os.replace(tmp, out / MANIFEST)  # atomic: a kill leaves the old or the new manifest


def generate(
    out_dir: str | Path,
    frames: int,
    seed: int = 16,
    layouts_csv: str | Path | None = None,
    workers: int = 0,
    overwrite: bool = False,
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Writes a KITTI-layout set of `frames` synthetic frames into out_dir; returns stats.

    Idempotent: when out_dir already holds a complete set with the same settings (see
    `is_complete`) nothing is rendered and the stored stats come back with "cached": True.

    Never overwrites data: out_dir must be missing, empty, or made by this generator
    (`check_output_folder`; else `ForeignFolderError`, before anything is written). A
    manifest with "complete": false that lists every file this run may write (and those of
    the set it replaces) is written first, so an interrupted run stays recognisable as the
    generator's own; then the frames, then files of the earlier set beyond `frames` are
    deleted (only files its manifest lists), the splits (`make_split(ids, seed)`) written,
    and the final manifest (the file list of this set) last.
    workers: processes (0: this one). Frames do not depend on the worker count.
    """
    from distinajax.data.splits import make_split, write_split

    out = Path(out_dir)
    if frames < 1:
        raise ValueError(f"frames={frames} must be >= 1")
    if not overwrite and is_complete(out, frames, seed, layouts_csv):
        stats = dict(read_manifest(out)["stats"])
        stats["cached"] = True
        return stats
    owned = check_output_folder(out)
    layouts = sources = None
    if layouts_csv is not None:
        groups = load_kitti_layouts(layouts_csv)
        if not groups:
            raise ValueError(f"{layouts_csv}: no usable object rows")
        picked = [groups[i % len(groups)] for i in range(frames)]
        sources = [name for name, _ in picked]
        layouts = [objs for _, objs in picked]
    key = _manifest_key(frames, seed, layouts_csv)
    files = frame_files(frames)
    out.mkdir(parents=True, exist_ok=True)
    _write_manifest(out, {"generator": GENERATOR, "complete": False, "key": key,
                          "files": sorted(owned | set(files))})  # fmt: skip
    for sub, _ in _FRAME_DIRS:
        (out / sub).mkdir(exist_ok=True)
    start = time.perf_counter()
    indices = list(range(frames))
    results: list[dict[str, Any]] = []
    if workers and workers > 1:
        import multiprocessing as mp

        chunk = max(1, min(16, frames // (4 * workers) or 1))
        tasks = [(str(out), seed, indices[i : i + chunk],
                  None if layouts is None else layouts[i : i + chunk])
                 for i in range(0, frames, chunk)]  # fmt: skip
        with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
            for res in pool.map(_write_chunk, tasks):
                results += res
                if log:
                    log(f"  {len(results)}/{frames} frames")
    else:
        for i in indices:
            results.append(_write_frame(out, seed, i, None if layouts is None else layouts[i]))
            if log and (i + 1) % 100 == 0:
                log(f"  {i + 1}/{frames} frames")
    seconds = time.perf_counter() - start
    for rel in sorted(owned - set(files) - {MANIFEST, _MANIFEST_TMP}):
        (out / rel).unlink(missing_ok=True)  # a file of the earlier, larger set: ours
    ids = [frame_id(i) for i in indices]
    split = make_split(ids, seed=seed)
    write_split(out, split)
    stats = summarize(results)
    stats.update(frames=frames, seconds=round(seconds, 3),
                 frames_per_second=round(frames / max(seconds, 1e-9), 2), workers=workers,
                 split_sizes={k: len(v) for k, v in split.items()}, cached=False)  # fmt: skip
    manifest = {"generator": GENERATOR, "complete": True, "key": key, "stats": stats,
                "files": files}  # fmt: skip
    if sources is not None:
        manifest["sources"] = sources
    _write_manifest(out, manifest)
    return stats


def summarize(results: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Object counts, class mix and distance percentiles of generated frames."""
    classes: dict[str, int] = {}
    zs: list[float] = []
    for r in results:
        for c in r["classes"]:
            classes[c] = classes.get(c, 0) + 1
        zs += r["z"]
    n = max(1, len(results))
    objects = sum(v for k, v in classes.items() if k != "DontCare")
    dontcare = classes.get("DontCare", 0)
    pct = np.percentile(zs, [5, 50, 95]).round(2).tolist() if zs else [0.0, 0.0, 0.0]
    return {
        "objects": objects,
        "dontcare": dontcare,
        "objects_per_frame": round(objects / n, 3),
        "dontcare_share": round(dontcare / max(1, objects + dontcare), 3),
        "classes": dict(sorted(classes.items(), key=lambda kv: -kv[1])),
        "z_p5_p50_p95": pct,
        "z_max": round(max(zs), 2) if zs else 0.0,
    }


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m distinajax.data.synthetic",
        description="Writes synthetic KITTI-format road scenes (image_2, label_2, calib, splits).",
    )
    ap.add_argument("--out", required=True,
                    help="output folder (KITTI training layout): new, empty, or made by an "
                         "earlier run of this command; any other folder is refused")
    ap.add_argument("--frames", type=int, default=600)
    ap.add_argument("--seed", type=int, default=16)
    ap.add_argument("--layouts", default=None,
                    help="KITTI label CSV: render its layouts (class, size, location, yaw)")
    ap.add_argument("--workers", type=int, default=0, help="processes (0: this one)")
    ap.add_argument("--overwrite", action="store_true",
                    help="regenerate even when a complete set with these settings exists "
                         "(only in a folder this command made)")
    args = ap.parse_args(argv)
    try:
        stats = generate(args.out, args.frames, seed=args.seed, layouts_csv=args.layouts,
                         workers=args.workers, overwrite=args.overwrite, log=print)  # fmt: skip
    except ForeignFolderError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    except (DataFormatError, ValueError, OSError) as e:  # bad --layouts, --frames, disk
        print(f"error: {e}", file=sys.stderr)
        return 2
    if stats.get("cached"):
        print(f"{args.out}: complete set of {args.frames} frames already there (seed "
              f"{args.seed}); use --overwrite to regenerate")  # fmt: skip
    print(json.dumps({k: v for k, v in stats.items() if k != "cached"}, indent=1))
    if not stats.get("cached"):
        print(f"{stats['frames']} frames in {stats['seconds']:.1f} s: "
              f"{stats['frames_per_second']:.1f} frames/s")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
