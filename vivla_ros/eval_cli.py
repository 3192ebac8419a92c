"""``vivla eval``: the one-shot benchmark in sim, in lockstep (no DDS), as ViVLA section V-B on our task suite.

    vivla eval --json                                   # shipped tiny checkpoint, default tasks, 10 episodes per cell
    vivla eval --tasks touch_red,touch_green_then_red --episodes 10 --demo-embodiment panda,ur5,allegro_hand

Cells: every task (seen and unseen) x condition x demo embodiment, ``--episodes`` closed-loop episodes each
(``vivla_ros.core.rollout.run_episode``: the policy's ``predict_chunk``, the controller's validator + Ruckig
executor at 1 kHz, ``FrankaSim``):

* ``demo``: an expert video of the task by the demo embodiment in ANOTHER layout + the instruction;
* ``no_instruction``: the same video, no instruction;
* ``no_demo``: the instruction only (no video; its ``demo_embodiment`` is ``"none"``).

Episode e of a task uses the agent layout seed ``base + e`` and the demo layout ``base + e + 500`` for every
demo embodiment (paired comparison); these seeds lie far from the training seeds of ``vivla datagen``.
The demo video is rendered by the scripted expert (``make_demo``) with ``--camera-jitter`` /
``--lighting-jitter`` (0..1: how different the demo's camera and light are from the agent's).
Success rates carry a 95% Wilson interval. Prints a table; ``--json`` prints JSON (``cells``: task, split,
condition, demo_embodiment, episodes, successes, success_rate, ci95; ``summary``: the same pooled over the
tasks of a split); ``--plot`` writes a PNG of the table (default ``<out>/eval.png``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

CONDITIONS = ("demo", "no_instruction", "no_demo")
DEFAULT_CHECKPOINT = Path(__file__).resolve().parent.parent / "models" / "checkpoints" / "policy_tiny"
#: default tasks: the touch and push families of both splits (what the tiny model is trained for first)
DEFAULT_FAMILIES = ("touch", "push")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", default=str(DEFAULT_CHECKPOINT), help="policy checkpoint directory")
    p.add_argument("--tasks", default="", help="comma-separated tasks (default: touch + push tasks of both splits)")
    p.add_argument("--episodes", type=int, default=10, help="episodes per cell")
    p.add_argument("--seed", type=int, default=0, help="base seed of the evaluation layouts")
    p.add_argument("--demo-embodiment", default="panda,ur5,allegro_hand", help="comma-separated demo embodiments")
    p.add_argument("--conditions", default=",".join(CONDITIONS), help="comma-separated subset of " + ",".join(CONDITIONS))
    p.add_argument("--camera-jitter", type=float, default=0.0, help="0..1: demo camera pose differs from the agent's")
    p.add_argument("--lighting-jitter", type=float, default=0.0, help="0..1: demo lighting differs from the agent's")
    p.add_argument("--max-steps", type=int, default=None,
                   help="policy action steps (0.1 s) per episode (default: the task's max_duration_s)")
    p.add_argument("--outside-workspace", choices=("reject", "truncate"), default="reject",
                   help="the controller's handling of a chunk waypoint below the table / outside the box "
                        "(the controller node's outside_workspace parameter)")
    p.add_argument("--image-size", type=int, default=64, help="camera image size for the policy")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    p.add_argument("--device", default="cpu")
    p.add_argument("--out", default="runs/eval", help="directory for eval.json and eval.png")
    p.add_argument("--plot", default=None, help="PNG path of the table plot (default <out>/eval.png; 'none' = off)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--merge", nargs="+", default=None, metavar="EVAL_JSON",
                   help="combine eval.json files of shards (e.g. seen / unseen tasks run in parallel) instead of running")
    p.add_argument("--no-progress", action="store_true", help="no tqdm bar")


def default_tasks() -> list[str]:
    from sim_bridge.tasks import _TASKS

    return [t.name for t in _TASKS if t.family in DEFAULT_FAMILIES]


def evaluate(policy, tasks: list[str], episodes: int, seed: int, demo_embodiments: list[str], conditions: list[str],
             camera_jitter: float = 0.0, lighting_jitter: float = 0.0, max_steps: int | None = None,
             image_size: int = 64, progress: bool = True, outside_workspace: str = "reject") -> dict:
    """Run every cell; returns {"cells": [...], "summary": [...], "episodes": [...]}."""
    from sim_bridge.sim import FrankaSim
    from sim_bridge.tasks import get_task
    from vivla_ros.core.rollout import RolloutConfig, make_demo, run_episode, wilson_interval
    from vivla_ros.core.safety import SafetyConfig

    cfg = RolloutConfig(image_size=image_size, max_steps=max_steps,
                        safety=SafetyConfig(outside_workspace=outside_workspace))
    plan = []
    for t in tasks:
        for cond in conditions:
            for emb in (["none"] if cond == "no_demo" else demo_embodiments):
                plan.append((t, cond, emb))
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover
        tqdm = None
    bar = tqdm(total=len(plan) * episodes, desc="eval", unit="ep", disable=not progress or tqdm is None,
               dynamic_ncols=True, file=sys.stderr) if tqdm else None
    base = 900_000 + 1000 * int(seed)
    demos: dict[tuple[str, str, int], object] = {}
    sim = None
    cells, records = [], []
    for t, cond, emb in plan:
        spec = get_task(t)
        if sim is None:
            sim = FrankaSim(spec, base)
        succ = ran = skipped = 0
        for e in range(episodes):
            agent_seed = base + e
            demo = None
            if cond != "no_demo":
                key = (t, emb, e)
                if key not in demos:
                    try:
                        demos[key] = make_demo(spec, agent_seed + 500, emb, image_size, camera_jitter,
                                               lighting_jitter, max_tries=10)[0]
                    except RuntimeError as exc:  # the scripted expert found no demo: the episode is not run
                        demos[key] = None
                        print(f"vivla eval: {exc}; episode skipped", file=sys.stderr)
                demo = demos[key]
                if demo is None:
                    skipped += 1
                    if bar is not None:
                        bar.update(1)
                    continue
            ran += 1
            instruction = None if cond == "no_instruction" else spec.instruction
            res = run_episode(policy, spec, agent_seed, demo, instruction, sim=sim, config=cfg,
                              demo_key=None if demo is None else f"{t}/{emb}/{e}/{camera_jitter}/{lighting_jitter}")
            succ += int(res.success)
            records.append({"task": t, "condition": cond, "demo_embodiment": emb, "seed": agent_seed,
                            "success": res.success, "steps": res.steps, "progress": res.progress,
                            "rejected": res.rejected, "truncated": res.truncated, "sim_error": res.sim_error,
                            "latency_ms_mean": round(res.latency_ms_mean, 2)})
            if bar is not None:
                bar.update(1)
                bar.set_postfix_str(f"{t[:18]} {cond} {emb}: {succ}/{e + 1}")
        lo, hi = wilson_interval(succ, ran)
        cells.append({"task": t, "split": spec.split, "condition": cond, "demo_embodiment": emb, "episodes": ran,
                      "successes": succ, "success_rate": succ / ran if ran else 0.0, "ci95": [round(lo, 4), round(hi, 4)],
                      "skipped_no_demo": skipped})
    if bar is not None:
        bar.close()
    summary = summarize(cells, conditions, demo_embodiments)
    return {"cells": cells, "summary": summary, "targets": check_targets(summary), "episodes": records}


def summarize(cells: list[dict], conditions, demo_embodiments) -> list[dict]:
    """Cells pooled over the tasks of each split (Wilson interval of the pooled episodes)."""
    from vivla_ros.core.rollout import wilson_interval

    summary = []
    for split in ("seen", "unseen"):
        for cond in conditions:
            for emb in (["none"] if cond == "no_demo" else demo_embodiments):
                sel = [c for c in cells if c["split"] == split and c["condition"] == cond and c["demo_embodiment"] == emb]
                if not sel:
                    continue
                n, s = sum(c["episodes"] for c in sel), sum(c["successes"] for c in sel)
                lo, hi = wilson_interval(s, n)
                summary.append({"split": split, "condition": cond, "demo_embodiment": emb, "tasks": len(sel),
                                "episodes": n, "successes": s, "success_rate": s / n if n else 0.0,
                                "ci95": [round(lo, 4), round(hi, 4)]})
    return summary


#: the benchmark's targets (issue 6; ViVLA Table II: 0.65 unseen with demo vs 0.13 for the best non-video baseline)
TARGETS = {"seen_demo_min": 0.7, "unseen_demo_min": 0.4, "unseen_gain_over_no_demo_min": 0.25,
           "cross_embodiment_max_gap": 0.1}


def check_targets(summary: list[dict]) -> dict:
    """The targets measured on the pooled rows: each with its value, threshold and whether it is met (None when the
    cells it needs were not run)."""
    def rate(split, cond, emb):
        row = next((s for s in summary if (s["split"], s["condition"], s["demo_embodiment"]) == (split, cond, emb)), None)
        return None if row is None or not row["episodes"] else row["success_rate"]

    out = {}
    seen, unseen, base = rate("seen", "demo", "panda"), rate("unseen", "demo", "panda"), rate("unseen", "no_demo", "none")
    out["seen_demo"] = {"value": seen, "min": TARGETS["seen_demo_min"],
                        "met": None if seen is None else seen >= TARGETS["seen_demo_min"]}
    out["unseen_demo"] = {"value": unseen, "min": TARGETS["unseen_demo_min"],
                          "met": None if unseen is None else unseen >= TARGETS["unseen_demo_min"]}
    gain = None if unseen is None or base is None else unseen - base
    out["unseen_gain_over_no_demo"] = {"value": gain, "min": TARGETS["unseen_gain_over_no_demo_min"],
                                       "met": None if gain is None else gain >= TARGETS["unseen_gain_over_no_demo_min"]}
    for emb in ("ur5", "allegro_hand"):
        pairs = [(rate(sp, "demo", emb), rate(sp, "demo", "panda")) for sp in ("seen", "unseen")]
        pairs = [(a, b) for a, b in pairs if a is not None and b is not None]
        g = max(abs(a - b) for a, b in pairs) if pairs else None
        row = {"value": g, "max": TARGETS["cross_embodiment_max_gap"],
               "met": None if g is None else g <= TARGETS["cross_embodiment_max_gap"]}
        if pairs and all(a == 0 and b == 0 for a, b in pairs):  # 0 vs 0 says nothing about transfer
            row.update(met=None, note="vacuous: no success with either demo")
        out[f"cross_embodiment_{emb}"] = row
    return out


def merge(paths: list[str]) -> dict:
    parts = [json.loads(Path(p).read_text()) for p in paths]
    cells = [c for r in parts for c in r["cells"]]
    conds = list(dict.fromkeys(c["condition"] for c in cells))
    embs = list(dict.fromkeys(c["demo_embodiment"] for c in cells if c["demo_embodiment"] != "none"))
    summary = summarize(cells, conds, embs)
    return {"cells": cells, "summary": summary, "targets": check_targets(summary),
            "episodes": [e for r in parts for e in r.get("episodes", [])],
            "config": {"merged": list(paths), "shards": [r.get("config") for r in parts]}}


def format_table(result: dict) -> str:
    rows = [("task", "split", "condition", "demo", "succ", "rate", "95% CI")]
    for c in result["cells"] + [dict(s, task=f"ALL ({s['tasks']} tasks)") for s in result["summary"]]:
        rows.append((c["task"], c["split"], c["condition"], c["demo_embodiment"], f"{c['successes']}/{c['episodes']}",
                     f"{c['success_rate']:.2f}", f"[{c['ci95'][0]:.2f}, {c['ci95'][1]:.2f}]"))
    w = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(v.ljust(w[i]) for i, v in enumerate(r)) for r in rows]
    lines.insert(1, "  ".join("-" * x for x in w))
    for name, t in (result.get("targets") or {}).items():
        bound = f">= {t['min']}" if "min" in t else f"<= {t['max']}"
        val = "n/a" if t["value"] is None else f"{t['value']:.2f}"
        verdict = t.get("note") or ("-" if t["met"] is None else "MET" if t["met"] else "not met")
        lines.append(f"target {name}: {val} (want {bound}) {verdict}")
    return "\n".join(lines)


def plot(result: dict, path: Path, title: str = "") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    groups = [(s["split"], s["condition"], s["demo_embodiment"]) for s in result["summary"]]
    tasks = list(dict.fromkeys(c["task"] for c in result["cells"]))
    keys = list(dict.fromkeys((c["condition"], c["demo_embodiment"]) for c in result["cells"]))
    fig, axes = plt.subplots(1, 2, figsize=(max(8, 1.3 * len(tasks) + 4), 4.2), gridspec_kw={"width_ratios": [3, 1.3]})
    ax = axes[0]
    width = 0.8 / max(1, len(keys))
    cmap = plt.get_cmap("tab10")
    for j, key in enumerate(keys):
        xs, ys, err = [], [], [[], []]
        for i, t in enumerate(tasks):
            c = next((c for c in result["cells"] if c["task"] == t and (c["condition"], c["demo_embodiment"]) == key), None)
            if c is None:
                continue
            xs.append(i + (j - (len(keys) - 1) / 2) * width)
            ys.append(c["success_rate"])
            err[0].append(c["success_rate"] - c["ci95"][0])
            err[1].append(c["ci95"][1] - c["success_rate"])
        ax.bar(xs, ys, width, yerr=err, capsize=2, color=cmap(j % 10), label=f"{key[0]} / {key[1]}")
    split_of = {c["task"]: c["split"] for c in result["cells"]}
    ax.set_xticks(range(len(tasks)))
    ax.set_xticklabels([f"{t}\n({split_of[t]})" for t in tasks], rotation=30, ha="right", fontsize=7)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success rate (95% Wilson CI)")
    ax.legend(fontsize=7, ncol=2)
    ax.set_title(title or "vivla eval: per task")
    ax = axes[1]
    for i, s in enumerate(result["summary"]):
        ax.barh(i, s["success_rate"], xerr=[[s["success_rate"] - s["ci95"][0]], [s["ci95"][1] - s["success_rate"]]],
                color=cmap(keys.index((s["condition"], s["demo_embodiment"])) % 10) if (s["condition"], s["demo_embodiment"]) in keys else "grey",
                capsize=2)
    ax.set_yticks(range(len(groups)))
    ax.set_yticklabels([f"{g[0]} {g[1]} {g[2]}" for g in groups], fontsize=7)
    ax.set_xlim(0, 1.05)
    ax.invert_yaxis()
    ax.set_title("pooled by split")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    _ = np


def main(args) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    from sim_bridge.tasks import get_task

    if args.merge:
        try:
            res = merge(args.merge)
        except (OSError, ValueError, KeyError) as exc:
            print(f"vivla eval --merge: {exc}", file=sys.stderr)
            return 2
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "eval.json").write_text(json.dumps(res, indent=1))
        if (args.plot or "").lower() != "none":
            plot(res, Path(args.plot) if args.plot else out / "eval.png", title="vivla eval (merged shards)")
        print(json.dumps({k: res[k] for k in ("cells", "summary", "targets", "config")}, indent=1) if args.json
              else format_table(res))
        return 0

    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()] or default_tasks()
    embs = [e.strip() for e in args.demo_embodiment.split(",") if e.strip()]
    conds = [c.strip() for c in args.conditions.split(",") if c.strip()]
    try:
        for t in tasks:
            get_task(t)
        bad = [e for e in embs if e not in ("panda", "ur5", "allegro_hand")]
        if bad:
            raise ValueError(f"unknown demo embodiment(s) {bad}; use panda, ur5, allegro_hand")
        badc = [c for c in conds if c not in CONDITIONS]
        if badc:
            raise ValueError(f"unknown condition(s) {badc}; use {', '.join(CONDITIONS)}")
        if args.episodes < 1:
            raise ValueError(f"--episodes must be >= 1, got {args.episodes}")
        for name in ("camera_jitter", "lighting_jitter"):
            if not 0.0 <= getattr(args, name) <= 1.0:
                raise ValueError(f"--{name.replace('_', '-')} must lie in [0, 1], got {getattr(args, name)}")
        if not (Path(args.checkpoint) / "config.json").is_file():
            raise ValueError(f"no policy checkpoint at {args.checkpoint} (config.json missing)")
    except ValueError as exc:
        print(f"vivla eval: {exc}", file=sys.stderr)
        return 2
    import torch

    from models.policy.inference import ViVLAPolicy

    torch.set_num_threads(max(1, args.threads))
    policy = ViVLAPolicy.from_checkpoint(args.checkpoint, device=args.device)
    t0 = time.time()
    res = evaluate(policy, tasks, args.episodes, args.seed, embs, conds, args.camera_jitter, args.lighting_jitter,
                   args.max_steps, args.image_size, progress=not args.no_progress,
                   outside_workspace=args.outside_workspace)
    res["config"] = {"checkpoint": str(args.checkpoint), "tasks": tasks, "episodes": args.episodes, "seed": args.seed,
                     "demo_embodiments": embs, "conditions": conds, "camera_jitter": args.camera_jitter,
                     "lighting_jitter": args.lighting_jitter, "max_steps": args.max_steps,
                     "outside_workspace": args.outside_workspace,
                     "command": "vivla " + " ".join(sys.argv[1:]), "wall_s": round(time.time() - t0, 1),
                     "checkpoint_meta": {k: policy.meta.get(k) for k in ("step", "git_revision", "command", "data")}}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "eval.json").write_text(json.dumps(res, indent=1))
    if (args.plot or "").lower() != "none":
        plot(res, Path(args.plot) if args.plot else out / "eval.png",
             title=f"vivla eval ({args.episodes} ep/cell, cam {args.camera_jitter}, light {args.lighting_jitter})")
    if args.json:
        print(json.dumps({k: res[k] for k in ("cells", "summary", "targets", "config")}, indent=1))
    else:
        print(format_table(res))
    return 0
