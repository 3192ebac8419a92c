"""Panda kinematics with Pinocchio (ROS-free): forward kinematics, frame Jacobian, inverse kinematics.

The model is the same URDF the MuJoCo sim compiles (``sim_bridge.robots.urdf_path("panda")``), reduced to
the 7 arm joints (fingers locked open). IK is damped least squares on the SE(3) error in the end-effector
frame with joint-limit avoidance in the Jacobian's null space, clamped to the position limits, with a few
deterministic restarts; an unreachable pose comes back as a failure with a reason, never an exception.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from sim_bridge.robots import urdf_path
from vivla_ros import constants as C

NDOF = len(C.ARM_JOINTS)
#: m, distance from the shoulder (joint 2 axis) beyond which no Panda TCP pose is reachable (~1.07 m + slack)
PANDA_REACH_M = 1.2
SHOULDER = np.array([0.0, 0.0, 0.333])


@dataclass
class IKConfig:
    """Inverse-kinematics solver settings."""

    #: m, position tolerance for success
    pos_tol: float = 1e-4
    #: rad, orientation tolerance for success
    rot_tol: float = 1e-3
    #: iterations per attempt
    max_iters: int = 200
    #: extra attempts from deterministic random seeds when the first one fails
    restarts: int = 6
    #: damping of the least-squares step (lambda)
    damping: float = 1e-3
    #: rad, largest joint step per iteration
    max_step: float = 0.3
    #: gain of the null-space joint-limit avoidance
    null_gain: float = 0.05
    #: rad kept clear of the joint limits
    limit_margin: float = 0.01

    def __post_init__(self) -> None:
        for name in ("pos_tol", "rot_tol", "damping", "max_step", "limit_margin"):
            v = getattr(self, name)
            if not (v > 0 and math.isfinite(v)):
                raise ValueError(f"IKConfig.{name} must be finite and > 0, got {v!r}")
        if self.max_iters < 1 or self.restarts < 0:
            raise ValueError(
                f"IKConfig needs max_iters >= 1 and restarts >= 0, got {self.max_iters!r}, {self.restarts!r}"
            )
        if not 0.0 <= self.null_gain < 1.0:
            raise ValueError(f"IKConfig.null_gain must lie in [0, 1), got {self.null_gain!r}")


@dataclass
class IKResult:
    success: bool
    #: [7] rad, the best configuration found (the seed when refused before iterating)
    q: np.ndarray
    #: m, remaining position error
    pos_error: float
    #: rad, remaining orientation error
    rot_error: float
    iterations: int
    reason: str = ""


class PandaKinematics:
    """FK / Jacobian / IK of the Panda's end-effector frame (default ``panda_hand_tcp``)."""

    def __init__(self, ee_frame: str = C.TCP_FRAME, ik: IKConfig | None = None) -> None:
        full = pin.buildModelFromUrdf(str(urdf_path("panda")))
        lock = [full.getJointId(n) for n in C.FINGER_JOINTS if full.existJointName(n)]
        q_ref = pin.neutral(full)
        for jid in lock:
            q_ref[full.joints[jid].idx_q] = C.GRIPPER_WIDTH_MAX / 2
        self.model = pin.buildReducedModel(full, lock, q_ref) if lock else full
        if self.model.nq != NDOF:
            raise RuntimeError(f"reduced Panda model has nq={self.model.nq}, expected {NDOF}")
        names = [self.model.names[i] for i in range(1, self.model.njoints)]
        if tuple(names) != C.ARM_JOINTS:
            raise RuntimeError(f"Panda joint order {names} differs from constants.ARM_JOINTS")
        if not self.model.existFrame(ee_frame):
            ee_frame = C.EE_FRAME
        self.ee_frame = ee_frame
        self.fid = self.model.getFrameId(ee_frame)
        self.data = self.model.createData()
        self.q_min = np.array(self.model.lowerPositionLimit)
        self.q_max = np.array(self.model.upperPositionLimit)
        self.ik_config = ik or IKConfig()
        self._rng_seed = 12345

    # ------------------------------------------------------------ forward

    def fk(self, q) -> pin.SE3:
        """Pose of the end-effector frame in ``panda_link0``."""
        pin.framesForwardKinematics(self.model, self.data, np.asarray(q, float))
        return pin.SE3(self.data.oMf[self.fid])

    def position(self, q) -> np.ndarray:
        """[3] end-effector position in ``panda_link0`` (m)."""
        pin.framesForwardKinematics(self.model, self.data, np.asarray(q, float))
        return self.data.oMf[self.fid].translation.copy()

    def jacobian(self, q, frame: pin.ReferenceFrame = pin.LOCAL_WORLD_ALIGNED) -> np.ndarray:
        """[6, 7] frame Jacobian (linear; angular) of the end effector."""
        return pin.computeFrameJacobian(self.model, self.data, np.asarray(q, float), self.fid, frame)

    # ------------------------------------------------------------ inverse

    def ik(self, target: pin.SE3, q_seed=None) -> IKResult:
        """Joint configuration putting the end effector at ``target`` (in ``panda_link0``), near ``q_seed``."""
        cfg = self.ik_config
        seed = np.asarray(C.Q_HOME if q_seed is None else q_seed, float).reshape(NDOF)
        p = np.asarray(target.translation, float)
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(target.rotation))):
            return IKResult(False, seed, math.inf, math.inf, 0, "target pose is not finite")
        dist = float(np.linalg.norm(p - SHOULDER))
        if dist > PANDA_REACH_M:
            return IKResult(
                False,
                seed,
                dist - PANDA_REACH_M,
                math.inf,
                0,
                f"unreachable: target is {dist:.3f} m from the shoulder, beyond the Panda's reach ({PANDA_REACH_M} m)",
            )
        lo, hi = self.q_min + cfg.limit_margin, self.q_max - cfg.limit_margin
        rng = np.random.default_rng(self._rng_seed)
        best: IKResult | None = None
        total = 0
        for attempt in range(cfg.restarts + 1):
            q0 = np.clip(seed, lo, hi) if attempt == 0 else rng.uniform(lo, hi)
            res = self._solve(target, q0, lo, hi)
            total += res.iterations
            if best is None or res.pos_error + 0.1 * res.rot_error < best.pos_error + 0.1 * best.rot_error:
                best = res
            if res.success:
                break
        best.iterations = total
        if not best.success:
            best.reason = (
                f"IK did not converge: residual {1e3 * best.pos_error:.2f} mm / {best.rot_error:.4f} rad "
                f"after {cfg.restarts + 1} attempts (pose out of reach or beyond the joint limits)"
            )
        return best

    def _solve(self, target: pin.SE3, q: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> IKResult:
        cfg = self.ik_config
        model, data, fid = self.model, self.data, self.fid
        mid = 0.5 * (lo + hi)
        rng_half = 0.5 * (hi - lo)
        eye6 = np.eye(6)
        pos_err = rot_err = math.inf
        for it in range(1, cfg.max_iters + 1):
            pin.framesForwardKinematics(model, data, q)
            cur = data.oMf[fid]
            err = pin.log6(cur.actInv(target)).vector  # [6] twist in the EE frame
            pos_err = float(np.linalg.norm(target.translation - cur.translation))
            rot_err = float(np.linalg.norm(err[3:]))
            if pos_err < cfg.pos_tol and rot_err < cfg.rot_tol:
                return IKResult(True, q.copy(), pos_err, rot_err, it)
            J = pin.computeFrameJacobian(model, data, q, fid, pin.LOCAL)  # [6, 7]
            JJt = J @ J.T + (cfg.damping**2) * eye6
            J_pinv = J.T @ np.linalg.solve(JJt, eye6)  # [7, 6] damped pseudo-inverse
            dq = J_pinv @ err
            # null space: push away from the joint limits (gradient of sum(((q - mid) / half range)^2))
            grad = (q - mid) / (rng_half**2)
            dq -= cfg.null_gain * (np.eye(NDOF) - J_pinv @ J) @ grad
            m = float(np.max(np.abs(dq)))
            if m > cfg.max_step:
                dq *= cfg.max_step / m
            q = np.clip(q + dq, lo, hi)
        return IKResult(False, q.copy(), pos_err, rot_err, cfg.max_iters)
