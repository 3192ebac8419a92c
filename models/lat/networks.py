"""LAT networks: patch features, spatial-temporal encoder, spatial decoder, local-global discriminator.

Decoder target: PIXELS of I_{t+H}. Reasons: (1) A3C re-encodes the generated frame I_g with the same encoder, and
the encoder's input is an image (own ViT or DINOv2), so a pixel output needs no second path; (2) the local-global
discriminator is defined on images (patch logits + Conv2D/pool global logits) and compares generated frames with
dataset images directly; (3) on CPU a small pixel ViT decoder is cheap, whereas predicting DINOv2 features would need
the DINOv2 forward on every target. The decoder predicts the residual I_{t+H} - I_t (head starts at zero, i.e. a copy
of I_t), so the latent action only has to carry what changed.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from models.lat.config import LATConfig
from models.vit import Block, ViT, ViTConfig, sincos_1d


def vit_config(cfg: LATConfig, depth: int) -> ViTConfig:
    return ViTConfig(
        img_size=cfg.img_size,
        patch_size=cfg.patch_size,
        in_chans=cfg.in_chans,
        dim=cfg.dim,
        depth=depth,
        heads=cfg.heads,
        mlp_ratio=cfg.mlp_ratio,
    )


class PatchFeatures(nn.Module):
    """frames [B, 3, H, W] in [0, 1] -> patch features [B, N, dim] (own ViT, or frozen DINOv2 + linear)."""

    def __init__(self, cfg: LATConfig):
        super().__init__()
        self.source = cfg.feature_source
        if cfg.feature_source == "dinov2":
            from models.pretrained import DinoV2Features

            self.dino = DinoV2Features(cfg.dinov2_path, cfg.img_size)
            if self.dino.patch_size != cfg.patch_size:
                raise ValueError(f"LATConfig.patch_size={cfg.patch_size} but DINOv2 uses {self.dino.patch_size}")
            self.proj = nn.Linear(self.dino.hidden, cfg.dim)
        else:
            self.vit = ViT(vit_config(cfg, cfg.feature_depth))

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        if self.source == "dinov2":
            return self.proj(self.dino(frames))  # [B, N, dim]
        return self.vit.forward_features(frames)  # [B, N, dim]


class STBlock(nn.Module):
    """Spatial attention within each frame, then causal temporal attention per token position. x: [B, T, S, D]."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float):
        super().__init__()
        self.spatial = Block(dim, heads, mlp_ratio)
        self.temporal = Block(dim, heads, mlp_ratio)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, T, S, D = x.shape
        x = self.spatial(x.reshape(B * T, S, D)).reshape(B, T, S, D)
        causal = torch.ones(T, T, dtype=torch.bool, device=x.device).tril()  # frame t sees frames <= t
        x = x.transpose(1, 2).reshape(B * S, T, D)
        x = self.temporal(x, attn_mask=causal)
        return x.reshape(B, S, T, D).transpose(1, 2)


class LatentActionEncoder(nn.Module):
    """E: (I_t, I_{t+H}) [B, 3, H, W] each -> continuous latent actions z_e [B, l_z, c_z].

    Stages: patch features f_t, f_{t+H} -> prepend l_z learnable latent tokens to each frame -> L ST blocks ->
    take the latent tokens of the last frame (causal temporal attention: they alone see both frames), optionally plus
    a max-pool readout of the last frame's patch tokens (``maxpool_readout``) -> linear to c_z.
    """

    def __init__(self, cfg: LATConfig):
        super().__init__()
        self.lz = cfg.num_latent_tokens
        self.features = PatchFeatures(cfg)
        self.latent_tokens = nn.Parameter(torch.randn(1, 1, cfg.num_latent_tokens, cfg.dim) * 0.02)
        self.register_buffer("time_embed", sincos_1d(torch.arange(2), cfg.dim)[None, :, None, :], persistent=False)
        self.blocks = nn.ModuleList(STBlock(cfg.dim, cfg.heads, cfg.mlp_ratio) for _ in range(cfg.st_depth))
        self.norm = nn.LayerNorm(cfg.dim)
        self.to_code = nn.Linear(cfg.dim, cfg.code_dim)
        self.pool_proj = nn.Linear(cfg.dim, cfg.num_latent_tokens * cfg.dim) if cfg.maxpool_readout else None

    def stage_features(self, frame_t: torch.Tensor, frame_th: torch.Tensor) -> torch.Tensor:
        B = frame_t.shape[0]
        f = self.features(torch.cat([frame_t, frame_th], 0))  # [2B, N, D]
        return f.reshape(2, B, *f.shape[1:]).transpose(0, 1)  # [B, 2, N, D]

    def forward(self, frame_t: torch.Tensor, frame_th: torch.Tensor) -> torch.Tensor:
        f = self.stage_features(frame_t, frame_th)  # [B, 2, N, D]
        B, T, N, D = f.shape
        x = torch.cat([self.latent_tokens.expand(B, T, -1, -1), f], dim=2) + self.time_embed  # [B, 2, l_z+N, D]
        for blk in self.blocks:
            x = blk(x)
        lat = x[:, -1, : self.lz]  # [B, l_z, D]
        if self.pool_proj is not None:  # max-pooled patch tokens of the last frame, one projection per latent token
            lat = lat + self.pool_proj(x[:, -1, self.lz :].max(1).values).view(B, self.lz, D)
        return self.to_code(self.norm(lat))  # [B, l_z, c_z]


