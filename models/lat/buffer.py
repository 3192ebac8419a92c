"""Latent action buffer Z of A3C: the codes of exactly the last B batches, with their embodiment ids."""

from __future__ import annotations

from collections import deque

import torch


class LatentActionBuffer:
    """Keeps the (codes [b, l_z] Long, embodiment [b] Long) of the last ``num_batches`` pushed batches.

    Codes (indices) are stored rather than vectors so a sample always uses the current codebook.
    """

    def __init__(self, num_batches: int):
        if num_batches < 1:
            raise ValueError(f"LatentActionBuffer: num_batches={num_batches!r} must be >= 1")
        self.num_batches = num_batches
        self._batches: deque[tuple[torch.Tensor, torch.Tensor]] = deque(maxlen=num_batches)

    def __len__(self) -> int:
        return len(self._batches)

    def push(self, codes: torch.Tensor, embodiment: torch.Tensor) -> None:
        if codes.dim() != 2 or embodiment.shape != codes.shape[:1]:
            raise ValueError(
                f"push: codes {tuple(codes.shape)} must be [b, l_z], embodiment {tuple(embodiment.shape)} [b]"
            )
        self._batches.append((codes.detach().long().cpu().clone(), embodiment.detach().long().cpu().clone()))

    def batches(self) -> list[tuple[torch.Tensor, torch.Tensor]]:
        return list(self._batches)

    def contents(self) -> tuple[torch.Tensor, torch.Tensor]:
        """All stored (codes [M, l_z], embodiment [M]), oldest batch first."""
        if not self._batches:
            raise RuntimeError("latent action buffer is empty")
        return torch.cat([c for c, _ in self._batches]), torch.cat([e for _, e in self._batches])

    def sample(
        self, target_embodiment: torch.Tensor, cross_embodiment: bool = True, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """For each target frame (embodiment ids [n]) sample one stored latent action -> (codes [n, l_z], src emb [n]).

        With ``cross_embodiment`` a latent action from a different embodiment is chosen when the buffer holds one.
        """
        codes, emb = self.contents()
        return sample_codes(codes, emb, target_embodiment.cpu(), cross_embodiment, generator)


def sample_codes(
    codes: torch.Tensor,
    emb: torch.Tensor,
    target: torch.Tensor,
    cross_embodiment: bool,
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """codes [M, l_z], emb [M], target [n] -> sampled (codes [n, l_z], emb [n])"""
    weights = torch.ones(target.shape[0], codes.shape[0])  # [n, M]
    if cross_embodiment:
        other = (emb[None, :] != target[:, None]).float()  # [n, M]
        has_other = other.sum(1, keepdim=True) > 0
        weights = torch.where(has_other, other, weights)
    idx = torch.multinomial(weights, 1, generator=generator).squeeze(1)  # [n]
    return codes[idx], emb[idx]
