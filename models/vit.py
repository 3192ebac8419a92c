"""A small Vision Transformer and its masked-autoencoder pre-training (after MAE's ``models_mae.py``).

Shared by the ViSA-Flow encoder, the latent action tokenizer and the policy. Images are float tensors
in [0, 1], shape [B, 3, H, W]. Stages: ``patchify`` / ``unpatchify``, ``random_masking``,
``forward_encoder``, ``forward_decoder``, ``forward_loss``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F


@dataclass
class ViTConfig:
    img_size: int = 128  # input height = width in pixels
    patch_size: int = 16  # square patch side in pixels; img_size must be a multiple
    in_chans: int = 3  # input channels
    dim: int = 128  # token width
    depth: int = 4  # transformer blocks
    heads: int = 4  # attention heads; dim must be a multiple
    mlp_ratio: float = 4.0  # hidden width of the MLP = dim * mlp_ratio
    dropout: float = 0.0  # dropout in attention and MLP

    def __post_init__(self):
        if self.img_size % self.patch_size != 0:
            raise ValueError(f"img_size {self.img_size} is not a multiple of patch_size {self.patch_size}")
        if self.dim % self.heads != 0:
            raise ValueError(f"dim {self.dim} is not a multiple of heads {self.heads}")
        if self.depth < 1:
            raise ValueError(f"depth must be >= 1, got {self.depth}")

    @property
    def grid(self) -> int:
        return self.img_size // self.patch_size

    @property
    def num_patches(self) -> int:
        return self.grid * self.grid

    def to_dict(self) -> dict:
        return asdict(self)


def sincos_pos_embed(dim: int, grid: int) -> torch.Tensor:
    """Fixed 2-D sin-cos position embedding, [grid*grid, dim]."""
    assert dim % 4 == 0, dim
    y, x = torch.meshgrid(
        torch.arange(grid, dtype=torch.float32), torch.arange(grid, dtype=torch.float32), indexing="ij"
    )
    omega = 1.0 / (10000 ** (torch.arange(dim // 4, dtype=torch.float32) / (dim // 4)))
    out = []
    for coord in (y.flatten(), x.flatten()):
        ang = coord[:, None] * omega[None, :]
        out += [torch.sin(ang), torch.cos(ang)]
    return torch.cat(out, dim=1)


def sincos_1d(positions: torch.Tensor, dim: int) -> torch.Tensor:
    """1-D sin-cos embedding of (possibly fractional) positions [...] -> [..., dim]."""
    half = dim // 2
    omega = 1.0 / (10000 ** (torch.arange(half, dtype=torch.float32, device=positions.device) / half))
    ang = positions.float()[..., None] * omega
    emb = torch.cat([torch.sin(ang), torch.cos(ang)], dim=-1)
    return F.pad(emb, (0, dim - 2 * half))


class Block(nn.Module):
    """Pre-LN transformer block; ``attn_mask`` follows F.scaled_dot_product_attention (True = may attend)."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float = 4.0, dropout: float = 0.0):
        super().__init__()
        self.heads = heads
        self.norm1 = nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.norm2 = nn.LayerNorm(dim)
        hidden = int(dim * mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim), nn.Dropout(dropout))
        self.dropout = dropout

    def attention(self, x: torch.Tensor, attn_mask: torch.Tensor | None = None) -> torch.Tensor:
        B, N, D = x.shape
        q, k, v = self.qkv(x).view(B, N, 3, self.heads, D // self.heads).permute(2, 0, 3, 1, 4)  # 3 x [B,h,N,d]
        y = F.scaled_dot_product_attention(
            q, k, v, attn_mask=attn_mask, dropout_p=self.dropout if self.training else 0.0
        )
        return self.proj(y.transpose(1, 2).reshape(B, N, D))

    def forward(self, x: torch.Tensor, attn_mask: torch.Tensor | None = None) -> torch.Tensor:
        x = x + self.attention(self.norm1(x), attn_mask)
        return x + self.mlp(self.norm2(x))


class ViT(nn.Module):
    """Patch embedding + fixed sin-cos positions + transformer blocks. No CLS token: pool by mean."""

    def __init__(self, cfg: ViTConfig):
        super().__init__()
        self.cfg = cfg
        self.patch_embed = nn.Conv2d(cfg.in_chans, cfg.dim, kernel_size=cfg.patch_size, stride=cfg.patch_size)
        self.register_buffer("pos_embed", sincos_pos_embed(cfg.dim, cfg.grid)[None], persistent=False)  # [1,N,D]
        self.blocks = nn.ModuleList(Block(cfg.dim, cfg.heads, cfg.mlp_ratio, cfg.dropout) for _ in range(cfg.depth))
        self.norm = nn.LayerNorm(cfg.dim)

    # ---------------------------------------------------------------- patches
    def patchify(self, imgs: torch.Tensor) -> torch.Tensor:
        """[B, C, H, W] -> [B, N, p*p*C]"""
        p, c = self.cfg.patch_size, self.cfg.in_chans
        B, _, H, W = imgs.shape
        x = imgs.reshape(B, c, H // p, p, W // p, p)
        return torch.einsum("bchpwq->bhwpqc", x).reshape(B, (H // p) * (W // p), p * p * c)

    def unpatchify(self, x: torch.Tensor) -> torch.Tensor:
        """[B, N, p*p*C] -> [B, C, H, W]"""
        p, c, g = self.cfg.patch_size, self.cfg.in_chans, self.cfg.grid
        B = x.shape[0]
        x = x.reshape(B, g, g, p, p, c)
        return torch.einsum("bhwpqc->bchpwq", x).reshape(B, c, g * p, g * p)

    def embed(self, imgs: torch.Tensor) -> torch.Tensor:
        """[B, C, H, W] in [0,1] -> patch embeddings with positions [B, N, D]"""
        if imgs.shape[-1] != self.cfg.img_size or imgs.shape[-2] != self.cfg.img_size:
            imgs = F.interpolate(
                imgs, size=(self.cfg.img_size, self.cfg.img_size), mode="bilinear", align_corners=False
            )
        x = self.patch_embed(imgs * 2.0 - 1.0)  # [B, D, g, g]
        return x.flatten(2).transpose(1, 2) + self.pos_embed

    @staticmethod
    def random_masking(x: torch.Tensor, mask_ratio: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Keep a random subset of tokens per sample.

        x: [B, N, D] -> (x_kept [B, N_keep, D], mask [B, N] with 1 = removed, ids_restore [B, N])
        """
        B, N, D = x.shape
        n_keep = max(1, int(round(N * (1 - mask_ratio))))
        noise = torch.rand(B, N, device=x.device)
        ids_shuffle = torch.argsort(noise, dim=1)
        ids_restore = torch.argsort(ids_shuffle, dim=1)
        ids_keep = ids_shuffle[:, :n_keep]
        x_kept = torch.gather(x, 1, ids_keep[..., None].expand(-1, -1, D))
        mask = torch.ones(B, N, device=x.device)
        mask[:, :n_keep] = 0
        mask = torch.gather(mask, 1, ids_restore)
        return x_kept, mask, ids_restore

    def forward_blocks(self, x: torch.Tensor) -> torch.Tensor:
        for blk in self.blocks:
            x = blk(x)
        return self.norm(x)

    def forward_features(self, imgs: torch.Tensor) -> torch.Tensor:
        """[B, C, H, W] in [0,1] -> patch tokens [B, N, D]"""
        return self.forward_blocks(self.embed(imgs))

    def forward(self, imgs: torch.Tensor) -> torch.Tensor:
        return self.forward_features(imgs)


class MAE(nn.Module):
    """Masked autoencoder around a ViT encoder: reconstructs normalised pixels of the masked patches."""

    def __init__(
        self,
        cfg: ViTConfig,
        decoder_dim: int = 64,
        decoder_depth: int = 2,
        decoder_heads: int = 4,
        norm_pix_loss: bool = True,
    ):
        super().__init__()
        self.encoder = ViT(cfg)
        self.decoder_embed = nn.Linear(cfg.dim, decoder_dim)
        self.mask_token = nn.Parameter(torch.zeros(1, 1, decoder_dim))
        self.register_buffer("dec_pos_embed", sincos_pos_embed(decoder_dim, cfg.grid)[None], persistent=False)
        self.decoder_blocks = nn.ModuleList(Block(decoder_dim, decoder_heads) for _ in range(decoder_depth))
        self.decoder_norm = nn.LayerNorm(decoder_dim)
        self.decoder_pred = nn.Linear(decoder_dim, cfg.patch_size**2 * cfg.in_chans)
        self.norm_pix_loss = norm_pix_loss
        nn.init.normal_(self.mask_token, std=0.02)

    def forward_encoder(self, imgs: torch.Tensor, mask_ratio: float):
        x = self.encoder.embed(imgs)  # [B, N, D]
        x, mask, ids_restore = self.encoder.random_masking(x, mask_ratio)  # [B, N_keep, D]
        return self.encoder.forward_blocks(x), mask, ids_restore

    def forward_decoder(self, latent: torch.Tensor, ids_restore: torch.Tensor) -> torch.Tensor:
        x = self.decoder_embed(latent)  # [B, N_keep, Dd]
        B, n_keep, Dd = x.shape
        N = ids_restore.shape[1]
        x = torch.cat([x, self.mask_token.expand(B, N - n_keep, Dd)], dim=1)
        x = torch.gather(x, 1, ids_restore[..., None].expand(-1, -1, Dd)) + self.dec_pos_embed  # [B, N, Dd]
        for blk in self.decoder_blocks:
            x = blk(x)
        return self.decoder_pred(self.decoder_norm(x))  # [B, N, p*p*C]

    def forward_loss(self, imgs: torch.Tensor, pred: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        if imgs.shape[-1] != self.encoder.cfg.img_size:
            imgs = F.interpolate(imgs, size=(self.encoder.cfg.img_size,) * 2, mode="bilinear", align_corners=False)
        target = self.encoder.patchify(imgs)
        if self.norm_pix_loss:
            mean, var = target.mean(-1, keepdim=True), target.var(-1, keepdim=True)
            target = (target - mean) / (var + 1e-6).sqrt()
        loss = ((pred - target) ** 2).mean(-1)  # [B, N]
        return (loss * mask).sum() / mask.sum().clamp_min(1.0)

    def forward(self, imgs: torch.Tensor, mask_ratio: float = 0.75):
        latent, mask, ids_restore = self.forward_encoder(imgs, mask_ratio)
        pred = self.forward_decoder(latent, ids_restore)
        return self.forward_loss(imgs, pred, mask), pred, mask
