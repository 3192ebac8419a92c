"""``vivla datagen tokens``: demo flows and expert episodes for policy v2, in sim, as pickle-free npz shards.

One *episode* is: a training seed's scene (``sample_scene``), a seen task valid in it, a demo of that task by one
embodiment in ANOTHER training layout (its ``SemanticFlow`` from the learned segmenter, as ``demo_tokens``), and
the privileged expert (``bounds.ExpertPolicy``) doing the task in the agent's scene through the eval rollout loop
(``rollout.run_episode``: validator, Ruckig, 1 kHz sim). Recovery coverage: a seeded start-pose offset and DART
noise (a smooth joint offset added to the executed chunk; the label stays the expert's own chunk).

At every inference point the recorder keeps what the token policy would see (``AgentMemory`` over the agentview
tokens, perceived exactly as at run time) and the labels: the expert chunk in end-effector space relative to the
measured TCP, the stage (the success tracker's step), and per task step the primitive, object slot and goal slot
(slots matched to sim objects by their first-frame 3D positions: training labels only).

Each seed hosts two tasks, so one agent layout comes with different demos and different actions.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from models.tokenpolicy.features import AgentMemory, MemoryConfig, demo_tokens

#: the primitive of a task step (index = class id of the plan head)
PRIMITIVES: tuple[str, ...] = ("none", "touch", "push", "lift", "place")
MAX_STEPS = 3
DATA_VERSION = 1
#: latent-action transitions (``models.lat.flow_lat``), recorded with ``latents=True``: a demo's windows of
#: LAT_DEMO_WINDOW frames (1 s at the demo's 10 fps), at most LAT_DEMO_WINDOWS of them; the agent's next latent
#: action at every sample: its own flow from this sample to the first one LAT_AGENT_WINDOW_S later; object slots
LAT_DEMO_WINDOW, LAT_DEMO_WINDOWS, LAT_AGENT_WINDOW_S, LAT_OBJECTS = 10, 12, 1.0, 6


class AgentFlow:
    """The agent's own semantic flow over its recorded samples (the agentview tokens the memory read, no effector
    masks: tips, object tracks and touches) -> per sample the LAT transition to one window later."""

    def __init__(self):
        from models.perception.flow import FlowBuilder

        self.builder = FlowBuilder(10.0)
        self.times: list[float] = []

    def add(self, tokens, t: float) -> None:
        self.builder.add(tokens, None)
        self.times.append(float(t))

    def transitions(self) -> tuple[np.ndarray, np.ndarray]:
        """-> ctx [N, CTX], mot [N, MOT], one per added sample"""
        from models.lat.flow_lat import forward_transitions

        flow = self.builder.finish()
        t = np.asarray(self.times)
        ends = np.minimum(np.searchsorted(t, t + LAT_AGENT_WINDOW_S - 1e-6, side="left"), len(t) - 1)
        return forward_transitions(flow, np.maximum(ends, np.arange(len(t))), LAT_OBJECTS)

    def label(self, samples: list[dict]) -> None:
        """Add ``lat_ctx`` / ``lat_mot`` to this episode's samples (one per ``add``, in order)."""
        if len(samples) != len(self.times):
            raise ValueError(f"{len(samples)} samples for {len(self.times)} agent frames")
        if not samples:
            return
        ctx, mot = self.transitions()
        for s, c, m in zip(samples, ctx, mot):
            s["lat_ctx"], s["lat_mot"] = c, m


