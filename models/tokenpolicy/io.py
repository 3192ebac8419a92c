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


def flow_settings_drift(meta: dict, current: dict) -> list[str]:
    """The flow settings (``FlowConfig`` as a dict, nested) that differ between the policy's training data
    (``meta["data_manifest"]["flow_config"]``) and ``current``, one ``"field: trained X, now Y"`` line each.

    A policy reads demo flows and its own tokens through these settings; trained on other ones it still runs,
    but on inputs it never saw. Empty when they match or when the checkpoint does not record them."""
    trained = (meta.get("data_manifest") or {}).get("flow_config")
    if not isinstance(trained, dict):
        return []
    out: list[str] = []

    def walk(a: dict, b: dict, prefix: str) -> None:
        for key in sorted(set(a) | set(b)):
            x, y = a.get(key, "<absent>"), b.get(key, "<absent>")
            if isinstance(x, dict) and isinstance(y, dict):
                walk(x, y, f"{prefix}{key}.")
            elif x != y:
                out.append(f"{prefix}{key}: trained {x!r}, now {y!r}")

    walk(trained, current, "")
    return out


def checkpoint_kind(directory: str | os.PathLike) -> str | None:
    """The ``kind`` of a checkpoint directory's config.json (None when it has none)."""
    import json
    from pathlib import Path

    try:
        return json.loads((Path(directory) / "config.json").read_text()).get("meta", {}).get("kind")
    except (OSError, ValueError):
        return None
