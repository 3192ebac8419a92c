"""Train the latent action tokenizer on a ``vivla datagen`` dataset (agentview pairs of every embodiment).

    python -m models.train_lat_data --data data/sim --out runs/lat --steps 1500 --batch-size 32

The loop around ``models.lat.trainer.LATTrainer`` for the robomimic-style HDF5 data of ``models.dataset``
(``LATPairDataset``: (I_t, I_{t+H}) with an embodiment id, so A3C's cross-embodiment buffer sampling applies).
Writes ``<out>/last/`` and ``<out>/step_<N>/`` (LAT checkpoints: safetensors + JSON config whose meta holds the
command, data path, data seed, git revision and step), ``<out>/metrics.jsonl`` and ``<out>/curves.png``.
``vivla train lat --data <dir>`` uses :func:`open_lat_dataset` for dataset paths.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from models.train_common import git_revision



def open_lat_dataset(path, gap: int):
    from models.dataset import LATPairDataset

    return LATPairDataset(path, gap=gap)


def data_seed(path) -> int | None:
    p = Path(path) / "manifest.json"
    return json.loads(p.read_text()).get("seed") if p.is_file() else None


def plot_curves(metrics_path: Path, png: Path, keys: tuple[str, ...], title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [json.loads(line) for line in metrics_path.read_text().splitlines() if line.strip()]
    if not rows:
        return
    keys = [k for k in keys if any(k in r for r in rows)]
    fig, axes = plt.subplots(1, len(keys), figsize=(3.2 * len(keys), 2.8), squeeze=False)
    for ax, k in zip(axes[0], keys):
        xs = [r["step"] for r in rows if k in r]
        ys = [r[k] for r in rows if k in r]
        ax.plot(xs, ys, lw=1)
        ax.set_title(k, fontsize=9)
        ax.set_xlabel("step", fontsize=8)
        if k in ("loss", "recon", "action_l1", "latent_ce") and min(ys) > 0:
            ax.set_yscale("log")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(png, dpi=100)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True)
    p.add_argument("--out", default="runs/lat")
    p.add_argument("--steps", type=int, default=1500)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--log-every", type=int, default=10)
    p.add_argument("--ckpt-every", type=int, default=250)
    p.add_argument("--config", default="", help="JSON of LATConfig.tiny overrides, e.g. '{\"img_size\": 32}'")
    p.add_argument("--max-minutes", type=float, default=0.0, help="stop (and save) after this wall time (0 = off)")
    args = p.parse_args(argv)

    import numpy as np
    import torch

    from models.lat.config import LATConfig
    from models.lat.model import LatentActionTokenizer
    from models.lat.trainer import LATTrainer

    torch.set_num_threads(max(1, args.threads))
    torch.manual_seed(args.seed)
    cfg = LATConfig.tiny(**(json.loads(args.config) if args.config else {}))
    ds = open_lat_dataset(args.data, cfg.frame_gap)
    model = LatentActionTokenizer(cfg)
    trainer = LATTrainer(model, seed=args.seed)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    meta = {"command": " ".join([Path(sys.argv[0]).name] + sys.argv[1:]), "data": str(args.data),
            "data_seed": data_seed(args.data), "seed": args.seed, "git_revision": git_revision(),
            "pairs": len(ds), "preset": "tiny", "overrides": json.loads(args.config) if args.config else {}}
    from tqdm import tqdm

    rng = np.random.default_rng(args.seed)
    bar = tqdm(total=args.steps, desc="lat", dynamic_ncols=True)
    t0 = time.time()
    with open(out / "metrics.jsonl", "w") as log:
        for step in range(1, args.steps + 1):
            idx = rng.integers(0, len(ds), size=args.batch_size)
            items = [ds[int(i)] for i in idx]
            batch = {k: torch.from_numpy(np.stack([it[k] for it in items])) for k in items[0]}
            m = trainer.train_step(batch)
            bar.update(1)
            bar.set_postfix(recon=f"{m['recon']:.4f}", ppl=f"{m['perplexity']:.1f}")
            if step % args.log_every == 0:
                m["elapsed_s"] = round(time.time() - t0, 1)
                log.write(json.dumps(m) + "\n")
                log.flush()
            over = args.max_minutes > 0 and time.time() - t0 > 60 * args.max_minutes
            if step % args.ckpt_every == 0 or step == args.steps or over:
                model.save(out / "last", dict(meta, step=step))
                if step % args.ckpt_every == 0:
                    model.save(out / f"step_{step:06d}", dict(meta, step=step))
                plot_curves(out / "metrics.jsonl", out / "curves.png",
                            ("loss", "recon", "perplexity", "cycle_acc", "codes_used"), "LAT (tiny) on sim data")
            if over:
                break
    bar.close()
    print(json.dumps({"step": step, "recon": m["recon"], "out": str(out)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