def step_labels(task, slot_names: list[str | None]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per plan slot (MAX_STEPS): primitive id, object slot, goal slot (-1 = none / not in the scene)."""
    from sim_bridge.tasks import Lifted, PlacedOn, PushedTo, Touch

    prim = np.zeros(MAX_STEPS, np.int64)
    obj = np.full(MAX_STEPS, -1, np.int64)
    goal = np.full(MAX_STEPS, -1, np.int64)

    def slot(name):
        return slot_names.index(name) if name in slot_names else -1

    for s, step in enumerate(task.steps[:MAX_STEPS]):
        if isinstance(step, Touch):
            prim[s], obj[s] = 1, slot(step.obj)
        elif isinstance(step, PushedTo):
            prim[s], obj[s], goal[s] = 2, slot(step.obj), slot(step.goal)
        elif isinstance(step, Lifted):
            prim[s], obj[s] = 3, slot(step.obj)
        elif isinstance(step, PlacedOn):
            prim[s], obj[s], goal[s] = 4, slot(step.obj), slot(step.support)
    return prim, obj, goal


def match_slots(memory: AgentMemory, sim) -> list[str | None]:
    """Sim object name of every memory slot (training labels only; at the episode's first frame)."""
    from vivla_ros.learning.rollout import slot_names

    return slot_names(memory, sim)


class _EpisodeRecorder:
    """What both recorders share: the episode's recorded samples, its DART noise on the executed chunk and, with
    ``latents``, the agent's own flow (``AgentFlow``: its next latent action at every sample)."""

    def __init__(self, noise: float, seed: int, latents: bool):
        self.noise, self.seed, self.latents = noise, seed, latents
        self.samples: list[dict] = []
        self.agent_flow = None

    def _begin(self, sim, task) -> None:
        from sim_bridge.experts import DartNoise

        self.sim, self.task = sim, task
        self.dart = DartNoise(7, self.noise, self.seed) if self.noise > 0 else None
        self.slot_names = None
        self.agent_flow = AgentFlow() if self.latents else None

    def _record(self, arrays: dict, kin, tcp: np.ndarray, rows: np.ndarray) -> None:
        """One sample: the memory's ``arrays`` + the label chunk ``rows`` [T, 8 joints] as end-effector targets
        relative to ``tcp`` (and the gripper width), at the tracker's stage."""
        ee = np.array([kin.position(r[:7]) for r in rows]) - tcp[None]
        arrays.update(
            chunk=np.concatenate([ee, 2 * rows[:, 7:8]], axis=1).astype(np.float32),
            stage=np.int64(min(self.sim.tracker.stage, MAX_STEPS)),
        )
        self.samples.append(arrays)

    def _perturbed(self, rows, t: float) -> np.ndarray:
        """The executed chunk ``rows`` [T, 8] with the DART noise at its times (one row per 0.1 s after ``t``)."""
        rows = np.asarray(rows, float).copy()
        for i in range(len(rows)):
            rows[i, :7] += self.dart(t + (i + 1) * 0.1)
        return rows


class Recorder(_EpisodeRecorder):
    """Wraps the expert: records (inputs, labels) at every inference and executes the chunk with DART noise."""

    def __init__(
        self,
        perception,
        expert,
        noise: float,
        seed: int,
        memory_config: MemoryConfig | None = None,
        latents: bool = False,
    ):
        from vivla_ros.core.kinematics import PandaKinematics

        super().__init__(noise, seed, latents)
        self.perception, self.expert = perception, expert
        self.memory_config = memory_config or MemoryConfig()
        self.kin = PandaKinematics()

    def begin_episode(self, sim, task) -> None:
        self._begin(sim, task)
        self.expert.begin_episode(sim, task)
        self.memory = AgentMemory(self.memory_config)

    def _tcp(self, q) -> np.ndarray:
        return self.kin.position(np.asarray(q, float)[:7])

    def observe(self, q, t: float) -> None:
        if self.memory.started:
            self.memory.observe_tcp(self._tcp(q), 2 * float(q[7]), t)

    def predict_chunk(self, demo, obs: dict, instruction=None, demo_key=None):
        q = np.asarray(obs["joint_positions"], float)
        tcp, grip, t = self._tcp(q), 2 * float(q[7]), float(obs["time"])
        tokens = self.perception.tokens(obs["agentview"], obs["depth"], obs["camera"], keep_masks=False)
        if self.agent_flow is not None:
            self.agent_flow.add(tokens, t)
        if not self.memory.started:
            self.memory.start(tokens, tcp, grip, t)
            self.slot_names = match_slots(self.memory, self.sim)
        else:
            self.memory.update(tokens)
            self.memory.observe_tcp(tcp, grip, t)
        pred = self.expert.predict_chunk(demo, obs, instruction, demo_key)
        rows = np.asarray(pred.chunk, float)
        self._record(self.memory.arrays(), self.kin, tcp, rows)
        pred.chunk = self._perturbed(rows, t) if self.dart is not None else rows
        return pred


class ExpertLabeler:
    """The expert's chunk for the sim's *current* state (DAgger relabelling; privileged, training only).

    Touch: press straight down when the tool is already over the object (within ``over_xy`` m), else the expert's
    plan from here (a straight-up retreat first when the tool is low). Push: the expert's receding-horizon push
    while the tool is behind the object on the push line, else a fresh approach. Pick and place: with the object
    in the fingers, lift (if not yet) and place it; with it placed, release and rise; else open, rise and pick it
    again from where it lies (a drop, a missed grasp). Done: rise and hold.
    """

    def __init__(self, sim, task, over_xy: float = 0.015):
        from vivla_ros.learning.bounds import ExpertPolicy

        self.sim, self.task, self.over_xy = sim, task, over_xy
        self.exp = ExpertPolicy()
        self.exp.sim, self.exp.task, self.exp.retries_left, self.exp._push = sim, task, 0, None

    def __call__(self, obs: dict) -> np.ndarray:

        from sim_bridge.experts import Waypoint, _dur
        from sim_bridge.tasks import Lifted, PlacedOn, PushedTo, Touch

        exp, sim = self.exp, self.sim
        q = np.asarray(obs["joint_positions"], float)
        p = exp.kin.position(q[:7])
        now = float(sim.time)
        stage = sim.tracker.stage
        exp._push = None
        if stage >= len(self.task.steps):
            exp._plan_hover(q[:7], p, now)
        else:
            step = self.task.steps[stage]
            cfg = exp.plan_config
            if isinstance(step, PushedTo):
                exp._push = (step.obj, step.goal, min(cfg.push_stop_tol, 0.5 * step.radius))
                rows, _ = exp._push_chunk(obs)
                exp._push = None
                if rows is not None:
                    return np.concatenate([rows[:, :7], np.zeros((len(rows), 1))], axis=1)
            if isinstance(step, (Lifted, PlacedOn)):
                self.exp.set_timeline(self._pick_place(stage, p), q[:7], p, now)
                return self._rows(now)
            over = False
            if isinstance(step, Touch):
                o = sim.object_position(step.obj)
                top = o[2] + sim.layout.get(step.obj).spec.half_height
                over = np.linalg.norm(p[:2] - o[:2]) < self.over_xy and top - cfg.press < p[2] < top + cfg.hover + 0.02
            if over:  # already over it: press, then retreat (the rest of the task is planned after the touch)
                tgt = np.array([o[0], o[1], top - cfg.press])
                dur = _dur(p, tgt, 0.5 * cfg.speed, cfg)
                wps = [
                    Waypoint(tuple(tgt), dur, 0.0, label="touch"),
                    Waypoint((o[0], o[1], top + cfg.hover), cfg.min_duration, 0.0, label="retreat"),
                ]
                self.exp.set_timeline(wps, q[:7], p, now)
            else:
                exp._plan(q[:7], p, from_step=stage, t0=now, retreat=bool(p[2] < 0.06))
        return self._rows(now)

    def _rows(self, now: float) -> np.ndarray:
        """The chunk [k, 8] of the expert's current timeline from ``now``."""
        exp = self.exp
        k = exp.chunking.chunk_size
        ts = now + np.arange(1, k + 1) / exp.chunking.action_rate_hz
        idx = np.clip(np.searchsorted(exp._times, ts - 1e-9, side="left"), 0, len(exp._times) - 1)
        return np.concatenate([exp._q[idx], 0.5 * exp._g[idx, None]], axis=1)

    def _pick_place(self, stage: int, p: np.ndarray) -> list:
        """Tool waypoints that finish a pick-and-place task (Lifted(obj), PlacedOn(obj, support)) from the sim's
        current state (true state: the labeler is privileged). Each phase is recognised from the state, so the
        label of every state continues the same motion: around the object with open fingers -> close and lift;
        above it, open -> down; held -> lift, over the support, lower, release; placed -> release and rise; else
        (a drop, a missed grasp) open, rise and pick it again from where it lies."""
        from sim_bridge.experts import Waypoint, _dur
        from sim_bridge.tasks import Lifted, PlacedOn
        from vivla_ros import constants as C

        sim, cfg, task = self.sim, self.exp.plan_config, self.task
        lift = next(s for s in task.steps if isinstance(s, Lifted))
        place = next(s for s in task.steps if isinstance(s, PlacedOn))
        o, sup = sim.object_position(lift.obj), sim.object_position(place.support)
        hh, sh = sim.object_spec(lift.obj).half_height, sim.object_spec(place.support).half_height
        width = float(sim.gripper_width())
        closed, opened = 0.0, C.GRIPPER_WIDTH_MAX
        dxy = float(np.linalg.norm(o[:2] - p[:2]))
        held = 0.015 < width < 0.05 and dxy < 0.03 and abs(o[2] - p[2]) < 0.04 and sim.robot_touches(lift.obj)
        zs = sup[2] + sh
        z_place = zs + hh + 0.004
        placed = o[2] > sup[2] + 0.5 * sh and float(np.linalg.norm(o[:2] - sup[:2])) < place.xy_tol
        cur = np.asarray(p, float)
        out: list = []

        def go(pt, gripper, speed=cfg.speed, duration=None, label=""):
            nonlocal cur
            pt = np.asarray(pt, float)
            d = duration if duration is not None else _dur(cur, pt, speed, cfg)
            out.append(Waypoint(tuple(map(float, pt)), float(d), float(gripper), None, label))
            cur = pt

        def carry_and_place():
            at = float(np.linalg.norm(cur[:2] - sup[:2])) < 0.01
            if not at:
                go([sup[0], sup[1], max(cur[2], zs + 2 * hh + 0.04)], closed, label=f"over {place.support}")
            if cur[2] > z_place + 0.01:
                go([sup[0], sup[1], z_place], closed, speed=0.4 * cfg.speed, label="lower")
            go(cur, opened, duration=cfg.gripper_pause, label="release")
            go([cur[0], cur[1], zs + hh + cfg.hover], opened, label="retreat")

        def grasp_lift_place(grasp_z):
            go([o[0], o[1], grasp_z], closed, duration=cfg.gripper_pause, label="grasp")
            go([o[0], o[1], o[2] + max(lift.height + 0.04, cfg.hover)], closed, speed=0.5 * cfg.speed, label="lift")
            carry_and_place()

        if stage >= 1 and placed and not held:  # on the support: let go and rise
            go(cur, opened, duration=cfg.gripper_pause, label="release")
            go([cur[0], cur[1], max(cur[2], zs + 2 * hh + cfg.hover)], opened, label="retreat")
            return out
        if held:
            if stage == 0:
                go(
                    [cur[0], cur[1], max(cur[2] + lift.height + 0.03 - (o[2] - hh), cur[2], cfg.hover)],
                    closed,
                    speed=0.5 * cfg.speed,
                    label="lift",
                )
            carry_and_place()
            return out
        grasp_z = o[2] + 0.1 * hh
        if dxy < 0.012 and abs(cur[2] - grasp_z) < 0.015 and width > 0.03:  # around it, fingers open(ing): close
            grasp_lift_place(cur[2])
            return out
        if dxy < 0.012 and grasp_z < cur[2] < o[2] + hh + cfg.hover + 0.02 and width > 0.07:  # above it: down
            go([o[0], o[1], grasp_z], opened, speed=0.5 * cfg.speed, label=f"around {lift.obj}")
            grasp_lift_place(grasp_z)
            return out
        # anything else: open, rise clear of the objects, go above the object, then down, grasp, lift, place
        top = o[2] + hh
        if cur[2] < top + cfg.hover - 0.01:
            go([cur[0], cur[1], top + cfg.hover], opened, label="open, rise")
        go([o[0], o[1], top + cfg.hover], opened, label=f"above {lift.obj}")
        go([o[0], o[1], grasp_z], opened, speed=0.5 * cfg.speed, label=f"around {lift.obj}")
        grasp_lift_place(grasp_z)
        return out


class DaggerRecorder(_EpisodeRecorder):
    """Runs the learned token policy and records its inputs with the expert's label for the same state."""

    def __init__(self, policy, flow, noise: float, seed: int, latents: bool = False):
        super().__init__(noise, seed, latents)
        self.policy, self.flow = policy, flow

    def begin_episode(self, sim, task) -> None:
        self._begin(sim, task)
        self.labeler = ExpertLabeler(sim, task)
        self.policy.reset_episode()

    def observe(self, q, t: float) -> None:
        self.policy.observe(q, t)

    def predict_chunk(self, demo, obs: dict, instruction=None, demo_key=None):
        pred = self.policy.predict_chunk(self.flow, obs, None)
        t = float(obs["time"])
        if self.agent_flow is not None:
            self.agent_flow.add(self.policy.last_tokens, t)
        if self.slot_names is None:
            self.slot_names = match_slots(self.policy.memory, self.sim)
        q = np.asarray(obs["joint_positions"], float)
        self._record(self.policy.memory.arrays(), self.policy.kin, self.policy.kin.position(q[:7]), self.labeler(obs))
        if self.dart is not None:
            pred.chunk = self._perturbed(pred.chunk, t)
        return pred


def _demo_record(task, seed: int, emb: str, perception, latents: bool = False):
    """-> (demo_tokens arrays, SemanticFlow) or None when the scripted expert found no demo. With ``latents`` the
    arrays also hold the demo's latent-action windows (``lat_ctx``, ``lat_mot``, ``lat_mask``)."""
    from models.perception.flow import build_flow
    from vivla_ros.learning.rollout import make_demo

    try:
        frames, _ = make_demo(task, seed, emb, 128, camera_jitter=0.3, lighting_jitter=0.3, max_tries=4)
    except RuntimeError:
        return None
    flow = build_flow(perception, frames, 10.0)
    arrays = demo_tokens(flow)
    if latents:
        from models.lat.flow_lat import window_transitions

        c, m, k = window_transitions(flow, LAT_DEMO_WINDOW, LAT_DEMO_WINDOWS, LAT_OBJECTS)
        arrays.update(lat_ctx=c, lat_mot=m, lat_mask=k)
    return arrays, flow


#: templates of the DAgger rounds by default (the shipped round 1; the labeler also relabels pick-place states)
DAGGER_TEMPLATES = ("touch1", "touch2", "touch3", "push")


def generate_shard(
    index: int,
    n_seeds: int,
    seed0: int,
    out: Path,
    noise: float = 0.05,
    progress: bool = False,
    segmenter: str | None = None,
    policy: str | None = None,
    templates: tuple[str, ...] | None = None,
    latents: bool = False,
) -> dict:
    """Episodes for ``n_seeds`` agent seeds (two tasks each) -> ``out/shard_<index>.npz``; returns its stats.

    ``policy``: a token-policy checkpoint: a DAgger round (the policy acts, the expert labels the states it
    reaches: ``DaggerRecorder``: touch, push and pick-and-place), else the expert acts (``Recorder``).
    ``templates``: the templates to draw the two tasks per scene from (default every template, or
    ``DAGGER_TEMPLATES`` in a DAgger round); a template listed twice is drawn twice as often. ``latents``: also
    record the latent-action transitions of every demo and sample (``AgentFlow``, ``LAT_*``)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    import torch

    from models.perception.tokens import DEFAULT_SEGMENTER, Perception
    from sim_bridge.experts import start_offset, supported
    from sim_bridge.sim import FrankaSim
    from sim_bridge.tasks import TEMPLATES, check_seeds, get_task, sample_scene, tasks_in
    from vivla_ros import constants as C
    from vivla_ros.learning.bounds import ExpertPolicy
    from vivla_ros.learning.rollout import RolloutConfig, run_episode

    torch.set_num_threads(1)
    perception = Perception.load(segmenter or DEFAULT_SEGMENTER)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed0), int(index), 0x70C5]))
    from vivla_ros.core.chunking import ChunkingConfig

    # an inference (a recorded sample) every 0.2 s: twice the eval rate, the same chunks
    cfg = RolloutConfig(image_size=128, depth=True, wrist=False, chunking=ChunkingConfig(replan_fraction=0.25))
    learner = None
    if policy is not None:
        from vivla_ros.core.token_policy import TokenPolicy

        learner = TokenPolicy(policy, segmenter)
        cfg = RolloutConfig(image_size=128, depth=True, wrist=False, max_steps=150)
    sim = None
    samples, episodes, demos = [], [], []
    t0 = time.time()
    seeds = [seed0 + index * 100_000 + k for k in range(n_seeds)]
    check_seeds(seeds, "train")
    for k, agent_seed in enumerate(seeds):
        scene = sample_scene(agent_seed)
        valid = tasks_in(scene, split="seen")
        by_tpl = {tpl: [n for n in valid if get_task(n).template == tpl] for tpl in TEMPLATES}
        if templates is None:  # the shipped shards' draw (kept, so that they regenerate bit for bit)
            tpls = [t for t in (DAGGER_TEMPLATES if learner is not None else TEMPLATES) if by_tpl[t]]
            chosen = [str(t) for t in rng.choice(tpls, size=min(2, len(tpls)), replace=False)]
        else:  # two distinct templates, drawn with the pool's multiplicities
            tpls, chosen = [t for t in templates if by_tpl.get(t)], []
            while tpls and len(chosen) < 2:
                chosen.append(str(tpls[int(rng.integers(len(tpls)))]))
                tpls = [t for t in tpls if t != chosen[-1]]
        for tpl in chosen:
            task = get_task(by_tpl[tpl][int(rng.integers(len(by_tpl[tpl])))])
            embs = [e for e in ("panda", "ur5", "allegro_hand") if supported(task, e)]
            emb = embs[int(rng.integers(len(embs)))]
            rec_demo = _demo_record(task, int(rng.integers(0, 900_000_000)), emb, perception, latents)
            if rec_demo is None:
                continue
            demo, flow = rec_demo
            if sim is None:
                sim = FrankaSim(task, agent_seed)
            start_q = np.asarray(C.Q_HOME) + start_offset(agent_seed * 7 + len(episodes), 7, 0.2)
            if learner is not None:
                rec = DaggerRecorder(
                    learner, flow, noise=float(rng.uniform(0, noise)), seed=int(rng.integers(1 << 30)), latents=latents
                )
            else:
                rec = Recorder(
                    perception,
                    ExpertPolicy(),
                    noise=float(rng.uniform(0, noise)),
                    seed=int(rng.integers(1 << 30)),
                    latents=latents,
                )
            res = run_episode(rec, task, agent_seed, None, None, sim=sim, config=cfg, start_q=start_q)
            if not rec.samples:
                continue
            if rec.agent_flow is not None:
                rec.agent_flow.label(rec.samples)
            prim, obj, goal = step_labels(task, rec.slot_names)
            e = len(episodes)
            for s in rec.samples:
                s["episode"] = np.int64(e)
            samples += rec.samples
            demos.append(demo)
            episodes.append(
                {
                    "task": task.name,
                    "template": task.template,
                    "seed": agent_seed,
                    "embodiment": emb,
                    "success": bool(res.success),
                    "samples": len(rec.samples),
                    "source": "dagger" if learner is not None else "expert",
                    "slot_names": rec.slot_names,
                    "prim": prim,
                    "obj": obj,
                    "goal": goal,
                }
            )
        if progress:
            print(
                f"shard {index}: seed {k + 1}/{n_seeds}, {len(episodes)} episodes, {len(samples)} samples, "
                f"{time.time() - t0:.0f} s",
                file=sys.stderr,
                flush=True,
            )
    arrays = {key: np.stack([s[key] for s in samples]) for key in samples[0]} if samples else {}
    for key in demos[0] if demos else ():
        arrays["demo_" + key] = np.stack([d[key] for d in demos])
    arrays["ep_prim"] = np.stack([e["prim"] for e in episodes])
    arrays["ep_obj"] = np.stack([e["obj"] for e in episodes])
    arrays["ep_goal"] = np.stack([e["goal"] for e in episodes])
    meta = [{k: v for k, v in e.items() if k not in ("prim", "obj", "goal")} for e in episodes]
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    out.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out / f"shard_{index:03d}.npz", **arrays)
    return {
        "shard": index,
        "episodes": len(episodes),
        "samples": len(samples),
        "expert_success": float(np.mean([e["success"] for e in episodes])) if episodes else 0.0,
        "wall_s": round(time.time() - t0, 1),
    }


def load_dataset(root: Path, pattern: str = "shard_*.npz") -> dict:
    """Concatenate the shards under ``root`` (``pattern``: e.g. ``shard_0*.npz``, the expert shards only):
    episode indices are made global."""
    parts = sorted(Path(root).glob(pattern))
    if not parts:
        raise FileNotFoundError(f"no shard_*.npz under {root}")
    out: dict[str, list] = {}
    meta: list = []
    for p in parts:
        with np.load(p, allow_pickle=False) as z:
            off = len(meta)
            m = json.loads(bytes(z["meta"]).decode())
            for k in z.files:
                if k == "meta":
                    continue
                v = z[k]
                if k == "episode":
                    v = v + off
                out.setdefault(k, []).append(v)
            meta += m
    data = {k: np.concatenate(v) for k, v in out.items()}
    data["meta"] = meta
    return data


def _shard_job(args) -> dict:
    index, n_seeds, seed0, out, noise, segmenter, policy, templates, latents = args
    path = Path(out) / f"shard_{index:03d}.npz"
    if path.is_file():  # resumable: a finished shard is kept
        return {"shard": index, "cached": True}
    return generate_shard(
        index,
        n_seeds,
        seed0,
        Path(out),
        noise,
        segmenter=segmenter,
        policy=policy,
        templates=templates,
        latents=latents,
    )


def generate(
    out: Path,
    shards: int,
    seeds_per_shard: int,
    seed: int = 0,
    workers: int = 2,
    noise: float = 0.05,
    progress: bool = True,
    segmenter: str | None = None,
    policy: str | None = None,
    first_shard: int = 0,
    templates: tuple[str, ...] | None = None,
    latents: bool = False,
) -> list[dict]:
    """All shards, ``workers`` processes (spawned: each loads its own MuJoCo / EGL / torch); ``segmenter``: the
    perception checkpoint (default the shipped one); ``latents``: record latent-action transitions too."""
    import multiprocessing as mp
    from dataclasses import asdict

    from tqdm import tqdm

    from models.perception.config import FlowConfig

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    jobs = [
        (
            i,
            seeds_per_shard,
            1000 + 1_000_000 * int(seed) + (500_000_000 if policy else 0),
            str(out),
            noise,
            segmenter,
            policy,
            templates,
            latents,
        )
        for i in range(first_shard, first_shard + shards)
    ]
    stats = []
    ctx = mp.get_context("spawn")
    with ctx.Pool(max(1, workers)) as pool:
        it = pool.imap_unordered(_shard_job, jobs)
        bar = (
            tqdm(
                total=len(jobs),
                desc="datagen tokens",
                unit="shard",
                file=sys.stderr,
                disable=not progress,
            )
            if tqdm
            else None
        )
        for st in it:
            stats.append(st)
            if bar is not None:
                bar.update(1)
                bar.set_postfix_str(f"{sum(s.get('episodes', 0) for s in stats)} episodes")
        if bar is not None:
            bar.close()
    (out / ("manifest.json" if policy is None else f"manifest_dagger_{first_shard}.json")).write_text(
        json.dumps(
            {
                "version": DATA_VERSION,
                "shards": shards,
                "seeds_per_shard": seeds_per_shard,
                "seed": seed,
                "noise": noise,
                "segmenter": str(segmenter or "shipped"),
                "flow_config": asdict(FlowConfig()),  # the settings that turned every demo into its flow
                "templates": list(templates) if templates else None,
                **(
                    {
                        "latents": {
                            "demo_window": LAT_DEMO_WINDOW,
                            "demo_windows": LAT_DEMO_WINDOWS,
                            "agent_window_s": LAT_AGENT_WINDOW_S,
                            "objects": LAT_OBJECTS,
                        }
                    }
                    if latents
                    else {}
                ),
                "stats": sorted(stats, key=lambda s: s["shard"]),
            },
            indent=1,
        )
    )
    return stats
