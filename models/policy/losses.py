"""Training objectives of the ViVLA policy (paper Sec. III-B and IV).

Per batch, one *mode* is drawn: fine-grained action reasoning with p = ``p_demo_only`` (the demo alone, only its
latent actions are predicted), the demo dropped with p = ``p_drop_demo`` (agent latents + actions from the
observations and instruction alone), otherwise the full task (demo latents, agent latents, robot actions). In
training, temporal and spatial masking ratios are drawn from U[0, mask_*_max].

Losses: latent action cross-entropy over all predicted codes (Eq. 9, averaged over tokens), L1 on the normalised
action chunk, START-token cross-entropy (the block lengths n), progress MSE on the sigmoid output (it can
reach 0, unlike BCE on soft targets), temporal localization cross-entropy
(auxiliary pass) and, when enabled, the future-flow MSE.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .model import PolicyInputs, PolicyTargets, ViVLA


def _u(generator: torch.Generator | None) -> float:
    return float(torch.rand((), generator=generator).item())


def sample_mode(model: ViVLA, has_demo: bool, generator: torch.Generator | None = None) -> str:
    cfg = model.cfg
    if not has_demo:
        return "no_demo"
    u = _u(generator)
    if u < cfg.p_demo_only:
        return "demo_only"
    if u < cfg.p_demo_only + cfg.p_drop_demo:
        return "no_demo"
    return "full"


def plan_for(model: ViVLA, mode: str, targets: PolicyTargets) -> list[tuple[str, int]]:
    cfg = model.cfg
    plan = []
    if mode in ("full", "demo_only"):
        n_v = targets.demo_latents.shape[1] * targets.demo_latents.shape[2]
        if n_v > cfg.max_n:
            raise ValueError(
                f"demo has {targets.demo_latents.shape[1]} latent steps x l_z = {n_v} tokens > max_n {cfg.max_n}"
            )
        plan.append(("demo_lat", n_v))
    if mode in ("full", "no_demo"):
        plan += [("agent_lat", targets.agent_latents.shape[1]), ("act", cfg.chunk_size)]
    return plan


def localization_target(info: dict, inp: PolicyInputs, targets: PolicyTargets, demo_len: torch.Tensor) -> torch.Tensor:
    """Index of the kept demo frame closest in time to where the agent is (progress * (demo length - 1))."""
    t_agent = targets.progress.float() * (demo_len - 1)  # [B]
    return (info["demo_time"].float() - t_agent[:, None]).abs().argmin(1)  # [B]


def flow_target(model: ViVLA, cur: torch.Tensor, nxt: torch.Tensor) -> torch.Tensor:
    """Coarse future motion: mean |next - current| per ViT patch -> [B, Np]."""
    vit = model.frames.vision
    s = vit.cfg.img_size
    cur = F.interpolate(cur, size=(s, s), mode="bilinear", align_corners=False)
    nxt = F.interpolate(nxt, size=(s, s), mode="bilinear", align_corners=False)
    return vit.patchify((nxt - cur).abs()).mean(-1)


def compute_losses(
    model: ViVLA,
    inp: PolicyInputs,
    targets: PolicyTargets,
    mode: str | None = None,
    masking: bool | None = None,
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, dict]:
    """-> (total loss, metrics dict of floats). ``mode``/``masking`` default to random draws in training."""
    cfg = model.cfg
    mode = mode or (
        sample_mode(model, inp.has_demo, generator) if model.training else ("full" if inp.has_demo else "no_demo")
    )
    masking = model.training if masking is None else masking
    tr = _u(generator) * cfg.mask_time_max if masking else 0.0
    sr = _u(generator) * cfg.mask_space_max if masking else 0.0
    plan = plan_for(model, mode, targets)
    out = model.forward_outputs(inp, plan, mode, targets, None, tr, sr, generator)
    m: dict = {"mode_" + mode: 1.0, "mask_time": tr, "mask_space": sr}
    terms = []
    # ---- latent action cross-entropy (Eq. 9) over every predicted code
    lat_logits, lat_tgt = [], []
    if "demo_lat_logits" in out:
        lat_logits.append(out["demo_lat_logits"])
        lat_tgt.append(targets.demo_latents.flatten(1))
    if "agent_lat_logits" in out:
        lat_logits.append(out["agent_lat_logits"])
        lat_tgt.append(targets.agent_latents)
    logits, tgt = torch.cat(lat_logits, 1), torch.cat(lat_tgt, 1)  # [B, n, K], [B, n]
    l_lat = F.cross_entropy(logits.flatten(0, 1), tgt.flatten())
    terms.append(cfg.w_latent * l_lat)
    m["loss_latent"] = l_lat.item()
    for kind in ("demo_lat", "agent_lat"):
        if f"{kind}_logits" in out:
            t = targets.demo_latents.flatten(1) if kind == "demo_lat" else targets.agent_latents
            m[f"acc_{kind}"] = (out[f"{kind}_logits"].argmax(-1) == t).float().mean().item()
    # ---- L1 on the normalised action chunk
    if "act" in out:
        l_act = (out["act"] - model.normalize_actions(targets.actions, inp.proprio)).abs().mean()
        terms.append(cfg.w_action * l_act)
        m["loss_action"] = l_act.item()
    # ---- START tokens (block kind and length n)
    l_start = 0.0
    for kind, n, lg in out["start_logits"]:
        cls = torch.full(
            (lg.shape[0],), model.vocab.start_class("act" if kind == "act" else "lact", n), device=lg.device
        )
        l_start = l_start + F.cross_entropy(lg, cls)
    l_start = l_start / len(out["start_logits"])
    terms.append(cfg.w_start * l_start)
    m["loss_start"] = l_start.item()
    # ---- progress
    if out["progress_logit"] is not None and targets.progress is not None:
        l_prog = F.mse_loss(torch.sigmoid(out["progress_logit"]), targets.progress.float())
        terms.append(cfg.w_progress * l_prog)
        m["loss_progress"] = l_prog.item()
    # ---- temporal localization (auxiliary pass on the same demo tokens)
    info = out["info"]
    if cfg.temporal_localization and mode == "full" and "demo_tokens" in info and targets.progress is not None:
        loc = model.localization_logits(info, inp, generator)  # [B, Tk]
        tgt_loc = localization_target(info, inp, targets, model._demo_len(inp))
        l_loc = F.cross_entropy(loc, tgt_loc)
        terms.append(cfg.w_localization * l_loc)
        m["loss_localization"] = l_loc.item()
        m["acc_localization"] = (loc.argmax(-1) == tgt_loc).float().mean().item()
    # ---- future flow (optional)
    if model.flow_head is not None and targets.next_agentview is not None and mode != "demo_only":
        l_flow = F.mse_loss(model.flow_head(out["h_eop"]), flow_target(model, inp.agentview, targets.next_agentview))
        terms.append(cfg.w_flow * l_flow)
        m["loss_flow"] = l_flow.item()
    loss = sum(terms)
    m["loss"] = loss.item()
    return loss, m
