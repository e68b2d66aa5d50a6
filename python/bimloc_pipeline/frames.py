"""Coordinate frames, poses and the pinhole camera, written down once.

Conventions (the same as docs/dataset-format.md):

* **World**: the IFC project's coordinates, metres, Z up.
* **Camera**: OpenCV axes: +x right, +y down, +z forward (the optical axis).
* **Pose**: ``WorldFromCamera``: ``point_in_world = R @ point_in_camera + t``; ``t`` is the
  camera centre in the world. Quaternions are Hamilton, ``(qw, qx, qy, qz)``, with ``qw >= 0``.
* **Pixels**: OpenCV's convention: the centre of the top-left pixel is ``(0, 0)``, ``u`` grows to
  the right and ``v`` downwards. A Blender camera with no shift therefore has
  ``cx = W / 2 - 0.5`` and ``cy = H / 2 - 0.5``.
* **Blender camera**: looks down its local -Z with +Y up. Its world matrix becomes an OpenCV pose
  by :func:`opencv_from_blender_camera` and back by :func:`blender_from_opencv_camera`; nothing
  else in the package converts between the two.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: Rotation taking OpenCV camera axes to Blender camera axes (and back: it is its own inverse).
BLENDER_FROM_OPENCV_AXES = np.diag([1.0, -1.0, -1.0])


def quat_from_matrix(R: np.ndarray) -> np.ndarray:
    """Unit quaternion ``(qw, qx, qy, qz)`` of a rotation matrix, with ``qw >= 0``."""
    R = np.asarray(R, dtype=float)
    m00, m01, m02 = R[0]
    m10, m11, m12 = R[1]
    m20, m21, m22 = R[2]
    trace = m00 + m11 + m22
    if trace > 0.0:
        s = 2.0 * math.sqrt(trace + 1.0)
        q = np.array([0.25 * s, (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s])
    elif m00 > m11 and m00 > m22:
        s = 2.0 * math.sqrt(1.0 + m00 - m11 - m22)
        q = np.array([(m21 - m12) / s, 0.25 * s, (m01 + m10) / s, (m02 + m20) / s])
    elif m11 > m22:
        s = 2.0 * math.sqrt(1.0 + m11 - m00 - m22)
        q = np.array([(m02 - m20) / s, (m01 + m10) / s, 0.25 * s, (m12 + m21) / s])
    else:
        s = 2.0 * math.sqrt(1.0 + m22 - m00 - m11)
        q = np.array([(m10 - m01) / s, (m02 + m20) / s, (m12 + m21) / s, 0.25 * s])
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


def matrix_from_quat(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a quaternion ``(qw, qx, qy, qz)`` (normalised first)."""
    w, x, y, z = np.asarray(q, dtype=float) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


@dataclass(frozen=True)
class CameraFromWorld:
    """``point_in_camera = R @ point_in_world + t`` (OpenCV camera axes)."""

    R: np.ndarray
    t: np.ndarray

    def inverse(self) -> WorldFromCamera:
        return WorldFromCamera(self.R.T, -self.R.T @ self.t)

    def apply(self, points_in_world: np.ndarray) -> np.ndarray:
        """Transform ``(N, 3)`` world points into the camera frame."""
        return np.asarray(points_in_world) @ self.R.T + self.t


@dataclass(frozen=True)
class WorldFromCamera:
    """A camera pose: ``point_in_world = R @ point_in_camera + t`` (OpenCV camera axes)."""

    R: np.ndarray
    t: np.ndarray

    @staticmethod
    def from_quat(position: np.ndarray, q: np.ndarray) -> WorldFromCamera:
        return WorldFromCamera(matrix_from_quat(q), np.asarray(position, dtype=float))

    @staticmethod
    def from_matrix(m: np.ndarray) -> WorldFromCamera:
        m = np.asarray(m, dtype=float)
        return WorldFromCamera(m[:3, :3].copy(), m[:3, 3].copy())

    def matrix(self) -> np.ndarray:
        m = np.eye(4)
        m[:3, :3] = self.R
        m[:3, 3] = self.t
        return m

    def quat(self) -> np.ndarray:
        return quat_from_matrix(self.R)

    def inverse(self) -> CameraFromWorld:
        return CameraFromWorld(self.R.T, -self.R.T @ self.t)

    def apply(self, points_in_camera: np.ndarray) -> np.ndarray:
        """Transform ``(N, 3)`` camera points into the world."""
        return np.asarray(points_in_camera) @ self.R.T + self.t

    @property
    def forward(self) -> np.ndarray:
        """The optical axis (camera +z) in world coordinates."""
        return self.R[:, 2]


