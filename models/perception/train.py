"""Training the segmenter on rendered arrays (``vivla_ros.perception_data.Stills``): augment, targets, loop.

ROS-free and sim-free: the caller hands in arrays. ``train_segmenter`` returns the model and a history; the CLI
(``vivla train segmenter``) renders the data, calls it and writes the checkpoint.
"""

from __future__ import annotations

import math
import time
from typing import Callable

import numpy as np
import torch

from models.perception.config import CLASSES, HEATMAPS, SegmenterConfig, SegmenterTrainConfig
from models.perception.segmenter import TinyUNet


def heatmap_targets(points: np.ndarray, size: int, stride: int, sigma_px: float) -> np.ndarray:
    """points [B, K, P, 2] pixel (u, v) at ``size`` (nan = none) -> Gaussian targets float32 [B, K, h, w] at
    size / stride, peaking at exactly 1 in the cell nearest each point (CenterNet)."""
    B, K, P, _ = points.shape
    h = size // stride
    sig = max(sigma_px / stride, 0.8)
    out = np.zeros((B, K, h, h), np.float32)
    ys, xs = np.mgrid[0:h, 0:h].astype(np.float32)
    pts = (points - (stride - 1) / 2) / stride  # input pixel centre -> output cell coordinates
    for b in range(B):
        for k in range(K):
            for p in pts[b, k]:
                if not np.all(np.isfinite(p)):
                    continue
                cu, cv = np.clip(np.round(p), 0, h - 1)
                g = np.exp(-((xs - p[0]) ** 2 + (ys - p[1]) ** 2) / (2 * sig * sig))
                g[int(cv), int(cu)] = 1.0
                np.maximum(out[b, k], g, out=out[b, k])
    return out


def _hue_rotate(rgb: np.ndarray, shift: float) -> np.ndarray:
    """uint8 [H, W, 3] -> the same image with every hue rotated by ``shift`` (0..1); grey stays grey."""
    import cv2

    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)  # H in 0..179
    hsv[..., 0] = ((hsv[..., 0].astype(np.int32) + int(round(shift * 180))) % 180).astype(np.uint8)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)


def make_batch(
    stills, idx: np.ndarray, cfg: SegmenterConfig, tcfg: SegmenterTrainConfig, rng, augment: bool = True
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """-> rgb float [B, 3, S, S] in [0, 1], labels long [B, S, S], heatmap targets [B, 4, S/s, S/s]."""
    S = cfg.image_size
    rgb = stills.rgb[idx].copy()
    labels = stills.labels[idx].copy()
    pts = stills.points[idx].copy()
    if rgb.shape[1] != S:
        raise ValueError(f"stills are {rgb.shape[1]} px, the segmenter takes {S} px")
    if augment:
        for i in range(len(idx)):
            if rng.uniform() < tcfg.p_hue:
                rgb[i] = _hue_rotate(rgb[i], float(rng.uniform()))
            if rng.uniform() < tcfg.p_flip:
                rgb[i] = rgb[i, :, ::-1]
                labels[i] = labels[i, :, ::-1]
                pts[i, ..., 0] = (S - 1) - pts[i, ..., 0]
    hm = heatmap_targets(pts, S, cfg.output_stride, cfg.heatmap_sigma)
    x = torch.from_numpy(np.ascontiguousarray(rgb)).permute(0, 3, 1, 2).float().div_(255.0)
    return x, torch.from_numpy(np.ascontiguousarray(labels)).long(), torch.from_numpy(hm)


def _lr(step: int, tcfg: SegmenterTrainConfig, total: int) -> float:
    if step < tcfg.warmup_steps:
        return tcfg.lr * (step + 1) / tcfg.warmup_steps
    t = (step - tcfg.warmup_steps) / max(1, total - tcfg.warmup_steps)
    return tcfg.lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(1.0, t))))


