"""``vivla train policy``: train the ViVLA policy (pre-training, or post-training with LoRA on the backbone).

    vivla train policy --data synthetic --steps 500 --out runs/policy
    vivla train policy --data synthetic --steps 200 --out runs/policy --resume          # continue from runs/policy/last
    vivla train policy --data synthetic --init runs/policy/last --post-train --out runs/post

Writes ``<out>/last/`` (policy checkpoint + ``optimizer/``), ``<out>/step_<N>/`` every ``--ckpt-every`` steps and
``<out>/metrics.jsonl`` (one JSON object per logged step). Checkpoint meta: command, seed, git revision, step,
data, normalisation statistics. ``--data synthetic`` uses ``models.policy.synthetic``; any other value is a dataset
path opened by ``open_dataset`` (a torch Dataset of dict samples, see ``models.policy.data``).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

from models.train_args import add_recipe_arguments, config_overrides
from models.train_common import git_revision, init_provenance


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", default="synthetic", help="'synthetic' or a dataset path")
    p.add_argument("--out", default="runs/policy", help="output directory (checkpoints, metrics.jsonl)")
    p.add_argument("--steps", type=int, default=500, help="optimisation steps (total, including resumed ones)")
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--lr", type=float, default=3e-4, help="AdamW learning rate (paper: 2e-5 constant, 7B model)")
    p.add_argument("--weight-decay", type=float, default=0.01)
    p.add_argument("--warmup", type=int, default=20, help="linear warm-up steps, then the --lr-schedule")
    p.add_argument(
        "--lr-schedule",
        choices=("constant", "cosine"),
        default="constant",
        help="after warm-up: constant, or cosine decay to --min-lr-ratio x lr at --steps",
    )
    p.add_argument("--min-lr-ratio", type=float, default=0.1, help="cosine schedule: final lr / lr")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cpu", help="cpu | cuda | cuda:N")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    add_recipe_arguments(p, ("tiny", "paper"), "tiny", "ViVLAConfig")
    p.add_argument("--decoding", choices=("parallel", "autoregressive"), default=None)
    p.add_argument("--num-samples", type=int, default=512, help="synthetic dataset size")
    p.add_argument("--log-every", type=int, default=10)
    p.add_argument("--ckpt-every", type=int, default=250)
    p.add_argument("--resume", action="store_true", help="continue from <out>/last")
    p.add_argument(
        "--init",
        default=None,
        help="start from this policy checkpoint (with --config: a new architecture, every tensor whose name "
        "and shape match is copied)",
    )
    p.add_argument(
        "--vision-init",
        default=None,
        help="ViSA-Flow encoder / MAE checkpoint whose ViT (phi) initialises the policy's vision encoder",
    )
    p.add_argument("--post-train", action="store_true", help="LoRA on the backbone + full action decoder only")
    p.add_argument("--lora-rank", type=int, default=8)
    p.add_argument("--no-progress", action="store_true", help="no tqdm bar")
    p.add_argument("--eval-samples", type=int, default=64, help="held-out samples evaluated at the end (0 = none)")
    p.add_argument(
        "--gate-samples",
        type=int,
        default=32,
        help="held-out samples for the demo-use gates logged at every --ckpt-every (0 = only at the end)",
    )
    p.add_argument(
        "--max-minutes",
        type=float,
        default=0.0,
        help="stop after this wall time, checkpoint and evaluate as at the last step (0 = off)",
    )
    p.add_argument(
        "--val-fraction",
        type=float,
        default=0.1,
        help="dataset path: fraction of the Franka agent layouts held out for the final evaluation",
    )
    p.add_argument(
        "--p-drop-instruction",
        type=float,
        default=0.15,
        help="dataset path: probability that a sample's instruction is empty (the demo alone must tell)",
    )
    p.add_argument(
        "--aug-shift",
        type=int,
        default=0,
        help="random-shift augmentation: translate every training image by up to this many pixels (0 = off)",
    )


def open_dataset(
    spec: str,
    cfg,
    num_samples: int,
    seed: int,
    split: str = "all",
    val_fraction: float = 0.0,
    p_drop_instruction: float = 0.15,
    demos=None,
):
    if spec == "synthetic":
        from models.policy.synthetic import SyntheticConfig, SyntheticPairs

        lz = cfg.num_latent_tokens
        return SyntheticPairs(
            SyntheticConfig(
                num_samples=num_samples,
                img_size=cfg.vision.img_size,
                chunk_size=cfg.chunk_size,
                codebook_size=cfg.codebook_size,
                num_latent_tokens=lz,
                demo_frames=min(8, cfg.max_demo_frames),
                seed=seed,
            )
        )
    path = Path(spec)
    if not path.exists():
        raise FileNotFoundError(f"dataset {spec!r} does not exist (use --data synthetic or a dataset path)")
    try:
        from models.policy_dataset import open_policy_dataset  # provided by the data pipeline
    except ImportError as exc:
        raise RuntimeError(f"no dataset reader for {spec!r}: models.policy_dataset is not available ({exc})") from exc
    return open_policy_dataset(
        path, cfg, seed=seed, split=split, val_fraction=val_fraction, p_drop_instruction=p_drop_instruction, demos=demos
    )


# ------------------------------------------------------------------------------------------------ optimizer state
def save_optimizer(opt, directory: Path, step: int) -> None:
    import torch

    from models.checkpoint import save_checkpoint

    sd = opt.state_dict()
    tensors = {}
    for pid, st in sd["state"].items():
        for k, v in st.items():
            tensors[f"state.{pid}.{k}"] = v if isinstance(v, torch.Tensor) else torch.tensor(v)
    save_checkpoint(directory, tensors, {"param_groups": sd["param_groups"]}, {"kind": "optimizer", "step": step})


def load_optimizer(opt, directory: Path) -> None:
    from models.checkpoint import load_checkpoint

    tensors, config, _ = load_checkpoint(directory)
    state: dict = {}
    for name, v in tensors.items():
        _, pid, k = name.split(".", 2)
        state.setdefault(int(pid), {})[k] = v
    opt.load_state_dict({"state": state, "param_groups": config["param_groups"]})


# ------------------------------------------------------------------------------------------------ evaluation
#: below this demo_swap_sensitivity (rad, mean over the chunk's joints) a policy is taken as not reading the video
SWAP_SENSITIVITY_MIN = 1e-3


def evaluate(model, dataset, device, batch_size: int = 16, max_samples: int = 128) -> dict:
    """Held-out metrics with the model's own decoding (START-predicted block lengths).

    Action error (joint units) with the demo and the instruction (``eval_action_mae``), with the demo only
    (``_no_instruction``: the primary one-shot input), the instruction only (``_no_demo``) and neither
    (``_no_demo_no_instruction``); latent-action accuracy; progress error. On a ``PolicyDataset`` also the gates
    that show demo use (``demo_gates``).
    """
    import torch

    from models.policy.data import collate, to_model

    was = model.training
    model.eval()
    n = min(len(dataset), max_samples)
    sums: dict = {}
    sample = getattr(dataset, "sample", None)
    with torch.no_grad():
        for i in range(0, n, batch_size):
            ids = range(i, min(n, i + batch_size))
            batch = [sample(j, instruction=True) if sample else dataset[j] for j in ids]
            inp, tg = to_model(collate(batch), device)
            b = inp.batch
            full = model.decode(inp)
            saved = inp.instruction
            inp.instruction = [None] * b
            no_instr = model.decode(inp)
            inp.demo = inp.demo_time = inp.demo_len = None
            neither = model.decode(inp)
            inp.instruction = saved
            nodemo = model.decode(inp)
            rows = {
                "eval_action_mae": (full.actions - tg.actions).abs().mean().item(),
                "eval_action_mae_no_instruction": (no_instr.actions - tg.actions).abs().mean().item(),
                "eval_action_mae_no_demo": (nodemo.actions - tg.actions).abs().mean().item(),
                "eval_action_mae_no_demo_no_instruction": (neither.actions - tg.actions).abs().mean().item(),
                "eval_progress_mae": (full.progress - tg.progress).abs().mean().item(),
            }
            for name, dec in (("eval_agent_latent_acc", full), ("eval_agent_latent_acc_no_demo", nodemo)):
                if dec.agent_latents.shape[1] == tg.agent_latents.shape[1]:
                    rows[name] = (dec.agent_latents == tg.agent_latents).float().mean().item()
            if full.demo_latents is not None and full.demo_latents.shape[1] == tg.demo_latents[0].numel():
                rows["eval_demo_latent_acc"] = (full.demo_latents == tg.demo_latents.flatten(1)).float().mean().item()
            for k, v in rows.items():
                sums[k] = sums.get(k, 0.0) + v * b
            sums["_n"] = sums.get("_n", 0) + b
    cnt = sums.pop("_n")
    out = {k: v / cnt for k, v in sums.items()}
    if sample is not None and hasattr(dataset, "swap_expert"):
        out.update(demo_gates(model, dataset, device, batch_size, max_samples))
    model.train(was)
    return out


def demo_gates(model, dataset, device, batch_size: int = 16, max_samples: int = 128) -> dict:
    """Offline gates that tell whether the policy reads the demo (held-out layouts, no instruction):

    * ``demo_swap_sensitivity``: mean |change| of the predicted chunk (rad, 7 joints) when the demo is swapped for
      the demo of another task valid in the same agent layout; ``demo_swap_pairs`` samples had such a demo.
      Near zero (< SWAP_SENSITIVITY_MIN) -> ``reads_demo`` False: the policy ignores the video.
    * ``first_chunk_direction_error_deg``: at t = 0 of each held-out episode, the angle between the predicted and
      the expert chunk's joint-space heading (last target - current joints), with the demo and no instruction.
    """
    import numpy as np
    import torch

    from models.policy.data import collate, to_model

    rng = np.random.default_rng(12345)
    pairs = []
    for j in range(min(len(dataset), max_samples)):
        e = dataset.swap_expert(dataset.index[j][0], rng)
        if e is not None:
            pairs.append((j, e))
    out: dict = {"demo_swap_pairs": len(pairs)}
    with torch.no_grad():
        diffs = []
        for i in range(0, len(pairs), batch_size):
            chunk = pairs[i : i + batch_size]
            a, _ = to_model(collate([dataset.sample(j, instruction=False) for j, _ in chunk]), device)
            b, _ = to_model(collate([dataset.sample(j, expert=e, instruction=False) for j, e in chunk]), device)
            diffs.append((model.decode(a).actions - model.decode(b).actions)[..., :7].abs().mean((1, 2)))
        if diffs:
            out["demo_swap_sensitivity"] = float(torch.cat(diffs).mean())
            out["reads_demo"] = bool(out["demo_swap_sensitivity"] >= SWAP_SENSITIVITY_MIN)
        starts = dataset.episode_starts()[:max_samples]
        angles = []
        for i in range(0, len(starts), batch_size):
            inp, tg = to_model(
                collate([dataset.sample(j, instruction=False) for j in starts[i : i + batch_size]]), device
            )
            pred = model.decode(inp).actions
            q0 = inp.proprio[:, :7]
            u, v = pred[:, -1, :7] - q0, tg.actions[:, -1, :7] - q0
            cos = (u * v).sum(-1) / (u.norm(dim=-1) * v.norm(dim=-1)).clamp_min(1e-9)
            angles.append(torch.rad2deg(torch.arccos(cos.clamp(-1, 1))))
        if angles:
            out["first_chunk_direction_error_deg"] = float(torch.cat(angles).mean())
            out["first_chunk_episodes"] = len(starts)
    if out.get("reads_demo") is False:
        print(
            f"vivla train policy: WARNING demo_swap_sensitivity {out['demo_swap_sensitivity']:.2e} rad < "
            f"{SWAP_SENSITIVITY_MIN}: swapping the demo for another task's barely changes the chunk; "
            f"the policy is not reading the video",
            file=sys.stderr,
        )
    return out


#: metrics plotted into <out>/curves.png (training loss and the held-out gates)
CURVES = (
    "loss",
    "loss_action",
    "eval_action_mae",
    "eval_action_mae_no_instruction",
    "eval_action_mae_no_demo_no_instruction",
    "demo_swap_sensitivity",
    "first_chunk_direction_error_deg",
)


# ------------------------------------------------------------------------------------------------ main
def learning_rate(args, step: int) -> float:
    """Linear warm-up over ``--warmup`` steps, then constant or cosine-decayed to ``min_lr_ratio * lr``."""
    warm = min(1.0, (step + 1) / max(1, args.warmup))
    if args.lr_schedule == "constant" or step < args.warmup:
        return args.lr * warm
    frac = min(1.0, (step - args.warmup) / max(1, args.steps - args.warmup))
    return args.lr * (args.min_lr_ratio + (1.0 - args.min_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * frac)))


def build_config(args):
    from models.policy.config import ViVLAConfig

    over = config_overrides(args.config)
    if args.decoding:
        over["decoding"] = args.decoding
    return ViVLAConfig.paper(**over) if args.preset == "paper" else ViVLAConfig.tiny(**over)


def main(args) -> int:
    import torch
    from torch.utils.data import DataLoader

    from models.policy.augment import augment_inputs
    from models.policy.data import collate, dataset_statistics, to_model
    from models.policy.io import load_policy, save_policy
    from models.policy.losses import compute_losses
    from models.policy.model import ViVLA

    torch.set_num_threads(max(1, args.threads))
    torch.manual_seed(args.seed)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    last = out / "last"
    start_step = 0
    meta_before: dict = {}
    if args.resume:
        if not (last / "config.json").is_file():
            print(f"vivla train policy: --resume but {last} has no checkpoint", file=sys.stderr)
            return 2
        model, meta_before = load_policy(last, args.device)
        start_step = int(meta_before.get("step", 0))
    elif args.init and args.config:  # warm start into a new architecture: copy every tensor that fits
        from models.checkpoint import load_checkpoint

        model = ViVLA(build_config(args)).to(args.device)
        state, _, _ = load_checkpoint(args.init)
        own = model.state_dict()
        fit = {k: v for k, v in state.items() if k in own and own[k].shape == v.shape}
        model.load_state_dict(fit, strict=False)
        print(
            f"warm start from {args.init}: {len(fit)} of {len(own)} tensors copied, "
            f"{len(own) - len(fit)} new (e.g. {sorted(set(own) - set(fit))[:3]})"
        )
    elif args.init:
        model, _ = load_policy(args.init, args.device)
    else:
        model = ViVLA(build_config(args)).to(args.device)
    cfg = model.cfg
    if args.vision_init:
        model.load_vision_encoder(args.vision_init)
    if args.decoding and cfg.decoding != args.decoding:
        cfg.decoding = args.decoding
    split = "train" if args.data != "synthetic" and args.val_fraction > 0 else "all"
    dataset = open_dataset(
        args.data, cfg, args.num_samples, args.seed, split, args.val_fraction, args.p_drop_instruction
    )
    if not args.resume and not (args.init and not args.config):  # new model or new architecture: own statistics
        acts, props = dataset_statistics(dataset, delta=cfg.action_mode == "delta")
        model.set_normalization(acts, props)
    if args.post_train:
        trainable = model.post_training_mode(args.lora_rank)
        print(f"post-training: {len(trainable)} trainable tensors (LoRA on the backbone + action decoder)")
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=args.lr, weight_decay=args.weight_decay)
    if args.resume and (last / "optimizer" / "config.json").is_file():
        load_optimizer(opt, last / "optimizer")
    gen = torch.Generator().manual_seed(args.seed * 100003 + start_step)
    loader = DataLoader(
        dataset,
        batch_size=args.batch_size,
        shuffle=True,
        collate_fn=collate,
        drop_last=True,
        generator=torch.Generator().manual_seed(args.seed + start_step),
        num_workers=0,
    )
    meta = {
        "command": " ".join(sys.argv),
        "seed": args.seed,
        "git_revision": git_revision(),
        "data": args.data,
        "post_train": bool(args.post_train),
        "val_fraction": args.val_fraction if split == "train" else 0.0,
        "p_drop_instruction": args.p_drop_instruction,
        "aug_shift": args.aug_shift,
        "init": meta_before.get("init") if args.resume else (init_provenance(args.init) if args.init else None),
    }

    held_out = None
    if args.eval_samples > 0 or args.gate_samples > 0:
        if args.data == "synthetic":
            held_out = open_dataset(args.data, cfg, max(args.eval_samples, args.gate_samples), args.seed + 1)
        elif split == "train":  # the held-out agent layouts (same demos in memory, same latent cache)
            held_out = open_dataset(
                args.data, cfg, args.eval_samples, args.seed, "val", args.val_fraction, 0.0, demos=dataset.demos
            )
        else:
            held_out = dataset

    def checkpoint(step: int) -> None:
        m = dict(meta, step=step)
        for d in (out / f"step_{step:06d}", last) if step % args.ckpt_every == 0 else (last,):
            save_policy(model, d, m)
            save_optimizer(opt, d / "optimizer", step)

    def gates(step: int, log) -> None:
        if held_out is None or args.gate_samples <= 0:
            return
        ev = evaluate(model, held_out, args.device, args.batch_size, args.gate_samples)
        log.write(json.dumps(dict(ev, step=step, kind="gate")) + "\n")
        log.flush()

    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover
        tqdm = None
    bar = (
        tqdm(
            total=args.steps,
            initial=start_step,
            disable=args.no_progress or tqdm is None,
            desc="policy",
            dynamic_ncols=True,
        )
        if tqdm
        else None
    )
    model.train()
    step, t0 = start_step, time.time()
    with open(out / "metrics.jsonl", "a") as log:
        while step < args.steps:
            for batch in loader:
                if step >= args.steps:
                    break
                lr = learning_rate(args, step)
                for g in opt.param_groups:
                    g["lr"] = lr
                inp, tg = to_model(batch, args.device)
                augment_inputs(inp, args.aug_shift, gen)
                loss, m = compute_losses(model, inp, tg, generator=gen)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                gn = torch.nn.utils.clip_grad_norm_(params, 1.0)
                opt.step()
                step += 1
                if step % args.log_every == 0 or step == args.steps:
                    m.update(step=step, lr=lr, grad_norm=float(gn), elapsed_s=round(time.time() - t0, 2))
                    log.write(json.dumps(m) + "\n")
                    log.flush()
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(loss=f"{m['loss']:.3f}")
                if step % args.ckpt_every == 0:
                    checkpoint(step)
                    gates(step, log)
                if args.max_minutes > 0 and time.time() - t0 > 60 * args.max_minutes:
                    print(
                        f"vivla train policy: --max-minutes {args.max_minutes} reached at step {step}", file=sys.stderr
                    )
                    args.steps = step  # ends both loops; the final checkpoint + evaluation follow
                    break
    if bar is not None:
        bar.close()
    summary = {"step": step, "loss": m["loss"] if step > start_step else None, "out": str(out)}
    if args.eval_samples > 0:
        ev = evaluate(model, held_out, args.device, args.batch_size, args.eval_samples)
        summary.update(ev)
        meta["eval"] = ev
        with open(out / "metrics.jsonl", "a") as log:
            log.write(json.dumps(dict(ev, step=step, kind="eval")) + "\n")
    checkpoint(step)
    try:
        from models.train_common import plot_curves

        plot_curves(out / "metrics.jsonl", out / "curves.png", CURVES, "policy: training loss and held-out gates")
    except Exception as exc:  # noqa: BLE001 - a plot never fails a training run
        print(f"vivla train policy: curves.png not written: {exc}", file=sys.stderr)
    print(json.dumps(summary))
    return 0
