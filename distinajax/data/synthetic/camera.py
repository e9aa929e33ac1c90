"""KITTI's camera: image size, calibration (P2), projection and angle conventions, and
`Camera`, a configurable pinhole camera (focal length, principal point, image size).

KITTI camera coordinates: x right, y down, z forward; the ground is the plane y = +1.65
(`CAMERA_HEIGHT`). A 3D box is given by its bottom centre (x, y, z), size (h, w, l) and yaw
rotation_y about the y axis.

Scenes are sampled (`layout`) through KITTI's camera whatever camera renders them, so one
seed gives the same world, objects and distances through every camera: only the image and
the 2D labels change.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np

IMAGE_H, IMAGE_W = 375, 1242
CAMERA_HEIGHT = 1.65  # metres above the ground; the ground plane is y = +1.65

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


@dataclasses.dataclass(frozen=True)
class Camera:
    """A pinhole camera with square pixels at KITTI's camera-2 position.

    focal: focal length, pixels; (cx, cy): principal point, pixels; (height, width): image
    size, pixels. `p2` is the [3, 4] projection K [I | -C] with KITTI's camera centre C, so
    only the intrinsics differ from KITTI's P2 (`KITTI` is exactly KITTI's P2).
    """

    focal: float = FOCAL
    cx: float = float(P2[0, 2])
    cy: float = float(P2[1, 2])
    height: int = IMAGE_H
    width: int = IMAGE_W

    def __post_init__(self) -> None:
        if not (self.focal > 0 and math.isfinite(self.focal)):
            raise ValueError(f"camera focal={self.focal!r}: must be a positive number of pixels")
        if not (self.height >= 32 and self.width >= 32):
            raise ValueError(f"camera image size {self.height}x{self.width}: need >= 32x32 px")
        if not (0 <= self.cy < self.height and 0 <= self.cx < self.width):
            raise ValueError(f"camera principal point ({self.cx}, {self.cy}) is outside the "
                             f"{self.width}x{self.height} image")

    @property
    def is_kitti(self) -> bool:
        return self == KITTI

    @functools.cached_property  # project() reads it thousands of times a frame
    def p2(self) -> np.ndarray:
        """[3, 4] float64 projection matrix (KITTI's own P2 for the default camera)."""
        if self.is_kitti:
            return P2
        k = np.array([[self.focal, 0.0, self.cx], [0.0, self.focal, self.cy], [0.0, 0.0, 1.0]])
        return np.concatenate([k, (k @ -CAMERA_CENTRE)[:, None]], axis=1)

    def calib(self) -> dict[str, tuple[float, ...]]:
        """KITTI's calib entries with P2 replaced by this camera's."""
        return {**CALIB, "P2": tuple(float(v) for v in self.p2.ravel())}

    def scaled(self, factor: float) -> Camera:
        """The same image size and principal point with the focal length times `factor`."""
        return dataclasses.replace(self, focal=self.focal * float(factor))


KITTI = Camera()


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


def project(points: np.ndarray, p2: np.ndarray | Camera = P2) -> np.ndarray:
    """[N, 3] camera points -> [N, 2] pixel coordinates (pixel centres at integers).
    p2: a [3, 4] projection matrix or a Camera."""
    if isinstance(p2, Camera):
        p2 = p2.p2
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


def calib_text(camera: Camera | None = None) -> str:
    """The calib file of every frame, in KITTI's format (P2 of `camera`, default KITTI's)."""
    calib = CALIB if camera is None or camera.is_kitti else camera.calib()
    lines = [f"{k}: " + " ".join(f"{float(v):.12e}" for v in vals) for k, vals in calib.items()]
    return "\n".join(lines) + "\n\n"


def camera_from_args(focal: float | None = None, focal_scale: float | None = None,
                     principal_point: str | None = None, image_size: str | None = None
                     ) -> Camera:  # fmt: skip
    """The Camera of the generator's camera options (`python -m distinajax.data.synthetic`
    --focal, --focal-scale, --principal-point CX,CY, --image-size HxW; None: KITTI's
    value). Raises ValueError naming the option and the expected form."""
    values: dict = {}
    if focal is not None:
        values["focal"] = float(focal)
    if focal_scale is not None:
        if not focal_scale > 0:
            raise ValueError(f"--focal-scale {focal_scale}: must be > 0")
        values["focal"] = KITTI.focal * float(focal_scale)
    if principal_point is not None:
        try:
            values["cx"], values["cy"] = (float(v) for v in principal_point.split(","))
        except ValueError:
            raise ValueError(f"--principal-point {principal_point!r}: expected CX,CY in "
                             "pixels, e.g. 609.5,172.9") from None
    if image_size is not None:
        try:
            values["height"], values["width"] = (int(v) for v in image_size.lower().split("x"))
        except ValueError:
            raise ValueError(f"--image-size {image_size!r}: expected HxW in pixels, e.g. "
                             "375x1242") from None
    try:
        return Camera(**{**dataclasses.asdict(KITTI), **values})
    except ValueError as e:
        raise ValueError(f"camera options: {e}") from None
