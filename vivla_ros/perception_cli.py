"""`vivla train segmenter`: render labelled stills of all three embodiments in sim, train the tiny U-Net segmenter.

Rendering runs in ``--workers`` processes (one embodiment share each) and is cached as a pickle-free ``.npz``
(``--cache``), so a rerun with the same arguments trains at once. The checkpoint directory holds
``model.safetensors`` + ``config.json`` (segmenter config, training recipe, command, seed, git revision, data
provenance, wall time, validation IoU) and ``curves.png``.

Typical: ``vivla train segmenter --out models/checkpoints/segmenter`` (the shipped recipe, about 9 min on 2 cores).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

from models.train_args import add_recipe_arguments, config_overrides, known_fields

#: bump when what the renders hold changes (a cache of another version is rendered again)
DATA_VERSION = 2
#: scene seeds of the segmenter's training / validation renders (the train range, far from datagen's scenes)
TRAIN_SEED_BASE = 2_000_000
VAL_SEED_BASE = 3_000_000


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="models/checkpoints/segmenter", help="checkpoint directory")
    add_recipe_arguments(
        p,
        None,
        "shipped",
        "SegmenterTrainConfig",
        "training preset (models.perception.config.TRAIN_PRESETS; default shipped)",
    )
    p.add_argument("--images", type=int, default=2400, help="posed training renders, split over the embodiments")
    p.add_argument("--val-images", type=int, default=120, help="validation renders (other scene seeds)")
    p.add_argument("--per-scene", type=int, default=8, help="renders per sampled scene")
    p.add_argument(
        "--episodes", type=int, default=30, help="expert episodes per embodiment (frames with real contacts)"
    )
    p.add_argument(
        "--cache",
        default=None,
        help="npz cache of the renders (default: <out>/../segmenter_stills_<n>.npz under data/perception)",
    )
    p.add_argument("--workers", type=int, default=2, help="rendering processes")
    p.add_argument("--steps", type=int, default=None, help="override the preset's steps")
    p.add_argument("--time-budget", type=float, default=None, help="override the preset's training wall budget, s")
    p.add_argument("--seed", type=int, default=0, help="seed of the renders' scenes and of training")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def _render_job(job: tuple) -> "object":
    os.environ.setdefault("MUJOCO_GL", "egl")
    from vivla_ros.perception_data import render_episodes, render_stills

    kind, emb, seeds, per_scene, size = job
    if kind == "episodes":
        return render_episodes(emb, seeds, size=size)
    return render_stills(emb, seeds, per_scene=per_scene, size=size)


def render_dataset(
    n_images: int, seed_base: int, per_scene: int, size: int, workers: int, progress: bool = True, episodes: int = 0
):
    """``n_images`` posed stills + ``episodes`` expert episodes per embodiment, in ``workers`` processes."""
    import multiprocessing as mp

    from tqdm import tqdm

    from vivla_ros.perception_data import EMBODIMENTS, Stills

    per_emb = -(-n_images // len(EMBODIMENTS))
    n_scenes = -(-per_emb // per_scene)
    jobs = []
    for e, emb in enumerate(EMBODIMENTS):
        seeds = [seed_base + 10_000 * e + k for k in range(n_scenes)]
        step = -(-len(seeds) // max(1, workers))
        jobs += [("stills", emb, seeds[i : i + step], per_scene, size) for i in range(0, len(seeds), step)]
        ep_seeds = [seed_base + 10_000 * e + 5_000 + k for k in range(episodes)]
        step = max(1, -(-len(ep_seeds) // max(1, workers)))
        jobs += [("episodes", emb, ep_seeds[i : i + step], per_scene, size) for i in range(0, len(ep_seeds), step)]
    jobs.sort(key=lambda j: j[0] != "episodes")  # the slow ones first
    parts = []
    bar = tqdm(total=len(jobs), desc=f"rendering {n_images} stills", disable=not progress, dynamic_ncols=True)
    if workers <= 1:
        for j in jobs:
            parts.append(_render_job(j))
            bar.update(1)
    else:
        with mp.get_context("spawn").Pool(workers) as pool:
            for part in pool.imap(_render_job, jobs):
                parts.append(part)
                bar.update(1)
    bar.close()
    return Stills.concat([p for p in parts if len(p)])


def load_or_render(
    path: Path | None,
    n: int,
    seed_base: int,
    per_scene: int,
    size: int,
    workers: int,
    progress: bool,
    episodes: int = 0,
):
    from vivla_ros.perception_data import Stills

    if path is not None and path.is_file():
        st = Stills.load(path)
        if st.rgb.shape[1] == size and st.meta.get("request") == [n, episodes, per_scene, seed_base, DATA_VERSION]:
            return st, True
    st = render_dataset(n, seed_base, per_scene, size, workers, progress, episodes)
    st.meta["request"] = [n, episodes, per_scene, seed_base, DATA_VERSION]
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        st.save(path)
    return st, False


def main(args) -> int:
    import numpy as np
    import torch

    from models.checkpoint import save_checkpoint
    from models.perception.config import TRAIN_PRESETS, SegmenterConfig, SegmenterTrainConfig
    from models.perception.train import train_segmenter
    from models.provenance import git_revision
    from models.train_common import plot_curves

    if args.preset not in TRAIN_PRESETS:
        print(f"vivla train segmenter: unknown preset {args.preset!r}; have {sorted(TRAIN_PRESETS)}", file=sys.stderr)
        return 2
    if args.images < 3 or args.val_images < 0 or args.per_scene < 1 or args.workers < 1:
        print(
            "vivla train segmenter: need --images >= 3, --val-images >= 0, --per-scene >= 1, --workers >= 1",
            file=sys.stderr,
        )
        return 2
    over = dict(TRAIN_PRESETS[args.preset])
    if args.steps is not None:
        over["steps"] = args.steps
    if args.time_budget is not None:
        over["time_budget_s"] = args.time_budget
    over["seed"] = args.seed
    try:
        fields = (f.name for f in dataclasses.fields(SegmenterTrainConfig))
        over.update(known_fields(config_overrides(args.config), fields, "SegmenterTrainConfig"))
        cfg = SegmenterConfig()
        tcfg = SegmenterTrainConfig(**over)
    except (TypeError, ValueError) as exc:
        print(f"vivla train segmenter: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    progress = not args.no_progress
    base = TRAIN_SEED_BASE + 100_000 * args.seed
    cache = (
        Path(args.cache)
        if args.cache
        else Path("data/perception") / f"stills_{args.images}_e{args.episodes}_s{args.seed}.npz"
    )
    train, cached = load_or_render(
        cache, args.images, base, args.per_scene, cfg.image_size, args.workers, progress, args.episodes
    )
    val = None
    if args.val_images:
        vcache = cache.with_name(cache.stem + f"_val{args.val_images}.npz")
        val, _ = load_or_render(
            vcache,
            args.val_images,
            VAL_SEED_BASE + 100_000 * args.seed,
            args.per_scene,
            cfg.image_size,
            args.workers,
            progress,
        )
    render_s = time.monotonic() - t0
    print(
        f"stills: {len(train)} train ({'cache' if cached else 'rendered'}), {len(val) if val else 0} val, "
        f"{render_s:.0f} s",
        flush=True,
    )

    from tqdm import tqdm

    bar = tqdm(total=tcfg.steps, desc="segmenter", disable=not progress, dynamic_ncols=True)
    metrics = (out / "metrics.jsonl").open("w")

    def on_step(step: int, parts: dict) -> None:
        bar.update(1)
        if step % 10 == 0:
            bar.set_postfix(loss=f"{parts['loss']:.3f}")
            metrics.write(json.dumps({"step": step, **parts}) + "\n")
            metrics.flush()

    torch.manual_seed(args.seed)
    np.random.seed(args.seed)
    model, hist = train_segmenter(train, val, cfg, tcfg, on_step=on_step)
    bar.close()
    metrics.close()
    plot_curves(out / "metrics.jsonl", out / "curves.png", ("loss", "ce", "heatmap"), "segmenter")
    meta = {
        "kind": "segmenter",
        "command": "vivla " + " ".join(sys.argv[1:]) if sys.argv[1:] else "vivla train segmenter",
        "seed": args.seed,
        "git_revision": git_revision(),
        "preset": args.preset,
        "train": tcfg.__dict__,
        "data": {
            "images": len(train),
            "val_images": len(val) if val else 0,
            "per_scene": args.per_scene,
            "posed_images": args.images,
            "episodes_per_embodiment": args.episodes,
            "train_seed_base": base,
            "embodiments": ["panda", "ur5", "allegro_hand"],
            **train.meta,
        },
        "steps_done": hist["steps_done"],
        "train_wall_s": hist["wall_s"],
        "render_wall_s": round(render_s, 1),
        "total_wall_s": round(time.monotonic() - t0, 1),
        "final_eval": hist.get("final_eval"),
        "eval": hist.get("eval"),
    }
    meta["train"]["class_weights"] = list(tcfg.class_weights)
    save_checkpoint(out, model.state_dict(), cfg.to_dict(), meta)
    print(
        json.dumps(
            {
                "out": str(out),
                "steps": hist["steps_done"],
                "total_wall_s": meta["total_wall_s"],
                "val": hist.get("final_eval"),
            }
        ),
        flush=True,
    )
    return 0
