"""`vivla train mae`: MAE pre-training of the ViSA-Flow vision encoder phi on amplified (flow-highlighted) frames.

Synthetic data: two-embodiment videos, preprocessed by ``ViSAFlowPreprocessor`` with the ground-truth segmentation
mask source (the same Eq. 1-2 pipeline as for demos). Outputs under --out: ``encoder/`` (ViSAFlowEncoder checkpoint:
what the policy loads), ``last/`` (MAE + optimiser state for --resume), ``metrics.jsonl``. DDP via torchrun.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from models.train_args import add_recipe_arguments, config_overrides, take_legacy_preset

TRAINER_KIND = "mae_trainer"
#: ViSAFlowConfig presets (``--preset``): ViSAFlowConfig.tiny() or the default ViSAFlowConfig()
MAE_PRESETS = ("tiny", "default")


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_recipe_arguments(p, MAE_PRESETS, "tiny", "ViSAFlowConfig")
    p.add_argument("--data", default="synthetic", help="'synthetic' or a dataset path")
    p.add_argument("--out", default="runs/mae", help="output directory")
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--batch-size", type=int, default=32, help="batch size per process")
    p.add_argument("--lr", type=float, default=1.5e-4 * 4)
    p.add_argument("--weight-decay", type=float, default=0.05)
    p.add_argument("--mask-ratio", type=float, default=None, help="override ViSAFlowConfig.mask_ratio")
    p.add_argument("--ckpt-every", type=int, default=500)
    p.add_argument("--log-every", type=int, default=10)
    p.add_argument("--resume", action="store_true", help="continue from <out>/last")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="auto")
    p.add_argument("--threads", type=int, default=0)
    p.add_argument("--num-workers", type=int, default=0)
    p.add_argument("--no-progress", action="store_true")


class AmplifiedFrameDataset:
    """Synthetic amplified frames: item = float32 [3, H, W] in [0, 1] (deterministic per index)."""

    def __init__(self, cfg, length: int = 100_000, frames_per_video: int = 8, seed: int = 0):
        self.cfg, self.length, self.fpv, self.seed = cfg, length, frames_per_video, seed

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, i: int):
        import numpy as np

        from models.synthetic import SEG_MANIPULATOR, SEG_OBJECT, make_video
        from models.visaflow import SegmentationMaskSource, ViSAFlowPreprocessor

        rng = np.random.default_rng((self.seed, i))
        size = self.cfg.vit.img_size
        v = make_video(
            self.fpv, size, embodiment=int(rng.integers(0, 2)), speed=size / 48, seed=int(rng.integers(0, 2**31 - 1))
        )
        pp = ViSAFlowPreprocessor.from_config(self.cfg, SegmentationMaskSource([SEG_MANIPULATOR, SEG_OBJECT]))
        amp, _ = pp.process_video(v["frames"], segs=v["seg"])
        return np.ascontiguousarray(amp[int(rng.integers(0, self.fpv))].transpose(2, 0, 1))


def main(args) -> int:
    import torch

    from models.checkpoint import (
        CheckpointError,
        load_checkpoint,
        load_into,
        optimizer_state_from_tensors,
        optimizer_state_to_tensors,
        save_checkpoint,
    )
    from models.train_common import MetricsLog, cleanup_distributed, infinite_batches, progress, setup_distributed
    from models.visaflow import ViSAFlowConfig, ViSAFlowEncoder
    from models.vit import MAE

    if args.threads:
        torch.set_num_threads(args.threads)
    take_legacy_preset(args, MAE_PRESETS, "vivla train mae")
    out = Path(args.out)
    try:
        cfg = ViSAFlowConfig.tiny() if args.preset == "tiny" else ViSAFlowConfig()
        over = config_overrides(args.config)
        if over:
            cfg = ViSAFlowConfig.from_dict({**cfg.to_dict(), **over})
        if args.mask_ratio is not None:
            cfg = ViSAFlowConfig.from_dict({**cfg.to_dict(), "mask_ratio": args.mask_ratio})
        state = None
        if args.resume:
            tensors, cfg_dict, meta = load_checkpoint(out / "last")
            if meta.get("kind") != TRAINER_KIND:
                raise CheckpointError(f"{out / 'last'} is not an MAE training state")
            cfg, state = ViSAFlowConfig.from_dict(cfg_dict), (tensors, meta)
        if args.data != "synthetic":
            raise RuntimeError(f"--data {args.data}: only 'synthetic' is readable until the dataset format lands")
    except (ValueError, RuntimeError, CheckpointError) as exc:
        print(f"vivla train mae: {exc}", file=sys.stderr)
        return 2
    info = setup_distributed(args.device)
    torch.manual_seed(args.seed + info.rank)
    mae = MAE(cfg.vit, decoder_dim=cfg.mae_decoder_dim, decoder_depth=cfg.mae_decoder_depth).to(info.device)
    opt = torch.optim.AdamW(mae.parameters(), lr=args.lr, weight_decay=args.weight_decay, betas=(0.9, 0.95))
    step = 0
    if state is not None:
        tensors, meta = state
        load_into(mae, {k[4:]: v for k, v in tensors.items() if k.startswith("mae.")}, "resume mae")
        optimizer_state_from_tensors(opt, tensors, meta["opt"], prefix="opt.")
        step = int(meta["step"])
    fwd = mae
    if info.ddp:
        from torch.nn.parallel import DistributedDataParallel as DDP

        fwd = DDP(mae, device_ids=[info.device.index] if info.device.type == "cuda" else None)
    log = MetricsLog(out / "metrics.jsonl", enabled=info.is_main)
    log.write({"event": "start", "config": cfg.to_dict(), "world_size": info.world_size, "step": step})
    batches = infinite_batches(
        AmplifiedFrameDataset(cfg, seed=args.seed), args.batch_size, info, args.seed + step, args.num_workers
    )

    def save():
        enc = ViSAFlowEncoder(
            ViSAFlowConfig.from_dict({**cfg.to_dict(), "pretrained_kind": "none", "pretrained_path": None})
        )
        enc.phi.load_state_dict(mae.encoder.state_dict())
        enc.save(out / "encoder", {"step": step, "objective": "mae"})
        t, j = optimizer_state_to_tensors(opt, prefix="opt.")
        t.update({f"mae.{k}": v for k, v in mae.state_dict().items()})
        save_checkpoint(out / "last", t, cfg.to_dict(), {"kind": TRAINER_KIND, "step": step, "opt": j})

    bar = progress(args.steps, step, info.is_main and not args.no_progress, "mae")
    try:
        while step < args.steps:
            imgs = next(batches).to(info.device)
            mae.train()
            loss, _, _ = fwd(imgs, mask_ratio=cfg.mask_ratio)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            step += 1
            bar.update(1)
            bar.set_postfix(loss=f"{float(loss.detach()):.4f}")
            if step % args.log_every == 0 or step == args.steps:
                log.write({"step": step, "mae_loss": float(loss.detach())})
            if info.is_main and (step % args.ckpt_every == 0 or step == args.steps):
                save()
    finally:
        bar.close()
        cleanup_distributed()
    return 0
