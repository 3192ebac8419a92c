"""Flow-conditioned amplification (ViSA-Flow 3.2, step 3, Eq. 1-2).

M_t(x, y) = max_{p in P_t} 1(||(x, y) - p||_2 <= r)      (Eq. 1; a union of discs of radius r around tracked points)
o~_t      = o_t * (1 + alpha * M_t)                       (Eq. 2)

Range: o_t is in [0, 1], so o~_t is in [0, 1 + alpha]. We divide by (1 + alpha) (``renormalise=True``, default):
the amplified regions keep their full dynamic range and the rest is dimmed by 1 / (1 + alpha), so no pixel clips
and the relative contrast of Eq. 2 is kept exactly; the encoder sees a [0, 1] image as in MAE pre-training.
``renormalise=False`` clips to [0, 1] instead (bright amplified regions saturate).
"""

from __future__ import annotations

import numpy as np


def amplification_mask(points: np.ndarray, shape: tuple[int, int], radius: float) -> np.ndarray:
    """points float [N, 2] (x, y) -> M_t float32 [H, W] in {0, 1} (Eq. 1)."""
    H, W = shape
    m = np.zeros((H, W), np.uint8)
    if radius < 0:
        raise ValueError(f"radius={radius!r} must be >= 0")
    pts = np.asarray(points, np.float64).reshape(-1, 2)
    if len(pts) == 0:
        return m.astype(np.float32)
    if radius < 0.5:  # discs smaller than a pixel: mark the nearest pixel
        xy = np.round(pts).astype(int)
        ok = (xy[:, 0] >= 0) & (xy[:, 0] < W) & (xy[:, 1] >= 0) & (xy[:, 1] < H)
        m[xy[ok, 1], xy[ok, 0]] = 1
        return m.astype(np.float32)
    # exact disc test ||(x, y) - p|| <= r on the pixel grid, inside each point's bounding box (N * (2r+3)^2 work)
    r = float(radius)
    ri = int(np.ceil(r))
    dy, dx = np.mgrid[-ri - 1 : ri + 2, -ri - 1 : ri + 2]
    for x, y in pts:
        cx, cy = int(np.floor(x)), int(np.floor(y))
        X, Y = cx + dx, cy + dy
        ok = (X >= 0) & (X < W) & (Y >= 0) & (Y < H) & ((X - x) ** 2 + (Y - y) ** 2 <= r * r)
        m[Y[ok], X[ok]] = 1
    return m.astype(np.float32)


def amplify(frame: np.ndarray, mask: np.ndarray, alpha: float, renormalise: bool = True) -> np.ndarray:
    """frame float [H, W, 3] in [0, 1] (or uint8), M_t [H, W] -> amplified float32 [H, W, 3] in [0, 1] (Eq. 2)."""
    if alpha < 0:
        raise ValueError(f"alpha={alpha!r} must be >= 0")
    f = frame.astype(np.float32) / 255.0 if frame.dtype == np.uint8 else frame.astype(np.float32)
    out = f * (1.0 + alpha * mask.astype(np.float32))[..., None]
    if renormalise:
        return out / (1.0 + alpha)
    return np.clip(out, 0.0, 1.0)
