"""Instruction tokens: a word-level and a byte-level tokenizer, and a pluggable text-encoder interface.

A text encoder is any ``nn.Module`` with
``forward(texts: list[str | None], device) -> (tokens [B, L, D], valid [B, L])`` (``valid`` False = padding /
no instruction). ``make_text_encoder(cfg.text_encoder, ...)`` builds the built-in ones:

* ``"words"`` (default) -- ``WordTextEncoder``: lowercased words and punctuation from the fixed vocabulary
  ``WORDS`` (+ BOS, unknown words -> UNK), a learned embedding and fixed sin-cos positions. Every suite
  instruction fits ``max_text_len`` whole, so two different instructions never become the same tokens.
* ``"bytes"`` -- ``ByteTextEncoder``: UTF-8 bytes (+ BOS), cut at ``max_text_len`` bytes (older checkpoints).

The backbone does the contextualisation. A pretrained LM encoder can be plugged in by passing another module to
``ViVLA(cfg, text_encoder=...)`` (its output width must be ``cfg.dim``).
"""

from __future__ import annotations

import re

import torch
import torch.nn as nn

from models.vit import sincos_1d

PAD, BOS, BYTE_OFFSET = 0, 1, 2
BYTE_VOCAB = 256 + BYTE_OFFSET


class _Tokenizer:
    """Shared batching: subclasses give ``encode(text) -> list[int]`` (ids > PAD)."""

    def encode(self, text: str | None) -> list[int]:  # pragma: no cover - abstract
        raise NotImplementedError

    def batch(self, texts: list[str | None]) -> tuple[torch.Tensor, torch.Tensor]:
        """-> (ids [B, L] long, valid [B, L] bool), L = longest in the batch (0 when nobody has an instruction)."""
        enc = [self.encode(t) for t in texts]
        L = max((len(e) for e in enc), default=0)
        ids = torch.full((len(texts), L), PAD, dtype=torch.long)
        for i, e in enumerate(enc):
            ids[i, : len(e)] = torch.tensor(e, dtype=torch.long)
        return ids, ids != PAD


class ByteTokenizer(_Tokenizer):
    """str -> byte ids (+2 offset) after a BOS; ``None`` or "" -> no tokens."""

    def __init__(self, max_len: int):
        self.max_len = max_len

    def encode(self, text: str | None) -> list[int]:
        if not text:
            return []
        # only the first max_len characters can matter (each is >= 1 byte); a lone surrogate becomes b"?"
        ids = [BOS] + [b + BYTE_OFFSET for b in text[: self.max_len].encode("utf-8", errors="replace")]
        return ids[: self.max_len]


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


# ==================================================================================================== words
# The word vocabulary. Ids are stored in checkpoints (row WORD_OFFSET + i of the embedding is WORDS[i]):
# NEVER reorder or remove entries, only append (a new word gets a fresh, untrained row).
WORDS: tuple[str, ...] = (
    # colours
    "red",
    "green",
    "blue",
    "yellow",
    "purple",
    "orange",
    # shapes and places
    "cube",
    "cylinder",
    "target",
    # the suite's verbs and function words
    "touch",
    "the",
    "then",
    "push",
    "to",
    "pick",
    "up",
    "and",
    "place",
    "it",
    "on",
    "put",
    "lift",
    "a",
    "of",
    # punctuation
    ",",
    ".",
    # likely paraphrases (so a rephrased instruction is not all UNK)
    "block",
    "sphere",
    "ball",
    "box",
    "object",
    "cubes",
    "cylinders",
    "targets",
    "blocks",
    "white",
    "black",
    "pink",
    "brown",
    "gray",
    "grey",
    "cyan",
    "move",
    "slide",
    "stack",
    "grasp",
    "grab",
    "drop",
    "release",
    "reach",
    "go",
    "hold",
    "raise",
    "lower",
    "onto",
    "into",
    "in",
    "at",
    "top",
    "next",
    "left",
    "right",
    "front",
    "behind",
    "near",
    "over",
    "from",
    "first",
    "second",
    "third",
    "finally",
    "after",
    "that",
    "before",
    "down",
    "off",
    "with",
    "an",
    "other",
    "one",
    "two",
    "three",
)
UNK = 2
WORD_OFFSET = 3  # PAD = 0, BOS = 1, UNK = 2, WORDS[i] -> WORD_OFFSET + i
WORD_VOCAB = WORD_OFFSET + len(WORDS)
WORD_IDS: dict[str, int] = {w: WORD_OFFSET + i for i, w in enumerate(WORDS)}
assert len(WORD_IDS) == len(WORDS), "duplicate entry in WORDS"
WORD_PATTERN = re.compile(r"\w+|[^\w\s]")  # a word (letters, digits, _) or one punctuation character


class WordTokenizer(_Tokenizer):
    """str -> lowercased words / punctuation -> ids from ``WORDS`` (unknown -> UNK) after a BOS, at most
    ``max_len`` ids (BOS included); ``None`` or "" -> no tokens."""

    def __init__(self, max_len: int):
        self.max_len = max_len

    @staticmethod
    def words(text: str | None):
        """The lowercased words / punctuation marks of ``text``, in order (a generator)."""
        if not text:
            return
        for m in WORD_PATTERN.finditer(text.lower()):
            yield m.group()

    def encode(self, text: str | None) -> list[int]:
        if not text or self.max_len < 1:
            return []
        ids = [BOS]
        for w in self.words(text):  # stops scanning once full: bounded work on huge hostile strings
            if len(ids) >= self.max_len:
                break
            ids.append(WORD_IDS.get(w, UNK))
        return ids

    def unknown_words(self, text: str | None) -> list[str]:
        """Every word of ``text`` (all of it, not cut at max_len) that maps to UNK, in order."""
        return [w for w in self.words(text) if w not in WORD_IDS]


class WordTextEncoder(nn.Module):
    """Word tokens -> learned embedding + fixed sin-cos positions; padding positions are exactly zero."""

    def __init__(self, dim: int, max_len: int):
        super().__init__()
        self.tokenizer = WordTokenizer(max_len)
        self.embed = nn.Embedding(WORD_VOCAB, dim, padding_idx=PAD)
        self.dim = dim
        nn.init.normal_(self.embed.weight, std=0.02)
        with torch.no_grad():
            self.embed.weight[PAD].zero_()  # padding_idx keeps it zero (no gradient)

    def forward(self, texts: list[str | None], device: torch.device | str) -> tuple[torch.Tensor, torch.Tensor]:
        ids, valid = self.tokenizer.batch(texts)
        ids, valid = ids.to(device), valid.to(device)
        pos = sincos_1d(torch.arange(ids.shape[1], device=device), self.dim)  # [L, D]
        tok = (self.embed(ids) + pos[None]) * valid[..., None].to(self.embed.weight.dtype)
        return tok, valid  # [B, L, D], [B, L]


# ==================================================================================================== factory
TEXT_ENCODERS = {"bytes": ByteTextEncoder, "words": WordTextEncoder}


def make_text_encoder(kind: str, dim: int, max_len: int) -> nn.Module:
    """The built-in text encoder ``kind`` ("bytes" or "words", ``ViVLAConfig.text_encoder``) of width ``dim``."""
    if kind not in TEXT_ENCODERS:
        raise ValueError(f"text encoder kind must be one of {tuple(TEXT_ENCODERS)}, got {kind!r}")
    return TEXT_ENCODERS[kind](dim, max_len)
