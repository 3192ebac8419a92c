"""Instruction tokenizers: the word vocabulary covers the task suite and keeps every instruction apart; the byte
encoder (older checkpoints) is unchanged."""

from __future__ import annotations

import itertools
from pathlib import Path

import pytest
import torch

from models.policy.config import ViVLAConfig
from models.policy.text import (
    BOS,
    BYTE_OFFSET,
    BYTE_VOCAB,
    PAD,
    UNK,
    WORD_OFFSET,
    WORD_PATTERN,
    WORD_VOCAB,
    WORDS,
    ByteTextEncoder,
    ByteTokenizer,
    WordTextEncoder,
    WordTokenizer,
    make_text_encoder,
)
from models.vit import sincos_1d

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[1]


def default_tokenizer():
    cfg = ViVLAConfig()
    enc = make_text_encoder(cfg.text_encoder, 16, cfg.max_text_len)
    assert isinstance(enc, WordTextEncoder) and isinstance(enc.tokenizer, WordTokenizer)
    return enc.tokenizer


def suite_instructions() -> list[str]:
    from sim_bridge.tasks import TASKS

    out = [t.instruction for t in TASKS.values()]
    assert out and all(isinstance(s, str) and s.strip() for s in out)
    return out


# ------------------------------------------------------------------------------------------------ vocabulary
def test_vocabulary_ids_are_fixed():
    assert (PAD, BOS, UNK, WORD_OFFSET) == (0, 1, 2, 3)
    assert len(set(WORDS)) == len(WORDS) and WORD_VOCAB == WORD_OFFSET + len(WORDS)
    # the head of the vocabulary is stored in checkpoints: these ids must never move
    head = (
        "red",
        "green",
        "blue",
        "yellow",
        "purple",
        "orange",
        "cube",
        "cylinder",
        "target",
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
        ",",
        ".",
    )
    assert WORDS[: len(head)] == head
    for w in WORDS:  # every entry is one lowercase token of the splitter, so it can actually be produced
        assert w == w.lower() and WORD_PATTERN.findall(w) == [w], w


def test_default_config_uses_words_and_validates():
    assert ViVLAConfig().text_encoder == "words" and ViVLAConfig().max_text_len == 32
    assert ViVLAConfig(text_encoder="bytes").text_encoder == "bytes"
    with pytest.raises(ValueError, match="'sentencepiece'"):
        ViVLAConfig(text_encoder="sentencepiece")
    with pytest.raises(ValueError, match="'chars'"):
        make_text_encoder("chars", 16, 32)
    assert isinstance(make_text_encoder("bytes", 16, 32), ByteTextEncoder)


# ------------------------------------------------------------------------------------------------ (a) task suite
def test_suite_instructions_are_covered_uncut_and_distinct():
    tok = default_tokenizer()
    instructions = suite_instructions()
    seqs = {}
    for text in instructions:
        assert tok.unknown_words(text) == [], f"{text!r} has words outside WORDS: {tok.unknown_words(text)}"
        ids = tok.encode(text)
        n_words = len(WORD_PATTERN.findall(text.lower()))
        assert len(ids) == 1 + n_words <= tok.max_len, f"{text!r} is cut ({n_words} words, max_len {tok.max_len})"
        assert ids[0] == BOS and UNK not in ids and PAD not in ids
        seqs[text] = tuple(ids)
    for (a, ia), (b, ib) in itertools.combinations(seqs.items(), 2):
        assert ia != ib, f"{a!r} and {b!r} encode to the same tokens"
    ids, valid = tok.batch(instructions)  # and the padded batch keeps them apart too
    assert len({tuple(r[v].tolist()) for r, v in zip(ids, valid)}) == len(set(instructions))


def test_instructions_that_bytes_merged_are_distinct_words():
    a, b = "touch the green cube, then the red cube", "touch the green cube, then the blue cube"
    assert ByteTokenizer(32).encode(a) == ByteTokenizer(32).encode(b)  # the old failure: cut at 32 bytes
    tok = default_tokenizer()
    assert tok.encode(a) != tok.encode(b)


# ------------------------------------------------------------------------------------------------ (b) golden ids
def test_golden_word_ids():
    tok = WordTokenizer(32)
    assert tok.encode("Touch the red cube, then the BLUE cylinder.") == [1, 12, 13, 3, 9, 27, 14, 13, 5, 10, 28]
    assert tok.encode("pick up the yellow cube and place it on the green cube") == [
        1,
        17,
        18,
        13,
        6,
        9,
        19,
        20,
        21,
        22,
        13,
        4,
        9,
    ]
    assert tok.encode("push the purple cylinder to the orange target!") == [1, 15, 13, 7, 10, 16, 13, 8, 11, 2]
    assert tok.unknown_words("Wiggle the red cube!") == ["wiggle", "!"]
    assert tok.encode("Wiggle the red cube!") == [1, 2, 13, 3, 9, 2]


