"""A calibrated pinhole camera and the back-projection of a depth image to world points.

Conventions: pixel (u, v) is column u, row v, its centre at (u + 0.5, v + 0.5); the camera frame
is OpenCV's (x right, y down, z forward along the optical axis); `depth` is the z-depth along
the optical axis [m], as RealSense and MuJoCo's depth renderer give it. `world_from_camera` is
the camera's pose, a 4x4 rigid transform.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .errors import GroundingError

ROTATION_TOLERANCE = 1e-6
"""How far R^T R may be from the identity (and det R from 1) for a pose to count as a rotation."""


def not_rigid(t: np.ndarray) -> str:
    """Why a matrix is not a rigid transform (4x4, a rotation of det 1, last row 0 0 0 1), or ""."""
    t = np.asarray(t, dtype=float)
    if t.shape != (4, 4) or not np.all(np.isfinite(t)):
        return f"must be a finite 4x4 matrix, got shape {t.shape}"
    r = t[:3, :3]
    if (np.abs(r.T @ r - np.eye(3)).max() > ROTATION_TOLERANCE or abs(np.linalg.det(r) - 1) > ROTATION_TOLERANCE
            or np.abs(t[3] - [0, 0, 0, 1]).max() > ROTATION_TOLERANCE):
        return "is not a rigid transform (its rotation is not orthonormal with det 1)"
    return ""


def quat_matrix(q) -> np.ndarray:
    """The 3x3 rotation of a quaternion (w, x, y, z), normalised first (about a microsecond:
    scipy's `Rotation` costs tens of them, and the guidance reads this on every request)."""
    w, x, y, z = (float(v) for v in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def matrix_quat(r: np.ndarray) -> tuple[float, float, float, float]:
    """The unit quaternion (w, x, y, z), w >= 0, of a 3x3 rotation (Shepperd's method: from the
    largest of its four squared components, for precision)."""
    m = np.asarray(r, dtype=float)
    t = m[0, 0] + m[1, 1] + m[2, 2]
    squares = (1 + t, 1 + 2 * m[0, 0] - t, 1 + 2 * m[1, 1] - t, 1 + 2 * m[2, 2] - t)
    k = max(range(4), key=squares.__getitem__)
    s = 2 * math.sqrt(max(squares[k], 1e-300))
    if k == 0:
        q = (s / 4, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s)
    elif k == 1:
        q = ((m[2, 1] - m[1, 2]) / s, s / 4, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s)
    elif k == 2:
        q = ((m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, s / 4, (m[1, 2] + m[2, 1]) / s)
    else:
        q = ((m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, s / 4)
    return q if q[0] >= 0 else tuple(-v for v in q)


@dataclass(frozen=True)
class Intrinsics:
    """A pinhole's intrinsics: focal lengths fx, fy and principal point cx, cy [px] of an image
    of `width` x `height` [px] (what a RealSense stream profile or a calibration reports)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def matrix(self) -> np.ndarray:
        """K, (3, 3)."""
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])


@dataclass(frozen=True)
class Camera(Intrinsics):
    """Intrinsics fx, fy, cx, cy [px], the image size [px], and the camera's pose: the one
    camera model of the project (a RealSense frame's, a rendered view's, a client profile's)."""

    world_from_camera: np.ndarray   # (4, 4)

    def __post_init__(self) -> None:
        t = np.asarray(self.world_from_camera, dtype=float)
        why = not_rigid(t)
        if why:
            raise GroundingError(f"camera pose {why}")
        if not (self.fx > 0 and self.fy > 0 and self.width > 0 and self.height > 0
                and math.isfinite(self.cx + self.cy)):
            raise GroundingError("camera intrinsics need positive focal lengths and image size")
        object.__setattr__(self, "world_from_camera", t)

    @staticmethod
    def posed(k: Intrinsics, world_from_camera: np.ndarray) -> Camera:
        """The camera of intrinsics `k` at the pose `world_from_camera` (4, 4)."""
        return Camera(k.fx, k.fy, k.cx, k.cy, k.width, k.height, world_from_camera)

    @property
    def intrinsics(self) -> Intrinsics:
        return Intrinsics(self.fx, self.fy, self.cx, self.cy, self.width, self.height)

    @property
    def rotation(self) -> np.ndarray:
        return self.world_from_camera[:3, :3]

    @property
    def position(self) -> np.ndarray:
        return self.world_from_camera[:3, 3]

    @staticmethod
    def from_mujoco(model, data, camera: str, width: int, height: int) -> Camera:
        """The camera `camera` of a MuJoCo model as rendered at `width` x `height`: MuJoCo's
        vertical field of view, square pixels, its frame (x right, y up, looking along -z)
        turned to OpenCV's."""
        import mujoco

        cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if cid < 0:
            raise GroundingError(f"the model has no camera {camera!r}")
        f = 0.5 * height / math.tan(math.radians(float(model.cam_fovy[cid])) / 2)
        pose = np.eye(4)
        pose[:3, :3] = data.cam_xmat[cid].reshape(3, 3) @ np.diag([1.0, -1.0, -1.0])
        pose[:3, 3] = data.cam_xpos[cid]
        return Camera(f, f, width / 2, height / 2, width, height, pose)

    def rays(self) -> np.ndarray:
        """(H, W, 3) directions in the camera frame of every pixel's centre, at unit z-depth."""
        u = (np.arange(self.width) + 0.5 - self.cx) / self.fx
        v = (np.arange(self.height) + 0.5 - self.cy) / self.fy
        out = np.ones((self.height, self.width, 3))
        out[..., 0], out[..., 1] = u[None, :], v[:, None]
        return out

    def back_project(self, depth: np.ndarray) -> np.ndarray:
        """World points (H, W, 3) [m] of a z-depth image (H, W) [m]; a pixel without a valid
        depth (NaN, infinite, zero or negative) gives NaN."""
        d = np.asarray(depth, dtype=float)
        if d.shape != (self.height, self.width):
            raise GroundingError(f"depth image of shape {d.shape} for a {self.width} x {self.height} camera")
        d = np.where(np.isfinite(d) & (d > 0), d, np.nan)
        local = self.rays() * d[..., None]
        return local @ self.rotation.T + self.position

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates (N, 2) (u, v, continuous) and z-depths (N,) of world points (N, 3)."""
        local = (np.asarray(points, dtype=float) - self.position) @ self.rotation
        z = local[:, 2]
        uv = np.empty((len(local), 2))
        with np.errstate(divide="ignore", invalid="ignore"):
            np.divide(local[:, :2], z[:, None], out=uv)
        uv *= (self.fx, self.fy)
        uv += (self.cx, self.cy)
        return uv, z
