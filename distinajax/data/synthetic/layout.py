"""Sampling what a frame shows: road scenes and KITTI-like object layouts, or layouts read
from a KITTI label CSV.

Counts, classes, sizes and distances follow KITTI's training statistics; objects stand in
lanes, parking lanes and on sidewalks, never overlapping. Values are rounded to the label
precision (0.01) before rendering, so the labels describe the rendered geometry exactly.
"""

from __future__ import annotations

import csv
import dataclasses
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from distinajax.data.records import DataFormatError
from distinajax.data.synthetic.camera import CAMERA_HEIGHT, IMAGE_H, IMAGE_W, project, wrap_angle
from distinajax.data.synthetic.scene import (
    Color,
    Scene,
    SceneObject,
    _round2,
    _separating_axis,
)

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


EGO_BOX = (-1.1, 1.1, -5.0, 2.0)  # x0 x1 z0 z1 of the camera car; objects keep out of it


@dataclasses.dataclass(frozen=True)
class ObjectMix:
    """What the objects of sampled layouts are: class shares, distances and counts.

    class_counts: relative frequency per class; z_quantiles: (percent, metres) pairs that the
    distance of an object is interpolated from; count_hist: how many frames hold 0, 1, ...
    objects (relative). Scenes (road, look) are sampled the same way for every mix.
    """

    name: str
    class_counts: dict[str, float]
    z_quantiles: tuple[tuple[float, float], ...]
    count_hist: tuple[float, ...]

    def spec(self) -> dict[str, Any]:
        """What the mix draws, as JSON values (a generated set's manifest records it)."""
        return {"class_counts": dict(self.class_counts),
                "z_quantiles": [list(q) for q in self.z_quantiles],
                "count_hist": list(self.count_hist)}


# KITTI's statistics: the default, and the mix of every set made before mixes existed.
KITTI_MIX = ObjectMix("kitti", CLASS_COUNTS, Z_QUANTILES, COUNT_HIST)
# The quickstart's scenes: KITTI's three benchmark classes, 60 % cars and 20 % each
# pedestrians and cyclists (KITTI: 82 / 13 / 5 % of these three), at 4-32 m (at a 160x512
# canvas a pedestrian there is 16-130 px tall), 3-8 objects a frame. A detector trained from
# scratch for minutes on a CPU learns these; KITTI's long tail of rare classes and 12-px far
# objects needs ImageNet weights and hours.
QUICKSTART_MIX = ObjectMix(
    "quickstart", {"Car": 6.0, "Pedestrian": 2.0, "Cyclist": 2.0}, ((0, 4.0), (100, 32.0)),
    (0, 0, 0, 1, 1, 1, 1, 1, 1),
)  # fmt: skip
MIXES = {m.name: m for m in (KITTI_MIX, QUICKSTART_MIX)}


def object_mix(name: str) -> ObjectMix:
    """The named mix; a ValueError lists the known ones."""
    try:
        return MIXES[name]
    except KeyError:
        raise ValueError(f"unknown object mix {name!r}; choose one of {sorted(MIXES)}") from None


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


def _sample_z(rng: np.random.Generator, mix: ObjectMix = KITTI_MIX) -> float:
    q, z = np.asarray(mix.z_quantiles, np.float64).T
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


def sample_objects(rng: np.random.Generator, scene: Scene,
                   mix: ObjectMix = KITTI_MIX) -> list[SceneObject]:  # fmt: skip
    """A KITTI-like layout: count, classes, sizes and distances drawn from the mix (KITTI's
    statistics by default), positions in lanes, parking lanes and sidewalks, no two
    footprints overlapping.

    Values are rounded to the label precision (0.01) before rendering, so the labels describe
    the rendered geometry exactly.
    """
    counts = np.asarray(mix.count_hist, np.float64)
    n = int(rng.choice(len(counts), p=counts / counts.sum()))
    names = list(mix.class_counts)
    class_p = np.asarray([mix.class_counts[c] for c in names], np.float64)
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
        z = _sample_z(rng, mix)
        for attempt in range(24):
            if attempt and attempt % 6 == 0:
                z = _sample_z(rng, mix)  # this depth has no free slot: try another one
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


def sample_layout(seed: int, index: int, mix: ObjectMix = KITTI_MIX
                  ) -> tuple[Scene, list[SceneObject]]:  # fmt: skip
    """The scene and objects of frame `index` of a generated set, without rendering.

    Draws from the same generator, in the same order, as `render_frame(seed, index)`.
    """
    rng = np.random.default_rng([seed, index])
    scene = sample_scene(rng)
    return scene, sample_objects(rng, scene, mix)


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
