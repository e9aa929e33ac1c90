"""Everything behind the objects: sky and skyline, the ground plane (road, markings, kerbs,
sidewalks), buildings, trees, lamps and walls beside the road, and the objects' shadows.

Scenery stays laterally outside all objects (`_side_geometry`), so drawing it before them
never hides an object. Texture and noise tiles are per-process constants from fixed seeds.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np

from distinajax.data.synthetic.camera import (
    CAMERA_CENTRE,
    CAMERA_HEIGHT,
    KITTI,
    Z_NEAR,
    Camera,
    _clip_near,
    project,
    rotation_y,
)
from distinajax.data.synthetic.draw import (
    _ONE,
    _cross,
    _fix,
    _hexa_ops,
    _line,
    _Op,
    _poly,
    _replay,
    _Shader,
)
from distinajax.data.synthetic.parts import _FACES, SIDE0, SIDE1, _box
from distinajax.data.synthetic.scene import Color, Scene, SceneObject

_CACHE: dict[str, Any] = {}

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


def _draw_sky(img: np.ndarray, scene: Scene, rng: np.random.Generator,
              camera: Camera = KITTI) -> int:  # fmt: skip
    """Sky gradient with soft clouds and a distant skyline band; returns the horizon row."""
    p2, img_w = camera.p2, camera.width
    horizon = int(math.floor(p2[1, 2]))
    rows = horizon + 1
    # The sky is smooth: shade it at 1/8 resolution and upscale.
    sh, sw = rows // 8 + 1, img_w // 8
    t = (np.arange(sh, dtype=np.float32) / (sh - 1))[:, None, None] ** 0.7
    sky = scene.colors["sky_top"] * (1 - t) + scene.colors["sky_hor"] * t  # [sh, 1, 3]
    clouds = cv2.resize(_smooth_noise(rng, (6, 20), 1.0), (sw, sh))
    cover = rng.uniform(0.0, 0.8)
    k = np.clip(clouds - (1.2 - cover), 0, 1)[..., None] * 0.8
    sky = sky * (1 - k) + np.array([245.0, 245, 245]) * k
    sky = cv2.resize(np.clip(sky, 0, 255).astype(np.uint8), (img_w, rows))
    # Skyline: trees / far buildings as a noisy band just above the horizon.
    prof = cv2.resize(_smooth_noise(rng, (1, 60), 1.5), (img_w, 1))[0]
    fine = cv2.resize(_smooth_noise(rng, (1, 400), 1.0), (img_w, 1))[0]
    height = np.clip(rng.uniform(4, 22) + 9 * prof + 3 * fine, 1, 60)
    band = np.arange(rows, dtype=np.float32)[:, None] >= (p2[1, 2] - height)[None, :]
    shade = 0.85 + 0.15 * _smooth_noise(rng, (rows // 2, img_w // 6), 0.8)
    col = scene.colors["band"] * 0.6 + scene.colors["haze"] * 0.4
    band_img = cv2.resize(np.clip(col * shade[..., None], 0, 255).astype(np.uint8),
                          (img_w, rows), interpolation=cv2.INTER_NEAREST)  # fmt: skip
    img[:rows] = cv2.copyTo(band_img, band.view(np.uint8), sky)
    return horizon


def _draw_ground(img: np.ndarray, scene: Scene, rng: np.random.Generator, horizon: int,
                 camera: Camera = KITTI) -> None:  # fmt: skip
    """Per-pixel ray cast onto the ground plane y = 1.65: road, markings, kerbs, sidewalks."""
    p2, img_h, img_w = camera.p2, camera.height, camera.width
    f, cx, cy = camera.focal, p2[0, 2], p2[1, 2]
    t0, t1, t2 = p2[:, 3]
    v = np.arange(horizon + 1, img_h, dtype=np.float64)
    zz = np.minimum((f * CAMERA_HEIGHT + t1 - v * t2) / np.maximum(v - cy, 1e-3), 2000.0)
    # x = (u (z + t2) - cx z - t0) / f, and d = x - centre(z): d = u a - b per row.
    a = ((zz + t2) / f).astype(np.float32)[:, None]
    b = ((cx * zz + t0) / f + scene.centre_x(zz)).astype(np.float32)[:, None]
    # Half horizontal resolution (columns at u = 2k + 0.5), upscaled at the end: the final
    # blur hides it and it halves the cost.
    u = np.arange(img_w // 2, dtype=np.float32) * 2 + 0.5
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
    img[horizon + 1 :] = cv2.resize(col, (img_w, col.shape[0]), interpolation=cv2.INTER_LINEAR)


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
    cam = shade.camera
    focal, p2, img_w = cam.focal, cam.p2, cam.width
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
        u = (focal * world[:, 0] + p2[0, 2] * uz + p2[0, 3]) / (uz + p2[2, 3])
        if u.min() > img_w or u.max() < 0:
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
                uv = project(pts[ok].reshape(-1, 3), cam).reshape(-1, 4, 2)
                big = (uv[..., 1].max(1) - uv[..., 1].min(1)) > 1.0  # skip sub-pixel windows
                color = shade(win, (normal / np.linalg.norm(normal)).tolist(), dist, True)
                ops += [("poly", q, color) for q in _fix(uv[big])]
        out.append((dist, ops))
    return out


_GREENS = ((0.15, 0.35, 0.22), (0.12, 0.30, 0.25), (0.18, 0.40, 0.30), (0.10, 0.25, 0.18))


def _tree_ops(scene: Scene, rng: np.random.Generator, side: int, start: float, shade: _Shader,
              spacing: tuple[float, float]) -> list[tuple[float, list[_Op]]]:  # fmt: skip
    """Trees (trunk + a cluster of crown discs) along one side: [(distance, ops)]."""
    cam = shade.camera
    focal, p2, img_w = cam.focal, cam.p2, cam.width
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
        u = (focal * x + p2[0, 2] * z + p2[0, 3]) / (z + p2[2, 3])
        if not -focal * 2 * r / z < u < img_w + focal * 2 * r / z:
            continue  # outside the field of view
        dist = math.hypot(x, z)
        ybot, ytop = CAMERA_HEIGHT, CAMERA_HEIGHT - trunk[i] - r * 0.5
        base = np.array([[x - 0.15, ybot, z], [x + 0.15, ybot, z], [x + 0.12, ytop, z],
                         [x - 0.12, ytop, z]])  # fmt: skip
        ops: list[_Op] = [_poly(project(base, cam), shade((0.12, 0.18, 0.25), (0, 0, -1.0), dist))]
        centres = np.array([x, CAMERA_HEIGHT - trunk[i] - r, z]) + offsets[i] * r
        keep = centres[:, 2] > Z_NEAR + r
        fixed = _fix(project(centres, cam)).tolist()
        radii = np.maximum(1, np.rint(focal * r * sizes[i] / centres[:, 2] * _ONE)).astype(int)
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
    cam = shade.camera
    out = []
    z = rng.uniform(3, 20)
    spacing = rng.uniform(20, 40)
    height = rng.uniform(6, 9)
    while z < 150:
        x = float(scene.centre_x(z)) + side * (start + 0.3)
        pts = np.array([[x, CAMERA_HEIGHT, z], [x, CAMERA_HEIGHT - height, z],
                        [x - side * 1.2, CAMERA_HEIGHT - height + 0.2, z]])  # fmt: skip
        uv = project(pts, cam)
        dist = math.hypot(x, z)
        col = shade((0.35, 0.36, 0.38), (0, 0, -1.0), dist)
        th = max(1, round(cam.focal * 0.14 / z))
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


def _draw_shadows(img: np.ndarray, scene: Scene, objects: Sequence[SceneObject],
                  camera: Camera = KITTI) -> None:  # fmt: skip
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
                _replay([_poly(project(p3, camera), 255)], mask)
    x, y, w, h = cv2.boundingRect(mask)
    if not w or not h:
        return
    x0, y0 = max(0, x - 3), max(0, y - 3)
    x1, y1 = min(camera.width, x + w + 3), min(camera.height, y + h + 3)
    roi = cv2.GaussianBlur(mask[y0:y1, x0:x1], (5, 5), 0)
    keep = cv2.merge([255 - cv2.multiply(roi, scene.shadow)] * 3)
    img[y0:y1, x0:x1] = cv2.multiply(img[y0:y1, x0:x1], keep, scale=1 / 255)
