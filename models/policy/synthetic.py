"""Synthetic expert-agent pairs for the policy: the demo's motion class determines the agent's action chunk.

Expert: a red square moving in one of ``num_classes`` directions over T frames. Agent (another "embodiment"):
a blue disc at a random start, moved along the same direction by ``progress``; its wrist view is a zoomed crop
around the disc. Proprio = joint configuration ``q(progress) = q_start + progress * D_c`` (q_start random per
sample, D_c a fixed joint-space direction of class c); the action chunk continues along D_c. The class can be
read neither from the agent's single frame (random start) nor from its proprio (random q_start), so the chunk
direction is only predictable from the demo: a one-shot imitation problem in miniature.
Latent codes (demo and agent) are a class-dependent pattern of l_z codes in [0, K).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

# a comfortable Franka configuration (7 joints) + finger position; synthetic data only
_Q0 = np.array([0.0, -0.785398, 0.0, -2.356194, 0.0, 1.570796, 0.785398, 0.02], dtype=np.float32)
_DIRS = np.array([[1, 0], [-1, 0], [0, 1], [0, -1], [1, 1], [-1, -1], [1, -1], [-1, 1]], dtype=np.float32)


@dataclass
class SyntheticConfig:
    num_samples: int = 256  # dataset length (samples are generated deterministically from the index)
    num_classes: int = 4  # motion classes (directions), at most 8
    img_size: int = 64  # frame height = width in pixels
    demo_frames: int = 8  # T
    frames_per_latent: int = 2  # H: the demo has T // H latent actions
    chunk_size: int = 8  # k
    codebook_size: int = 16  # K
    num_latent_tokens: int = 4  # l_z
    step: float = 0.05  # progress advanced by one action step
    instruction: str = ""  # the same for every sample ("" = none): the demo, not the text, names the task
    seed: int = 0  # base seed

    def __post_init__(self):
        if not 1 <= self.num_classes <= len(_DIRS):
            raise ValueError(f"num_classes must be in 1..{len(_DIRS)}, got {self.num_classes}")
        if self.demo_frames < self.frames_per_latent or self.frames_per_latent < 1:
            raise ValueError(
                f"need demo_frames >= frames_per_latent >= 1, got {self.demo_frames}, {self.frames_per_latent}"
            )
        if self.img_size < 32:
            raise ValueError(f"img_size must be >= 32, got {self.img_size}")
        if self.num_samples < 1:
            raise ValueError(f"num_samples must be >= 1, got {self.num_samples}")


def class_codes(c: int, cfg: SyntheticConfig) -> np.ndarray:
    return (c * cfg.num_latent_tokens + np.arange(cfg.num_latent_tokens) * 3 + c) % cfg.codebook_size


def joint_direction(c: int) -> np.ndarray:
    g = np.random.default_rng(1000 + c)
    d = g.normal(size=8).astype(np.float32)
    d[7] = 0.02 * np.sign(d[7])  # gripper moves a little
    return d / np.linalg.norm(d[:7]) * 0.8


def _canvas(size: int, rng: np.random.Generator) -> np.ndarray:
    base = rng.integers(60, 110, size=3)
    img = np.empty((size, size, 3), dtype=np.float32)
    img[:] = base
    return img


def _square(img: np.ndarray, cx: float, cy: float, half: int, color) -> None:
    s = img.shape[0]
    x0, x1 = int(np.clip(cx - half, 0, s)), int(np.clip(cx + half, 0, s))
    y0, y1 = int(np.clip(cy - half, 0, s)), int(np.clip(cy + half, 0, s))
    img[y0:y1, x0:x1] = color


def _disc(img: np.ndarray, cx: float, cy: float, r: float, color) -> None:
    s = img.shape[0]
    yy, xx = np.mgrid[0:s, 0:s]
    img[(xx - cx) ** 2 + (yy - cy) ** 2 <= r * r] = color


class SyntheticPairs(torch.utils.data.Dataset):
    def __init__(self, cfg: SyntheticConfig | None = None):
        self.cfg = cfg or SyntheticConfig()

    def __len__(self) -> int:
        return self.cfg.num_samples

    def __getitem__(self, idx: int) -> dict:
        cfg, s = self.cfg, self.cfg.img_size
        rng = np.random.default_rng([cfg.seed, idx])
        c = int(rng.integers(cfg.num_classes))
        d = _DIRS[c] / np.linalg.norm(_DIRS[c])
        span = 0.45 * s
        # ---- expert demo: red square moving along d
        start = s / 2 - d * span / 2 + rng.uniform(-4, 4, size=2)
        bg = _canvas(s, rng)
        demo = np.empty((cfg.demo_frames, s, s, 3), dtype=np.uint8)
        for t in range(cfg.demo_frames):
            img = bg.copy()
            p = start + d * span * t / max(1, cfg.demo_frames - 1)
            _square(img, p[0], p[1], max(3, s // 12), (220, 40, 40))
            demo[t] = img.astype(np.uint8)
        n_lat = cfg.demo_frames // cfg.frames_per_latent
        codes = class_codes(c, cfg)
        # ---- agent: blue disc at a random start, moved by progress along d
        prog = float(rng.uniform(0.0, 1.0 - cfg.step * cfg.chunk_size))
        a0 = rng.uniform(0.3 * s, 0.7 * s, size=2) - d * span * 0.3
        pa = a0 + d * span * 0.6 * prog
        bg_a = _canvas(s, rng)
        av, nxt = bg_a.copy(), bg_a.copy()
        _disc(av, pa[0], pa[1], max(3, s // 10), (40, 60, 220))
        pn = a0 + d * span * 0.6 * (prog + cfg.step)  # the next frame (future-flow target)
        _disc(nxt, pn[0], pn[1], max(3, s // 10), (40, 60, 220))
        wr = _canvas(s, rng)  # wrist view: the disc seen close up, offset by where it is in the scene
        _disc(wr, s / 2 + (pa[0] - s / 2) * 0.3, s / 2 + (pa[1] - s / 2) * 0.3, s / 4, (40, 60, 220))
        D = joint_direction(c)
        q_start = _Q0 + np.r_[rng.normal(scale=0.3, size=7), 0.0].astype(np.float32)  # hides the class in proprio
        q = q_start + prog * D
        steps = prog + cfg.step * np.arange(1, cfg.chunk_size + 1, dtype=np.float32)
        actions = q_start[None] + steps[:, None] * D[None]
        return {
            "demo_frames": demo,
            "demo_latents": np.tile(codes[None], (n_lat, 1)).astype(np.int64),
            "agent_agentview": av.astype(np.uint8),
            "agent_wrist": wr.astype(np.uint8),
            "agent_next_agentview": nxt.astype(np.uint8),
            "proprio": q.astype(np.float32),
            "agent_latents": codes.astype(np.int64),
            "actions": actions.astype(np.float32),
            "instruction": cfg.instruction,
            "progress": np.float32(prog),
            "motion_class": c,
        }
