"""One frame -> tokens: an object token per instance, one effector token (``Perception.tokens``).

From the segmenter's outputs (class probabilities at the input size, heatmaps at 1/stride):
- instances: peaks of the solid / flat centre heatmaps (3x3 non-maximum suppression, sub-pixel by a 3x3 weighted
  centroid); each pixel of that class joins its nearest peak within ``assign_radius_px``. Leftover blobs of a class
  with no peak become instances of their own (connected components), so a weak heatmap cannot hide an object;
- per object: centroid (normalised u, v), mask area and extent, mean colour in CIE L*a*b* (from the pixels, so
  an unseen colour still gives a token), solid or flat, and a 3D position in ``panda_link0`` when a calibrated
  camera is given: from depth (solids: the visible surface along the centre ray + ``solid_depth_offset_m``; flat
  targets: the table plane), or, with RGB only, the ray through the centroid meets the plane of the object's
  centre height;
- contact: the touched-centre heatmap at the object's centre (learned from the sim's contacts);
- the effector: the tip heatmap's peak (falls back to the mask's lowest pixel), its mask area, and with depth its
  3D tip point.
Nothing here reads sim state: RGB (+ depth + calibration) only.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from models.perception.camera import PinholeCamera
from models.perception.config import CLASSES, SegmenterConfig, TokenConfig

SOLID, FLAT, EFFECTOR = CLASSES.index("solid"), CLASSES.index("flat"), CLASSES.index("effector")
#: the shipped segmenter checkpoint
DEFAULT_SEGMENTER = Path(__file__).resolve().parents[1] / "checkpoints" / "segmenter"
#: layout of ObjectToken.vector()
OBJECT_FEATURES: tuple[str, ...] = (
    "u",
    "v",
    "area",
    "extent_w",
    "extent_h",
    "L",
    "a",
    "b",
    "solid",
    "x",
    "y",
    "z",
    "has_3d",
    "touch",
)
#: layout of EffectorToken.vector()
EFFECTOR_FEATURES: tuple[str, ...] = ("u", "v", "area", "x", "y", "z", "has_3d", "present")


@dataclass
class ObjectToken:
    uv: np.ndarray  # (2,) centroid, normalised to [0, 1] (u / W, v / H)
    area: float  # mask area / image area
    extent: np.ndarray  # (2,) bounding box width, height / image side
    lab: np.ndarray  # (3,) mean colour, L in 0..100, a and b in about -128..127
    solid: bool  # a solid object (True) or a flat target (False)
    score: float  # the centre heatmap's peak (0 for a component without a peak)
    p: np.ndarray | None = None  # (3,) position in panda_link0, m (None without a calibrated camera)
    touch: float = 0.0  # the touched-centre heatmap at its centre: the effector touches it (learned), 0..1
    mask: np.ndarray | None = field(default=None, repr=False)  # bool [H, W] at the perception size

    def vector(self) -> np.ndarray:
        p = self.p if self.p is not None else np.zeros(3)
        return np.array(
            [
                *self.uv,
                self.area,
                *self.extent,
                self.lab[0] / 100.0,
                self.lab[1] / 128.0,
                self.lab[2] / 128.0,
                float(self.solid),
                *p,
                float(self.p is not None),
                self.touch,
            ],
            np.float32,
        )


@dataclass
class EffectorToken:
    uv: np.ndarray  # (2,) tip point, normalised
    area: float  # effector mask area / image area
    score: float  # tip heatmap peak (0: fallback to the mask's lowest pixel)
    p: np.ndarray | None = None  # (3,) tip in panda_link0 (depth only)
    mask: np.ndarray | None = field(default=None, repr=False)

    def vector(self) -> np.ndarray:
        p = self.p if self.p is not None else np.zeros(3)
        return np.array([*self.uv, self.area, *p, float(self.p is not None), 1.0], np.float32)


@dataclass
class FrameTokens:
    objects: list[ObjectToken]
    effector: EffectorToken | None
    size: int  # perception image side, px

    def object_array(self) -> np.ndarray:
        """float32 [N, len(OBJECT_FEATURES)]"""
        return (
            np.stack([o.vector() for o in self.objects])
            if self.objects
            else np.zeros((0, len(OBJECT_FEATURES)), np.float32)
        )

    def effector_vector(self) -> np.ndarray:
        return self.effector.vector() if self.effector is not None else np.zeros(len(EFFECTOR_FEATURES), np.float32)


def heatmap_peaks(hm: np.ndarray, threshold: float, stride: int) -> list[tuple[float, float, float]]:
    """hm float [h, w] in [0, 1] -> [(u, v, score)] peaks at input-pixel coordinates (3x3 NMS, sub-pixel)."""
    dil = cv2.dilate(hm, np.ones((3, 3), np.uint8))
    ys, xs = np.nonzero((hm >= dil) & (hm > threshold))
    h, w = hm.shape
    out = []
    for y, x in zip(ys, xs):
        y0, y1, x0, x1 = max(0, y - 1), min(h, y + 2), max(0, x - 1), min(w, x + 2)
        win = hm[y0:y1, x0:x1]
        gy, gx = np.mgrid[y0:y1, x0:x1]
        wsum = float(win.sum())
        cy, cx = float((win * gy).sum() / wsum), float((win * gx).sum() / wsum)
        out.append((cx * stride + (stride - 1) / 2, cy * stride + (stride - 1) / 2, float(hm[y, x])))
    out.sort(key=lambda t: -t[2])
    return out


def lab_to_rgb(lab) -> np.ndarray:
    """(3,) CIE L*a*b* (L 0..100) -> (3,) RGB in [0, 1]: the inverse of the token colour, for drawing."""
    rgb = cv2.cvtColor(np.asarray(lab, np.float32).reshape(1, 1, 3), cv2.COLOR_LAB2RGB).reshape(3)
    return np.clip(rgb, 0.0, 1.0)


def _lab_pixels(rgb: np.ndarray, ys: np.ndarray, xs: np.ndarray) -> np.ndarray:
    """(3,) mean L*a*b* colour of the mask made of pixels (ys, xs) (row-major, as ``np.nonzero`` gives them), its
    rim dropped (a 3x3 erosion) when more than 8 px and at least 3 remain. The erosion runs on the mask's bounding
    box + 1 px, which gives what it gives on the whole image: inside the image the pad is background, at the
    image's edge the crop's edge is the image's (OpenCV's erosion border)."""
    if len(ys) <= 8:
        return _lab_mean(rgb[ys, xs])
    H, W = rgb.shape[:2]
    y0, y1 = max(0, int(ys.min()) - 1), min(H, int(ys.max()) + 2)
    x0, x1 = max(0, int(xs.min()) - 1), min(W, int(xs.max()) + 2)
    crop = np.zeros((y1 - y0, x1 - x0), np.uint8)
    crop[ys - y0, xs - x0] = 1
    ey, ex = np.nonzero(cv2.erode(crop, np.ones((3, 3), np.uint8)))
    if len(ey) >= 3:
        return _lab_mean(rgb[ey + y0, ex + x0])
    return _lab_mean(rgb[ys, xs])


def _lab_mean(pixels: np.ndarray) -> np.ndarray:
    """uint8 [n, 3] RGB pixels -> (3,) mean colour in CIE L*a*b*"""
    mean = pixels.reshape(-1, 3).astype(np.float32).mean(0) / 255.0
    return cv2.cvtColor(mean.reshape(1, 1, 3), cv2.COLOR_RGB2LAB).reshape(3).astype(np.float32)


def _instances(
    cls_map: np.ndarray, cls: int, peaks, cfg: TokenConfig
) -> list[tuple[np.ndarray, np.ndarray, tuple, float]]:
    """-> [(ys, xs, (u, v) px, score)] instances of one class: each one's pixels in row-major order."""
    pix = cls_map == cls
    if not pix.any():
        return []
    ys, xs = np.nonzero(pix)
    out = []
    assigned = np.zeros(len(ys), bool)
    if peaks:
        P = np.array([[p[0], p[1]] for p in peaks])
        d2 = (xs[:, None] - P[None, :, 0]) ** 2 + (ys[:, None] - P[None, :, 1]) ** 2  # [n_pix, n_peaks]
        near = d2.argmin(1)
        ok = d2[np.arange(len(ys)), near] <= cfg.assign_radius_px**2
        assigned = ok
        for k, (u, v, s) in enumerate(peaks):
            sel = ok & (near == k)
            if sel.sum() < cfg.min_area_px:
                continue
            out.append((ys[sel], xs[sel], (u, v), s))
    if len(ys) - int(assigned.sum()) >= 2 * cfg.min_area_px:
        rest = np.zeros(pix.shape, np.uint8)
        rest[ys[~assigned], xs[~assigned]] = 1
        n, lab, stats, cents = cv2.connectedComponentsWithStats(rest, connectivity=8)
        for i in range(1, n):
            if stats[i, cv2.CC_STAT_AREA] >= 2 * cfg.min_area_px:
                cy, cx = np.nonzero(lab == i)
                out.append((cy, cx, (float(cents[i, 0]), float(cents[i, 1])), 0.0))
    return out


