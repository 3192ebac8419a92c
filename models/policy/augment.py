"""Training-time image augmentation for the policy (DrQ / robomimic-style random shift).

``random_shift`` pads an image batch by ``pad`` pixels (edge replicate) and crops it back at a random offset per
sample, i.e. translates each image by up to +-pad pixels. A demo video [B, T, C, H, W] is shifted by one offset per
sample for all its frames, so the motion between frames is unchanged. ``augment_inputs`` applies it to the
agentview, the wrist view (independent offsets) and the demo of a ``PolicyInputs``.

Why: with a fixed agentview camera and a few hundred layouts per task, a small model can memorise absolute pixel
positions; shifting arm and objects together keeps their relative offset, which is what the action depends on.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def random_shift(x: torch.Tensor, pad: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """x: [B, C, H, W] or [B, T, C, H, W] float -> same shape, each sample translated by up to +-pad px."""
    if pad <= 0:
        return x
    if x.ndim not in (4, 5):
        raise ValueError(f"random_shift wants [B, C, H, W] or [B, T, C, H, W], got shape {tuple(x.shape)}")
    B, C, H, W = x.shape[0], *x.shape[-3:]
    padded = F.pad(x.reshape(-1, C, H, W), (pad, pad, pad, pad), mode="replicate")  # [B*T, C, H+2p, W+2p]
    padded = padded.reshape(*x.shape[:-2], H + 2 * pad, W + 2 * pad)
    off = torch.randint(0, 2 * pad + 1, (B, 2), generator=generator).tolist()  # [B, (dy, dx)]: one per video
    return torch.stack([padded[b, ..., dy : dy + H, dx : dx + W] for b, (dy, dx) in enumerate(off)])


def augment_inputs(inp, pad: int, generator: torch.Generator | None = None):
    """Random-shift the agentview, wrist and demo images of a ``PolicyInputs`` in place; returns it."""
    if pad <= 0:
        return inp
    inp.agentview = random_shift(inp.agentview, pad, generator)
    inp.wrist = random_shift(inp.wrist, pad, generator)
    if inp.demo is not None:
        inp.demo = random_shift(inp.demo, pad, generator)
    return inp
