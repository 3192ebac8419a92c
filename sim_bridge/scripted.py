"""Scripted expert motions for the simulated Panda: IK to task objects and smooth 1 kHz joint streams.

Pure MuJoCo + numpy (no rclpy, no torch), usable by ``vivla demo`` and by data generation:

* :func:`solve_ik`: damped-least-squares IK of the ``tcp`` site (position + orientation) on a scratch
  ``MjData`` of a scene model, with a posture term toward ``Q_HOME`` and joint limits respected.
* :class:`JointScript`: a sequence of min-jerk joint segments (zero velocity and acceleration at each
  waypoint, so the stream is continuous in acceleration and well inside Franka's velocity / acceleration /
  jerk limits) plus gripper events, sampled one command per 1 ms cycle.
* :func:`touch_script`: home -> above the object -> down onto it -> up -> home, gripper closed on the way.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from sim_bridge.tasks import Layout
from vivla_ros import constants as C

N_ARM = len(C.ARM_JOINTS)
Q_MIN = np.array(C.Q_MIN)
Q_MAX = np.array(C.Q_MAX)


def _arm_indices(model: mujoco.MjModel) -> tuple[np.ndarray, np.ndarray]:
    jids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n) for n in C.ARM_JOINTS]
    return np.array([model.jnt_qposadr[j] for j in jids]), np.array([model.jnt_dofadr[j] for j in jids])


def tcp_pose(model: mujoco.MjModel, q) -> tuple[np.ndarray, np.ndarray]:
    """TCP position (3,) and rotation matrix (3, 3) for arm joints ``q`` (fingers and objects at defaults)."""
    d = mujoco.MjData(model)
    qadr, _ = _arm_indices(model)
    d.qpos[qadr] = q
    mujoco.mj_kinematics(model, d)
    site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "tcp")
    return d.site_xpos[site].copy(), d.site_xmat[site].reshape(3, 3).copy()


def solve_ik(
    model: mujoco.MjModel,
    target_pos,
    target_rot=None,
    q0=None,
    *,
    iters: int = 300,
    tol: float = 1e-4,
    damping: float = 0.05,
    posture_gain: float = 0.05,
) -> tuple[np.ndarray, float]:
    """Arm joints that put the ``tcp`` site at ``target_pos`` with rotation ``target_rot`` (default: the home
    orientation, hand pointing down). Returns (q (7,), final position error in m)."""
    d = mujoco.MjData(model)
    qadr, dadr = _arm_indices(model)
    site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "tcp")
    q_home = np.array(C.Q_HOME)
    if target_rot is None:
        target_rot = tcp_pose(model, q_home)[1]
    q = np.array(q_home if q0 is None else q0, dtype=float)
    target_pos = np.asarray(target_pos, dtype=float)
    jacp = np.zeros((3, model.nv))
    jacr = np.zeros((3, model.nv))
    err_pos = np.inf
    for _ in range(iters):
        d.qpos[qadr] = q
        mujoco.mj_kinematics(model, d)
        mujoco.mj_comPos(model, d)
        pos, rot = d.site_xpos[site], d.site_xmat[site].reshape(3, 3)
        e_pos = target_pos - pos
        e_rot = 0.5 * sum(np.cross(rot[:, i], target_rot[:, i]) for i in range(3))
        err_pos = float(np.linalg.norm(e_pos))
        if err_pos < tol and np.linalg.norm(e_rot) < 10 * tol:
            break
        mujoco.mj_jacSite(model, d, jacp, jacr, site)
        J = np.vstack([jacp[:, dadr], jacr[:, dadr]])  # [6, 7]
        e = np.concatenate([e_pos, e_rot])
        JJt = J @ J.T + damping**2 * np.eye(6)
        dq = J.T @ np.linalg.solve(JJt, e)
        null = np.eye(N_ARM) - np.linalg.pinv(J) @ J
        dq += null @ (posture_gain * (q_home - q))
        step = np.linalg.norm(dq)
        if step > 0.2:
            dq *= 0.2 / step
        q = np.clip(q + dq, Q_MIN + 0.02, Q_MAX - 0.02)
    return q, err_pos


@dataclass
class JointScript:
    """Min-jerk segments between joint waypoints, with gripper width events, sampled at 1 kHz."""

    #: waypoints (7,) each; the first is where the arm starts
    waypoints: list[np.ndarray]
    #: duration of each segment (len(waypoints) - 1), s
    durations: list[float]
    #: (time s, gripper width m) events
    gripper: list[tuple[float, float]] = field(default_factory=list)

    def __post_init__(self) -> None:
        if len(self.waypoints) < 2 or len(self.durations) != len(self.waypoints) - 1:
            raise ValueError(
                f"JointScript needs >= 2 waypoints and one duration per segment, got "
                f"{len(self.waypoints)} waypoints and {len(self.durations)} durations"
            )
        if any(t < C.CONTROL_PERIOD_S for t in self.durations):
            raise ValueError(f"JointScript durations must be >= {C.CONTROL_PERIOD_S}, got {self.durations!r}")
        self.waypoints = [np.asarray(w, dtype=float).reshape(N_ARM) for w in self.waypoints]

    @property
    def duration_s(self) -> float:
        return float(sum(self.durations))

    @property
    def n_cycles(self) -> int:
        return int(round(self.duration_s / C.CONTROL_PERIOD_S))

    def sample(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Command of cycle ``k`` (1 = the first cycle after the start): positions (7,), velocities (7,)."""
        t = min(max(k, 0), self.n_cycles) * C.CONTROL_PERIOD_S
        for w0, w1, T in zip(self.waypoints[:-1], self.waypoints[1:], self.durations):
            if t <= T + 1e-12:
                s = min(t / T, 1.0)
                p = 10 * s**3 - 15 * s**4 + 6 * s**5
                v = (30 * s**2 - 60 * s**3 + 30 * s**4) / T
                return w0 + (w1 - w0) * p, (w1 - w0) * v
            t -= T
        return self.waypoints[-1].copy(), np.zeros(N_ARM)

    def gripper_at(self, k: int) -> float | None:
        """The gripper width event that falls on cycle ``k``, if any."""
        for t, w in self.gripper:
            if int(round(t / C.CONTROL_PERIOD_S)) == k:
                return w
        return None

    def peak_rates(self) -> tuple[np.ndarray, np.ndarray]:
        """Peak |velocity| and |acceleration| per joint over the script (min-jerk closed form)."""
        v = np.zeros(N_ARM)
        a = np.zeros(N_ARM)
        for w0, w1, T in zip(self.waypoints[:-1], self.waypoints[1:], self.durations):
            dist = np.abs(w1 - w0)
            v = np.maximum(v, 1.875 * dist / T)
            a = np.maximum(a, 5.7735 * dist / T**2)
        return v, a