def _at(hm: np.ndarray, u: float, v: float, stride: int) -> float:
    """max of a heatmap [h, w] in the 3x3 cells around input pixel (u, v)"""
    h, w = hm.shape
    x, y = int(round((u - (stride - 1) / 2) / stride)), int(round((v - (stride - 1) / 2) / stride))
    x, y = min(max(x, 0), w - 1), min(max(y, 0), h - 1)
    return float(hm[max(0, y - 1) : y + 2, max(0, x - 1) : x + 2].max())


def frame_tokens(
    rgb: np.ndarray,
    probs: np.ndarray,
    heat: np.ndarray,
    stride: int,
    cfg: TokenConfig,
    depth: np.ndarray | None = None,
    camera: PinholeCamera | None = None,
    keep_masks: bool = True,
) -> FrameTokens:
    """rgb uint8 [S, S, 3]; probs float [4, S, S]; heat float [4, S/s, S/s]; depth float [S, S] m (optional);
    camera: the calibrated camera at S x S (optional) -> FrameTokens."""
    S = rgb.shape[0]
    cls_map = probs.argmax(0)
    objects: list[ObjectToken] = []
    for cls, ch in ((SOLID, 1), (FLAT, 2)):
        peaks = heatmap_peaks(heat[ch], cfg.peak_threshold, stride)
        for ys, xs, (u, v), score in _instances(cls_map, cls, peaks, cfg):
            ext = np.array([(xs.max() - xs.min() + 1) / S, (ys.max() - ys.min() + 1) / S], np.float32)
            p = None
            if camera is not None:
                p = _position(np.array([u, v]), ys, xs, cls == SOLID, depth, camera, cfg)
            m = None
            if keep_masks:
                m = np.zeros(cls_map.shape, bool)
                m[ys, xs] = True
            objects.append(
                ObjectToken(
                    np.array([u / (S - 1), v / (S - 1)], np.float32),
                    float(len(ys)) / (S * S),
                    ext,
                    _lab_pixels(rgb, ys, xs),
                    cls == SOLID,
                    score,
                    p,
                    _at(heat[3], u, v, stride),
                    m,
                )
            )
    eff = None
    em = cls_map == EFFECTOR
    if em.sum() >= cfg.min_effector_px:
        peaks = heatmap_peaks(heat[0], cfg.tip_threshold, stride)
        if peaks:
            u, v, score = peaks[0]
        else:
            ys, xs = np.nonzero(em)
            i = int(ys.argmax())
            u, v, score = float(xs[i]), float(ys[i]), 0.0
        p = None
        if depth is not None and camera is not None:
            r = 4
            ui, vi = int(round(u)), int(round(v))
            win = em[max(0, vi - r) : vi + r + 1, max(0, ui - r) : ui + r + 1]
            d = depth[max(0, vi - r) : vi + r + 1, max(0, ui - r) : ui + r + 1][win] if win.any() else np.zeros(0)
            d = d[np.isfinite(d) & (d > 0)]
            if len(d):
                p = camera.backproject_depth(np.array([u, v]), float(np.median(d)))
        eff = EffectorToken(
            np.array([u / (S - 1), v / (S - 1)], np.float32),
            float(em.sum()) / (S * S),
            score,
            p,
            em if keep_masks else None,
        )
    return FrameTokens(objects, eff, S)


