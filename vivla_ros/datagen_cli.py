"""``vivla datagen``: scripted expert episodes in sim -> a robomimic-style HDF5 dataset of expert-agent material.

    vivla datagen --out data/sim --episodes 40 --seed 0 --embodiments panda,ur5,allegro_hand --workers 2

For every SEEN task (``sim_bridge.tasks``, ``split == "seen"``) and embodiment, ``--episodes`` scripted-expert
episodes (``vivla_ros.learning.experts``: Cartesian plan from the layout, Pinocchio IK, the controller's Ruckig
ChunkExecutor at 1 kHz into ``FrankaSim`` with its libfranka limit checks). Scene-major (``plan_scenes``): the
embodiment's scene seeds are scanned and each scene records up to ``--tasks-per-scene`` of the wanted tasks valid
in it, so several tasks share one agent layout (only the demo tells which one is asked for). Recovery data: the
start pose is home + a seeded offset (``--start-noise``), and ``--dart-fraction`` of the episodes execute the
expert's commands with smooth DART noise (``--dart-noise``) while the labels stay the expert's. Failed episodes are
dropped (and counted). Unseen tasks are refused: they never enter training data; ``vivla eval`` renders their
expert demos on the fly. Layout seeds stay below ``sim_bridge.tasks.EVAL_SEED_MIN`` (evaluation seeds lie above).

Format: robomimic-style HDF5, one file per task (``<out>/train/<task>.hdf5``). Why: it is the format of
robomimic / LIBERO, the benchmark the ViVLA paper evaluates on (section V-A), so robot-learning users know the
``data/demo_i/{obs/..., actions}`` layout and can open it with plain h5py or robomimic's tooling; one file per
task makes resuming and parallel workers trivial (a worker owns a file) and keeps the seen/unseen split a
matter of which files exist. Per demo::

    data/demo_<i>/obs/agentview  uint8 [T, S, S, 3]   third-person camera (every embodiment)
    data/demo_<i>/obs/wrist      uint8 [T, S, S, 3]   wrist camera (panda)
    data/demo_<i>/obs/joint_pos  float32 [T, n]       measured joints (panda: 7 arm joints; ur5: 6; hand: 16)
    data/demo_<i>/obs/gripper    float32 [T]          finger position = half the gripper width, m (0 without)
    data/demo_<i>/obs/tcp        float32 [T, 3]       tool point, m
    data/demo_<i>/obs/tcp_pose   float32 [T, 7]       tool pose: position m + quaternion wxyz
    data/demo_<i>/obs/object_poses float32 [T, N, 7]  every scene object's pose (order: attrs object_names)
    data/demo_<i>/obs/stage      int8 [T]             the success tracker's stage (task steps done)
    data/demo_<i>/actions        float32 [T, 8]       (panda) the command at t + 1/rate: 7 joint targets (rad)
                                                      + finger position (m), the /vivla/action_chunk convention
    attrs: embodiment, seed, success, complete, num_samples, task, instruction, dt, template, family,
           layout (JSON: the scene's objects), object_names, scene_tasks (seen tasks valid in the layout),
           start_noise, dart_noise
    (tcp_pose, object_poses, stage and the layout are supervision / analysis data, never policy inputs)
    mask/<embodiment>            names of that embodiment's demos (robomimic filter keys)
    file attrs: format, task, instruction, split, family, image_size, control_hz, env_args (JSON)

Beside it: ``<out>/stats.json`` (per-dimension mean/std/min/max of the panda actions and proprio; the policy
stores its own normalisation from these samples in its checkpoint) and ``<out>/manifest.json``.
Episodes are recorded at 10 Hz (the policy's action rate); chunks of k future actions are cut at training time
(``models.dataset.PolicyDataset``). Resumable: a demo is written (with ``complete=True``) only after it ran, and
a rerun skips every (embodiment, episode) already present. Runs may fill one dataset in steps (e.g. many Franka
agent episodes, fewer expert episodes of the other embodiments)::

    vivla datagen --out data/sim --episodes 150 --families touch,push --embodiments panda --workers 2
    vivla datagen --out data/sim --episodes 40 --families touch,push --embodiments ur5,allegro_hand --workers 2

``manifest.json`` then lists every run (command, git revision, seed, counts) under ``runs``, oldest first.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from models.provenance import git_revision

FORMAT = "vivla-robomimic-hdf5"
EMBODIMENTS = ("panda", "ur5", "allegro_hand")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, help="dataset directory (created; resumed if it exists)")
    p.add_argument("--episodes", type=int, default=30, help="successful episodes per task and embodiment")
    p.add_argument("--seed", type=int, default=0, help="base seed (layout seeds derive from it)")
    p.add_argument("--tasks", default="seen", help="comma-separated task names, or 'seen' (all seen tasks)")
    p.add_argument("--families", default="touch,push,lift,pick_place", help="task families to include")
    p.add_argument("--embodiments", default="panda,ur5,allegro_hand", help="comma-separated embodiments")
    p.add_argument("--workers", type=int, default=1, help="parallel processes (one task file each)")
    p.add_argument("--image-size", type=int, default=64, help="square image size (the tiny models' 64)")
    p.add_argument("--rate", type=float, default=10.0, help="recording / action rate, Hz")
    p.add_argument(
        "--tasks-per-scene",
        type=int,
        default=3,
        help="tasks recorded in each scene (the same layout with several tasks: only the demo tells which)",
    )
    p.add_argument(
        "--start-noise",
        type=float,
        default=0.15,
        help="rad: start pose = home + a seeded offset of up to this per joint (every embodiment)",
    )
    p.add_argument(
        "--dart-noise",
        type=float,
        default=0.02,
        help="rad: DART-style smooth noise on the executed command (labels stay the expert's)",
    )
    p.add_argument("--dart-fraction", type=float, default=0.5, help="fraction of the episodes recorded with DART noise")
    p.add_argument("--max-scenes", type=int, default=20_000, help="most scene seeds scanned per embodiment")
    p.add_argument("--no-progress", action="store_true", help="no tqdm bar")


#: what ``manifest.json`` keeps of every run that filled the dataset
RUN_KEYS = (
    "command",
    "git_revision",
    "seed",
    "episodes_per_task_embodiment",
    "tasks",
    "embodiments",
    "wall_s",
    "tasks_per_scene",
    "start_noise",
    "dart_noise",
    "dart_fraction",
)


def episode_seed(base: int, embodiment: str, k: int) -> int:
    """Scene seed k of an embodiment: disjoint ranges per embodiment (an expert video of a task never shares the
    agent's layout), all below ``sim_bridge.tasks.EVAL_SEED_MIN`` (training seeds; ``check_seeds``)."""
    return int(base) * 100_000 + EMBODIMENTS.index(embodiment) * 30_000 + int(k)


def plan_scenes(
    tasks: list[str], embodiment: str, episodes: int, base: int, per_scene: int, max_scenes: int = 20_000
) -> dict[str, list[int]]:
    """Scene-major assignment: scan the embodiment's scene seeds; in each scene, record up to ``per_scene`` of the
    wanted tasks that are valid in it as placed (the ones with the fewest episodes so far), until every task has
    ``episodes``. Tasks sharing a scene share the exact layout (``sample_layout`` leaves a scene that already
    holds a task's parts as it is). -> task -> scene seeds."""
    from sim_bridge.experts import supported
    from sim_bridge.tasks import check_seeds, get_task, sample_scene, tasks_in

    want = [t for t in tasks if supported(get_task(t), embodiment)]
    count = {t: 0 for t in want}
    out: dict[str, list[int]] = {t: [] for t in want}
    rng = np.random.default_rng(np.random.SeedSequence([int(base), EMBODIMENTS.index(embodiment), 0xDA7A]))
    wanted = set(want)
    for k in range(max_scenes):
        if all(c >= episodes for c in count.values()):
            break
        seed = episode_seed(base, embodiment, k)
        valid = [t for t in tasks_in(sample_scene(seed), "seen") if t in wanted and count[t] < episodes]
        if not valid:
            continue
        order = sorted(valid, key=lambda t: (count[t], rng.random()))
        for t in order[:per_scene]:
            out[t].append(seed)
            count[t] += 1
    check_seeds([s for v in out.values() for s in v], "train")
    return out


def resolve_tasks(spec: str, families: str) -> list[str]:
    from sim_bridge.tasks import get_task, task_names

    fams = {f.strip() for f in families.split(",") if f.strip()}
    names = task_names("seen") if spec in ("seen", "all", "") else [t.strip() for t in spec.split(",") if t.strip()]
    out = []
    for n in names:
        t = get_task(n)
        if t.split != "seen":
            raise ValueError(
                f"task {n!r} is held out (split={t.split!r}): unseen tasks never enter training data; "
                f"`vivla eval` renders their demos on the fly"
            )
        if t.family in fams:
            out.append(n)
    if not out:
        raise ValueError(f"no seen task left for tasks={spec!r} families={families!r}")
    return out


# ------------------------------------------------------------------------------------------ one task file
def _existing(path: Path) -> dict[str, set[int]]:
    """embodiment -> attempt indices already complete (or tried and failed) in the file."""
    import h5py

    done: dict[str, set[int]] = {}
    if not path.is_file():
        return done
    with h5py.File(path, "r") as h:
        for name in h.get("data", {}):
            a = h["data"][name].attrs
            if bool(a.get("complete", False)):
                done.setdefault(str(a["embodiment"]), set()).add(int(a["attempt"]))
        for emb, lst in json.loads(h.attrs.get("failed_attempts", "{}")).items():
            done.setdefault(emb, set()).update(int(x) for x in lst)
    return done


def _count_success(path: Path) -> dict[str, int]:
    import h5py

    out: dict[str, int] = {}
    if not path.is_file():
        return out
    with h5py.File(path, "r") as h:
        for name in h.get("data", {}):
            a = h["data"][name].attrs
            if bool(a.get("complete", False)) and bool(a.get("success", False)):
                out[str(a["embodiment"])] = out.get(str(a["embodiment"]), 0) + 1
    return out


def write_demo(h, ep, attempt: int, instruction: str, layout_attrs: dict | None = None) -> str:
    data = h.require_group("data")
    idx = int(h.attrs.get("next_demo", 0))
    name = f"demo_{idx}"
    if name in data:  # a half-written demo of a killed run
        del data[name]
    g = data.create_group(name)
    obs = g.create_group("obs")
    kw = dict(compression="lzf", shuffle=True)
    for cam, frames in ep.images.items():
        obs.create_dataset(cam, data=frames, chunks=(1,) + frames.shape[1:], **kw)
    obs.create_dataset("joint_pos", data=ep.joint_pos.astype(np.float32))
    obs.create_dataset("gripper", data=ep.gripper.astype(np.float32))
    obs.create_dataset("tcp", data=ep.tcp.astype(np.float32))
    if ep.actions is not None:
        g.create_dataset("actions", data=ep.actions)
    g.attrs.update(
        {
            "embodiment": ep.embodiment,
            "seed": ep.seed,
            "attempt": attempt,
            "success": bool(ep.success),
            "num_samples": ep.length,
            "task": ep.task,
            "instruction": instruction,
            "dt": ep.dt,
        }
    )
    g.attrs["complete"] = True  # last: a demo without it is ignored and rewritten
    extra = getattr(ep, "object_poses", None)
    if extra is not None:
        obs.create_dataset("object_poses", data=ep.object_poses, **kw)
        obs.create_dataset("tcp_pose", data=ep.tcp_pose.astype(np.float32))
        obs.create_dataset("stage", data=ep.stage.astype(np.int8))
    g.attrs.update(layout_attrs or {})
    h.attrs["next_demo"] = idx + 1
    mask = h.require_group("mask")
    key = ep.embodiment
    names = [n.decode() if isinstance(n, bytes) else str(n) for n in mask[key][()]] if key in mask else []
    if key in mask:
        del mask[key]
    mask.create_dataset(key, data=np.array(names + [name], dtype="S"))
    h.flush()
    return name


def _hash_unit(seed: int, name: str) -> float:
    """A stable number in [0, 1) for (seed, task): which episodes get DART noise."""
    import hashlib

    return int(hashlib.sha1(f"{seed}/{name}".encode()).hexdigest()[:8], 16) / 2**32


def _layout_attrs(sim, ep) -> dict:
    """Per-demo attributes of the scene: its objects (for analysis and wrong-demo pairing; never policy inputs)."""
    from sim_bridge.tasks import tasks_in

    objs = [
        {
            "name": o.spec.name,
            "colour": o.colour,
            "shape": o.spec.shape,
            "kind": o.spec.kind,
            "size": list(o.spec.size),
            "position": list(o.position),
            "yaw": o.yaw,
        }
        for o in sim.layout.objects
    ]
    return {
        "layout": json.dumps(objs),
        "object_names": json.dumps(list(ep.object_names)),
        "scene_tasks": json.dumps(tasks_in(sim.layout, "seen")),
        "template": sim.task.template,
        "family": sim.task.family,
        "start_noise": float(ep.info.get("start_noise", 0.0)),
        "dart_noise": float(ep.info.get("dart_noise", 0.0)),
    }


def generate_task(job: dict, progress=None) -> dict:
    """Fill ``<out>/train/<task>.hdf5`` up to ``episodes`` successful demos per embodiment. Returns counts."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    import h5py

    from sim_bridge.experts import supported
    from sim_bridge.scene import SceneConfig
    from sim_bridge.sim import FrankaSim, SimConfig
    from sim_bridge.tasks import get_task
    from vivla_ros.learning.experts import ExpertFailure, run_expert

    task = get_task(job["task"])
    path = Path(job["out"]) / "train" / f"{task.name}.hdf5"
    path.parent.mkdir(parents=True, exist_ok=True)
    done = _existing(path)
    have = _count_success(path)
    stats = {"task": task.name, "written": 0, "failed": 0, "skipped_unsupported": []}
    with h5py.File(path, "a") as h:
        h.attrs.update(
            {
                "format": FORMAT,
                "task": task.name,
                "instruction": task.instruction,
                "split": task.split,
                "family": task.family,
                "image_size": job["image_size"],
                "control_hz": job["rate"],
                "env_args": json.dumps(
                    {"env_name": "vivla-mujoco", "task": task.name, "sim": "sim_bridge.sim.FrankaSim"}
                ),
            }
        )
        failed = json.loads(h.attrs.get("failed_attempts", "{}"))
        for emb in job["embodiments"]:
            if not supported(task, emb):
                stats["skipped_unsupported"].append(emb)
                if progress is not None:
                    progress(job["episodes"])
                continue
            seeds = job["seeds"].get(emb, [])
            sim = FrankaSim(task, seeds[0] if seeds else 0, SimConfig(scene=SceneConfig(embodiment=emb)))
            n_ok = have.get(emb, 0)
            if progress is not None and n_ok:
                progress(min(n_ok, job["episodes"]))
            for attempt, seed in enumerate(seeds):
                if attempt in done.get(emb, set()):
                    continue
                sim.reset(task, seed)
                dart = job["dart_noise"] if _hash_unit(seed, task.name) < job["dart_fraction"] else 0.0
                try:
                    ep = run_expert(
                        sim,
                        record_hz=job["rate"],
                        image_size=job["image_size"],
                        start_noise=job["start_noise"],
                        dart_noise=dart,
                    )
                    ok = ep.success
                except ExpertFailure as exc:
                    ok, ep = False, None
                    stats.setdefault("errors", []).append(f"{emb} seed {seed}: {exc}")
                if ok:
                    write_demo(h, ep, attempt, task.instruction, _layout_attrs(sim, ep))
                    n_ok += 1
                    stats["written"] += 1
                    if progress is not None:
                        progress(1)
                else:
                    failed.setdefault(emb, []).append(attempt)
                    h.attrs["failed_attempts"] = json.dumps(failed)
                    stats["failed"] += 1
            if n_ok < job["episodes"] and progress is not None:
                progress(job["episodes"] - n_ok)
            sim.close()
    return stats


def _worker(job_queue, result_queue) -> None:
    import queue as q

    while True:
        try:
            job = job_queue.get_nowait()
        except q.Empty:
            return
        try:
            res = generate_task(job, progress=lambda n: result_queue.put(("progress", n)))
            result_queue.put(("done", res))
        except Exception as exc:  # noqa: BLE001 - reported to the parent, which fails the run
            result_queue.put(("error", f"{job['task']}: {type(exc).__name__}: {exc}"))


# ------------------------------------------------------------------------------------------ statistics
def compute_stats(out: Path) -> dict:
    """Per-dimension statistics of the panda actions and proprio of every successful demo in ``out/train``."""
    import h5py

    acts, props, lens = [], [], {}
    for f in sorted((out / "train").glob("*.hdf5")):
        with h5py.File(f, "r") as h:
            for name in h.get("data", {}):
                g = h["data"][name]
                a = g.attrs
                if not (a.get("complete") and a.get("success")):
                    continue
                emb = str(a["embodiment"])
                lens.setdefault(emb, []).append(int(a["num_samples"]))
                if "actions" in g:
                    acts.append(g["actions"][()])
                    props.append(np.concatenate([g["obs/joint_pos"][()], g["obs/gripper"][()][:, None]], 1))

    def summary(x: list[np.ndarray]) -> dict:
        if not x:
            return {}
        a = np.concatenate(x).astype(np.float64)
        return {
            "mean": a.mean(0).tolist(),
            "std": a.std(0).tolist(),
            "min": a.min(0).tolist(),
            "max": a.max(0).tolist(),
            "count": int(a.shape[0]),
        }

    return {
        "actions": summary(acts),
        "proprio": summary(props),
        "action_names": [f"panda_joint{i}" for i in range(1, 8)] + ["panda_finger_joint1"],
        "episode_length": {
            e: {"episodes": len(v), "mean": float(np.mean(v)), "min": int(min(v)), "max": int(max(v))}
            for e, v in lens.items()
        },
    }


# ------------------------------------------------------------------------------------------ main
def main(args) -> int:
    out = Path(args.out)
    try:
        tasks = resolve_tasks(args.tasks, args.families)
    except ValueError as exc:
        print(f"vivla datagen: {exc}", file=sys.stderr)
        return 2
    embs = [e.strip() for e in args.embodiments.split(",") if e.strip()]
    bad = [e for e in embs if e not in EMBODIMENTS]
    if bad or args.episodes < 1 or args.image_size < 16 or args.workers < 1:
        print(
            f"vivla datagen: bad arguments (embodiments {bad} unknown; need episodes >= 1, image-size >= 16, "
            f"workers >= 1)",
            file=sys.stderr,
        )
        return 2
    for name, v, lo, hi in (
        ("start-noise", args.start_noise, 0.0, 0.5),
        ("dart-noise", args.dart_noise, 0.0, 0.1),
        ("dart-fraction", args.dart_fraction, 0.0, 1.0),
    ):
        if not lo <= v <= hi:
            print(f"vivla datagen: --{name} must lie in [{lo}, {hi}], got {v}", file=sys.stderr)
            return 2
    if args.tasks_per_scene < 1 or not 0 <= args.seed < 9_000:
        print(
            f"vivla datagen: need --tasks-per-scene >= 1 (got {args.tasks_per_scene}) and --seed in [0, 9000) "
            f"(got {args.seed}: training seeds stay below the evaluation range)",
            file=sys.stderr,
        )
        return 2
    out.mkdir(parents=True, exist_ok=True)
    assigned = {e: plan_scenes(tasks, e, args.episodes, args.seed, args.tasks_per_scene, args.max_scenes) for e in embs}
    jobs = [
        {
            "task": t,
            "out": str(out),
            "episodes": args.episodes,
            "seed": args.seed,
            "embodiments": embs,
            "seeds": {e: assigned[e].get(t, []) for e in embs},
            "image_size": args.image_size,
            "rate": args.rate,
            "start_noise": args.start_noise,
            "dart_noise": args.dart_noise,
            "dart_fraction": args.dart_fraction,
        }
        for t in tasks
    ]
    total = len(jobs) * len(embs) * args.episodes
    from tqdm import tqdm

    bar = tqdm(total=total, desc="datagen", unit="ep", disable=args.no_progress, dynamic_ncols=True)
    t0 = time.time()
    results, errors = [], []
    if args.workers == 1:
        for job in jobs:
            try:
                results.append(generate_task(job, progress=bar.update))
            except Exception as exc:  # noqa: BLE001
                errors.append(f"{job['task']}: {type(exc).__name__}: {exc}")
    else:
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        jq, rq = ctx.Queue(), ctx.Queue()
        for j in jobs:
            jq.put(j)
        procs = [ctx.Process(target=_worker, args=(jq, rq), daemon=True) for _ in range(min(args.workers, len(jobs)))]
        for p in procs:
            p.start()
        finished = 0
        while finished < len(jobs):
            try:
                kind, val = rq.get(timeout=5.0)
            except Exception:  # noqa: BLE001 - queue.Empty: check the workers are alive
                if not any(p.is_alive() for p in procs):
                    errors.append("workers exited before finishing every task")
                    break
                continue
            if kind == "progress":
                bar.update(val)
            elif kind == "done":
                results.append(val)
                finished += 1
            else:
                errors.append(val)
                finished += 1
        for p in procs:
            p.join(timeout=10)
    bar.close()
    stats = compute_stats(out)
    (out / "stats.json").write_text(json.dumps(stats, indent=1))
    manifest = {
        "format": FORMAT,
        "command": "vivla " + " ".join(sys.argv[1:]) if sys.argv else "vivla datagen",
        "git_revision": git_revision(),
        "seed": args.seed,
        "episodes_per_task_embodiment": args.episodes,
        "tasks": tasks,
        "embodiments": embs,
        "image_size": args.image_size,
        "rate_hz": args.rate,
        "tasks_per_scene": args.tasks_per_scene,
        "start_noise": args.start_noise,
        "dart_noise": args.dart_noise,
        "dart_fraction": args.dart_fraction,
        "results": results,
        "errors": errors,
        "wall_s": round(time.time() - t0, 1),
    }
    # a dataset filled by several runs (e.g. more Franka agent episodes than expert episodes of the other
    # embodiments) keeps every run's command in ``runs``, oldest first
    previous = []
    if (out / "manifest.json").is_file():
        try:
            old = json.loads((out / "manifest.json").read_text())
            previous = old.get("runs") or [{k: old.get(k) for k in RUN_KEYS}]
        except (OSError, ValueError):
            previous = []
    manifest["runs"] = previous + [{k: manifest[k] for k in RUN_KEYS}]
    manifest["embodiments"] = list(dict.fromkeys([e for r in manifest["runs"] for e in (r.get("embodiments") or [])]))
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1))
    print(
        json.dumps(
            {
                "out": str(out),
                "tasks": len(tasks),
                "written": sum(r["written"] for r in results),
                "failed": sum(r["failed"] for r in results),
                "errors": errors,
                "episodes": stats["episode_length"],
                "wall_s": manifest["wall_s"],
            }
        )
    )
    return 1 if errors else 0
