"""ViSA-Flow preprocessing, numpy/OpenCV only (no torch): grounding mask -> tracked points -> amplified frames.

``ViSAFlowPreprocessor.process_video(frames uint8 [T, H, W, 3], masks=None, segs=None)`` for demo videos and the
streaming ``step(frame, mask=None, seg=None)`` for live observations run the same stages and keep tracker state.
Mask priority per frame: an explicit mask, else the mask source (called only when the tracker needs (re)seeding,
except for sources that set ``needs_every_frame`` such as the motion-saliency fallback).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from models.visaflow.amplify import amplification_mask, amplify
from models.visaflow.grounding import check_frame
from models.visaflow.tracking import PointTracker, Tracks


@dataclass
class FlowFrame:
    amplified: np.ndarray  # float32 [H, W, 3] in [0, 1]: o_t * (1 + alpha M_t), renormalised (see amplify.py)
    amp_mask: np.ndarray  # float32 [H, W] M_t (Eq. 1)
    tracks: Tracks  # tracked points P_t and valid flags


class ViSAFlowPreprocessor:
    def __init__(
        self,
        mask_source=None,
        radius: float = 4.0,
        alpha: float = 1.0,
        stride: int = 4,
        fb_threshold: float = 1.0,
        reseed_fraction: float = 0.5,
        win_size: int = 15,
        max_level: int = 3,
        max_points: int = 1024,
        renormalise: bool = True,
    ):
        if radius < 0 or alpha < 0:
            raise ValueError(f"radius={radius!r} and alpha={alpha!r} must be >= 0")
        self.mask_source = mask_source
        self.radius, self.alpha, self.renormalise = float(radius), float(alpha), renormalise
        self.tracker = PointTracker(stride, fb_threshold, reseed_fraction, win_size, max_level, max_points)

    @classmethod
    def from_config(cls, cfg, mask_source=None) -> "ViSAFlowPreprocessor":
        """From a ViSAFlowConfig (or any object with the same field names)."""
        return cls(
            mask_source,
            cfg.radius,
            cfg.alpha,
            cfg.track_stride,
            cfg.fb_threshold,
            cfg.reseed_fraction,
            cfg.lk_win_size,
            cfg.lk_max_level,
            cfg.max_points,
            cfg.renormalise,
        )

    def reset(self) -> None:
        self.tracker.reset()
        if hasattr(self.mask_source, "reset"):
            self.mask_source.reset()

    # ------------------------------------------------------------ stages
    def stage_ground(self, frame: np.ndarray, mask, seg):
        """-> a mask, a callable giving it lazily, or None."""
        if mask is not None:
            return np.asarray(mask, bool)
        if self.mask_source is None:
            return None
        if getattr(self.mask_source, "needs_every_frame", False):
            return self.mask_source.mask(frame, seg)
        return lambda: self.mask_source.mask(frame, seg)

    def step(self, frame: np.ndarray, mask: np.ndarray | None = None, seg: np.ndarray | None = None) -> FlowFrame:
        """One frame uint8 [H, W, 3] RGB -> FlowFrame. Keeps tracker state across calls (``reset()`` between videos)."""
        check_frame(frame)
        m = self.stage_ground(frame, mask, seg)
        tracks = self.tracker.step(frame, m)  # P_t
        amp = amplification_mask(tracks.valid_points, frame.shape[:2], self.radius)  # M_t [H, W]
        return FlowFrame(amplify(frame, amp, self.alpha, self.renormalise), amp, tracks)

    def process_video(self, frames: np.ndarray, masks=None, segs=None) -> tuple[np.ndarray, list[Tracks]]:
        """frames uint8 [T, H, W, 3]; masks bool [T, H, W] / list (None entries allowed) or None; segs id images.

        -> (amplified float32 [T, H, W, 3] in [0, 1], tracks per frame). Resets the state first.
        """
        frames = np.asarray(frames)
        if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
            raise ValueError(f"frames must be uint8 [T, H, W, 3], got {frames.dtype} {frames.shape}")
        T = len(frames)
        for name, arr in (("masks", masks), ("segs", segs)):
            if arr is not None and len(arr) != T:
                raise ValueError(f"{name} has {len(arr)} entries for {T} frames")
        if masks is None and segs is None and self.mask_source is None:
            raise ValueError("process_video needs masks, segs (with a SegmentationMaskSource) or a mask source")
        self.reset()
        out = np.empty(frames.shape, np.float32)
        tracks = []
        for t in range(T):
            ff = self.step(frames[t], None if masks is None else masks[t], None if segs is None else segs[t])
            out[t] = ff.amplified
            tracks.append(ff.tracks)
        return out, tracks
