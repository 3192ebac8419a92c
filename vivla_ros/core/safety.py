"""Chunk validation and the workspace guard (ROS-free).

``ChunkValidator.validate`` turns the plain content of a trajectory_msgs/JointTrajectory (joint names,
per-point positions / velocities / times) into a ``smoothing.Chunk`` or a rejection with a reason:
NaN/inf, unknown / duplicate / missing joint names, wrong lengths, non-increasing or negative times, too many
points, positions outside the joint limits (clamped or rejected, by ``out_of_limits``), and waypoints whose
end effector (Pinocchio FK) lies below the table or outside the workspace box (the chunk rejected, or truncated
before the first such waypoint, by ``outside_workspace``).

``WorkspaceGuard`` is the per-cycle check of the streamed command: it looks ahead by the braking distance
of each joint and reports a reason once the end effector would leave the box (the executor then stops).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from vivla_ros import constants as C
from vivla_ros.core.smoothing import Chunk

NDOF = len(C.ARM_JOINTS)


@dataclass
class SafetyConfig:
    """What a chunk must satisfy to be executed."""

    #: most points a chunk may hold
    max_points: int = 256
    #: s, latest time_from_start a chunk may ask for
    max_horizon_s: float = 30.0
    #: "clamp" positions outside the joint limits into them, or "reject" the chunk
    out_of_limits: str = "reject"
    #: rad of slack beyond the joint limits still accepted (and clamped) in "reject" mode
    limit_tolerance: float = 1e-3
    #: check the end effector of every waypoint against the workspace box and the table
    check_workspace: bool = True
    #: a waypoint whose end effector leaves the box / goes below the table: "reject" the chunk, or "truncate" it
    #: to the waypoints before the first such one (a chunk whose first waypoint is outside is still rejected)
    outside_workspace: str = "reject"
    #: m, table top height in panda_link0
    table_height: float = C.TABLE_HEIGHT
    #: m, clearance kept above the table by the end effector
    table_margin: float = 0.01
    #: m, workspace box lower corner (x, y, z) in panda_link0
    workspace_min: tuple[float, float, float] = C.WORKSPACE_MIN
    #: m, workspace box upper corner (x, y, z) in panda_link0
    workspace_max: tuple[float, float, float] = C.WORKSPACE_MAX

    def __post_init__(self) -> None:
        if not 1 <= int(self.max_points) <= 100_000:
            raise ValueError(f"max_points must lie in [1, 100000], got {self.max_points!r}")
        if not (self.max_horizon_s > 0 and math.isfinite(self.max_horizon_s)):
            raise ValueError(f"max_horizon_s must be finite and > 0, got {self.max_horizon_s!r}")
        if self.out_of_limits not in ("clamp", "reject"):
            raise ValueError(f"out_of_limits must be 'clamp' or 'reject', got {self.out_of_limits!r}")
        if self.outside_workspace not in ("reject", "truncate"):
            raise ValueError(f"outside_workspace must be 'reject' or 'truncate', got {self.outside_workspace!r}")
        if not 0.0 <= self.limit_tolerance < 0.1:
            raise ValueError(f"limit_tolerance must lie in [0, 0.1) rad, got {self.limit_tolerance!r}")
        if (
            len(self.workspace_min) != 3
            or len(self.workspace_max) != 3
            or any(not (lo < hi) for lo, hi in zip(self.workspace_min, self.workspace_max))
        ):
            raise ValueError(
                f"workspace box must be 3 increasing pairs, got {self.workspace_min!r} .. {self.workspace_max!r}"
            )
        if not self.table_margin >= 0.0:
            raise ValueError(f"table_margin must be >= 0 m, got {self.table_margin!r}")

    @property
    def z_floor(self) -> float:
        return max(self.workspace_min[2], self.table_height + self.table_margin)


@dataclass
class Validation:
    ok: bool
    reason: str = ""
    chunk: Chunk | None = None
    #: True when positions were clamped into the joint limits
    clamped: bool = False
    #: waypoints dropped from the end of the chunk (outside_workspace="truncate")
    truncated: int = 0


def workspace_violation(p: np.ndarray, cfg: SafetyConfig) -> str:
    """'' if the end-effector position ``p`` [3] is inside the box and above the table, else why not."""
    if p[2] < cfg.z_floor:
        return f"end effector z={p[2]:.3f} m below the table floor {cfg.z_floor:.3f} m"
    lo, hi = cfg.workspace_min, cfg.workspace_max
    for i, axis in enumerate("xyz"):
        if not lo[i] <= p[i] <= hi[i]:
            return f"end effector {axis}={p[i]:.3f} m outside the workspace [{lo[i]}, {hi[i]}] m"
    return ""


class ChunkValidator:
    """Checks and converts the content of a JointTrajectory; ``kinematics`` enables the workspace check."""

    def __init__(
        self,
        config: SafetyConfig | None = None,
        kinematics=None,
        q_min: Sequence[float] = C.Q_MIN,
        q_max: Sequence[float] = C.Q_MAX,
    ) -> None:
        self.config = config or SafetyConfig()
        self.kin = kinematics
        self.q_min = np.asarray(q_min, float)
        self.q_max = np.asarray(q_max, float)

    def validate(
        self,
        joint_names: Sequence[str],
        times: Sequence[float],
        positions: Sequence[Sequence[float]],
        velocities: Sequence[Sequence[float]] | None = None,
        stamp: float = 0.0,
        chunk_id: int = 0,
        source: str = "chunk",
    ) -> Validation:
        """``positions[i]`` / ``velocities[i]`` follow ``joint_names``; ``times`` relative to ``stamp`` (s)."""
        cfg = self.config
        names = list(joint_names)
        unknown = [n for n in names if n not in C.CHUNK_JOINTS]
        if unknown:
            return Validation(False, f"unknown joint names {unknown}; expected {list(C.CHUNK_JOINTS)}")
        if len(set(names)) != len(names):
            return Validation(False, f"duplicate joint names in {names}")
        missing = [n for n in C.ARM_JOINTS if n not in names]
        if missing:
            return Validation(False, f"missing joint names {missing}")
        n = len(positions)
        if n == 0:
            return Validation(False, "chunk has no points")
        if n > cfg.max_points:
            return Validation(False, f"chunk has {n} points, more than max_points={cfg.max_points}")
        if len(times) != n:
            return Validation(False, f"{len(times)} times for {n} points")
        rows = [len(p) for p in positions]
        if any(r != len(names) for r in rows):
            bad = next(i for i, r in enumerate(rows) if r != len(names))
            return Validation(False, f"point {bad} has {rows[bad]} positions for {len(names)} joint names")
        vel = None
        if velocities is not None and any(len(v) for v in velocities):
            if len(velocities) != n or any(len(v) != len(names) for v in velocities):
                return Validation(
                    False,
                    f"velocities must be empty or one value per joint for every point "
                    f"(got lengths {[len(v) for v in velocities]})",
                )
            vel = np.asarray(velocities, float)
        P = np.asarray(positions, float)  # [n, len(names)]
        t = np.asarray(times, float)  # [n]
        if not (
            np.all(np.isfinite(P))
            and np.all(np.isfinite(t))
            and math.isfinite(stamp)
            and (vel is None or np.all(np.isfinite(vel)))
        ):
            return Validation(False, "chunk contains NaN or inf")
        if t[0] < 0:
            return Validation(False, f"negative time_from_start {t[0]:.4f} s")
        if n > 1 and np.any(np.diff(t) <= 0):
            i = int(np.argmax(np.diff(t) <= 0))
            return Validation(False, f"times not strictly increasing at point {i + 1} ({t[i]:.4f} -> {t[i + 1]:.4f} s)")
        if t[-1] > cfg.max_horizon_s:
            return Validation(
                False, f"chunk ends {t[-1]:.2f} s after its stamp, beyond max_horizon_s={cfg.max_horizon_s}"
            )
        idx = [names.index(j) for j in C.ARM_JOINTS]
        q = P[:, idx]  # [n, 7]
        dq = None if vel is None else vel[:, idx]
        clamped = False
        tol = cfg.limit_tolerance
        outside = (q < self.q_min - tol) | (q > self.q_max + tol)
        if np.any(outside):
            if cfg.out_of_limits == "reject":
                i, j = map(int, np.argwhere(outside)[0])
                return Validation(
                    False,
                    f"point {i} {C.ARM_JOINTS[j]}={q[i, j]:.4f} rad outside the joint limits "
                    f"[{self.q_min[j]}, {self.q_max[j]}] (out_of_limits=reject)",
                )
            clamped = True
        q = np.clip(q, self.q_min, self.q_max)
        grip = None
        if C.GRIPPER_CHANNEL in names:
            finger = P[:, names.index(C.GRIPPER_CHANNEL)]
            grip = np.clip(2.0 * finger, 0.0, C.GRIPPER_WIDTH_MAX)  # width = 2 x finger position
        notes = ["clamped into the joint limits"] if clamped else []
        keep = n
        if cfg.check_workspace and self.kin is not None:
            for i in range(n):
                why = workspace_violation(self.kin.position(q[i]), cfg)
                if why:
                    if cfg.outside_workspace == "reject" or i == 0:
                        return Validation(False, f"point {i}: {why}")
                    keep = i
                    notes.append(f"truncated to {i} of {n} points: point {i}: {why}")
                    break
        if keep < n:
            t, q = t[:keep], q[:keep]
            dq = None if dq is None else dq[:keep]
            grip = None if grip is None else grip[:keep]
        chunk = Chunk(
            stamp=float(stamp), times=t, positions=q, velocities=dq, gripper=grip, source=source, chunk_id=chunk_id
        )
        return Validation(True, "; ".join(notes), chunk, clamped, n - keep)


class WorkspaceGuard:
    """Per-cycle look-ahead workspace check of a commanded state (callable as the executor's guard)."""

    def __init__(self, kinematics, config: SafetyConfig | None = None, safety_factor: float = 0.5) -> None:
        self.kin = kinematics
        self.config = config or SafetyConfig()
        self.a = np.asarray(C.DDQ_MAX) * safety_factor
        self.j = np.asarray(C.DDDQ_MAX) * safety_factor
        self._two_a, self._a_over_j = 2 * self.a, self.a / self.j  # per-cycle constants (this runs at 1 kHz)

    def __call__(self, q: np.ndarray, dq: np.ndarray) -> str | None:
        """A reason when the end effector, one braking distance ahead, leaves the box (or moves further out)."""
        if not self.config.check_workspace:
            return None
        horizon = np.abs(dq) / self._two_a + self._a_over_j  # s, ~ half the braking time + jerk ramp
        p_ahead = self.kin.position(q + dq * horizon)
        d_ahead = outside_distance(p_ahead, self.config)
        if d_ahead <= 0.0:
            return None
        d_now = outside_distance(self.kin.position(q), self.config)
        if d_ahead > d_now + 1e-6:  # leaving, or moving further out (a start outside may still move back in)
            return f"workspace guard: {workspace_violation(p_ahead, self.config)} within the braking distance; stopping"
        return None


def outside_distance(p: np.ndarray, cfg: SafetyConfig) -> float:
    """m by which ``p`` [3] lies outside the workspace box / above-table region (0 inside)."""
    x, y, z = float(p[0]), float(p[1]), float(p[2])
    (x0, y0, _), (x1, y1, z1) = cfg.workspace_min, cfg.workspace_max
    if x0 <= x <= x1 and y0 <= y <= y1 and cfg.z_floor <= z <= z1:  # inside: the norm below is exactly 0 (1 kHz)
        return 0.0
    lo = np.array([cfg.workspace_min[0], cfg.workspace_min[1], cfg.z_floor])
    hi = np.asarray(cfg.workspace_max, float)
    return float(np.linalg.norm(np.maximum(lo - p, 0.0) + np.maximum(p - hi, 0.0)))
