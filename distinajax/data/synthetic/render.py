"""Rendering a frame: objects in painter's order into the image and the object-id buffer,
then the camera look (blur, white balance, vignetting, sensor noise).

`render_frame(seed, index)` draws everything of frame `index` from one generator,
`np.random.default_rng([seed, index])`, so frames are independent and byte-identical on rerun.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np

from distinajax.data.synthetic.background import (
    _draw_ground,
    _draw_scenery,
    _draw_shadows,
    _draw_sky,
)
from distinajax.data.synthetic.camera import (
    CAMERA_CENTRE,
    KITTI,
    Z_NEAR,
    Camera,
    project,
    rotation_y,
)
from distinajax.data.synthetic.draw import _circle, _fix, _hexa_ops, _line, _Op, _replay, _Shader
from distinajax.data.synthetic.labels import Label, label_objects
from distinajax.data.synthetic.layout import (
    KITTI_MIX,
    ObjectMix,
    dress,
    fit_road,
    sample_objects,
    sample_scene,
)
from distinajax.data.synthetic.parts import _BUILDERS, _Ball, _Disc, _Hexa, _Rod
from distinajax.data.synthetic.scene import Color, Scene, SceneObject, _in_front

_CACHE: dict[str, Any] = {}

_FIXED_MATERIALS: dict[str, Color] = {
    "trim": (0.08, 0.08, 0.09), "tyre": (0.05, 0.05, 0.05), "hub": (0.45, 0.45, 0.47),
    "glass": (0.16, 0.14, 0.13), "tail": (0.10, 0.10, 0.75), "head": (0.80, 0.88, 0.92),
    "plate": (0.85, 0.88, 0.90), "skin": (0.45, 0.55, 0.72), "hair": (0.08, 0.1, 0.14),
    "frame": (0.15, 0.15, 0.2),
}  # fmt: skip


def _materials(o: SceneObject) -> dict[str, Color]:
    return {"paint": o.color, "cargo": o.color2, "cloth": o.color, "cloth2": o.color2,
            "helmet": o.color2, **_FIXED_MATERIALS}  # fmt: skip


def _object_ops(o: SceneObject, shade: _Shader) -> list[_Op]:
    """2D draw operations of one object in painter's order (within the object)."""
    rot = rotation_y(o.ry)
    loc = np.array([o.x, o.y, o.z])

    def to_world(p: np.ndarray) -> np.ndarray:
        return p @ rot.T + loc

    cam_local = (CAMERA_CENTRE - loc) @ rot  # R^T (cam - loc)
    albedo = _materials(o)
    cam = shade.camera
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
            px = cam.focal * part.ring / float(pts[:, 2].mean())
            ops.append(("ring", _fix(project(pts, cam)), max(1, round(px)),
                        shade(albedo[part.mat], facing, dist)))  # fmt: skip
        elif isinstance(part, _Ball):
            c = to_world(part.centre[None])
            if c[0, 2] < Z_NEAR + part.radius:
                continue
            ops.append(_circle(project(c, cam)[0], cam.focal * part.radius / float(c[0, 2]),
                               shade(albedo[part.mat], facing, dist)))  # fmt: skip
        elif isinstance(part, _Rod):
            ab = to_world(np.stack([part.a, part.b]))
            if ab[:, 2].min() < Z_NEAR:
                continue
            px = cam.focal * 2 * part.radius / float(ab[:, 2].mean())
            ops.append(_line(project(ab, cam), max(1, round(px)), shade(albedo[part.mat], facing,
                                                                    dist)))  # fmt: skip
    return ops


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


