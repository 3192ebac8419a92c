"""Inputs of policy v2, built the same way at training and at run time.

* :func:`demo_tokens`: a demo video's :class:`~models.perception.flow.SemanticFlow` -> one token per object track
  (colour, solid / flat, where it was first and last seen, how far it moved and rose, when the effector first
  touched / moved it, how long it was in contact), plus the effector's keyframes. Facts of the flow; what they mean
  for the task is left to the network.
* :func:`instruction_ids`: an optional instruction -> word ids over a fixed vocabulary (no truncation merges two
  tasks: every word of the suite's instructions has its id).
* :class:`AgentMemory`: the agent's own flow so far, from its camera's object tokens (3D, calibrated) and its TCP
  (forward kinematics): object slots fixed on the first frame (the arm away from the table), their live positions
  (Hungarian on colour + 3D position; an occluded slot keeps its last position), per slot "touching now", "ever
  touched" and its displacement; a short TCP history. The first-frame slot tokens are the *scene* tokens the plan
  reads; everything else is arm state, seen by the action queries only.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from models.perception.tokens import OBJECT_FEATURES

#: per demo track: colour / shape / size, first and last image position, motion, contact timing
DEMO_TRACK_FEATURES: tuple[str, ...] = (
    "L",
    "a",
    "b",
    "solid",
    "area",
    "extent_w",
    "extent_h",
    "u0",
    "v0",
    "u1",
    "v1",
    "du",
    "dv",
    "max_disp",
    "max_rise",
    "first_touch",
    "has_touch",
    "first_move",
    "has_move",
    "contact_frac",
    "n_events",
    "visible_frac",
)
#: per demo keyframe: effector (u, v, present), time fraction, and which kinds of event it marks
DEMO_KEYFRAME_FEATURES: tuple[str, ...] = ("u", "v", "present", "t", "contact", "moved", "release", "pause")
#: per scene slot (first frame): the object token (OBJECT_FEATURES minus the touch score)
SCENE_FEATURES: tuple[str, ...] = tuple(f for f in OBJECT_FEATURES if f != "touch")
#: per scene slot, arm-dependent (action queries only): live position relative to the TCP, distance, contact
AGENT_SLOT_FEATURES: tuple[str, ...] = ("rx", "ry", "rz", "dist", "touching", "touched", "dx", "dy", "dz", "seen")
#: the arm: TCP position, gripper width, TCP history (relative to now), time since the start
AGENT_FEATURES: tuple[str, ...] = (
    ("x", "y", "z", "gripper") + tuple(f"h{i}{a}" for i in range(4) for a in "xyz") + ("t",)
)

VOCAB: tuple[str, ...] = (
    "<pad>",
    "<unk>",
    "touch",
    "then",
    "push",
    "to",
    "pick",
    "up",
    "and",
    "place",
    "it",
    "on",
    "the",
    "cube",
    "cylinder",
    "target",
    "red",
    "green",
    "blue",
    "yellow",
    "purple",
    "orange",
)
_WORD_ID = {w: i for i, w in enumerate(VOCAB)}


def instruction_ids(text: str | None, max_words: int = 16) -> np.ndarray:
    """int64 [max_words]: word ids (0 = padding, 1 = a word outside the vocabulary); all zeros for None."""
    out = np.zeros(max_words, np.int64)
    if not text:
        return out
    words = text.lower().replace(",", " ").split()
    for i, w in enumerate(words[:max_words]):
        out[i] = _WORD_ID.get(w, 1)
    return out


def demo_tokens(flow, max_tracks: int = 8, max_keyframes: int = 16) -> dict[str, np.ndarray]:
    """SemanticFlow -> {"tracks" [N, len(DEMO_TRACK_FEATURES)], "track_mask" [N], "keyframes" [K, ...],
    "keyframe_mask" [K]}. Tracks beyond ``max_tracks`` (the least seen) are dropped."""
    F = max(1, flow.n_frames)
    N = flow.n_objects
    ot = np.asarray(flow.object_tracks, np.float32).reshape(-1, N, 2) if N else np.zeros((F, 0, 2), np.float32)
    contacts = np.asarray(flow.contacts, bool).reshape(-1, N) if N else np.zeros((F, 0), bool)
    seen = np.isfinite(ot[..., 0]) if len(ot) else np.zeros((0, N), bool)
    order = np.argsort(-seen.sum(0), kind="stable")[:max_tracks] if N else np.zeros(0, int)
    order = np.sort(order)
    tracks = np.zeros((max_tracks, len(DEMO_TRACK_FEATURES)), np.float32)
    mask = np.zeros(max_tracks, bool)
    first_ev: dict[tuple[int, str], int] = {}
    n_ev = np.zeros(N, int)
    for f, t, kind in flow.events:
        first_ev.setdefault((int(t), kind), int(f))
        n_ev[int(t)] += 1
    for slot, t in enumerate(order):
        tr = flow.tracks[t]
        s = seen[:, t]
        uv = ot[s, t] if s.any() else np.asarray([tr.first_uv], np.float32)
        u0, v0 = tr.first_uv
        u1, v1 = uv[-1]
        disp = np.linalg.norm(uv - np.asarray(tr.first_uv)[None], axis=1)
        vec = tr.vector if tr.vector is not None else np.zeros(len(OBJECT_FEATURES), np.float32)
        ft, fm = first_ev.get((t, "touch")), first_ev.get((t, "moved"))
        tracks[slot] = [
            tr.lab[0] / 100.0,
            tr.lab[1] / 128.0,
            tr.lab[2] / 128.0,
            float(tr.solid),
            tr.area * 10.0,
            vec[3],
            vec[4],
            u0,
            v0,
            u1,
            v1,
            u1 - u0,
            v1 - v0,
            float(disp.max()),
            float(max(0.0, v0 - uv[:, 1].min())),
            1.5 if ft is None else ft / F,
            float(ft is not None),
            1.5 if fm is None else fm / F,
            float(fm is not None),
            float(contacts[:, t].mean()),
            min(n_ev[t], 4) / 4.0,
            float(s.mean()),
        ]
        mask[slot] = True
    kfs = flow.keyframes
    if len(kfs) > max_keyframes:
        kfs = [kfs[i] for i in np.linspace(0, len(kfs) - 1, max_keyframes).round().astype(int)]
    key = np.zeros((max_keyframes, len(DEMO_KEYFRAME_FEATURES)), np.float32)
    kmask = np.zeros(max_keyframes, bool)
    for k, kf in enumerate(kfs):
        e = np.asarray(kf.effector, np.float32)
        key[k] = [
            e[0],
            e[1],
            e[-1],
            kf.index / F,
            "contact" in kf.kinds,
            "moved" in kf.kinds,
            "release" in kf.kinds,
            "pause" in kf.kinds,
        ]
        kmask[k] = True
    return {"tracks": tracks, "track_mask": mask, "keyframes": key, "keyframe_mask": kmask}


@dataclass
class MemoryConfig:
    """How the agent's own flow is kept."""

    #: object slots (the first frame's detections, at most this many)
    max_slots: int = 8
    #: m, TCP-to-object-centre distance that counts as the arm acting on the object
    touch_radius: float = 0.045
    #: Hungarian gates: L*a*b* distance and 3D jump (m) beyond which a detection is not a slot's
    max_colour_distance: float = 40.0
    max_jump: float = 0.12
    #: re-identification: a slot not matched within ``max_jump`` takes an unmatched detection of its colour (L*a*b*
    #: distance at most this) wherever it is (an object dropped or pushed far while hidden)
    reid_colour_distance: float = 20.0
    #: m, gripper widths between these mean the fingers hold something (0 = closed empty, as for a touch or a push)
    grasp_width: tuple[float, float] = (0.015, 0.07)
    #: TCP history: this many past points, spaced by this many seconds
    history: int = 4
    history_dt: float = 0.2

    def __post_init__(self) -> None:
        if not 1 <= self.max_slots <= 16:
            raise ValueError(f"MemoryConfig.max_slots must be in [1, 16], got {self.max_slots!r}")
        lo, hi = self.grasp_width
        if not 0 <= lo < hi:
            raise ValueError(f"MemoryConfig.grasp_width must be (lo, hi) with 0 <= lo < hi, got {self.grasp_width!r}")
        for f in ("touch_radius", "max_colour_distance", "max_jump", "reid_colour_distance", "history_dt"):
            if not getattr(self, f) > 0:
                raise ValueError(f"MemoryConfig.{f} must be > 0, got {getattr(self, f)!r}")
        if self.history != 4:
            raise ValueError(f"MemoryConfig.history must be 4 (AGENT_FEATURES holds 4 points), got {self.history!r}")