def loss_on(model: TinyUNet, x, labels, hm, tcfg: SegmenterTrainConfig) -> tuple[torch.Tensor, dict]:
    """The class loss at full resolution (``predict`` upsamples the class logits) + the heatmap focal loss."""
    import torch.nn.functional as F

    from models.perception.segmenter import focal_heatmap_loss

    n = len(CLASSES)
    out = model(x)  # [B, 8, S/s, S/s]
    cls = out[:, :n]
    if cls.shape[-1] != labels.shape[-1]:
        cls = F.interpolate(cls, size=labels.shape[-2:], mode="bilinear", align_corners=False)  # [B, 4, S, S]
    ce = F.cross_entropy(cls, labels, weight=torch.tensor(tcfg.class_weights, dtype=torch.float32))
    hl = focal_heatmap_loss(out[:, n:], hm)
    return ce + tcfg.heatmap_weight * hl, {"ce": ce.item(), "heatmap": hl.item()}


@torch.no_grad()
def evaluate(model: TinyUNet, stills, cfg: SegmenterConfig, max_images: int = 256) -> dict:
    """Per-class IoU and the loss on (up to max_images of) ``stills``, no augmentation."""
    model.eval()
    n = min(len(stills), max_images)
    inter = np.zeros(len(CLASSES))
    union = np.zeros(len(CLASSES))
    for s in range(0, n, 32):
        idx = np.arange(s, min(n, s + 32))
        probs, _ = model.predict(stills.rgb[idx])
        pred = probs.argmax(1).numpy()
        lab = stills.labels[idx]
        for c in range(len(CLASSES)):
            inter[c] += np.logical_and(pred == c, lab == c).sum()
            union[c] += np.logical_or(pred == c, lab == c).sum()
    model.train()
    iou = {c: float(inter[i] / union[i]) if union[i] else float("nan") for i, c in enumerate(CLASSES)}
    return {"iou": iou, "miou_fg": float(np.nanmean([iou[c] for c in CLASSES[1:]]))}


def train_segmenter(
    train,
    val,
    cfg: SegmenterConfig,
    tcfg: SegmenterTrainConfig,
    on_step: Callable[[int, dict], None] | None = None,
    eval_every: int = 250,
) -> tuple[TinyUNet, dict]:
    """Train from scratch; stops at ``tcfg.steps`` or ``tcfg.time_budget_s``. Returns (model, history)."""
    torch.manual_seed(tcfg.seed)
    torch.set_num_threads(tcfg.threads)
    rng = np.random.default_rng(tcfg.seed)
    model = TinyUNet(cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=tcfg.lr, weight_decay=tcfg.weight_decay)
    hist: dict = {"step": [], "loss": [], "ce": [], "heatmap": [], "eval": []}
    t0 = time.monotonic()
    step = 0
    for step in range(tcfg.steps):
        if time.monotonic() - t0 > tcfg.time_budget_s:
            break
        for g in opt.param_groups:
            g["lr"] = _lr(step, tcfg, tcfg.steps)
        idx = rng.integers(0, len(train), size=tcfg.batch_size)
        x, labels, hm = make_batch(train, idx, cfg, tcfg, rng)
        loss, parts = loss_on(model, x, labels, hm, tcfg)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        hist["step"].append(step)
        hist["loss"].append(loss.item())
        hist["ce"].append(parts["ce"])
        hist["heatmap"].append(parts["heatmap"])
        if val is not None and len(val) and (step + 1) % eval_every == 0:
            hist["eval"].append({"step": step + 1, **evaluate(model, val, cfg)})
        if on_step is not None:
            on_step(step, {"loss": loss.item(), **parts})
    hist["steps_done"] = len(hist["step"])
    hist["wall_s"] = round(time.monotonic() - t0, 1)
    if val is not None and len(val):
        hist["final_eval"] = evaluate(model, val, cfg)
    model.eval()
    return model, hist


__all__ = ["train_segmenter", "heatmap_targets", "make_batch", "evaluate", "HEATMAPS"]