def _camera_maps(height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-process constants [H, W + 256, 3] uint8 from a fixed seed, one pair per image
    size: sensor noise split in a part to add and a part to subtract; the subtracted part
    also darkens the corners (vignetting), which saves a per-pixel multiplication."""
    key = ("noise", height, width)
    if key not in _CACHE:
        g = np.random.default_rng(12345)
        n = np.round(g.normal(0, 1.8, (height, width + 256, 3))).astype(np.int16)
        yy, xx = np.mgrid[0:height, 0:width + 256].astype(np.float32)
        cx = (width + 256) / 2
        r2 = ((xx - cx) / (width / 2)) ** 2 + ((yy - height / 2) / width) ** 2
        vig = np.round(14.0 * r2).astype(np.int16)[..., None]
        _CACHE[key] = (np.maximum(n, 0).astype(np.uint8),
                           np.clip(np.maximum(-n, 0) + vig, 0, 255).astype(np.uint8))  # fmt: skip
    return _CACHE[key]


def _finish(img: np.ndarray, rng: np.random.Generator) -> None:
    """Camera look: slight blur, white balance and exposure, vignetting, sensor noise."""
    height, width = img.shape[:2]
    pos, neg = _camera_maps(height, width)
    cv2.GaussianBlur(img, (3, 3), rng.uniform(0.5, 0.9), dst=img)
    gain = rng.uniform(0.9, 1.1) * (1 + rng.uniform(-0.04, 0.04, 3))
    lut = np.clip(np.arange(256)[:, None] * gain[None, :], 0, 255).astype(np.uint8)
    cv2.LUT(img, lut[:, None, :], dst=img)
    off = int(rng.integers(256))  # the noise maps are wider than the frame: a random window
    cv2.add(img, pos[:, off : off + width], img)  # saturating uint8 arithmetic
    cv2.subtract(img, neg[:, off : off + width], img)


def render_scene(scene: Scene, objects: Sequence[SceneObject], rng: np.random.Generator,
                 ids_out: list[np.ndarray] | None = None, camera: Camera = KITTI
                 ) -> tuple[np.ndarray, list[Label]]:  # fmt: skip
    """Renders one frame through `camera`. Returns the BGR image [H, W, 3] uint8 ([375,
    1242, 3] for KITTI's camera) and its labels, one per object with at least one visible
    pixel, in the order of `objects` (Label.index).

    ids_out: when given, the object-id buffer [H, W] (0 background, k + 1 object k) is
    appended to it."""
    img = np.empty((camera.height, camera.width, 3), np.uint8)
    shade = _Shader(scene, camera)
    horizon = _draw_sky(img, scene, rng, camera)
    _draw_ground(img, scene, rng, horizon, camera)
    _draw_shadows(img, scene, objects, camera)
    _draw_scenery(img, scene, objects, rng, shade)
    ids = np.zeros((camera.height, camera.width), np.uint8 if len(objects) < 255 else np.uint16)
    all_ops = [_object_ops(o, shade) for o in objects]
    for k in _draw_order(objects):
        _replay(all_ops[k], img)
        _replay(all_ops[k], ids, value=k + 1, aa=False)
    labels = label_objects(objects, all_ops, ids, camera)
    _finish(img, rng)
    if ids_out is not None:
        ids_out.append(ids)
    return img, labels


def render_frame(seed: int, index: int, layout: Sequence[SceneObject] | None = None,
                 camera: Camera = KITTI, mix: ObjectMix = KITTI_MIX
                 ) -> tuple[np.ndarray, list[Label], list[SceneObject]]:  # fmt: skip
    """Frame `index` of the set made with `seed`: (image, labels, objects), rendered
    through `camera` (the scene and its objects do not depend on it).

    layout: objects (e.g. from `load_kitti_layouts`) to render instead of sampled ones; they
    are dressed with colours from the frame's generator, on a straight road.
    mix: the classes, distances and counts of sampled objects (KITTI's by default).
    """
    rng = np.random.default_rng([seed, index])
    if layout is None:
        scene = sample_scene(rng)
        objects = sample_objects(rng, scene, mix)
    else:
        scene = fit_road(sample_scene(rng, straight=True), layout)
        objects = [dress(rng, o) for o in layout]
    image, labels = render_scene(scene, objects, rng, camera=camera)
    return image, labels, objects
