"""Pinhole camera geometry in the robot base frame (``panda_link0``). ROS-free, numpy only.

Conventions: pixel (u, v) has its centre at integer coordinates (u right, v down), so the principal point of a
W x H image is ((W - 1) / 2, (H - 1) / 2), as ``sim_bridge.node.camera_info`` publishes it. The camera frame is the
optical frame: x right, y down, z forward. ``T_base_cam`` maps optical-frame points to the base frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PinholeCamera:
    """Intrinsics + pose of one camera."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    #: 4x4 pose of the optical frame in the base frame
    T_base_cam: np.ndarray

    @classmethod
    def from_fovy(cls, fovy_deg: float, width: int, height: int, T_base_cam: np.ndarray) -> "PinholeCamera":
        f = 0.5 * height / math.tan(math.radians(fovy_deg) / 2)
        return cls(f, f, (width - 1) / 2, (height - 1) / 2, int(width), int(height), np.asarray(T_base_cam, float))

    @classmethod
    def from_k(cls, k, width: int, height: int, T_base_cam: np.ndarray) -> "PinholeCamera":
        """From a row-major 3x3 ``K`` (``CameraInfo.k``)."""
        k = np.asarray(k, float).reshape(3, 3)
        return cls(k[0, 0], k[1, 1], k[0, 2], k[1, 2], int(width), int(height), np.asarray(T_base_cam, float))

    def resized(self, width: int, height: int) -> "PinholeCamera":
        """The same camera rendering width x height (intrinsics scaled)."""
        sx, sy = width / self.width, height / self.height
        return PinholeCamera(
            self.fx * sx,
            self.fy * sy,
            (self.cx + 0.5) * sx - 0.5,
            (self.cy + 0.5) * sy - 0.5,
            int(width),
            int(height),
            self.T_base_cam,
        )

    @property
    def position(self) -> np.ndarray:
        return self.T_base_cam[:3, 3]

    def project(self, p_base) -> np.ndarray:
        """base-frame points [..., 3] -> pixels [..., 2] (nan behind the camera)."""
        p = np.asarray(p_base, float)
        R, t = self.T_base_cam[:3, :3], self.T_base_cam[:3, 3]
        pc = (p - t) @ R  # [..., 3] in the optical frame
        z = pc[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.where(z > 1e-6, self.fx * pc[..., 0] / z + self.cx, np.nan)
            v = np.where(z > 1e-6, self.fy * pc[..., 1] / z + self.cy, np.nan)
        return np.stack([u, v], axis=-1)

    def ray(self, uv) -> np.ndarray:
        """pixels [..., 2] -> unit viewing directions [..., 3] in the base frame."""
        uv = np.asarray(uv, float)
        d = np.stack(
            [(uv[..., 0] - self.cx) / self.fx, (uv[..., 1] - self.cy) / self.fy, np.ones(uv.shape[:-1])], axis=-1
        )
        d = d @ self.T_base_cam[:3, :3].T
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def backproject_depth(self, uv, depth) -> np.ndarray:
        """pixels [..., 2] + depth along the optical axis [...] (m) -> base-frame points [..., 3]."""
        uv = np.asarray(uv, float)
        z = np.asarray(depth, float)
        pc = np.stack([(uv[..., 0] - self.cx) / self.fx * z, (uv[..., 1] - self.cy) / self.fy * z, z], axis=-1)
        return pc @ self.T_base_cam[:3, :3].T + self.T_base_cam[:3, 3]

    def intersect_plane_z(self, uv, z_plane: float) -> np.ndarray:
        """pixels [..., 2] -> where their rays meet the horizontal plane z = z_plane [..., 3] (nan if parallel or
        behind the camera)."""
        d = self.ray(uv)
        o = self.position
        with np.errstate(divide="ignore", invalid="ignore"):
            s = (z_plane - o[2]) / d[..., 2]
        s = np.where(s > 0, s, np.nan)
        return o + d * s[..., None]


def mujoco_camera_pose(cam_xpos, cam_xmat) -> np.ndarray:
    """MuJoCo's camera frame (looks along -z, y up) -> the 4x4 optical-frame pose (x right, y down, z forward)."""
    R = np.asarray(cam_xmat, float).reshape(3, 3) @ np.diag([1.0, -1.0, -1.0])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, np.asarray(cam_xpos, float)
    return T


def pose_to_matrix(position, quat_wxyz) -> np.ndarray:
    """(x, y, z) + quaternion (w, x, y, z) -> 4x4."""
    w, x, y, z = (float(v) for v in quat_wxyz)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not n > 1e-9 or not math.isfinite(n):
        raise ValueError(f"quaternion must be finite and non-zero, got {quat_wxyz!r}")
    w, x, y, z = w / n, x / n, y / n, z / n
    R = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, np.asarray(position, float)
    return T


def matrix_to_quat(R) -> np.ndarray:
    """3x3 rotation -> quaternion (w, x, y, z), w >= 0."""
    R = np.asarray(R, float)
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    return q if q[0] >= 0 else -q
