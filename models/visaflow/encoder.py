"""ViSA-Flow encoder phi (ViSA-Flow 3.2, Eq. 2): z_t = phi(o_t * (1 + alpha M_t)).

phi is ``models.vit.ViT`` (pre-trained with the MAE objective by ``vivla train mae``), or a frozen local DINOv2.
``encode(frames [B,3,H,W] in [0,1], amp_mask [B,1,H,W] or None) -> tokens [B, N, D]``; ``pool(tokens) -> z [B, D]``.
With ``amp_mask=None`` the frames are taken as already amplified (by ``ViSAFlowPreprocessor``) or as plain frames.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, field, fields
from typing import Any

import numpy as np
import torch
import torch.nn as nn

from models.checkpoint import CheckpointError, load_checkpoint, load_into, save_checkpoint
from models.vit import ViT, ViTConfig

MODEL_KIND = "visaflow_encoder"
PRETRAINED_KINDS = ("none", "mae", "dinov2")


@dataclass
class ViSAFlowConfig:
    # phi
    vit: ViTConfig = field(default_factory=lambda: ViTConfig(img_size=128, patch_size=16, dim=128, depth=4, heads=4))
    radius: float = 4.0  # r of Eq. 1, pixels at the preprocessed frame's resolution
    alpha: float = 1.0  # amplification factor of Eq. 2
    renormalise: bool = True  # divide amplified frames by (1 + alpha) to stay in [0, 1] (False: clip)
    track_stride: int = 4  # grid stride (px) of the points seeded inside the masks
    fb_threshold: float = 1.0  # max forward-backward round-trip error (px) of a kept point
    reseed_fraction: float = 0.5  # re-seed from the mask when fewer than this fraction of seeded points survive
    lk_win_size: int = 15  # Lucas-Kanade window side (px)
    lk_max_level: int = 3  # Lucas-Kanade pyramid levels
    max_points: int = 1024  # at most this many tracked points per frame
    mask_ratio: float = 0.75  # MAE masking ratio for pre-training
    mae_decoder_dim: int = 64  # MAE decoder width (pre-training only)
    mae_decoder_depth: int = 2  # MAE decoder blocks (pre-training only)
    pretrained_kind: str = "none"  # "none", "mae" (safetensors file/dir of ViT or MAE weights), "dinov2" (local dir)
    pretrained_path: str | None = None  # local path of the pretrained weights; never downloaded

    def __post_init__(self):
        if isinstance(self.vit, dict):
            self.vit = ViTConfig(**self.vit)

        def bad(name, why):
            raise ValueError(f"ViSAFlowConfig.{name}={getattr(self, name)!r}: {why}")

        if self.radius < 0:
            bad("radius", "must be >= 0")
        if self.alpha < 0:
            bad("alpha", "must be >= 0")
        if self.track_stride < 1:
            bad("track_stride", "must be >= 1")
        if self.fb_threshold <= 0:
            bad("fb_threshold", "must be > 0")
        if not 0.0 <= self.reseed_fraction <= 1.0:
            bad("reseed_fraction", "must be in [0, 1]")
        if self.lk_win_size < 3 or self.lk_max_level < 0 or self.max_points < 1:
            bad(
                "lk_win_size",
                f"need lk_win_size >= 3, lk_max_level >= 0, max_points >= 1 "
                f"(got {self.lk_max_level}, {self.max_points})",
            )
        if not 0.0 <= self.mask_ratio < 1.0:
            bad("mask_ratio", "must be in [0, 1)")
        if self.pretrained_kind not in PRETRAINED_KINDS:
            bad("pretrained_kind", f"must be one of {PRETRAINED_KINDS}")
        if self.pretrained_kind != "none" and not self.pretrained_path:
            bad("pretrained_path", f"pretrained_kind={self.pretrained_kind!r} needs a local path")

    @classmethod
    def tiny(cls, **overrides) -> "ViSAFlowConfig":
        """CPU preset: 64 px, patch 8, width 64, 2 blocks."""
        return cls(
            **{"vit": ViTConfig(img_size=64, patch_size=8, dim=64, depth=2, heads=4), "radius": 3.0, **overrides}
        )

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ViSAFlowConfig":
        unknown = sorted(set(d) - {f.name for f in fields(cls)})
        if unknown:
            raise ValueError(f"ViSAFlowConfig: unknown keys {unknown}")
        return cls(**d)


class ViSAFlowEncoder(nn.Module):
    def __init__(self, cfg: ViSAFlowConfig):
        super().__init__()
        self.cfg = cfg
        self.dino = None
        if cfg.pretrained_kind == "dinov2":
            from models.pretrained import DinoV2Features

            self.dino = DinoV2Features(cfg.pretrained_path, cfg.vit.img_size)
            self.embed_dim = self.dino.hidden
        else:
            self.phi = ViT(cfg.vit)
            self.embed_dim = cfg.vit.dim
            if cfg.pretrained_kind == "mae":
                from models.pretrained import load_vit_safetensors

                load_vit_safetensors(self.phi, cfg.pretrained_path)

    # ------------------------------------------------------------ stages
    def stage_amplify(self, frames: torch.Tensor, amp_mask: torch.Tensor | None) -> torch.Tensor:
        """Eq. 2 in torch: [B,3,H,W] * (1 + alpha [B,1,H,W]) (renormalised or clipped as in amplify.py)."""
        if amp_mask is None:
            return frames
        if amp_mask.shape[0] != frames.shape[0] or amp_mask.shape[-2:] != frames.shape[-2:]:
            raise ValueError(f"amp_mask {tuple(amp_mask.shape)} does not match frames {tuple(frames.shape)}")
        out = frames * (1.0 + self.cfg.alpha * amp_mask.to(frames))
        return out / (1.0 + self.cfg.alpha) if self.cfg.renormalise else out.clamp(0.0, 1.0)

    def encode(self, frames: torch.Tensor, amp_mask: torch.Tensor | None = None) -> torch.Tensor:
        """frames float [B, 3, H, W] in [0, 1] (uint8 accepted), amp_mask [B, 1, H, W] or None -> tokens [B, N, D]"""
        if frames.dim() != 4 or frames.shape[1] != 3:
            raise ValueError(f"frames must be [B, 3, H, W], got {tuple(frames.shape)}")
        if frames.dtype == torch.uint8:
            frames = frames.float() / 255.0
        dev = next(self.parameters()).device
        x = self.stage_amplify(frames.to(dev), None if amp_mask is None else amp_mask.to(dev))
        if self.dino is not None:
            return self.dino(x)
        return self.phi.forward_features(x)

    @staticmethod
    def pool(tokens: torch.Tensor) -> torch.Tensor:
        """tokens [B, N, D] -> z [B, D] (mean over patches; the ViT has no CLS token)"""
        return tokens.mean(dim=1)

    def forward(self, frames: torch.Tensor, amp_mask: torch.Tensor | None = None) -> torch.Tensor:
        return self.pool(self.encode(frames, amp_mask))

    @torch.no_grad()
    def encode_numpy(self, amplified: np.ndarray, batch_size: int = 64) -> tuple[torch.Tensor, torch.Tensor]:
        """Preprocessed frames float32 [T, H, W, 3] -> (tokens [T, N, D], z [T, D]) on CPU."""
        x = torch.from_numpy(np.ascontiguousarray(amplified)).permute(0, 3, 1, 2)
        toks = torch.cat([self.encode(x[s : s + batch_size]).cpu() for s in range(0, len(x), batch_size)])
        return toks, self.pool(toks)

    # ------------------------------------------------------------ checkpoints
    def save(self, directory: str | os.PathLike, extra_meta: dict | None = None):
        return save_checkpoint(
            directory, self.state_dict(), self.cfg.to_dict(), {"kind": MODEL_KIND, **(extra_meta or {})}
        )

    @classmethod
    def load(cls, directory: str | os.PathLike, map_location: str | torch.device = "cpu") -> "ViSAFlowEncoder":
        state, cfg_dict, meta = load_checkpoint(directory)
        if meta.get("kind") != MODEL_KIND:
            raise CheckpointError(f"{directory} holds a {meta.get('kind')!r} checkpoint, not a {MODEL_KIND}")
        try:
            cfg = ViSAFlowConfig.from_dict({**cfg_dict, "pretrained_kind": cfg_dict.get("pretrained_kind", "none")})
        except (TypeError, ValueError) as exc:
            raise CheckpointError(f"{directory}: bad ViSA-Flow config: {exc}") from exc
        if cfg.pretrained_kind == "mae":  # weights come from the checkpoint itself
            cfg.pretrained_kind, cfg.pretrained_path = "none", None
        model = cls(cfg)
        load_into(model, state, where=str(directory))
        return model.to(map_location).eval()
