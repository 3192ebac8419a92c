"""Policy checkpoints through ``models.checkpoint`` (safetensors + JSON, no pickle).

``config.json`` holds the full ``ViVLAConfig`` and meta (normalisation statistics in readable form, command,
seed, git revision, step); the statistics themselves are buffers of the model, so they are in the safetensors file.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch

from models.checkpoint import CheckpointError, load_checkpoint, load_into, save_checkpoint

from .config import ViVLAConfig
from .model import ViVLA

KIND = "vivla-policy"


def save_policy(model: ViVLA, directory: str | os.PathLike, meta: dict | None = None) -> Path:
    m = {"kind": KIND, "normalization": model.normalization_stats()}
    m.update(meta or {})
    return save_checkpoint(directory, model.state_dict(), model.cfg.to_dict(), m)


def load_policy(directory: str | os.PathLike, device: str | torch.device = "cpu") -> tuple[ViVLA, dict]:
    state, config, meta = load_checkpoint(directory)
    if meta.get("kind") != KIND:
        raise CheckpointError(f"{directory} is not a policy checkpoint (meta kind {meta.get('kind')!r}, want {KIND!r})")
    try:
        cfg = ViVLAConfig.from_dict(config)
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"{directory}: bad policy config: {exc}") from exc
    # a config that claims far more parameters than the weights hold would allocate (and maybe exhaust) memory
    # before the shape check: compare a lower bound on its size with the tensors first
    held, claimed = sum(t.numel() for t in state.values()), _min_params(cfg)
    if claimed > held:
        raise CheckpointError(
            f"{directory}: config claims at least {claimed:,} parameters but the weights hold "
            f"{held:,}: config and weights do not belong together"
        )
    model = ViVLA(cfg)
    load_into(model, state, where=str(directory))
    return model.to(device).eval(), meta


def _min_params(cfg: ViVLAConfig) -> int:
    """Lower bound on the parameter count of ``ViVLA(cfg)``: the weight matrices of its transformer blocks."""

    def blocks(dim: int, depth: int, mlp_ratio: float) -> int:
        return int(depth) * (4 * int(dim) ** 2 + 2 * int(int(dim) * float(mlp_ratio)) * int(dim))

    n = blocks(cfg.vision.dim, cfg.vision.depth, cfg.vision.mlp_ratio)
    if cfg.backbone == "inhouse":
        n += blocks(cfg.dim, cfg.depth, cfg.mlp_ratio)
    return n