@dataclass
class AgentMemory:
    """The agent's own flow so far. ``start(tokens)`` on the first frame, then ``observe_tcp(p, g, t)`` as often
    as joint states come and ``update(tokens)`` per perceived frame; ``arrays()`` gives the policy's inputs.

    Tracking (measurement only, no decision): a slot takes the detection of its colour near its last position
    (Hungarian on colour + 3D jump); one not found there takes an unmatched detection of its colour anywhere
    (re-identification: it was dropped, or pushed while the arm hid it); a slot the fingers hold (touching, gripper
    width in ``grasp_width``) and the camera cannot see moves with the TCP. Otherwise a hidden slot keeps its last
    position."""

    config: MemoryConfig = field(default_factory=MemoryConfig)

    def __post_init__(self) -> None:
        self.started = False

    def start(self, tokens, tcp, gripper: float, t: float) -> None:
        """``tokens``: FrameTokens of the first frame (3D positions from a calibrated camera)."""
        cfg = self.config
        objs = [o for o in tokens.objects if o.p is not None]
        objs = sorted(objs, key=lambda o: -o.area)[: cfg.max_slots]
        objs = sorted(objs, key=lambda o: (not o.solid, float(o.uv[0]), float(o.uv[1])))
        n = len(objs)
        self.n = n
        self.scene = np.zeros((cfg.max_slots, len(SCENE_FEATURES)), np.float32)
        for i, o in enumerate(objs):
            self.scene[i] = o.vector()[: len(SCENE_FEATURES)]
        self.solid = np.array([o.solid for o in objs] + [False] * (cfg.max_slots - n))
        self.lab = np.array([o.lab for o in objs] + [np.zeros(3)] * (cfg.max_slots - n), float)
        self.p0 = np.array([o.p for o in objs] + [np.zeros(3)] * (cfg.max_slots - n), float)
        self.p = self.p0.copy()
        self.seen = np.zeros(cfg.max_slots, bool)
        self.seen[:n] = True
        self.touched = np.zeros(cfg.max_slots, bool)
        self.touching = np.zeros(cfg.max_slots, bool)
        self.held = np.zeros(cfg.max_slots, bool)
        self.grip_offset = np.zeros((cfg.max_slots, 3))
        self._fresh = True
        self.t0 = float(t)
        self._hist: list[tuple[float, np.ndarray]] = []
        self.started = True
        self.observe_tcp(tcp, gripper, t)

    def update(self, tokens) -> None:
        """Associate a frame's detections with the slots (near its last position, else re-identified by colour)."""
        from models.perception.hungarian import linear_sum_assignment

        cfg = self.config
        dets = [o for o in tokens.objects if o.p is not None]
        self.seen[:] = False
        self._fresh = True
        if not dets or not self.n:
            return
        cost = np.full((len(dets), self.n), 1e6)
        for i, o in enumerate(dets):
            for j in range(self.n):
                if o.solid != self.solid[j]:
                    continue
                dc = float(np.linalg.norm(o.lab - self.lab[j]))
                dp = float(np.linalg.norm(o.p - self.p[j]))
                if dc <= cfg.max_colour_distance and dp <= cfg.max_jump:
                    cost[i, j] = dc / 20.0 + dp / 0.03
        rows, cols = linear_sum_assignment(cost)
        used = set()
        for r, c in zip(rows, cols):
            if cost[r, c] < 1e5:
                self.p[c] = dets[r].p
                self.seen[c] = True
                used.add(r)
        free = [i for i in range(len(dets)) if i not in used]
        lost = [j for j in range(self.n) if not self.seen[j]]
        if free and lost:  # re-identification by colour, any distance
            cost2 = np.full((len(free), len(lost)), 1e6)
            for a, i in enumerate(free):
                for b, j in enumerate(lost):
                    dc = float(np.linalg.norm(dets[i].lab - self.lab[j]))
                    if dets[i].solid == self.solid[j] and dc <= cfg.reid_colour_distance:
                        cost2[a, b] = dc
            for a, b in zip(*linear_sum_assignment(cost2)):
                if cost2[a, b] < 1e5:
                    self.p[lost[b]] = dets[free[a]].p
                    self.seen[lost[b]] = True

    def observe_tcp(self, tcp, gripper: float, t: float) -> None:
        tcp = np.asarray(tcp, float)
        self.tcp, self.gripper, self.t = tcp.copy(), float(gripper), float(t)
        if not self._hist or t - self._hist[-1][0] >= 0.05:
            self._hist.append((float(t), tcp.copy()))
            keep = self.config.history * self.config.history_dt + 0.2
            while len(self._hist) > 2 and self._hist[0][0] < t - keep:
                self._hist.pop(0)
        lo, hi = self.config.grasp_width
        holding = lo < self.gripper < hi
        held = self.held & holding
        if self._fresh:  # the first TCP after a perceived frame: a held slot seen in it re-anchors to the fingers
            m = held & self.seen
            self.grip_offset[m] = self.p[m] - tcp[None]
            self._fresh = False
        self.p[held] = tcp[None] + self.grip_offset[held]  # a held slot moves with the fingers
        d = np.linalg.norm(self.p - tcp[None], axis=1)
        self.touching = (d < self.config.touch_radius) & (np.arange(len(d)) < self.n)
        self.touched |= self.touching
        if holding and not held.any():  # the fingers closed on something: the nearest solid slot they touch
            cand = np.flatnonzero(self.touching & self.solid)
            if len(cand):
                j = int(cand[np.argmin(d[cand])])
                held[j] = True
                self.grip_offset[j] = self.p[j] - tcp
        self.held = held

    def _history(self) -> np.ndarray:
        out = np.zeros((self.config.history, 3), np.float32)
        for i in range(self.config.history):
            when = self.t - (i + 1) * self.config.history_dt
            best = min(self._hist, key=lambda h: abs(h[0] - when)) if self._hist else (self.t, self.tcp)
            out[i] = best[1] - self.tcp
        return out

    def arrays(self) -> dict[str, np.ndarray]:
        """{"scene" [S, len(SCENE_FEATURES)], "scene_mask" [S], "slots" [S, len(AGENT_SLOT_FEATURES)],
        "agent" [len(AGENT_FEATURES)], "slot_pos" [S, 3] (live positions, m)}"""
        S = self.config.max_slots
        rel = (self.p - self.tcp[None]).astype(np.float32)
        dist = np.linalg.norm(rel, axis=1, keepdims=True)
        disp = (self.p - self.p0).astype(np.float32)
        slots = np.concatenate(
            [rel, dist, self.touching[:, None], self.touched[:, None], disp, self.seen[:, None]], axis=1
        ).astype(np.float32)
        mask = np.arange(S) < self.n
        slots[~mask] = 0.0
        agent = np.concatenate(
            [self.tcp, [self.gripper], self._history().ravel(), [min(1.0, (self.t - self.t0) / 40.0)]]
        ).astype(np.float32)
        return {
            "scene": self.scene.copy(),
            "scene_mask": mask,
            "slots": slots,
            "agent": agent,
            "slot_pos": self.p.astype(np.float32).copy(),
        }
