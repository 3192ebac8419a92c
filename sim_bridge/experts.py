"""Scripted-expert pieces that need neither torch nor rclpy: Cartesian waypoint plans and a generic arm IK.

A plan is a list of :class:`Waypoint` s for the embodiment's *tool point* (Franka: ``panda_hand_tcp`` between
the fingertips; UR5: the ``tool0`` flange; Allegro hand: the middle fingertip), in the table frame
(= ``panda_link0`` = world). It is built from the task's steps and the object layout, one primitive per
step, so every task of the suite that is made of these primitives gets an expert:

* ``Touch(obj)``: above the object -> press down onto its top -> back up;
* ``PushedTo(obj, goal)``: above a point behind the object (seen from the goal) -> down to pushing height ->
  straight through to the goal (the push segment carries a *stop condition*: the runner stops the push once
  the object's centre is within ``stop_tol`` of the goal) -> back up;
* ``Lifted`` / ``PlacedOn`` (pick and place, Franka only): open -> above -> down around the object ->
  close -> lift -> above the support -> down -> open -> up.

Segments are straight lines with a minimum-jerk time law (zero velocity at both ends); the runners in
``vivla_ros.learning.experts`` resolve them with inverse kinematics and stream them through the controller's
Ruckig core. :class:`ArmIK` is a damped-least-squares IK for any fixed-base URDF arm (used for the UR5;
the Franka uses ``vivla_ros.core.kinematics.PandaKinematics``, the deployment kinematics).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim_bridge.tasks import Layout, Lifted, PlacedOn, PushedTo, TaskSpec, Touch
from vivla_ros import constants as C

#: families whose expert works for each embodiment (the hand and the UR5 have no gripper)
FAMILIES_BY_EMBODIMENT: dict[str, tuple[str, ...]] = {
    "panda": ("touch", "push", "lift", "pick_place"),
    "ur5": ("touch", "push"),
    "allegro_hand": ("touch", "push"),
}


@dataclass(frozen=True)
class PlanConfig:
    """Geometry and speeds of the scripted plans."""

    #: m above an object's top for approach / retreat points
    hover: float = 0.08
    #: m the tool point presses below an object's top when touching it
    press: float = 0.008
    #: m/s, Cartesian speed that sets segment durations
    speed: float = 0.25
    #: s, shortest segment
    min_duration: float = 0.5
    #: m, tool-point height above the table while pushing (>= 1.5 cm over the controller's 1 cm floor)
    push_height: float = 0.028
    #: m, clearance between the tool point and the object's face at the start of a push
    push_clearance: float = 0.03
    #: m, the push stops once the object's centre is this close (xy) to the goal
    push_stop_tol: float = 0.012
    #: m/s, Cartesian speed of the push segment itself (slower: keeps the object under control)
    push_speed: float = 0.12
    #: m, distance the tool point stays behind the object's centre at the nominal end of a push
    push_behind: float = 0.0
    #: s, pause after a grasp closes / a release opens
    gripper_pause: float = 0.9

    def __post_init__(self) -> None:
        for f in (
            "hover",
            "press",
            "speed",
            "min_duration",
            "push_height",
            "push_clearance",
            "push_stop_tol",
            "push_speed",
            "gripper_pause",
        ):
            v = getattr(self, f)
            if not (v > 0 and math.isfinite(v)):
                raise ValueError(f"PlanConfig.{f} must be finite and > 0, got {v!r}")


@dataclass(frozen=True)
class Waypoint:
    """One segment end of a plan: reach ``pos`` (tool point, m) in ``duration`` s with the gripper at ``gripper``."""

    #: (3,) tool-point target in the table frame, m
    pos: tuple[float, float, float]
    #: s to get there from the previous waypoint (minimum-jerk straight line)
    duration: float
    #: gripper width, m (ignored by embodiments without a gripper)
    gripper: float = 0.0
    #: (object, goal, tolerance m): stop this segment once the object is that close (xy) to the goal
    stop_when: tuple[str, str, float] | None = None
    #: what this segment does (for logs)
    label: str = ""


def supported(task: TaskSpec, embodiment: str) -> bool:
    """Whether the scripted expert handles ``task`` with ``embodiment``."""
    return task.family in FAMILIES_BY_EMBODIMENT.get(embodiment, ())


def _dur(a, b, speed: float, cfg: PlanConfig) -> float:
    return max(cfg.min_duration, float(np.linalg.norm(np.asarray(b) - np.asarray(a))) / speed)


def _top(layout: Layout, name: str) -> tuple[np.ndarray, float]:
    o = layout.get(name)
    p = np.array(o.position, float)
    return p, float(p[2] + o.spec.half_height)


def plan_task(
    task: TaskSpec,
    layout: Layout,
    start: np.ndarray,
    embodiment: str = "panda",
    config: PlanConfig | None = None,
    positions: dict[str, np.ndarray] | None = None,
    from_step: int = 0,
) -> list[Waypoint]:
    """Waypoints for the tool point, from ``start`` (3,), solving ``task`` in ``layout``.

    ``positions`` (object name -> current (3,) position) overrides the layout's (e.g. the live sim state);
    ``from_step`` skips the task steps already done (re-planning after a failed push).
    Raises ValueError for a task this expert cannot do with ``embodiment``.
    """
    cfg = config or PlanConfig()
    if not supported(task, embodiment):
        raise ValueError(f"no scripted expert for task {task.name!r} (family {task.family!r}) with {embodiment!r}")
    positions = positions or {}

    def pos(name: str) -> np.ndarray:
        return np.asarray(positions.get(name, layout.get(name).position), float)

    def top(name: str) -> float:
        return float(pos(name)[2] + layout.get(name).spec.half_height)

    closed, opened = 0.0, C.GRIPPER_WIDTH_MAX
    has_gripper = embodiment == "panda"
    grip = closed
    out: list[Waypoint] = []
    cur = np.asarray(start, float)

    def go(p, speed=cfg.speed, gripper=None, stop=None, label="", duration=None):
        nonlocal cur, grip
        p = np.asarray(p, float)
        grip = grip if gripper is None else gripper
        d = duration if duration is not None else _dur(cur, p, speed, cfg)
        out.append(Waypoint(tuple(map(float, p)), float(d), grip if has_gripper else 0.0, stop, label))
        cur = p

    picked: str | None = None
    for step in task.steps[from_step:]:
        if isinstance(step, Touch):
            p, z = pos(step.obj), top(step.obj)
            go([p[0], p[1], z + cfg.hover], gripper=closed, label=f"above {step.obj}")
            go([p[0], p[1], z - cfg.press], speed=0.5 * cfg.speed, label=f"touch {step.obj}")
            go([p[0], p[1], z + cfg.hover], label="retreat")
        elif isinstance(step, PushedTo):
            p, g = pos(step.obj), pos(step.goal)
            d = g[:2] - p[:2]
            n = float(np.linalg.norm(d))
            d = d / n if n > 1e-6 else np.array([1.0, 0.0])
            r = layout.get(step.obj).spec.footprint_radius
            pre = p[:2] - d * (r + cfg.push_clearance)
            end = g[:2] - d * cfg.push_behind
            h = cfg.push_height
            go([pre[0], pre[1], h + cfg.hover], gripper=closed, label=f"behind {step.obj}")
            go([pre[0], pre[1], h], speed=0.5 * cfg.speed, label="down to push height")
            tol = min(cfg.push_stop_tol, 0.5 * step.radius)
            go([end[0], end[1], h], speed=cfg.push_speed, stop=(step.obj, step.goal, tol), label=f"push to {step.goal}")
            go([cur[0], cur[1], h + cfg.hover], label="retreat")
        elif isinstance(step, Lifted):
            if not has_gripper:
                raise ValueError(f"{embodiment!r} has no gripper: cannot lift")
            p, z = pos(step.obj), top(step.obj)
            hh = layout.get(step.obj).spec.half_height
            go([p[0], p[1], z + cfg.hover], gripper=opened, label=f"above {step.obj}")
            go([p[0], p[1], p[2] + 0.1 * hh], speed=0.5 * cfg.speed, label=f"around {step.obj}")
            go(cur, gripper=closed, duration=cfg.gripper_pause, label="grasp")
            lift = max(step.height + 0.04, cfg.hover)
            go([p[0], p[1], p[2] + lift], speed=0.5 * cfg.speed, label="lift")
            picked = step.obj
        elif isinstance(step, PlacedOn):
            if picked != step.obj:
                raise ValueError(f"task {task.name!r}: PlacedOn({step.obj}) needs a preceding Lifted({step.obj})")
            s, zs = pos(step.support), top(step.support)
            hh = layout.get(step.obj).spec.half_height
            carry = max(cur[2], zs + 2 * hh + 0.04)
            go([s[0], s[1], carry], label=f"over {step.support}")
            go([s[0], s[1], zs + hh + 0.004], speed=0.4 * cfg.speed, label="lower")
            go(cur, gripper=opened, duration=cfg.gripper_pause, label="release")
            go([s[0], s[1], zs + hh + cfg.hover], label="retreat")
            picked = None
        else:  # pragma: no cover - new condition types need a primitive here
            raise ValueError(f"no expert primitive for condition {step!r}")
    return out


def replannable(task: TaskSpec, from_step: int) -> bool:
    """Whether the remaining steps can simply be planned again from the live state (touch / push only)."""
    return all(isinstance(s, (Touch, PushedTo)) for s in task.steps[from_step:])


def start_offset(seed: int, n: int, max_offset: float = 0.15) -> np.ndarray:
    """A seeded start-pose offset: ``n`` values uniform in [-max_offset, max_offset] (rad per joint for the arms,
    scaled to metres for the floating hand). Deterministic in ``seed``; every embodiment draws it the same way."""
    if not max_offset >= 0:
        raise ValueError(f"max_offset must be >= 0, got {max_offset!r}")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, 0x57A27]))
    return rng.uniform(-max_offset, max_offset, size=int(n))


class DartNoise:
    """DART-style command noise (Laskey et al. 2017): a smooth per-channel offset added to the command the
    expert *executes*, while the recorded label stays the expert's own command.

    Each channel is the sum of two sinusoids (0.2-0.6 Hz, random phase) of total amplitude ``amplitude``, faded
    in over ``ramp_s`` with a minimum-jerk law, so the perturbed stream keeps well inside Franka's velocity,
    acceleration and jerk limits (at 0.02 rad: under 0.08 rad/s, 0.3 rad/s^2).
    """

    def __init__(self, n: int, amplitude: float, seed: int, ramp_s: float = 1.0):
        if not amplitude >= 0:
            raise ValueError(f"DART amplitude must be >= 0, got {amplitude!r}")
        rng = np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, 0xDA27]))
        self.amplitude, self.ramp_s = float(amplitude), float(ramp_s)
        self.freq = rng.uniform(0.2, 0.6, size=(2, n))
        self.phase = rng.uniform(0.0, 2 * np.pi, size=(2, n))
        self.t0: float | None = None

    def __call__(self, t: float) -> np.ndarray:
        """The offset at sim time ``t`` (the first call sets the start)."""
        if self.t0 is None:
            self.t0 = t
        tau = t - self.t0
        env = float(min_jerk(np.array(tau / self.ramp_s))) if self.ramp_s > 0 else 1.0
        return 0.5 * self.amplitude * env * np.sin(2 * np.pi * self.freq * tau + self.phase).sum(0)


def min_jerk(s: np.ndarray) -> np.ndarray:
    """Minimum-jerk time law: s in [0, 1] -> fraction of the path, zero velocity/acceleration at both ends."""
    s = np.clip(s, 0.0, 1.0)
    return s**3 * (10 - 15 * s + 6 * s * s)


def densify(start: np.ndarray, end: np.ndarray, duration: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Points of a straight segment every ``dt`` s (min-jerk timing) -> (times [n] in (0, duration], points [n, 3])."""
    n = max(1, int(math.ceil(duration / dt - 1e-9)))
    t = np.linspace(duration / n, duration, n)
    f = min_jerk(t / duration)[:, None]
    return t, np.asarray(start, float)[None] + f * (np.asarray(end, float) - np.asarray(start, float))[None]


