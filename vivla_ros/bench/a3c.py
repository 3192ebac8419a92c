"""``vivla bench a3c``: does A3C make the latent actions of the same task step agree across embodiments?

    vivla bench a3c --json                      # 60 layouts x 3 embodiments, 3 training seeds per arm

ViVLA's claim for action-centric cycle consistency, measured on our sim data with the flow LAT
(``models.lat.flow_lat``): the expert of every embodiment does the same task in the same layout
(``vivla_ros.learning.flow_lat_data``); each task step is one transition of the perceived flow. Two arms train on the
same transitions with the same seeds and steps: ``no_a3c`` (reconstruction + VQ only) and ``a3c`` (+ the cycle term
over the latent action buffer and the discriminator). On held-out layouts (the last ``--test-fraction``) the bench
reports how often the same step by two embodiments gets the same code, the chance level from the code frequencies,
Cohen's kappa (agreement above chance), codes in use and the reconstruction loss, per arm: mean and per seed.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--layouts", type=int, default=60, help="(task, layout) pairs; each shown by every embodiment")
    p.add_argument("--seeds", type=int, default=3, help="training seeds per arm")
    p.add_argument("--steps", type=int, default=None, help="training steps (default FlowLATConfig's)")
    p.add_argument("--test-fraction", type=float, default=0.25, help="held-out share of the layouts")
    p.add_argument("--data-seed", type=int, default=0, help="which tasks and layouts")
    p.add_argument("--workers", type=int, default=2, help="datagen processes")
    p.add_argument("--cache", default="data/flow_lat", help="transition cache directory ('none': no cache)")
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads for training")
    p.add_argument("--json", action="store_true", help="print only the JSON object")
    p.add_argument("--no-progress", action="store_true")


def _mean(xs):
    xs = [x for x in xs if x is not None]
    return round(sum(xs) / len(xs), 4) if xs else None


def main(args) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    if args.layouts < 4 or args.seeds < 1 or not 0.0 < args.test_fraction < 1.0:
        print(
            f"vivla bench a3c: need --layouts >= 4 (got {args.layouts}), --seeds >= 1 (got {args.seeds}) and "
            f"0 < --test-fraction < 1 (got {args.test_fraction})",
            file=sys.stderr,
        )
        return 2
    import torch

    from models.lat.flow_lat import FlowLATConfig, code_agreement, motion_loss, train_flow_lat
    from vivla_ros.learning.flow_lat_data import EMBODIMENTS, build_transitions

    torch.set_num_threads(args.threads)
    t0 = time.time()
    base = FlowLATConfig(**({"steps": args.steps} if args.steps else {}))
    d = build_transitions(
        args.layouts,
        args.data_seed,
        base.n_objects,
        args.workers,
        None if args.cache == "none" else Path(args.cache),
        not args.no_progress,
    )
    t_data = time.time() - t0
    n_test = max(1, int(round(args.layouts * args.test_fraction)))
    test = d["layout"] >= args.layouts - n_test
    train = ~test
    arms = {"no_a3c": replace(base, cycle_weight=0.0, adv_weight=0.0), "a3c": base}
    res: dict = {
        "layouts": args.layouts,
        "test_layouts": n_test,
        "transitions": int(len(d["emb"])),
        "train_transitions": int(train.sum()),
        "test_transitions": int(test.sum()),
        "embodiments": list(EMBODIMENTS),
        "config": base.to_dict(),
        "datagen_s": round(t_data, 1),
        "arms": {},
    }
    names = {str(i): n for i, n in enumerate(EMBODIMENTS)}
    for arm, cfg in arms.items():
        runs = []
        for s in range(args.seeds):
            t1 = time.time()
            model, curve = train_flow_lat(d["ctx"][train], d["mot"][train], d["emb"][train], replace(cfg, seed=s))
            with torch.no_grad():
                ctx, mot = torch.as_tensor(d["ctx"][test]), torch.as_tensor(d["mot"][test])
                codes = model.encode(ctx, mot)[:, 0].numpy()
                _, _, _, _, recon = model(ctx, mot)
                rl = float(motion_loss(recon, mot, cfg.n_objects))
                tr_codes = model.encode(torch.as_tensor(d["ctx"][train]), torch.as_tensor(d["mot"][train]))[:, 0]
            ag = code_agreement(codes, list(d["key"][test]), d["emb"][test], cfg.codebook_size)
            ag_tr = code_agreement(tr_codes.numpy(), list(d["key"][train]), d["emb"][train], cfg.codebook_size)
            ag["pairs"] = {"-".join(names[x] for x in k.split("-")): v for k, v in ag["pairs"].items()}
            runs.append(
                {
                    "seed": s,
                    "test": ag,
                    "train_kappa": ag_tr["kappa"],
                    "test_recon": round(rl, 4),
                    "final": curve[-1],
                    "train_s": round(time.time() - t1, 1),
                }
            )
        res["arms"][arm] = {
            "kappa": _mean([r["test"]["kappa"] for r in runs]),
            "agreement": _mean([r["test"]["agreement"] for r in runs]),
            "chance": _mean([r["test"]["chance"] for r in runs]),
            "codes_used": _mean([r["test"]["codes_used"] for r in runs]),
            "test_recon": _mean([r["test_recon"] for r in runs]),
            "kappa_per_seed": [r["test"]["kappa"] for r in runs],
            "runs": runs,
        }
    a, b = res["arms"]["a3c"]["kappa"], res["arms"]["no_a3c"]["kappa"]
    res["a3c_kappa_gain"] = round(a - b, 4) if a is not None and b is not None else None
    res["wall_s"] = round(time.time() - t0, 1)
    print(json.dumps(res) if args.json else json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":  # pragma: no cover
    p = argparse.ArgumentParser()
    add_arguments(p)
    sys.exit(main(p.parse_args()))
