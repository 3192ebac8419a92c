"""Ruckig-smoothed execution of joint-space action chunks at 1 kHz (ROS-free).

The policy sends chunks (a few waypoints, a few times a second); the arm needs one command per
millisecond that never breaks its velocity / acceleration / jerk limits. ``ChunkExecutor`` streams a
chunk through Ruckig's online trajectory generator one waypoint at a time (the community edition's
``intermediate_positions`` path calls a remote cloud API: it is never used here):

* each waypoint becomes Ruckig's target in turn, with a target velocity derived from the chunk's timing
  (monotone central differences, zero at extrema and at the last point, clipped to the scaled limits and to
  what can still brake before a position limit), and ``minimum_duration`` = time left until the waypoint's
  time, so the arm passes through waypoints on schedule without stopping at each one;
* the next waypoint becomes the target when its predecessor's time is reached (or it is reached);
* a new chunk preempts the rest of the current one from the current commanded state (Ruckig's current
  position / velocity / acceleration are always its last output: continuity by construction);
* watchdog (no valid chunk for ``watchdog_timeout_s``) and stop requests brake with the velocity interface
  to zero velocity within the scaled limits, then hold; e-stop brakes with the unscaled limits and holds
  until released;
* a measured state that jumps away from the last command (robot restarted) resyncs the command to the
  measured position at rest: the command never jumps relative to the robot.

Units: rad, rad/s, s; gripper width in m.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
from ruckig import (
    ControlInterface,
    InputParameter,
    OutputParameter,
    Result,
    Ruckig,
    RuckigError,
    Synchronization,
    Trajectory,
)

from vivla_ros import constants as C

NDOF = len(C.ARM_JOINTS)
#: rad beyond the position limits that a measured joint may read (encoder noise, overshoot); further out is a fault
MEASURED_LIMIT_SLACK = 0.05


def measured_state_problem(q, q_min=C.Q_MIN, q_max=C.Q_MAX) -> str:
    """Why a measured arm position cannot be a real one ("" when it can): non-finite, or beyond the joint limits by
    more than MEASURED_LIMIT_SLACK. No arm can be there: never resync, restart or hold at such a state."""
    q = np.asarray(q, float).reshape(-1)
    if not np.all(np.isfinite(q)):
        return f"measured joint positions are not finite ({q.tolist()})"
    lo, hi = np.asarray(q_min, float), np.asarray(q_max, float)
    if np.any(q < lo - MEASURED_LIMIT_SLACK) or np.any(q > hi + MEASURED_LIMIT_SLACK):
        return (
            f"measured state outside the joint limits by more than {MEASURED_LIMIT_SLACK} rad "
            f"({[float(f'{v:.4g}') for v in q]})"
        )
    return ""


# ---------------------------------------------------------------- config


@dataclass
class ExecutorConfig:
    """Limits and timing of the chunk executor."""

    #: fraction (0, 1] of the Franka velocity / acceleration / jerk limits used for normal motion
    safety_factor: float = 0.5
    #: fraction (0, 1] of the Franka acceleration / jerk limits used to brake on an e-stop
    estop_factor: float = 1.0
    #: seconds without a valid chunk or target before a moving arm is braked to a stop (0 disables)
    watchdog_timeout_s: float = 1.0
    #: rad kept clear of the URDF position limits by every target
    position_margin: float = 0.02
    #: rad; a measured joint this far from the last command forces a resync from the measured state
    resync_tolerance: float = 0.25
    #: s of recent commands a measured state may match before it counts as a jump (a robot lagging behind its
    #: command queue matches an older command; a restarted robot matches none)
    resync_history_s: float = 2.0
    #: m/s, rate limit of the gripper width command
    gripper_speed: float = C.GRIPPER_SPEED_MAX
    #: s, control period (Ruckig delta time)
    cycle_s: float = C.CONTROL_PERIOD_S
    #: rad, lower position limits (URDF / Franka docs)
    q_min: tuple[float, ...] = C.Q_MIN
    #: rad, upper position limits (URDF / Franka docs)
    q_max: tuple[float, ...] = C.Q_MAX

    def __post_init__(self) -> None:
        if not 0.0 < self.safety_factor <= 1.0:
            raise ValueError(f"safety_factor must lie in (0, 1], got {self.safety_factor!r}")
        if not 0.0 < self.estop_factor <= 1.0:
            raise ValueError(f"estop_factor must lie in (0, 1], got {self.estop_factor!r}")
        if not (self.watchdog_timeout_s >= 0.0 and math.isfinite(self.watchdog_timeout_s)):
            raise ValueError(
                f"watchdog_timeout_s must be finite and >= 0 (0 disables), got {self.watchdog_timeout_s!r}"
            )
        if not 0.0 <= self.position_margin < 0.2:
            raise ValueError(f"position_margin must lie in [0, 0.2) rad, got {self.position_margin!r}")
        if not self.resync_tolerance > 0.0:
            raise ValueError(f"resync_tolerance must be > 0 rad, got {self.resync_tolerance!r}")
        if not 0.0 <= self.resync_history_s <= 60.0:
            raise ValueError(f"resync_history_s must lie in [0, 60] s, got {self.resync_history_s!r}")
        if not 0.0 < self.gripper_speed <= 10 * C.GRIPPER_SPEED_MAX:
            raise ValueError(
                f"gripper_speed must lie in (0, {10 * C.GRIPPER_SPEED_MAX}] m/s, got {self.gripper_speed!r}"
            )
        if not 0.0 < self.cycle_s <= 0.1:
            raise ValueError(f"cycle_s must lie in (0, 0.1] s, got {self.cycle_s!r}")
        if (
            len(self.q_min) != NDOF
            or len(self.q_max) != NDOF
            or any(lo >= hi for lo, hi in zip(self.q_min, self.q_max))
        ):
            raise ValueError(f"q_min/q_max must be {NDOF} increasing pairs, got {self.q_min!r} / {self.q_max!r}")


# ---------------------------------------------------------------- chunk


@dataclass
class Chunk:
    """A validated joint-space action chunk (see ``safety.ChunkValidator``)."""

    #: s, clock time that ``times`` are relative to
    stamp: float
    #: [n] s after ``stamp``, strictly increasing
    times: np.ndarray
    #: [n, 7] rad
    positions: np.ndarray
    #: [n, 7] rad/s, or None to derive them from the timing
    velocities: np.ndarray | None = None
    #: [n] gripper width in m, or None to leave the gripper alone
    gripper: np.ndarray | None = None
    #: a label for status messages ("chunk", "target_pose", ...)
    source: str = "chunk"
    #: sequence number for status messages
    chunk_id: int = 0
    #: False when the sender gave no stamp and ``stamp`` is the arrival time: such a chunk says nothing about how
    #: old its observation was, so it neither makes a stamped chunk out of order nor is one itself
    stamped: bool = True


class State:
    UNINITIALISED = "uninitialised"  # no arm state known: no command
    HOLDING = "holding"  # at rest at the last command
    TRACKING = "tracking"  # streaming a chunk
    STOPPING = "stopping"  # braking to rest (watchdog, stop request), then HOLDING
    ESTOP = "estop"  # braking as fast as allowed, then held until released


@dataclass
class ExecutorStats:
    """Counters for status / diagnostics."""

    chunks_accepted: int = 0
    chunks_rejected: int = 0
    points_dropped_late: int = 0
    preemptions: int = 0
    watchdog_stops: int = 0
    resyncs: int = 0
    ruckig_errors: int = 0
    guard_stops: int = 0
    stream_restarts: int = 0
    out_of_order: int = 0
    cycles: int = 0


# ---------------------------------------------------------------- executor


class ChunkExecutor:
    """Streams chunks through Ruckig; ``update(now)`` once per control cycle returns (q_cmd, dq_cmd)."""

    def __init__(
        self, config: ExecutorConfig | None = None, guard: Callable[[np.ndarray, np.ndarray], str | None] | None = None
    ) -> None:
        self.config = cfg = config or ExecutorConfig()
        #: optional per-cycle check of the commanded state (e.g. the workspace); a reason stops the arm
        self.guard = guard
        self.q_min = np.asarray(cfg.q_min, float)
        self.q_max = np.asarray(cfg.q_max, float)
        self.q_lo = self.q_min + cfg.position_margin
        self.q_hi = self.q_max - cfg.position_margin
        sf = cfg.safety_factor
        self.v_max = np.asarray(C.DQ_MAX) * sf
        self.a_max = np.asarray(C.DDQ_MAX) * sf
        self.j_max = np.asarray(C.DDDQ_MAX) * sf
        self._v_list, self._a_list, self._j_list = self.v_max.tolist(), self.a_max.tolist(), self.j_max.tolist()
        self._a_estop = (np.asarray(C.DDQ_MAX) * cfg.estop_factor).tolist()
        self._j_estop = (np.asarray(C.DDDQ_MAX) * cfg.estop_factor).tolist()
        self._v_full = list(C.DQ_MAX)
        self._otg = Ruckig(NDOF, cfg.cycle_s)
        self._inp = InputParameter(NDOF)
        self._out = OutputParameter(NDOF)
        self._check_traj = Trajectory(NDOF)  # scratch trajectory for the position-limit check
        self._inp.synchronization = Synchronization.Time
        self.state = State.UNINITIALISED
        self.stats = ExecutorStats()
        self.last_reason = ""  # why the last stop / rejection / resync happened
        self.estop_engaged = False
        self.q = np.zeros(NDOF)
        self.dq = np.zeros(NDOF)
        self.ddq = np.zeros(NDOF)
        self.gripper_width = C.GRIPPER_WIDTH_MAX
        self.gripper_target = C.GRIPPER_WIDTH_MAX
        self._chunk: Chunk | None = None
        self._t_abs = np.zeros(0)
        self._v_targets = np.zeros((0, NDOF))
        self._k = 0
        self._need_target = False
        self._last_valid = -math.inf
        # ring buffer of recent commands (one every HIST_EVERY cycles) for the lag-tolerant resync check
        self._hist_every = 5
        self._hist = np.zeros((max(1, int(cfg.resync_history_s / (cfg.cycle_s * self._hist_every))), NDOF))
        self._hist_n = 0
        self._hist_i = 0

    # ------------------------------------------------------------ state in

    @property
    def initialised(self) -> bool:
        return self.state != State.UNINITIALISED

    @property
    def active_chunk(self) -> Chunk | None:
        return self._chunk if self.state == State.TRACKING else None

    @property
    def waypoint_index(self) -> int:
        return self._k

    def reset(self, q_measured, now: float, gripper_width: float | None = None) -> None:
        """(Re)initialise from a measured position at rest (activation, resync); drops any chunk."""
        q = np.asarray(q_measured, float).reshape(NDOF)
        problem = measured_state_problem(q, self.q_min, self.q_max)
        if problem:  # the stream would command it
            raise ValueError(f"cannot reset onto {problem}")
        self.q, self.dq, self.ddq = q.copy(), np.zeros(NDOF), np.zeros(NDOF)
        self._set_current(self.q, self.dq, self.ddq)
        self._hist_n = self._hist_i = 0
        self._chunk = None
        self._need_target = False
        self.state = State.ESTOP if self.estop_engaged else State.HOLDING
        if gripper_width is not None and math.isfinite(gripper_width):
            self.gripper_width = self.gripper_target = float(np.clip(gripper_width, 0.0, C.GRIPPER_WIDTH_MAX))
        self._last_valid = now

    def observe(self, q_measured, now: float, gripper_width: float | None = None) -> bool:
        """Feed the measured arm state. Initialises the executor the first time; returns True on a resync."""
        q = np.asarray(q_measured, float).reshape(NDOF)
        if not np.all(np.isfinite(q)):
            return False
        problem = measured_state_problem(q, self.q_min, self.q_max)
        if problem:  # a sensor fault (no arm can be there): never resync to it, never command it
            self.last_reason = f"{problem}: ignored"
            return False
        if self.state == State.UNINITIALISED:
            self.reset(q, now, gripper_width)
            return False
        dev = float(np.max(np.abs(q - self.q)))
        if dev > self.config.resync_tolerance and self._hist_n:
            # a robot that lags its command queue is near an older command: not a jump
            dev = min(dev, float(np.min(np.max(np.abs(self._hist[: self._hist_n] - q), axis=1))))
        if dev > self.config.resync_tolerance:
            self.stats.resyncs += 1
            self.last_reason = (
                f"resync: measured state is {dev:.3f} rad from every command of the last "
                f"{self.config.resync_history_s} s (> {self.config.resync_tolerance} rad); "
                f"holding at the measured position"
            )
            self.reset(q, now, gripper_width)
            return True
        return False

    def resume_after_state_loss(
        self, q_measured, now: float, gripper_width: float | None = None, moved_tol: float = 0.02
    ) -> bool:
        """The arm's state is back after a gap in it (the stream was paused meanwhile). A robot more than
        ``moved_tol`` rad from the last command restarted or was moved: reset onto where it is (a resync, counted).
        Otherwise it is the same robot, held at the last command: restart at rest from there, no position jump.
        Returns True on a resync."""
        q = np.asarray(q_measured, float).reshape(NDOF)
        if self.state == State.UNINITIALISED or float(np.max(np.abs(q - self.q))) > moved_tol:
            self.reset(q, now, gripper_width)
            self.stats.resyncs += 1
            self.last_reason = "arm state back after a gap: stream restarted at rest from the measured pose"
            return True
        self.restart_from_rest("arm state back after a gap: stream restarted at rest")
        return False

    def restart_from_rest(self, reason: str, q_measured=None) -> None:
        """The command stream was interrupted (the robot held its last command and, as libfranka does, starts the
        next motion at rest from its measured pose): continue from ``q_measured`` (default: the last command) with
        zero velocity / acceleration, keeping the current chunk, which is re-targeted from there."""
        if self.state == State.UNINITIALISED:
            return
        self.stats.stream_restarts += 1
        self.last_reason = reason
        if q_measured is not None:
            q = np.asarray(q_measured, float).reshape(NDOF)
            if np.all(np.isfinite(q)) and np.max(np.abs(q - self.q)) <= self.config.resync_tolerance:
                self.q = q.copy()
        self.dq, self.ddq = np.zeros(NDOF), np.zeros(NDOF)
        self._set_current(self.q, self.dq, self.ddq)
        if self.state == State.TRACKING:
            self._need_target = True
        elif self.state == State.STOPPING:
            self.state = State.HOLDING

    def deactivate(self) -> None:
        """Forget the arm state (lifecycle deactivate): no command until the next ``observe``/``reset``."""
        self.state = State.UNINITIALISED
        self._chunk = None

    # ------------------------------------------------------------ commands in

    def set_chunk(self, chunk: Chunk, now: float) -> tuple[bool, str]:
        """Preempt the current motion with ``chunk`` (validated beforehand). Returns (accepted, reason)."""
        if self.state == State.UNINITIALISED:
            return self._reject("no arm state yet: chunk ignored")
        if self.estop_engaged:
            return self._reject("e-stop engaged: chunk ignored until released")
        t_abs = chunk.stamp + np.asarray(chunk.times, float)
        keep = t_abs >= now
        n_drop = int(np.count_nonzero(~keep))
        if not np.any(keep):
            self.stats.points_dropped_late += n_drop
            return self._reject(
                f"stale chunk: all {len(t_abs)} points lie in the past (latest {1e3 * (now - t_abs[-1]):.1f} ms ago)"
            )
        active = self._chunk if self.state == State.TRACKING else None
        if active is not None and chunk.stamped and active.stamped and chunk.stamp < active.stamp:
            # out of order: computed from an older observation than the chunk being executed
            self.stats.out_of_order += 1
            return self._reject(
                f"out-of-order chunk: stamped {1e3 * (active.stamp - chunk.stamp):.1f} ms before "
                f"the active chunk {active.chunk_id}; ignored"
            )
        self.stats.points_dropped_late += n_drop
        pos = np.clip(np.asarray(chunk.positions, float)[keep], self.q_lo, self.q_hi)  # [m, 7]
        vel = None if chunk.velocities is None else np.asarray(chunk.velocities, float)[keep]
        grip = None if chunk.gripper is None else np.asarray(chunk.gripper, float)[keep]
        t_abs = t_abs[keep]
        if self.state == State.TRACKING:
            self.stats.preemptions += 1
        self._chunk = Chunk(
            stamp=chunk.stamp,
            times=t_abs - chunk.stamp,
            positions=pos,
            velocities=vel,
            gripper=grip,
            source=chunk.source,
            chunk_id=chunk.chunk_id,
            stamped=chunk.stamped,
        )
        self._t_abs = t_abs
        self._v_targets = self._waypoint_velocities(t_abs, pos, vel)
        self._k = 0
        self._need_target = True
        self.state = State.TRACKING
        self._last_valid = now
        self.stats.chunks_accepted += 1
        return True, f"accepted {len(t_abs)} points" + (f" ({n_drop} late points dropped)" if n_drop else "")

    def set_target(
        self,
        q_goal,
        now: float,
        duration_s: float = 0.0,
        source: str = "target",
        chunk_id: int = 0,
        gripper_width: float | None = None,
    ) -> tuple[bool, str]:
        """Move to one joint position, as fast as the scaled limits allow (or in ``duration_s``)."""
        q_goal = np.asarray(q_goal, float).reshape(1, NDOF)
        grip = None if gripper_width is None else np.array([gripper_width], float)
        return self.set_chunk(
            Chunk(
                stamp=now,
                times=np.array([max(duration_s, 0.0)]),
                positions=q_goal,
                gripper=grip,
                source=source,
                chunk_id=chunk_id,
            ),
            now,
        )

    def note_rejection(self, reason: str) -> None:
        """Record a chunk rejected upstream (validation) for status."""
        self._reject(reason)

    def stop(self, reason: str) -> None:
        """Brake to rest within the scaled limits and hold (keeps the e-stop state if engaged)."""
        self.last_reason = reason
        if self.state in (State.TRACKING, State.HOLDING, State.STOPPING):
            self._chunk = None
            self.state = State.STOPPING if self.state != State.HOLDING else State.HOLDING

    def set_estop(self, engaged: bool) -> None:
        """Engage (brake as fast as the unscaled limits allow, then hold) or release the e-stop."""
        engaged = bool(engaged)
        if engaged and not self.estop_engaged:
            self.last_reason = "e-stop engaged"
            self._chunk = None
            if self.state != State.UNINITIALISED:
                self.state = State.ESTOP
        elif not engaged and self.estop_engaged:
            self.last_reason = "e-stop released"
            if self.state == State.ESTOP and self._at_rest():
                self.state = State.HOLDING
        self.estop_engaged = engaged

    # ------------------------------------------------------------ cycle

    def update(self, now: float) -> tuple[np.ndarray, np.ndarray]:
        """One control cycle: the next commanded (q[7], dq[7]). Raises if no arm state is known."""
        if self.state == State.UNINITIALISED:
            raise RuntimeError("ChunkExecutor.update before the arm state is known (call observe/reset first)")
        self.stats.cycles += 1
        if self.stats.cycles % self._hist_every == 0:
            self._hist[self._hist_i] = self.q
            self._hist_i = (self._hist_i + 1) % len(self._hist)
            self._hist_n = min(self._hist_n + 1, len(self._hist))
        cfg = self.config
        if self.state == State.TRACKING:
            if cfg.watchdog_timeout_s > 0 and now - self._last_valid > cfg.watchdog_timeout_s:
                self.stats.watchdog_stops += 1
                self.stop(
                    f"watchdog: no valid chunk or target for {now - self._last_valid:.3f} s "
                    f"(> {cfg.watchdog_timeout_s} s); braking to a stop"
                )
            else:
                self._advance(now)
        if self.state == State.HOLDING or (self.state == State.ESTOP and self._at_rest()):
            self.dq[:] = 0.0
            self.ddq[:] = 0.0
            if self.state == State.ESTOP and not self.estop_engaged:
                self.state = State.HOLDING
            self._step_gripper()
            return self.q.copy(), self.dq.copy()
        if self.state in (State.STOPPING, State.ESTOP):
            self._brake_target(estop=self.state == State.ESTOP)
        res = self._otg_update()
        if res not in (Result.Working, Result.Finished):
            self.stats.ruckig_errors += 1
            self.last_reason = f"ruckig error {res!r} in state {self.state}; braking"
            self.state = State.ESTOP if self.estop_engaged else State.STOPPING
            self._brake_target(estop=True)
            res = self._otg_update()
            if res not in (Result.Working, Result.Finished):  # cannot happen for a state within limits
                self.last_reason = f"ruckig error {res!r} while braking; holding"
                self.state = State.HOLDING
                self.dq[:] = 0.0
                self.ddq[:] = 0.0
                return self.q.copy(), self.dq.copy()
        out = self._out
        self.q = np.array(out.new_position)
        self.dq = np.array(out.new_velocity)
        self.ddq = np.array(out.new_acceleration)
        out.pass_to_input(self._inp)
        if res == Result.Finished:
            if self.state in (State.STOPPING, State.ESTOP):
                self.dq[:] = 0.0
                self.ddq[:] = 0.0
                self._set_current(self.q, self.dq, self.ddq)
                if self.state == State.STOPPING or not self.estop_engaged:
                    self.state = State.HOLDING
            elif self.state == State.TRACKING:
                if self._k >= len(self._t_abs) - 1:
                    self.state = State.HOLDING  # chunk done, at rest at its last point
                    self.dq[:] = 0.0
                    self.ddq[:] = 0.0
                    self._set_current(self.q, self.dq, self.ddq)
                else:
                    self._k += 1
                    self._need_target = True
        if self.guard is not None and self.state == State.TRACKING:
            reason = self.guard(self.q, self.dq)
            if reason:
                self.stats.guard_stops += 1
                self.stop(reason)
        self._step_gripper()
        return self.q.copy(), self.dq.copy()

    # ------------------------------------------------------------ internals

    def _otg_update(self):
        """Ruckig's update; its exceptions (RuckigError on numerically hard inputs, e.g. a minimum duration of an
        hour) become an error result, so the caller brakes instead of the 1 kHz loop dying."""
        try:
            return self._otg.update(self._inp, self._out)
        except RuckigError:
            return Result.Error

    def _reject(self, reason: str) -> tuple[bool, str]:
        self.stats.chunks_rejected += 1
        self.last_reason = reason
        return False, reason

    def _at_rest(self) -> bool:
        return not np.any(self.dq) and not np.any(self.ddq)

    def _set_current(self, q, dq, ddq) -> None:
        self._inp.current_position = list(map(float, q))
        self._inp.current_velocity = list(map(float, dq))
        self._inp.current_acceleration = list(map(float, ddq))

    def _step_gripper(self) -> None:
        step = self.config.gripper_speed * self.config.cycle_s
        self.gripper_width += min(max(self.gripper_target - self.gripper_width, -step), step)  # scalar: no numpy

    def _brake_distance(self, v: np.ndarray) -> np.ndarray:
        """Conservative distance to brake from |v| with zero initial acceleration (scaled limits)."""
        v = np.abs(v)
        return v * v / (2 * self.a_max) + v * self.a_max / self.j_max

    def _waypoint_velocities(self, t: np.ndarray, p: np.ndarray, given: np.ndarray | None) -> np.ndarray:
        """[n, 7] target velocity per waypoint: monotone central differences, 0 at extrema and at the end."""
        n = len(t)
        v = np.zeros_like(p)
        if given is not None:
            v[:] = np.nan_to_num(given)
        elif n >= 2:
            seg = np.diff(p, axis=0) / np.diff(t)[:, None]  # [n-1, 7]
            v[0] = seg[0]
            if n >= 3:
                central = (p[2:] - p[:-2]) / (t[2:] - t[:-2])[:, None]  # [n-2, 7]
                same = seg[:-1] * seg[1:] > 0
                v[1:-1] = np.where(same, central, 0.0)
        v[-1] = 0.0
        v = np.clip(v, -self.v_max, self.v_max)
        # never arrive so fast that braking would cross a position limit
        room = np.where(v > 0, self.q_max - p, p - self.q_min) - 0.5 * self.config.position_margin
        room = np.maximum(room, 0.0)
        a, j = self.a_max, self.j_max
        # largest v with v^2/(2a) + v a / j <= room
        v_cap = a * (-a / j + np.sqrt((a / j) ** 2 + 2 * room / a))
        return np.sign(v) * np.minimum(np.abs(v), v_cap)

    def _advance(self, now: float) -> None:
        """Switch to the waypoint whose turn it is; set a new Ruckig target when it changed."""
        n = len(self._t_abs)
        while self._k < n - 1 and now >= self._t_abs[self._k]:
            self._k += 1
            self._need_target = True
        if self._need_target:
            self._position_target(now)
            self._need_target = False
        if self._chunk is not None and self._chunk.gripper is not None:
            self.gripper_target = min(max(float(self._chunk.gripper[self._k]), 0.0), C.GRIPPER_WIDTH_MAX)

    def _position_target(self, now: float) -> None:
        k = self._k
        qt = self._chunk.positions[k]
        vt = self._v_targets[k].copy()
        T = max(float(self._t_abs[k] - now), 0.0)
        # approach consistency: a target velocity against the remaining motion would need a wind-up
        d = qt - self.q
        if T > 2 * self.config.cycle_s:
            v_cons = 2.0 * d / T - self.dq  # constant-acceleration arrival velocity
            ok = (vt * d > 0) & (v_cons * d > 0)
            vt = np.where(ok, np.sign(vt) * np.minimum(np.abs(vt), np.abs(v_cons)), 0.0)
        else:
            vt = np.where(vt * d > 0, vt, 0.0)
        inp = self._inp
        inp.control_interface = ControlInterface.Position
        inp.max_velocity = self._v_list
        inp.max_acceleration = self._a_list
        inp.max_jerk = self._j_list
        inp.target_position = qt.tolist()
        inp.target_acceleration = [0.0] * NDOF
        inp.minimum_duration = T if T > 0 else None
        inp.target_velocity = vt.tolist()
        if not self._within_limits_after_calc():
            inp.target_velocity = [0.0] * NDOF  # pass this waypoint at rest rather than overshoot a limit
            if not self._within_limits_after_calc():
                self.stop(f"waypoint {k} of chunk {self._chunk.chunk_id} would cross a joint position limit; braking")

    def _within_limits_after_calc(self) -> bool:
        """Compute the trajectory for the current input and check its position extrema against the limits."""
        try:
            traj_ok = self._otg.calculate(self._inp, self._check_traj)
        except RuckigError:  # e.g. a huge minimum_duration: no trajectory, treat as infeasible
            return False
        if traj_ok not in (Result.Working, Result.Finished):
            return False
        ext = self._check_traj.position_extrema
        lo = np.array([e.min for e in ext])
        hi = np.array([e.max for e in ext])
        return bool(np.all(lo >= self.q_min) and np.all(hi <= self.q_max))

    def _brake_target(self, estop: bool) -> None:
        inp = self._inp
        inp.control_interface = ControlInterface.Velocity
        inp.target_velocity = [0.0] * NDOF
        inp.target_acceleration = [0.0] * NDOF
        inp.minimum_duration = None
        inp.max_velocity = self._v_full if estop else self._v_list
        inp.max_acceleration = self._a_estop if estop else self._a_list
        inp.max_jerk = self._j_estop if estop else self._j_list

    # ------------------------------------------------------------ status

    def status(self) -> dict:
        ch = self._chunk if self.state == State.TRACKING else None
        return {
            "state": self.state,
            "estop": self.estop_engaged,
            "active_chunk": None
            if ch is None
            else {"id": ch.chunk_id, "source": ch.source, "points": int(len(self._t_abs)), "waypoint": int(self._k)},
            "last_reason": self.last_reason,
            "stats": dict(self.stats.__dict__),
        }
