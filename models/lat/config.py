"""Configuration of the latent action tokenizer (ViVLA section III-A, implementation details in section IV)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any

DISCRIMINATOR_MODES = ("local_global", "local")
FEATURE_SOURCES = ("vit", "dinov2")


@dataclass
class LATConfig:
    # ---- images and patch features
    img_size: int = 64  # frames are resized to img_size x img_size before encoding
    patch_size: int = 8  # patch side in pixels (14 for DINOv2); img_size must be a multiple
    in_chans: int = 3  # image channels
    feature_source: str = "vit"  # "vit": own ViT trained jointly; "dinov2": frozen local DINOv2 (needs dinov2_path)
    dinov2_path: str | None = None  # local transformers Dinov2Model directory (local_files_only); never downloaded
    feature_depth: int = 1  # blocks of the own patch-feature ViT (ignored for dinov2)
    # ---- transformer widths and depths
    dim: int = 96  # token width of encoder, decoder and discriminator
    heads: int = 4  # attention heads; dim must be a multiple
    mlp_ratio: float = 4.0  # MLP hidden width = dim * mlp_ratio
    st_depth: int = 3  # L: spatial-temporal blocks of the encoder (each = spatial + temporal attention)
    decoder_depth: int = 2  # spatial blocks of the decoder
    disc_depth: int = 2  # spatial blocks of the discriminator
    # add a per-token projection of max-pooled last-frame patch tokens to the latent tokens
    maxpool_readout: bool = False
    # ---- latent actions and vector quantisation
    num_latent_tokens: int = 4  # l_z: tokens per latent action
    codebook_size: int = 16  # K: codebook entries
    code_dim: int = 32  # c_z: width of a latent action token / codebook vector
    beta: float = 0.25  # commitment loss weight (VQ-VAE)
    recon_weight: float = 1.0  # weight of the pixel MSE of I_{t+H} (small moving parts give small MSE: raise it)
    motion_weight: float = 0.0  # extra MSE weight on pixels that change between I_t and I_{t+H} (0 = plain MSE)
    usage_decay: float = 0.95  # EMA decay of per-code usage statistics
    dead_code_threshold: float = 0.1  # a code is dead when its EMA usage < threshold / K
    restart_every: int = 20  # training steps between dead-code restarts (0 = never)
    frame_gap: int = 4  # H: default temporal window between I_t and I_{t+H}
    residual_decoder: bool = True  # decoder predicts I_{t+H} - I_t (head initialised to zero: starts as a copy)
    # ---- action-centric cycle consistency (A3C)
    use_cycle: bool = True  # False = Genie-style LAM (reconstruction + VQ only)
    cycle_weight: float = 1.0  # weight of the cycle cross-entropy L_C
    cycle_tau: float = 1.0  # temperature tau of Eq. 4
    cycle_start_step: int = 0  # training step from which L_C is applied
    cycle_detach_generated: bool = False  # stop L_C's gradient at I_g (the decoder cannot learn to leak z_s into I_g)
    use_buffer: bool = True  # sample z_s from the previous B batches; False = from the current batch
    buffer_batches: int = 4  # B: batches kept in the latent action buffer
    cross_embodiment: bool = True  # prefer z_s from a different embodiment than I_c when the buffer has several
    # ---- local-global discriminator
    use_discriminator: bool = True  # adversarial loss on generated frames (Eq. 5-6)
    discriminator_mode: str = "local_global"  # "local_global" or "local" (patch logits only)
    gan_weight: float = 0.05  # weight of the decoder's adversarial loss
    disc_start_step: int = 0  # training step from which the adversarial terms are applied
    # ---- optimisation
    lr: float = 1e-4  # AdamW learning rate (paper 1e-4)
    weight_decay: float = 1e-2  # AdamW weight decay (paper 1e-2)
    grad_clip: float = 1.0  # max gradient norm (0 = off)

    def __post_init__(self):
        def bad(name, why):
            raise ValueError(f"LATConfig.{name}={getattr(self, name)!r}: {why}")

        if self.img_size % self.patch_size != 0:
            bad("img_size", f"not a multiple of patch_size {self.patch_size}")
        if self.dim % self.heads != 0:
            bad("dim", f"not a multiple of heads {self.heads}")
        if self.dim % 4 != 0:
            bad("dim", "must be a multiple of 4 (sin-cos positions)")
        for name in (
            "feature_depth",
            "st_depth",
            "decoder_depth",
            "disc_depth",
            "num_latent_tokens",
            "code_dim",
            "frame_gap",
            "buffer_batches",
        ):
            if int(getattr(self, name)) < 1:
                bad(name, "must be >= 1")
        if self.codebook_size < 2:
            bad("codebook_size", "must be >= 2")
        if self.feature_source not in FEATURE_SOURCES:
            bad("feature_source", f"must be one of {FEATURE_SOURCES}")
        if self.feature_source == "dinov2" and not self.dinov2_path:
            bad("dinov2_path", "feature_source='dinov2' needs a local Dinov2Model directory")
        if self.discriminator_mode not in DISCRIMINATOR_MODES:
            bad("discriminator_mode", f"must be one of {DISCRIMINATOR_MODES}")
        if not 0.0 <= self.usage_decay < 1.0:
            bad("usage_decay", "must be in [0, 1)")
        if self.cycle_tau <= 0:
            bad("cycle_tau", "must be > 0")
        for name in (
            "beta",
            "recon_weight",
            "motion_weight",
            "cycle_weight",
            "gan_weight",
            "lr",
            "weight_decay",
            "grad_clip",
            "dead_code_threshold",
        ):
            if getattr(self, name) < 0:
                bad(name, "must be >= 0")
        if self.restart_every < 0:
            bad("restart_every", "must be >= 0")

    # ------------------------------------------------------------ presets
    @classmethod
    def tiny(cls, **overrides) -> "LATConfig":
        """CPU preset: 64x64 frames, patch 8, width 96, 3 ST blocks, l_z=4, K=16; trains in minutes.

        Uses ``maxpool_readout``: at this scale attention pooling into the latent tokens learns too slowly to find the
        small moving part within a few hundred steps (measured: chance-level motion accuracy after 200 supervised
        steps without it, 100% with it). Schedules (measured on the 32 px synthetic task, see the report of issue 4):
        reconstruction + VQ alone first, the discriminator from step 300 (weight 0.02), A3C from step 600 (weight
        0.02, gradient stopped at I_g). Started at step 0-150, A3C collapsed the codebook within ~150 steps
        (perplexity 4 = one code per token, cycle accuracy 1.0); with a discriminator weight of 0.1 the
        reconstruction degraded and the codes collapsed after ~1000 steps, with or without A3C.
        """
        base = dict(
            img_size=64,
            patch_size=8,
            dim=96,
            heads=4,
            feature_depth=1,
            st_depth=3,
            decoder_depth=2,
            disc_depth=2,
            num_latent_tokens=4,
            codebook_size=16,
            code_dim=32,
            lr=1e-3,
            frame_gap=4,
            maxpool_readout=True,
            recon_weight=20.0,
            cycle_weight=0.02,
            cycle_start_step=600,
            cycle_detach_generated=True,
            gan_weight=0.02,
            disc_start_step=300,
        )
        return cls(**{**base, **overrides})

    @classmethod
    def paper(cls, **overrides) -> "LATConfig":
        """ViVLA section IV: 12-layer 768-wide ST encoder, decoder and discriminator, K=16, B=4, AdamW 1e-4 / 1e-2.

        Patch features: a frozen DINOv2 ViT-B/14 at 224 px when ``dinov2_path`` is given, else an own
        ViT-B-sized (12 x 768) feature ViT trained jointly.
        """
        base = dict(
            img_size=224,
            patch_size=14,
            dim=768,
            heads=12,
            feature_depth=12,
            st_depth=12,
            decoder_depth=12,
            disc_depth=12,
            num_latent_tokens=4,
            codebook_size=16,
            code_dim=128,
            buffer_batches=4,
            lr=1e-4,
            weight_decay=1e-2,
            frame_gap=10,
        )
        if overrides.get("dinov2_path"):
            base["feature_source"] = "dinov2"
        return cls(**{**base, **overrides})

    @classmethod
    def preset(cls, name: str, **overrides) -> "LATConfig":
        if name not in ("tiny", "paper"):
            raise ValueError(f"unknown LAT preset {name!r}: use 'tiny' or 'paper'")
        return getattr(cls, name)(**overrides)

    # ------------------------------------------------------------ (de)serialisation
    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "LATConfig":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"LATConfig: unknown keys {unknown}")
        return cls(**d)

    @property
    def grid(self) -> int:
        return self.img_size // self.patch_size

    @property
    def num_patches(self) -> int:
        return self.grid * self.grid