def _position(
    uv: np.ndarray, ys: np.ndarray, xs: np.ndarray, solid: bool, depth, camera: PinholeCamera, cfg: TokenConfig
):
    """(3,) position in panda_link0 of the object whose mask is the pixels (ys, xs)."""
    if not solid:
        return camera.intersect_plane_z(uv, cfg.table_z)
    if depth is not None:
        near = (xs - uv[0]) ** 2 + (ys - uv[1]) ** 2 <= 4.0
        d = depth[ys[near], xs[near]] if near.any() else depth[ys, xs]
        d = d[np.isfinite(d) & (d > 0)]
        if len(d):
            surface = camera.backproject_depth(uv, float(np.median(d)))
            return surface + camera.ray(uv) * cfg.solid_depth_offset_m
    return camera.intersect_plane_z(uv, cfg.table_z + cfg.solid_centre_height_m)


class PerceptionBase:
    """What every perception front end shares: ``infer(frames) -> (resized, probs, heatmaps)`` (subclasses) and
    ``tokens(rgb, depth=None, camera=None) -> FrameTokens``. Frames of any size are resized to ``size`` (the camera
    is rescaled to match); depth is resized with nearest-neighbour."""

    config: SegmenterConfig
    token_config: TokenConfig

    @property
    def size(self) -> int:
        return self.config.image_size

    def resize(self, rgb: np.ndarray) -> np.ndarray:
        S = self.size
        if rgb.shape[0] == S and rgb.shape[1] == S:
            return rgb
        return cv2.resize(rgb, (S, S), interpolation=cv2.INTER_AREA)

    def infer(self, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        raise NotImplementedError

    def tokens(
        self,
        rgb: np.ndarray,
        depth: np.ndarray | None = None,
        camera: PinholeCamera | None = None,
        keep_masks: bool = True,
    ) -> FrameTokens:
        x, probs, heat = self.infer(rgb[None])
        S = self.size
        if depth is not None and depth.shape != (S, S):
            depth = cv2.resize(depth, (S, S), interpolation=cv2.INTER_NEAREST)
        if camera is not None and (camera.width, camera.height) != (S, S):
            camera = camera.resized(S, S)
        return frame_tokens(
            x[0], probs[0], heat[0], self.config.output_stride, self.token_config, depth, camera, keep_masks
        )


class Perception(PerceptionBase):
    """The learned segmenter + token extraction (``Perception.load(checkpoint_dir)``)."""

    def __init__(self, model, token_config: TokenConfig | None = None):
        self.model = model.eval()
        self.config: SegmenterConfig = model.config
        self.token_config = token_config or TokenConfig()

    @classmethod
    def load(cls, path: str | Path, token_config: TokenConfig | None = None) -> "Perception":
        from models.checkpoint import CheckpointError, load_checkpoint, load_into
        from models.perception.segmenter import TinyUNet

        state, cfg_dict, meta = load_checkpoint(path)
        if meta.get("kind") != "segmenter":
            raise CheckpointError(f"{path}: not a segmenter checkpoint (kind {meta.get('kind')!r})")
        model = TinyUNet(SegmenterConfig.from_dict(cfg_dict))
        load_into(model, state, str(path))
        p = cls(model, token_config)
        p.meta = meta
        return p

    def infer(self, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """uint8 [B, H, W, 3] -> (resized frames [B, S, S, 3], probs [B, 4, S, S], heatmaps [B, 4, S/s, S/s])."""
        x = np.stack([self.resize(f) for f in frames])
        probs, heat = self.model.predict(x)
        return x, probs.numpy(), heat.numpy()
