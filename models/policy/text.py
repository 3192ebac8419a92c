"""Instruction tokens: a byte-level tokenizer and a pluggable text-encoder interface.

A text encoder is any ``nn.Module`` with
``forward(texts: list[str | None], device) -> (tokens [B, L, D], valid [B, L])`` (``valid`` False = padding /
no instruction). ``ByteTextEncoder`` is the default: UTF-8 bytes (+ BOS), a learned embedding and fixed sin-cos
positions; the backbone does the contextualisation. A pretrained LM encoder can be
plugged in by passing another module to ``ViVLA(cfg, text_encoder=...)`` (its output width must be ``cfg.dim``).
"""

from __future__ import annotations

import torch
import torch.nn as nn

from models.vit import sincos_1d

PAD, BOS, BYTE_OFFSET = 0, 1, 2
BYTE_VOCAB = 256 + BYTE_OFFSET


class ByteTokenizer:
    """str -> byte ids (+2 offset) after a BOS; ``None`` or "" -> no tokens."""

    def __init__(self, max_len: int):
        self.max_len = max_len

    def encode(self, text: str | None) -> list[int]:
        if not text:
            return []
        # only the first max_len characters can matter (each is >= 1 byte); a lone surrogate becomes b"?"
        ids = [BOS] + [b + BYTE_OFFSET for b in text[: self.max_len].encode("utf-8", errors="replace")]
        return ids[: self.max_len]

    def batch(self, texts: list[str | None]) -> tuple[torch.Tensor, torch.Tensor]:
        """-> (ids [B, L] long, valid [B, L] bool), L = longest in the batch (0 when nobody has an instruction)."""
        enc = [self.encode(t) for t in texts]
        L = max((len(e) for e in enc), default=0)
        ids = torch.full((len(texts), L), PAD, dtype=torch.long)
        for i, e in enumerate(enc):
            ids[i, : len(e)] = torch.tensor(e, dtype=torch.long)
        return ids, ids != PAD


class ByteTextEncoder(nn.Module):
    def __init__(self, dim: int, max_len: int):
        super().__init__()
        self.tokenizer = ByteTokenizer(max_len)
        self.embed = nn.Embedding(BYTE_VOCAB, dim, padding_idx=PAD)
        self.dim = dim
        nn.init.normal_(self.embed.weight, std=0.02)

    def forward(self, texts: list[str | None], device: torch.device | str) -> tuple[torch.Tensor, torch.Tensor]:
        ids, valid = self.tokenizer.batch(texts)
        ids, valid = ids.to(device), valid.to(device)
        pos = sincos_1d(torch.arange(ids.shape[1], device=device), self.dim)  # [L, D]
        return self.embed(ids) + pos[None] * valid[..., None], valid  # [B, L, D], [B, L]
