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
    model = ViVLA(cfg)
    load_into(model, state, where=str(directory))
    return model.to(device).eval(), meta
