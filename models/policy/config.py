"""``ViVLAConfig``: every size and switch of the ViVLA policy, with a tiny CPU preset (default) and a paper-like one.

One documented line per field; ``__post_init__`` quotes any bad value. ``to_dict`` / ``from_dict`` round-trip
through JSON (the checkpoint's ``config.json``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from typing import Any

from models.vit import ViTConfig

BACKBONES = ("inhouse", "qwen2_5_vl")
DECODINGS = ("parallel", "autoregressive")
NORMALIZATIONS = ("meanstd", "minmax")
TEXT_ENCODERS = ("bytes", "words")


def _tiny_vision() -> ViTConfig:
    return ViTConfig(img_size=64, patch_size=16, dim=64, depth=2, heads=4, mlp_ratio=2.0)


@dataclass
class ViVLAConfig:
    # ---------------------------------------------------------------- vision (shared by demo frames and both cameras)
    vision: ViTConfig = field(default_factory=_tiny_vision)  # the ViSA-Flow phi encoder (a models.vit.ViT)
    tokens_per_frame: int = 4  # learned queries of the attention pooling: patch tokens of one frame -> this many tokens
    max_demo_frames: int = 16  # demo frames fed to the model; longer demos are subsampled uniformly in time
    obs_patch_tokens: bool = False  # also feed the agentview's ViT patch tokens (unpooled) to the backbone
    obs_keypoints: int = 0  # >0: this many spatial-softmax keypoint tokens per camera (conv readout; 0 = off)
    # ---------------------------------------------------------------- backbone (the "LM")
    backbone: str = "inhouse"  # "inhouse" (models.vit.Block stack) or "qwen2_5_vl" (transformers adapter)
    dim: int = 128  # backbone token width (the in-house transformer's width; Qwen is projected to/from it)
    depth: int = 4  # in-house transformer blocks
    heads: int = 4  # in-house attention heads; dim must be a multiple
    mlp_ratio: float = 4.0  # in-house MLP hidden width = dim * mlp_ratio
    dropout: float = 0.0  # dropout inside the in-house blocks
    qwen_path: str | None = None  # local Qwen2.5-VL weights directory (from_pretrained(local_files_only=True))
    qwen_config: dict | None = None  # a Qwen2.5-VL config dict to build a random-initialised backbone (tests)
    # ---------------------------------------------------------------- action spaces and extended vocabulary
    codebook_size: int = 16  # K: latent action codebook entries (LACT_1..LACT_K)
    num_latent_tokens: int = 4  # l_z: codes per latent action
    max_n: int = 64  # MAX_N: largest parallel block, START_LACT_n / START_ACT_n for n = 1..MAX_N
    chunk_size: int = 8  # k: robot actions per predicted chunk (and ACT query tokens)
    action_dim: int = 8  # 7 Franka joint positions + gripper (finger position, half the width)
    proprio_dim: int = 8  # proprioception fed to the model: 7 joint positions + gripper
    normalization: str = "meanstd"  # how joint targets / proprio are normalised with the dataset statistics
    use_proprio: bool = True  # feed the joint positions to the model (False: images only; BC's "copycat" cure)
    action_mode: str = "absolute"  # "absolute" joint targets, or "delta": targets minus the current joints (predicted)
    # ---------------------------------------------------------------- language
    text_encoder: str = "words"  # "words": word-level tokens, never merges two suite instructions; "bytes": old ckpts
    max_text_len: int = 32  # tokens kept incl. BOS ("words": word tokens, "bytes": bytes); longer text is cut
    # ---------------------------------------------------------------- training objectives
    decoding: str = "parallel"  # "parallel" (Eq. 7, no leakage) or "autoregressive" (Table V(d) baseline)
    mask_time_max: float = 0.5  # temporal masking ratio drawn from U[0, this] per batch in training
    mask_space_max: float = 0.5  # spatial masking ratio (patch tokens) drawn from U[0, this] per batch in training
    p_demo_only: float = 0.4  # probability of a fine-grained action reasoning batch (demo latents only)
    p_drop_demo: float = 0.1  # probability of a batch with the demo removed (policy must work without one)
    temporal_localization: bool = True  # auxiliary task: find the agent frame inserted into the demo
    w_latent: float = 1.0  # weight of the latent action cross-entropy (Eq. 9)
    w_action: float = 1.0  # weight of the L1 robot-action loss
    w_start: float = 0.1  # weight of the START-token (block length) cross-entropy
    w_progress: float = 0.1  # weight of the progress loss (MSE of the sigmoid output)
    w_localization: float = 0.1  # weight of the temporal localization cross-entropy
    w_flow: float = 0.1  # weight of the future-flow head's loss (when future_flow is on)
    future_flow: bool = False  # auxiliary head: predict the coarse motion (frame difference) to the next agent frame
    lora_rank: int = 0  # >0: backbone Linear layers carry LoRA adapters of this rank (post-training)
    lora_alpha: float = 16.0  # LoRA scaling numerator (scale = alpha / rank)

    def __post_init__(self):
        if isinstance(self.vision, dict):
            self.vision = ViTConfig(**self.vision)
        if not isinstance(self.vision, ViTConfig):
            raise ValueError(f"vision must be a ViTConfig or dict, got {self.vision!r}")
        if self.backbone not in BACKBONES:
            raise ValueError(f"backbone must be one of {BACKBONES}, got {self.backbone!r}")
        if self.decoding not in DECODINGS:
            raise ValueError(f"decoding must be one of {DECODINGS}, got {self.decoding!r}")
        if self.normalization not in NORMALIZATIONS:
            raise ValueError(f"normalization must be one of {NORMALIZATIONS}, got {self.normalization!r}")
        if self.text_encoder not in TEXT_ENCODERS:
            raise ValueError(
                f"text_encoder must be one of {TEXT_ENCODERS} (others plug in via models.policy.text), "
                f"got {self.text_encoder!r}"
            )
        if self.dim % self.heads != 0:
            raise ValueError(f"dim {self.dim} is not a multiple of heads {self.heads}")
        if self.dim % 4 != 0:
            raise ValueError(f"dim must be a multiple of 4 (sin-cos encodings), got {self.dim}")
        for name in (
            "tokens_per_frame",
            "max_demo_frames",
            "depth",
            "heads",
            "codebook_size",
            "num_latent_tokens",
            "max_n",
            "chunk_size",
            "action_dim",
            "proprio_dim",
            "max_text_len",
        ):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be an int >= 1, got {v!r}")
        if self.action_mode not in ("absolute", "delta"):
            raise ValueError(f"action_mode must be 'absolute' or 'delta', got {self.action_mode!r}")
        if self.action_mode == "delta" and self.proprio_dim < self.action_dim:
            raise ValueError(
                f"action_mode 'delta' needs proprio_dim >= action_dim, got {self.proprio_dim} < {self.action_dim}"
            )
        if not isinstance(self.obs_keypoints, int) or not 0 <= self.obs_keypoints <= 256:
            raise ValueError(f"obs_keypoints must be an int in [0, 256], got {self.obs_keypoints!r}")
        if self.chunk_size > self.max_n:
            raise ValueError(f"chunk_size {self.chunk_size} exceeds max_n {self.max_n}")
        if self.num_latent_tokens > self.max_n:
            raise ValueError(f"num_latent_tokens {self.num_latent_tokens} exceeds max_n {self.max_n}")
        for name in ("mask_time_max", "mask_space_max"):
            v = getattr(self, name)
            if not 0.0 <= v <= 0.5:
                raise ValueError(f"{name} must be in [0, 0.5] (paper: ratios from U[0, 0.5]), got {v!r}")
        for name in ("p_demo_only", "p_drop_demo"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name} must be a probability in [0, 1], got {v!r}")
        if self.p_demo_only + self.p_drop_demo > 1.0:
            raise ValueError(f"p_demo_only + p_drop_demo must be <= 1, got {self.p_demo_only} + {self.p_drop_demo}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout!r}")
        if self.lora_rank < 0:
            raise ValueError(f"lora_rank must be >= 0, got {self.lora_rank!r}")
        for name in ("w_latent", "w_action", "w_start", "w_progress", "w_localization", "w_flow"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        if self.backbone == "qwen2_5_vl" and self.qwen_path is None and self.qwen_config is None:
            raise ValueError(
                "backbone 'qwen2_5_vl' needs qwen_path (local weights) or qwen_config (random init), got neither"
            )

    # ---------------------------------------------------------------- derived sizes
    @property
    def max_demo_latent_steps(self) -> int:
        """Largest number of demo latent actions that fits one START_LACT block."""
        return self.max_n // self.num_latent_tokens

    # ---------------------------------------------------------------- (de)serialisation
    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["vision"] = self.vision.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ViVLAConfig":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown ViVLAConfig fields {unknown}")
        return cls(**d)

    # ---------------------------------------------------------------- presets
    @classmethod
    def tiny(cls, **overrides) -> "ViVLAConfig":
        """CPU-sized default: 64x64 images, 16 patches, 4 pooled tokens a frame, 4 x 128 backbone."""
        return cls(**overrides)

    @classmethod
    def paper(cls, **overrides) -> "ViVLAConfig":
        """Paper-like sizes (Qwen2.5-VL-scale backbone needs local weights; in-house stand-in is 12 x 768)."""
        base = dict(
            vision=ViTConfig(img_size=224, patch_size=14, dim=768, depth=12, heads=12),
            tokens_per_frame=16,
            max_demo_frames=32,
            dim=768,
            depth=12,
            heads=12,
            codebook_size=16,
            num_latent_tokens=4,
            max_n=128,
            chunk_size=8,
        )
        base.update(overrides)
        return cls(**base)
