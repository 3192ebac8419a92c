"""Asynchronous action chunking for the policy node (ROS-free).

The next chunk is computed while the current one executes (LeRobot async inference, Real-Time
Chunking): a new inference starts once ``replan_fraction`` of the current chunk's duration has passed.
A chunk is stamped with the time of the observation it was computed from, and its points at
``(i + 1) / action_rate_hz``; the controller drops the points that are already past on arrival, which
are exactly those that "executed" while the model was thinking. Observations older than
``max_obs_age_s`` are never used.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

import numpy as np

from vivla_ros.constants import CAMERAS


@dataclass
class ChunkingConfig:
    action_rate_hz: float = 10.0  # rate of the actions inside a chunk (the dataset's action rate)
    chunk_size: int = 8  # actions per chunk the node publishes (<= the model's chunk)
    replan_fraction: float = 0.5  # start the next inference once this fraction of the current chunk has elapsed
    max_obs_age_s: float = 0.5  # images / joint states older than this are stale and not used
    require_demo: bool = True  # publish nothing until a processed demo has been received

    def __post_init__(self):
        if not (0.1 <= self.action_rate_hz <= 1000.0):
            raise ValueError(f"action_rate_hz must be in [0.1, 1000], got {self.action_rate_hz!r}")
        if not (1 <= self.chunk_size <= 256):
            raise ValueError(f"chunk_size must be in [1, 256], got {self.chunk_size!r}")
        if not (0.0 < self.replan_fraction <= 1.0):
            raise ValueError(f"replan_fraction must be in (0, 1], got {self.replan_fraction!r}")
        if not (self.max_obs_age_s > 0.0):
            raise ValueError(f"max_obs_age_s must be > 0, got {self.max_obs_age_s!r}")

    @property
    def chunk_duration_s(self) -> float:
        return self.chunk_size / self.action_rate_hz

    def point_times(self, n: int | None = None) -> np.ndarray:
        """Times from the chunk stamp of each point: (i + 1) / action_rate_hz, [n]."""
        n = self.chunk_size if n is None else n
        return (np.arange(n) + 1.0) / self.action_rate_hz

    def expired(self, stamp: float, now: float, n: int | None = None) -> bool:
        """True when every point of an ``n``-point chunk stamped ``stamp`` lies before ``now``: the controller's
        executor would refuse it as stale, so the policy does not publish it (a chunk whose first points only are
        past is published: the executor drops those and runs the rest)."""
        return bool(now > stamp + self.point_times(n)[-1])


@dataclass
class Observation:
    """A consistent snapshot of the latest inputs; ``stamp`` is the oldest of its parts (seconds)."""

    images: dict[str, np.ndarray]
    joint_positions: np.ndarray
    stamp: float
    age_s: float


@dataclass
class _Stamped:
    value: object
    stamp: float


class ObservationCache:
    """Latest camera frames and joint state, thread-safe; the subscription callbacks only store here."""

    def __init__(self, cameras: tuple[str, ...] = CAMERAS):
        self.cameras = tuple(cameras)
        self._lock = threading.Lock()
        self._new_image = threading.Condition(self._lock)
        self._images: dict[str, _Stamped] = {}
        self._joints: _Stamped | None = None

    def put_image(self, camera: str, image: np.ndarray, stamp: float) -> None:
        with self._lock:
            self._images[camera] = _Stamped(image, stamp)
            self._new_image.notify_all()

    def wait_for_image(self, camera: str, newer_than: float | None, timeout_s: float) -> bool:
        """Block until ``camera`` has a frame stamped after ``newer_than`` (None: any frame) or ``timeout_s`` wall
        seconds pass; True when there is one. The policy calls this when a chunk is due, so that it infers on a
        frame that has just arrived instead of one up to a camera period old."""

        def ready() -> bool:
            st = self._images.get(camera)
            return st is not None and (newer_than is None or st.stamp > newer_than)

        with self._new_image:
            return self._new_image.wait_for(ready, timeout=max(0.0, float(timeout_s)))

    def latest(self, camera: str) -> tuple[np.ndarray, float] | None:
        """(image, stamp) of the newest frame of ``camera``, or None."""
        with self._lock:
            st = self._images.get(camera)
        return None if st is None else (st.value, st.stamp)

    def put_joints(self, positions: np.ndarray, stamp: float) -> None:
        with self._lock:
            self._joints = _Stamped(np.asarray(positions, dtype=np.float64), stamp)

    def snapshot(self, now: float, max_age_s: float) -> tuple[Observation | None, str]:
        """(observation, "") when every input is present and fresh, else (None, reason)."""
        with self._lock:
            images = dict(self._images)
            joints = self._joints
        missing = [c for c in self.cameras if c not in images]
        if joints is None:
            missing.append("joint_states")
        if missing:
            return None, "waiting for " + ", ".join(missing)
        stamps = {c: images[c].stamp for c in self.cameras}
        stamps["joint_states"] = joints.stamp
        stale = {k: now - s for k, s in stamps.items() if now - s > max_age_s}
        if stale:
            worst = max(stale, key=stale.get)
            return None, f"stale input: {worst} is {stale[worst]:.3f}s old (max {max_age_s:.3f}s)"
        oldest = min(stamps.values())
        obs = Observation({c: images[c].value for c in self.cameras}, joints.value, oldest, now - oldest)
        return obs, ""


@dataclass
class ChunkScheduler:
    """Decides when the next inference starts, from the stamp of the last published chunk."""

    cfg: ChunkingConfig
    last_chunk_stamp: float | None = None
    published: int = 0
    #: chunks computed too late to publish (``ChunkingConfig.expired`` when they came out), over the node's life
    late: int = 0
    history: list[float] = field(default_factory=list)

    def due(self, now: float) -> bool:
        if self.last_chunk_stamp is None:
            return True
        return now - self.last_chunk_stamp >= self.cfg.replan_fraction * self.cfg.chunk_duration_s

    def mark_published(self, stamp: float) -> None:
        self.last_chunk_stamp = stamp
        self.published += 1
        self.history.append(stamp)
        del self.history[:-100]

    def mark_late(self) -> None:
        """A chunk came out too late and was not published: the next inference is still due (on a newer frame)."""
        self.late += 1

    def reset(self) -> None:
        self.last_chunk_stamp = None

    def chunk_rate_hz(self) -> float:
        if len(self.history) < 2:
            return 0.0
        span = self.history[-1] - self.history[0]
        return (len(self.history) - 1) / span if span > 0 else 0.0