def test_word_tokenizer_edge_cases():
    tok = WordTokenizer(4)
    assert tok.encode(None) == [] and tok.encode("") == [] and tok.unknown_words(None) == []
    assert tok.encode("   ") == [BOS]  # text present but no words: just BOS (still "has an instruction")
    assert tok.encode("touch the red cube, then") == [1, 12, 13, 3]  # cut to max_len, BOS included
    for text in ["\x00" * 10, "\ud800", "a\udfffb", "\u202e" * 5 + "evil", "🤖" * 100, "x" * 100_000, "İ" * 50]:
        ids = tok.encode(text)
        assert 1 <= len(ids) <= 4 and all(0 <= i < WORD_VOCAB for i in ids)
    ids, valid = tok.batch(["touch", None, ""])
    assert ids.tolist() == [[1, 12]] + [[0, 0]] * 2 and valid.tolist() == [[True, True]] + [[False, False]] * 2
    ids, valid = tok.batch([None, None])
    assert ids.shape == (2, 0) and valid.shape == (2, 0) and ids.dtype == torch.long and valid.dtype == torch.bool


# ------------------------------------------------------------------------------------------------ (c) bytes unchanged
def test_byte_encoder_is_unchanged():
    tok = ByteTokenizer(32)
    assert (PAD, BOS, BYTE_OFFSET, BYTE_VOCAB) == (0, 1, 2, 258)
    assert tok.encode("Hi é") == [1, 72 + 2, 105 + 2, 32 + 2, 0xC3 + 2, 0xA9 + 2]
    assert tok.encode(None) == [] and tok.encode("") == [] and len(tok.encode("x" * 100)) == 32
    torch.manual_seed(0)
    enc = ByteTextEncoder(16, 32)
    assert enc.embed.weight.shape == (258, 16)
    out, valid = enc(["Hi", None], "cpu")
    ids = torch.tensor([[1, 74, 107], [0, 0, 0]])
    want = enc.embed(ids) + sincos_1d(torch.arange(3), 16)[None] * (ids != 0)[..., None]
    assert torch.equal(out, want) and valid.tolist() == [[True] * 3, [False] * 3]


def test_shipped_byte_checkpoint_still_loads_as_bytes():
    ckpt = ROOT / "models" / "checkpoints" / "policy_tiny"
    if not (ckpt / "config.json").is_file():
        pytest.skip("no shipped policy checkpoint")
    from models.policy.io import load_policy

    model, _ = load_policy(ckpt)  # strict state-dict load: fails if the text embedding changed shape
    assert model.cfg.text_encoder == "bytes" and isinstance(model.text, ByteTextEncoder)
    assert model.text.embed.weight.shape[0] == BYTE_VOCAB


# ------------------------------------------------------------------------------------------------ (d) word encoder
def test_word_text_encoder_shapes_and_zero_padding():
    torch.manual_seed(0)
    enc = WordTextEncoder(32, 16)
    assert enc.embed.weight.shape == (WORD_VOCAB, 32) and enc.embed.padding_idx == PAD
    assert torch.all(enc.embed.weight[PAD] == 0) and 0.01 < enc.embed.weight[1:].std().item() < 0.03
    texts = ["touch the red cube", None, "push the blue cube to the green target", ""]
    out, valid = enc(texts, "cpu")
    L = 1 + 8  # BOS + the longest instruction's words
    assert out.shape == (4, L, 32) and valid.shape == (4, L) and valid.dtype == torch.bool
    assert valid.sum(1).tolist() == [5, 0, 9, 0]
    assert torch.all(out[~valid] == 0)  # padding positions: exactly zero (no position code leaks in)
    assert torch.all(out[valid].abs().sum(-1) > 0)
    ids, _ = enc.tokenizer.batch(texts)
    want = enc.embed(ids[0, :5]) + sincos_1d(torch.arange(5), 32)
    assert torch.allclose(out[0, :5], want)
    out.sum().backward()  # trainable, and the PAD row gets no gradient
    assert enc.embed.weight.grad is not None and torch.all(enc.embed.weight.grad[PAD] == 0)
    empty, v0 = enc([None, ""], "cpu")
    assert empty.shape == (2, 0, 32) and v0.shape == (2, 0)
