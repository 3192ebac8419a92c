"""Transitions for the flow LAT (``models.lat.flow_lat``): the same task step shown by every embodiment.

For each (task, layout seed) the scripted expert of every embodiment (panda, ur5, allegro_hand) does the task in
the same layout; the shipped segmenter turns each video into a ``SemanticFlow`` and every task step becomes a
transition from the frame where the step begins to the frame where the success tracker sees it done. The tracker's
stage and the layout seed are labels of the measurement (which transitions show the same step), never model inputs:
the model sees the flow only.

Cached as one npz per (layouts, first seed, tasks, flow settings, segmenter weights) under ``cache``, so the
bench's A3C / no-A3C runs reuse it and a changed flow or segmenter builds it again.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
from pathlib import Path

import numpy as np

#: the demo embodiments, in embodiment-id order
EMBODIMENTS = ("panda", "ur5", "allegro_hand")
#: templates every embodiment can show (the UR5 and the hand have no gripper)
TEMPLATES = ("touch1", "touch2", "touch3", "push")
#: layout seeds start here (training range: below sim_bridge.tasks.EVAL_SEED_MIN; apart from the token datagen's)
SEED0 = 3_000_000


def _tasks(n: int, seed: int) -> list[str]:
    from sim_bridge.tasks import task_names

    names = sorted(t for tpl in TEMPLATES for t in task_names(split="seen", template=tpl))
    rng = np.random.default_rng(seed)
    return [str(t) for t in rng.choice(names, size=n, replace=len(names) < n)]


_WORKER: dict = {}


def _job(args) -> list[dict]:
    task, seed, n_objects = args
    os.environ.setdefault("MUJOCO_GL", "egl")
    import torch

    from models.lat.flow_lat import transition_arrays
    from models.perception.flow import build_flow
    from models.perception.tokens import DEFAULT_SEGMENTER, Perception
    from vivla_ros.learning.rollout import make_demo

    torch.set_num_threads(1)
    if "perception" not in _WORKER:  # one segmenter per worker process
        _WORKER["perception"] = Perception.load(DEFAULT_SEGMENTER)
    perception = _WORKER["perception"]
    out = []
    for e, emb in enumerate(EMBODIMENTS):
        try:
            frames, ep = make_demo(task, seed, emb, 128)
        except RuntimeError:
            continue
        flow = build_flow(perception, frames, 1.0 / ep.dt)
        stage = np.asarray(ep.stage, int)
        ends = [int(np.argmax(stage >= k)) for k in range(1, int(stage.max()) + 1)]  # frame each step is seen done
        start = 0
        for k, b in enumerate(ends):
            if b > start:
                ctx, mot = transition_arrays(flow, start, b, n_objects)
                out.append({"ctx": ctx, "mot": mot, "emb": e, "key": f"{task}|{ep.seed}|{k}", "seed": int(seed)})
            start = b
    return out


def build_transitions(
    layouts: int,
    seed: int = 0,
    n_objects: int = 6,
    workers: int = 2,
    cache: Path | None = Path("data/flow_lat"),
    progress: bool = True,
) -> dict[str, np.ndarray]:
    """-> {"ctx" [M, CTX], "mot" [M, MOT], "emb" [M], "key" [M] str, "layout" [M] (layout index)}"""
    from dataclasses import asdict

    from models.perception.config import FlowConfig
    from models.perception.tokens import DEFAULT_SEGMENTER

    tasks = _tasks(layouts, seed)
    # the cache is keyed by what made the transitions too: the flow settings and the segmenter's weights
    seg = hashlib.sha1((Path(DEFAULT_SEGMENTER) / "model.safetensors").read_bytes()).hexdigest()[:10]
    key = [layouts, seed, n_objects, tasks, asdict(FlowConfig()), seg]
    tag = hashlib.sha1(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()[:10]
    path = Path(cache) / f"transitions_{tag}.npz" if cache is not None else None
    if path is not None and path.is_file():
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    import multiprocessing as mp

    from tqdm import tqdm

    jobs = [(t, SEED0 + 1000 * seed + i, n_objects) for i, t in enumerate(tasks)]
    rows: list[dict] = []
    layout_of = {j[1]: i for i, j in enumerate(jobs)}
    with mp.get_context("spawn").Pool(max(1, workers)) as pool:
        it = pool.imap_unordered(_job, jobs)
        bar = (
            tqdm(
                it,
                total=len(jobs),
                desc="flow LAT demos",
                unit="layout",
                file=sys.stderr,
                disable=not progress,
            )
            if tqdm
            else it
        )
        for r in bar:
            rows += r
    rows.sort(key=lambda r: (layout_of[r["seed"]], r["key"], r["emb"]))
    data = {
        "ctx": np.stack([r["ctx"] for r in rows]),
        "mot": np.stack([r["mot"] for r in rows]),
        "emb": np.array([r["emb"] for r in rows], np.int64),
        "key": np.array([r["key"] for r in rows]),
        "layout": np.array([layout_of[r["seed"]] for r in rows], np.int64),
    }
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(path, **data)
    return data
