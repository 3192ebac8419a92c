"""Input stages: images -> ViT patch tokens -> (spatial masking) -> pooled frame tokens; demo temporal masking.

The vision encoder is a ``models.vit.ViT`` (ViSA-Flow's phi: flow amplification of the frames is preprocessing done
before this module, so raw or amplified frames enter the same way). Demo frames and both agent cameras share it.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from models.vit import ViT, sincos_1d

from .config import ViVLAConfig
from .heads import AttentionPool


def keep_indices(B: int, N: int, ratio: float, device, generator: torch.Generator | None = None) -> torch.Tensor:
    """Random subset of round(N * (1 - ratio)) (>= 1) of N positions per row, sorted: [B, N_keep] long."""
    n_keep = max(1, int(round(N * (1.0 - ratio))))
    noise = torch.rand(B, N, generator=generator, device="cpu").to(device)
    return torch.sort(torch.argsort(noise, dim=1)[:, :n_keep], dim=1).values


class FrameEncoder(nn.Module):
    """[B, 3, H, W] in [0, 1] -> pooled frame tokens [B, P, D] (optionally dropping patch tokens first)."""

    def __init__(self, cfg: ViVLAConfig):
        super().__init__()
        self.vision = ViT(cfg.vision)
        self.pool = AttentionPool(cfg.vision.dim, cfg.dim, cfg.tokens_per_frame, cfg.heads)
        self.slot = nn.Parameter(torch.randn(cfg.tokens_per_frame, cfg.dim) * 0.02)  # which pooled token of a frame

    def patch_tokens(self, frames: torch.Tensor) -> torch.Tensor:
        return self.vision.forward_features(frames)  # [B, Np, Dv]

    def pool_tokens(self, tok: torch.Tensor) -> torch.Tensor:
        return self.pool(tok) + self.slot  # [B, Np, Dv] -> [B, P, D]

    def forward(
        self, frames: torch.Tensor, space_ratio: float = 0.0, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        tok = self.patch_tokens(frames)  # [B, Np, Dv]
        if space_ratio > 0:  # spatial masking on the encoder's output tokens (paper: after the vision encoder)
            idx = keep_indices(tok.shape[0], tok.shape[1], space_ratio, tok.device, generator)  # [B, Ns]
            tok = torch.gather(tok, 1, idx[..., None].expand(-1, -1, tok.shape[-1]))  # [B, Ns, Dv]
        return self.pool_tokens(tok)  # [B, P, D]


class DemoEncoder(nn.Module):
    """Demo video -> tokens with absolute time encodings of the kept frames (temporal-spatial masking).

    The FrameEncoder is passed in (shared with the agent cameras, registered once on the model).
    """

    def __init__(self, cfg: ViVLAConfig):
        super().__init__()
        self.cfg = cfg
        self.demo_type = nn.Parameter(torch.randn(cfg.dim) * 0.02)

    def forward(
        self,
        frames: FrameEncoder,
        demo: torch.Tensor,
        time: torch.Tensor,
        time_ratio: float = 0.0,
        space_ratio: float = 0.0,
        generator: torch.Generator | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """demo [B, T, 3, H, W], time [B, T] (original frame index) -> (tokens [B, Tk*P, D], kept time [B, Tk])"""
        B, T = demo.shape[:2]
        if time_ratio > 0:  # temporal masking: drop frames, keep the original time stamps of the kept ones
            idx = keep_indices(B, T, time_ratio, demo.device, generator)  # [B, Tk]
            demo = torch.gather(demo, 1, idx[:, :, None, None, None].expand(-1, -1, *demo.shape[2:]))
            time = torch.gather(time, 1, idx)
        Tk = demo.shape[1]
        tok = frames(demo.flatten(0, 1), space_ratio, generator)  # [B*Tk, P, D]
        tok = tok.view(B, Tk, -1, self.cfg.dim) + self.demo_type
        tok = tok + sincos_1d(time, self.cfg.dim)[:, :, None]  # absolute time encoding [B, Tk, 1, D]
        return tok.flatten(1, 2), time  # [B, Tk*P, D], [B, Tk]


class SpatialKeypoints(nn.Module):
    """A small conv net + spatial softmax (Levine et al. 2016; robomimic's visuomotor readout): [B, 3, H, W] ->
    K keypoint tokens [B, K, D], each from its feature map's expected (x, y) and its peak activation.

    A colour or shape detector is a few conv weights and its keypoint is where that thing is, so the position of an
    object reaches the backbone without a ViT first having to learn to localise it (what a small ViT trained from
    scratch on a CPU does slowly); pixel resolution (at most 32 px), not the patch grid.
    """

    def __init__(self, n_keypoints: int, dim: int, hidden: int = 16):
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(3, hidden, 3, padding=1),
            nn.ReLU(),  # local colour / edge features
            nn.Conv2d(hidden, hidden, 1),
            nn.ReLU(),
            nn.Conv2d(hidden, n_keypoints, 1),
        )  # one detector map per keypoint
        self.log_temperature = nn.Parameter(torch.zeros(()))
        self.embed = nn.Linear(3, dim)  # (x, y, peak) -> token
        self.kp_type = nn.Parameter(torch.randn(n_keypoints, dim) * 0.02)  # which keypoint

    def forward(self, img: torch.Tensor) -> torch.Tensor:
        if img.shape[-1] > 32:  # detectors at <= 32 px (the soft-argmax is sub-pixel; 4x less conv work at 64 px)
            img = F.adaptive_avg_pool2d(img, 32)
        f = self.net(img * 2.0 - 1.0)  # [B, K, h, w]
        B, K, H, W = f.shape
        logits = f.flatten(2) / self.log_temperature.exp()  # [B, K, HW]
        prob = logits.softmax(-1)
        ys = torch.linspace(-1.0, 1.0, H, device=img.device).repeat_interleave(W)  # [HW]
        xs = torch.linspace(-1.0, 1.0, W, device=img.device).repeat(H)
        xy = torch.stack([(prob * xs).sum(-1), (prob * ys).sum(-1)], -1)  # [B, K, 2]
        peak = torch.tanh(f.flatten(2).amax(-1, keepdim=True))  # [B, K, 1] is the feature present at all
        return self.embed(torch.cat([xy, peak], -1)) + self.kp_type  # [B, K, D]


class ObservationEncoder(nn.Module):
    """agentview + wrist frames (shared FrameEncoder) and normalised proprioception -> [B, 2P+1 (+Np) (+2K), D].

    With ``obs_patch_tokens`` the agentview's Np ViT patch tokens (they carry the ViT's position embedding) follow,
    projected to the backbone width: where things are in the scene reaches the backbone unpooled, as a VLA feeds
    all visual tokens of the current image to its LM. With ``obs_keypoints`` = K, K spatial-softmax keypoint tokens
    per camera follow (:class:`SpatialKeypoints`).
    """

    def __init__(self, cfg: ViVLAConfig):
        super().__init__()
        self.camera = nn.Parameter(torch.randn(2, cfg.dim) * 0.02)  # agentview, wrist
        self.proprio = nn.Sequential(nn.Linear(cfg.proprio_dim, cfg.dim), nn.GELU(), nn.Linear(cfg.dim, cfg.dim))
        self.use_proprio = cfg.use_proprio
        self.patch_proj = nn.Linear(cfg.vision.dim, cfg.dim) if cfg.obs_patch_tokens else None
        self.keypoints = SpatialKeypoints(cfg.obs_keypoints, cfg.dim) if cfg.obs_keypoints else None

    def forward(
        self, frames: FrameEncoder, agentview: torch.Tensor, wrist: torch.Tensor, proprio_n: torch.Tensor
    ) -> torch.Tensor:
        B = agentview.shape[0]
        tok = frames.patch_tokens(torch.cat([agentview, wrist], 0))  # [2B, Np, Dv]
        cams = frames.pool_tokens(tok).view(2, B, -1, self.camera.shape[1])  # [2, B, P, D]
        cams = cams + self.camera[:, None, None]
        if not self.use_proprio:  # a constant token: the joints are not an input (delta actions still use them)
            proprio_n = torch.zeros_like(proprio_n)
        parts = [cams[0], cams[1], self.proprio(proprio_n)[:, None]]  # [B, P, D], [B, P, D], [B, 1, D]
        if self.patch_proj is not None:
            parts.append(self.patch_proj(tok[:B]) + self.camera[0])  # [B, Np, D] agentview patches
        if self.keypoints is not None:  # the same detectors on both cameras: [B, 2K, D]
            kp = self.keypoints(torch.cat([agentview, wrist], 0)).view(2, B, -1, self.camera.shape[1])  # [2, B, K, D]
            parts += [kp[0] + self.camera[0], kp[1] + self.camera[1]]
        return torch.cat(parts, dim=1)  # [B, 2P+1 (+Np) (+2K), D]
