"""Scripted experts in sim, for every embodiment, with the deployment kinematics and smoothing (ROS-free).

``run_expert(sim)`` plans the task (``sim_bridge.experts.plan_task``: Cartesian waypoints from the layout),
resolves each straight segment into points every ``ik_dt`` s and streams them through the controller's Ruckig
core (:class:`vivla_ros.core.smoothing.ChunkExecutor`, one chunk per segment, preempting from the commanded
state) at 1 kHz into :class:`sim_bridge.sim.FrankaSim`, while recording observations at ``record_hz``:

* ``panda``: Pinocchio IK of ``vivla_ros.core.kinematics.PandaKinematics`` (the controller's), commands through
  ``FrankaSim.set_command`` (the sim's libfranka limit checks apply: an expert that trips one fails);
* ``ur5``: Pinocchio DLS IK on the UR5 URDF (``sim_bridge.experts.ArmIK``), the same ChunkExecutor with the
  UR5's 6 joints (+ one idle padding joint) and its URDF limits, position targets into the sim;
* ``allegro_hand``: a floating hand (stand-in for a human): the ChunkExecutor smooths the Cartesian fingertip
  path (x, y, z + 4 idle padding channels), the mocap body follows it.

Recorded per step (``record_hz``; obs at t, command at t): agentview (+ wrist for the panda) images, joint
positions, finger position, tool point, and for the panda the commanded 8-d action (7 joint targets + finger
position = half the gripper width, the ``/vivla/action_chunk`` convention). ``ExpertEpisode.actions`` pairs
the observation at t with the command at t + 1/record_hz.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from sim_bridge.experts import ArmIK, DartNoise, PlanConfig, Waypoint, densify, plan_task, replannable, start_offset
from sim_bridge.robots import urdf_path
from vivla_ros import constants as C
from vivla_ros.core.smoothing import Chunk, ChunkExecutor, ExecutorConfig, State

NDOF = len(C.ARM_JOINTS)
UR5_HOME: tuple[float, ...] = (0.0, -1.57, 1.57, -1.57, -1.57, 0.0)
#: the Allegro fingertip body that serves as the hand's tool point
HAND_TIP_BODY = "link_7.0_tip"


class ExpertFailure(RuntimeError):
    """The scripted expert could not plan or execute its task (IK failure, sim limit error)."""


@dataclass
class ExpertEpisode:
    """A recorded expert episode (arrays over the recorded steps T)."""

    task: str
    seed: int
    embodiment: str
    success: bool
    #: camera name -> uint8 [T, H, W, 3]
    images: dict[str, np.ndarray]
    #: [T, n] measured joint positions (panda: the 7 arm joints)
    joint_pos: np.ndarray
    #: [T] measured finger position (half the gripper width), m; zeros without a gripper
    gripper: np.ndarray
    #: [T, 3] tool point in the table frame, m
    tcp: np.ndarray
    #: [T, 8] command at the time of each observation (panda); None otherwise
    commands: np.ndarray | None
    #: s between recorded steps
    dt: float
    #: sim step at which the task was first solved (None if never)
    success_step: int | None = None
    #: names of the scene's objects and targets (the order of ``object_poses``)
    object_names: tuple[str, ...] = ()
    #: [T, N, 7] object poses (position m + quaternion wxyz, table frame): supervision / analysis only
    object_poses: np.ndarray | None = None
    #: [T, 7] tool-point pose (position m + quaternion wxyz)
    tcp_pose: np.ndarray | None = None
    #: [T] the success tracker's stage (task steps done) at each recorded step
    stage: np.ndarray | None = None
    info: dict = field(default_factory=dict)

    @property
    def length(self) -> int:
        return int(self.joint_pos.shape[0])

    @property
    def actions(self) -> np.ndarray | None:
        """[T, 8]: action for observation t = the command at t + dt (the last one repeats)."""
        if self.commands is None:
            return None
        return np.concatenate([self.commands[1:], self.commands[-1:]], axis=0).astype(np.float32)


# ------------------------------------------------------------------------------------------ drivers
class _Driver:
    """One embodiment: tool point <-> Ruckig state, segment -> chunk, command -> sim."""

    embodiment = ""

    def __init__(self, sim, ik_dt: float):
        self.sim = sim
        self.ik_dt = ik_dt
        self.executor: ChunkExecutor

    def tool_point_cmd(self) -> np.ndarray:  # (3,) tool point of the commanded state
        raise NotImplementedError

    def tool_point(self) -> np.ndarray:  # (3,) measured tool point
        raise NotImplementedError

    def tool_quat(self) -> np.ndarray:  # (4,) measured tool orientation, wxyz
        raise NotImplementedError

    def segment_chunk(self, wp: Waypoint, now: float, chunk_id: int) -> Chunk:
        raise NotImplementedError

    def apply(self, q: np.ndarray, dq: np.ndarray) -> None:
        raise NotImplementedError

    def joint_pos(self) -> np.ndarray:
        return self.sim.state().q.copy()

    def finger(self) -> float:
        return 0.0

    def command(self) -> np.ndarray | None:
        return None


class PandaDriver(_Driver):
    embodiment = "panda"

    def __init__(
        self,
        sim,
        ik_dt: float,
        kinematics=None,
        executor_config: ExecutorConfig | None = None,
        start: np.ndarray | None = None,
    ):
        super().__init__(sim, ik_dt)
        from vivla_ros.core.kinematics import PandaKinematics

        self.kin = kinematics or PandaKinematics()
        self.rot = self.kin.fk(C.Q_HOME).rotation.copy()  # fingers down, as at home
        if start is not None:  # a randomised start pose: the sim is reset there (same scene)
            q0 = np.clip(np.asarray(C.Q_HOME) + start, np.asarray(C.Q_MIN) + 0.05, np.asarray(C.Q_MAX) - 0.05)
            sim.reset(sim.task, sim.seed, layout=sim.layout, start_q=q0)
        st = sim.state()
        self.executor = ChunkExecutor(executor_config or ExecutorConfig(watchdog_timeout_s=0.0))
        self.executor.reset(st.q[:NDOF], sim.time, gripper_width=st.gripper_width)

    def tool_point_cmd(self) -> np.ndarray:
        return self.kin.position(self.executor.q)

    def tool_point(self) -> np.ndarray:
        return self.sim.tcp_position()

    def tool_quat(self) -> np.ndarray:
        return _mat_quat(self.sim.data.site_xmat[self.sim._tcp_site])

    def segment_chunk(self, wp: Waypoint, now: float, chunk_id: int) -> Chunk:
        import pinocchio as pin

        times, pts = densify(self.tool_point_cmd(), wp.pos, wp.duration, self.ik_dt)
        q = self.executor.q.copy()
        qs = np.zeros((len(times), NDOF))
        for i, p in enumerate(pts):
            res = self.kin.ik(pin.SE3(self.rot, p), q_seed=q)
            if not res.success:
                raise ExpertFailure(f"panda IK failed at {np.round(p, 3).tolist()} ({wp.label}): {res.reason}")
            q = res.q
            qs[i] = q
        return Chunk(
            stamp=now,
            times=times,
            positions=qs,
            gripper=np.full(len(times), wp.gripper),
            source="expert",
            chunk_id=chunk_id,
        )

    def apply(self, q, dq) -> None:
        self.sim.set_command(q, dq)
        self.sim.set_gripper(self.executor.gripper_width)

    def joint_pos(self) -> np.ndarray:
        return self.sim.state().q[:NDOF].copy()

    def finger(self) -> float:
        return 0.5 * self.sim.gripper_width()

    def command(self) -> np.ndarray:
        return np.concatenate([self.executor.q, [0.5 * self.executor.gripper_width]])


class UR5Driver(_Driver):
    embodiment = "ur5"

    def __init__(self, sim, ik_dt: float, start: np.ndarray | None = None):
        super().__init__(sim, ik_dt)
        self.ik = ArmIK(str(urdf_path("ur5")), "tool0")
        if tuple(self.ik.joint_names) != tuple(sim.joint_names):
            raise ExpertFailure(f"UR5 joint order differs: URDF {self.ik.joint_names} vs sim {sim.joint_names}")
        self.n = self.ik.nq
        self.rot = self.ik.fk(np.array(UR5_HOME))[1]  # tool orientation of home, kept along the plan
        home = np.array(UR5_HOME) + (0.0 if start is None else np.asarray(start)[: self.n])
        sim.set_joint_positions(home)
        pad = NDOF - self.n
        cfg = ExecutorConfig(
            watchdog_timeout_s=0.0,
            q_min=tuple(self.ik.q_min) + (-1.0,) * pad,
            q_max=tuple(self.ik.q_max) + (1.0,) * pad,
        )
        self.executor = ChunkExecutor(cfg)
        self.executor.reset(np.concatenate([home, np.zeros(pad)]), sim.time)

    def tool_point_cmd(self) -> np.ndarray:
        return self.ik.fk(self.executor.q[: self.n])[0]

    def tool_point(self) -> np.ndarray:
        return self.ik.fk(self.sim.state().q)[0]

    def tool_quat(self) -> np.ndarray:
        return _mat_quat(self.ik.fk(self.sim.state().q)[1])

    def segment_chunk(self, wp: Waypoint, now: float, chunk_id: int) -> Chunk:
        times, pts = densify(self.tool_point_cmd(), wp.pos, wp.duration, self.ik_dt)
        q = self.executor.q[: self.n].copy()
        qs = np.zeros((len(times), NDOF))
        for i, p in enumerate(pts):
            q, ok = self.ik.solve(p, self.rot, q)
            if not ok:
                raise ExpertFailure(f"ur5 IK failed at {np.round(p, 3).tolist()} ({wp.label})")
            qs[i, : self.n] = q
        return Chunk(stamp=now, times=times, positions=qs, source="expert", chunk_id=chunk_id)

    def apply(self, q, dq) -> None:
        self.sim.set_joint_targets(q[: self.n])


class HandDriver(_Driver):
    embodiment = "allegro_hand"

    def __init__(self, sim, ik_dt: float, start: np.ndarray | None = None):
        super().__init__(sim, ik_dt)
        import mujoco

        self._mj = mujoco
        m, d = sim.model, sim.data
        if start is not None:  # offsets of the arms' joints (rad) become up to 0.4 x as many metres of hand position
            sim.set_mocap_pose(d.mocap_pos[0] + 0.4 * np.asarray(start)[:3])
            mujoco.mj_forward(m, d)
        self.tip = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, HAND_TIP_BODY)
        if self.tip < 0:
            raise ExpertFailure(f"allegro scene has no body {HAND_TIP_BODY!r}")
        self.offset = d.xpos[self.tip] - d.mocap_pos[0]  # tool point relative to the mocap body (fixed yaw)
        cfg = ExecutorConfig(watchdog_timeout_s=0.0, q_min=(-2.0,) * NDOF, q_max=(2.0,) * NDOF)
        self.executor = ChunkExecutor(cfg)
        self.executor.reset(np.concatenate([d.xpos[self.tip], np.zeros(NDOF - 3)]), sim.time)

    def tool_point_cmd(self) -> np.ndarray:
        return self.executor.q[:3].copy()

    def tool_point(self) -> np.ndarray:
        return self.sim.data.xpos[self.tip].copy()

    def tool_quat(self) -> np.ndarray:
        return self.sim.data.xquat[self.tip].copy()

    def segment_chunk(self, wp: Waypoint, now: float, chunk_id: int) -> Chunk:
        times, pts = densify(self.tool_point_cmd(), wp.pos, wp.duration, self.ik_dt)
        qs = np.zeros((len(times), NDOF))
        qs[:, :3] = pts
        return Chunk(stamp=now, times=times, positions=qs, source="expert", chunk_id=chunk_id)

    def set_yaw(self, yaw: float) -> None:
        """Turn the hand about the vertical (before the episode): a push leads with the flat of the fingers."""
        mj, d = self._mj, self.sim.data
        if not hasattr(self, "_quat0"):
            self._quat0 = d.mocap_quat[0].copy()
        qz = np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
        quat = np.zeros(4)
        mj.mju_mulQuat(quat, qz, self._quat0)
        self.sim.set_mocap_pose(d.mocap_pos[0].copy(), quat)
        mj.mj_forward(self.sim.model, d)
        self.offset = d.xpos[self.tip] - d.mocap_pos[0]
        self.executor.reset(np.concatenate([d.xpos[self.tip], np.zeros(NDOF - 3)]), self.sim.time)

    def apply(self, q, dq) -> None:
        self.sim.set_mocap_pose(q[:3] - self.offset)


def _mat_quat(mat) -> np.ndarray:
    import mujoco

    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.asarray(mat, float).reshape(-1))
    return q


def make_driver(sim, ik_dt: float = 0.05, start: np.ndarray | None = None) -> _Driver:
    """The embodiment's driver; ``start``: a start-pose offset (``sim_bridge.experts.start_offset``, 7 values)."""
    return {"panda": PandaDriver, "ur5": UR5Driver, "allegro_hand": HandDriver}[sim.embodiment](sim, ik_dt, start=start)


