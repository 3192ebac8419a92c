"""Training of policy v2 (``TokenViVLA``) on a ``vivla datagen tokens`` dataset (CPU, a step budget).

Each step: ``batch_size`` agent samples, each with the demo of its own episode (a demo of the same task by some
embodiment in another layout), for the plan, stage and chunk losses; plus ``plan_batch_size`` extra (demo, scene)
pairs for the plan head alone: any demo with the first-frame scene of any episode whose slots hold the demo task's
objects (the same scene with many tasks, the same task in many scenes). Instructions are dropped with
``p_drop_instruction``; demos with ``p_drop_demo`` (the instruction then stays). The action side sees the true plan
and stage with ``p_teacher`` (else the predicted ones, detached). A model with ``latent_actions`` also learns the
flow LAT's codes (``token_lat.latent_targets``): the demo's latent-action sequence (samples with their demo) and
the agent's next latent action (every sample), cross-entropy weighted by ``w_latent``.
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from models.tokenpolicy.config import TokenPolicyConfig, TokenTrainConfig
from models.tokenpolicy.features import instruction_ids
from models.tokenpolicy.model import TokenInputs, TokenViVLA, one_hot_roles

GRIPPER_SCALE = 0.08


def held_out_structure(task, colour_map: dict[str, str]) -> bool:
    """Whether ``task`` with its colours renamed by ``colour_map`` is a held-out combination of the suite (the rules
    of ``sim_bridge.tasks``: ordered pairs in touch sequences, (object, goal) pairs in push / pick-place). A colour
    permutation is only used for augmentation when the task it makes is not held out: no unseen combination is
    ever shown in training."""
    from sim_bridge.tasks import COLOURS, HELD_OUT_PAIRS, HELD_OUT_PLACE_SHIFT, HELD_OUT_PUSH_SHIFT

    pal = list(COLOURS)
    r = {k: (colour_map[c], sh) for k, (c, sh) in task.roles.items()}
    if task.template in ("touch2", "touch3"):
        seq = [r[k][0] for k in ("first", "second", "third") if k in r]
        return any((a, b) in HELD_OUT_PAIRS for a, b in zip(seq, seq[1:]))
    if task.template == "push":
        (c, sh), t = r["pushed"], r["goal"][0]
        return pal[(pal.index(c) + HELD_OUT_PUSH_SHIFT[sh]) % len(pal)] == t
    if task.template == "pick_place":
        (c, sh), b = r["picked"], r["support"][0]
        return pal[(pal.index(c) + HELD_OUT_PLACE_SHIFT[sh]) % len(pal)] == b
    return False


class TokenDataset:
    """The dataset as tensors, with the (demo, scene) pairing tables."""

    def __init__(self, data: dict, val_fraction: float, seed: int):
        from sim_bridge.tasks import get_task
        from vivla_ros.learning.token_data import MAX_STEPS, step_labels

        self.meta = data["meta"]
        E = len(self.meta)
        rng = np.random.default_rng(seed)
        val = np.zeros(E, bool)
        n_val = max(1, int(round(val_fraction * E))) if val_fraction > 0 else 0
        val[rng.permutation(E)[:n_val]] = True
        self.val_episodes = val
        t = lambda a, dt=torch.float32: torch.as_tensor(np.asarray(a), dtype=dt)  # noqa: E731
        self.demo = {
            k: t(data["demo_" + k], torch.bool if k.endswith("mask") else torch.float32)
            for k in ("tracks", "track_mask", "keyframes", "keyframe_mask")
        }
        self.words = torch.stack([torch.as_tensor(instruction_ids(get_task(m["task"]).instruction)) for m in self.meta])
        self.scene, self.scene_mask = t(data["scene"]), t(data["scene_mask"], torch.bool)
        self.slots, self.agent = t(data["slots"]), t(data["agent"])
        self.chunk, self.stage = t(data["chunk"]), t(data["stage"], torch.long)
        self.episode = t(data["episode"], torch.long)
        self.prim, self.obj, self.goal = (t(data[k], torch.long) for k in ("ep_prim", "ep_obj", "ep_goal"))
        first = np.full(E, -1)
        for i, e in enumerate(data["episode"]):
            if first[e] < 0:
                first[e] = i
        self.first_sample = first
        # plan-only pairs: demo episode d x scene episode e, where e's slots hold d's task objects
        pairs, labels = [], []
        for d, md in enumerate(self.meta):
            task = get_task(md["task"])
            need = [o.name for o in task.objects]
            for e, me in enumerate(self.meta):
                if first[e] < 0 or val[d] != val[e] or not all(n in me["slot_names"] for n in need):
                    continue
                pairs.append((d, e))
                labels.append(step_labels(task, me["slot_names"]))
        self.pairs = torch.as_tensor(np.array(pairs, np.int64).reshape(-1, 2))
        # none when no scene holds every object of any demo's task (a tiny or badly perceived dataset)
        self.pair_labels = tuple(
            torch.as_tensor(np.stack([lab[i] for lab in labels]) if labels else np.zeros((0, MAX_STEPS), np.int64))
            for i in range(3)
        )
        self._colour_tables(data, seed)
        self.train_idx = torch.as_tensor(np.nonzero(~val[data["episode"]])[0])
        self.val_idx = torch.as_tensor(np.nonzero(val[data["episode"]])[0])
        self.train_pairs = torch.as_tensor(np.nonzero(~val[self.pairs[:, 0].numpy()])[0]) if len(pairs) else None
        self.demo_codes = self.agent_codes = None

    def set_latent_targets(self, demo_codes: np.ndarray, agent_codes: np.ndarray) -> None:
        """The LAT's codes: per episode its demo's windows [E, W] (-1 = none), per sample its next one [N]."""
        if demo_codes.shape[0] != len(self.meta) or agent_codes.shape != (len(self.episode),):
            raise ValueError(
                f"latent targets {demo_codes.shape} / {agent_codes.shape} do not fit {len(self.meta)} episodes and "
                f"{len(self.episode)} samples"
            )
        self.demo_codes = torch.as_tensor(demo_codes, dtype=torch.long)
        self.agent_codes = torch.as_tensor(agent_codes, dtype=torch.long)

    def _colour_tables(self, data: dict, seed: int, n_perms: int = 400) -> None:
        """Colour-permutation augmentation: the perceived mean L*a*b* of every palette colour (solid / flat, from
        the slots the datagen matched to sim objects), every demo track's and scene slot's colour class, and per
        episode the permutations that keep its task a seen combination."""
        from models.tokenpolicy.features import SCENE_FEATURES, VOCAB
        from sim_bridge.tasks import COLOURS, get_task

        pal = list(COLOURS)
        sl = [SCENE_FEATURES.index(k) for k in ("L", "a", "b")]
        self.scene_lab_cols = sl
        E, S = len(self.meta), self.scene.shape[1]
        mu = np.zeros((2, len(pal), 3))
        cnt = np.zeros((2, len(pal)))
        for e, m in enumerate(self.meta):
            i = self.first_sample[e]
            if i < 0:
                continue
            for j, name in enumerate(m["slot_names"]):
                if name is None or j >= S:
                    continue
                kind = 0 if not name.endswith("_target") else 1
                c = pal.index(name.split("_")[0])
                mu[kind, c] += self.scene[i, j, sl].numpy()
                cnt[kind, c] += 1
        mu /= np.maximum(cnt, 1)[..., None]
        self.mu = torch.as_tensor(mu, dtype=torch.float32)  # [2 (solid, flat), 6, 3]

        def nearest(lab, solid):  # lab [..., 3], solid [...] bool -> colour index
            k = (~solid).long()
            d = (lab[..., None, :] - self.mu[k]).norm(dim=-1)
            return d.argmin(-1)

        tr = self.demo["tracks"]
        self.demo_colour = nearest(tr[..., 0:3], tr[..., 3] > 0.5)  # [E, Nt]
        sc = self.scene
        self.scene_colour = nearest(sc[..., sl], sc[..., SCENE_FEATURES.index("solid")] > 0.5)  # [n, S]
        rng = np.random.default_rng(seed + 17)
        perms = [np.arange(len(pal))] + [rng.permutation(len(pal)) for _ in range(n_perms - 1)]
        self.perms = torch.as_tensor(np.stack(perms))  # [n_perms, 6]
        ok = np.zeros((E, n_perms), bool)
        for e, m in enumerate(self.meta):
            task = get_task(m["task"])
            for k, pm in enumerate(perms):
                ok[e, k] = not held_out_structure(task, {pal[i]: pal[pm[i]] for i in range(len(pal))})
        self.perm_ok = torch.as_tensor(ok, dtype=torch.float32)
        word_map = np.arange(len(VOCAB))
        self.colour_word_ids = torch.as_tensor([VOCAB.index(c) for c in pal])
        self.word_map = torch.as_tensor(word_map)

    def permute_colours(
        self, x: TokenInputs, demo_ep, scene_sample, demo_task_ep, p: float, g: torch.Generator
    ) -> TokenInputs:
        """Recolour demo and scene consistently by a permutation that keeps the task seen (prob. ``p``)."""
        n = len(demo_ep)
        k = torch.multinomial(self.perm_ok[demo_task_ep], 1, generator=g)[:, 0]
        k = torch.where(torch.rand(n, generator=g) < p, k, torch.zeros_like(k))
        pm = self.perms[k]  # [n, 6]
        dc = self.demo_colour[demo_ep]  # [n, Nt]
        solid = x.demo_tracks[..., 3] > 0.5
        kind = (~solid).long()
        new = torch.gather(pm, 1, dc)
        delta = self.mu[kind, new] - self.mu[kind, dc]  # [n, Nt, 3]
        tracks = x.demo_tracks.clone()
        tracks[..., 0:3] += delta
        sc = self.scene_colour[scene_sample]  # [n, S]
        from models.tokenpolicy.features import SCENE_FEATURES

        skind = (~(x.scene[..., SCENE_FEATURES.index("solid")] > 0.5)).long()
        snew = torch.gather(pm, 1, sc)
        scene = x.scene.clone()
        scene[..., self.scene_lab_cols] += self.mu[skind, snew] - self.mu[skind, sc]
        words = x.words.clone()
        for ci, wid in enumerate(self.colour_word_ids.tolist()):
            words = torch.where(x.words == wid, self.colour_word_ids[pm[:, ci]][:, None], words)
        return TokenInputs(
            tracks,
            x.demo_track_mask,
            x.demo_keyframes,
            x.demo_keyframe_mask,
            scene,
            x.scene_mask,
            words,
            x.slots,
            x.agent,
        )

    def inputs(self, demo_ep, scene_sample, agent_sample, words, drop_demo) -> TokenInputs:
        dm = {k: v[demo_ep] for k, v in self.demo.items()}
        dm["track_mask"] = dm["track_mask"] & ~drop_demo[:, None]
        dm["keyframe_mask"] = dm["keyframe_mask"] & ~drop_demo[:, None]
        return TokenInputs(
            dm["tracks"],
            dm["track_mask"],
            dm["keyframes"],
            dm["keyframe_mask"],
            self.scene[scene_sample],
            self.scene_mask[scene_sample],
            words,
            None if agent_sample is None else self.slots[agent_sample],
            None if agent_sample is None else self.agent[agent_sample],
        )


def _drops(n: int, cfg: TokenTrainConfig, g: torch.Generator):
    drop_demo = torch.rand(n, generator=g) < cfg.p_drop_demo
    drop_instr = (torch.rand(n, generator=g) < cfg.p_drop_instruction) & ~drop_demo
    return drop_demo, drop_instr


def plan_losses(out: dict, prim, obj, goal) -> tuple[torch.Tensor, dict]:
    P = prim.shape[1]
    lp = F.cross_entropy(out["prim"].reshape(-1, out["prim"].shape[-1]), prim.reshape(-1))
    has_obj = (prim > 0) & (obj >= 0)
    has_goal = ((prim == 2) | (prim == 4)) & (goal >= 0)
    # (no target of a kind in the batch: a zero loss; the logits hold -inf-like masked entries, so not logits * 0)
    lo = F.cross_entropy(out["obj"][has_obj], obj[has_obj]) if has_obj.any() else lp.new_zeros(())
    lg = F.cross_entropy(out["goal"][has_goal], goal[has_goal]) if has_goal.any() else lp.new_zeros(())
    with torch.no_grad():
        ok = (
            (out["prim"].argmax(-1) == prim)
            & (~has_obj | (out["obj"].argmax(-1) == obj))
            & (~has_goal | (out["goal"].argmax(-1) == goal))
        )
        acc = ok.all(1).float().mean().item()
    return lp + lo + lg, {
        "plan_acc": acc,
        "prim_loss": lp.item(),
        "obj_loss": lo.item(),
        "goal_loss": lg.item(),
        "P": P,
    }


def latent_losses(demo_logits, agent_logits, demo_codes, agent_codes, drop_demo) -> tuple[torch.Tensor, dict]:
    """demo_logits [B, W, K] vs demo_codes [B, W'] (-1 = no window; the demo's windows only where it was shown),
    agent_logits [B, K] vs agent_codes [B] -> (the two cross-entropies summed, accuracies)."""
    W = min(demo_logits.shape[1], demo_codes.shape[1])
    dl, dc = demo_logits[:, :W], demo_codes[:, :W]
    has = (dc >= 0) & ~drop_demo[:, None]
    ld = F.cross_entropy(dl[has], dc[has]) if has.any() else dl.new_zeros(())
    la = F.cross_entropy(agent_logits, agent_codes)
    with torch.no_grad():
        st = {"agent_latent_acc": (agent_logits.argmax(-1) == agent_codes).float().mean().item()}
        if has.any():  # (a batch whose demos were all dropped has no demo windows to score)
            st["demo_latent_acc"] = (dl.argmax(-1) == dc)[has].float().mean().item()
    return ld + la, {**st, "latent_loss": (ld + la).item()}


def batch_loss(
    model: TokenViVLA,
    ds: TokenDataset,
    idx: torch.Tensor,
    cfg: TokenTrainConfig,
    g: torch.Generator,
    pair_idx: torch.Tensor | None = None,
    teacher: bool = True,
) -> tuple[torch.Tensor, dict]:
    c = model.config
    ep = ds.episode[idx]
    n = len(idx)
    drop_demo, drop_instr = _drops(n, cfg, g)
    words = ds.words[ep] * ~drop_instr[:, None]
    x = ds.inputs(ep, idx, idx, words, drop_demo)
    if cfg.p_recolour > 0:
        x = ds.permute_colours(x, ep, idx, ep, cfg.p_recolour, g)
    plan = model.encode_plan(x)
    prim, obj, goal = ds.prim[ep], ds.obj[ep], ds.goal[ep]
    lplan, stats = plan_losses(plan, prim, obj, goal)
    roles = {k: F.softmax(plan[k], -1).detach() for k in ("prim", "obj", "goal")}
    stage_oh = F.one_hot(ds.stage[idx], c.max_steps + 1).float()
    if teacher:
        tf = torch.rand(n, generator=g) < cfg.p_teacher
        true = one_hot_roles(prim, obj, goal, c.n_primitives, c.max_slots)
        roles = {k: torch.where(tf.view(-1, *([1] * (v.dim() - 1))), true[k], v) for k, v in roles.items()}
        out = model.decode_action(x, plan, roles, lambda ps: torch.where(tf[:, None], stage_oh, ps))
    else:
        out = model.decode_action(x, plan)
    lstage = F.cross_entropy(out["stage"], ds.stage[idx])
    target = ds.chunk[idx].clone()
    target[..., :3] /= c.position_scale
    target[..., 3] /= GRIPPER_SCALE
    lchunk = F.smooth_l1_loss(out["chunk"], target, beta=0.05)
    loss = cfg.w_plan * lplan + cfg.w_stage * lstage + cfg.w_chunk * lchunk
    if c.latent_actions:
        if ds.demo_codes is None:
            raise ValueError("a model with latent_actions needs the dataset's latent targets (set_latent_targets)")
        llat, lst = latent_losses(
            plan["demo_latents"], out["agent_latent"], ds.demo_codes[ep], ds.agent_codes[idx], drop_demo
        )
        loss = loss + cfg.w_latent * llat
        stats.update(lst)
    with torch.no_grad():
        err = (out["chunk"][..., :3] - target[..., :3]).norm(dim=-1).mean().item() * c.position_scale
        stats.update(
            stage_acc=(out["stage"].argmax(-1) == ds.stage[idx]).float().mean().item(),
            chunk_err_cm=100 * err,
            stage_loss=lstage.item(),
            chunk_loss=lchunk.item(),
        )
    if pair_idx is not None and len(pair_idx):
        d, e = ds.pairs[pair_idx, 0], ds.pairs[pair_idx, 1]
        m = len(pair_idx)
        dd, di = _drops(m, cfg, g)
        first = torch.as_tensor(ds.first_sample[e.numpy()])
        xs = ds.inputs(d, first, None, ds.words[d] * ~di[:, None], dd)
        if cfg.p_recolour > 0:
            xs = ds.permute_colours(xs, d, first, d, cfg.p_recolour, g)
        pp = model.encode_plan(xs)
        lp2, st2 = plan_losses(pp, *(lab[pair_idx] for lab in ds.pair_labels))
        loss = loss + cfg.w_plan * lp2
        stats["pair_plan_acc"] = st2["plan_acc"]
    stats["loss"] = loss.item()
    return loss, stats


@torch.no_grad()
def evaluate_offline(model: TokenViVLA, ds: TokenDataset, cfg: TokenTrainConfig, seed: int = 123) -> dict:
    """Validation episodes, no instruction, predicted plan and stage (the closed-loop path)."""
    if not len(ds.val_idx):
        return {}
    g = torch.Generator().manual_seed(seed)
    vcfg = TokenTrainConfig(**{**cfg.__dict__, "p_drop_instruction": 1.0, "p_drop_demo": 0.0, "p_recolour": 0.0})
    model.eval()
    _, st = batch_loss(model, ds, ds.val_idx, vcfg, g, teacher=False)
    model.train()
    return {f"val_{k}": round(v, 4) for k, v in st.items() if k != "P"}


def train_token_policy(
    data_root: Path,
    out: Path,
    cfg: TokenTrainConfig,
    model_cfg: TokenPolicyConfig | None = None,
    progress: bool = True,
    provenance: dict | None = None,
    init: Path | None = None,
    lat: Path | None = None,
) -> dict:
    """Train policy v2 on the shards under ``data_root`` -> checkpoint ``out``; returns its meta.

    ``init``: a token-policy checkpoint to start from (a fine-tuning round, e.g. after a DAgger round); its model
    config is used (``model_cfg`` must then be None) and its path and meta's role are recorded in the new meta.
    ``lat``: the flow LAT checkpoint whose codes are the latent-action targets (a model with ``latent_actions``)."""
    from models.checkpoint import save_checkpoint
    from vivla_ros.learning.token_data import load_dataset

    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    t0 = time.time()
    data = load_dataset(Path(data_root))
    ds = TokenDataset(data, cfg.val_fraction, cfg.seed)
    init_meta = None
    if init is not None:
        from models.tokenpolicy.io import load_token_policy

        if model_cfg is not None:
            raise ValueError("train_token_policy: pass either init or model_cfg, not both")
        model, init_meta = load_token_policy(init)
        model.train()
        model_cfg = model.config
    else:
        model_cfg = model_cfg or TokenPolicyConfig()
        model = TokenViVLA(model_cfg)
    if model_cfg.latent_actions:
        from vivla_ros.learning.token_lat import has_latents, latent_targets, load_lat

        if lat is None or not has_latents(data):
            raise ValueError(
                "train_token_policy: a model with latent_actions needs lat (a flow LAT checkpoint) and shards "
                f"recorded with latents=True (lat={lat!r}, latent transitions present: {has_latents(data)})"
            )
        lat_model, _ = load_lat(lat)
        if lat_model.cfg.codebook_size != model_cfg.latent_codebook:
            raise ValueError(
                f"train_token_policy: the LAT has {lat_model.cfg.codebook_size} codes, the model "
                f"latent_codebook={model_cfg.latent_codebook}"
            )
        ds.set_latent_targets(*latent_targets(lat_model, data))
    if not cfg.train_plan:
        if init is None:
            raise ValueError("train_token_policy: train_plan=False freezes the plan side, which needs init")
        for p in model.plan_parameters():
            p.requires_grad_(False)
    opt = torch.optim.AdamW(
        [p for p in model.parameters() if p.requires_grad], lr=cfg.lr, weight_decay=cfg.weight_decay
    )
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: min(1.0, (s + 1) / cfg.warmup_steps) * 0.5 * (1 + math.cos(math.pi * min(1.0, s / cfg.steps)))
    )
    g = torch.Generator().manual_seed(cfg.seed)
    from tqdm import tqdm

    bar = (
        tqdm(
            range(cfg.steps),
            desc="train token policy",
            file=sys.stderr,
            dynamic_ncols=True,
            disable=not progress,
        )
        if tqdm
        else range(cfg.steps)
    )
    curve = []
    for step in bar:
        idx = ds.train_idx[torch.randint(len(ds.train_idx), (cfg.batch_size,), generator=g)]
        pidx = None
        if cfg.train_plan and ds.train_pairs is not None and len(ds.train_pairs):
            pidx = ds.train_pairs[torch.randint(len(ds.train_pairs), (cfg.plan_batch_size,), generator=g)]
        loss, st = batch_loss(model, ds, idx, cfg, g, pidx)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        sched.step()
        if step % 50 == 0 or step == cfg.steps - 1:
            curve.append({"step": step, **{k: round(v, 4) for k, v in st.items() if k != "P"}})
            if hasattr(bar, "set_postfix_str"):
                bar.set_postfix_str(
                    f"loss {st['loss']:.3f} plan {st['plan_acc']:.2f} "
                    f"stage {st['stage_acc']:.2f} err {st['chunk_err_cm']:.1f}cm"
                )
    val = evaluate_offline(model, ds, cfg)
    meta = {
        "kind": "token_policy",
        "train": cfg.__dict__,
        "steps": cfg.steps,
        "data": str(data_root),
        "episodes": len(ds.meta),
        "samples": int(len(ds.episode)),
        "pairs": int(len(ds.pairs)),
        "wall_s": round(time.time() - t0, 1),
        "val": val,
        "curve": curve[-40:],
        **(
            {"init": str(init), "init_role": init_meta.get("role"), "init_git_revision": init_meta.get("git_revision")}
            if init_meta is not None
            else {}
        ),
        **({"lat": str(lat)} if model_cfg.latent_actions else {}),
        **(provenance or {}),
    }
    save_checkpoint(out, model.state_dict(), model_cfg.to_dict(), meta)
    (Path(out) / "curve.json").write_text(json.dumps(curve))
    return meta