# ------------------------------------------------------------------------------------------ generic arm IK
class ArmIK:
    """Damped-least-squares position + orientation IK for a fixed-base URDF arm (Pinocchio).

    ``solve(pos (3,), rot (3, 3), q_seed) -> (q, ok)``; joint limits clamp every iterate.
    """

    def __init__(
        self,
        urdf: str,
        ee_frame: str,
        damping: float = 1e-3,
        max_iters: int = 200,
        pos_tol: float = 2e-4,
        rot_tol: float = 2e-3,
        max_step: float = 0.3,
    ):
        import pinocchio as pin

        self._pin = pin
        self.model = pin.buildModelFromUrdf(str(urdf))
        if not self.model.existFrame(ee_frame):
            raise ValueError(f"URDF {urdf} has no frame {ee_frame!r}")
        self.fid = self.model.getFrameId(ee_frame)
        self.data = self.model.createData()
        self.q_min = np.maximum(np.array(self.model.lowerPositionLimit), -2 * np.pi)
        self.q_max = np.minimum(np.array(self.model.upperPositionLimit), 2 * np.pi)
        self.joint_names = tuple(self.model.names[i] for i in range(1, self.model.njoints))
        self.damping, self.max_iters, self.pos_tol, self.rot_tol, self.max_step = (
            damping,
            max_iters,
            pos_tol,
            rot_tol,
            max_step,
        )

    @property
    def nq(self) -> int:
        return self.model.nq

    def fk(self, q) -> tuple[np.ndarray, np.ndarray]:
        """-> (position (3,), rotation (3, 3)) of the end-effector frame."""
        self._pin.framesForwardKinematics(self.model, self.data, np.asarray(q, float))
        M = self.data.oMf[self.fid]
        return M.translation.copy(), M.rotation.copy()

    def solve(self, pos, rot, q_seed) -> tuple[np.ndarray, bool]:
        pin = self._pin
        target = pin.SE3(np.asarray(rot, float), np.asarray(pos, float))
        q = np.clip(np.asarray(q_seed, float).copy(), self.q_min, self.q_max)
        eye6 = np.eye(6)
        for _ in range(self.max_iters):
            pin.framesForwardKinematics(self.model, self.data, q)
            cur = self.data.oMf[self.fid]
            err = pin.log6(cur.actInv(target)).vector
            if (
                np.linalg.norm(target.translation - cur.translation) < self.pos_tol
                and np.linalg.norm(err[3:]) < self.rot_tol
            ):
                return q, True
            J = pin.computeFrameJacobian(self.model, self.data, q, self.fid, pin.LOCAL)
            dq = J.T @ np.linalg.solve(J @ J.T + self.damping**2 * eye6, err)
            m = float(np.max(np.abs(dq)))
            if m > self.max_step:
                dq *= self.max_step / m
            q = np.clip(q + dq, self.q_min, self.q_max)
        return q, False


