"""``vivla train shipped``: from nothing to the shipped checkpoints, one command (segmenter, then policy v2).

    vivla train shipped --out runs/shipped            # the shipped recipe (budget: 60 min on 2 cores)
    vivla train shipped --smoke --out /tmp/shipped    # a few minutes (tests: -m slow)
    vivla train shipped --no-latent --out runs/r5     # round 5's recipe: no latent actions (no LAT)

1. ``<out>/segmenter``: ``vivla train segmenter`` (posed stills + expert episodes of three embodiments, the U-Net);
2. ``<out>/token_policy``: ``vivla train token-policy`` with that segmenter: demo flows and expert episodes in sim
   (``<out>/data``, resumable shards), the flow LAT on them, then the fixed-step training.

Every stage is seeded (``--seed``), and every checkpoint records its command, git revision, data and wall time;
``<out>/shipped.json`` sums up the stages. The token stage is ``token_cli``'s ``shipped`` recipe (``smoke`` with
``--smoke``): its shards also record latent-action transitions, a flow LAT (``<out>/data/tokens/flow_lat``) trains
on them, and the policy decodes its codes beside plan, stage and chunk. ``--no-latent`` runs round 5's recipe
(``round5`` / ``smoke_round5``), without them.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

#: segmenter arguments of each recipe: a step budget (900 steps, the shipped run did 901 in its 345 s budget) so
#: a rerun is deterministic; the smoke one: tiny renders, a few steps
SEGMENTER_ARGS = {
    "shipped": ["--steps", "900", "--time-budget", "3600"],
    "smoke": ["--preset", "smoke", "--images", "24", "--val-images", "6", "--episodes", "1"],
}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="runs/shipped", help="folder of the checkpoints (segmenter/, token_policy/)")
    p.add_argument("--smoke", action="store_true", help="the few-minute recipe")
    p.add_argument("--no-latent", action="store_true", help="round 5's token stage: no latent actions (no flow LAT)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=2, help="rendering / datagen processes")
    p.add_argument("--no-progress", action="store_true")


def main(args) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    from vivla_ros import perception_cli
    from vivla_ros.learning import token_cli

    preset = "smoke" if args.smoke else "shipped"  # the segmenter's recipe
    token_preset = {"shipped": "round5", "smoke": "smoke_round5"}[preset] if args.no_latent else preset
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    sp = argparse.ArgumentParser()
    perception_cli.add_arguments(sp)
    seg_args = sp.parse_args(
        [
            "--out",
            str(out / "segmenter"),
            "--seed",
            str(args.seed),
            "--workers",
            str(args.workers),
            "--cache",
            str(out / "data" / "segmenter_stills.npz"),
        ]
        + SEGMENTER_ARGS[preset]
        + (["--no-progress"] if args.no_progress else [])
    )
    rc = perception_cli.main(seg_args)
    if rc:
        return rc
    t_seg = time.monotonic() - t0
    meta = token_cli.run(
        out / "token_policy",
        token_preset,
        args.seed,
        args.workers,
        out / "data" / "tokens",
        progress=not args.no_progress,
        segmenter=out / "segmenter",
    )
    total = time.monotonic() - t0
    summary = {
        "recipe": token_preset,
        "seed": args.seed,
        "segmenter_wall_s": round(t_seg, 1),
        "token_datagen_wall_s": meta["datagen_wall_s"],
        "token_train_wall_s": meta["wall_s"],
        "total_wall_s": round(total, 1),
        "checkpoints": [str(out / "segmenter")]
        + ([] if args.no_latent else [str(out / "data" / "tokens" / "flow_lat")])
        + [str(out / "token_policy")],
        "token_val": meta["val"],
    }
    (out / "shipped.json").write_text(json.dumps(summary, indent=1))
    print(json.dumps(summary, indent=1))
    return 0
