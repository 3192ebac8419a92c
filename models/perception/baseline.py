"""An HSV colour-threshold "segmenter": the bench's baseline row, never the default perception.

Saturated pixels are objects (a component larger than ``flat_area_px`` at 128 px is a flat target), bright
unsaturated pixels are the effector (the arms and the hand are white / grey), the rest is background. It gives
the same outputs as the learned segmenter (one-hot class probabilities, empty heatmaps: instances then come from
connected components and the tip from the mask's lowest pixel), so the token and flow code is shared. Contact:
an object component within 2 px of the effector mask gets a touch peak.
"""

from __future__ import annotations

import cv2
import numpy as np

from models.perception.config import CLASSES, HEATMAPS, SegmenterConfig, TokenConfig
from models.perception.tokens import PerceptionBase


class HSVPerception(PerceptionBase):
    def __init__(
        self,
        image_size: int = 128,
        sat_min: int = 110,
        val_min: int = 50,
        effector_sat_max: int = 40,
        effector_val_min: int = 150,
        flat_area_px: float = 60.0,
        token_config: TokenConfig | None = None,
    ):
        self.config = SegmenterConfig(image_size=image_size)
        self.token_config = token_config or TokenConfig()
        self.sat_min, self.val_min = sat_min, val_min
        self.eff_sat_max, self.eff_val_min = effector_sat_max, effector_val_min
        self.flat_area_px = flat_area_px * (image_size / 128) ** 2

    def classes(self, rgb: np.ndarray) -> np.ndarray:
        """uint8 [S, S, 3] -> class ids [S, S]"""
        hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
        s, v = hsv[..., 1], hsv[..., 2]
        out = np.zeros(rgb.shape[:2], np.int64)
        obj = (s >= self.sat_min) & (v >= self.val_min)
        n, lab, stats, _ = cv2.connectedComponentsWithStats(obj.astype(np.uint8), connectivity=8)
        for i in range(1, n):
            out[lab == i] = (
                CLASSES.index("flat") if stats[i, cv2.CC_STAT_AREA] > self.flat_area_px else CLASSES.index("solid")
            )
        out[(s <= self.eff_sat_max) & (v >= self.eff_val_min)] = CLASSES.index("effector")
        return out

    def infer(self, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        x = np.stack([self.resize(f) for f in frames])
        S, st = self.size, self.config.output_stride
        probs = np.zeros((len(x), len(CLASSES), S, S), np.float32)
        heat = np.zeros((len(x), len(HEATMAPS), S // st, S // st), np.float32)
        eff = CLASSES.index("effector")
        for i, f in enumerate(x):
            c = self.classes(f)
            for k in range(len(CLASSES)):
                probs[i, k] = c == k
            grown = cv2.dilate((c == eff).astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
            n, lab, _, cents = cv2.connectedComponentsWithStats(((c != eff) & (c != 0)).astype(np.uint8))
            for j in range(1, n):
                if (grown & (lab == j)).any():
                    u, v = cents[j]
                    heat[i, 3, min(S // st - 1, int(v // st)), min(S // st - 1, int(u // st))] = 1.0
        return x, probs, heat
