"""Latent actions over the semantic flow (policy v2's LAT): VQ codes of what the effector and the objects do between
two keyframes of a demo, with ViVLA's action-centric cycle consistency (A3C) across embodiments.

A *transition* is read from a ``SemanticFlow`` between two frames a < b (``transition_arrays``):

- context ``ctx`` (frame a): the effector tip (u, v) and per object slot (u, v) relative to the tip, L*a*b* colour,
  solid / flat and present; ``[B, CTX]`` with ``CTX = 2 + n_objects * OBJ_CTX``;
- motion ``mot`` (a -> b): the tip's displacement and per slot its displacement and whether the effector is in
  contact with it at b; ``[B, MOT]`` with ``MOT = 2 + n_objects * OBJ_MOT``.

``FlowLAT``: encoder E(ctx, mot) -> z_e [B, l_z, C] -> VQ codes [B, l_z]; decoder D(ctx, z_q) -> mot. A3C
(``FlowLATTrainer``): a code z_s of another embodiment's transition (the latent action buffer) is applied to this
transition's context, D(ctx, z_s) = generated motion, and E(ctx, generated) must give z_s back (cycle CE over code
distances, Eq. 4 of the paper); a discriminator on (ctx, mot) keeps the generated motions realistic (Eq. 5-6).
Objects are a set: a shared per-slot MLP, masked mean + max pooling (slot order carries no meaning).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from models.lat.buffer import LatentActionBuffer
from models.lat.trainer import cycle_loss
from models.lat.vq import VectorQuantizer, perplexity

#: per object slot in the context: (u, v) relative to the tip, L/100, a/128, b/128, solid, present
OBJ_CTX = 7
#: per object slot in the motion: (du, dv), contact at the end frame
OBJ_MOT = 3


@dataclass
class FlowLATConfig:
    """The flow LAT and how it trains (``FlowLATConfig()`` is the measured recipe)."""

    #: object slots per transition (more objects are dropped, fewer are padded and masked)
    n_objects: int = 6
    #: hidden width of every MLP
    hidden: int = 64
    #: latent action tokens per transition and the width of a code
    num_latent_tokens: int = 1
    code_dim: int = 16
    #: codebook size K
    codebook_size: int = 16
    #: VQ commitment weight (beta)
    beta: float = 0.25
    #: A3C cycle-consistency weight (0: no cycle term) and its temperature tau
    cycle_weight: float = 0.5
    tau: float = 1.0
    #: adversarial weight on the generated motions (0: no discriminator)
    adv_weight: float = 0.05
    #: batches of codes the latent action buffer keeps
    buffer_batches: int = 8
    #: optimiser steps, batch size, AdamW learning rate
    steps: int = 3000
    batch_size: int = 128
    lr: float = 2e-3
    #: a code whose usage (EMA) falls below this / K is re-initialised from the batch's encoder outputs, every
    #: ``restart_every`` steps (0: never)
    dead_code_threshold: float = 0.05
    restart_every: int = 100
    #: random seed (initialisation, batches, buffer samples)
    seed: int = 0

    def __post_init__(self) -> None:
        for f in (
            "n_objects",
            "hidden",
            "num_latent_tokens",
            "code_dim",
            "codebook_size",
            "buffer_batches",
            "steps",
            "batch_size",
        ):
            v = getattr(self, f)
            if not (isinstance(v, int) and v >= 1):
                raise ValueError(f"FlowLATConfig.{f} must be an int >= 1, got {v!r}")
        if not (isinstance(self.restart_every, int) and self.restart_every >= 0):
            raise ValueError(f"FlowLATConfig.restart_every must be an int >= 0, got {self.restart_every!r}")
        for f in ("beta", "cycle_weight", "adv_weight", "dead_code_threshold"):
            if not getattr(self, f) >= 0:
                raise ValueError(f"FlowLATConfig.{f} must be >= 0, got {getattr(self, f)!r}")
        for f in ("tau", "lr"):
            if not getattr(self, f) > 0:
                raise ValueError(f"FlowLATConfig.{f} must be > 0, got {getattr(self, f)!r}")

    @property
    def ctx_dim(self) -> int:
        return 2 + self.n_objects * OBJ_CTX

    @property
    def mot_dim(self) -> int:
        return 2 + self.n_objects * OBJ_MOT

    def to_dict(self) -> dict:
        return asdict(self)


# ---------------------------------------------------------------------------------------------------- data


def _fill(x: np.ndarray) -> np.ndarray:
    """[T, ...] with nan rows -> the nearest earlier valid row (else the first later one); all-nan stays nan."""
    x = np.array(x, np.float32)
    ok = np.isfinite(x.reshape(len(x), -1)).all(1)
    if not ok.any():
        return x
    idx = np.where(ok, np.arange(len(x)), 0)
    np.maximum.accumulate(idx, out=idx)
    first = int(np.argmax(ok))
    idx[:first] = first
    return x[idx]


def transition_arrays(flow, a: int, b: int, n_objects: int) -> tuple[np.ndarray, np.ndarray]:
    """A ``SemanticFlow``'s transition from frame a to frame b -> (ctx float32 [CTX], mot float32 [MOT]).
    Object slots are the flow's tracks in track order (a set: the model pools over them)."""
    T = flow.n_frames
    a, b = int(np.clip(a, 0, T - 1)), int(np.clip(b, 0, T - 1))
    eff = _fill(flow.effector_track)  # [T, 2]
    if not np.isfinite(eff).all():
        eff = np.full((T, 2), 0.5, np.float32)
    ctx = np.zeros(2 + n_objects * OBJ_CTX, np.float32)
    mot = np.zeros(2 + n_objects * OBJ_MOT, np.float32)
    ctx[:2] = eff[a]
    mot[:2] = eff[b] - eff[a]
    obj = flow.object_tracks  # [T, N, 2]
    contacts = flow.contacts  # [T, N]
    for i, tr in enumerate(flow.tracks[:n_objects]):
        track = _fill(obj[:, i])
        if not np.isfinite(track[a]).all():
            continue
        o, m = 2 + i * OBJ_CTX, 2 + i * OBJ_MOT
        ctx[o : o + 2] = track[a] - eff[a]
        ctx[o + 2 : o + 5] = np.asarray(tr.lab, np.float32) / np.array([100.0, 128.0, 128.0], np.float32)
        ctx[o + 5] = float(tr.solid)
        ctx[o + 6] = 1.0
        mot[m : m + 2] = track[b] - track[a] if np.isfinite(track[b]).all() else 0.0
        lo, hi = max(0, b - 2), min(T, b + 3)
        mot[m + 2] = float(contacts[lo:hi, i].any()) if contacts.size else 0.0
    return ctx, mot


