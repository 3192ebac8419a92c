"""Qwen2.5-VL as the policy's backbone (the paper's choice), through ``inputs_embeds`` and a full 4-D mask.

Only the language model of ``Qwen2_5_VLForConditionalGeneration`` is used: the policy feeds its own token
embeddings (ViT frame tokens, proprioception, instruction bytes, extended-vocabulary tokens), projected to Qwen's
width, so no tokenizer files are needed. The attention pattern of ``models.policy.sequence`` (bidirectional prefix,
parallel query blocks) is passed as an additive float mask [B, 1, Nq, Nkv] inside the ``{"full_attention": ...}``
mapping, which transformers uses as-is instead of building its causal mask. Positions are 1-D (text-style M-RoPE:
the same index on the temporal/height/width axes), continued across cached calls.

Weights: ``from_pretrained(path, local_files_only=True)`` when ``cfg.qwen_path`` is given (nothing is ever
downloaded); ``cfg.qwen_config`` (a Qwen2_5_VLConfig dict) builds a random-initialised model (tests, tiny sizes).
"""

from __future__ import annotations

import copy

import torch
import torch.nn as nn


class QwenCache:
    """Wraps a transformers DynamicCache with the ``length`` the policy's decoding loop reads."""

    def __init__(self, config):
        from transformers import DynamicCache

        self.inner = DynamicCache(config=config)

    @property
    def length(self) -> int:
        return int(self.inner.get_seq_length())

    def clone(self) -> "QwenCache":
        c = QwenCache.__new__(QwenCache)
        c.inner = copy.deepcopy(self.inner)
        return c


def tiny_qwen_config(hidden_size: int = 64, layers: int = 2, heads: int = 4, kv_heads: int = 2) -> dict:
    """A small Qwen2.5-VL config dict (random init, offline) for tests and CPU runs."""
    head_dim = hidden_size // heads
    # mrope_section splits head_dim/2 rotary frequencies over (t, h, w)
    half = head_dim // 2
    sec = [half - 2 * (half // 3), half // 3, half // 3]
    return dict(
        text_config=dict(
            vocab_size=64,
            hidden_size=hidden_size,
            intermediate_size=2 * hidden_size,
            num_hidden_layers=layers,
            num_attention_heads=heads,
            num_key_value_heads=kv_heads,
            max_position_embeddings=1024,
            bos_token_id=0,
            eos_token_id=1,
            rope_parameters={"rope_type": "default", "rope_theta": 10000.0, "mrope_section": sec},
        ),
        vision_config=dict(
            depth=1,
            hidden_size=32,
            intermediate_size=64,
            num_heads=2,
            out_hidden_size=hidden_size,
            fullatt_block_indexes=[0],
        ),
        image_token_id=60,
        video_token_id=61,
        vision_start_token_id=62,
        vision_end_token_id=63,
    )


def load_qwen_language_model(path: str | None, config: dict | None) -> nn.Module:
    from transformers import Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration

    if path is not None:
        full = Qwen2_5_VLForConditionalGeneration.from_pretrained(
            path, local_files_only=True, attn_implementation="sdpa"
        )
    else:
        full = Qwen2_5_VLForConditionalGeneration(Qwen2_5_VLConfig(**config))
    return full.model.language_model  # Qwen2_5_VLTextModel (the vision tower and LM head are not used)


class QwenBackbone(nn.Module):
    """Same interface as ``InHouseBackbone``: (x [B,Nq,D], attn_mask [B,Nq,Nkv] bool, cache) -> (hidden, cache)."""

    def __init__(self, dim: int, path: str | None = None, config: dict | None = None):
        super().__init__()
        self.lm = load_qwen_language_model(path, config)
        hidden = self.lm.config.hidden_size
        self.dim = dim
        self.proj_in = nn.Linear(dim, hidden) if hidden != dim else nn.Identity()
        self.proj_out = nn.Linear(hidden, dim) if hidden != dim else nn.Identity()

    def new_cache(self) -> QwenCache:
        return QwenCache(self.lm.config)

    def forward(
        self, x: torch.Tensor, attn_mask: torch.Tensor, cache: QwenCache | None = None
    ) -> tuple[torch.Tensor, QwenCache | None]:
        dtype = next(self.lm.parameters()).dtype
        emb = self.proj_in(x).to(dtype)  # [B, Nq, H]
        past = cache.length if cache is not None else 0
        if attn_mask.shape[-1] != past + x.shape[1]:
            raise ValueError(f"attn_mask covers {attn_mask.shape[-1]} keys, cache has {past} + {x.shape[1]} new")
        add_mask = torch.zeros(attn_mask.shape, dtype=dtype, device=x.device)
        add_mask = add_mask.masked_fill(~attn_mask, torch.finfo(dtype).min)[:, None]  # [B, 1, Nq, Nkv]
        pos = (torch.arange(x.shape[1], device=x.device) + past)[None].expand(x.shape[0], -1)  # [B, Nq]
        out = self.lm(
            inputs_embeds=emb,
            attention_mask={"full_attention": add_mask, "sliding_attention": add_mask},
            position_ids=pos,
            cache=None if cache is None else cache.inner,
            use_cache=cache is not None,
        )
        return self.proj_out(out.last_hidden_state.to(x.dtype)), cache
