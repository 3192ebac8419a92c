"""Hand-object interaction tracking (ViSA-Flow 3.2, step 2) with OpenCV pyramidal Lucas-Kanade.

Points are sampled on a grid (``stride`` px) inside the grounding mask, tracked frame to frame with
``cv2.calcOpticalFlowPyrLK`` and checked forward-backward (track t -> t+1 -> t; drop a point whose round trip misses
its start by more than ``fb_threshold`` px). When fewer than ``reseed_fraction`` of the seeded points survive, the set
is re-seeded from the current frame's mask. Streaming: ``PointTracker.step(frame, mask)`` keeps state between calls,
so demo videos and live observations use the same code.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np


@dataclass
class Tracks:
    """Tracker output for one frame."""

    points: np.ndarray  # float32 [N, 2] (x, y) pixel coordinates
    valid: np.ndarray  # bool [N]: tracked successfully up to this frame
    reseeded: bool  # the set was (re)seeded from the mask at this frame
    motion: float = float("nan")  # median displacement (px) of the points tracked into this frame; nan if none

    @property
    def valid_points(self) -> np.ndarray:
        return self.points[self.valid]


def grid_points(mask: np.ndarray, stride: int, max_points: int) -> np.ndarray:
    """bool mask [H, W] -> float32 [N, 2] (x, y) grid points inside it (stride px apart, at most max_points)."""
    H, W = mask.shape
    off = stride // 2
    ys, xs = np.mgrid[off:H:stride, off:W:stride]
    inside = mask[ys, xs]
    pts = np.stack([xs[inside], ys[inside]], axis=1).astype(np.float32)
    if len(pts) > max_points:
        pts = pts[np.linspace(0, len(pts) - 1, max_points).round().astype(int)]
    return pts


class PointTracker:
    def __init__(
        self,
        stride: int = 4,
        fb_threshold: float = 1.0,
        reseed_fraction: float = 0.5,
        win_size: int = 15,
        max_level: int = 3,
        max_points: int = 1024,
    ):
        if stride < 1 or win_size < 3 or max_level < 0 or max_points < 1:
            raise ValueError(
                f"bad tracker settings: stride={stride!r} win_size={win_size!r} "
                f"max_level={max_level!r} max_points={max_points!r}"
            )
        if fb_threshold <= 0 or not 0.0 <= reseed_fraction <= 1.0:
            raise ValueError(
                f"fb_threshold={fb_threshold!r} must be > 0, reseed_fraction={reseed_fraction!r} in [0, 1]"
            )
        self.stride, self.fb_threshold, self.reseed_fraction = stride, fb_threshold, reseed_fraction
        self.lk = dict(
            winSize=(win_size, win_size),
            maxLevel=max_level,
            criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01),
        )
        self.max_points = max_points
        self.reset()

    def reset(self) -> None:
        self._prev: np.ndarray | None = None  # gray uint8 [H, W]
        self._points = np.zeros((0, 2), np.float32)
        self._valid = np.zeros(0, bool)
        self._seeded = 0

    # ------------------------------------------------------------ stages
    def stage_seed(self, mask: np.ndarray) -> None:
        self._points = grid_points(np.asarray(mask, bool), self.stride, self.max_points)
        self._valid = np.ones(len(self._points), bool)
        self._seeded = len(self._points)

    def stage_track(self, gray: np.ndarray) -> None:
        """Forward-backward LK from the previous frame; updates points and valid flags."""
        idx = np.flatnonzero(self._valid)
        if idx.size == 0:
            return
        p0 = self._points[idx].reshape(-1, 1, 2)
        p1, st1, _ = cv2.calcOpticalFlowPyrLK(self._prev, gray, p0, None, **self.lk)
        p0r, st2, _ = cv2.calcOpticalFlowPyrLK(gray, self._prev, p1, None, **self.lk)
        fb = np.linalg.norm((p0 - p0r).reshape(-1, 2), axis=1)
        p1 = p1.reshape(-1, 2)
        H, W = gray.shape
        inside = (p1[:, 0] >= 0) & (p1[:, 0] <= W - 1) & (p1[:, 1] >= 0) & (p1[:, 1] <= H - 1)
        good = (st1.ravel() == 1) & (st2.ravel() == 1) & (fb <= self.fb_threshold) & inside
        self._points[idx[good]] = p1[good]
        self._valid[idx[~good]] = False

    def step(self, frame: np.ndarray, mask: np.ndarray | Callable[[], np.ndarray] | None = None) -> Tracks:
        """frame uint8 [H, W, 3] RGB (or [H, W] gray); mask bool [H, W] or a callable giving it (called only when
        (re)seeding is needed). -> Tracks for this frame."""
        gray = frame if frame.ndim == 2 else cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY)
        if gray.dtype != np.uint8:
            raise ValueError(f"frame must be uint8, got {gray.dtype}")
        if self._prev is not None and self._prev.shape != gray.shape:
            self.reset()
        reseeded = False
        motion = float("nan")
        if self._prev is not None:
            before, was = self._points.copy(), self._valid.copy()
            self.stage_track(gray)
            moved = was & self._valid
            if moved.any():
                motion = float(np.median(np.linalg.norm(self._points[moved] - before[moved], axis=1)))
        need = self._prev is None or self._seeded == 0 or self._valid.sum() < self.reseed_fraction * self._seeded
        if need and mask is not None:
            m = mask() if callable(mask) else mask
            if m is not None:
                if m.shape != gray.shape:
                    raise ValueError(f"mask shape {m.shape} does not match frame {gray.shape}")
                self.stage_seed(m)
                reseeded = True
        self._prev = gray
        return Tracks(self._points.copy(), self._valid.copy(), reseeded, motion)
