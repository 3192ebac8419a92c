"""The policy's data interface: a torch Dataset yields dict samples; ``collate`` + ``to_model`` make model inputs.

A sample (numpy arrays or tensors)::

    demo_frames     uint8 [T, H, W, 3]   expert demonstration (raw or ViSA-Flow processed); T may be 0 (no demo)
    demo_latents    int64 [T', l_z]      latent action codes of the demo (LAT on frames t, t+H), in [0, K)
    agent_agentview uint8 [H, W, 3]      the agent's current third-person frame
    agent_wrist     uint8 [H, W, 3]      the agent's current wrist frame
    proprio         float [8]            7 joint positions + gripper (finger position)
    agent_latents   int64 [l_z]          the agent's next latent action
    actions         float [k, 8]         the next k joint-position targets (7 joints + gripper)
    instruction     str                  may be "" (no instruction)
    progress        float                task progress of the agent in [0, 1]
    (optional) agent_next_agentview uint8 [H, W, 3]   for the future-flow head

Every sample of a batch has the same T and T' (the data loader resamples demos to a fixed length).
"""

from __future__ import annotations

import numpy as np
import torch

from .model import PolicyInputs, PolicyTargets

KEYS = (
    "demo_frames",
    "demo_latents",
    "agent_agentview",
    "agent_wrist",
    "proprio",
    "agent_latents",
    "actions",
    "progress",
)


def images_to_float(x: torch.Tensor) -> torch.Tensor:
    """uint8 [..., H, W, 3] -> float [..., 3, H, W] in [0, 1]"""
    return x.to(torch.float32).div(255.0).movedim(-1, -3).contiguous()


def collate(samples: list[dict]) -> dict:
    out: dict = {}
    for k in KEYS + ("agent_next_agentview",):
        if k in samples[0]:
            out[k] = torch.stack([torch.as_tensor(np.asarray(s[k])) for s in samples])
    out["instruction"] = [s.get("instruction") or None for s in samples]
    return out


def to_model(batch: dict, device: torch.device | str = "cpu") -> tuple[PolicyInputs, PolicyTargets]:
    dev = torch.device(device)
    demo = batch.get("demo_frames")
    has_demo = demo is not None and demo.ndim == 5 and demo.shape[1] > 0
    B = batch["agent_agentview"].shape[0]
    inp = PolicyInputs(
        agentview=images_to_float(batch["agent_agentview"].to(dev)),
        wrist=images_to_float(batch["agent_wrist"].to(dev)),
        proprio=batch["proprio"].to(dev, torch.float32),
        instruction=list(batch.get("instruction") or [None] * B),
    )
    if has_demo:
        T = demo.shape[1]
        inp.demo = images_to_float(demo.to(dev))
        inp.demo_time = torch.arange(T, device=dev, dtype=torch.float32)[None].expand(B, -1)
        inp.demo_len = torch.full((B,), float(T), device=dev)
    tg = PolicyTargets(
        demo_latents=batch["demo_latents"].to(dev, torch.long) if "demo_latents" in batch else None,
        agent_latents=batch["agent_latents"].to(dev, torch.long) if "agent_latents" in batch else None,
        actions=batch["actions"].to(dev, torch.float32) if "actions" in batch else None,
        progress=batch["progress"].to(dev, torch.float32) if "progress" in batch else None,
        next_agentview=images_to_float(batch["agent_next_agentview"].to(dev))
        if "agent_next_agentview" in batch
        else None,
    )
    return inp, tg


def dataset_statistics(dataset, max_samples: int = 2048, delta: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """Rows of actions [M, A] and proprio [M, P] from (up to) max_samples samples, for set_normalization.
    ``delta``: action rows relative to the sample's proprioception (the chunk's starting joints)."""
    n = min(len(dataset), max_samples)
    acts, props = [], []
    for i in range(n):
        s = dataset[i]
        a = torch.as_tensor(np.asarray(s["actions"]), dtype=torch.float32)  # [k, A]
        if delta:
            a = a - torch.as_tensor(np.asarray(s["proprio"]), dtype=torch.float32)[None, : a.shape[1]]
        acts.append(a)
        props.append(torch.as_tensor(np.asarray(s["proprio"]), dtype=torch.float32)[None])
    return torch.cat(acts, 0), torch.cat(props, 0)