def opencv_from_blender_camera(world_from_blender_camera: np.ndarray) -> WorldFromCamera:
    """Pose of a Blender camera (4x4 ``matrix_world``: -Z forward, +Y up) in OpenCV axes.

    ``R_opencv = R_blender @ diag(1, -1, -1)``; the camera centre is unchanged. Scale in the matrix
    (Blender allows it) is removed.
    """
    m = np.asarray(world_from_blender_camera, dtype=float)
    R = m[:3, :3] / np.linalg.norm(m[:3, :3], axis=0)
    return WorldFromCamera(R @ BLENDER_FROM_OPENCV_AXES, m[:3, 3].copy())


def blender_from_opencv_camera(pose: WorldFromCamera) -> np.ndarray:
    """The 4x4 ``matrix_world`` for a Blender camera placed at an OpenCV pose."""
    m = np.eye(4)
    m[:3, :3] = pose.R @ BLENDER_FROM_OPENCV_AXES
    m[:3, 3] = pose.t
    return m


def look_rotation(forward: np.ndarray, up: np.ndarray = (0.0, 0.0, 1.0), roll: float = 0.0) -> np.ndarray:
    """World-from-camera rotation (OpenCV axes) looking along ``forward`` with ``up`` above.

    ``roll`` (radians) then turns the camera about its optical axis, from camera +x towards +y.
    """
    z = np.asarray(forward, dtype=float)
    z = z / np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, dtype=float))
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("forward is parallel to up")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.column_stack([x, y, z])
    if roll:
        c, s = math.cos(roll), math.sin(roll)
        R = R @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return R


def rotation_from_yaw_pitch(yaw: float, pitch: float, roll: float = 0.0) -> np.ndarray:
    """World-from-camera rotation for a heading ``yaw`` (radians from world +X towards +Y) and an
    elevation ``pitch`` (radians, positive looks up), Z up."""
    forward = np.array([math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), math.sin(pitch)])
    return look_rotation(forward, roll=roll)


@dataclass(frozen=True)
class Intrinsics:
    """A pinhole camera without distortion, in OpenCV's pixel convention."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @staticmethod
    def from_hfov(width: int, height: int, hfov_deg: float) -> Intrinsics:
        """Square pixels, principal point at the image centre (a Blender camera with no shift)."""
        f = width / 2.0 / math.tan(math.radians(hfov_deg) / 2.0)
        return Intrinsics(width, height, f, f, width / 2.0 - 0.5, height / 2.0 - 0.5)

    def blender_lens(self, sensor_width: float = 36.0) -> float:
        """Focal length in mm for a Blender camera with ``sensor_fit = 'HORIZONTAL'``."""
        return self.fx * sensor_width / self.width

    def scaled_to(self, width: int, height: int) -> Intrinsics:
        """The intrinsics of an image of ``width`` x ``height`` covering this one (a depth map
        smaller than its colour image). Pixel centres map per axis by
        ``uv_in_this = (uv_in_scaled + 0.5) / s - 0.5`` with ``s = width / self.width`` (and
        ``height / self.height`` for ``v``), so ``f' = s f`` and ``c' = s (c + 0.5) - 0.5``."""
        if (width, height) == (self.width, self.height):
            return self
        sx, sy = width / self.width, height / self.height
        return Intrinsics(
            width, height, self.fx * sx, self.fy * sy, sx * (self.cx + 0.5) - 0.5, sy * (self.cy + 0.5) - 0.5
        )

    def as_dict(self) -> dict[str, float | int | str]:
        return {
            "model": "pinhole",
            "width": self.width,
            "height": self.height,
            "fx": round(self.fx, 6),
            "fy": round(self.fy, 6),
            "cx": self.cx,
            "cy": self.cy,
        }

    def project(self, points_in_camera: np.ndarray) -> np.ndarray:
        """``(N, 3)`` camera points -> ``(N, 2)`` pixels ``(u, v)``."""
        p = np.asarray(points_in_camera, dtype=float)
        return np.column_stack([self.fx * p[:, 0] / p[:, 2] + self.cx, self.fy * p[:, 1] / p[:, 2] + self.cy])

    def backproject(self, u: np.ndarray, v: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Pixels with planar depth -> ``(N, 3)`` camera points."""
        u, v, d = (np.asarray(a, dtype=float) for a in (u, v, depth))
        return np.column_stack([d * (u - self.cx) / self.fx, d * (v - self.cy) / self.fy, d])