def window_transitions(
    flow, window: int, max_windows: int, n_objects: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A demo's latent-action sequence: ViVLA's windows of H = ``window`` frames, ceil((T - 1) / H) of them so that
    the video's end is covered, the last one clipped at the final frame: transitions (kH, (k + 1)H) for
    k < max_windows -> ctx [max_windows, CTX], mot [max_windows, MOT], mask [max_windows] (True = a window of the
    video; the rest is padding)."""
    if window < 1 or max_windows < 1:
        raise ValueError(f"window and max_windows must be >= 1, got {window!r} and {max_windows!r}")
    ctx = np.zeros((max_windows, 2 + n_objects * OBJ_CTX), np.float32)
    mot = np.zeros((max_windows, 2 + n_objects * OBJ_MOT), np.float32)
    mask = np.zeros(max_windows, bool)
    T = int(flow.n_frames)
    n = -(-(T - 1) // window) if T > 1 else 0  # ceil((T - 1) / H) windows cover the video
    for k in range(min(max_windows, n)):
        ctx[k], mot[k] = transition_arrays(flow, k * window, min((k + 1) * window, T - 1), n_objects)
        mask[k] = True
    return ctx, mot, mask


def forward_transitions(flow, ends, n_objects: int) -> tuple[np.ndarray, np.ndarray]:
    """The agent's next latent action at every frame t: the transition (t, ends[t]) (e.g. the frame one window
    later, clipped at the last; at the last frame a zero motion) -> ctx [T, CTX], mot [T, MOT]."""
    T = int(flow.n_frames)
    ends = np.asarray(ends, int)
    if ends.shape != (T,) or (T and ((ends < np.arange(T)).any() or ends.max() > T - 1)):
        raise ValueError(f"ends must be {T} frame indices with t <= ends[t] <= {T - 1}, got {ends.tolist()!r}")
    ctx = np.zeros((T, 2 + n_objects * OBJ_CTX), np.float32)
    mot = np.zeros((T, 2 + n_objects * OBJ_MOT), np.float32)
    for t in range(T):
        ctx[t], mot[t] = transition_arrays(flow, t, int(ends[t]), n_objects)
    return ctx, mot


# ---------------------------------------------------------------------------------------------------- model


def _mlp(i: int, h: int, o: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(i, h), nn.GELU(), nn.Linear(h, h), nn.GELU(), nn.Linear(h, o))


class _SetEncoder(nn.Module):
    """(effector features [B, Fe], per-slot features [B, N, Fo], present [B, N]) -> [B, 3h]: the effector's
    embedding, the masked mean and the masked max of the slots' embeddings."""

    def __init__(self, fe: int, fo: int, h: int):
        super().__init__()
        self.eff, self.obj = _mlp(fe, h, h), _mlp(fo, h, h)

    def forward(self, e: torch.Tensor, o: torch.Tensor, present: torch.Tensor) -> torch.Tensor:
        he, ho = self.eff(e), self.obj(o)  # [B, h], [B, N, h]
        m = present[..., None].float()
        mean = (ho * m).sum(1) / m.sum(1).clamp_min(1.0)
        mx = ho.masked_fill(m == 0, -1e4).amax(1).masked_fill(m.sum(1) == 0, 0.0)
        return torch.cat([he, mean, mx], -1)


