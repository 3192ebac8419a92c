"""A tiny U-Net segmenter with heatmap heads (the stand-in for SAM + a keypoint detector, trained on sim renders).

Input RGB uint8 [B, H, W, 3] at ``image_size``; outputs at ``image_size / output_stride``:
- 4 class logits: background, effector (any arm, gripper or hand), solid object, flat target;
- 4 heatmap logits: the effector's tip point, solid centres, flat-target centres, centres of the objects the
  effector touches (CenterNet-style peaks).

Stages (base channels c, stride-2 stem):  [B,3,H,W] -> stem [B,c,H/2] -> down1 [B,2c,H/4] -> down2 [B,3c,H/8]
-> up1 (+down1 skip) [B,2c,H/4] -> up0 (+stem skip) [B,c,H/2] -> head [B,8,H/2].
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from models.perception.config import CLASSES, HEATMAPS, SegmenterConfig


def _block(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride, 1, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
        nn.Conv2d(cout, cout, 3, 1, 1, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


class TinyUNet(nn.Module):
    def __init__(self, config: SegmenterConfig | None = None):
        super().__init__()
        self.config = cfg = config or SegmenterConfig()
        c = cfg.base_channels
        self.register_buffer("mean", torch.tensor([0.5, 0.5, 0.5]).view(1, 3, 1, 1), persistent=False)
        self.stem = _block(3, c, stride=2)
        self.down1 = _block(c, 2 * c, stride=2)
        self.down2 = _block(2 * c, 3 * c, stride=2)
        self.up1 = _block(3 * c + 2 * c, 2 * c)
        self.up0 = _block(2 * c + c, c)
        self.head = nn.Conv2d(c, cfg.n_outputs, 1)
        with torch.no_grad():  # heatmaps start near 0.01 (CenterNet's prior), classes near uniform
            self.head.bias.zero_()
            self.head.bias[len(CLASSES) :] = -4.6
        self.final_up = cfg.output_stride == 1

    def encode(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        s0 = self.stem(x)  # [B, c, H/2, W/2]
        s1 = self.down1(s0)  # [B, 2c, H/4, W/4]
        s2 = self.down2(s1)  # [B, 3c, H/8, W/8]
        return s0, s1, s2

    def decode(self, s0: torch.Tensor, s1: torch.Tensor, s2: torch.Tensor) -> torch.Tensor:
        u1 = self.up1(torch.cat([F.interpolate(s2, size=s1.shape[-2:], mode="nearest"), s1], 1))  # [B, 2c, H/4]
        u0 = self.up0(torch.cat([F.interpolate(u1, size=s0.shape[-2:], mode="nearest"), s0], 1))  # [B, c, H/2]
        out = self.head(u0)  # [B, 8, H/2, W/2]
        if self.final_up:
            out = F.interpolate(out, scale_factor=2, mode="bilinear", align_corners=False)
        return out

    def forward(self, rgb: torch.Tensor) -> torch.Tensor:
        """rgb float [B, 3, H, W] in [0, 1] -> logits [B, 8, H/s, W/s] (4 classes, then 3 heatmaps)."""
        return self.decode(*self.encode(rgb - self.mean))

    @torch.inference_mode()
    def predict(self, frames_u8) -> tuple[torch.Tensor, torch.Tensor]:
        """uint8 [B, H, W, 3] (numpy or tensor, H = W = image_size) -> (class probs [B, 4, H, W],
        heatmaps [B, 4, H/s, W/s] in [0, 1])."""
        x = torch.as_tensor(frames_u8).permute(0, 3, 1, 2).float().div_(255.0)
        out = self.forward(x)
        probs = out[:, : len(CLASSES)].softmax(1)
        if probs.shape[-1] != x.shape[-1]:
            probs = F.interpolate(probs, size=x.shape[-2:], mode="bilinear", align_corners=False)
        return probs, out[:, len(CLASSES) :].sigmoid()


def focal_heatmap_loss(logits: torch.Tensor, target: torch.Tensor, alpha: float = 2.0, beta: float = 4.0):
    """CenterNet's penalty-reduced focal loss. logits, target [B, K, h, w]; target peaks are 1 at the points."""
    p = logits.sigmoid().clamp(1e-4, 1 - 1e-4)
    pos = target.ge(0.99).float()
    neg = 1.0 - pos
    pos_loss = -(torch.log(p) * (1 - p) ** alpha * pos).sum()
    neg_loss = -(torch.log(1 - p) * p**alpha * (1 - target) ** beta * neg).sum()
    return (pos_loss + neg_loss) / pos.sum().clamp(min=1.0)


__all__ = ["TinyUNet", "focal_heatmap_loss", "CLASSES", "HEATMAPS"]