def segment_time(q0, q1, speed: float = 0.6, min_s: float = 0.6) -> float:
    """A min-jerk duration that keeps the peak joint speed under ``speed`` rad/s."""
    return max(min_s, 1.875 * float(np.max(np.abs(np.asarray(q1) - np.asarray(q0)))) / speed)


def touch_script(
    model: mujoco.MjModel,
    layout: Layout,
    obj: str,
    q_start=None,
    *,
    hover: float = 0.12,
    press: float = 0.008,
    speed: float = 0.6,
) -> JointScript:
    """Reach above ``obj``, touch its top with the closed gripper, lift, return home."""
    q_home = np.array(C.Q_HOME)
    q_start = q_home if q_start is None else np.asarray(q_start, dtype=float)
    placed = layout.get(obj)
    top = np.array(placed.position) + np.array([0.0, 0.0, placed.spec.half_height])
    q_above, _ = solve_ik(model, top + [0.0, 0.0, hover], q0=q_home)
    q_touch, _ = solve_ik(model, top - [0.0, 0.0, press], q0=q_above)
    wps = [q_start, q_above, q_touch, q_above, q_home]
    durs = [segment_time(a, b, speed) for a, b in zip(wps[:-1], wps[1:])]
    durs[1] = durs[2] = max(durs[1], 1.0)  # slow down near the object
    return JointScript(wps, durs, gripper=[(0.05, 0.0), (sum(durs), C.GRIPPER_WIDTH_MAX)])
