"""Checkpoints of policy v2: safetensors + JSON config (``kind: token_policy``)."""

from __future__ import annotations

import os

from models.tokenpolicy.config import TokenPolicyConfig
from models.tokenpolicy.model import TokenViVLA

KIND = "token_policy"


def load_token_policy(directory: str | os.PathLike) -> tuple[TokenViVLA, dict]:
    from models.checkpoint import CheckpointError, load_checkpoint, load_into

    state, cfg, meta = load_checkpoint(directory)
    if meta.get("kind") != KIND:
        raise CheckpointError(f"{directory} is not a token policy checkpoint (kind {meta.get('kind')!r})")
    model = TokenViVLA(TokenPolicyConfig.from_dict(cfg))
    load_into(model, state, str(directory))
    return model.eval(), meta


def checkpoint_kind(directory: str | os.PathLike) -> str | None:
    """The ``kind`` of a checkpoint directory's config.json (None when it has none)."""
    import json
    from pathlib import Path

    try:
        return json.loads((Path(directory) / "config.json").read_text()).get("meta", {}).get("kind")
    except (OSError, ValueError):
        return None
