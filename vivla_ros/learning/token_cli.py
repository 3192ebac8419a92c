"""``vivla train token-policy``: demo flows + expert episodes in sim (cached shards), then policy v2.

    vivla train token-policy --out models/checkpoints/token_policy          # the shipped recipe
    vivla train token-policy --smoke --out /tmp/tp                          # a couple of minutes

Datagen (``vivla_ros.learning.token_data``) writes resumable shards under ``--data`` (a finished shard is kept, so
an interrupted run picks up where it stopped): expert shards, then a warm-up policy trained on them, then DAgger
shards in which the warm-up policy acts and the expert labels the states it reaches;
training (``vivla_ros.learning.token_train``) runs a fixed step
budget, so a rerun with the same seed gives the same checkpoint. The checkpoint holds the config, the recipe, the
command, the git revision, the data manifest and the offline validation figures (offline only: closed-loop
``vivla eval`` is what counts).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

from models.train_args import add_config_argument, config_overrides, known_fields

#: the shipped recipe's DAgger draw (a template listed twice is drawn twice as often)
SHIPPED_DAGGER_TEMPLATES = ("push", "push", "pick_place", "pick_place", "touch2", "touch3")

#: the data recipes: expert shards x agent seeds per shard (two tasks each), then DAgger shards in which a warm-up
#: policy (TRAIN_PRESETS[warmup]) acts and the expert labels its states, the two tasks of a scene drawn from
#: ``dagger_templates`` (with multiplicities; a rerun of the recipe without them on 21 Dec, its DAgger round touch
#: and push only, placed 9/30 pick-and-place in closed loop against the then shipped checkpoint's 22/30)
DATA_PRESETS = {
    # the shipped recipe (rounds 6 and 7): with ViVLA's latent actions (``latents``): the shards also record
    # latent-action transitions, a flow LAT (``token_lat``, ``lat_steps``) trains on the expert shards, and the
    # policies decode its codes (the demo's sequence + the agent's next one) beside plan, stage and chunk
    "shipped": {
        "shards": 32,
        "seeds_per_shard": 10,
        "dagger_shards": 6,
        "warmup": "warmup",
        "dagger_templates": SHIPPED_DAGGER_TEMPLATES,
        "latents": True,
        "lat_steps": 1500,
    },
    # the shipped recipe scaled down: its DAgger draw and its latents too, so that a smoke run goes through every
    # path it goes through
    "smoke": {
        "shards": 2,
        "seeds_per_shard": 1,
        "dagger_shards": 1,
        "warmup": "smoke",
        "dagger_templates": SHIPPED_DAGGER_TEMPLATES,
        "latents": True,
        "lat_steps": 40,
    },
}
#: round 5's recipe (shipped until 22 Dec): the same without latent actions (no LAT, no latent heads). On the same
#: 300 + 220 closed-loop episodes it placed 399 against round 6's 400 (docs/policy_v2.md, "Round 6"); "latent" is
#: session 19's name of the shipped recipe
DATA_PRESETS["round5"] = {k: v for k, v in DATA_PRESETS["shipped"].items() if k not in ("latents", "lat_steps")}
DATA_PRESETS["smoke_round5"] = {k: v for k, v in DATA_PRESETS["smoke"].items() if k not in ("latents", "lat_steps")}
DATA_PRESETS["latent"], DATA_PRESETS["smoke_latent"] = DATA_PRESETS["shipped"], DATA_PRESETS["smoke"]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="models/checkpoints/token_policy", help="checkpoint directory")
    p.add_argument("--data", default=None, help="shard directory (default data/tokens_<preset>_s<seed>)")
    p.add_argument("--preset", default="shipped", choices=sorted(DATA_PRESETS), help="data + training recipe")
    p.add_argument("--smoke", action="store_true", help="the smoke recipe (same as --preset smoke)")
    p.add_argument("--steps", type=int, default=None, help="override the preset's training steps")
    p.add_argument("--workers", type=int, default=2, help="datagen processes")
    p.add_argument("--seed", type=int, default=0, help="seed of the scenes, the demos and training")
    p.add_argument(
        "--init",
        default=None,
        help="token-policy checkpoint to start training from (a fine-tuning "
        "round, e.g. after a DAgger round); with it the training preset defaults to 'finetune'",
    )
    p.add_argument(
        "--train-preset",
        default=None,
        help="training preset (models.tokenpolicy.config.TRAIN_PRESETS; default: --preset, or 'finetune' with --init)",
    )
    add_config_argument(p, "TokenTrainConfig")
    p.add_argument(
        "--no-datagen",
        action="store_true",
        help="train on the shards already under --data (no datagen, no DAgger round)",
    )
    p.add_argument("--no-progress", action="store_true")


def run(
    out: Path,
    preset: str,
    seed: int = 0,
    workers: int = 2,
    data: Path | None = None,
    steps: int | None = None,
    progress: bool = True,
    segmenter: Path | None = None,
    init: Path | None = None,
    train_preset: str | None = None,
    datagen: bool = True,
    overrides: dict | None = None,
) -> dict:
    from models.provenance import git_revision
    from models.tokenpolicy.config import TRAIN_PRESETS
    from vivla_ros.learning.token_data import generate
    from vivla_ros.learning.token_train import train_token_policy

    dp = DATA_PRESETS[preset]
    latents = bool(dp.get("latents", False))
    data = Path(data or f"data/tokens_{preset}_s{seed}")
    t0 = time.time()
    seg = str(segmenter) if segmenter else None
    if datagen:
        generate(
            data,
            dp["shards"],
            dp["seeds_per_shard"],
            seed=seed,
            workers=workers,
            progress=progress,
            segmenter=seg,
            latents=latents,
        )
    lat = model_cfg = None
    if latents:
        from models.tokenpolicy.config import TokenPolicyConfig

        lat, model_cfg = Path(data) / "flow_lat", (None if init else TokenPolicyConfig(latent_actions=True))
        if not (lat / "config.json").is_file():  # the LAT on the expert shards (resumable like the shards)
            train_lat_stage(data, lat, seed, dp["lat_steps"])
    warm = None
    if datagen and dp["dagger_shards"] and not list(Path(data).glob("shard_1*.npz")):
        warm = Path(data) / "warmup_policy"
        wcfg = replace(TRAIN_PRESETS[dp["warmup"]], seed=seed)
        train_token_policy(
            data,
            warm,
            wcfg,
            model_cfg,
            progress=progress,
            provenance={"git_revision": git_revision(), "role": "DAgger warm-up", "seed": seed},
            lat=lat,
        )
    if datagen and dp["dagger_shards"]:
        generate(
            data,
            dp["dagger_shards"],
            dp["seeds_per_shard"],
            seed=seed,
            workers=workers,
            progress=progress,
            segmenter=seg,
            policy=str(warm) if warm else str(Path(data) / "warmup_policy"),
            first_shard=100,
            templates=dp["dagger_templates"],
            latents=latents,
        )
    t_data = time.time() - t0
    tp = train_preset or ("finetune" if init else preset)
    cfg = replace(TRAIN_PRESETS[tp], **{**(overrides or {}), "seed": seed, **({"steps": steps} if steps else {})})
    manifest = json.loads((data / "manifest.json").read_text())
    meta = train_token_policy(
        data,
        out,
        cfg,
        model_cfg,
        progress=progress,
        init=init,
        lat=lat,
        provenance={
            "command": "vivla " + " ".join(sys.argv[1:]),
            "git_revision": git_revision(),
            "preset": preset,
            "train_preset": tp,
            **({"config_overrides": overrides} if overrides else {}),
            "seed": seed,
            "data_manifest": manifest,
            "datagen_wall_s": round(t_data, 1),
            **({"segmenter": os.path.relpath(Path(segmenter).resolve(), Path(out).resolve())} if segmenter else {}),
        },
    )
    return meta


def train_lat_stage(data: Path, out: Path, seed: int, steps: int) -> dict:
    """The flow LAT (``FlowLATConfig()``: A3C, seeded; ``steps``) on the expert shards' latent-action transitions
    -> ``out``."""
    from models.lat.flow_lat import FlowLATConfig
    from models.provenance import git_revision
    from vivla_ros.learning.token_data import load_dataset
    from vivla_ros.learning.token_lat import train_lat

    d = load_dataset(Path(data), pattern="shard_0*.npz")
    return train_lat(
        d,
        out,
        replace(FlowLATConfig(), seed=seed, steps=steps),
        provenance={"git_revision": git_revision(), "role": "latent actions", "seed": seed, "data": str(data)},
    )


def main(args) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    preset = "smoke" if args.smoke else args.preset
    if args.steps is not None and args.steps < 1:
        print(f"vivla train token-policy: --steps must be >= 1, got {args.steps}", file=sys.stderr)
        return 2
    from models.tokenpolicy.config import TRAIN_PRESETS, TokenTrainConfig
    from models.tokenpolicy.io import KIND, checkpoint_kind

    if args.train_preset is not None and args.train_preset not in TRAIN_PRESETS:
        print(
            f"vivla train token-policy: unknown --train-preset {args.train_preset!r}; have {sorted(TRAIN_PRESETS)}",
            file=sys.stderr,
        )
        return 2
    if args.init is not None and checkpoint_kind(args.init) != KIND:
        print(f"vivla train token-policy: --init {args.init!r} is not a token-policy checkpoint", file=sys.stderr)
        return 2
    try:
        overrides = known_fields(
            config_overrides(args.config), (f.name for f in dataclasses.fields(TokenTrainConfig)), "TokenTrainConfig"
        )
        replace(TRAIN_PRESETS[args.train_preset or ("finetune" if args.init else preset)], **overrides)
    except (TypeError, ValueError) as exc:
        print(f"vivla train token-policy: {exc}", file=sys.stderr)
        return 2
    data = Path(args.data) if args.data else None
    if args.no_datagen and not ((data or Path(f"data/tokens_{preset}_s{args.seed}")) / "manifest.json").is_file():
        print("vivla train token-policy: --no-datagen needs --data with shards (a manifest.json)", file=sys.stderr)
        return 2
    meta = run(
        Path(args.out),
        preset,
        args.seed,
        args.workers,
        data,
        args.steps,
        not args.no_progress,
        init=Path(args.init) if args.init else None,
        train_preset=args.train_preset,
        datagen=not args.no_datagen,
        overrides=overrides,
    )
    print(
        json.dumps({k: meta[k] for k in ("episodes", "samples", "pairs", "wall_s", "datagen_wall_s", "val")}, indent=1)
    )
    return 0