class FlowLAT(nn.Module):
    def __init__(self, cfg: FlowLATConfig):
        super().__init__()
        self.cfg = c = cfg
        h = c.hidden
        # encoder: the effector (ctx tip + its motion) and per slot (ctx + motion)
        self.enc_set = _SetEncoder(4, OBJ_CTX + OBJ_MOT, h)
        self.enc_out = _mlp(3 * h, h, c.num_latent_tokens * c.code_dim)
        self.vq = VectorQuantizer(c.codebook_size, c.code_dim)
        # decoder: the context set + the latent -> the tip's motion and per slot its motion
        self.dec_set = _SetEncoder(2, OBJ_CTX, h)
        self.dec_eff = _mlp(3 * h + c.num_latent_tokens * c.code_dim, h, 2)
        self.dec_obj = _mlp(OBJ_CTX + 3 * h + c.num_latent_tokens * c.code_dim, h, OBJ_MOT)

    # ------------------------------------------------------------ stages
    def split(self, ctx: torch.Tensor, mot: torch.Tensor | None = None):
        """ctx [B, CTX], mot [B, MOT] -> per part: tip ctx [B, 2], slots ctx [B, N, 7], present [B, N],
        tip motion [B, 2], slots motion [B, N, 3]"""
        N = self.cfg.n_objects
        oc = ctx[:, 2:].view(-1, N, OBJ_CTX)
        out = [ctx[:, :2], oc, oc[..., 6] > 0.5]
        if mot is not None:
            out += [mot[:, :2], mot[:, 2:].view(-1, N, OBJ_MOT)]
        return out

    def encode_continuous(self, ctx: torch.Tensor, mot: torch.Tensor) -> torch.Tensor:
        """-> z_e [B, l_z, C]"""
        te, oc, present, tm, om = self.split(ctx, mot)
        h = self.enc_set(torch.cat([te, tm], -1), torch.cat([oc, om], -1), present)  # [B, 3h]
        return self.enc_out(h).view(-1, self.cfg.num_latent_tokens, self.cfg.code_dim)

    def encode(self, ctx: torch.Tensor, mot: torch.Tensor) -> torch.Tensor:
        """-> codes Long [B, l_z]"""
        return self.vq.quantize_codes(self.encode_continuous(ctx, mot))

    def decode(self, ctx: torch.Tensor, z_q: torch.Tensor) -> torch.Tensor:
        """ctx [B, CTX], z_q [B, l_z, C] -> motion [B, MOT] (absent slots: zeros)"""
        te, oc, present = self.split(ctx)
        z = z_q.reshape(z_q.shape[0], -1)  # [B, l_z * C]
        h = torch.cat([self.dec_set(te, oc, present), z], -1)  # [B, 3h + l_z C]
        eff = self.dec_eff(h)  # [B, 2]
        N = self.cfg.n_objects
        obj = self.dec_obj(torch.cat([oc, h[:, None].expand(-1, N, -1)], -1))  # [B, N, 3]
        obj = torch.cat([obj[..., :2], torch.sigmoid(obj[..., 2:])], -1) * present[..., None].float()
        return torch.cat([eff, obj.reshape(obj.shape[0], -1)], -1)

    def forward(self, ctx: torch.Tensor, mot: torch.Tensor, update_usage: bool = False):
        z_e = self.encode_continuous(ctx, mot)
        z_q, codes, vq_losses = self.vq(z_e, update_usage=update_usage)
        return z_e, z_q, codes, vq_losses, self.decode(ctx, z_q)


