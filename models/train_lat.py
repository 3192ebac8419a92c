"""`vivla train lat`: train the latent action tokenizer (reconstruction + VQ, A3C, local-global discriminator).

    vivla train lat --data synthetic --steps 2000 --out runs/lat
    vivla train lat --data data/sim --steps 1500 --out runs/lat_sim --max-minutes 20    # a `vivla datagen` dataset

Outputs under --out: ``lat/`` (the tokenizer: model.safetensors + config.json, what the policy loads; its meta
holds the command, seed, git revision, step and the dataset's seed / command), ``last/`` (full training state
for --resume: model, discriminator, optimisers, step), ``metrics.jsonl`` and ``curves.png``.
DDP: ``torchrun --nproc_per_node N -m vivla_ros.cli train lat ...`` (env vars WORLD_SIZE/RANK/LOCAL_RANK).
The A3C buffer is not checkpointed: after --resume it refills within B steps.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

from models.train_args import add_recipe_arguments, config_overrides, known_fields, take_legacy_preset

TRAINER_KIND = "lat_trainer"
#: LATConfig.preset names (``--preset``)
LAT_PRESETS = ("tiny", "paper")
#: metrics plotted into <out>/curves.png
CURVES = ("loss", "recon", "perplexity", "codes_used", "cycle_acc")


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_recipe_arguments(p, LAT_PRESETS, "tiny", "LATConfig")
    p.add_argument(
        "--data",
        default="synthetic",
        help="'synthetic' (generated two-embodiment videos) or a `vivla datagen` dataset directory",
    )
    p.add_argument("--out", default="runs/lat", help="output directory")
    p.add_argument("--steps", type=int, default=2000, help="total optimisation steps")
    p.add_argument("--batch-size", type=int, default=32, help="batch size per process")
    p.add_argument("--ckpt-every", type=int, default=500, help="steps between checkpoints")
    p.add_argument("--log-every", type=int, default=10, help="steps between metrics lines")
    p.add_argument("--eval-every", type=int, default=0, help="steps between motion-consistency evals (synthetic data)")
    p.add_argument("--resume", action="store_true", help="continue from <out>/last")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="auto", help="auto | cpu | cuda")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0 = torch default)")
    p.add_argument("--num-workers", type=int, default=0, help="DataLoader workers")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--max-minutes", type=float, default=0.0, help="stop (and save) after this wall time (0 = off)")
    p.add_argument("--no-cycle", action="store_true", help="ablation: no A3C (Genie-style LAM)")
    p.add_argument("--no-discriminator", action="store_true", help="ablation: no adversarial loss")
    p.add_argument("--discriminator-mode", choices=("local_global", "local"), default=None)
    p.add_argument("--no-buffer", action="store_true", help="ablation: z_s from the current batch, not the buffer")
    p.add_argument("--set", nargs="*", metavar="KEY=VALUE", help="override LATConfig fields, e.g. --set img_size=32")


def build_config(args):
    from models.lat import LATConfig
    from models.train_common import parse_overrides

    over = known_fields(
        {**config_overrides(args.config), **parse_overrides(args.set)},
        (f.name for f in dataclasses.fields(LATConfig)),
        "LATConfig",
    )
    if args.no_cycle:
        over["use_cycle"] = False
    if args.no_discriminator:
        over["use_discriminator"] = False
    if args.no_buffer:
        over["use_buffer"] = False
    if args.discriminator_mode:
        over["discriminator_mode"] = args.discriminator_mode
    return LATConfig.preset(args.preset, **over)


def build_dataset(data: str, cfg, seed: int):
    if data == "synthetic":
        from models.synthetic import SyntheticPairDataset

        return SyntheticPairDataset(length=200_000, size=cfg.img_size, seed=seed)
    path = Path(data)
    if not path.exists():
        raise FileNotFoundError(f"--data {data}: no such file or directory")
    from models.data import open_pair_dataset  # the `vivla datagen` HDF5 dataset (agentview pairs, embodiment ids)

    return open_pair_dataset(path, frame_gap=cfg.frame_gap, img_size=cfg.img_size)


def save_all(trainer, out: Path, meta: dict | None = None) -> None:
    from models.checkpoint import save_checkpoint
    from models.train_common import plot_curves

    trainer.model.save(out / "lat", {**(meta or {}), "step": trainer.step})
    if (out / "metrics.jsonl").is_file():
        plot_curves(out / "metrics.jsonl", out / "curves.png", CURVES, "latent action tokenizer")
    tensors, state_meta = trainer.state_tensors()
    save_checkpoint(out / "last", tensors, trainer.cfg.to_dict(), {"kind": TRAINER_KIND, **state_meta})


def evaluate(model, cfg, n: int = 400) -> dict:
    from models.lat.metrics import encode_pairs, transfer_accuracy
    from models.synthetic import MOTIONS, make_pairs

    ev = make_pairs(n, size=cfg.img_size, seed=987654)
    codes = encode_pairs(model, ev)
    return transfer_accuracy(codes, ev["motion"], ev["embodiment"], cfg.codebook_size, len(MOTIONS))


def main(args) -> int:
    import torch

    from models.checkpoint import CheckpointError, load_checkpoint
    from models.lat import LATConfig, LatentActionTokenizer
    from models.lat.trainer import LATTrainer
    from models.train_common import MetricsLog, cleanup_distributed, infinite_batches, progress, setup_distributed

    if args.threads:
        torch.set_num_threads(args.threads)
    take_legacy_preset(args, LAT_PRESETS, "vivla train lat")
    out = Path(args.out)
    try:
        cfg = build_config(args)
        info = setup_distributed(args.device)
        state = None
        if args.resume:
            tensors, cfg_dict, meta = load_checkpoint(out / "last")
            if meta.get("kind") != TRAINER_KIND:
                raise CheckpointError(f"{out / 'last'} is not a LAT training state")
            cfg = LATConfig.from_dict(cfg_dict)
            state = (tensors, meta)
        torch.manual_seed(args.seed + info.rank)
        dataset = build_dataset(args.data, cfg, args.seed)
    except (ValueError, FileNotFoundError, RuntimeError, CheckpointError) as exc:
        print(f"vivla train lat: {exc}", file=sys.stderr)
        return 2
    trainer = LATTrainer(LatentActionTokenizer(cfg), device=info.device, ddp=info.ddp, seed=args.seed)
    if state is not None:
        trainer.load_state_tensors(*state)
    log = MetricsLog(out / "metrics.jsonl", enabled=info.is_main)
    if info.is_main:
        log.write(
            {
                "event": "start",
                "config": cfg.to_dict(),
                "world_size": info.world_size,
                "step": trainer.step,
                "resumed": bool(args.resume),
                "data": args.data,
            }
        )
    from models.train_common import data_provenance, git_revision, parse_overrides

    meta = {
        "kind": "latent_action_tokenizer",
        "command": "vivla " + " ".join(sys.argv[1:]),
        "seed": args.seed,
        "git_revision": git_revision(),
        "pairs": len(dataset),
        "preset": args.preset,
        "overrides": {**config_overrides(args.config), **parse_overrides(args.set)},
        **(data_provenance(args.data) if args.data != "synthetic" else {"data": "synthetic"}),
    }
    t0 = time.time()
    batches = infinite_batches(dataset, args.batch_size, info, args.seed + trainer.step, args.num_workers)
    bar = progress(args.steps, trainer.step, info.is_main and not args.no_progress, "lat")
    try:
        while trainer.step < args.steps:
            m = trainer.train_step(next(batches))
            bar.update(1)
            bar.set_postfix(recon=f"{m['recon']:.4f}", ppl=f"{m['perplexity']:.1f}", cyc=f"{m.get('cycle_acc', 0):.2f}")
            if trainer.step % args.log_every == 0 or trainer.step == args.steps:
                log.write(m)
            if args.eval_every and args.data == "synthetic" and trainer.step % args.eval_every == 0 and info.is_main:
                log.write({"step": trainer.step, "event": "eval", **evaluate(trainer.model, cfg)})
            over = args.max_minutes > 0 and time.time() - t0 > 60 * args.max_minutes
            if info.is_main and (trainer.step % args.ckpt_every == 0 or trainer.step == args.steps or over):
                save_all(trainer, out, meta)
            if over:
                break
    finally:
        bar.close()
        cleanup_distributed()
    if info.is_main and args.data == "synthetic":
        ev = evaluate(trainer.model, cfg)
        log.write({"step": trainer.step, "event": "final_eval", **ev})
        print({k: round(v, 3) for k, v in ev.items()})
    return 0