# ------------------------------------------------------------------------------------------ view jitter
class ViewJitter:
    """Perturb a sim's camera pose and lighting for rendering a demo video (context manager; restores on exit).

    ``camera`` in [0, 1]: the camera moves by up to 0.15 m x camera and turns by up to 0.15 rad x camera;
    ``lighting`` in [0, 1]: ambient / diffuse light scales by a factor in [1 - 0.6 l, 1 + 0.6 l] and takes a
    colour tint of up to 0.25 l. Works on ``sim.model`` (MuJoCo model fields), so one sim's renders only.
    """

    def __init__(self, sim, camera: float = 0.0, lighting: float = 0.0, seed: int = 0, camera_name: str = "agentview"):
        if not (0.0 <= camera <= 1.0 and 0.0 <= lighting <= 1.0):
            raise ValueError(f"camera and lighting jitter must lie in [0, 1], got {camera!r}, {lighting!r}")
        self.sim, self.camera, self.lighting, self.seed, self.camera_name = sim, camera, lighting, seed, camera_name
        self._saved = None

    def __enter__(self):
        import mujoco

        m = self.sim.model
        cid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, self.camera_name)
        self._saved = (
            cid,
            m.cam_pos[cid].copy(),
            m.cam_quat[cid].copy(),
            m.light_diffuse.copy(),
            m.light_ambient.copy(),
            m.vis.headlight.ambient.copy(),
            m.vis.headlight.diffuse.copy(),
        )
        rng = np.random.default_rng(self.seed)
        if self.camera > 0 and cid >= 0:
            d = rng.normal(size=3)
            m.cam_pos[cid] = m.cam_pos[cid] + 0.15 * self.camera * rng.uniform(0.5, 1.0) * d / np.linalg.norm(d)
            axis = rng.normal(size=3)
            axis /= np.linalg.norm(axis)
            ang = 0.15 * self.camera * rng.uniform(0.5, 1.0)
            dq = np.array([math.cos(ang / 2), *(math.sin(ang / 2) * axis)])
            q = np.zeros(4)
            mujoco.mju_mulQuat(q, m.cam_quat[cid].copy(), dq)
            m.cam_quat[cid] = q
        if self.lighting > 0:
            scale = 1.0 + 0.6 * self.lighting * rng.uniform(-1.0, 1.0)
            tint = 1.0 + 0.25 * self.lighting * rng.uniform(-1.0, 1.0, size=3)
            m.light_diffuse[:] = np.clip(m.light_diffuse * scale * tint, 0, 1)
            m.vis.headlight.ambient[:] = np.clip(m.vis.headlight.ambient * scale * tint, 0, 1)
            m.vis.headlight.diffuse[:] = np.clip(m.vis.headlight.diffuse * scale * tint, 0, 1)
        return self

    def __exit__(self, *exc) -> None:
        if self._saved is None:
            return
        m = self.sim.model
        cid, pos, quat, ldiff, lamb, hamb, hdiff = self._saved
        if cid >= 0:
            m.cam_pos[cid], m.cam_quat[cid] = pos, quat
        m.light_diffuse[:], m.light_ambient[:] = ldiff, lamb
        m.vis.headlight.ambient[:], m.vis.headlight.diffuse[:] = hamb, hdiff
        self._saved = None
