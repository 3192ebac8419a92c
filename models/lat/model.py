"""LatentActionTokenizer: the public API of the latent action tokenizer (encoder + VQ + decoder).

Frames are float [B, 3, H, W] in [0, 1] (uint8 [B, 3, H, W] is accepted and divided by 255); any H, W is resized to
``cfg.img_size``. Public API (stable):

- ``encode(frame_t, frame_tH) -> codes LongTensor [B, l_z]`` (values in [0, cfg.codebook_size))
- ``encode_video(frames [T, 3, H, W], gap=None) -> codes [T - gap, l_z]`` (gap defaults to ``cfg.frame_gap``)
- ``codes_to_embeddings(codes [B, l_z]) -> z_q [B, l_z, c_z]``;
  ``decode(frame_t, codes or z_q) -> frame [B, 3, img, img]``
- ``cfg.codebook_size``, ``cfg.num_latent_tokens``; ``save(dir)`` / ``LatentActionTokenizer.load(dir)``.
The discriminator is not part of this module (see ``models.lat.trainer``).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.nn as nn

from models.checkpoint import CheckpointError, load_checkpoint, load_into, save_checkpoint
from models.lat.config import LATConfig
from models.lat.networks import FrameDecoder, LatentActionEncoder, resize
from models.lat.vq import VectorQuantizer

MODEL_KIND = "latent_action_tokenizer"


@dataclass
class LATForward:
    """Training forward outputs (shapes for batch B, latent tokens l_z, code width C)."""

    z_e: torch.Tensor  # [B, l_z, C] continuous latent actions
    codes: torch.Tensor  # [B, l_z] Long
    recon: torch.Tensor  # [B, 3, img, img] predicted I_{t+H}
    target: torch.Tensor  # [B, 3, img, img] resized I_{t+H}
    vq_losses: dict  # codebook, commitment (scalars)
    generated: torch.Tensor | None = None  # [n, 3, img, img] I_g = D(I_c, z_s)
    cycle_z_e: torch.Tensor | None = None  # [n, l_z, C] E(I_c, I_g) before quantisation


class LatentActionTokenizer(nn.Module):
    def __init__(self, cfg: LATConfig):
        super().__init__()
        self.cfg = cfg
        self.encoder = LatentActionEncoder(cfg)
        self.vq = VectorQuantizer(cfg.codebook_size, cfg.code_dim, cfg.usage_decay)
        self.decoder = FrameDecoder(cfg)

    # ------------------------------------------------------------ stages
    def prepare(self, frames: torch.Tensor) -> torch.Tensor:
        """[B, 3, H, W] float in [0,1] or uint8 -> float [B, 3, img, img] on the model's device"""
        if frames.dim() != 4 or frames.shape[1] != self.cfg.in_chans:
            raise ValueError(f"frames must be [B, {self.cfg.in_chans}, H, W], got {tuple(frames.shape)}")
        if frames.dtype == torch.uint8:
            frames = frames.float() / 255.0
        dev = self.vq.codebook.device
        return resize(frames.to(device=dev, dtype=self.vq.codebook.dtype), self.cfg.img_size)

    def encode_continuous(self, frame_t: torch.Tensor, frame_th: torch.Tensor) -> torch.Tensor:
        """(I_t, I_{t+H}) -> z_e [B, l_z, c_z]"""
        return self.encoder(self.prepare(frame_t), self.prepare(frame_th))

    def codes_to_embeddings(self, codes: torch.Tensor) -> torch.Tensor:
        """codes Long [B, l_z] -> z_q [B, l_z, c_z]"""
        if codes.dtype != torch.long or codes.dim() != 2 or codes.shape[1] != self.cfg.num_latent_tokens:
            raise ValueError(
                f"codes must be Long [B, {self.cfg.num_latent_tokens}], got {codes.dtype} {tuple(codes.shape)}"
            )
        if codes.numel() and (int(codes.min()) < 0 or int(codes.max()) >= self.cfg.codebook_size):
            raise ValueError(
                f"codes must be in [0, {self.cfg.codebook_size}), got [{int(codes.min())}, {int(codes.max())}]"
            )
        return self.vq.lookup(codes.to(self.vq.codebook.device))

    def decode(self, frame_t: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """(I_t [B,3,H,W], codes Long [B,l_z] or z_q [B,l_z,c_z]) -> predicted I_{t+H} [B, 3, img, img]"""
        z_q = self.codes_to_embeddings(z) if z.dtype == torch.long else z
        return self.decoder(self.prepare(frame_t), z_q)

    # ------------------------------------------------------------ public inference API
    @torch.no_grad()
    def encode(self, frame_t: torch.Tensor, frame_th: torch.Tensor) -> torch.Tensor:
        """(I_t, I_{t+H}) [B, 3, H, W] -> latent action codes Long [B, l_z]"""
        if frame_t.shape != frame_th.shape:
            raise ValueError(f"frame_t {tuple(frame_t.shape)} and frame_tH {tuple(frame_th.shape)} differ")
        return self.vq.quantize_codes(self.encode_continuous(frame_t, frame_th))

    @torch.no_grad()
    def encode_video(self, frames: torch.Tensor, gap: int | None = None, batch_size: int = 64) -> torch.Tensor:
        """frames [T, 3, H, W] -> codes Long [T - gap, l_z]; row t encodes (frames[t], frames[t + gap])."""
        gap = self.cfg.frame_gap if gap is None else int(gap)
        T = frames.shape[0]
        if gap < 1:
            raise ValueError(f"gap must be >= 1, got {gap}")
        if T <= gap:
            return torch.zeros(0, self.cfg.num_latent_tokens, dtype=torch.long)
        out = [
            self.encode(frames[s : min(s + batch_size, T - gap)], frames[s + gap : min(s + batch_size, T - gap) + gap])
            for s in range(0, T - gap, batch_size)
        ]
        return torch.cat(out).cpu()

    # ------------------------------------------------------------ training forward
    def forward(
        self,
        frame_t: torch.Tensor,
        frame_th: torch.Tensor,
        cycle_frames: torch.Tensor | None = None,
        cycle_codes: torch.Tensor | None = None,
    ) -> LATForward:
        """Reconstruction path (and, when cycle inputs are given, the A3C path of Eq. 3) in one forward (DDP-safe)."""
        x_t, x_th = self.prepare(frame_t), self.prepare(frame_th)
        z_e = self.encoder(x_t, x_th)  # [B, l_z, C]
        z_q, codes, vq_losses = self.vq(z_e, update_usage=self.training)
        recon = self.decoder(x_t, z_q)  # [B, 3, img, img]
        out = LATForward(z_e=z_e, codes=codes, recon=recon, target=x_th, vq_losses=vq_losses)
        if cycle_frames is not None and cycle_codes is not None:
            x_c = self.prepare(cycle_frames)
            z_s = self.vq.lookup(cycle_codes.to(x_c.device)).detach()  # [n, l_z, C] sampled latent actions
            out.generated = self.decoder(x_c, z_s)  # I_g [n, 3, img, img]
            gen = out.generated.detach() if self.cfg.cycle_detach_generated else out.generated
            out.cycle_z_e = self.encoder(x_c, gen)  # \hat z_s^e [n, l_z, C]
        return out

    # ------------------------------------------------------------ checkpoints
    def save(self, directory: str | os.PathLike, extra_meta: dict | None = None):
        meta = {"kind": MODEL_KIND, **(extra_meta or {})}
        return save_checkpoint(directory, self.state_dict(), self.cfg.to_dict(), meta)

    @classmethod
    def load(cls, directory: str | os.PathLike, map_location: str | torch.device = "cpu") -> "LatentActionTokenizer":
        state, cfg_dict, meta = load_checkpoint(directory)
        if meta.get("kind") != MODEL_KIND:
            raise CheckpointError(f"{directory} holds a {meta.get('kind')!r} checkpoint, not a {MODEL_KIND}")
        try:
            cfg = LATConfig.from_dict(cfg_dict)
        except (TypeError, ValueError) as exc:
            raise CheckpointError(f"{directory}: bad LAT config: {exc}") from exc
        model = cls(cfg)
        load_into(model, state, where=str(directory))
        return model.to(map_location).eval()
