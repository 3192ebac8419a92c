"""Reference policies that bound the benchmark (ROS-free): the scripted expert and a policy that holds still.

Both speak the learned policy's interface (``predict_chunk(demo, observation, instruction, demo_key=...)`` ->
an object with ``chunk`` [k, 8] = 7 joint targets + finger position at ``(i + 1) / action_rate_hz`` after the
observation, and ``latency_ms``), so ``vivla eval --policy expert|hold`` runs them through the same rollout loop,
controller validator, Ruckig executor and workspace guard as the trained policy:

* :class:`ExpertPolicy` (the upper bound) is privileged: it reads the sim's true object positions and is *told*
  the task (``begin_episode(sim, task)``): the demo's task when there is a demo, else the instruction's. It plans
  the task's Cartesian waypoints (``sim_bridge.experts.plan_task``), resolves them with the controller's
  Pinocchio IK into a 10 Hz joint timeline and hands out the next ``chunk_size`` points at every call. A push
  segment ends once its object reaches the goal; steps left undone are planned again from the live state.
  If it does not reach ~1.0, the benchmark, the experts or the controller path are broken.
* :class:`HoldPolicy` (the floor) repeats the measured joints: whatever a task scores with it is free.

Neither may run outside evaluation: the expert's inputs are ground truth a robot does not have.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from sim_bridge.experts import PlanConfig, Waypoint, min_jerk, plan_task, replannable
from vivla_ros import constants as C
from vivla_ros.core.chunking import ChunkingConfig

NDOF = len(C.ARM_JOINTS)


@dataclass
class BoundPrediction:
    """What ``predict_chunk`` returns (the fields ``vivla_ros.learning.rollout`` reads)."""

    #: [k, 8] joint targets + finger position at (i + 1) / action_rate_hz after the observation
    chunk: np.ndarray
    latency_ms: float = 0.0


class HoldPolicy:
    """The floor: every chunk holds the measured joints and finger opening."""

    name = "hold"

    def __init__(self, chunking: ChunkingConfig | None = None):
        self.chunking = chunking or ChunkingConfig()

    def predict_chunk(self, demo, observation: dict, instruction: str | None = None, demo_key: str | None = None):
        t0 = time.perf_counter()
        q = np.asarray(observation["joint_positions"], float)  # [9]: 7 arm + 2 fingers
        row = np.concatenate([q[:NDOF], [q[NDOF]]])
        return BoundPrediction(np.tile(row, (self.chunking.chunk_size, 1)), (time.perf_counter() - t0) * 1e3)


class ExpertPolicy:
    """The upper bound: the scripted expert, replanning in closed loop, as chunks (privileged; eval only)."""

    name = "expert"

    def __init__(
        self,
        chunking: ChunkingConfig | None = None,
        plan_config: PlanConfig | None = None,
        retries: int = 4,
        kinematics=None,
    ):
        from vivla_ros.core.kinematics import PandaKinematics

        self.chunking = chunking or ChunkingConfig()
        self.plan_config = plan_config or PlanConfig()
        self.retries = retries
        self.kin = kinematics or PandaKinematics()
        self.rot = self.kin.fk(C.Q_HOME).rotation.copy()  # fingers down, as the datagen expert
        self.sim = None
        self.task = None

    # ------------------------------------------------------------------ episode
    def begin_episode(self, sim, task) -> None:
        """Called after the sim is reset: the task to do (ground truth) and the sim to read it from."""
        self.sim, self.task = sim, task
        self.retries_left = self.retries
        self._push = None
        q = sim.state().q[:NDOF].copy()
        self._times = np.zeros(0)
        self._plan(q, self.kin.position(q), from_step=0, t0=sim.time)

    def _plan(self, q: np.ndarray, p: np.ndarray, from_step: int, t0: float, retreat: bool = False) -> None:
        sim, cfg = self.sim, self.plan_config
        live = {o.spec.name: sim.object_position(o.spec.name) for o in sim.layout.objects}
        pre, start = [], np.asarray(p, float)
        if retreat:  # straight up first, so the next approach does not drag through the scene
            start = np.array([p[0], p[1], max(p[2], 0.04) + cfg.hover])
            pre = [
                Waypoint(
                    tuple(start),
                    max(cfg.min_duration, cfg.hover / (0.5 * cfg.speed)),
                    sim.gripper_width(),
                    label="retreat",
                )
            ]
        wps = pre + plan_task(self.task, sim.layout, start, "panda", cfg, positions=live, from_step=from_step)
        self.set_timeline(wps, q, p, t0)

    def set_timeline(self, wps, q: np.ndarray, p: np.ndarray, t0: float) -> None:
        """The joint timeline (one point per action step, min-jerk between the tool waypoints ``wps``, IK seeded
        along the way from ``q``) that the chunks are cut from, starting at the tool point ``p`` at ``t0``."""
        import pinocchio as pin

        dt = 1.0 / self.chunking.action_rate_hz
        times, qs, grips, stops = [], [], [], []
        t, cur = t0, np.asarray(p, float)
        for wp in wps:
            n = max(1, int(math.ceil(wp.duration / dt - 1e-9)))
            s = np.arange(1, n + 1) / n
            pts = cur[None] + min_jerk(s)[:, None] * (np.asarray(wp.pos) - cur)[None]
            for j, pt in enumerate(pts):
                res = self.kin.ik(pin.SE3(self.rot, pt), q_seed=q)
                q = res.q  # the best configuration even where IK fell short: the validator judges it
                times.append(t + (j + 1) * wp.duration / n)
                qs.append(q.copy())
                grips.append(wp.gripper)
                stops.append(wp.stop_when)
            t += wp.duration
            cur = np.asarray(wp.pos, float)
        self._times = np.asarray(times)
        self._q = np.asarray(qs).reshape(-1, NDOF)
        self._g = np.asarray(grips)
        self._stops = stops

    # ------------------------------------------------------------------ chunks
    def predict_chunk(self, demo, observation: dict, instruction: str | None = None, demo_key: str | None = None):
        t0 = time.perf_counter()
        if self.sim is None or self.task is None:
            raise RuntimeError("ExpertPolicy.begin_episode(sim, task) must be called after each reset")
        sim, now = self.sim, self.sim.time
        i = int(np.searchsorted(self._times, now, side="right"))
        stop = self._stops[i] if i < len(self._stops) else None
        if stop is not None and self._push is None:  # the plan reached its push segment: steer it live
            self._push = stop
        if self._push is not None:
            rows, outcome = self._push_chunk(observation)
            if rows is not None:
                return BoundPrediction(rows, (time.perf_counter() - t0) * 1e3)
            self._push = None  # the object is at the goal (or was lost): retreat and plan what is left
            self.retries_left -= outcome == "lost"
            self._replan(observation, now)
        elif (
            i >= len(self._times)
            and not sim.tracker.success
            and self.retries_left > 0
            and replannable(self.task, sim.tracker.stage)
        ):
            self.retries_left -= 1
            self._replan(observation, now)
        k = self.chunking.chunk_size
        ts = now + np.arange(1, k + 1) / self.chunking.action_rate_hz
        if len(self._times) == 0:
            q = np.asarray(observation["joint_positions"], float)
            rows = np.tile(np.concatenate([q[:NDOF], [q[NDOF]]]), (k, 1))
        else:
            idx = np.clip(np.searchsorted(self._times, ts - 1e-9, side="left"), 0, len(self._times) - 1)
            rows = np.concatenate([self._q[idx], 0.5 * self._g[idx, None]], axis=1)
        return BoundPrediction(rows, (time.perf_counter() - t0) * 1e3)

    def _push_chunk(self, observation: dict) -> tuple[np.ndarray | None, str]:
        """A receding-horizon push: the chunk keeps the tool on the goal-object line, just behind the object, and
        advances at the push speed; re-aimed from the live object position at every call. -> (rows, "pushing"),
        or (None, "done") once the object is within tolerance of the goal, (None, "lost") when it slid off the
        tool (the caller then re-approaches)."""
        import pinocchio as pin

        obj, goal, tol = self._push
        o, g = self.sim.object_position(obj)[:2], self.sim.object_position(goal)[:2]
        dist = float(np.linalg.norm(g - o))
        q = np.asarray(observation["joint_positions"], float)[:NDOF]
        p = self.kin.position(q)
        if dist < tol:
            return None, "done"
        d = (g - o) / max(dist, 1e-9)
        r = self.sim.layout.get(obj).spec.footprint_radius
        contact = o - d * (r + 0.006)
        rel = p[:2] - contact
        lateral = abs(float(rel @ np.array([-d[1], d[0]])))
        if lateral > r + 0.01 or float(rel @ d) > 0.02:  # lost the object: go round again
            return None, "lost"
        cfg, dt = self.plan_config, 1.0 / self.chunking.action_rate_hz
        k = self.chunking.chunk_size
        rows = np.zeros((k, NDOF + 1))
        reach = min(cfg.push_speed * dt * k, dist + 0.01)
        for j in range(k):
            xy = contact + d * reach * (j + 1) / k
            res = self.kin.ik(pin.SE3(self.rot, np.array([xy[0], xy[1], cfg.push_height])), q_seed=q)
            q = res.q
            rows[j, :NDOF] = q
        return rows, "pushing"

    def _replan(self, observation: dict, now: float) -> None:
        """Plan the steps not yet done from the arm's current state, starting with a retreat upward."""
        q = np.asarray(observation["joint_positions"], float)[:NDOF]
        stage = self.sim.tracker.stage
        if stage >= len(self.task.steps):  # done: rise and stay there
            p = self.kin.position(q)
            self._plan_hover(q, p, now)
            return
        self._plan(q, self.kin.position(q), from_step=stage, t0=now, retreat=True)

    def _plan_hover(self, q: np.ndarray, p: np.ndarray, now: float) -> None:
        import pinocchio as pin

        up = np.array([p[0], p[1], max(p[2], 0.04) + self.plan_config.hover])
        dur = max(self.plan_config.min_duration, self.plan_config.hover / (0.5 * self.plan_config.speed))
        dt = 1.0 / self.chunking.action_rate_hz
        n = max(1, int(math.ceil(dur / dt)))
        s = np.arange(1, n + 1) / n
        pts = p[None] + min_jerk(s)[:, None] * (up - p)[None]
        qs = []
        for pt in pts:
            q = self.kin.ik(pin.SE3(self.rot, pt), q_seed=q).q
            qs.append(q.copy())
        self._times = now + s * dur
        self._q = np.asarray(qs)
        self._g = np.full(n, self.sim.gripper_width())
        self._stops = [None] * n
