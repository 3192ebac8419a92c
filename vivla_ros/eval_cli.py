"""``vivla eval``: the one-shot benchmark in sim, in lockstep (no DDS), as ViVLA section V-B on our task suite.

    vivla eval --json                                   # shipped checkpoint, default tasks, 10 episodes per cell
    vivla eval --tasks touch_green_then_red,push_purple_cylinder_to_blue --episodes 10 --policy checkpoint,expert,hold

Cells: policy x task x condition x demo embodiment, ``--episodes`` closed-loop episodes each
(``vivla_ros.learning.rollout.run_episode``: the policy's ``predict_chunk``, the controller's validator + Ruckig
executor + workspace guard at 1 kHz, ``FrankaSim``). Conditions (every one with a demo runs per demo embodiment):

* ``no_instruction`` (the primary one-shot cell): an expert video of the task in ANOTHER layout, no instruction;
* ``demo``: the same video + the instruction;
* ``no_demo``: the instruction only (its ``demo_embodiment`` is ``"none"``);
* ``no_demo_no_instruction``: neither, the layout alone (``"none"`` too): what a policy that reads no input can
  reach by guessing among the layout's valid tasks, the floor the demo's gain is read against;
* ``wrong_demo``: the video of ANOTHER task of the same template that is valid in the same agent layout, no
  instruction. ``success`` is still measured against the layout's task; ``followed_demo`` against the demo's:
  a policy that reads the video follows it, one that ignores it cannot tell the two apart.

Every cell reports ``success_rate`` and ``followed_demo`` (the rate of the demo's task being done; equal to the
success rate where the demo shows the layout's task), each with a 95% Wilson interval.

Policies (``--policy``, comma-separated): ``checkpoint`` (the ``--checkpoint`` directory), ``expert`` (the scripted
expert through the same loop and safety checks, told the task the demo shows: the upper bound, privileged) and
``hold`` (the arm holds still: the floor). ``targets`` are checked on the checkpoint's rows; ``bounds`` checks
that the expert reaches ``EXPERT_MIN`` on every family and demo embodiment.

Seeds: training layouts (``vivla datagen``) use seeds below ``sim_bridge.tasks.EVAL_SEED_MIN`` (1e9); evaluation
layouts lie at or above it: episode e of ``--seed s`` uses the agent layout ``EVAL_SEED_MIN + 10000 s + e`` and
the demo layout ``... + 5000 + e`` (paired across conditions, embodiments and policies). ``vivla eval`` refuses a
seed range outside [1e9, 2^31), so it can never overlap training.
``vivla eval --merge A.json B.json --readme README.md`` writes the README's results block (``eval-table``: the
targets, then the pooled rows) from the merged files, and ``--check`` only says whether it is current (a test does).
Prints a table; ``--json`` prints JSON (``cells``, ``summary`` pooled per policy, split, family, condition and demo
embodiment, ``targets``, ``bounds``); a PNG of the table is written (default ``<out>/eval.png``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from vivla_ros import constants as C

CONDITIONS = ("no_instruction", "demo", "no_demo", "wrong_demo", "no_demo_no_instruction")
#: tolerance of the target comparisons (rates are ratios of episode counts, so float noise only)
TOL = 1e-9
#: the conditions without a demo (one cell each, demo embodiment "none")
NO_DEMO = ("no_demo", "no_demo_no_instruction")
POLICIES = ("checkpoint", "expert", "hold")
#: the expert (upper bound) must reach this on every family and demo embodiment, else the harness is broken
EXPERT_MIN = 0.95
#: seeds per --seed step (agent layouts base + e, demo layouts base + DEMO_SEED_OFFSET + e)
SEED_STRIDE, DEMO_SEED_OFFSET = 10_000, 5_000


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", default=str(C.DEFAULT_POLICY_CHECKPOINT), help="policy checkpoint directory")
    p.add_argument(
        "--policy",
        default="checkpoint",
        help="comma-separated: checkpoint (the --checkpoint), expert (upper bound), hold (floor)",
    )
    p.add_argument(
        "--tasks",
        default="",
        help="comma-separated tasks (default: the named unseen tasks + --tasks-per-template of each "
        "template and split, drawn by --seed)",
    )
    p.add_argument("--tasks-per-template", type=int, default=2, help="default task sample: tasks per template/split")
    p.add_argument("--episodes", type=int, default=10, help="episodes per cell")
    p.add_argument("--seed", type=int, default=0, help="evaluation seed block (layouts 1e9 + 10000 seed + e)")
    p.add_argument("--demo-embodiment", default="panda,ur5,allegro_hand", help="comma-separated demo embodiments")
    p.add_argument(
        "--conditions", default=",".join(CONDITIONS), help="comma-separated subset of " + ",".join(CONDITIONS)
    )
    p.add_argument("--camera-jitter", type=float, default=0.0, help="0..1: demo camera pose differs from the agent's")
    p.add_argument("--lighting-jitter", type=float, default=0.0, help="0..1: demo lighting differs from the agent's")
    p.add_argument(
        "--max-steps",
        type=int,
        default=None,
        help="policy action steps (0.1 s) per episode (default: the task's max_duration_s)",
    )
    p.add_argument(
        "--outside-workspace",
        choices=("reject", "truncate"),
        default="reject",
        help="the controller's handling of a chunk waypoint below the table / outside the box "
        "(the controller node's outside_workspace parameter)",
    )
    from vivla_ros.core.token_policy import POINTER_DECODING

    p.add_argument(
        "--pointers",
        choices=POINTER_DECODING,
        default="hard",
        help="token policy: how its action side reads the plan's object / goal pointers: hard = each step's argmax "
        "slot (as in training under teacher forcing), soft = the softmax mixture (the decoding before session 28)",
    )
    p.add_argument("--image-size", type=int, default=64, help="camera image size for the policy")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    p.add_argument("--device", default="cpu")
    p.add_argument("--out", default="runs/eval", help="directory for eval.json and eval.png")
    p.add_argument("--plot", default=None, help="PNG path of the table plot (default <out>/eval.png; 'none' = off)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument(
        "--markdown",
        action="store_true",
        help="print the pooled rows as a Markdown table (policy x split x condition x demo embodiment)",
    )
    p.add_argument(
        "--merge",
        nargs="+",
        default=None,
        metavar="EVAL_JSON",
        help="combine eval.json files of shards (e.g. seen / unseen tasks run in parallel) instead of running",
    )
    p.add_argument(
        "--readme",
        default=None,
        metavar="MARKDOWN",
        help="with --merge: rewrite the file's eval-table block (targets + pooled rows) from the merged JSON",
    )
    p.add_argument(
        "--check",
        action="store_true",
        help="with --readme: only check that the block is what the JSON gives (exit 1 if stale); writes nothing",
    )
    p.add_argument("--no-progress", action="store_true", help="no tqdm bar")


def default_tasks(seed: int = 0, per_template: int = 2) -> list[str]:
    """The named held-out tasks + ``per_template`` tasks of every template and split (seeded draw)."""
    import numpy as np

    from sim_bridge.tasks import NAMED_UNSEEN, TEMPLATES, task_names

    rng = np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, 0xE7A1]))
    out = list(NAMED_UNSEEN)
    for tpl in TEMPLATES:
        for split in ("seen", "unseen"):
            pool = [t for t in task_names(split, template=tpl) if t not in out]
            out += [pool[i] for i in sorted(rng.choice(len(pool), size=min(per_template, len(pool)), replace=False))]
    return out


def eval_seeds(seed: int, episodes: int) -> tuple[list[int], list[int]]:
    """(agent layout seeds, demo layout seeds) of ``--seed``; refused unless inside the evaluation range."""
    from sim_bridge.tasks import EVAL_SEED_MIN, check_seeds

    if episodes > DEMO_SEED_OFFSET:
        raise ValueError(f"--episodes must be <= {DEMO_SEED_OFFSET}, got {episodes}")
    base = EVAL_SEED_MIN + SEED_STRIDE * int(seed)
    agent = [base + e for e in range(episodes)]
    demo = [base + DEMO_SEED_OFFSET + e for e in range(episodes)]
    check_seeds(agent + demo, "eval")
    return agent, demo


def wrong_demo_task(task, layout, embodiment: str, seed: int) -> str | None:
    """Another task of the same template, valid in ``layout`` and demonstrable by ``embodiment`` (same split
    preferred), drawn by ``seed``; None if there is none."""
    import numpy as np

    from sim_bridge.experts import supported
    from sim_bridge.tasks import get_task, tasks_in

    cands = [
        n
        for n in tasks_in(layout)
        if n != task.name and get_task(n).template == task.template and supported(get_task(n), embodiment)
    ]
    same = [n for n in cands if get_task(n).split == task.split]
    pool = same or cands
    if not pool:
        return None
    return pool[int(np.random.default_rng(np.random.SeedSequence([int(seed), 0x3D0])).integers(len(pool)))]


def evaluate(
    policies: dict,
    tasks: list[str],
    episodes: int,
    seed: int,
    demo_embodiments: list[str],
    conditions: list[str],
    camera_jitter: float = 0.0,
    lighting_jitter: float = 0.0,
    max_steps: int | None = None,
    image_size: int = 64,
    progress: bool = True,
    outside_workspace: str = "reject",
) -> dict:
    """Run every cell for every policy (name -> policy); returns {"cells", "summary", "targets", "bounds",
    "episodes"}."""
    from sim_bridge.experts import supported
    from sim_bridge.sim import FrankaSim
    from sim_bridge.tasks import get_task, sample_layout
    from vivla_ros.learning.rollout import RolloutConfig, make_demo, run_episode, wilson_interval
    from vivla_ros.core.safety import SafetyConfig

    def rollout_config(policy) -> RolloutConfig:  # a policy may ask for its image size and depth (token policy)
        return RolloutConfig(
            image_size=int(getattr(policy, "image_size", image_size)),
            max_steps=max_steps,
            depth=bool(getattr(policy, "needs_depth", False)),
            wrist=bool(getattr(policy, "needs_wrist", True)),
            safety=SafetyConfig(outside_workspace=outside_workspace),
        )

    agent_seeds, demo_seeds = eval_seeds(seed, episodes)
    plan = []
    for t in tasks:
        spec = get_task(t)
        for cond in conditions:
            for emb in ["none"] if cond in NO_DEMO else [e for e in demo_embodiments if supported(spec, e)]:
                plan.append((t, cond, emb))
    from tqdm import tqdm

    bar = (
        tqdm(
            total=len(plan) * episodes * len(policies),
            desc="eval",
            unit="ep",
            dynamic_ncols=True,
            disable=not progress,
            file=sys.stderr,
        )
        if tqdm
        else None
    )
    demos: dict[tuple[str, str, int, int], object] = {}

    def demo_of(name: str, emb: str, e: int, size: int):
        key = (name, emb, e, size)
        if key not in demos:
            try:
                demos[key] = make_demo(
                    get_task(name), demo_seeds[e], emb, size, camera_jitter, lighting_jitter, max_tries=10
                )[0]
            except RuntimeError as exc:  # the scripted expert found no demo: the episode is not run
                demos[key] = None
                print(f"vivla eval: {exc}; episode skipped", file=sys.stderr)
        return demos[key]

    sim = None
    cells, records = [], []
    for pname, policy in policies.items():
        cfg = rollout_config(policy)
        for t, cond, emb in plan:
            spec = get_task(t)
            if sim is None:
                sim = FrankaSim(spec, agent_seeds[0])
            succ = fol = ran = skipped = plan_ok = plan_n = 0
            for e in range(episodes):
                agent_seed = agent_seeds[e]
                demo, shown = None, None
                if cond == "wrong_demo":
                    shown = wrong_demo_task(spec, sample_layout(spec, agent_seed), emb, agent_seed)
                if cond not in NO_DEMO and (cond != "wrong_demo" or shown is not None):
                    demo = demo_of(shown or t, emb, e, cfg.image_size)
                if (cond not in NO_DEMO and demo is None) or (cond == "wrong_demo" and shown is None):
                    skipped += 1
                    if bar is not None:
                        bar.update(1)
                    continue
                ran += 1
                instruction = spec.instruction if cond in ("demo", "no_demo") else None
                res = run_episode(
                    policy,
                    spec,
                    agent_seed,
                    demo,
                    instruction,
                    sim=sim,
                    config=cfg,
                    demo_task=shown,
                    demo_key=None
                    if demo is None
                    else f"{shown or t}/{emb}/{e}/{camera_jitter}/{lighting_jitter}/{cfg.image_size}",
                )
                succ += int(res.success)
                fol += int(res.followed_demo)
                if res.plan_correct is not None:
                    plan_n += 1
                    plan_ok += int(res.plan_correct)
                records.append(
                    {
                        "policy": pname,
                        "task": t,
                        "condition": cond,
                        "demo_embodiment": emb,
                        "demo_task": shown or (t if demo is not None else None),
                        "seed": agent_seed,
                        "success": res.success,
                        "followed_demo": res.followed_demo,
                        "steps": res.steps,
                        "progress": res.progress,
                        "rejected": res.rejected,
                        "truncated": res.truncated,
                        "sim_error": res.sim_error,
                        "latency_ms_mean": round(res.latency_ms_mean, 2),
                        "refusals": dict(res.rejections),
                        "stage": {k: res.stage.get(k) for k in ("stage", "steps", "waiting_for")},
                        **(
                            {"plan_correct": res.plan_correct, "plan": res.plan_text}
                            if res.plan_text is not None
                            else {}
                        ),
                    }
                )
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix_str(f"{pname} {t[:18]} {cond} {emb}: {succ}/{e + 1}")
            lo, hi = wilson_interval(succ, ran)
            flo, fhi = wilson_interval(fol, ran)
            cells.append(
                {
                    "policy": pname,
                    "task": t,
                    "split": spec.split,
                    "family": spec.family,
                    "template": spec.template,
                    "condition": cond,
                    "demo_embodiment": emb,
                    "episodes": ran,
                    "successes": succ,
                    "success_rate": succ / ran if ran else 0.0,
                    "ci95": [round(lo, 4), round(hi, 4)],
                    "followed": fol,
                    "followed_demo": fol / ran if ran else 0.0,
                    "followed_ci95": [round(flo, 4), round(fhi, 4)],
                    "skipped_no_demo": skipped,
                    "plan_correct": plan_ok,
                    "plan_decoded": plan_n,
                    "rejected_chunks": sum(r["rejected"] for r in records[-ran:]) if ran else 0,
                }
            )
    if bar is not None:
        bar.close()
    summary = summarize(cells)
    return {
        "cells": cells,
        "summary": summary,
        "targets": check_targets(summary),
        "bounds": check_bounds(summary),
        "episodes": records,
    }


def summarize(cells: list[dict]) -> list[dict]:
    """Cells pooled per policy, split, family ("all" = every family), condition and demo embodiment
    (Wilson intervals of the pooled episodes)."""
    from vivla_ros.learning.rollout import wilson_interval

    groups: dict[tuple, list[dict]] = {}
    for c in cells:
        pol = c.get("policy", "checkpoint")
        for fam in ("all", c.get("family", "all")):
            groups.setdefault((pol, c["split"], fam, c["condition"], c["demo_embodiment"]), []).append(c)
    summary = []
    for (pol, split, fam, cond, emb), sel in groups.items():
        n, s = sum(c["episodes"] for c in sel), sum(c["successes"] for c in sel)
        f = sum(c.get("followed", c["successes"]) for c in sel)
        lo, hi = wilson_interval(s, n)
        flo, fhi = wilson_interval(f, n)
        pn, pk = sum(c.get("plan_decoded", 0) for c in sel), sum(c.get("plan_correct", 0) for c in sel)
        rej = sum(c.get("rejected_chunks", 0) for c in sel)
        summary.append(
            {
                "policy": pol,
                "split": split,
                "family": fam,
                "condition": cond,
                "demo_embodiment": emb,
                "tasks": len(sel),
                "episodes": n,
                "successes": s,
                "success_rate": s / n if n else 0.0,
                "ci95": [round(lo, 4), round(hi, 4)],
                "followed": f,
                "followed_demo": f / n if n else 0.0,
                "followed_ci95": [round(flo, 4), round(fhi, 4)],
                "plan_accuracy": pk / pn if pn else None,
                "plan_decoded": pn,
                "rejected_per_episode": rej / n if n else 0.0,
            }
        )
    order = {k: i for i, k in enumerate(POLICIES)}
    summary.sort(
        key=lambda r: (
            order.get(r["policy"], 9),
            r["split"] != "seen",
            r["family"] != "all",
            r["family"],
            CONDITIONS.index(r["condition"]) if r["condition"] in CONDITIONS else 9,
            r["demo_embodiment"],
        )
    )
    return summary


#: the one-shot targets of policy v2 (issue "Policy v2"; ViVLA Table II reads 0.65 unseen with a demo), on the
#: primary cell (demo, no instruction), pooled over families
TARGETS = {
    "seen_one_shot_min": 0.8,
    "unseen_one_shot_min": 0.6,
    "unseen_gain_over_no_demo_min": 0.3,
    "unseen_wrong_demo_followed_min": 0.6,
    "cross_embodiment_max_gap": 0.1,
    "unseen_plan_accuracy_min": 0.8,
}


def _rate(summary, policy, split, cond, emb, family="all", key="success_rate"):
    row = next(
        (
            s
            for s in summary
            if (s.get("policy", "checkpoint"), s["split"], s.get("family", "all"), s["condition"], s["demo_embodiment"])
            == (policy, split, family, cond, emb)
        ),
        None,
    )
    return None if row is None or not row["episodes"] else row.get(key)


def _shared_family_gap(summary: list[dict], policy: str, emb: str) -> float | None:
    """max over splits of |rate(emb) - rate(panda)|, each rate pooled (episode-weighted, ``_rate``'s rows) over only
    the families that both ``emb`` and the panda demo ran, ``no_instruction``; None where there is no such family."""
    fams = sorted({s.get("family", "all") for s in summary} - {"all"})
    gaps = []
    for split in ("seen", "unseen"):
        cell = lambda e, f, key="success_rate": _rate(summary, policy, split, "no_instruction", e, f, key)  # noqa: E731
        both = [f for f in fams if cell(emb, f) is not None and cell("panda", f) is not None]
        if both:
            rate = {
                e: sum(cell(e, f) * cell(e, f, "episodes") for f in both) / sum(cell(e, f, "episodes") for f in both)
                for e in (emb, "panda")
            }
            gaps.append(abs(rate[emb] - rate["panda"]))
    return max(gaps) if gaps else None


def check_targets(summary: list[dict], policy: str = "checkpoint") -> dict:
    """The targets measured on ``policy``'s pooled rows: each with its value, threshold and whether it is met
    (None when the cells it needs were not run)."""

    def row(value, bound, kind="min"):
        # rates are ratios of counts: 0.8 - 0.7 is 0.10000000000000009 in floats, and a gap of exactly the bound
        # meets it, so compare with a tolerance far below one episode in any cell
        met = None if value is None else (value >= bound - TOL if kind == "min" else value <= bound + TOL)
        return {"value": value, kind: bound, "met": met}

    r = lambda *a, **k: _rate(summary, policy, *a, **k)  # noqa: E731
    seen, unseen = r("seen", "no_instruction", "panda"), r("unseen", "no_instruction", "panda")
    base = r("unseen", "no_demo", "none")
    out = {"seen_one_shot": row(seen, TARGETS["seen_one_shot_min"])}
    for emb in ("panda", "ur5", "allegro_hand"):
        out[f"unseen_one_shot_{emb}"] = row(r("unseen", "no_instruction", emb), TARGETS["unseen_one_shot_min"])
    out["unseen_gain_over_no_demo"] = row(
        None if unseen is None or base is None else unseen - base, TARGETS["unseen_gain_over_no_demo_min"]
    )
    floor = r("unseen", "no_demo_no_instruction", "none")
    out["unseen_gain_over_no_input"] = {  # informational, beside the target: the demo against no input at all
        "value": None if unseen is None or floor is None else unseen - floor,
        "min": TARGETS["unseen_gain_over_no_demo_min"],
        "met": None,
        "note": "informational: the demo against neither demo nor instruction (the layout alone)",
    }
    out["unseen_wrong_demo_followed"] = row(
        r("unseen", "wrong_demo", "panda", key="followed_demo"), TARGETS["unseen_wrong_demo_followed_min"]
    )
    for emb in ("ur5", "allegro_hand"):
        pairs = [(r(sp, "no_instruction", emb), r(sp, "no_instruction", "panda")) for sp in ("seen", "unseen")]
        pairs = [(a, b) for a, b in pairs if a is not None and b is not None]
        g = max(abs(a - b) for a, b in pairs) if pairs else None
        out[f"cross_embodiment_{emb}"] = row(g, TARGETS["cross_embodiment_max_gap"], "max")
        if pairs and all(a == 0 and b == 0 for a, b in pairs):  # 0 vs 0 says nothing about transfer
            out[f"cross_embodiment_{emb}"].update(met=None, note="vacuous: no success with either demo")
        # the same gap on the families both demos cover (the panda's cells also hold pick-and-place, which only the
        # Franka can demo): informational, beside the target
        out[f"cross_embodiment_{emb}_shared_families"] = {
            "value": _shared_family_gap(summary, policy, emb),
            "max": TARGETS["cross_embodiment_max_gap"],
            "met": None,
            "note": "informational: the families both demos cover",
        }
    plans = [
        s
        for s in summary
        if s.get("policy", "checkpoint") == policy
        and s["split"] == "unseen"
        and s.get("family", "all") == "all"
        and s["condition"] == "no_instruction"
        and s.get("plan_decoded")
    ]
    pn = sum(s["plan_decoded"] for s in plans)
    acc = sum(s["plan_accuracy"] * s["plan_decoded"] for s in plans) / pn if pn else None
    out["unseen_plan_accuracy"] = row(acc, TARGETS["unseen_plan_accuracy_min"])
    return out


def check_bounds(summary: list[dict]) -> dict:
    """The harness checks: the expert's rate (``followed_demo``: the task it was told) per family and demo
    embodiment, pooled over splits and conditions, must reach EXPERT_MIN; the hold policy's rate is the floor."""
    out = {}
    for pol in ("expert", "hold"):
        rows = [s for s in summary if s.get("policy") == pol and s.get("family", "all") != "all"]
        keys = sorted({(s["family"], s["demo_embodiment"]) for s in rows})
        for fam, emb in keys:
            sel = [s for s in rows if (s["family"], s["demo_embodiment"]) == (fam, emb)]
            n = sum(s["episodes"] for s in sel)
            f = sum(s["followed"] for s in sel)
            v = f / n if n else None
            entry = {"value": v, "episodes": n}
            if pol == "expert":
                entry.update(min=EXPERT_MIN, met=None if v is None else v >= EXPERT_MIN)
            out[f"{pol}_{fam}_{emb}"] = entry
    return out


def merge(paths: list[str]) -> dict:
    parts = [json.loads(Path(p).read_text()) for p in paths]
    cells = [c for r in parts for c in r["cells"]]
    summary = summarize(cells)
    return {
        "cells": cells,
        "summary": summary,
        "targets": check_targets(summary),
        "bounds": check_bounds(summary),
        "episodes": [e for r in parts for e in r.get("episodes", [])],
        "config": {"merged": list(paths), "shards": [r.get("config") for r in parts]},
    }


def format_table(result: dict) -> str:
    rows = [("policy", "task", "split", "condition", "demo", "succ", "rate", "95% CI", "followed demo")]
    pooled = [dict(s, task=f"ALL {s['family']} ({s['tasks']} cells)") for s in result["summary"]]
    for c in result["cells"] + pooled:
        rows.append(
            (
                c.get("policy", "checkpoint"),
                c["task"],
                c["split"],
                c["condition"],
                c["demo_embodiment"],
                f"{c['successes']}/{c['episodes']}",
                f"{c['success_rate']:.2f}",
                f"[{c['ci95'][0]:.2f}, {c['ci95'][1]:.2f}]",
                f"{c.get('followed_demo', c['success_rate']):.2f}",
            )
        )
    w = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(v.ljust(w[i]) for i, v in enumerate(r)) for r in rows]
    lines.insert(1, "  ".join("-" * x for x in w))
    for title, block in (("target", result.get("targets") or {}), ("bound", result.get("bounds") or {})):
        for name, t in block.items():
            bound = f" (want >= {t['min']})" if "min" in t else f" (want <= {t['max']})" if "max" in t else ""
            val = "n/a" if t["value"] is None else f"{t['value']:.2f}"
            verdict = t.get("note") or (
                "" if "met" not in t else "-" if t["met"] is None else "MET" if t["met"] else "not met"
            )
            lines.append(f"{title} {name}: {val}{bound} {verdict}".rstrip())
    return "\n".join(lines)


