"""A small LoRA wrapper for ``nn.Linear`` (post-training: LoRA on the backbone, full fine-tuning of the decoder)."""

from __future__ import annotations

import math

import torch
import torch.nn as nn


class LoRALinear(nn.Module):
    """y = base(x) + (alpha / r) * B(A(x)); ``base`` frozen. B starts at zero, so wrapping changes nothing."""

    def __init__(self, base: nn.Linear, rank: int, alpha: float):
        super().__init__()
        if rank < 1:
            raise ValueError(f"LoRA rank must be >= 1, got {rank}")
        self.base = base
        self.lora_a = nn.Parameter(
            torch.empty(rank, base.in_features, dtype=base.weight.dtype, device=base.weight.device)
        )
        self.lora_b = nn.Parameter(
            torch.zeros(base.out_features, rank, dtype=base.weight.dtype, device=base.weight.device)
        )
        nn.init.kaiming_uniform_(self.lora_a, a=math.sqrt(5))
        self.scale = alpha / rank
        for p in self.base.parameters():
            p.requires_grad_(False)

    # nn.Linear look-alike attributes (some callers read them)
    @property
    def weight(self) -> torch.Tensor:
        return self.base.weight

    @property
    def bias(self) -> torch.Tensor | None:
        return self.base.bias

    @property
    def in_features(self) -> int:
        return self.base.in_features

    @property
    def out_features(self) -> int:
        return self.base.out_features

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.base(x) + (x @ self.lora_a.t() @ self.lora_b.t()) * self.scale

    def merged_weight(self) -> torch.Tensor:
        return self.base.weight + self.scale * self.lora_b @ self.lora_a


def apply_lora(module: nn.Module, rank: int, alpha: float) -> int:
    """Replace every nn.Linear inside ``module`` by a LoRALinear (in place). Returns how many were wrapped."""
    count = 0
    for name, child in list(module.named_children()):
        if isinstance(child, LoRALinear):
            continue
        if type(child) is nn.Linear:
            setattr(module, name, LoRALinear(child, rank, alpha))
            count += 1
        else:
            count += apply_lora(child, rank, alpha)
    return count


def lora_parameters(module: nn.Module) -> list[nn.Parameter]:
    return [p for n, p in module.named_parameters() if n.endswith("lora_a") or n.endswith("lora_b")]
