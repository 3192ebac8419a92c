"""The ViVLA policy (paper Sec. III-B, Fig. 5, Eq. 7-9): demo video + agent observations + instruction ->
latent actions of the demo, the agent's next latent actions and a chunk of robot actions.

Stages (methods named by stage):

* ``normalize_*`` / ``denormalize_actions``: dataset statistics stored as buffers (they travel in the checkpoint);
* ``encode_demo``: ViT patch tokens of the (kept) frames, spatial masking, attention pooling, absolute time codes;
* ``build_prefix``: [demo tokens] [SEP_OBS, agentview, wrist, proprio] [instruction bytes] [EOP];
* ``block_embeddings``: a decoded block [START_<kind>_n, q_1..q_n]; parallel: q_i = empty content + position info;
  autoregressive variant: q_i = teacher-forced ground truth token i (shifted), which is what parallel avoids;
* ``forward_outputs``: one backbone pass over prefix + all blocks (training; attention pattern in ``sequence``);
* ``decode``: inference; the prefix pass fills a KV cache, then each block's START token is predicted
  (classification over START_LACT_n / START_ACT_n -> n) and the block's n outputs come from ONE forward pass
  (parallel) or from n one-token passes with the KV cache (autoregressive).

Block kinds: "demo_lat" (demo latent actions, n = T' * l_z), "agent_lat" (n = l_z), "act" (robot actions, n = k
ACT queries, attention-pooled by the action decoder into k x action_dim).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
import torch.nn as nn
import torch.nn.functional as F

from models.vit import sincos_1d

from .backbone import InHouseBackbone
from .config import ViVLAConfig
from .encoders import DemoEncoder, FrameEncoder, ObservationEncoder
from .heads import ActionDecoder, mlp
from .lora import apply_lora, lora_parameters
from .sequence import Sequence, attention_mask
from .text import make_text_encoder
from .vocab import Vocab

KINDS = ("demo_lat", "agent_lat", "act")


@dataclass
class PolicyInputs:
    """Model-side inputs (float images in [0, 1], channels first; proprio in joint units)."""

    agentview: torch.Tensor  # [B, 3, H, W]
    wrist: torch.Tensor  # [B, 3, H, W]
    proprio: torch.Tensor  # [B, proprio_dim] raw (normalised inside)
    instruction: list  # B x (str | None)
    demo: torch.Tensor | None = None  # [B, T, 3, H, W] or None (no demo)
    demo_time: torch.Tensor | None = None  # [B, T] original frame index of each demo frame
    demo_len: torch.Tensor | None = None  # [B] frames of the original demo (time span of the demo latents)
    demo_tokens: torch.Tensor | None = None  # [B, Tk*P, D] precomputed encode_demo output (inference cache)
    demo_token_time: torch.Tensor | None = None  # [B, Tk] time of each encoded frame (with demo_tokens)

    @property
    def has_demo(self) -> bool:
        return self.demo is not None or self.demo_tokens is not None

    @property
    def batch(self) -> int:
        return self.agentview.shape[0]


@dataclass
class PolicyTargets:
    demo_latents: torch.Tensor | None = None  # [B, T', l_z] long codes in [0, K)
    agent_latents: torch.Tensor | None = None  # [B, l_z] long
    actions: torch.Tensor | None = None  # [B, k, action_dim] joint units
    progress: torch.Tensor | None = None  # [B] in [0, 1]
    next_agentview: torch.Tensor | None = None  # [B, 3, H, W] for the optional future-flow head


@dataclass
class DecodeState:
    """Prefix encoded into a KV cache + the running sequence (for block-by-block decoding)."""

    seq: Sequence
    cache: object
    h_prev: torch.Tensor  # [B, D] output of the last token so far (predicts the next START)
    h_eop: torch.Tensor  # [B, D]
    demo_len: torch.Tensor  # [B]
    n_prefix: int = 0
    blocks: int = 0
    counts: dict = field(default_factory=dict)  # kind -> n decoded

    def fork(self) -> "DecodeState":
        return DecodeState(
            Sequence(list(self.seq.parts)),
            self.cache.clone(),
            self.h_prev,
            self.h_eop,
            self.demo_len,
            self.n_prefix,
            self.blocks,
            dict(self.counts),
        )


@dataclass
class Decoded:
    demo_latents: torch.Tensor | None  # [B, n_v] long
    agent_latents: torch.Tensor  # [B, n_o] long
    actions: torch.Tensor  # [B, k, action_dim] joint units (de-normalised)
    progress: torch.Tensor  # [B] in [0, 1]
    counts: dict = field(default_factory=dict)  # kind -> n used


def build_backbone(cfg: ViVLAConfig) -> nn.Module:
    if cfg.backbone == "inhouse":
        return InHouseBackbone(cfg.dim, cfg.depth, cfg.heads, cfg.mlp_ratio, cfg.dropout)
    from .qwen_backbone import QwenBackbone

    return QwenBackbone(cfg.dim, cfg.qwen_path, cfg.qwen_config)


class ViVLA(nn.Module):
    def __init__(self, cfg: ViVLAConfig | None = None, text_encoder: nn.Module | None = None):
        super().__init__()
        cfg = cfg or ViVLAConfig()
        self.cfg = cfg
        self.vocab = Vocab(cfg.codebook_size, cfg.max_n)
        D = cfg.dim
        # ------------------------------------------------ inputs
        self.frames = FrameEncoder(cfg)  # shared by demo frames and both cameras
        self.demo_encoder = DemoEncoder(cfg)
        self.obs_encoder = ObservationEncoder(cfg)
        self.text = (
            text_encoder if text_encoder is not None else make_text_encoder(cfg.text_encoder, D, cfg.max_text_len)
        )
        self.text_type = nn.Parameter(torch.randn(D) * 0.02)
        self.special = nn.Embedding(self.vocab.size, D)  # extended vocabulary (see vocab.py)
        self.block_type = nn.Embedding(len(KINDS), D)  # which block a START / query token belongs to
        self.latent_slot = nn.Parameter(torch.randn(cfg.num_latent_tokens, D) * 0.02)  # code index in a latent action
        self.loc_frame_type = nn.Parameter(torch.randn(D) * 0.02)  # the agent frame inserted for localization
        nn.init.normal_(self.special.weight, std=0.02)
        nn.init.normal_(self.block_type.weight, std=0.02)
        # ------------------------------------------------ backbone
        self.backbone = build_backbone(cfg)
        # ------------------------------------------------ heads
        self.start_head = nn.Linear(D, self.vocab.num_start_classes)  # START_LACT_n / START_ACT_n
        self.latent_head = nn.Linear(D, cfg.codebook_size)  # LACT_1..LACT_K
        self.action_decoder = ActionDecoder(D, cfg.heads, cfg.chunk_size, cfg.action_dim)
        self.progress_head = mlp(D, D, 1)
        self.loc_query = nn.Linear(D, D)  # temporal localization: pointer from the LOC token to demo frames
        self.ar_action_in = nn.Linear(cfg.action_dim, D)  # AR variant: embeds a (teacher-forced) action step
        self.ar_action_head = mlp(D, 2 * D, cfg.action_dim)  # AR variant: one action step per token
        self.flow_head = nn.Linear(D, cfg.vision.num_patches) if cfg.future_flow else None
        # ------------------------------------------------ dataset statistics (persistent buffers)
        self.register_buffer("action_loc", torch.zeros(cfg.action_dim))
        self.register_buffer("action_scale", torch.ones(cfg.action_dim))
        self.register_buffer("proprio_loc", torch.zeros(cfg.proprio_dim))
        self.register_buffer("proprio_scale", torch.ones(cfg.proprio_dim))
        if cfg.lora_rank > 0:
            apply_lora(self.backbone, cfg.lora_rank, cfg.lora_alpha)

    # ================================================================ normalisation
    def set_normalization(self, actions: torch.Tensor, proprio: torch.Tensor) -> None:
        """Dataset statistics from samples: actions [M, A] (rows of all chunks; in delta mode relative to the
        chunk's starting joints, see ``models.policy.data.dataset_statistics``), proprio [M, P]."""
        for (loc, scale), x in (
            ((self.action_loc, self.action_scale), actions),
            ((self.proprio_loc, self.proprio_scale), proprio),
        ):
            x = x.to(loc.device, torch.float32)
            if self.cfg.normalization == "meanstd":
                centre, s = x.mean(0), x.std(0, unbiased=False)
            else:
                lo, hi = x.min(0).values, x.max(0).values
                centre, s = (lo + hi) / 2, (hi - lo) / 2
            loc.copy_(centre)
            scale.copy_(s.clamp_min(1e-3))

    def normalization_stats(self) -> dict:
        return {k: getattr(self, k).tolist() for k in ("action_loc", "action_scale", "proprio_loc", "proprio_scale")}

    def action_base(self, a: torch.Tensor, proprio: torch.Tensor | None) -> torch.Tensor | float:
        """What actions are relative to: 0 ("absolute") or the current joints ("delta"): [B, 1, A]."""
        if self.cfg.action_mode == "absolute":
            return 0.0
        if proprio is None:
            raise ValueError("action_mode 'delta' needs the proprioception the chunk starts from")
        return proprio[:, None, : self.cfg.action_dim].to(a.dtype)

    def normalize_actions(self, a: torch.Tensor, proprio: torch.Tensor | None = None) -> torch.Tensor:
        """a [B, k, A] joint units (+ proprio [B, P] in delta mode) -> normalised model targets."""
        return (a - self.action_base(a, proprio) - self.action_loc) / self.action_scale

    def denormalize_actions(self, a: torch.Tensor, proprio: torch.Tensor | None = None) -> torch.Tensor:
        return a * self.action_scale + self.action_loc + self.action_base(a, proprio)

    def normalize_proprio(self, p: torch.Tensor) -> torch.Tensor:
        return (p - self.proprio_loc) / self.proprio_scale

    # ================================================================ input stages
    def encode_demo(
        self,
        demo: torch.Tensor,
        time: torch.Tensor,
        time_ratio: float = 0.0,
        space_ratio: float = 0.0,
        generator: torch.Generator | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """demo [B, T, 3, H, W], time [B, T] -> (tokens [B, Tk*P, D], kept time [B, Tk])"""
        return self.demo_encoder(self.frames, demo, time, time_ratio, space_ratio, generator)

    def encode_observation(self, inp: PolicyInputs) -> torch.Tensor:
        return self.obs_encoder(self.frames, inp.agentview, inp.wrist, self.normalize_proprio(inp.proprio))

    def build_prefix(
        self,
        inp: PolicyInputs,
        use_demo: bool,
        use_obs: bool,
        time_ratio: float = 0.0,
        space_ratio: float = 0.0,
        generator: torch.Generator | None = None,
    ) -> tuple[Sequence, dict]:
        """-> (Sequence of segment-0 parts, info: eop index, demo tokens/time, obs tokens)"""
        B, D = inp.batch, self.cfg.dim
        dev = inp.agentview.device
        seq, info = Sequence(), {}
        if use_demo:
            if inp.demo_tokens is not None:
                tok, time = inp.demo_tokens, inp.demo_token_time
            else:
                tok, time = self.encode_demo(inp.demo, inp.demo_time, time_ratio, space_ratio, generator)
            info["demo_tokens"], info["demo_time"] = tok, time
            info["demo_slice"] = seq.add("demo", tok, 0)  # [B, Tk*P, D]
        if use_obs:
            obs = self.encode_observation(inp)  # [B, 2P+1, D]
            info["obs_tokens"] = obs
            sep = self.special.weight[self.vocab.sep_obs].expand(B, 1, D)
            seq.add("sep_obs", sep, 0)
            seq.add("obs", obs, 0)
        txt, valid = self.text(list(inp.instruction), dev)  # [B, L, D], [B, L]
        if txt.shape[1] > 0:
            seq.add("text", txt + self.text_type * valid[..., None], 0, valid)
        info["eop"] = seq.length
        seq.add("eop", self.special.weight[self.vocab.eop].expand(B, 1, D), 0)
        return seq, info

    # ================================================================ decoded blocks
    def query_positions(self, kind: str, n: int, demo_len: torch.Tensor) -> torch.Tensor:
        """Position info of the n tokens of a block -> [B, n, D] (no content: this is all a query carries)."""
        B, D, lz = demo_len.shape[0], self.cfg.dim, self.cfg.num_latent_tokens
        i = torch.arange(n, device=demo_len.device)
        if kind == "act":
            return sincos_1d(i, D)[None].expand(B, -1, -1)  # chunk step
        step, slot = i // lz, i % lz
        pos = self.latent_slot[slot][None].expand(B, -1, -1)
        if kind == "demo_lat":  # the latent action of demo step j covers frames [j*H, (j+1)*H): same time code
            steps = math.ceil(n / lz)
            t = step[None].float() * (demo_len[:, None].float() / steps)  # [B, n]
            return pos + sincos_1d(t, D)
        return pos + sincos_1d(step, D)[None]

    def start_embedding(self, kind: str, n: int, B: int) -> torch.Tensor:
        tid = self.vocab.start_act(n) if kind == "act" else self.vocab.start_lact(n)
        k = KINDS.index(kind)
        return (self.special.weight[tid] + self.block_type.weight[k]).expand(B, 1, -1)  # [B, 1, D]

    def query_embeddings(self, kind: str, n: int, demo_len: torch.Tensor) -> torch.Tensor:
        """Parallel decoding: empty queries (the shared LACT_Q / ACT_Q token, block type) + position info."""
        qid = self.vocab.act_q if kind == "act" else self.vocab.lact_q
        const = self.special.weight[qid] + self.block_type.weight[KINDS.index(kind)]
        return const + self.query_positions(kind, n, demo_len)  # [B, n, D]

    def token_embeddings(
        self, kind: str, values: torch.Tensor, demo_len: torch.Tensor, offset: int = 0, block_n: int | None = None
    ) -> torch.Tensor:
        """AR variant: embeddings of given tokens (codes [B, m] or normalised actions [B, m, A]) at positions
        offset..offset+m-1 of their block of block_n tokens (default offset + m)."""
        m = values.shape[1]
        block_n = block_n or offset + m
        if kind == "act":
            content = self.ar_action_in(values)
            pos = sincos_1d(torch.arange(offset, offset + m, device=values.device), self.cfg.dim)[None]
        else:
            content = self.special(values)  # LACT_code embeddings (ids 0..K-1)
            pos = self.query_positions(kind, block_n, demo_len)[:, offset : offset + m]
        return content + self.block_type.weight[KINDS.index(kind)] + pos

    def block_embeddings(
        self, kind: str, n: int, demo_len: torch.Tensor, teacher: torch.Tensor | None = None
    ) -> torch.Tensor:
        """[START_<kind>_n, x_1..x_n] -> [B, n+1, D]. Parallel (teacher None): x_i = empty query i.
        AR variant: x_i = ground-truth token i (teacher [B, n] codes or [B, n, A] normalised actions); outputs
        at positions 0..n-1 predict tokens 1..n, so token i only sees tokens < i (causal mask)."""
        B = demo_len.shape[0]
        S = self.start_embedding(kind, n, B)
        body = (
            self.query_embeddings(kind, n, demo_len)
            if teacher is None
            else self.token_embeddings(kind, teacher, demo_len)
        )
        return torch.cat([S, body], 1)

    # ================================================================ training pass
    def forward_outputs(
        self,
        inp: PolicyInputs,
        plan: list[tuple[str, int]],
        mode: str = "full",
        targets: PolicyTargets | None = None,
        decoding: str | None = None,
        time_ratio: float = 0.0,
        space_ratio: float = 0.0,
        generator: torch.Generator | None = None,
    ) -> dict:
        """One backbone pass over the prefix and every block of ``plan`` [(kind, n), ...].

        mode: "full" (demo + obs), "demo_only" (fine-grained action reasoning: demo, no agent) or "no_demo".
        decoding "autoregressive" needs ``targets`` (teacher forcing); "parallel" never reads them.
        Returns {"<kind>_logits" [B, n, K] | "act" [B, k, A] normalised, "start_logits": [(kind, n, [B, C])],
        "progress_logit" [B] | None, "h_eop" [B, D], "info": prefix info}.
        """
        decoding = decoding or self.cfg.decoding
        ar = decoding == "autoregressive"
        use_demo = mode in ("full", "demo_only") and inp.has_demo
        seq, info = self.build_prefix(inp, use_demo, mode != "demo_only", time_ratio, space_ratio, generator)
        demo_len = self._demo_len(inp)
        spans = []
        for g, (kind, n) in enumerate(plan, start=1):
            teacher = None
            if ar:
                teacher = self._teacher(kind, targets, inp.proprio)
            s = seq.add(f"block:{kind}", self.block_embeddings(kind, n, demo_len, teacher), g)
            spans.append((kind, n, s))
        x, valid, seg = seq.tensors()
        h, _ = self.backbone(x, attention_mask(seg, valid, causal_blocks=ar))  # [B, N, D]
        out = {"start_logits": [], "info": info, "h_eop": h[:, info["eop"]]}
        prev = info["eop"]
        for kind, n, s in spans:
            out["start_logits"].append((kind, n, self.start_head(h[:, prev])))
            pred = h[:, s.start : s.start + n] if ar else h[:, s.start + 1 : s.stop]  # [B, n, D] predicting 1..n
            if kind == "act":
                out["act"] = self.ar_action_head(pred) if ar else self.action_decoder(pred)
            else:
                out[f"{kind}_logits"] = self.latent_head(pred)
            prev = s.stop - 1
        out["progress_logit"] = self.progress_head(out["h_eop"])[:, 0] if mode != "demo_only" else None
        return out

    def localization_logits(
        self, info: dict, inp: PolicyInputs, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """Temporal localization: the agent's agentview frame tokens (no time code) are inserted at a random frame
        slot of the demo sequence; a LOC token points at the demo frame where the agent is -> logits [B, Tk]."""
        demo, obs = info["demo_tokens"], info["obs_tokens"]
        B, D, P = inp.batch, self.cfg.dim, self.cfg.tokens_per_frame
        Tk = demo.shape[1] // P
        agent = obs[:, :P] + self.loc_frame_type  # [B, P, D]
        j = int(torch.randint(0, Tk + 1, (1,), generator=generator).item())
        seq = Sequence()
        seq.add("demo_a", demo[:, : j * P], 0)
        seq.add("agent", agent, 0)
        seq.add("demo_b", demo[:, j * P :], 0)
        seq.add("loc", self.special.weight[self.vocab.loc].expand(B, 1, D), 0)
        x, valid, seg = seq.tensors()
        h, _ = self.backbone(x, attention_mask(seg, valid, causal_blocks=False))
        hd = torch.cat([h[:, : j * P], h[:, (j + 1) * P : -1]], 1).view(B, Tk, P, D).mean(2)  # [B, Tk, D]
        q = self.loc_query(h[:, -1])  # [B, D]
        return torch.einsum("btd,bd->bt", hd, q) / math.sqrt(D)

    # ================================================================ inference
    @torch.no_grad()
    def prefill(self, inp: PolicyInputs) -> DecodeState:
        """Encode the prefix (no masking) into a KV cache."""
        seq, info = self.build_prefix(inp, inp.has_demo, True)
        x, valid, seg = seq.tensors()
        cache = self.backbone.new_cache()
        h, cache = self.backbone(x, attention_mask(seg, valid, causal_blocks=False), cache)
        h_eop = h[:, info["eop"]]
        return DecodeState(seq, cache, h_eop, h_eop, self._demo_len(inp), seq.length)

    def predict_count(self, h_prev: torch.Tensor, kind: str) -> int:
        """START classification restricted to the expected kind -> block length n (max over the batch)."""
        logits = self.start_head(h_prev)  # [B, 2*MAX_N]
        M = self.cfg.max_n
        logits = logits[:, M:] if kind == "act" else logits[:, :M]
        return int(logits.argmax(-1).max().item()) + 1

    def _extend(self, st: DecodeState, emb: torch.Tensor, segment: int, use_cache: bool, causal: bool) -> torch.Tensor:
        """Append emb [B, m, D] as part of block ``segment``; -> its outputs [B, m, D]."""
        st.seq.add(f"seg{segment}", emb, segment)
        valid, seg = st.seq.all_meta()
        if use_cache:
            h, _ = self.backbone(emb, attention_mask(seg, valid, causal, n_new=emb.shape[1]), st.cache)
            return h
        x, _, _ = st.seq.tensors()  # no cache: recompute everything (reference for the cached path)
        h, _ = self.backbone(x, attention_mask(seg, valid, causal))
        return h[:, -emb.shape[1] :]

    @torch.no_grad()
    def decode_block(
        self, st: DecodeState, kind: str, n: int | None = None, decoding: str | None = None, use_cache: bool = True
    ) -> torch.Tensor:
        """Decode one block after ``st``: latent codes [B, n] or normalised actions [B, k, A] (parallel) /
        [B, n, A] (AR). Parallel: one forward pass of [START_n, q_1..q_n]. AR: n+1 one-token passes."""
        decoding = decoding or self.cfg.decoding
        n = n if n is not None else self.predict_count(st.h_prev, kind)
        st.blocks += 1
        st.counts[kind] = n
        g, B = st.blocks, st.h_prev.shape[0]
        if decoding == "parallel":
            h = self._extend(st, self.block_embeddings(kind, n, st.demo_len), g, use_cache, causal=False)
            st.h_prev = h[:, -1]
            q = h[:, 1:]  # [B, n, D]
            return self.action_decoder(q) if kind == "act" else self.latent_head(q).argmax(-1)
        h = self._extend(st, self.start_embedding(kind, n, B), g, use_cache, causal=True)[:, -1]
        outs = []
        for i in range(n):  # token i+1 is predicted from the output at token i, then fed back
            if kind == "act":
                tok = self.ar_action_head(h)[:, None]  # [B, 1, A]
            else:
                tok = self.latent_head(h).argmax(-1, keepdim=True)  # [B, 1]
            outs.append(tok)
            h = self._extend(
                st, self.token_embeddings(kind, tok, st.demo_len, offset=i, block_n=n), g, use_cache, causal=True
            )[:, -1]
        st.h_prev = h
        return torch.cat(outs, 1)

    @torch.no_grad()
    def decode(
        self, inp: PolicyInputs, decoding: str | None = None, counts: dict | None = None, use_cache: bool = True
    ) -> Decoded:
        """Full inference: prefix -> [demo latents] -> agent latents -> robot actions (de-normalised)."""
        counts = dict(counts or {})
        st = self.prefill(inp)
        kinds = list(KINDS) if inp.has_demo else ["agent_lat", "act"]
        res = {kind: self.decode_block(st, kind, counts.get(kind), decoding, use_cache) for kind in kinds}
        act = res["act"]
        if act.shape[1] != self.cfg.chunk_size:  # AR with another n: pad / cut to the chunk size
            act = F.pad(act, (0, 0, 0, max(0, self.cfg.chunk_size - act.shape[1])), mode="replicate")
            act = act[:, : self.cfg.chunk_size]
        return Decoded(
            res.get("demo_lat"),
            res["agent_lat"],
            self.denormalize_actions(act, inp.proprio),
            torch.sigmoid(self.progress_head(st.h_eop)[:, 0]),
            dict(st.counts),
        )

    # ================================================================ vision weights
    def load_vision_encoder(self, source) -> None:
        """Load the ViSA-Flow phi (a models.vit.ViT) into the shared frame encoder. ``source``: a ViT module, a
        state dict, or a checkpoint directory (ViSA-Flow encoder "phi.*", MAE "encoder.*" or a bare ViT).
        Raises CheckpointError naming missing / wrongly shaped tensors when the ViT configs differ."""
        from models.checkpoint import load_checkpoint, load_into

        if isinstance(source, nn.Module):
            state = source.state_dict()
        elif isinstance(source, dict):
            state = source
        else:
            state, _, _ = load_checkpoint(source)
        own = set(self.frames.vision.state_dict())
        for prefix in ("", "phi.", "encoder.", "vision.", "frames.vision."):
            sub = {k[len(prefix) :]: v for k, v in state.items() if k.startswith(prefix)}
            if own <= set(sub):
                state = {k: sub[k] for k in own}
                break
        load_into(self.frames.vision, state, where="vision encoder weights")

    # ================================================================ post-training
    def post_training_mode(self, rank: int | None = None, alpha: float | None = None) -> list[str]:
        """LoRA on the backbone (added if absent), full fine-tuning of the action decoder, everything else frozen.
        Returns the names of the trainable parameters."""
        if self.cfg.lora_rank == 0:
            self.cfg.lora_rank = rank or 8
            self.cfg.lora_alpha = alpha or self.cfg.lora_alpha
            apply_lora(self.backbone, self.cfg.lora_rank, self.cfg.lora_alpha)
        for p in self.parameters():
            p.requires_grad_(False)
        for p in lora_parameters(self.backbone):
            p.requires_grad_(True)
        for p in self.action_decoder.parameters():
            p.requires_grad_(True)
        return [n for n, p in self.named_parameters() if p.requires_grad]

    # ================================================================ helpers
    def _demo_len(self, inp: PolicyInputs) -> torch.Tensor:
        if inp.demo_len is not None:
            return inp.demo_len.float()
        t = inp.demo_time if inp.demo_time is not None else inp.demo_token_time
        if t is not None:
            return t.max(1).values.float() + 1
        return torch.ones(inp.batch, device=inp.agentview.device)

    def _teacher(self, kind: str, targets: PolicyTargets | None, proprio: torch.Tensor | None = None) -> torch.Tensor:
        if targets is None:
            raise ValueError("the autoregressive variant needs targets (teacher forcing)")
        if kind == "demo_lat":
            return targets.demo_latents.flatten(1)
        if kind == "agent_lat":
            return targets.agent_latents
        return self.normalize_actions(targets.actions, proprio)
