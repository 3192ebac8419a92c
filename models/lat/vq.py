"""Vector quantiser with straight-through gradients, commitment loss and dead-code restart (VQ-VAE)."""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F


def sq_distances(z: torch.Tensor, codebook: torch.Tensor) -> torch.Tensor:
    """Squared L2 distances: z [..., C], codebook [K, C] -> [..., K]."""
    return z.pow(2).sum(-1, keepdim=True) - 2.0 * z @ codebook.t() + codebook.pow(2).sum(-1)


class VectorQuantizer(nn.Module):
    """z_e [B, l, C] -> (z_q straight-through [B, l, C], codes [B, l], losses).

    Losses: ``codebook`` = ||sg(z_e) - e||^2 (moves codes), ``commitment`` = ||z_e - sg(e)||^2 (weighted by beta
    outside). Usage is an EMA of code frequencies (buffer ``usage``, sums to 1); ``restart_dead_codes`` re-initialises
    codes whose usage fell below ``threshold / K`` from recent encoder outputs.
    """

    def __init__(self, num_codes: int, code_dim: int, usage_decay: float = 0.99):
        super().__init__()
        self.num_codes = num_codes
        self.codebook = nn.Parameter(torch.randn(num_codes, code_dim) * 0.5)
        self.register_buffer("usage", torch.full((num_codes,), 1.0 / num_codes))
        self.register_buffer("initialised", torch.zeros((), dtype=torch.bool))  # data-dependent init done?
        self.usage_decay = usage_decay

    def distances(self, z: torch.Tensor) -> torch.Tensor:
        """z [..., C] -> squared distances to every code [..., K]"""
        return sq_distances(z, self.codebook)

    def lookup(self, codes: torch.Tensor) -> torch.Tensor:
        """codes Long [...] -> embeddings [..., C]"""
        return F.embedding(codes, self.codebook)

    def quantize_codes(self, z_e: torch.Tensor) -> torch.Tensor:
        """z_e [..., C] -> nearest code indices Long [...]"""
        return self.distances(z_e).argmin(-1)

    @torch.no_grad()
    def init_from_data(self, z_e: torch.Tensor, generator: torch.Generator | None = None) -> None:
        """First training batch: codebook <- random encoder outputs (so every code starts near the data)."""
        z = z_e.detach().reshape(-1, self.codebook.shape[1])
        pick = torch.randint(0, z.shape[0], (self.num_codes,), generator=generator).to(z.device)
        noise = torch.randn(self.num_codes, z.shape[1], generator=generator).to(z) * 0.05 * z.std().clamp_min(1e-3)
        self.codebook.data.copy_(z[pick] + noise)
        self.initialised.fill_(True)

    def forward(self, z_e: torch.Tensor, update_usage: bool = False):
        if update_usage and not bool(self.initialised):
            self.init_from_data(z_e)
        codes = self.quantize_codes(z_e)  # [B, l]
        e = self.lookup(codes)  # [B, l, C]
        losses = {"codebook": F.mse_loss(e, z_e.detach()), "commitment": F.mse_loss(z_e, e.detach())}
        z_q = z_e + (e - z_e).detach()  # straight-through estimator
        if update_usage:
            self.update_usage(codes)
        return z_q, codes, losses

    @torch.no_grad()
    def update_usage(self, codes: torch.Tensor) -> None:
        freq = torch.bincount(codes.flatten(), minlength=self.num_codes).float()
        freq = freq / freq.sum().clamp_min(1.0)
        self.usage.mul_(self.usage_decay).add_(freq, alpha=1.0 - self.usage_decay)

    @torch.no_grad()
    def restart_dead_codes(
        self, recent_z_e: torch.Tensor, threshold: float, generator: torch.Generator | None = None
    ) -> int:
        """Re-initialise dead codes from random rows of ``recent_z_e`` [M, C] (plus small noise). Returns the count."""
        dead = (self.usage < threshold / self.num_codes).nonzero().flatten()
        if dead.numel() == 0 or recent_z_e.numel() == 0:
            return 0
        z = recent_z_e.detach().reshape(-1, self.codebook.shape[1]).to(self.codebook)
        pick = torch.randint(0, z.shape[0], (dead.numel(),), generator=generator, device="cpu").to(z.device)
        noise = torch.randn(dead.numel(), z.shape[1], generator=generator, device="cpu").to(z) * 0.01
        self.codebook.data[dead] = z[pick] + noise * z.std().clamp_min(1e-3)
        self.usage[dead] = 1.0 / self.num_codes
        return int(dead.numel())


def perplexity(codes: torch.Tensor, num_codes: int) -> float:
    """exp(entropy) of the code histogram of ``codes`` (1 = collapse, K = uniform)."""
    p = torch.bincount(codes.flatten().cpu(), minlength=num_codes).float()
    p = p / p.sum().clamp_min(1.0)
    return float(torch.exp(-(p[p > 0] * p[p > 0].log()).sum()))
