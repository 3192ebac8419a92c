"""Copy trained checkpoints into the package (``models/checkpoints/{lat_tiny,policy_tiny}``) with provenance.

    .venv/bin/python scripts/ship_checkpoints.py --lat runs/lat/lat --policy runs/policy/last --data data/sim

Copies ``model.safetensors`` + ``config.json`` (not the optimizer state), adds to the JSON meta what the trainer
could not know (``data_seed`` and the dataset manifest's command / git revision, the LAT that made the policy's
latent targets) and plots the run's ``metrics.jsonl`` as ``curves.png`` beside the weights.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def ship(src: Path, dst: Path, extra: dict, curve_keys: tuple[str, ...], title: str) -> None:
    from models.train_common import plot_curves

    dst.mkdir(parents=True, exist_ok=True)
    if src.resolve() == dst.resolve():  # re-shipping an already shipped checkpoint (e.g. the LAT): meta only
        print(f"{src} is already shipped at {dst}: weights kept, meta updated")
    else:
        shutil.copy2(src / "model.safetensors", dst / "model.safetensors")
    cfg = json.loads((src / "config.json").read_text())
    cfg.setdefault("meta", {}).update(extra)
    (dst / "config.json").write_text(json.dumps(cfg, indent=1))
    metrics = src.parent / "metrics.jsonl"
    if metrics.is_file():
        plot_curves(metrics, dst / "curves.png", curve_keys, title)
    print(f"shipped {src} -> {dst} ({(dst / 'model.safetensors').stat().st_size / 1e6:.2f} MB)")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--lat", default="runs/lat/lat", help="the LAT checkpoint (vivla train lat writes <out>/lat)")
    p.add_argument("--policy", default="runs/policy/last")
    p.add_argument("--data", default="data/sim", help="the datagen dataset (its manifest.json)")
    p.add_argument("--subset", default="", help="what part of --data the runs saw (for the meta)")
    args = p.parse_args()
    from models.train_common import data_provenance, init_provenance

    if not (Path(args.data) / "manifest.json").is_file():
        print(f"ship_checkpoints: {args.data}/manifest.json missing", file=sys.stderr)
        return 2
    data = {k: v for k, v in data_provenance(args.data).items() if k != "data"}
    data["data_subset"] = args.subset or None
    out = ROOT / "models" / "checkpoints"
    ship(
        Path(args.lat),
        out / "lat_tiny",
        data,
        ("loss", "recon", "perplexity", "codes_used", "cycle_acc"),
        "LAT (tiny, CPU) on vivla datagen data",
    )
    lat_meta = json.loads((Path(args.lat) / "config.json").read_text()).get("meta", {})
    extra = dict(data, lat_checkpoint="models/checkpoints/lat_tiny", lat_step=lat_meta.get("step"))
    pol_meta = json.loads((Path(args.policy) / "config.json").read_text()).get("meta", {})
    argv = str(pol_meta.get("command", "")).split()
    if not pol_meta.get("init") and "--init" in argv:  # a run from before the trainer recorded its init:
        start = argv[argv.index("--init") + 1]  # read it now, before shipping may overwrite that checkpoint
        extra["init"] = init_provenance(start if Path(start).is_absolute() else ROOT / start)
        if extra["init"]:
            extra["init"]["path"] = start
    ship(
        Path(args.policy),
        out / "policy_tiny",
        extra,
        ("loss", "loss_action", "loss_latent", "loss_progress", "grad_norm"),
        "ViVLA policy (tiny, CPU) on vivla datagen data",
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
