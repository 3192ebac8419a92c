"""Semantic entity grounding (ViSA-Flow 3.2, step 1): boolean masks of the manipulator and task objects.

Pluggable mask sources, all ``mask(frame uint8 [H, W, 3], seg=None) -> bool [H, W]``:

- ``SegmentationMaskSource``: ground truth in sim. Takes the per-pixel segmentation id image rendered by MuJoCo
  (the sim's ``render_segmentation``) and the ids of the manipulator and task-object geoms/bodies.
- ``SaliencyMaskSource``: weight-free fallback for real videos (OpenCV only).
- ``SamMaskSource``: Segment Anything, only from a local checkpoint the user gives (optional dependency).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable, Protocol

import cv2
import numpy as np


class MaskSource(Protocol):
    def mask(self, frame: np.ndarray, seg: np.ndarray | None = None) -> np.ndarray:
        """frame uint8 [H, W, 3] (RGB), optional id image int [H, W] -> bool [H, W]"""
        ...


def check_frame(frame: np.ndarray) -> np.ndarray:
    if not isinstance(frame, np.ndarray) or frame.ndim != 3 or frame.shape[2] != 3:
        raise ValueError(f"frame must be a numpy array [H, W, 3], got {getattr(frame, 'shape', type(frame))}")
    if frame.dtype != np.uint8:
        raise ValueError(f"frame must be uint8, got {frame.dtype}")
    return frame


class SegmentationMaskSource:
    """Mask = pixels whose segmentation id is in ``ids`` (manipulator + task objects).

    ``seg`` may be [H, W] ids, or MuJoCo's [H, W, 2] (object id, object type) segmentation render, of which channel 0
    is used. ``dilate`` grows the mask by that many pixels (covers edges the tracker needs).
    """

    def __init__(self, ids: Iterable[int], dilate: int = 0):
        self.ids = np.asarray(sorted(set(int(i) for i in ids)), dtype=np.int64)
        if self.ids.size == 0:
            raise ValueError("SegmentationMaskSource needs at least one id (manipulator / task objects)")
        if dilate < 0:
            raise ValueError(f"dilate={dilate!r} must be >= 0")
        self.dilate = dilate

    def mask(self, frame: np.ndarray | None = None, seg: np.ndarray | None = None) -> np.ndarray:
        if seg is None:
            raise ValueError("SegmentationMaskSource needs the segmentation id image (seg=...)")
        seg = np.asarray(seg)
        if seg.ndim == 3:
            seg = seg[..., 0]
        if seg.ndim != 2:
            raise ValueError(f"segmentation image must be [H, W] or [H, W, 2], got {seg.shape}")
        m = np.isin(seg, self.ids)
        if self.dilate:
            k = np.ones((2 * self.dilate + 1,) * 2, np.uint8)
            m = cv2.dilate(m.astype(np.uint8), k) > 0
        return m


class SaliencyMaskSource:
    """Weight-free mask for real videos: colour saliency OR frame-difference motion saliency, then morphology.

    - Colour saliency: per-pixel distance in Lab space from the frame's median colour (a frequency-tuned-style
      contrast map, blurred), thresholded at ``colour_quantile``.
    - Motion saliency: |gray_t - gray_{t-1}| (after blur) > ``motion_thresh``; needs the previous frame, so the first
      frame of a video uses colour only. Streaming: the source remembers the last frame it saw (``reset()`` between
      videos).
    - Cleanup: open (remove specks) then close (fill holes) with an elliptical kernel, keep the ``max_components``
      largest connected components.

    Limits (documented on purpose): it finds "what stands out or moves", not "the hand and the object named in the
    instruction". It fails on colourful clutter (salient distractors), on camera motion (everything moves), on
    manipulators that match the background colour, and on static task objects of background-like colour. Use the
    segmentation source in sim and SAM when a checkpoint is available.
    """

    needs_every_frame = True  # motion saliency needs every frame (the preprocessor calls it at each step)

    def __init__(
        self,
        colour_quantile: float = 0.9,
        motion_thresh: float = 12.0,
        kernel: int = 5,
        max_components: int = 3,
        use_colour: bool = True,
        use_motion: bool = True,
    ):
        if not 0.0 < colour_quantile < 1.0:
            raise ValueError(f"colour_quantile={colour_quantile!r} must be in (0, 1)")
        if kernel < 1 or max_components < 1:
            raise ValueError(f"kernel={kernel!r} and max_components={max_components!r} must be >= 1")
        if not (use_colour or use_motion):
            raise ValueError("SaliencyMaskSource needs use_colour or use_motion")
        self.colour_quantile, self.motion_thresh = colour_quantile, motion_thresh
        self.kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (kernel, kernel))
        self.max_components, self.use_colour, self.use_motion = max_components, use_colour, use_motion
        self._prev_gray: np.ndarray | None = None

    def reset(self) -> None:
        self._prev_gray = None

    def colour_saliency(self, frame: np.ndarray) -> np.ndarray:
        lab = cv2.cvtColor(cv2.GaussianBlur(frame, (5, 5), 0), cv2.COLOR_RGB2LAB).astype(np.float32)
        dist = np.linalg.norm(lab - np.median(lab.reshape(-1, 3), axis=0), axis=-1)  # [H, W]
        return dist > np.quantile(dist, self.colour_quantile)

    def motion_saliency(self, gray: np.ndarray) -> np.ndarray | None:
        if self._prev_gray is None or self._prev_gray.shape != gray.shape:
            return None
        return cv2.absdiff(gray, self._prev_gray) > self.motion_thresh

    def cleanup(self, m: np.ndarray) -> np.ndarray:
        m = cv2.morphologyEx(m.astype(np.uint8), cv2.MORPH_OPEN, self.kernel)
        m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, self.kernel)
        n, labels, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
        if n <= 1:
            return m > 0
        keep = 1 + np.argsort(stats[1:, cv2.CC_STAT_AREA])[::-1][: self.max_components]
        return np.isin(labels, keep)

    def mask(self, frame: np.ndarray, seg: np.ndarray | None = None) -> np.ndarray:
        check_frame(frame)
        gray = cv2.GaussianBlur(cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY), (5, 5), 0)
        m = np.zeros(frame.shape[:2], dtype=bool)
        if self.use_colour:
            m |= self.colour_saliency(frame)
        if self.use_motion:
            mo = self.motion_saliency(gray)
            if mo is not None:
                m |= mo
        self._prev_gray = gray
        return self.cleanup(m)


class SamMaskSource:
    """Segment Anything from a LOCAL checkpoint (optional ``segment_anything`` package; nothing is downloaded).

    ``points``: prompt pixels (x, y) on the manipulator / objects (e.g. from the sim or a user click); without points
    the automatic mask generator is used and the ``max_masks`` largest masks are merged.
    """

    def __init__(
        self,
        checkpoint: str | os.PathLike,
        model_type: str = "vit_b",
        device: str = "cpu",
        points: Iterable[tuple[float, float]] | None = None,
        max_masks: int = 3,
    ):
        path = Path(checkpoint)
        if not path.is_file():
            raise FileNotFoundError(f"SAM checkpoint {path} not found (give a local file; nothing is downloaded)")
        try:
            from segment_anything import SamAutomaticMaskGenerator, SamPredictor, sam_model_registry
        except ImportError as exc:
            raise ImportError(
                "SamMaskSource needs the optional package 'segment_anything' "
                "(pip install segment-anything); "
                "or use SegmentationMaskSource / SaliencyMaskSource"
            ) from exc
        if model_type not in sam_model_registry:
            raise ValueError(f"model_type={model_type!r} not in {sorted(sam_model_registry)}")
        sam = sam_model_registry[model_type](checkpoint=str(path)).to(device)
        self.points = None if points is None else np.asarray(list(points), dtype=np.float32).reshape(-1, 2)
        self.max_masks = max_masks
        self._predictor = SamPredictor(sam) if self.points is not None else None
        self._auto = SamAutomaticMaskGenerator(sam) if self.points is None else None

    def mask(self, frame: np.ndarray, seg: np.ndarray | None = None) -> np.ndarray:
        check_frame(frame)
        if self._predictor is not None:
            self._predictor.set_image(frame)
            out = np.zeros(frame.shape[:2], dtype=bool)
            for p in self.points:
                masks, scores, _ = self._predictor.predict(
                    point_coords=p[None], point_labels=np.ones(1), multimask_output=True
                )
                out |= masks[int(np.argmax(scores))]
            return out
        anns = sorted(self._auto.generate(frame), key=lambda a: a["area"], reverse=True)[: self.max_masks]
        out = np.zeros(frame.shape[:2], dtype=bool)
        for a in anns:
            out |= a["segmentation"]
        return out
