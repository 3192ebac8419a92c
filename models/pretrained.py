"""Optional pretrained backbones from LOCAL files only (never downloaded).

- ``load_vit_safetensors(vit, path)``: weights for ``models.vit.ViT`` from a safetensors file, either a bare ViT
  state dict or a full ``MAE`` state dict (keys prefixed ``encoder.``), e.g. written by ``vivla train mae``.
- ``DinoV2Features``: a frozen transformers ``Dinov2Model`` loaded from a local directory with
  ``local_files_only=True``, returning patch tokens [B, N, hidden] for frames in [0, 1].
"""

from __future__ import annotations

import os
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def load_vit_safetensors(vit: nn.Module, path: str | os.PathLike) -> None:
    """Load ViT weights from ``path`` (a .safetensors file, or a checkpoint directory holding model.safetensors)."""
    from safetensors.torch import load_file

    from models.checkpoint import CheckpointError, load_into

    p = Path(path)
    if p.is_dir():
        p = p / "model.safetensors"
    if not p.is_file() or p.suffix != ".safetensors":
        raise CheckpointError(f"ViT weights {p} not found (need a local .safetensors file; nothing is downloaded)")
    try:
        state = load_file(str(p))
    except Exception as exc:  # safetensors raises several types for corrupt files
        raise CheckpointError(f"{p} is corrupt or not a safetensors file: {exc}") from exc
    own = set(vit.state_dict())
    for prefix in ("", "encoder.", "phi.", "vit."):
        sub = {k[len(prefix) :]: v for k, v in state.items() if k.startswith(prefix)}
        if own <= set(sub):
            load_into(vit, {k: sub[k] for k in own}, where=str(p))
            return
    load_into(vit, state, where=str(p))  # raises with the list of missing / unexpected keys


class DinoV2Features(nn.Module):
    """Frozen local DINOv2: frames [B, 3, H, W] in [0, 1] -> patch tokens [B, N, hidden] (CLS/registers dropped)."""

    def __init__(self, path: str | os.PathLike, img_size: int):
        super().__init__()
        p = Path(path)
        if not p.is_dir() or not (p / "config.json").is_file():
            raise FileNotFoundError(
                f"DINOv2 directory {p} not found or has no config.json (local weights only; nothing is downloaded)"
            )
        try:
            from transformers import AutoModel
        except ImportError as exc:  # pragma: no cover - transformers is pinned in requirements
            raise ImportError("DINOv2 features need the 'transformers' package") from exc
        self.model = AutoModel.from_pretrained(str(p), local_files_only=True, use_safetensors=True)
        self.model.eval().requires_grad_(False)
        cfg = self.model.config
        self.patch_size = int(cfg.patch_size)
        self.hidden = int(cfg.hidden_size)
        self.skip = 1 + int(getattr(cfg, "num_register_tokens", 0) or 0)
        if img_size % self.patch_size != 0:
            raise ValueError(f"img_size {img_size} is not a multiple of the DINOv2 patch size {self.patch_size}")
        self.img_size = img_size
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def train(self, mode: bool = True):
        super().train(mode)
        self.model.eval()  # stays frozen
        return self

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        if frames.shape[-1] != self.img_size or frames.shape[-2] != self.img_size:
            frames = F.interpolate(frames, size=(self.img_size, self.img_size), mode="bilinear", align_corners=False)
        x = (frames - self.mean) / self.std
        out = self.model(pixel_values=x).last_hidden_state  # [B, skip + N, hidden]
        return out[:, self.skip :]