def motion_loss(pred: torch.Tensor, mot: torch.Tensor, n_objects: int) -> torch.Tensor:
    """Smooth-L1 on the displacements (x10: they are ~0.1 of the image) + BCE on the end contacts."""
    pe, po = pred[:, :2], pred[:, 2:].view(-1, n_objects, OBJ_MOT)
    te, to = mot[:, :2], mot[:, 2:].view(-1, n_objects, OBJ_MOT)
    disp = F.smooth_l1_loss(10 * pe, 10 * te) + F.smooth_l1_loss(10 * po[..., :2], 10 * to[..., :2])
    return disp + F.binary_cross_entropy(po[..., 2].clamp(1e-4, 1 - 1e-4), to[..., 2])


class FlowLATTrainer:
    """Reconstruction + VQ, and with ``cycle_weight`` > 0 A3C's cycle term over the latent action buffer, with
    ``adv_weight`` > 0 a discriminator on (context, motion)."""

    def __init__(self, model: FlowLAT):
        c = model.cfg
        self.model, self.cfg = model, c
        self.opt = torch.optim.AdamW(model.parameters(), lr=c.lr, weight_decay=1e-4)
        self.disc = _mlp(c.ctx_dim + c.mot_dim, c.hidden, 1) if c.adv_weight > 0 else None
        self.dopt = torch.optim.AdamW(self.disc.parameters(), lr=c.lr) if self.disc is not None else None
        self.buffer = LatentActionBuffer(c.buffer_batches)
        self.g = torch.Generator().manual_seed(c.seed)

    def step(self, ctx: torch.Tensor, mot: torch.Tensor, emb: torch.Tensor) -> dict:
        c, m = self.cfg, self.model
        z_e, z_q, codes, vq, recon = m(ctx, mot, update_usage=True)
        loss = motion_loss(recon, mot, c.n_objects) + vq["codebook"] + c.beta * vq["commitment"]
        out = {
            "recon": float(motion_loss(recon.detach(), mot, c.n_objects)),
            "perplexity": float(perplexity(codes, c.codebook_size)),
        }
        if (c.cycle_weight > 0 or c.adv_weight > 0) and len(self.buffer):
            z_codes, _ = self.buffer.sample(emb, cross_embodiment=True, generator=self.g)  # [B, l_z]
            gen = m.decode(ctx, m.vq.lookup(z_codes))  # [B, MOT]: another embodiment's action in this context
            if c.cycle_weight > 0:
                lc, acc = cycle_loss(m.encode_continuous(ctx, gen), z_codes, m.vq.codebook, c.tau)
                loss = loss + c.cycle_weight * lc
                out["cycle_acc"] = float(acc)
            if self.disc is not None:
                real = torch.cat([ctx, mot], -1)
                fake = torch.cat([ctx, gen], -1)
                dl = F.binary_cross_entropy_with_logits(
                    self.disc(real), torch.ones(len(real), 1)
                ) + F.binary_cross_entropy_with_logits(self.disc(fake.detach()), torch.zeros(len(fake), 1))
                self.dopt.zero_grad(set_to_none=True)
                dl.backward()
                self.dopt.step()
                loss = loss + c.adv_weight * F.binary_cross_entropy_with_logits(
                    self.disc(fake), torch.ones(len(fake), 1)
                )
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(m.parameters(), 1.0)
        self.opt.step()
        self.buffer.push(codes, emb)
        self.n_steps = getattr(self, "n_steps", 0) + 1
        if c.restart_every and self.n_steps % c.restart_every == 0:
            out["restarted"] = m.vq.restart_dead_codes(z_e.detach(), c.dead_code_threshold, self.g)
        if self.disc is not None:  # the generator step must not train the discriminator
            self.disc.zero_grad(set_to_none=True)
        out["loss"] = float(loss.detach())
        return out


