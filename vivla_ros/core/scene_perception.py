"""The policy node's view of its own scene: learned perception on the agentview camera (ROS-free core).

``ScenePerceiver`` keeps the newest calibration (``CameraInfo`` K and size, the camera pose in ``panda_link0``)
and turns an RGB frame + its depth image into ``FrameTokens`` with 3D positions (``models.perception``). What it
may use is what a camera gives: RGB, depth, intrinsics and the camera's pose; never sim state.

``marker_specs(tokens)`` describes the objects and the effector tip as plain dicts (type, position, scale,
colour, text) that the node turns into ``visualization_msgs/MarkerArray``, so an integrator sees in RViz what
the policy sees.
"""

from __future__ import annotations

import threading
from pathlib import Path

import cv2
import numpy as np

from models.perception.tokens import DEFAULT_SEGMENTER, lab_to_rgb


class ScenePerceiver:
    def __init__(self, checkpoint: str | Path | None = None, perception=None):
        if perception is None:
            from models.perception.tokens import Perception

            perception = Perception.load(Path(checkpoint) if checkpoint else DEFAULT_SEGMENTER)
        self.perception = perception
        self._lock = threading.Lock()
        self._k: tuple | None = None  # (K 3x3, width, height)
        self._pose: np.ndarray | None = None  # 4x4 optical frame in panda_link0
        self.latest = None  # FrameTokens of the newest frame
        self.latest_stamp = None
        self.n_frames = 0

    def set_intrinsics(self, k, width: int, height: int) -> None:
        k = np.asarray(k, float).reshape(3, 3)
        if not (np.all(np.isfinite(k)) and k[0, 0] > 0 and k[1, 1] > 0 and width > 0 and height > 0):
            raise ValueError(f"camera intrinsics K={k.ravel().tolist()} size {width}x{height} are not valid")
        with self._lock:
            self._k = (k, int(width), int(height))

    def set_pose(self, T_base_cam: np.ndarray) -> None:
        T = np.asarray(T_base_cam, float)
        R = T[:3, :3]
        if T.shape != (4, 4) or not np.all(np.isfinite(T)) or not np.allclose(R @ R.T, np.eye(3), atol=1e-3):
            raise ValueError("camera pose is not a finite rigid transform")
        with self._lock:
            self._pose = T

    @property
    def calibrated(self) -> bool:
        with self._lock:
            return self._k is not None and self._pose is not None

    def camera(self, width: int, height: int):
        from models.perception.camera import PinholeCamera

        with self._lock:
            if self._k is None or self._pose is None:
                return None
            k, w, h = self._k
            cam = PinholeCamera.from_k(k, w, h, self._pose)
        return cam if (w, h) == (width, height) else cam.resized(width, height)

    def update(self, rgb: np.ndarray, depth: np.ndarray | None = None, stamp=None):
        """-> FrameTokens (3D positions when calibrated; from depth when a matching depth image is given)."""
        h, w = rgb.shape[:2]
        if depth is not None and depth.shape != (h, w):
            depth = cv2.resize(depth, (w, h), interpolation=cv2.INTER_NEAREST)
        if depth is not None:
            depth = np.where(np.isfinite(depth) & (depth > 0), depth, np.nan).astype(np.float32)
        tokens = self.perception.tokens(rgb, depth, self.camera(w, h), keep_masks=False)
        self.note(tokens, stamp)
        return tokens

    def note(self, tokens, stamp=None) -> None:
        """Tokens of a frame perceived elsewhere (the token policy's own pass) become the newest."""
        self.latest, self.latest_stamp = tokens, stamp
        self.n_frames += 1


def marker_specs(tokens) -> list[dict]:
    """FrameTokens -> [{"ns", "id", "type" (cube|cylinder|sphere|text), "position", "scale", "rgba", "text"}];
    objects without a 3D position are left out (no calibration yet)."""
    out = []
    if tokens is None:
        return out
    for i, o in enumerate(tokens.objects):
        if o.p is None or not np.all(np.isfinite(o.p)):
            continue
        r, g, b = (float(v) for v in lab_to_rgb(o.lab))
        if o.solid:
            out.append(
                {
                    "ns": "objects",
                    "id": i,
                    "type": "cube",
                    "position": o.p.tolist(),
                    "scale": [0.04, 0.04, 0.04],
                    "rgba": [r, g, b, 0.9],
                }
            )
        else:
            out.append(
                {
                    "ns": "targets",
                    "id": i,
                    "type": "cylinder",
                    "position": o.p.tolist(),
                    "scale": [0.09, 0.09, 0.004],
                    "rgba": [r, g, b, 0.7],
                }
            )
        out.append(
            {
                "ns": "labels",
                "id": i,
                "type": "text",
                "position": (o.p + [0, 0, 0.05]).tolist(),
                "scale": [0.0, 0.0, 0.025],
                "rgba": [1, 1, 1, 1],
                "text": f"{i}{' touch' if o.touch >= 0.4 else ''}",
            }
        )
    e = tokens.effector
    if e is not None and e.p is not None and np.all(np.isfinite(e.p)):
        out.append(
            {
                "ns": "effector",
                "id": 0,
                "type": "sphere",
                "position": e.p.tolist(),
                "scale": [0.02] * 3,
                "rgba": [0.2, 0.4, 1.0, 0.9],
            }
        )
    return out
