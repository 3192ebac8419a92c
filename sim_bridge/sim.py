"""``FrankaSim``: the MuJoCo simulated Franka (a strict stand-in for the real robot). No rclpy, no torch.

Control, as Franka's joint impedance controller (libfranka ``joint_impedance_control`` example):

    tau = Kp (q_cmd - q) + Kd (dq_cmd - dq) + bias(q, dq)        (bias = gravity + Coriolis, data.qfrc_bias)
    tau = clip(tau, -TAU_MAX, TAU_MAX)                            (87 Nm joints 1-4, 12 Nm joints 5-7)

applied through ``data.qfrc_applied`` between ``mj_step1`` and ``mj_step2`` at the 1 ms physics step. The
gripper follows a width command (two finger position actuators, 0..0.04 m each), rate limited to
``GRIPPER_SPEED_MAX``.

Command stream semantics (libfranka): every command is one 1 kHz control cycle. ``set_command`` queues a
command (bounded FIFO); each ``step`` consumes at most one. When none is queued the last position command
is held (zero-order hold, with zero velocity feedforward so the arm settles at it) without an error; the
checks compare consecutive *commands*, so a stream fed with gaps or jitter passes when the stream is smooth.
Each consumed command is checked against Franka's limits, with the
velocity / acceleration / jerk *implied by consecutive commands* (finite differences at 1 ms):

* ``joint_motion_generator_position_limits_violation``: q_cmd outside [Q_MIN, Q_MAX]
* ``joint_motion_generator_velocity_limits_violation``: |dq_cmd| or the implied velocity above DQ_MAX
* ``joint_motion_generator_velocity_discontinuity``: implied acceleration above DDQ_MAX
* ``joint_motion_generator_acceleration_discontinuity``: implied jerk above DDDQ_MAX
* ``joint_motion_generator_start_pose_invalid``: the first command after ``reset``/``clear_error`` further
  than ``start_tolerance`` from the measured q; that command starts the stream at rest (zero implied
  velocity/acceleration), as a libfranka motion does. After a pause longer than ``stream_gap_s`` (20 ms of
  sim time without commands, e.g. a stalled controller) a command passes if it either continues the stream
  smoothly or starts a new motion from rest within ``start_tolerance`` of the measured q.

A violation puts the arm in an error state (``error`` holds the reason); the arm then holds still (PD to
the measured position at the time of the error, zero velocity) and ignores commands until ``reset()`` or
``clear_error()``. Same seed and same command sequence give the same trajectory (determinism).

Other embodiments (``ur5``, ``allegro_hand``) have position actuators on all joints and no limit checks:
drive them with ``set_joint_targets`` (and ``set_mocap_pose`` for the floating hand) to render videos.
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass, field

import mujoco
import numpy as np

from sim_bridge.scene import Scene, SceneConfig, build_scene, segmentation_label_map
from sim_bridge.tasks import DEFAULT_TASK, Layout, ObjectSpec, SuccessTracker, TaskSpec, get_task, sample_layout
from vivla_ros import constants as C

Q_MIN = np.array(C.Q_MIN)
Q_MAX = np.array(C.Q_MAX)
DQ_MAX = np.array(C.DQ_MAX)
DDQ_MAX = np.array(C.DDQ_MAX)
DDDQ_MAX = np.array(C.DDDQ_MAX)
TAU_MAX = np.array(C.TAU_MAX)
NEG_TAU_MAX = -TAU_MAX
N_ARM = len(C.ARM_JOINTS)
#: the zero velocity command of a zero-order hold (read-only: it is shared)
_ZERO_ARM = np.zeros(N_ARM)
_ZERO_ARM.setflags(write=False)


def _as_slice(index: np.ndarray) -> slice | np.ndarray:
    """``index`` as a slice when it is contiguous and increasing (indexing gives a view), else unchanged."""
    index = np.asarray(index)
    if index.size and np.array_equal(index, np.arange(index[0], index[0] + index.size)):
        return slice(int(index[0]), int(index[0]) + index.size)
    return index


@dataclass(frozen=True)
class SimConfig:
    """Control and checking parameters of the simulated Franka."""

    #: joint stiffness, Nm/rad (near libfranka's joint impedance example, stiffer on 5-7 so that the
    #: slowest error pole is ~15/s on every joint with the model's 0.1 kg m^2 rotor armature)
    kp: tuple[float, ...] = (800.0, 800.0, 800.0, 800.0, 400.0, 300.0, 150.0)
    #: joint damping, Nm s/rad (slightly over-damped)
    kd: tuple[float, ...] = (60.0, 60.0, 60.0, 60.0, 25.0, 20.0, 10.0)
    #: check each command against Franka's limits (libfranka reflexes); off only for debugging
    check_limits: bool = True
    #: relative tolerance on the velocity / acceleration / jerk limits
    limit_tolerance: float = 0.02
    #: absolute tolerance on the position limits, rad
    position_tolerance: float = 1e-4
    #: the first command of a stream must be this close to the measured joint positions, rad
    start_tolerance: float = 0.02
    #: after a pause in the command stream longer than this (sim seconds), the next command may either
    #: continue the stream (checked against the previous command) or start a new motion from rest at the
    #: measured pose (within start_tolerance); inf = only continuation
    stream_gap_s: float = 0.02
    #: most commands queued ahead of the physics (a full queue drops the oldest, which then trips a check)
    max_queued_commands: int = 200
    #: evaluate the task's success predicate every this many physics steps
    success_period_steps: int = 10
    #: initial arm configuration after reset
    q_home: tuple[float, ...] = C.Q_HOME
    #: initial gripper width after reset, m
    gripper_home: float = C.GRIPPER_WIDTH_MAX
    #: scene appearance and embodiment
    scene: SceneConfig = field(default_factory=SceneConfig)

    def __post_init__(self) -> None:
        for f in ("kp", "kd", "q_home"):
            v = getattr(self, f)
            if len(v) != N_ARM or not all(math.isfinite(x) for x in v):
                raise ValueError(f"SimConfig.{f} needs {N_ARM} finite numbers, got {v!r}")
        if any(x <= 0 for x in self.kp) or any(x < 0 for x in self.kd):
            raise ValueError(f"SimConfig gains must be positive, got kp={self.kp!r} kd={self.kd!r}")
        if not all(lo <= q <= hi for lo, q, hi in zip(C.Q_MIN, self.q_home, C.Q_MAX)):
            raise ValueError(f"SimConfig.q_home must lie within the joint limits, got {self.q_home!r}")
        if not 0.0 <= self.limit_tolerance <= 1.0:
            raise ValueError(f"SimConfig.limit_tolerance must be in [0, 1], got {self.limit_tolerance!r}")
        if self.position_tolerance < 0 or self.start_tolerance <= 0:
            raise ValueError(
                f"SimConfig tolerances must be positive, got position={self.position_tolerance!r} "
                f"start={self.start_tolerance!r}"
            )
        if self.stream_gap_s <= 0:
            raise ValueError(f"SimConfig.stream_gap_s must be > 0, got {self.stream_gap_s!r}")
        if self.max_queued_commands < 1:
            raise ValueError(f"SimConfig.max_queued_commands must be >= 1, got {self.max_queued_commands!r}")
        if self.success_period_steps < 1:
            raise ValueError(f"SimConfig.success_period_steps must be >= 1, got {self.success_period_steps!r}")
        if not 0.0 <= self.gripper_home <= C.GRIPPER_WIDTH_MAX:
            raise ValueError(f"SimConfig.gripper_home must be in [0, {C.GRIPPER_WIDTH_MAX}], got {self.gripper_home!r}")


@dataclass
class SimState:
    """A snapshot of the sim (copies, safe to keep)."""

    #: sim time, s
    time: float
    #: joint names, in the order of q/dq/effort (panda: 7 arm + 2 finger joints)
    names: tuple[str, ...]
    #: measured joint positions
    q: np.ndarray
    #: measured joint velocities
    dq: np.ndarray
    #: applied joint efforts (arm: commanded torque after clipping, fingers: actuator force)
    effort: np.ndarray
    #: the arm command being tracked (last consumed, or the hold position in error)
    q_cmd: np.ndarray
    #: error reason, or None
    error: str | None
    #: object name -> (position (3,), quaternion wxyz (4,))
    objects: dict[str, tuple[np.ndarray, np.ndarray]]
    #: TCP (grasp point) position (3,)
    tcp: np.ndarray
    #: gripper opening, m
    gripper_width: float
    #: task solved
    success: bool
    #: fraction of the task's steps done
    progress: float


class FrankaSim:
    """The simulated Franka in a task scene. Not thread-safe: drive it from one thread."""

    def __init__(self, task: TaskSpec | str = DEFAULT_TASK, seed: int = 0, config: SimConfig | None = None):
        self.config = config or SimConfig()
        cfg = self.config
        tol = 1.0 + cfg.limit_tolerance
        #: (q_lo, q_hi, |dq|, |ddq|, |dddq|) the 1 kHz checks compare against (the config is frozen)
        self._lim = (
            Q_MIN - cfg.position_tolerance,
            Q_MAX + cfg.position_tolerance,
            DQ_MAX * tol,
            DDQ_MAX * tol,
            DDDQ_MAX * tol,
        )
        q_lo, q_hi, dq_lim, ddq_lim, dddq_lim = self._lim
        #: the same limits as one (lo, hi) pair over [q, dq, v, a, jerk] (``_within_limits``)
        self._bounds = (
            np.concatenate((q_lo, -dq_lim, -dq_lim, -ddq_lim, -dddq_lim)),
            np.concatenate((q_hi, dq_lim, dq_lim, ddq_lim, dddq_lim)),
        )
        self._kp = np.array(self.config.kp)
        self._kd = np.array(self.config.kd)
        self._renderers: dict[tuple[int, int], mujoco.Renderer] = {}
        self._queue: collections.deque[tuple[np.ndarray, np.ndarray]] = collections.deque()
        self.scene: Scene | None = None
        self.reset(task, seed)

    # ------------------------------------------------------------------ properties
    @property
    def model(self) -> mujoco.MjModel:
        return self.scene.model

    @property
    def task(self) -> TaskSpec:
        return self.scene.task

    @property
    def layout(self) -> Layout:
        return self.scene.layout

    @property
    def embodiment(self) -> str:
        return self.scene.embodiment

    @property
    def is_panda(self) -> bool:
        return self.embodiment == "panda"

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self.scene.joint_names

    @property
    def time(self) -> float:
        return float(self.data.time)

    @property
    def error(self) -> str | None:
        return self._error

    @property
    def cameras(self) -> tuple[str, ...]:
        return tuple(self.model.camera(i).name for i in range(self.model.ncam))

    # ------------------------------------------------------------------ reset
    def reset(
        self, task: TaskSpec | str | None = None, seed: int | None = None, layout: Layout | None = None, start_q=None
    ) -> None:
        """Restore the scene for ``task`` and ``seed`` (defaults: the current ones); clears any error.

        ``layout``: place this layout instead of the seed's (e.g. another task's, to run a task in the same scene);
        it must hold the task's objects. ``start_q``: the panda's 7 arm joints at the start (default: home).
        """
        task_spec = (
            get_task(task)
            if isinstance(task, str)
            else (task or (self.scene.task if self.scene else get_task(DEFAULT_TASK)))
        )
        self.seed = int(seed if seed is not None else (layout.seed if layout is not None else getattr(self, "seed", 0)))
        if layout is None:
            layout = sample_layout(task_spec, self.seed)
        missing = [o.name for o in task_spec.objects if not layout.has(o.name)]
        if missing:
            raise ValueError(f"layout (seed {layout.seed}) lacks {missing} that task {task_spec.name!r} needs")
        if self.scene is None or self.scene.layout.signature != layout.signature:
            self._close_renderers()
            self.scene = build_scene(task_spec, self.seed, self.config.scene, layout=layout)
            self._index_model()
        else:
            self.scene.task = task_spec
            self.scene.layout = layout
            self._apply_layout_to_model(layout)
        m = self.model
        self.data = mujoco.MjData(m)
        mujoco.mj_resetData(m, self.data)
        for o in layout.objects:  # free objects start at the layout's pose
            if o.spec.kind == "object":
                adr = self._obj_qpos[o.spec.name]
                self.data.qpos[adr : adr + 3] = o.position
                self.data.qpos[adr + 3 : adr + 7] = (math.cos(o.yaw / 2), 0.0, 0.0, math.sin(o.yaw / 2))
        q_start = np.array(self.config.q_home if start_q is None else start_q, dtype=float)
        if self.is_panda:
            if q_start.shape != (N_ARM,) or not np.all(np.isfinite(q_start)):
                raise ValueError(f"start_q must be {N_ARM} finite joint positions, got {start_q!r}")
            self.data.qpos[self._arm_qpos] = q_start
            w = self.config.gripper_home / 2
            self.data.qpos[self._finger_qpos] = w
            self.data.ctrl[self._finger_act] = w
            self._gripper_target = self.config.gripper_home
            self._gripper_ctrl = self.config.gripper_home
        else:
            self.data.ctrl[:] = self.data.qpos[self._joint_qpos]
        mujoco.mj_forward(m, self.data)
        self._bind_views()
        self._error: str | None = None
        self._queue.clear()
        self._q_cmd = q_start.copy() if self.is_panda else np.array(self.config.q_home, dtype=float)
        self._dq_cmd = np.zeros(N_ARM)
        self._effort = np.zeros(len(self.joint_names))
        self._restart_stream()
        self._steps = 0
        self.tracker = SuccessTracker(self.task)
        self.tracker.update(self)

    def _index_model(self) -> None:
        m = self.model
        jid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)  # noqa: E731
        self._joint_qpos = np.array([m.jnt_qposadr[jid(n)] for n in self.joint_names])
        self._joint_dof = np.array([m.jnt_dofadr[jid(n)] for n in self.joint_names])
        self._obj_qpos = {}
        self._obj_body = {}
        for o in self.scene.layout.objects:
            self._obj_body[o.spec.name] = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, o.spec.name)
            if o.spec.kind == "object":
                self._obj_qpos[o.spec.name] = int(m.jnt_qposadr[jid(f"{o.spec.name}_joint")])
        self._robot_bodies = np.zeros(m.nbody, dtype=bool)
        self._robot_bodies[list(self.scene.robot_body_ids)] = True
        self._seg_map = segmentation_label_map(self.scene)
        if self.is_panda:
            self._arm_qpos = self._joint_qpos[:N_ARM]
            self._arm_dof = self._joint_dof[:N_ARM]
            self._finger_qpos = self._joint_qpos[N_ARM:]
            self._finger_dof = self._joint_dof[N_ARM:]
            self._finger_act = np.array(
                [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, f"finger{i}") for i in (1, 2)]
            )
            self._tcp_site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tcp")
            if tuple(self.joint_names) != C.ALL_JOINTS:
                raise RuntimeError(f"panda scene joints {self.joint_names} differ from constants.ALL_JOINTS")

    def _bind_views(self) -> None:
        """Views into this MjData's arrays that ``step`` reads and writes at 1 kHz (a contiguous index is a slice:
        a view, not a fancy-indexed copy per cycle); rebound at every reset, which builds a new MjData."""
        d = self.data
        if self.is_panda:
            arm_q, arm_v, fing_v, fing_a = (
                _as_slice(i) for i in (self._arm_qpos, self._arm_dof, self._finger_dof, self._finger_act)
            )
            if not all(isinstance(i, slice) for i in (arm_q, arm_v, fing_v, fing_a)):
                raise RuntimeError("the panda scene's arm and finger joints and actuators must be contiguous")
            self._view = (
                d.qpos[arm_q],
                d.qvel[arm_v],
                d.qfrc_bias[arm_v],
                d.qfrc_applied[arm_v],
                d.qfrc_bias[fing_v],
                d.qfrc_applied[fing_v],
                d.ctrl[fing_a],
                d.actuator_force[fing_a],
            )
        else:
            dof = _as_slice(self._joint_dof)
            if not isinstance(dof, slice):
                raise RuntimeError(f"the {self.embodiment} scene's joints must be contiguous, got dofs {dof.tolist()}")
            self._view = (d.qfrc_actuator[dof],)

    def _apply_layout_to_model(self, layout: Layout) -> None:
        m = self.model
        for o in layout.objects:
            b = self._obj_body[o.spec.name]
            m.body_pos[b] = o.position
            m.body_quat[b] = (math.cos(o.yaw / 2), 0.0, 0.0, math.sin(o.yaw / 2))
            g = m.body_geomadr[b]
            m.geom_rgba[g] = o.rgba

    def _restart_stream(self) -> None:
        self._stream_fresh = True
        self._last_cmd_time = -math.inf
        self._prev_q = self._q_cmd.copy()
        self._prev_v = np.zeros(N_ARM)
        self._prev_a = np.zeros(N_ARM)

    def clear_error(self) -> None:
        """Leave the error state (libfranka ``automaticErrorRecovery``): hold the current pose, new stream."""
        if self._error is None:
            return
        self._error = None
        self._queue.clear()
        self._q_cmd = self.data.qpos[self._arm_qpos].copy()
        self._dq_cmd = np.zeros(N_ARM)
        self._restart_stream()

    # ------------------------------------------------------------------ commands
    def set_command(self, q, dq=None) -> None:
        """Queue one arm command (7 positions, rad; 7 velocities, rad/s; default zero velocity).

        Raises ValueError for a malformed command (wrong length, NaN/inf): such a command is not queued.
        Commands in the error state are dropped (the arm holds still until reset/clear_error).
        """
        if not self.is_panda:
            raise RuntimeError(f"set_command drives the panda; use set_joint_targets for {self.embodiment!r}")
        q = np.asarray(q, dtype=float).reshape(-1)
        dq = np.zeros(N_ARM) if dq is None else np.asarray(dq, dtype=float).reshape(-1)
        if q.shape != (N_ARM,) or dq.shape != (N_ARM,):
            raise ValueError(f"arm command needs {N_ARM} positions and {N_ARM} velocities, got {q.size} and {dq.size}")
        if not (np.isfinite(q).all() and np.isfinite(dq).all()):
            raise ValueError(f"arm command has non-finite values: q={q.tolist()} dq={dq.tolist()}")
        if self._error is not None:
            return
        if len(self._queue) >= self.config.max_queued_commands:
            self._queue.popleft()
        self._queue.append((q, dq))

    @property
    def queued_commands(self) -> int:
        return len(self._queue)

    def set_gripper(self, width: float) -> None:
        """Gripper width command, m (clipped to 0..GRIPPER_WIDTH_MAX); the fingers move at <= GRIPPER_SPEED_MAX."""
        if not self.is_panda:
            raise RuntimeError(f"set_gripper drives the panda hand, not {self.embodiment!r}")
        width = float(width)
        if not math.isfinite(width):
            raise ValueError(f"gripper width must be finite, got {width!r}")
        self._gripper_target = min(max(width, 0.0), C.GRIPPER_WIDTH_MAX)

    def set_joint_targets(self, q) -> None:
        """Position targets for all joints of a non-panda embodiment (ur5, allegro_hand), in joint_names order."""
        if self.is_panda:
            raise RuntimeError("set_joint_targets is for the other embodiments; the panda takes set_command")
        q = np.asarray(q, dtype=float).reshape(-1)
        if q.shape != (len(self.joint_names),) or not np.all(np.isfinite(q)):
            raise ValueError(f"need {len(self.joint_names)} finite joint targets, got {q.tolist()}")
        self.data.ctrl[:] = q

    def set_mocap_pose(self, pos, quat=None) -> None:
        """Pose of the floating hand's mocap body (world frame; quaternion wxyz)."""
        if self.model.nmocap < 1:
            raise RuntimeError(f"embodiment {self.embodiment!r} has no mocap body")
        self.data.mocap_pos[0] = np.asarray(pos, dtype=float)
        if quat is not None:
            q = np.asarray(quat, dtype=float)
            self.data.mocap_quat[0] = q / np.linalg.norm(q)

    def set_joint_positions(self, q) -> None:
        """Teleport the embodiment's joints (kinematic rendering; not for the panda's control loop).

        Before the first step of an episode this is its start pose: the success tracker starts again from it (the
        reset pose of a non-panda embodiment is its zero configuration, which can reach into the objects, e.g.
        the UR5 lying across the table, and a touch seen there is not one of the episode)."""
        q = np.asarray(q, dtype=float).reshape(-1)
        self.data.qpos[self._joint_qpos] = q
        self.data.qvel[self._joint_dof] = 0.0
        if not self.is_panda:
            self.data.ctrl[:] = q
        mujoco.mj_forward(self.model, self.data)
        if self._steps == 0:
            self.tracker = SuccessTracker(self.task)
            self.tracker.update(self)

    def place_object(self, name: str, position, quat=None) -> None:
        """Teleport a free object (kinematic rendering, e.g. an object held in the hand), then mj_forward."""
        if name not in self._obj_qpos:
            raise ValueError(f"{name!r} is not a free object of this scene ({sorted(self._obj_qpos)})")
        adr = self._obj_qpos[name]
        self.data.qpos[adr : adr + 3] = np.asarray(position, dtype=float)
        if quat is not None:
            q = np.asarray(quat, dtype=float)
            self.data.qpos[adr + 3 : adr + 7] = q / np.linalg.norm(q)
        mujoco.mj_forward(self.model, self.data)

    def set_object_rgba(self, name: str, rgba) -> None:
        """Recolour an object's geom (rendering only; the next ``reset`` restores the layout's colour)."""
        b = self._obj_body.get(name)
        if b is None:
            raise ValueError(f"{name!r} is not an object of this scene ({sorted(self._obj_body)})")
        self.model.geom_rgba[self.model.body_geomadr[b]] = np.asarray(rgba, dtype=float)

    # ------------------------------------------------------------------ limit checks
    def _consume_command(self) -> None:
        if self._error is not None:
            return
        if not self._queue:  # zero-order hold of the position, no velocity feedforward
            self._dq_cmd = _ZERO_ARM
            return
        q, dq = self._queue.popleft()
        t = self.data.time
        paused = t - self._last_cmd_time > self.config.stream_gap_s + 1e-9
        self._last_cmd_time = t
        if self.config.check_limits:
            reason = self._check(q, dq, paused)
            if reason is not None:
                self._enter_error(reason)
                return
        self._q_cmd, self._dq_cmd = q, dq

    def _check(self, q: np.ndarray, dq: np.ndarray, paused: bool = False) -> str | None:
        if not self._stream_fresh and self._within_limits(q, dq):
            return None
        q_lo, q_hi, dq_lim, _, _ = self._lim
        if ((q < q_lo) | (q > q_hi)).any():
            j = np.flatnonzero((q < q_lo) | (q > q_hi))[0]
            return (
                f"joint_motion_generator_position_limits_violation: {C.ARM_JOINTS[j]} q={q[j]:.4f} outside "
                f"[{Q_MIN[j]:.4f}, {Q_MAX[j]:.4f}]"
            )
        if (np.abs(dq) > dq_lim).any():
            j = np.flatnonzero(np.abs(dq) > dq_lim)[0]
            return f"joint_motion_generator_velocity_limits_violation: {C.ARM_JOINTS[j]} dq={dq[j]:.4f} > {DQ_MAX[j]}"
        if self._stream_fresh:  # first command after reset / clear_error: a motion starts at rest at the arm
            reason = self._start_pose_reason(q)
            if reason is None:
                self._start_stream_at(q)
            return reason
        reason = self._continuation_reason(q)
        if reason is None:
            return None
        if paused and self._start_pose_reason(q) is None:  # after a pause: a new motion from rest is fine too
            self._start_stream_at(q)
            return None
        return reason

    def _start_pose_reason(self, q: np.ndarray) -> str | None:
        err = np.abs(q - self.data.qpos[self._arm_qpos])
        if np.any(err > self.config.start_tolerance):
            j = int(np.argmax(err))
            return (
                f"joint_motion_generator_start_pose_invalid: first command of a stream is {err[j]:.4f} rad "
                f"from the measured {C.ARM_JOINTS[j]} (tolerance {self.config.start_tolerance})"
            )
        return None

    def _start_stream_at(self, q: np.ndarray) -> None:
        self._stream_fresh = False
        self._prev_q, self._prev_v, self._prev_a = q.copy(), np.zeros(N_ARM), np.zeros(N_ARM)

    def _within_limits(self, q: np.ndarray, dq: np.ndarray) -> bool:
        """The 1 kHz fast path of ``_check`` on a running stream: every check at once (position, velocity, and
        the implied velocity, acceleration and jerk, each as ``lo <= x <= hi``, which for a finite x is
        ``|x| <= lim``); when they all pass, the stream advances as ``_continuation_reason`` advances it. False:
        ``_check`` runs the checks one by one, for the reason (the stream has not moved)."""
        v = (q - self._prev_q) / C.CONTROL_PERIOD_S
        a = (v - self._prev_v) / C.CONTROL_PERIOD_S
        jerk = (a - self._prev_a) / C.CONTROL_PERIOD_S
        x = np.concatenate((q, dq, v, a, jerk))
        lo, hi = self._bounds
        if ((x < lo) | (x > hi)).any():
            return False
        self._prev_q, self._prev_v, self._prev_a = q.copy(), v, a
        return True

    def _continuation_reason(self, q: np.ndarray) -> str | None:
        """Velocity / acceleration / jerk implied by this command after the previous one (one 1 ms cycle)."""
        dt = C.CONTROL_PERIOD_S
        _, _, v_lim, a_lim, j_lim = self._lim
        v = (q - self._prev_q) / dt
        a = (v - self._prev_v) / dt
        jerk = (a - self._prev_a) / dt
        if (np.abs(v) > v_lim).any() or (np.abs(a) > a_lim).any() or (np.abs(jerk) > j_lim).any():
            for values, limit, lim, name, what in (
                (v, DQ_MAX, v_lim, "velocity_limits_violation", "implied velocity"),
                (a, DDQ_MAX, a_lim, "velocity_discontinuity", "implied acceleration"),
                (jerk, DDDQ_MAX, j_lim, "acceleration_discontinuity", "implied jerk"),
            ):
                bad = np.flatnonzero(np.abs(values) > lim)
                if bad.size:
                    j = bad[0]
                    return (
                        f"joint_motion_generator_{name}: {C.ARM_JOINTS[j]} {what} {values[j]:.4g} exceeds "
                        f"{limit[j]:.4g} (consecutive commands at {1 / dt:.0f} Hz)"
                    )
        self._prev_q, self._prev_v, self._prev_a = q.copy(), v, a
        return None

    def _enter_error(self, reason: str) -> None:
        self._error = reason
        self._queue.clear()
        self._q_cmd = self.data.qpos[self._arm_qpos].copy()
        self._dq_cmd = np.zeros(N_ARM)

    def inject_error(self, reason: str) -> None:
        """Put the arm in the error state from outside (e.g. a malformed stream detected by the node)."""
        if self.is_panda and self._error is None:
            self._enter_error(reason)

    # ------------------------------------------------------------------ stepping
    def step(self, n: int = 1) -> None:
        """Advance ``n`` physics steps of 1 ms; each consumes at most one queued command."""
        m, d = self.model, self.data
        period = self.config.success_period_steps
        step1, step2 = mujoco.mj_step1, mujoco.mj_step2
        if not self.is_panda:
            (force,) = self._view
            for _ in range(int(n)):
                step1(m, d)
                step2(m, d)
                self._effort[:] = force
                self._steps += 1
                if self._steps % period == 0:
                    self.tracker.update(self)
            return
        q, dq, bias, applied, finger_bias, finger_applied, finger_ctrl, finger_force = self._view
        kp, kd, effort = self._kp, self._kd, self._effort
        grip_step = C.GRIPPER_SPEED_MAX * m.opt.timestep
        for _ in range(int(n)):
            step1(m, d)
            self._consume_command()
            tau = kp * (self._q_cmd - q) + kd * (self._dq_cmd - dq) + bias
            tau = np.minimum(np.maximum(tau, NEG_TAU_MAX), TAU_MAX)
            applied[:] = tau
            finger_applied[:] = finger_bias
            self._gripper_ctrl += min(max(self._gripper_target - self._gripper_ctrl, -grip_step), grip_step)
            finger_ctrl[:] = self._gripper_ctrl / 2
            effort[:N_ARM] = tau
            step2(m, d)
            effort[N_ARM:] = finger_force
            self._steps += 1
            if self._steps % period == 0:
                self.tracker.update(self)

    # ------------------------------------------------------------------ WorldView (for task predicates)
    def object_position(self, name: str) -> np.ndarray:
        return self.data.xpos[self._obj_body[name]].copy()

    def object_spec(self, name: str) -> ObjectSpec:
        return self.layout.get(name).spec

    def tcp_position(self) -> np.ndarray:
        if self.is_panda:
            return self.data.site_xpos[self._tcp_site].copy()
        return self.data.xpos[max(self.scene.robot_body_ids)].copy()

    def gripper_width(self) -> float:
        return float(self.data.qpos[self._finger_qpos].sum()) if self.is_panda else 0.0

    def _contact_bodies(self):
        d, m = self.data, self.model
        n = d.ncon
        if n == 0:
            return np.zeros(0, int), np.zeros(0, int)
        g1 = d.contact.geom1[:n] if hasattr(d.contact, "geom1") else np.array([d.contact[i].geom1 for i in range(n)])
        g2 = d.contact.geom2[:n] if hasattr(d.contact, "geom2") else np.array([d.contact[i].geom2 for i in range(n)])
        return m.geom_bodyid[g1], m.geom_bodyid[g2]

    def robot_touches(self, name: str) -> bool:
        b = self._obj_body[name]
        b1, b2 = self._contact_bodies()
        return bool(np.any((b1 == b) & self._robot_bodies[b2]) or np.any((b2 == b) & self._robot_bodies[b1]))

    def in_contact(self, a: str, b: str) -> bool:
        ba, bb = self._obj_body[a], self._obj_body[b]
        b1, b2 = self._contact_bodies()
        return bool(np.any((b1 == ba) & (b2 == bb)) or np.any((b1 == bb) & (b2 == ba)))

    def task_success(self) -> bool:
        """The task's success predicate (stateful: sequences must happen in order), updated now."""
        self.tracker.update(self)
        return self.tracker.success

    # ------------------------------------------------------------------ state
    def joint_state(self) -> tuple[float, tuple[str, ...], np.ndarray, np.ndarray, np.ndarray]:
        """(time, names, q, dq, effort): the part of ``state()`` a joint state message needs (copies), without
        the objects, TCP and task progress (the 250 Hz /joint_states path)."""
        d = self.data
        return (
            float(d.time),
            self.joint_names,
            d.qpos[self._joint_qpos].copy(),
            d.qvel[self._joint_dof].copy(),
            self._effort.copy(),
        )

    def state(self) -> SimState:
        d = self.data
        objects = {
            o.spec.name: (d.xpos[self._obj_body[o.spec.name]].copy(), d.xquat[self._obj_body[o.spec.name]].copy())
            for o in self.layout.objects
        }
        return SimState(
            time=float(d.time),
            names=self.joint_names,
            q=d.qpos[self._joint_qpos].copy(),
            dq=d.qvel[self._joint_dof].copy(),
            effort=self._effort.copy(),
            q_cmd=self._q_cmd.copy() if self.is_panda else d.ctrl.copy(),
            error=self._error,
            objects=objects,
            tcp=self.tcp_position(),
            gripper_width=self.gripper_width(),
            success=self.tracker.success,
            progress=self.tracker.progress(),
        )

    # ------------------------------------------------------------------ rendering
    def _renderer(self, width: int, height: int) -> mujoco.Renderer:
        key = (int(width), int(height))
        r = self._renderers.get(key)
        if r is None:
            lim = self.config.scene.max_render_size
            if not (1 <= key[0] <= lim and 1 <= key[1] <= lim):
                raise ValueError(f"render size {key} outside 1..{lim} (SceneConfig.max_render_size)")
            r = mujoco.Renderer(self.model, height=key[1], width=key[0])
            self._renderers[key] = r
        return r

    def _camera(self, camera: str) -> int:
        cid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if cid < 0:
            raise ValueError(f"unknown camera {camera!r}; this scene has {self.cameras}")
        return cid

    def render(self, camera: str = "agentview", width: int = 128, height: int = 128) -> np.ndarray:
        """RGB image, uint8 [height, width, 3]."""
        cid = self._camera(camera)
        r = self._renderer(width, height)
        r.update_scene(self.data, camera=cid)
        return r.render().copy()

    def render_segmentation(
        self, camera: str = "agentview", width: int = 128, height: int = 128
    ) -> tuple[np.ndarray, tuple[str, ...]]:
        """Per-pixel label ids int32 [height, width] and the labels (id -> name: background, table, robot,
        then the task objects by name): the ground-truth grounding masks for ViSA-Flow in sim."""
        cid = self._camera(camera)
        r = self._renderer(width, height)
        r.enable_segmentation_rendering()
        try:
            r.update_scene(self.data, camera=cid)
            seg = r.render()
        finally:
            r.disable_segmentation_rendering()
        objid, objtype = seg[..., 0], seg[..., 1]
        labels = np.zeros(objid.shape, dtype=np.int32)
        is_geom = (objtype == int(mujoco.mjtObj.mjOBJ_GEOM)) & (objid >= 0)
        labels[is_geom] = self._seg_map[objid[is_geom]]
        return labels, self.scene.labels

    def render_depth(self, camera: str = "agentview", width: int = 128, height: int = 128) -> np.ndarray:
        """Depth along the camera's optical axis, metres, float32 [height, width] (what a depth camera gives)."""
        cid = self._camera(camera)
        r = self._renderer(width, height)
        r.enable_depth_rendering()
        try:
            r.update_scene(self.data, camera=cid)
            depth = r.render().astype(np.float32, copy=True)
        finally:
            r.disable_depth_rendering()
        return depth

    def camera_pose(self, camera: str = "agentview") -> np.ndarray:
        """4x4 pose in panda_link0 (the world frame here) of the camera's optical frame: x right, y down,
        z forward (MuJoCo's camera frame looks along -z with y up)."""
        cid = self._camera(camera)
        T = np.eye(4)
        T[:3, :3] = self.data.cam_xmat[cid].reshape(3, 3) @ np.diag([1.0, -1.0, -1.0])
        T[:3, 3] = self.data.cam_xpos[cid]
        return T

    def camera_fovy(self, camera: str) -> float:
        return float(self.model.cam_fovy[self._camera(camera)])

    def _close_renderers(self) -> None:
        for r in self._renderers.values():
            try:
                r.close()
            except Exception:  # noqa: BLE001 - closing a GL context at teardown must not raise
                pass
        self._renderers.clear()

    def close(self) -> None:
        self._close_renderers()

    def __del__(self):  # pragma: no cover - best effort
        try:
            self._close_renderers()
        except Exception:  # noqa: BLE001
            pass
