"""The in-house backbone ("LM"): a stack of ``models.vit.Block`` with a boolean attention mask and a KV cache.

Interface shared with the Qwen2.5-VL adapter (``qwen_backbone.QwenBackbone``)::

    hidden, cache = backbone(x [B, Nq, D], attn_mask [B, Nq, Nkv] bool (True = may attend), cache=None)

With ``cache`` (from ``new_cache()``), the keys/values of ``x`` are appended to it and ``attn_mask`` covers
``cache.length + Nq`` keys. Without a cache the call is a plain full-sequence forward (training).
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from models.vit import Block


class KVCache:
    """Per-layer keys/values [B, h, N, d]; ``crop(n)`` forgets everything after the first n tokens."""

    def __init__(self, depth: int):
        self.k: list[torch.Tensor | None] = [None] * depth
        self.v: list[torch.Tensor | None] = [None] * depth

    @property
    def length(self) -> int:
        return 0 if self.k[0] is None else self.k[0].shape[2]

    def append(self, layer: int, k: torch.Tensor, v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if self.k[layer] is not None:
            k = torch.cat([self.k[layer], k], dim=2)
            v = torch.cat([self.v[layer], v], dim=2)
        self.k[layer], self.v[layer] = k, v
        return k, v

    def crop(self, n: int) -> None:
        for i in range(len(self.k)):
            if self.k[i] is not None:
                self.k[i], self.v[i] = self.k[i][:, :, :n], self.v[i][:, :, :n]

    def clone(self) -> "KVCache":
        c = KVCache(len(self.k))
        c.k, c.v = list(self.k), list(self.v)  # tensors are never modified in place: sharing is safe
        return c


class CachedBlock(Block):
    """``models.vit.Block`` (same parameters) whose attention can append to and read from a KV cache."""

    def attention_cached(self, x: torch.Tensor, attn_mask: torch.Tensor, cache: KVCache, layer: int) -> torch.Tensor:
        B, N, D = x.shape
        q, k, v = self.qkv(x).view(B, N, 3, self.heads, D // self.heads).permute(2, 0, 3, 1, 4)  # 3 x [B,h,N,d]
        k, v = cache.append(layer, k, v)  # [B, h, Nkv, d]
        y = F.scaled_dot_product_attention(
            q, k, v, attn_mask=attn_mask, dropout_p=self.dropout if self.training else 0.0
        )
        return self.proj(y.transpose(1, 2).reshape(B, N, D))

    def forward_cached(self, x: torch.Tensor, attn_mask: torch.Tensor, cache: KVCache, layer: int) -> torch.Tensor:
        x = x + self.attention_cached(self.norm1(x), attn_mask, cache, layer)
        return x + self.mlp(self.norm2(x))


class InHouseBackbone(nn.Module):
    def __init__(self, dim: int, depth: int, heads: int, mlp_ratio: float = 4.0, dropout: float = 0.0):
        super().__init__()
        self.dim = dim
        self.blocks = nn.ModuleList(CachedBlock(dim, heads, mlp_ratio, dropout) for _ in range(depth))
        self.norm = nn.LayerNorm(dim)

    def new_cache(self) -> KVCache:
        return KVCache(len(self.blocks))

    def forward(
        self, x: torch.Tensor, attn_mask: torch.Tensor, cache: KVCache | None = None
    ) -> tuple[torch.Tensor, KVCache | None]:
        mask = attn_mask[:, None]  # [B, 1, Nq, Nkv] broadcast over heads
        if cache is None:
            for blk in self.blocks:
                x = blk(x, mask)
        else:
            past = cache.length
            if mask.shape[-1] != past + x.shape[1]:
                raise ValueError(f"attn_mask covers {mask.shape[-1]} keys, cache has {past} + {x.shape[1]} new")
            for i, blk in enumerate(self.blocks):
                x = blk.forward_cached(x, mask, cache, i)
        return self.norm(x), cache
