"""What a frame shows, as data: the road scene, its objects, and their ground footprints.

`Scene` is the road layout and look of one frame, `SceneObject` one object (a KITTI 3D box
plus colours and pose style). Footprints are the objects' rectangles on the ground plane
(x, z); the separating-axis test on them keeps sampled objects apart and orders drawing.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from distinajax.data.synthetic.camera import box_corners, observation_angle

Color = tuple[float, float, float]


def _round2(v: float) -> float:
    """v rounded to the label precision (0.01), as written to label files."""
    return round(float(v), 2) + 0.0  # + 0.0 turns -0.0 into 0.0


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