def format_markdown(result: dict) -> str:
    """The pooled rows (every family) as a Markdown table: success and followed_demo with 95% Wilson intervals."""
    embs = [
        e for e in ("panda", "ur5", "allegro_hand", "none") if any(s["demo_embodiment"] == e for s in result["summary"])
    ]
    lines = [
        "| policy | split | condition | " + " | ".join("no demo" if e == "none" else f"{e} demo" for e in embs) + " |",
        "|---" * (3 + len(embs)) + "|",
    ]
    rows = [s for s in result["summary"] if s.get("family", "all") == "all"]
    keys = list(dict.fromkeys((s.get("policy", "checkpoint"), s["split"], s["condition"]) for s in rows))
    for pol, split, cond in keys:
        cells = []
        for e in embs:
            r = next(
                (
                    s
                    for s in rows
                    if (s.get("policy", "checkpoint"), s["split"], s["condition"], s["demo_embodiment"])
                    == (pol, split, cond, e)
                ),
                None,
            )
            if r is None:
                cells.append("")
                continue
            txt = f"{r['successes']}/{r['episodes']} = {r['success_rate']:.2f} [{r['ci95'][0]:.2f}, {r['ci95'][1]:.2f}]"
            if cond == "wrong_demo":
                txt += f"; followed {r['followed']}/{r['episodes']} = {r['followed_demo']:.2f}"
            cells.append(txt)
        lines.append(f"| {pol} | {split} | {cond} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


#: what each target measures, for the README block
TARGET_TEXT = {
    "seen_one_shot": "seen one-shot, Franka demo, no instruction",
    "unseen_one_shot_panda": "unseen one-shot, Franka demo",
    "unseen_one_shot_ur5": "unseen one-shot, UR5 demo",
    "unseen_one_shot_allegro_hand": "unseen one-shot, Allegro hand demo",
    "unseen_gain_over_no_demo": "unseen one-shot (Franka demo) minus `no_demo` (instruction only)",
    "unseen_gain_over_no_input": "the same minus `no_demo_no_instruction` (the layout alone)",
    "unseen_wrong_demo_followed": "`wrong_demo`: `followed_demo` (Franka demo)",
    "cross_embodiment_ur5": "embodiment gap UR5 vs Franka (max over splits)",
    "cross_embodiment_ur5_shared_families": "the same, on the families both demos cover",
    "cross_embodiment_allegro_hand": "embodiment gap hand vs Franka (max over splits)",
    "cross_embodiment_allegro_hand_shared_families": "the same, on the families both demos cover",
    "unseen_plan_accuracy": "decoded plan accuracy, unseen, from the demo alone",
}

README_BLOCK = "eval-table"


def format_readme_block(result: dict, files: list[str]) -> str:
    """The README's results block: one row per target (value, bound, verdict; bold where not met), the pooled rows
    (``format_markdown``) and the files they come from. Written by ``--readme``, never typed."""
    n = sum(c["episodes"] for c in result["cells"] if c.get("policy", "checkpoint") == "checkpoint")
    lines = ["| target | measured | bound | verdict |", "|---|---|---|---|"]
    for name, t in (result.get("targets") or {}).items():
        val = "n/a" if t["value"] is None else f"{t['value']:+.2f}" if "gain" in name else f"{t['value']:.2f}"
        bound = f">= {t['min']}" if "min" in t else f"<= {t['max']}" if "max" in t else ""
        verdict = (
            "informational"
            if t.get("note", "").startswith("informational")
            else (t.get("note") or ("not run" if t["met"] is None else "met" if t["met"] else "**not met**"))
        )
        if t.get("met") is False:
            val = f"**{val}**"
        lines.append(f"| {TARGET_TEXT.get(name, name)} (`{name}`) | {val} | {bound} | {verdict} |")
    return (
        "\n".join(lines)
        + "\n\nPooled rows (successes / episodes = rate [95% Wilson interval]):\n\n"
        + format_markdown(result)
        + f"\n\n{n} checkpoint episodes from "
        + ", ".join(f"`{f}`" for f in files)
        + "."
    )


def plot(result: dict, path: Path, title: str = "") -> None:
    """Two panels: pooled success (and, for wrong_demo, followed_demo) per split / condition / demo embodiment,
    one bar per policy (so the expert bound and the hold floor stand beside the checkpoint); and the primary
    one-shot cell per family."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [s for s in result["summary"] if s.get("family", "all") == "all"]
    pols = list(dict.fromkeys(s.get("policy", "checkpoint") for s in rows))
    groups = list(dict.fromkeys((s["split"], s["condition"], s["demo_embodiment"]) for s in rows))
    fams = [
        s
        for s in result["summary"]
        if s.get("family", "all") != "all" and s["condition"] == "no_instruction" and s["demo_embodiment"] == "panda"
    ]
    fgroups = list(dict.fromkeys((s["split"], s["family"]) for s in fams))
    fig, axes = plt.subplots(
        1,
        2,
        figsize=(min(24, max(9, 0.45 * len(groups) * max(1, len(pols)) + 5)), 4.6),
        gridspec_kw={"width_ratios": [3, 1.4]},
    )
    cmap = plt.get_cmap("tab10")
    width = 0.8 / max(1, len(pols))

    def bars(ax, keyrows, keys, keyf):
        for j, pol in enumerate(pols):
            labelled = False
            for i, k in enumerate(keys):
                r = next((x for x in keyrows if x.get("policy", "checkpoint") == pol and keyf(x) == k), None)
                if r is None:
                    continue
                wrong = r["condition"] == "wrong_demo"
                v, ci = (r["followed_demo"], r["followed_ci95"]) if wrong else (r["success_rate"], r["ci95"])
                x = i + (j - (len(pols) - 1) / 2) * width
                ax.bar(
                    x,
                    v,
                    width,
                    yerr=[[v - ci[0]], [ci[1] - v]],
                    capsize=2,
                    color=cmap(j % 10),
                    hatch="//" if wrong else None,
                    label=None if labelled else pol,
                )
                labelled = True
        ax.set_xticks(range(len(keys)))
        ax.set_ylim(0, 1.05)

    ax = axes[0]
    bars(ax, rows, groups, lambda x: (x["split"], x["condition"], x["demo_embodiment"]))
    ax.set_xticklabels([f"{g[0]}\n{g[1]}\n{g[2]}" for g in groups], fontsize=6)
    ax.set_ylabel("success rate (hatched: followed_demo), 95% CI")
    ax.legend(fontsize=7)
    ax.set_title(title or "vivla eval: pooled over tasks")
    ax = axes[1]
    bars(ax, fams, fgroups, lambda x: (x["split"], x["family"]))
    ax.set_xticklabels([f"{g[0]}\n{g[1]}" for g in fgroups], fontsize=6)
    ax.set_title("no_instruction, Franka demo, per family", fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(args) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    from sim_bridge.tasks import get_task

    if (args.readme or args.check) and not args.merge:
        print(
            "vivla eval: --readme and --check need --merge (the block is written from merged eval JSON)",
            file=sys.stderr,
        )
        return 2
    if args.merge:
        try:
            res = merge(args.merge)
        except (OSError, ValueError, KeyError) as exc:
            print(f"vivla eval --merge: {exc}", file=sys.stderr)
            return 2
        if args.readme:
            from vivla_ros.readme_block import write_block

            command = "vivla eval --merge " + " ".join(args.merge) + f" --readme {Path(args.readme).name}"
            if args.plot and args.plot.lower() != "none":
                command += f" --plot {args.plot}"  # the block's command rewrites the plot with it
            code, msg = write_block(
                Path(args.readme), README_BLOCK, command, format_readme_block(res, args.merge), args.check
            )
            if code:
                print(f"vivla eval: {msg}", file=sys.stderr)
            if code or args.check:
                return code
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "eval.json").write_text(json.dumps(res, indent=1))
        if (args.plot or "").lower() != "none":
            plot(res, Path(args.plot) if args.plot else out / "eval.png", title="vivla eval (merged shards)")
        print(
            json.dumps({k: res[k] for k in ("cells", "summary", "targets", "bounds", "config")}, indent=1)
            if args.json
            else format_markdown(res)
            if args.markdown
            else format_table(res)
        )
        return 0

    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()] or default_tasks(args.seed, args.tasks_per_template)
    embs = [e.strip() for e in args.demo_embodiment.split(",") if e.strip()]
    conds = [c.strip() for c in args.conditions.split(",") if c.strip()]
    pols = [c.strip() for c in args.policy.split(",") if c.strip()]
    try:
        for t in tasks:
            get_task(t)
        bad = [e for e in embs if e not in ("panda", "ur5", "allegro_hand")]
        if bad:
            raise ValueError(f"unknown demo embodiment(s) {bad}; use panda, ur5, allegro_hand")
        badc = [c for c in conds if c not in CONDITIONS]
        if badc:
            raise ValueError(f"unknown condition(s) {badc}; use {', '.join(CONDITIONS)}")
        badp = [p for p in pols if p not in POLICIES]
        if badp or not pols:
            raise ValueError(f"unknown policy {badp or pols}; use a comma-separated subset of {', '.join(POLICIES)}")
        if args.episodes < 1:
            raise ValueError(f"--episodes must be >= 1, got {args.episodes}")
        eval_seeds(args.seed, args.episodes)  # refuses a range outside the evaluation seeds
        for name in ("camera_jitter", "lighting_jitter"):
            if not 0.0 <= getattr(args, name) <= 1.0:
                raise ValueError(f"--{name.replace('_', '-')} must lie in [0, 1], got {getattr(args, name)}")
        if "checkpoint" in pols and not (Path(args.checkpoint) / "config.json").is_file():
            raise ValueError(f"no policy checkpoint at {args.checkpoint} (config.json missing)")
    except ValueError as exc:
        print(f"vivla eval: {exc}", file=sys.stderr)
        return 2
    from vivla_ros.learning.bounds import ExpertPolicy, HoldPolicy

    policies, meta = {}, {}
    for name in pols:
        if name == "checkpoint":
            import torch

            from models.tokenpolicy.io import KIND as TOKEN_KIND, checkpoint_kind

            torch.set_num_threads(max(1, args.threads))
            if checkpoint_kind(args.checkpoint) == TOKEN_KIND:
                from vivla_ros.core.token_policy import TokenPolicy

                policies[name] = TokenPolicy(args.checkpoint, threads=args.threads, pointers=args.pointers)
            else:
                from models.policy.inference import ViVLAPolicy

                policies[name] = ViVLAPolicy.from_checkpoint(args.checkpoint, device=args.device)
            meta = {k: policies[name].meta.get(k) for k in ("step", "git_revision", "command", "data")}
            if hasattr(policies[name], "pointers"):
                meta["pointers"] = policies[name].pointers
            drift = getattr(policies[name], "flow_drift", None)
            if drift:
                meta["flow_drift"] = drift
                print(
                    f"vivla eval: warning: the checkpoint's training flows had other settings: {drift}", file=sys.stderr
                )
        else:
            policies[name] = ExpertPolicy() if name == "expert" else HoldPolicy()
    t0 = time.time()
    res = evaluate(
        policies,
        tasks,
        args.episodes,
        args.seed,
        embs,
        conds,
        args.camera_jitter,
        args.lighting_jitter,
        args.max_steps,
        args.image_size,
        progress=not args.no_progress,
        outside_workspace=args.outside_workspace,
    )
    res["config"] = {
        "checkpoint": str(args.checkpoint),
        "policies": pols,
        "tasks": tasks,
        "episodes": args.episodes,
        "seed": args.seed,
        "seeds": {k: [v[0], v[-1]] for k, v in zip(("agent", "demo"), eval_seeds(args.seed, args.episodes))},
        "demo_embodiments": embs,
        "conditions": conds,
        "camera_jitter": args.camera_jitter,
        "lighting_jitter": args.lighting_jitter,
        "max_steps": args.max_steps,
        "outside_workspace": args.outside_workspace,
        "command": "vivla " + " ".join(sys.argv[1:]),
        "wall_s": round(time.time() - t0, 1),
        "checkpoint_meta": meta,
    }
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "eval.json").write_text(json.dumps(res, indent=1))
    if (args.plot or "").lower() != "none":
        plot(
            res,
            Path(args.plot) if args.plot else out / "eval.png",
            title=f"vivla eval ({args.episodes} ep/cell, cam {args.camera_jitter}, light {args.lighting_jitter})",
        )
    if args.json:
        print(json.dumps({k: res[k] for k in ("cells", "summary", "targets", "bounds", "config")}, indent=1))
    else:
        print(format_markdown(res) if args.markdown else format_table(res))
    return 0
