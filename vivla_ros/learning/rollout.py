"""Closed-loop policy episodes in sim, in lockstep, without DDS (the core of ``vivla eval`` and ``vivla demo``).

One episode runs the same pieces the node stack runs, in one thread and on sim time:

* the sim: :class:`sim_bridge.sim.FrankaSim` (joint impedance control, libfranka limit checks, cameras);
* the policy: ``ViVLAPolicy.predict_chunk(demo, observation, instruction)`` (the policy node's call), with the
  observation the sim node publishes (agentview + wrist images, 9 joint positions);
* the controller core: the chunk goes through ``safety.ChunkValidator`` (joint limits, workspace) into the
  Ruckig :class:`~vivla_ros.core.smoothing.ChunkExecutor` with the ``WorkspaceGuard``, which streams one
  command per 1 ms physics step (``FrankaSim.set_command`` + ``set_gripper``).

Timing follows the policy node's asynchronous chunking (``vivla_ros.core.chunking.ChunkingConfig``): a chunk is
stamped with its observation's sim time and its points lie at (i + 1) / action_rate_hz; the next inference
starts after ``replan_fraction`` of the chunk has run. Lockstep: physics waits while the policy thinks, so the
result does not depend on the host's speed (inference latency is reported separately).

``make_demo(task, seed, embodiment, ...)`` renders an expert demo video with the scripted expert
(``vivla_ros.learning.experts``), optionally with camera / lighting jitter (``sim_bridge.experts.ViewJitter``).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from vivla_ros import constants as C
from vivla_ros.core.chunking import ChunkingConfig
from vivla_ros.core.safety import ChunkValidator, SafetyConfig, WorkspaceGuard
from vivla_ros.core.smoothing import ChunkExecutor, ExecutorConfig

NDOF = len(C.ARM_JOINTS)


@dataclass
class RolloutConfig:
    """How a closed-loop episode runs."""

    #: square camera image size fed to the policy (the tiny models' 64)
    image_size: int = 64
    #: most policy action steps (1 / action_rate_hz each) per episode; None = the task's max_duration_s
    max_steps: int | None = None
    #: stop the episode as soon as the task's success predicate holds
    stop_on_success: bool = True
    #: also give the policy the agentview depth image and the calibrated camera (the token policy's 3D)
    depth: bool = False
    #: render the wrist camera too (the image policy's second view; the token policy reads the agentview only)
    wrist: bool = True
    #: keep the agentview frames (at the action rate) for a video
    record_frames: bool = False
    #: keep the 1 kHz commanded / measured joint traces
    record_traces: bool = False
    #: chunk timing (action rate, chunk size, replan fraction), as the policy node
    chunking: ChunkingConfig = field(default_factory=ChunkingConfig)
    #: Ruckig executor settings, as the controller node (watchdog off in lockstep: inference takes no sim time)
    executor: ExecutorConfig = field(default_factory=lambda: ExecutorConfig(watchdog_timeout_s=0.0))
    #: chunk validation and workspace box, as the controller node
    safety: SafetyConfig = field(default_factory=SafetyConfig)

    def __post_init__(self) -> None:
        if not 16 <= self.image_size <= 640:
            raise ValueError(f"RolloutConfig.image_size must be in [16, 640], got {self.image_size!r}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"RolloutConfig.max_steps must be >= 1 or None, got {self.max_steps!r}")


@dataclass
class EpisodeResult:
    """What one closed-loop episode did."""

    task: str
    seed: int
    success: bool
    #: policy action steps elapsed (sim time x action rate)
    steps: int
    sim_time_s: float
    #: policy calls
    chunks: int
    #: the task the demo shows was done (== success unless the demo shows another task: ``wrong_demo``)
    followed_demo: bool = False
    #: chunks refused by the validator (with the last reason)
    rejected: int = 0
    #: chunks the validator shortened (SafetyConfig.outside_workspace="truncate")
    truncated: int = 0
    last_rejection: str = ""
    #: sim limit error that ended the episode, or None
    sim_error: str | None = None
    #: mean / max wall time of predict_chunk, ms
    latency_ms_mean: float = 0.0
    latency_ms_max: float = 0.0
    #: progress of the task's success steps at the end (0..1)
    progress: float = 0.0
    #: the plan the policy decoded from the demo on its first call, as text (policies that decode one), and
    #: whether it is the demo's task step by step (primitive, object, goal; slots matched to the sim's objects)
    plan_text: str | None = None
    plan_correct: bool | None = None
    #: why each refused chunk was refused: reason -> count
    rejections: dict = field(default_factory=dict)
    #: the sim's success predicate at the end (``SuccessTracker.state``: steps done, the one it waited for)
    stage: dict = field(default_factory=dict)
    #: uint8 [n, S, S, 3] agentview frames at the action rate (record_frames)
    frames: np.ndarray | None = None
    #: [N, 7] commanded / measured arm joints at 1 kHz (record_traces)
    q_commanded: np.ndarray | None = None
    q_measured: np.ndarray | None = None
    wall_s: float = 0.0


def observation(sim, image_size: int, depth: bool = False, wrist: bool = True) -> dict:
    """What the sim node publishes and the policy node hands to ``predict_chunk``; with ``depth`` also the
    agentview depth image (m) and its calibrated camera (``PinholeCamera``: CameraInfo K + the latched pose);
    without ``wrist`` no wrist image (a policy that reads only the agentview; rendering does not touch the state)."""
    st = sim.state()
    out = {
        "agentview": sim.render("agentview", image_size, image_size),
        "joint_positions": st.q.copy(),
        "time": float(sim.time),
    }  # [9]: 7 arm + 2 fingers
    if wrist:
        out["wrist"] = sim.render("wrist", image_size, image_size)
    if depth:
        from models.perception.camera import PinholeCamera

        out["depth"] = sim.render_depth("agentview", image_size, image_size)
        out["camera"] = PinholeCamera.from_fovy(
            sim.camera_fovy("agentview"), image_size, image_size, sim.camera_pose("agentview")
        )
    return out


def run_episode(
    policy,
    task,
    seed: int,
    demo_frames: np.ndarray | None,
    instruction: str | None,
    sim=None,
    config: RolloutConfig | None = None,
    demo_key: str | None = None,
    demo_task=None,
    start_q=None,
) -> EpisodeResult:
    """One episode of ``policy`` on ``task`` (name or TaskSpec) in the layout of ``seed``.

    ``demo_frames``: uint8 [T, H, W, 3] expert video or None (instruction only); ``instruction``: text or None.
    ``sim``: a FrankaSim to reuse (it is reset), else one is built.
    ``demo_task``: the task the demo shows when it is not ``task`` (the ``wrong_demo`` condition; it must be valid
    in the same layout): a second tracker follows it (``EpisodeResult.followed_demo``) and the episode also ends
    once it is done. ``start_q``: the arm's 7 start joints (default home).
    A policy with a ``begin_episode(sim, task)`` method (the privileged ``bounds.ExpertPolicy``) is told the
    task the demo shows (else ``task``) after the reset. A policy with ``reset_episode()`` is told a new episode
    starts (nothing else); one with ``observe(joint_positions, time)`` gets the measured joints at every action
    step (as the policy node gets joint states between its inferences).
    """
    from sim_bridge.sim import FrankaSim
    from sim_bridge.tasks import SuccessTracker, get_task
    from vivla_ros.core.kinematics import PandaKinematics

    cfg = config or RolloutConfig()
    spec = get_task(task) if isinstance(task, str) else task
    shown = spec if demo_task is None else (get_task(demo_task) if isinstance(demo_task, str) else demo_task)
    t_wall = time.perf_counter()
    if sim is None:
        sim = FrankaSim(spec, seed)
    sim.reset(spec, seed, start_q=start_q)
    follow = SuccessTracker(shown) if shown is not spec else None
    if follow is not None:
        missing = [o.name for o in shown.objects if not sim.layout.has(o.name)]
        if missing:
            raise ValueError(
                f"demo task {shown.name!r} is not valid in the layout of {spec.name!r} seed {seed}: no {missing}"
            )
    if hasattr(policy, "begin_episode"):
        policy.begin_episode(sim, shown)
    if hasattr(policy, "reset_episode"):
        policy.reset_episode()
    observe = getattr(policy, "observe", None)
    kin, guard_kin = PandaKinematics(), PandaKinematics()
    validator = ChunkValidator(cfg.safety, kin)
    ex = ChunkExecutor(cfg.executor, guard=WorkspaceGuard(guard_kin, cfg.safety, cfg.executor.safety_factor))
    st = sim.state()
    ex.reset(st.q[:NDOF], sim.time, gripper_width=st.gripper_width)
    ch = cfg.chunking
    rate = ch.action_rate_hz
    step_ticks = int(round(1.0 / (rate * C.CONTROL_PERIOD_S)))
    replan_ticks = max(1, int(round(ch.replan_fraction * ch.chunk_size * step_ticks)))
    max_steps = cfg.max_steps or int(math.ceil(spec.max_duration_s * rate))
    total_ticks = max_steps * step_ticks
    frames, qc, qm, lat = [], [], [], []
    first_plan = None
    reasons: dict[str, int] = {}
    n_chunks = rejected = truncated = 0
    last_rej = ""
    tick = 0
    success = False
    while tick < total_ticks:
        if observe is not None and tick % step_ticks == 0:
            observe(sim.state().q, float(sim.time))
        if tick % replan_ticks == 0:
            obs = observation(sim, cfg.image_size, cfg.depth, cfg.wrist)
            if cfg.record_frames:
                frames.append(obs["agentview"])
            pred = policy.predict_chunk(demo_frames, obs, instruction, demo_key=demo_key)
            lat.append(pred.latency_ms)
            if first_plan is None and getattr(pred, "plan", None) is not None:
                first_plan = (list(pred.plan), getattr(policy, "memory", None))
            n_chunks += 1
            chunk = np.asarray(pred.chunk, np.float64)[: ch.chunk_size]  # [k, 8]: 7 joints + finger position
            v = validator.validate(
                C.CHUNK_JOINTS,
                ch.point_times(len(chunk)),
                chunk.tolist(),
                stamp=sim.time,
                chunk_id=n_chunks,
                source="policy",
            )
            if v.ok:
                truncated += v.truncated > 0
                ex.set_chunk(v.chunk, sim.time)
            else:
                rejected += 1
                last_rej = v.reason
                key = v.reason.split(" m ")[0].split("=")[0]
                reasons[key] = reasons.get(key, 0) + 1
                ex.note_rejection(v.reason)
        elif cfg.record_frames and tick % step_ticks == 0:
            frames.append(sim.render("agentview", cfg.image_size, cfg.image_size))
        q, dq = ex.update(sim.time)
        sim.set_command(q, dq)
        sim.set_gripper(ex.gripper_width)
        sim.step(1)
        tick += 1
        if cfg.record_traces:
            qc.append(q)
            qm.append(sim.data.qpos[:NDOF].copy())
        if sim.error:
            break
        if follow is not None and tick % sim.config.success_period_steps == 0:
            follow.update(sim)
        if sim.tracker.success or (follow is not None and follow.success):
            success = success or sim.tracker.success
            if cfg.stop_on_success:
                break
    success = success or bool(sim.task_success())
    followed = bool(follow.update(sim)) if follow is not None else success
    lat_a = np.asarray(lat) if lat else np.zeros(1)
    plan_text = plan_ok = None
    if first_plan is not None:
        steps, memory = first_plan
        plan_text = " -> ".join(getattr(st, "text", str(st)) for st in steps) or "(nothing)"
        plan_ok = plan_correct(steps, memory, sim, shown)
    return EpisodeResult(
        task=spec.name,
        seed=int(seed),
        success=success,
        followed_demo=followed,
        steps=int(math.ceil(tick / step_ticks)),
        sim_time_s=tick * C.CONTROL_PERIOD_S,
        chunks=n_chunks,
        rejected=rejected,
        truncated=truncated,
        last_rejection=last_rej,
        sim_error=sim.error,
        latency_ms_mean=float(lat_a.mean()),
        latency_ms_max=float(lat_a.max()),
        progress=float(sim.tracker.progress()),
        plan_text=plan_text,
        plan_correct=plan_ok,
        rejections=reasons,
        stage=sim.tracker.state(),
        frames=np.stack(frames) if frames else None,
        q_commanded=np.asarray(qc) if qc else None,
        q_measured=np.asarray(qm) if qm else None,
        wall_s=time.perf_counter() - t_wall,
    )


def slot_names(memory, sim, gate: float = 0.05) -> list[str | None]:
    """The sim object name of every slot of a policy's ``AgentMemory`` (Hungarian on the slots' first-frame
    positions vs the layout's, solid vs flat kept apart, gated at ``gate`` m): ground truth for training labels
    and for scoring, never a policy input."""
    from models.perception.hungarian import linear_sum_assignment

    names = [o.spec.name for o in sim.layout.objects]
    pos = np.array([sim.layout.get(n).position for n in names], float)
    out: list[str | None] = [None] * len(memory.p0)
    if not memory.n:
        return out
    cost = np.linalg.norm(memory.p0[: memory.n, None, :2] - pos[None, :, :2], axis=2)
    solid = np.array([sim.layout.get(n).spec.kind == "object" for n in names])
    cost = np.where(memory.solid[: memory.n, None] == solid[None], cost, 1e3)
    for r, c in zip(*linear_sum_assignment(cost)):
        if cost[r, c] < gate:
            out[int(r)] = names[c]
    return out


def plan_correct(steps, memory, sim, task) -> bool | None:
    """Whether a decoded plan (``PlanStep`` s over the policy's scene slots) is ``task``, step by step: the
    primitive of every step, its object and its goal (slots matched to the sim's objects by their first-frame 3D
    positions: ground truth for scoring only). None when the policy keeps no slots."""
    from sim_bridge.tasks import Lifted, PlacedOn, PushedTo, Touch

    if memory is None or not getattr(memory, "started", False):
        return None
    names = slot_names(memory, sim)
    slot_name = {i: n for i, n in enumerate(names) if n is not None}
    want = []
    for st in task.steps:
        if isinstance(st, Touch):
            want.append(("touch", st.obj, None))
        elif isinstance(st, PushedTo):
            want.append(("push", st.obj, st.goal))
        elif isinstance(st, Lifted):
            want.append(("lift", st.obj, None))
        elif isinstance(st, PlacedOn):
            want.append(("place", st.obj, st.support))
    got = [
        (st.primitive, slot_name.get(st.object_slot), None if st.goal_slot < 0 else slot_name.get(st.goal_slot))
        for st in steps
    ]
    return got == want


# ------------------------------------------------------------------------------------------ demos
_DEMO_SIMS: dict[str, object] = {}


def make_demo(
    task,
    seed: int,
    embodiment: str = "panda",
    image_size: int = 64,
    camera_jitter: float = 0.0,
    lighting_jitter: float = 0.0,
    sim=None,
    max_tries: int = 5,
):
    """An expert demo video of ``task`` by ``embodiment`` in the layout of ``seed`` (retrying the next seeds if
    the scripted expert fails) -> (frames uint8 [T, S, S, 3], ExpertEpisode)."""
    from sim_bridge.experts import ViewJitter
    from sim_bridge.scene import SceneConfig
    from sim_bridge.sim import FrankaSim, SimConfig
    from sim_bridge.tasks import get_task
    from vivla_ros.learning.experts import ExpertFailure, run_expert

    spec = get_task(task) if isinstance(task, str) else task
    if sim is None:
        sim = _DEMO_SIMS.get(embodiment)
        if sim is None:
            sim = FrankaSim(spec, seed, SimConfig(scene=SceneConfig(embodiment=embodiment)))
            _DEMO_SIMS[embodiment] = sim
    last = ""
    for k in range(max_tries):
        s = seed + 7919 * k
        sim.reset(spec, s)
        try:
            with ViewJitter(sim, camera_jitter, lighting_jitter, seed=s):
                ep = run_expert(sim, image_size=image_size, cameras=("agentview",))
        except ExpertFailure as exc:
            last = str(exc)
            continue
        if ep.success:
            return ep.images["agentview"], ep
        last = "expert episode did not solve the task"
    raise RuntimeError(f"no successful {embodiment} expert demo of {spec.name} near seed {seed}: {last}")


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a binomial proportion."""
    if n <= 0:
        return (0.0, 1.0)
    p = successes / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, centre - half), min(1.0, centre + half))
