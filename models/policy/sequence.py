"""Token sequence assembly and the attention pattern of parallel (and autoregressive) decoding.

A sequence is a list of parts; each part has a *segment*: 0 for the prefix (demo, agent observations, instruction,
EOP), g >= 1 for the g-th decoded block (its START token followed by its n query tokens). The attention pattern
(True = may attend), built by ``attention_mask``:

* prefix -> prefix: bidirectional (video, images and text exchange information freely);
* prefix -> blocks: never (nothing in the prefix attends to a query or START token, so the prefix encoding is
  the same whatever is decoded after it, and it can be cached);
* block g -> prefix and block g' < g: yes (robot-action queries read the latent-action queries' outputs, as the
  ACT block follows the LACT blocks in the paper);
* block g -> block g, parallel decoding: bidirectional among the START token and the n queries. The queries'
  inputs are empty (zero content + position info), and the ground-truth latent codes / actions are *never*
  inputs of the parallel pass, so no target can leak into a prediction (the point of Eq. 7);
* block g -> block g, autoregressive variant (Table V(d)): causal; its inputs are the teacher-forced ground-truth
  tokens shifted by one, which is exactly the shortcut the paper's parallel design removes;
* padding keys (absent instruction bytes) are masked; every token may attend to itself so that no row is empty.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch


@dataclass
class Part:
    name: str  # what the tokens are ("demo", "obs", "text", "eop", "block:<kind>", ...)
    emb: torch.Tensor  # [B, n, D]
    valid: torch.Tensor  # [B, n] bool, False = padding
    segment: int  # 0 = prefix, g >= 1 = decoded block g


@dataclass
class Sequence:
    parts: list[Part] = field(default_factory=list)

    def add(self, name: str, emb: torch.Tensor, segment: int, valid: torch.Tensor | None = None) -> slice:
        """Append a part, return its slice in the concatenated sequence."""
        start = self.length
        if valid is None:
            valid = torch.ones(emb.shape[:2], dtype=torch.bool, device=emb.device)
        self.parts.append(Part(name, emb, valid, segment))
        return slice(start, start + emb.shape[1])

    @property
    def length(self) -> int:
        return sum(p.emb.shape[1] for p in self.parts)

    def tensors(self, first_part: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """-> (x [B, N, D], valid [B, N], segment [N]) of parts[first_part:]"""
        ps = self.parts[first_part:]
        x = torch.cat([p.emb for p in ps], 1)
        valid = torch.cat([p.valid for p in ps], 1)
        seg = torch.cat([torch.full((p.emb.shape[1],), p.segment, dtype=torch.long, device=x.device) for p in ps])
        return x, valid, seg

    def all_meta(self) -> tuple[torch.Tensor, torch.Tensor]:
        valid = torch.cat([p.valid for p in self.parts], 1)
        seg = torch.cat(
            [torch.full((p.emb.shape[1],), p.segment, dtype=torch.long, device=valid.device) for p in self.parts]
        )
        return valid, seg


def attention_mask(
    segment: torch.Tensor, valid: torch.Tensor, causal_blocks: bool, n_new: int | None = None
) -> torch.Tensor:
    """segment [N], valid [B, N] -> bool mask [B, Nq, N] (Nq = n_new last rows, default all N). See module doc."""
    N = segment.shape[0]
    sq, sk = segment[:, None], segment[None, :]  # [N, 1], [1, N]
    allowed = (sk == 0) | ((sq > 0) & (sk <= sq))  # prefix keys for all; earlier/same blocks for block tokens
    idx = torch.arange(N, device=segment.device)
    if causal_blocks:  # autoregressive variant: causal inside a block
        allowed = allowed & ~((sq == sk) & (sq > 0) & (idx[None, :] > idx[:, None]))
    mask = allowed[None] & valid[:, None, :]  # [B, N, N]
    mask = mask | torch.eye(N, dtype=torch.bool, device=segment.device)[None]
    if n_new is not None:
        mask = mask[:, N - n_new :]
    return mask