# ------------------------------------------------------------------------------------------ runner
def run_expert(
    sim,
    record_hz: float = 10.0,
    image_size: int = 64,
    cameras: tuple[str, ...] | None = None,
    plan_config: PlanConfig | None = None,
    tail_s: float = 0.4,
    ik_dt: float = 0.05,
    record: bool = True,
    driver: _Driver | None = None,
    retries: int = 2,
    start_noise: float = 0.0,
    dart_noise: float = 0.0,
    noise_seed: int | None = None,
    on_record: Callable[[Any, "_Driver"], None] | None = None,
) -> ExpertEpisode:
    """Run the scripted expert on ``sim`` (already ``reset`` to the task and seed) and record it.

    Raises :class:`ExpertFailure` when planning/IK fails or the sim reports a limit error; an episode that runs
    but does not solve the task comes back with ``success=False``. Touch/push steps that did not succeed are
    planned again from the live object positions up to ``retries`` times (a closed-loop expert).

    Recovery data: ``start_noise`` (rad) starts the embodiment at home + a seeded offset of up to that much per
    joint (``sim_bridge.experts.start_offset``); ``dart_noise`` (rad; x 0.4 m for the hand) adds a smooth
    :class:`~sim_bridge.experts.DartNoise` to every executed command while the recorded label stays the expert's
    own command, so the data holds states off the expert's path with the command that leads back to it.
    ``noise_seed`` (default: the sim's seed) seeds both. ``on_record(sim, driver)`` runs at every recorded step
    (after the frame is rendered), e.g. to render depth and segmentation or read contacts for a bench.
    """
    nseed = int(sim.seed if noise_seed is None else noise_seed)
    if driver is None:
        driver = make_driver(sim, ik_dt, start=start_offset(nseed, NDOF, start_noise) if start_noise > 0 else None)
    dart = (
        DartNoise(NDOF, dart_noise * (0.4 if isinstance(driver, HandDriver) else 1.0), nseed)
        if dart_noise > 0
        else None
    )
    ex = driver.executor
    if cameras is None:
        cameras = ("agentview", "wrist") if sim.embodiment == "panda" else ("agentview",)
    period = int(round(1.0 / (record_hz * C.CONTROL_PERIOD_S)))
    if period < 1:
        raise ValueError(f"record_hz {record_hz} exceeds the 1 kHz control rate")
    plan = plan_task(sim.task, sim.layout, driver.tool_point_cmd(), sim.embodiment, plan_config)
    if isinstance(driver, HandDriver):
        push = next((w for w in plan if w.stop_when is not None), None)
        if push is not None:
            obj, goal, _ = push.stop_when
            d = sim.object_position(goal) - sim.object_position(obj)
            driver.set_yaw(math.atan2(d[1], d[0]))
            plan = plan_task(sim.task, sim.layout, driver.tool_point_cmd(), sim.embodiment, plan_config)
    frames: dict[str, list] = {c: [] for c in cameras}
    qs, fingers, tcps, cmds = [], [], [], []
    names = tuple(o.spec.name for o in sim.layout.objects)
    obj_poses, tcp_poses, stages = [], [], []
    tick = 0
    success_step = None

    def tick_once():
        nonlocal tick, success_step
        now = sim.time
        if tick % period == 0 and record:
            for c in cameras:
                frames[c].append(sim.render(c, image_size, image_size))
            qs.append(driver.joint_pos())
            fingers.append(driver.finger())
            tcps.append(driver.tool_point())
            tcp_poses.append(np.concatenate([tcps[-1], driver.tool_quat()]))
            st = sim.state().objects
            obj_poses.append([np.concatenate(st[n]) for n in names])
            stages.append(sim.tracker.stage)
            if on_record is not None:
                on_record(sim, driver)
        q, dq = ex.update(now)
        if tick % period == 0 and record:
            c = driver.command()
            if c is not None:
                cmds.append(c)
        if dart is not None:  # executed = expert command + noise; the recorded label stays the expert's
            q = q + dart(now)
        driver.apply(q, dq)
        sim.step(1)
        tick += 1
        if sim.error:
            raise ExpertFailure(f"sim error during the expert's motion: {sim.error}")
        if success_step is None and sim.tracker.success:
            success_step = tick

    def execute(plan, k0):
        for k, wp in enumerate(plan, start=k0):
            chunk = driver.segment_chunk(wp, sim.time, k)
            ok, why = ex.set_chunk(chunk, sim.time)
            if not ok:
                raise ExpertFailure(f"executor refused segment {k} ({wp.label}): {why}")
            limit = int(wp.duration / C.CONTROL_PERIOD_S) + 3000
            stopped = False
            for _ in range(limit):
                tick_once()
                if ex.state == State.HOLDING:
                    break
                if wp.stop_when is not None and not stopped and tick % 10 == 0:
                    obj, goal, tol = wp.stop_when
                    p, g = sim.object_position(obj), sim.object_position(goal)
                    if math.hypot(*(p[:2] - g[:2])) < tol:
                        ex.stop(f"{obj} reached {goal}")
                        stopped = True
            else:
                raise ExpertFailure(f"segment {k} ({wp.label}) did not finish within {limit} ms")
        return k0 + len(plan)

    k = execute(plan, 0)
    labels = [w.label for w in plan]
    for _ in range(retries):
        if sim.task_success() or not replannable(sim.task, sim.tracker.stage):
            break
        live = {o.spec.name: sim.object_position(o.spec.name) for o in sim.layout.objects}
        plan = plan_task(
            sim.task,
            sim.layout,
            driver.tool_point_cmd(),
            sim.embodiment,
            plan_config,
            positions=live,
            from_step=sim.tracker.stage,
        )
        labels += ["retry: " + w.label for w in plan]
        k = execute(plan, k)
    for _ in range(int(tail_s / C.CONTROL_PERIOD_S)):
        tick_once()
    success = bool(sim.task_success())
    images = {c: np.stack(v) if v else np.zeros((0, image_size, image_size, 3), np.uint8) for c, v in frames.items()}
    return ExpertEpisode(
        task=sim.task.name,
        seed=int(sim.seed),
        embodiment=sim.embodiment,
        success=success,
        images=images,
        joint_pos=np.asarray(qs, np.float32),
        gripper=np.asarray(fingers, np.float32),
        tcp=np.asarray(tcps, np.float32),
        commands=np.asarray(cmds, np.float32) if cmds else None,
        dt=period * C.CONTROL_PERIOD_S,
        success_step=success_step,
        object_names=names,
        object_poses=np.asarray(obj_poses, np.float32).reshape(len(obj_poses), len(names), 7),
        tcp_pose=np.asarray(tcp_poses, np.float32).reshape(-1, 7),
        stage=np.asarray(stages, np.int8),
        info={"plan": labels, "ticks": tick, "start_noise": start_noise, "dart_noise": dart_noise, "noise_seed": nseed},
    )