def train_flow_lat(ctx: np.ndarray, mot: np.ndarray, emb: np.ndarray, cfg: FlowLATConfig) -> tuple[FlowLAT, list]:
    """Train on transitions ctx [M, CTX], mot [M, MOT], embodiment ids [M] -> (model in eval mode, curve)."""
    torch.manual_seed(cfg.seed)
    model = FlowLAT(cfg)
    tr = FlowLATTrainer(model)
    X, Y, E = (
        torch.as_tensor(ctx, dtype=torch.float32),
        torch.as_tensor(mot, dtype=torch.float32),
        torch.as_tensor(emb, dtype=torch.long),
    )
    curve = []
    for s in range(cfg.steps):
        idx = torch.randint(len(X), (cfg.batch_size,), generator=tr.g)
        st = tr.step(X[idx], Y[idx], E[idx])
        if s % 100 == 0 or s == cfg.steps - 1:
            curve.append({"step": s, **{k: round(v, 4) for k, v in st.items()}})
    return model.eval(), curve


def code_agreement(codes: np.ndarray, keys: list, emb: np.ndarray, K: int) -> dict:
    """How often the same task step shown by two embodiments gets the same code, against chance.

    codes [M] (one latent token), keys [M] (the task step a transition shows: the same key = the same step of the
    same task in the same layout), emb [M] -> per embodiment pair: agreement, chance (from the two embodiments'
    code frequencies) and kappa = (agreement - chance) / (1 - chance); their means; codes in use."""
    names = sorted(set(int(e) for e in emb))
    by = {}
    for c, k, e in zip(codes, keys, emb):
        by.setdefault(k, {})[int(e)] = int(c)
    pairs = {}
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            both = [(v[a], v[b]) for v in by.values() if a in v and b in v]
            if not both:
                continue
            ca, cb = np.array([x for x, _ in both]), np.array([y for _, y in both])
            agree = float((ca == cb).mean())
            pa, pb = np.bincount(ca, minlength=K) / len(ca), np.bincount(cb, minlength=K) / len(cb)
            chance = float((pa * pb).sum())
            kappa = (agree - chance) / (1 - chance) if chance < 1 else 0.0
            pairs[f"{a}-{b}"] = {
                "n": len(both),
                "agreement": round(agree, 4),
                "chance": round(chance, 4),
                "kappa": round(kappa, 4),
            }
    mean = lambda k: round(float(np.mean([p[k] for p in pairs.values()])), 4) if pairs else None  # noqa: E731
    return {
        "pairs": pairs,
        "agreement": mean("agreement"),
        "chance": mean("chance"),
        "kappa": mean("kappa"),
        "codes_used": int(len(np.unique(codes))),
    }


__all__ = [
    "FlowLATConfig",
    "FlowLAT",
    "FlowLATTrainer",
    "transition_arrays",
    "window_transitions",
    "forward_transitions",
    "train_flow_lat",
    "code_agreement",
    "motion_loss",
]
