"""Small reusable modules: an MLP, attention pooling, and the action decoder."""

from __future__ import annotations

import torch
import torch.nn as nn


def mlp(d_in: int, d_hidden: int, d_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, d_hidden), nn.GELU(), nn.Linear(d_hidden, d_out))


class AttentionPool(nn.Module):
    """``n_queries`` learned queries cross-attend over tokens: [B, N, d_in] -> [B, n_queries, d_out].

    Used per frame (patch tokens -> a few tokens, a one-layer perceiver resampler) and by the action decoder.
    """

    def __init__(self, d_in: int, d_out: int, n_queries: int, heads: int):
        super().__init__()
        self.proj = nn.Linear(d_in, d_out) if d_in != d_out else nn.Identity()
        self.queries = nn.Parameter(torch.randn(n_queries, d_out) * 0.02)
        self.norm_kv = nn.LayerNorm(d_out)
        self.attn = nn.MultiheadAttention(d_out, heads, batch_first=True)
        self.norm_out = nn.LayerNorm(d_out)
        self.mlp = mlp(d_out, 2 * d_out, d_out)

    def forward(self, x: torch.Tensor, key_padding: torch.Tensor | None = None) -> torch.Tensor:
        """x [B, N, d_in], key_padding [B, N] True = ignore -> [B, n_queries, d_out]"""
        kv = self.norm_kv(self.proj(x))
        q = self.queries[None].expand(x.shape[0], -1, -1)
        y, _ = self.attn(q, kv, kv, key_padding_mask=key_padding, need_weights=False)
        y = y + q
        return y + self.mlp(self.norm_out(y))


class ActionDecoder(nn.Module):
    """Action-query outputs [B, n, D] -> attention pooling into one embedding [B, D] -> MLP -> chunk [B, k, A]."""

    def __init__(self, dim: int, heads: int, chunk_size: int, action_dim: int):
        super().__init__()
        self.pool = AttentionPool(dim, dim, 1, heads)
        self.head = nn.Sequential(nn.LayerNorm(dim), mlp(dim, 4 * dim, chunk_size * action_dim))
        self.chunk_size, self.action_dim = chunk_size, action_dim

    def forward(self, act_tokens: torch.Tensor) -> torch.Tensor:
        pooled = self.pool(act_tokens)[:, 0]  # [B, D]
        return self.head(pooled).view(-1, self.chunk_size, self.action_dim)  # [B, k, A] (normalised units)
