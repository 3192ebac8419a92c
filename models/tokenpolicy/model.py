"""TokenViVLA: the ViVLA sequence on semantic-flow tokens, decoded in parallel (one forward pass).

Two token groups, in the spirit of ViVLA's masked sequence:

* arm-free (``encode_plan``): demo track tokens [B, Nt, d], demo keyframe tokens [B, K, d], the scene's
  first-frame object tokens [B, S, d], instruction words [B, W, d] and ``max_steps`` PLAN (START) queries. A
  transformer encoder over them only: the plan queries never see the arm (the copycat trap). Heads: per step a
  primitive [B, P, 5] and two pointers over the scene slots, object [B, P, S] and goal [B, P, S].
* arm side (``decode_action``): per slot agent tokens (live position relative to the TCP, contact so far) carrying
  the slot's role in the plan (the plan's pointer probabilities: predicted, or the true ones under teacher
  forcing), an arm token (TCP, gripper, history), a STAGE query and an ACTION query; transformer decoder layers
  cross-attend to the arm-free outputs. Heads: the stage [B, P + 1] (the step being done, or done), and the chunk
  [B, T, 4] (TCP displacement relative to now in panda_link0, gripper width), from the ACTION query and the live
  geometry of the slots the plan and stage point at (with ``push_frame``, also the object -> goal line and the TCP's
  place along and across it).
* with ``latent_actions``, ViVLA's latent-action queries in the same pass: W demo LACT queries on the arm-free side
  (the demo's latent-action sequence [B, W, K], from the demo, scene and instruction only) and one agent LACT query
  on the arm side (the agent's next latent action [B, K]); K codes of the flow LAT.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from models.tokenpolicy.config import TokenPolicyConfig


@dataclass
class TokenInputs:
    """A batch (every tensor [B, ...]; masks True = present)."""

    demo_tracks: torch.Tensor  # [B, Nt, n_track_features]
    demo_track_mask: torch.Tensor  # [B, Nt] bool
    demo_keyframes: torch.Tensor  # [B, K, n_keyframe_features]
    demo_keyframe_mask: torch.Tensor  # [B, K] bool
    scene: torch.Tensor  # [B, S, n_scene_features]
    scene_mask: torch.Tensor  # [B, S] bool
    words: torch.Tensor  # [B, W] int64 (0 = padding)
    slots: torch.Tensor | None = None  # [B, S, n_slot_features] (arm side)
    agent: torch.Tensor | None = None  # [B, n_agent_features] (arm side)


#: push-frame features (``push_frame``): unit object -> goal (2), their distance (1), TCP along / across (2)
N_PUSH_FRAME = 5


def push_frame(obj_rel: torch.Tensor, goal_rel: torch.Tensor, eps: float = 1e-3) -> torch.Tensor:
    """The push frame [B, 5] from the object's and the goal's positions relative to the TCP ([B, 3] each, m):
    the unit vector from the object to the goal in xy, their xy distance, and the TCP's offset from the object
    along that line (negative = behind it, where a push starts) and across it. Geometry of the slots the plan
    points at, nothing decided here."""
    d = goal_rel[:, :2] - obj_rel[:, :2]  # [B, 2]: object -> goal
    dist = d.norm(dim=-1, keepdim=True)  # [B, 1]
    u = d / dist.clamp_min(eps)  # [B, 2]
    tcp = -obj_rel[:, :2]  # [B, 2]: the TCP relative to the object
    along = (tcp * u).sum(-1, keepdim=True)  # [B, 1]
    across = tcp[:, 1:2] * u[:, 0:1] - tcp[:, 0:1] * u[:, 1:2]  # [B, 1]
    return torch.cat([u, dist, along, across], -1)


#: primitive ids (the plan head's classes; ``vivla_ros.core.token_policy.PRIMITIVE_WORDS``): 0 none, 1 touch,
#: 2 push, 3 lift, 4 place. The steps whose goal pointer means something:
GOAL_PRIMITIVES = (2, 4)


def one_hot_roles(prim: torch.Tensor, obj: torch.Tensor, goal: torch.Tensor, n_prim: int, n_slots: int) -> dict:
    """Roles from ids [B, P] (-1 = none / not in the scene), as the action side reads them: the one-hot primitive
    [B, P, n_prim] and the object and goal pointers [B, P, n_slots] (all zero where the id is -1). Teacher forcing
    gives the true plan this way."""

    def oh(ids: torch.Tensor, n: int) -> torch.Tensor:
        return F.one_hot(ids.clamp(min=0), n).float() * (ids >= 0).float()[..., None]

    return {"prim": oh(prim, n_prim), "obj": oh(obj, n_slots), "goal": oh(goal, n_slots)}


def hard_roles(plan: dict) -> dict:
    """The plan's own decisions as one-hot roles, the form teacher forcing shows the action side in training: per
    step the argmax primitive, its argmax object (none for a 'none' step) and its argmax goal (only for a push or a
    place). The softmax roles instead blend the slots' geometry: a goal pointer of 0.86 on one slot and 0.12 on a
    slot 47 cm away puts a place target 5 cm off the first. Nothing is decided here that the heads did not."""
    prim = plan["prim"].argmax(-1)  # [B, P]
    none = torch.full_like(prim, -1)
    obj = torch.where(prim != 0, plan["obj"].argmax(-1), none)  # [B, P]
    has_goal = torch.isin(prim, torch.tensor(GOAL_PRIMITIVES, device=prim.device))  # [B, P]
    goal = torch.where(has_goal, plan["goal"].argmax(-1), none)  # [B, P]
    return one_hot_roles(prim, obj, goal, plan["prim"].shape[-1], plan["obj"].shape[-1])


def _mlp(i: int, h: int, o: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(i, h), nn.GELU(), nn.Linear(h, o))


class TokenViVLA(nn.Module):
    def __init__(self, config: TokenPolicyConfig):
        super().__init__()
        c = self.config = config
        d = c.d_model
        self.track_in = _mlp(c.n_track_features, d, d)
        self.key_in = _mlp(c.n_keyframe_features, d, d)
        self.key_pos = nn.Parameter(torch.zeros(c.max_keyframes, d))
        self.scene_in = _mlp(c.n_scene_features, d, d)
        self.word_emb = nn.Embedding(c.vocab_size, d, padding_idx=0)
        self.word_pos = nn.Parameter(torch.zeros(c.max_words, d))
        self.plan_queries = nn.Parameter(torch.zeros(c.max_steps, d))
        self.type_emb = nn.Parameter(torch.zeros(5, d))  # track, keyframe, scene, word, plan query
        layer = nn.TransformerEncoderLayer(d, c.n_heads, c.d_ff, 0.0, batch_first=True, norm_first=True)
        self.plan_encoder = nn.TransformerEncoder(layer, c.n_plan_layers, enable_nested_tensor=False)
        self.plan_norm = nn.LayerNorm(d)
        self.prim_head = nn.Linear(d, c.n_primitives)
        self.obj_q, self.obj_k = nn.Linear(d, d), nn.Linear(d, d)
        self.goal_q, self.goal_k = nn.Linear(d, d), nn.Linear(d, d)
        # arm side
        n_role = 2 * c.max_steps
        self.slot_in = _mlp(c.n_slot_features + n_role, d, d)
        self.agent_in = _mlp(c.n_agent_features, d, d)
        self.stage_query = nn.Parameter(torch.zeros(1, d))
        self.action_query = nn.Parameter(torch.zeros(1, d))
        self.arm_type = nn.Parameter(torch.zeros(4, d))  # slot, arm, stage query, action query
        dec = nn.TransformerDecoderLayer(d, c.n_heads, c.d_ff, 0.0, batch_first=True, norm_first=True)
        self.act_decoder = nn.TransformerDecoder(dec, c.n_act_layers)
        self.act_norm = nn.LayerNorm(d)
        self.stage_head = nn.Linear(d, c.max_steps + 1)
        n_geo = 3 + 1 + 1 + 3 + 3 + c.n_primitives + c.n_agent_features + (N_PUSH_FRAME if c.push_frame else 0)
        self.chunk_head = nn.Sequential(
            nn.Linear(d + n_geo, c.d_action),
            nn.GELU(),
            nn.Linear(c.d_action, c.d_action),
            nn.GELU(),
            nn.Linear(c.d_action, c.chunk_size * c.action_dim),
        )
        for p in (
            self.key_pos,
            self.word_pos,
            self.plan_queries,
            self.type_emb,
            self.stage_query,
            self.action_query,
            self.arm_type,
        ):
            nn.init.normal_(p, std=0.02)
        if c.latent_actions:  # (created last: every other weight starts as in a model without them)
            self.demo_lat_queries = nn.Parameter(torch.zeros(c.demo_latent_windows, d))  # demo LACT queries
            self.demo_lat_head = nn.Linear(d, c.latent_codebook)
            self.agent_lat_query = nn.Parameter(torch.zeros(1, d))  # agent LACT query (arm side)
            self.agent_lat_head = nn.Linear(d, c.latent_codebook)
            nn.init.normal_(self.demo_lat_queries, std=0.02)
            nn.init.normal_(self.agent_lat_query, std=0.02)

    #: the modules and parameters of the arm-free side (``encode_plan``): the plan and the memory the arm side reads
    PLAN_SIDE = (
        "track_in",
        "key_in",
        "key_pos",
        "scene_in",
        "word_emb",
        "word_pos",
        "plan_queries",
        "type_emb",
        "plan_encoder",
        "plan_norm",
        "prim_head",
        "obj_q",
        "obj_k",
        "goal_q",
        "goal_k",
        "demo_lat_queries",
        "demo_lat_head",
    )

    def plan_parameters(self) -> list[nn.Parameter]:
        """The parameters ``encode_plan`` uses (a round that trains the arm side only freezes these)."""
        out = []
        for name in self.PLAN_SIDE:
            m = getattr(self, name, None)  # (the latent-action parts exist with ``latent_actions`` only)
            if m is not None:
                out += [m] if isinstance(m, nn.Parameter) else list(m.parameters())
        return out

    # ------------------------------------------------------------------ arm-free: the plan
    def encode_plan(self, x: TokenInputs) -> dict[str, torch.Tensor]:
        c = self.config
        B = x.scene.shape[0]
        te = self.type_emb
        tracks = self.track_in(x.demo_tracks) + te[0]  # [B, Nt, d]
        keys = self.key_in(x.demo_keyframes) + self.key_pos[None, : x.demo_keyframes.shape[1]] + te[1]  # [B, K, d]
        scene = self.scene_in(x.scene) + te[2]  # [B, S, d]
        w = x.words[:, : c.max_words]
        words = self.word_emb(w) + self.word_pos[None, : w.shape[1]] + te[3]  # [B, W, d]
        plan = self.plan_queries[None].expand(B, -1, -1) + te[4]  # [B, P, d]
        kmask = x.demo_keyframe_mask
        if not c.keyframe_tokens:
            keys, kmask = keys[:, :0], kmask[:, :0]
        parts = [tracks, keys, scene, words, plan]
        Wl = c.demo_latent_windows if c.latent_actions else 0
        if Wl:
            parts.append(self.demo_lat_queries[None].expand(B, -1, -1))  # [B, Wl, d]
        seq = torch.cat(parts, 1)  # [B, Nt + K + S + W + P (+ Wl), d]
        pad = torch.cat(
            [
                ~x.demo_track_mask,
                ~kmask,
                ~x.scene_mask,
                w == 0,
                torch.zeros(B, c.max_steps + Wl, dtype=torch.bool, device=seq.device),
            ],
            1,
        )
        h = self.plan_norm(self.plan_encoder(seq, src_key_padding_mask=pad))
        n0 = tracks.shape[1] + keys.shape[1]
        S = scene.shape[1]
        n_plan = h.shape[1] - Wl - c.max_steps
        hs, hp = h[:, n0 : n0 + S], h[:, n_plan : n_plan + c.max_steps]  # scene [B, S, d], plan [B, P, d]
        scale = c.d_model**-0.5
        neg = torch.finfo(h.dtype).min / 4
        obj = torch.einsum("bpd,bsd->bps", self.obj_q(hp), self.obj_k(hs)) * scale  # [B, P, S]
        goal = torch.einsum("bpd,bsd->bps", self.goal_q(hp), self.goal_k(hs)) * scale  # [B, P, S]
        m = ~x.scene_mask[:, None, :]
        out = {
            "memory": h,
            "memory_pad": pad,
            "prim": self.prim_head(hp),  # [B, P, 5]
            "obj": obj.masked_fill(m, neg),
            "goal": goal.masked_fill(m, neg),
        }
        if Wl:
            out["demo_latents"] = self.demo_lat_head(h[:, -Wl:])  # [B, Wl, K]
        return out

    # ------------------------------------------------------------------ arm side: stage and chunk
    def decode_action(
        self, x: TokenInputs, plan: dict, roles: dict | None = None, stage: torch.Tensor | None = None
    ) -> dict[str, torch.Tensor]:
        """``roles``: {"prim" [B, P, 5], "obj" [B, P, S], "goal" [B, P, S]} probabilities (default: the plan's
        softmax, detached); ``stage`` [B, P + 1] probabilities used for the chunk, or a function of the predicted
        ones (default: the stage head's)."""
        if roles is None:
            roles = {k: F.softmax(plan[k], -1).detach() for k in ("prim", "obj", "goal")}
        B, S = x.slots.shape[:2]
        role_feat = torch.cat([roles["obj"].transpose(1, 2), roles["goal"].transpose(1, 2)], -1)  # [B, S, 2P]
        slots = self.slot_in(torch.cat([x.slots, role_feat], -1)) + self.arm_type[0]  # [B, S, d]
        arm = self.agent_in(x.agent)[:, None] + self.arm_type[1]  # [B, 1, d]
        lat = [self.agent_lat_query[None].expand(B, -1, -1)] if self.config.latent_actions else []
        q = torch.cat(
            [
                slots,
                arm,
                *lat,
                self.stage_query[None].expand(B, -1, -1) + self.arm_type[2],
                self.action_query[None].expand(B, -1, -1) + self.arm_type[3],
            ],
            1,
        )  # [B, S + 3 (+ 1), d]: ..., (agent LACT,) STAGE, ACTION
        pad = torch.cat([~x.scene_mask, torch.zeros(B, q.shape[1] - S, dtype=torch.bool, device=q.device)], 1)
        h = self.act_norm(
            self.act_decoder(q, plan["memory"], tgt_key_padding_mask=pad, memory_key_padding_mask=plan["memory_pad"])
        )
        stage_logits = self.stage_head(h[:, -2])  # [B, P + 1]
        ps = F.softmax(stage_logits, -1) if stage is None else stage  # [B, P + 1]
        if callable(ps):  # the caller picks the stage from the predicted one (teacher forcing per sample)
            ps = ps(F.softmax(stage_logits, -1).detach())
        out = {"stage": stage_logits, "chunk": self.chunk_from(x, h[:, -1], roles, ps)}
        if self.config.latent_actions:
            out["agent_latent"] = self.agent_lat_head(h[:, -3])  # [B, K]
        return out

    def chunk_from(self, x: TokenInputs, h_act: torch.Tensor, roles: dict, ps: torch.Tensor) -> torch.Tensor:
        """The chunk [B, T, 4] from the ACTION query's output [B, d] and the live geometry of the slots that the
        plan's current step (stage probabilities ``ps`` [B, P + 1]) points at."""
        c = self.config
        B = h_act.shape[0]
        w_obj = torch.einsum("bp,bps->bs", ps[:, : c.max_steps], roles["obj"])  # [B, S]
        w_goal = torch.einsum("bp,bps->bs", ps[:, : c.max_steps], roles["goal"])  # [B, S]
        prim = torch.einsum("bp,bpk->bk", ps[:, : c.max_steps], roles["prim"])  # [B, 5]
        prim = prim + ps[:, c.max_steps :] * F.one_hot(
            torch.zeros(B, dtype=torch.long, device=h_act.device), c.n_primitives
        )
        sl = x.slots
        obj_rel = torch.einsum("bs,bsf->bf", w_obj, sl[..., 0:3])  # [B, 3]: the object relative to the TCP
        goal_rel = torch.einsum("bs,bsf->bf", w_goal, sl[..., 0:3])  # [B, 3]: the goal relative to the TCP
        parts = [
            obj_rel,
            torch.einsum("bs,bs->b", w_obj, sl[..., 4])[:, None],  # touching now
            torch.einsum("bs,bs->b", w_obj, sl[..., 5])[:, None],  # touched so far
            torch.einsum("bs,bsf->bf", w_obj, sl[..., 6:9]),  # displacement since the start
            goal_rel,
            prim,
            x.agent,
        ]
        if c.push_frame:
            parts.append(push_frame(obj_rel, goal_rel))  # [B, 5] (a step without a goal: read beside prim)
        geo = torch.cat(parts, -1)
        out = self.chunk_head(torch.cat([h_act, geo], -1))
        return out.view(B, c.chunk_size, c.action_dim)  # [B, T, 4]: (dx, dy, dz) / position_scale, gripper / 0.08

    def forward(self, x: TokenInputs, roles: dict | None = None, stage: torch.Tensor | None = None) -> dict:
        plan = self.encode_plan(x)
        out = self.decode_action(x, plan, roles, stage)
        return {**{k: plan[k] for k in ("prim", "obj", "goal", "demo_latents") if k in plan}, **out}
