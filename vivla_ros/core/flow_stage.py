"""The ingest node's token encoder: resampled demo frames -> ``SemanticFlow`` + an operator overlay (ROS-free).

``SemanticFlowStage(checkpoint)(frames, fps)`` runs the learned segmenter on every frame
(``models.perception``), associates objects, tracks the effector and picks keyframes. It refuses (``DemoRefused``,
with the reason) a video in which no effector or no object was found: then there is nothing to imitate.

``flow_overlay(frames, flow, class_maps)`` draws what was understood, as an operator checks it in RViz or Foxglove:
the keyframes side by side, each with the class masks tinted (effector blue, solids green, flat targets yellow),
the effector's track so far, every object track's id at its position, contacts ringed in red, and the keyframe's
kinds written on it.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from models.perception.tokens import DEFAULT_SEGMENTER, lab_to_rgb
from vivla_ros.core.demo_processing import DemoRefused

#: an effector must be found in at least this share of the frames (and in 2 frames at least)
MIN_EFFECTOR_SHARE = 0.2
#: overlay: at most this many keyframe tiles, each this many px wide
OVERLAY_TILES = 8
OVERLAY_TILE_PX = 192
_TINT = {1: (60, 120, 255), 2: (60, 220, 90), 3: (250, 220, 40)}  # class id -> RGB


class SemanticFlowStage:
    name = "tokens"

    def __init__(self, checkpoint: str | Path | None = None, flow_config=None):
        from models.perception.config import FlowConfig
        from models.perception.tokens import Perception

        self.checkpoint = Path(checkpoint) if checkpoint else DEFAULT_SEGMENTER
        self.perception = Perception.load(self.checkpoint)
        self.flow_config = flow_config or FlowConfig()

    def __call__(self, frames: np.ndarray, fps: float):
        """uint8 [T, H, W, 3] RGB at ``fps`` -> (SemanticFlow, class maps of the keyframes uint8 [K, S, S])."""
        from models.perception.flow import build_flow

        frames = np.asarray(frames)
        if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[3] != 3 or len(frames) < 2:
            raise DemoRefused(f"frames {frames.dtype} {frames.shape} are not uint8 [T >= 2, H, W, 3]")
        flow = build_flow(self.perception, frames, fps, self.flow_config)
        n_eff = int(np.isfinite(flow.effector_track[:, 0]).sum())
        if n_eff < max(2, MIN_EFFECTOR_SHARE * flow.n_frames):
            raise DemoRefused(
                f"no effector found: a robot arm, gripper or hand was seen in {n_eff} of "
                f"{flow.n_frames} frames (need {MIN_EFFECTOR_SHARE:.0%}); is this a manipulation "
                "video from a camera looking at the table?"
            )
        if flow.n_objects == 0:
            raise DemoRefused(f"no object found on the table in {flow.n_frames} frames: nothing to imitate")
        idx = [kf.index for kf in flow.keyframes]
        _, probs, _ = self.perception.infer(frames[idx])
        return flow, probs.argmax(1).astype(np.uint8)


def flow_overlay(frames: np.ndarray, flow, class_maps: np.ndarray | None = None) -> np.ndarray:
    """-> uint8 RGB [tile, tile * n_tiles, 3] (see the module doc)."""
    kfs = flow.keyframes
    if len(kfs) > OVERLAY_TILES:
        pick = np.linspace(0, len(kfs) - 1, OVERLAY_TILES).round().astype(int)
        kfs = [kfs[i] for i in pick]
        maps = None if class_maps is None else class_maps[pick]
    else:
        maps = class_maps
    T = OVERLAY_TILE_PX
    tiles = []
    for k, kf in enumerate(kfs):
        img = cv2.resize(frames[kf.index], (T, T), interpolation=cv2.INTER_LINEAR).astype(np.float32)
        if maps is not None:
            cm = cv2.resize(maps[k], (T, T), interpolation=cv2.INTER_NEAREST)
            for c, col in _TINT.items():
                sel = cm == c
                img[sel] = 0.55 * img[sel] + 0.45 * np.array(col, np.float32)
        img = np.clip(img, 0, 255).astype(np.uint8)
        tr = flow.effector_track[: kf.index + 1]
        pts = [(int(u * (T - 1)), int(v * (T - 1))) for u, v in tr if np.isfinite(u)]
        for a, b in zip(pts[:-1], pts[1:]):
            cv2.line(img, a, b, (40, 90, 255), 1, cv2.LINE_AA)
        if pts:
            cv2.circle(img, pts[-1], 4, (40, 90, 255), -1, cv2.LINE_AA)
        for t, trk in enumerate(flow.tracks):
            u, v = kf.objects[t, :2]
            if not kf.objects[t].any():
                continue
            c = (int(u * (T - 1)), int(v * (T - 1)))
            cv2.circle(img, c, 9, tuple(int(v) for v in lab_to_rgb(trk.lab) * 255), 1, cv2.LINE_AA)
            if kf.contact[t]:
                cv2.circle(img, c, 13, (255, 30, 30), 2, cv2.LINE_AA)
            cv2.putText(
                img, str(t), (c[0] + 8, c[1] - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 255), 1, cv2.LINE_AA
            )
        cv2.rectangle(img, (0, 0), (T - 1, 16), (0, 0, 0), -1)
        cv2.putText(
            img,
            f"#{kf.index} {kf.time_s:.1f}s {'+'.join(kf.kinds)}",
            (3, 12),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.36,
            (255, 255, 255),
            1,
            cv2.LINE_AA,
        )
        tiles.append(img)
    if not tiles:
        return np.zeros((T, T, 3), np.uint8)
    return np.concatenate(tiles, axis=1)