class FrameDecoder(nn.Module):
    """D: (I_t [B, 3, H, W], z_q [B, l_z, c_z]) -> predicted I_{t+H} [B, 3, img, img] (pixels, see module doc).

    z_q enters twice: as l_z extra tokens of the spatial transformer and added (linear of all l_z tokens) to every
    patch token; the additive path gives every patch direct access to the action (much faster to learn on CPU).
    """

    def __init__(self, cfg: LATConfig):
        super().__init__()
        self.cfg = cfg
        self.vit = ViT(vit_config(cfg, cfg.decoder_depth))
        self.z_proj = nn.Linear(cfg.code_dim, cfg.dim)
        self.z_pos = nn.Parameter(torch.randn(1, cfg.num_latent_tokens, cfg.dim) * 0.02)
        self.z_add = nn.Linear(cfg.num_latent_tokens * cfg.code_dim, cfg.dim)  # z_q added to every patch token
        self.head = nn.Linear(cfg.dim, cfg.patch_size**2 * cfg.in_chans)
        if cfg.residual_decoder:
            nn.init.zeros_(self.head.weight)
            nn.init.zeros_(self.head.bias)

    def forward(self, frame_t: torch.Tensor, z_q: torch.Tensor) -> torch.Tensor:
        lz = z_q.shape[1]
        x = self.vit.embed(frame_t) + self.z_add(z_q.flatten(1))[:, None]  # [B, N, D]
        z = self.z_proj(z_q) + self.z_pos  # [B, l_z, D]
        h = self.vit.forward_blocks(torch.cat([z, x], 1))[:, lz:]  # [B, N, D]
        out = self.vit.unpatchify(self.head(h))  # [B, 3, img, img]
        if self.cfg.residual_decoder:
            out = out + resize(frame_t, self.cfg.img_size)
        return out


class LocalGlobalDiscriminator(nn.Module):
    """Psi: frames [B, 3, H, W] -> (patch logits sigma_l [B, N], global logits sigma_g [B] or None). Eq. 5.

    Spatial transformer -> patch features F_l -> MLP -> sigma_l; Conv2D over the F_l grid -> global average pool ->
    MLP -> sigma_g. In ``local`` mode only the patch logits exist.
    """

    def __init__(self, cfg: LATConfig):
        super().__init__()
        self.cfg = cfg
        self.vit = ViT(vit_config(cfg, cfg.disc_depth))
        d = cfg.dim
        self.patch_head = nn.Sequential(nn.Linear(d, d), nn.GELU(), nn.Linear(d, 1))
        self.use_global = cfg.discriminator_mode == "local_global"
        if self.use_global:
            self.conv = nn.Sequential(nn.Conv2d(d, d, 3, padding=1), nn.GELU())
            self.global_head = nn.Sequential(nn.Linear(d, d), nn.GELU(), nn.Linear(d, 1))

    def forward(self, frames: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        f = self.vit.forward_features(frames)  # [B, N, D]
        local = self.patch_head(f).squeeze(-1)  # [B, N]
        if not self.use_global:
            return local, None
        B, N, D = f.shape
        g = self.cfg.grid
        h = self.conv(f.transpose(1, 2).reshape(B, D, g, g)).mean(dim=(2, 3))  # [B, D]
        return local, self.global_head(h).squeeze(-1)  # [B]


def _bce_all(logits: tuple[torch.Tensor, torch.Tensor | None], target: float) -> torch.Tensor:
    total = 0.0
    for lg in logits:
        if lg is not None:
            total = total + F.binary_cross_entropy_with_logits(lg, torch.full_like(lg, target))
    return total


def discriminator_loss(disc: nn.Module, real: torch.Tensor, fake: torch.Tensor) -> torch.Tensor:
    """L^Psi_GAN = -log Psi(o) - log(1 - Psi(D(o,z))) at local and global levels (Eq. 6, standard GAN form)."""
    return _bce_all(disc(real), 1.0) + _bce_all(disc(fake.detach()), 0.0)


def generator_adversarial_loss(disc: nn.Module, fake: torch.Tensor) -> torch.Tensor:
    """L^D_GAN = -log Psi(D(o,z)) at local and global levels (non-saturating form of Eq. 6)."""
    return _bce_all(disc(fake), 1.0)


def resize(frames: torch.Tensor, size: int) -> torch.Tensor:
    if frames.shape[-1] == size and frames.shape[-2] == size:
        return frames
    return F.interpolate(frames, size=(size, size), mode="bilinear", align_corners=False)
