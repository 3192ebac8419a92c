"""The latent-action stage of policy v2: the flow LAT (``models.lat.flow_lat``, A3C) trained on the token
datagen's own transitions, and the codes it gives them as the policy's latent-action targets.

A dataset recorded with ``latents=True`` (``token_data.LAT_*``) holds, per episode, its demo's windows
(``demo_lat_ctx`` [E, W, CTX], ``demo_lat_mot``, ``demo_lat_mask`` [E, W]) and, per sample, the agent's own
transition over the next window (``lat_ctx`` [N, CTX], ``lat_mot`` [N, MOT]). The LAT learns one codebook over both,
with the demo's embodiment (panda, ur5, allegro_hand) and the agent (the robot's own camera) as the four
embodiments that A3C's buffer swaps codes across. Its codes are ViVLA's targets: the demo's latent-action sequence
(from the demo alone) and the agent's next latent action.
"""

from __future__ import annotations

import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

#: embodiment ids of the LAT's buffer: the three demo embodiments, then the agent's own view
EMBODIMENT_IDS = {"panda": 0, "ur5": 1, "allegro_hand": 2}
AGENT_ID = 3
KIND = "flow_lat"


def has_latents(data: dict) -> bool:
    return all(k in data for k in ("demo_lat_ctx", "demo_lat_mot", "demo_lat_mask", "lat_ctx", "lat_mot"))


def lat_transitions(data: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every demo window and every agent sample of a ``load_dataset`` dict -> ctx [M, CTX], mot [M, MOT], emb [M]."""
    if not has_latents(data):
        raise ValueError("this dataset has no latent-action transitions (record it with latents=True)")
    m = np.asarray(data["demo_lat_mask"], bool)  # [E, W]
    emb = np.array([EMBODIMENT_IDS[e["embodiment"]] for e in data["meta"]], np.int64)  # [E]
    ctx = np.concatenate([data["demo_lat_ctx"][m], data["lat_ctx"]])
    mot = np.concatenate([data["demo_lat_mot"][m], data["lat_mot"]])
    ids = np.concatenate([np.broadcast_to(emb[:, None], m.shape)[m], np.full(len(data["lat_ctx"]), AGENT_ID)])
    return ctx.astype(np.float32), mot.astype(np.float32), ids.astype(np.int64)


def train_lat(data: dict, out: Path, cfg=None, provenance: dict | None = None) -> dict:
    """Train the flow LAT on ``data``'s transitions -> checkpoint ``out`` (safetensors + JSON); returns its meta."""
    from models.checkpoint import save_checkpoint
    from models.lat.flow_lat import FlowLATConfig, train_flow_lat

    cfg = cfg or FlowLATConfig()
    t0 = time.time()
    ctx, mot, emb = lat_transitions(data)
    if ctx.shape[1] != cfg.ctx_dim or mot.shape[1] != cfg.mot_dim:
        raise ValueError(
            f"train_lat: transitions of {ctx.shape[1]} / {mot.shape[1]} features, the LAT config wants "
            f"{cfg.ctx_dim} / {cfg.mot_dim} (FlowLATConfig.n_objects={cfg.n_objects}; token_data.LAT_OBJECTS)"
        )
    model, curve = train_flow_lat(ctx, mot, emb, cfg)
    codes = encode(model, ctx, mot)
    use = np.bincount(codes, minlength=cfg.codebook_size)
    meta = {
        "kind": KIND,
        "transitions": int(len(ctx)),
        "per_embodiment": {n: int((emb == i).sum()) for n, i in [*EMBODIMENT_IDS.items(), ("agent", AGENT_ID)]},
        "codes_used": int((use > 0).sum()),
        "code_share": [round(float(u) / max(1, len(codes)), 4) for u in use],
        "wall_s": round(time.time() - t0, 1),
        "curve": curve[-10:],
        **(provenance or {}),
    }
    save_checkpoint(out, model.state_dict(), asdict(cfg), meta)
    return meta


def load_lat(directory):
    """-> (FlowLAT in eval mode, meta)"""
    from models.checkpoint import CheckpointError, load_checkpoint, load_into
    from models.lat.flow_lat import FlowLAT, FlowLATConfig

    state, cfg, meta = load_checkpoint(directory)
    if meta.get("kind") != KIND:
        raise CheckpointError(f"{directory} is not a flow LAT checkpoint (kind {meta.get('kind')!r})")
    model = FlowLAT(FlowLATConfig(**cfg))
    load_into(model, state, str(directory))
    return model.eval(), meta


def encode(model, ctx: np.ndarray, mot: np.ndarray, batch: int = 4096) -> np.ndarray:
    """ctx [M, CTX], mot [M, MOT] -> the first latent token's code [M] int64."""
    import torch

    out = []
    with torch.inference_mode():
        for s in range(0, len(ctx), batch):
            c = torch.as_tensor(ctx[s : s + batch], dtype=torch.float32)
            m = torch.as_tensor(mot[s : s + batch], dtype=torch.float32)
            out.append(model.encode(c, m)[:, 0].numpy())
    return np.concatenate(out).astype(np.int64) if out else np.zeros(0, np.int64)


def latent_targets(model, data: dict) -> tuple[np.ndarray, np.ndarray]:
    """-> demo codes [E, W] (-1 = no window), agent codes [N]: the policy's latent-action targets."""
    m = np.asarray(data["demo_lat_mask"], bool)
    demo = np.full(m.shape, -1, np.int64)
    demo[m] = encode(model, data["demo_lat_ctx"][m], data["demo_lat_mot"][m])
    return demo, encode(model, data["lat_ctx"], data["lat_mot"])
