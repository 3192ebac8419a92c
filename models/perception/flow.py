"""A video -> ``SemanticFlow``: where the effector and the objects it acts on move (ViSA-Flow, made explicit).

Per frame, ``Perception.tokens`` gives object and effector tokens. Over the video (``FlowBuilder``):
- objects are associated frame to frame by colour (L*a*b*) + image position + class (Hungarian, gated by
  ``max_jump`` and ``max_colour_distance``); a track
  lives through occlusion (an object under the gripper keeps its identity);
- the effector is tracked with the pyramidal LK tracker and its forward-backward check
  (``models.visaflow.tracking.PointTracker``) on its mask; the median flow is its image speed;
- a contact holds while the segmenter's learned touch score of an object exceeds ``tokens.touch_threshold``, while
  the object is hidden under a slow effector's tip (``occlusion_*``: a tool that covers what it touches), or
  while the object moves (its image speed above ``motion_px_per_frame``: pushed, carried); all with
  ``contact_hold`` frames of hysteresis; a touch onset followed by a stop is dated to the middle of the stop when
  the object is then carried (``onset_to_pause``: fingers close on an object after they reach around it); a motion
  that starts while a resting tool starts moving is dated to the start of the rest (``rest_before_motion``: the
  tool rested against what it pushes);
- keyframes: the first and last frame, contact onsets, motion onsets and effector speed minima (pauses), merged
  when closer than ``merge_frames`` (events win over pauses).

The result carries, per keyframe, the effector token, every track's object token (last seen), the contact flags
and each track's displacement since it was first seen. It serialises to JSON (``to_json`` / ``from_json``), the
form the ingest node latches for the policy.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import cv2
import numpy as np

from models.perception.config import FlowConfig
from models.perception.hungarian import linear_sum_assignment
from models.perception.tokens import EFFECTOR_FEATURES, OBJECT_FEATURES, FrameTokens

FORMAT = "vivla-semantic-flow"
VERSION = 1


@dataclass
class Track:
    """One object through the video."""

    id: int
    solid: bool
    lab: np.ndarray  # (3,) colour (area-weighted running mean)
    first_uv: np.ndarray  # (2,) normalised
    first_frame: int
    first_p: np.ndarray | None = None  # (3,) panda_link0, when the camera is calibrated
    uv: np.ndarray | None = None  # last seen (2,)
    p: np.ndarray | None = None  # last seen (3,)
    last_frame: int = -1
    area: float = 0.0  # largest area seen
    vector: np.ndarray | None = None  # last seen ObjectToken.vector()


@dataclass
class Keyframe:
    index: int  # frame index in the video
    time_s: float
    kinds: tuple[str, ...]  # of "start", "contact", "release", "moved", "pause", "end"
    effector: np.ndarray  # float32 [len(EFFECTOR_FEATURES)] (zeros + present=0 when not seen)
    objects: np.ndarray  # float32 [n_tracks, len(OBJECT_FEATURES)] last seen token of every track
    visible: np.ndarray  # bool [n_tracks] seen in this very frame
    contact: np.ndarray  # bool [n_tracks] in contact with the effector
    displacement: np.ndarray  # float32 [n_tracks, 2] normalised image displacement since first seen
    displacement_3d: np.ndarray | None = None  # float32 [n_tracks, 3] m, when calibrated


@dataclass
class SemanticFlow:
    fps: float
    n_frames: int
    image_size: int
    tracks: list[Track]
    keyframes: list[Keyframe]
    #: per frame: effector tip (u, v) normalised, nan when absent  [n_frames, 2]
    effector_track: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.float32))
    #: per frame: effector image speed (normalised units / s) from the LK tracker  [n_frames]
    effector_speed: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    #: per frame: track positions (u, v), nan when unseen  [n_frames, n_tracks, 2]
    object_tracks: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 2), np.float32))
    #: per frame: contact flags (touched or moving)  [n_frames, n_tracks]
    contacts: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), bool))
    #: (frame, track, kind) events in time order: kind "touch" (a touch begins) or "moved" (a motion begins)
    events: list = field(default_factory=list)

    @property
    def n_objects(self) -> int:
        return len(self.tracks)

    def contact_order(self) -> list[int]:
        """Track ids in the order the effector first acted on them (touch or motion onset): the task structure,
        what was touched or moved, in what order."""
        order: list[int] = []
        for _, t, _ in self.events:
            if t not in order:
                order.append(t)
        return order

    def contact_events(self) -> list[tuple[int, int]]:
        """[(frame, track)] for every touch or motion onset (a track can be acted on more than once)."""
        return [(f, t) for f, t, _ in self.events]

    def describe(self) -> str:
        kinds = [k for kf in self.keyframes for k in kf.kinds]
        return (
            f"{self.n_objects} objects, {len(self.keyframes)} keyframes "
            f"({kinds.count('contact')} contacts, {kinds.count('moved')} moves, {kinds.count('pause')} pauses)"
        )

    # ---------------------------------------------------------------- arrays for the policy
    def arrays(self, max_keyframes: int = 16, max_objects: int = 8) -> dict[str, np.ndarray]:
        """Padded arrays: objects [K, N, F], effector [K, E], contact [K, N], displacement [K, N, 2],
        visible [K, N], keyframe_mask [K], object_mask [N]."""
        K, N = min(len(self.keyframes), max_keyframes), min(self.n_objects, max_objects)
        Fo, Fe = len(OBJECT_FEATURES), len(EFFECTOR_FEATURES)
        out = {
            "objects": np.zeros((max_keyframes, max_objects, Fo), np.float32),
            "effector": np.zeros((max_keyframes, Fe), np.float32),
            "contact": np.zeros((max_keyframes, max_objects), bool),
            "visible": np.zeros((max_keyframes, max_objects), bool),
            "displacement": np.zeros((max_keyframes, max_objects, 2), np.float32),
            "keyframe_mask": np.zeros(max_keyframes, bool),
            "object_mask": np.zeros(max_objects, bool),
        }
        kfs = self.keyframes
        if len(kfs) > max_keyframes:  # keep the first, the last and the events, evenly
            pick = np.linspace(0, len(kfs) - 1, max_keyframes).round().astype(int)
            kfs = [kfs[i] for i in pick]
        for k, kf in enumerate(kfs[:K]):
            out["objects"][k, :N] = kf.objects[:N]
            out["effector"][k] = kf.effector
            out["contact"][k, :N] = kf.contact[:N]
            out["visible"][k, :N] = kf.visible[:N]
            out["displacement"][k, :N] = kf.displacement[:N]
            out["keyframe_mask"][k] = True
        out["object_mask"][:N] = True
        return out

    # ---------------------------------------------------------------- serialisation
    def to_dict(self) -> dict:
        def arr(a):
            return None if a is None else np.asarray(a, float).round(5).tolist()

        return {
            "format": FORMAT,
            "version": VERSION,
            "fps": self.fps,
            "n_frames": self.n_frames,
            "image_size": self.image_size,
            "object_features": list(OBJECT_FEATURES),
            "effector_features": list(EFFECTOR_FEATURES),
            "tracks": [
                {
                    "id": t.id,
                    "solid": t.solid,
                    "lab": arr(t.lab),
                    "first_uv": arr(t.first_uv),
                    "first_frame": t.first_frame,
                    "first_p": arr(t.first_p),
                    "uv": arr(t.uv),
                    "p": arr(t.p),
                    "last_frame": t.last_frame,
                    "area": t.area,
                    "vector": arr(t.vector),
                }
                for t in self.tracks
            ],
            "keyframes": [
                {
                    "index": k.index,
                    "time_s": k.time_s,
                    "kinds": list(k.kinds),
                    "effector": arr(k.effector),
                    "objects": arr(k.objects),
                    "visible": k.visible.astype(int).tolist(),
                    "contact": k.contact.astype(int).tolist(),
                    "displacement": arr(k.displacement),
                    "displacement_3d": arr(k.displacement_3d),
                }
                for k in self.keyframes
            ],
            "effector_track": arr(self.effector_track),
            "effector_speed": arr(self.effector_speed),
            "object_tracks": arr(self.object_tracks),
            "contacts": self.contacts.astype(int).tolist(),
            "events": [list(e) for e in self.events],
        }

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), allow_nan=True, separators=(",", ":"))

    @classmethod
    def from_dict(cls, d: dict) -> "SemanticFlow":
        if d.get("format") != FORMAT or d.get("version") != VERSION:
            raise ValueError(
                f"not a {FORMAT} v{VERSION} document (format {d.get('format')!r}, version {d.get('version')!r})"
            )

        def arr(a, dtype=np.float32):
            return None if a is None else np.asarray(a, dtype)

        n = len(d["tracks"])
        tracks = [
            Track(
                t["id"],
                bool(t["solid"]),
                arr(t["lab"]),
                arr(t["first_uv"]),
                t["first_frame"],
                arr(t["first_p"]),
                arr(t["uv"]),
                arr(t["p"]),
                t["last_frame"],
                t["area"],
                arr(t["vector"]),
            )
            for t in d["tracks"]
        ]
        kfs = [
            Keyframe(
                k["index"],
                k["time_s"],
                tuple(k["kinds"]),
                arr(k["effector"]),
                arr(k["objects"]).reshape(n, len(OBJECT_FEATURES)),
                np.asarray(k["visible"], bool),
                np.asarray(k["contact"], bool),
                arr(k["displacement"]).reshape(n, 2),
                None if k["displacement_3d"] is None else arr(k["displacement_3d"]).reshape(n, 3),
            )
            for k in d["keyframes"]
        ]
        nf = int(d["n_frames"])
        return cls(
            float(d["fps"]),
            nf,
            int(d["image_size"]),
            tracks,
            kfs,
            arr(d["effector_track"]).reshape(nf, 2),
            arr(d["effector_speed"]).reshape(nf),
            arr(d["object_tracks"]).reshape(nf, n, 2),
            np.asarray(d["contacts"], bool).reshape(nf, n),
            [(int(f), int(t), str(k)) for f, t, k in d.get("events", [])],
        )

    @classmethod
    def from_json(cls, text: str) -> "SemanticFlow":
        return cls.from_dict(json.loads(text))


class FlowBuilder:
    """Streaming: ``add(frame_tokens, rgb)`` per frame, then ``finish() -> SemanticFlow``."""

    def __init__(self, fps: float, config: FlowConfig | None = None):
        from models.visaflow.tracking import PointTracker

        if not fps > 0:
            raise ValueError(f"fps must be > 0, got {fps!r}")
        self.fps = float(fps)
        self.cfg = config or FlowConfig()
        self.tracks: list[Track] = []
        self._tracker = PointTracker(stride=3, max_points=64, fb_threshold=self.cfg.fb_threshold)
        self._frames: list[dict] = []
        self._prev_gray = None
        self.size = None

    def _associate(self, ft: FrameTokens, frame: int) -> dict[int, int]:
        """-> {detection index: track id}"""
        dets = ft.objects
        cfg = self.cfg
        if not dets:
            return {}
        cost = np.full((len(dets), len(self.tracks)), np.inf)
        for i, o in enumerate(dets):
            for j, t in enumerate(self.tracks):
                if t.solid != o.solid:
                    continue
                dc = float(np.linalg.norm(o.lab - t.lab))
                dp = float(np.linalg.norm(o.uv - t.uv))
                if dc <= cfg.max_colour_distance and dp <= cfg.max_jump:
                    cost[i, j] = dc / cfg.colour_scale + dp / cfg.position_scale
        out: dict[int, int] = {}
        if self.tracks:
            rows, cols = linear_sum_assignment(cost)
            for r, c in zip(rows, cols):
                if cost[r, c] <= cfg.max_cost:
                    out[int(r)] = int(c)
        if cfg.reacquire_jump > 0:
            self._reacquire(dets, out, frame)
        for i, o in enumerate(dets):
            if i not in out:
                self.tracks.append(
                    Track(
                        len(self.tracks),
                        o.solid,
                        o.lab.copy(),
                        o.uv.copy(),
                        frame,
                        None if o.p is None else o.p.copy(),
                        o.uv.copy(),
                        o.p,
                        frame,
                        o.area,
                        o.vector(),
                    )
                )
                out[i] = len(self.tracks) - 1
        for i, j in out.items():
            o, t = dets[i], self.tracks[j]
            if o.area >= 0.6 * t.area:  # an unoccluded view: update the colour
                t.lab = 0.7 * t.lab + 0.3 * o.lab
            t.area = max(t.area, o.area)
            t.uv, t.p, t.last_frame, t.vector = o.uv.copy(), None if o.p is None else o.p.copy(), frame, o.vector()
        return out

    def _reacquire(self, dets: list, out: dict[int, int], frame: int) -> None:
        """Detections no track took join tracks unseen since an earlier frame (same class, colour within
        ``reacquire_colour_distance``, image jump within ``reacquire_jump``), the closest colours first; ``out``
        ({detection index: track id}) grows."""
        cfg = self.cfg
        taken = set(out.values())
        pairs = []  # (colour distance, detection, track)
        for i, o in enumerate(dets):
            if i in out:
                continue
            for t in self.tracks:
                if t.id in taken or t.last_frame >= frame - 1 or t.solid != o.solid:
                    continue
                dc = float(np.linalg.norm(o.lab - t.lab))
                if dc <= cfg.reacquire_colour_distance and float(np.linalg.norm(o.uv - t.uv)) <= cfg.reacquire_jump:
                    pairs.append((dc, i, t.id))
        for _, i, tid in sorted(pairs):
            if i not in out and tid not in taken:
                out[i] = tid
                taken.add(tid)

    def add(self, ft: FrameTokens, rgb: np.ndarray) -> None:
        frame = len(self._frames)
        self.size = ft.size
        assoc = self._associate(ft, frame)
        eff = ft.effector
        speed = np.nan
        if eff is not None and eff.mask is not None:
            tr = self._tracker.step(rgb, eff.mask)
            if np.isfinite(tr.motion):
                speed = tr.motion / (ft.size - 1) * self.fps
        contact = {tid: ft.objects[i].touch >= self.cfg.tokens.touch_threshold for i, tid in assoc.items()}
        self._frames.append(
            {
                "assoc": {tid: ft.objects[i] for i, tid in assoc.items()},
                "effector": eff,
                "speed": speed,
                "contact": contact,
                "occluded": self._occluded(eff, set(assoc.values()), frame),
            }
        )

    def _occluded(self, eff, seen: set, frame: int) -> set:
        """Track ids not seen in this frame whose last seen centre (at most ``occlusion_gap`` frames ago) lies
        inside the effector's mask and within ``occlusion_tip_radius`` of its tip: hidden under the tool."""
        gap = self.cfg.occlusion_gap
        if not gap or eff is None or eff.mask is None:
            return set()
        m = eff.mask
        H, W = m.shape
        out = set()
        for t in self.tracks:
            if t.id in seen or frame - t.last_frame > gap:
                continue
            if np.linalg.norm(t.uv - eff.uv) > self.cfg.occlusion_tip_radius:
                continue
            u, v = int(round(t.uv[0] * (W - 1))), int(round(t.uv[1] * (H - 1)))
            if m[max(0, v - 1) : v + 2, max(0, u - 1) : u + 2].any():
                out.add(t.id)
        return out

    def _drop_spurious_tracks(self) -> None:
        """Tracks seen in fewer than max(3, min_track_share x frames) frames are fragments: drop, renumber."""
        F = len(self._frames)
        seen = np.zeros(len(self.tracks), int)
        for fr in self._frames:
            for tid in fr["assoc"]:
                seen[tid] += 1
        keep = [t for t in range(len(self.tracks)) if seen[t] >= min(max(3, self.cfg.min_track_share * F), F)]
        new_id = {old: new for new, old in enumerate(keep)}
        self.tracks = [self.tracks[t] for t in keep]
        for new, t in enumerate(self.tracks):
            t.id = new
        for fr in self._frames:
            fr["assoc"] = {new_id[t]: o for t, o in fr["assoc"].items() if t in new_id}
            fr["contact"] = {new_id[t]: c for t, c in fr["contact"].items() if t in new_id}
            fr["occluded"] = {new_id[t] for t in fr["occluded"] if t in new_id}

    def finish(self) -> SemanticFlow:
        cfg = self.cfg
        self._drop_spurious_tracks()
        F, N = len(self._frames), len(self.tracks)
        size = self.size or 0
        eff_track = np.full((F, 2), np.nan, np.float32)
        obj_tracks = np.full((F, N, 2), np.nan, np.float32)
        obj_area = np.full((F, N), np.nan, np.float32)
        raw_contact = np.zeros((F, N), bool)
        speed = np.full(F, np.nan, np.float32)
        for f, fr in enumerate(self._frames):
            if fr["effector"] is not None:
                eff_track[f] = fr["effector"].uv
            for tid, o in fr["assoc"].items():
                obj_tracks[f, tid] = o.uv
                obj_area[f, tid] = o.area
            for tid, c in fr["contact"].items():
                raw_contact[f, tid] = c
            speed[f] = fr["speed"]
            if fr["occluded"] and not fr["speed"] > cfg.occlusion_max_speed:  # slow, or not measured
                raw_contact[f, list(fr["occluded"])] = True
        touch = _hysteresis(raw_contact, cfg.contact_hold)
        unit = 1.0 / max(1, size - 1)
        moving = _motion(
            obj_tracks, cfg.motion_px_per_frame * unit, cfg.contact_hold, cfg.min_displacement_px * unit, obj_area
        )  # [F, N]
        contacts = touch | moving  # what the effector acts on: touched (learned), or set moving (pushed, carried)
        events: dict[int, set] = {}
        track_events: list[tuple[int, int, str]] = []  # (frame, track, "touch" | "moved")
        if F:
            events.setdefault(0, set()).add("start")
            events.setdefault(F - 1, set()).add("end")
        sp = _smooth(np.nan_to_num(speed, nan=np.nanmax(speed) if np.isfinite(speed).any() else 0.0))
        tip_dist = (  # [F, N] (nan unknown): only the rest rule reads it
            np.linalg.norm(_hold_last(obj_tracks) - eff_track[:, None], axis=-1) if cfg.rest_before_motion else None
        )
        for t in range(N):
            for kind, on in (("touch", touch[:, t]), ("moved", moving[:, t])):
                for f in np.nonzero(on & ~np.r_[False, on[:-1]])[0]:
                    if (
                        kind == "touch"
                        and cfg.onset_to_pause
                        and (not cfg.onset_to_pause_carried_only or _carried(f, on, moving[:, t], cfg.contact_hold))
                    ):
                        f = _settle(f, on, sp, cfg.pause_speed, cfg.onset_to_pause)
                    elif (
                        kind == "moved"
                        and (g := _hidden_onset(f, obj_tracks[:, t], eff_track, cfg.hidden_motion_onset)) is not None
                    ):
                        f = g
                    elif kind == "moved" and cfg.rest_before_motion:
                        f = _rest_start(
                            f, sp, tip_dist[:, t], cfg.pause_speed, cfg.rest_before_motion, cfg.rest_tip_radius
                        )
                    events.setdefault(int(f), set()).add("contact" if kind == "touch" else "moved")
                    track_events.append((int(f), t, kind))
            on = contacts[:, t]
            for f in np.nonzero(~on & np.r_[False, on[:-1]])[0]:
                events.setdefault(int(f), set()).add("release")
        for f in range(1, F - 1):
            if sp[f] < cfg.pause_speed and sp[f] <= sp[f - 1] and sp[f] < sp[f + 1]:
                events.setdefault(f, set()).add("pause")
        frames = _merge(events, cfg.merge_frames)
        kfs = []
        last_vec = np.zeros((N, len(OBJECT_FEATURES)), np.float32)
        last_p = [None] * N
        seen_upto = 0
        for f in frames:
            for g in range(seen_upto, f + 1):
                for tid, o in self._frames[g]["assoc"].items():
                    last_vec[tid] = o.vector()
                    last_p[tid] = o.p
            seen_upto = f + 1
            fr = self._frames[f]
            vis = np.zeros(N, bool)
            vis[list(fr["assoc"])] = True
            disp = np.zeros((N, 2), np.float32)
            disp3 = np.zeros((N, 3), np.float32) if any(t.first_p is not None for t in self.tracks) else None
            for t in range(N):
                disp[t] = last_vec[t, :2] - self.tracks[t].first_uv
                if disp3 is not None and last_p[t] is not None and self.tracks[t].first_p is not None:
                    disp3[t] = last_p[t] - self.tracks[t].first_p
            eff = fr["effector"]
            ev = eff.vector() if eff is not None else np.zeros(len(EFFECTOR_FEATURES), np.float32)
            kfs.append(
                Keyframe(
                    int(f),
                    f / self.fps,
                    tuple(sorted(events[f])),
                    ev,
                    last_vec.copy(),
                    vis,
                    contacts[f].copy(),
                    disp,
                    disp3,
                )
            )
        return SemanticFlow(
            self.fps,
            F,
            size,
            self.tracks,
            kfs,
            eff_track,
            np.nan_to_num(speed, nan=0.0),
            obj_tracks,
            contacts,
            sorted(track_events),
        )


def _settle(f: int, on: np.ndarray, speed: np.ndarray, slow: float, within: int) -> int:
    """The middle of the first still spell (``speed < slow`` while ``on`` holds) that begins in [f, f + within]; f
    when there is none. Open fingers reach around an object, stop, close on it and lift: the contact falls
    inside the stop, not at its start."""
    F = len(on)
    for g in range(f, min(F, f + within + 1)):
        if not on[g]:
            break
        if speed[g] < slow:
            h = g
            while h + 1 < F and on[h + 1] and speed[h + 1] < slow:
                h += 1
            return (g + h) // 2
    return f


def _carried(f: int, on: np.ndarray, moving: np.ndarray, hold: int) -> bool:
    """The object moves while the touch that begins at ``f`` lasts (or within ``hold`` frames after it ends)."""
    e = f
    while e + 1 < len(on) and on[e + 1]:
        e += 1
    return bool(moving[f : e + hold + 1].any())


def _rest_start(f: int, speed: np.ndarray, tip_dist: np.ndarray, slow: float, within: int, radius: float) -> int:
    """For a motion onset at ``f`` while the effector is still (``speed < slow`` at f or f - 1): the start of that
    still spell, when it began at most ``within`` frames before f with the tip within ``radius`` of the object
    all along; else f. An object that moves the moment a resting tool does was touching it already."""
    h = f if speed[f] < slow else f - 1 if f > 0 and speed[f - 1] < slow else None
    if h is None:
        return f
    g0 = h
    while g0 > 0 and speed[g0 - 1] < slow:
        g0 -= 1
    d = tip_dist[g0 : h + 1]
    if f - g0 > within or not np.isfinite(d).any() or np.nanmax(d) > radius:
        return f
    return int(g0)


def _hidden_onset(f: int, track: np.ndarray, tip: np.ndarray, min_frames: int) -> int | None:
    """For a motion onset at ``f`` of a track (float [F, 2], nan unseen) that shows again at f or f + 1 after at
    least ``min_frames`` unseen frames (it moved out of view): the frame of that unseen spell where the tip (float
    [F, 2], nan unseen) came closest to where the track was last seen. None when the onset follows no such spell,
    the tip was never seen in it, or ``min_frames`` is 0 (off)."""
    if not min_frames:
        return None
    seen = np.isfinite(track[:, 0])
    shows = [r for r in (f, f + 1) if 0 < r < len(track) and seen[r] and not seen[r - 1]]
    if not shows:
        return None
    b = shows[0]  # seen again here, after an unseen spell that ends at b - 1
    a = b - 1
    while a >= 0 and not seen[a]:
        a -= 1
    if a < 0 or b - a - 1 < min_frames:
        return None
    d = np.linalg.norm(tip[a + 1 : b] - track[a], axis=-1)  # [b - a - 1]
    if not np.isfinite(d).any():
        return None
    return int(a + 1 + np.nanargmin(d))


def _hold_last(tracks: np.ndarray) -> np.ndarray:
    """float [F, N, 2] (nan unseen) -> the same, each unseen entry held at the track's last seen position."""
    p = tracks.copy()
    for f in range(1, len(p)):
        miss = ~np.isfinite(p[f, :, 0])
        p[f, miss] = p[f - 1, miss]
    return p


def _hysteresis(raw: np.ndarray, hold: int) -> np.ndarray:
    """bool [F, N]: on after ``hold`` consecutive raw frames on (back-dated to the first), off after ``hold`` off."""
    F, N = raw.shape
    out = np.zeros_like(raw)
    for n in range(N):
        state, run, start = False, 0, 0
        for f in range(F):
            if raw[f, n] != state:
                if run == 0:
                    start = f
                run += 1
                if run >= hold:
                    state = raw[f, n]
                    out[start : f + 1, n] = state
                    run = 0
                else:
                    out[f, n] = state
            else:
                run = 0
                out[f, n] = state
    return out


def _motion(
    tracks: np.ndarray, speed: float, hold: int, min_disp: float = 0.0, areas: np.ndarray | None = None
) -> np.ndarray:
    """tracks float [F, N, 2] (nan unseen; held at the last seen position) -> bool [F, N]: the object moves
    (central-difference image speed above ``speed`` per frame, with ``hold`` frames of hysteresis; a motion
    after which the object is less than ``min_disp`` from where it started is dropped; with ``areas`` [F, N] the
    before / after positions come from unoccluded views, at least 70% of the track's largest area, when there
    are any)."""
    F, N, _ = tracks.shape
    if F < 3 or N == 0:
        return np.zeros((F, N), bool)
    p = _hold_last(tracks)  # forward fill, then back fill the start
    for f in range(F - 2, -1, -1):
        miss = ~np.isfinite(p[f, :, 0])
        p[f, miss] = p[f + 1, miss]
    v = np.zeros((F, N))
    v[1:-1] = np.linalg.norm(p[2:] - p[:-2], axis=-1) / 2
    raw = np.nan_to_num(v, nan=0.0) > speed
    out = _hysteresis(raw, hold)
    for n in range(N):
        on = out[:, n]
        starts = np.nonzero(on & ~np.r_[False, on[:-1]])[0]
        ends = np.nonzero(on & ~np.r_[on[1:], False])[0]
        full = (
            np.ones(F, bool)
            if areas is None
            else np.nan_to_num(areas[:, n]) >= 0.7 * np.nanmax(np.r_[areas[:, n], 0.0])
        )
        for a, b in zip(starts, ends):
            pre = [f for f in range(a, -1, -1) if full[f]][:3] or list(range(max(0, a - 3), a + 1))
            post = [f for f in range(b, F) if full[f]][:4] or list(range(b, min(F, b + 4)))
            before = np.median(p[pre, n], axis=0)
            after = np.median(p[post, n], axis=0)
            if np.linalg.norm(after - before) < min_disp:
                out[a : b + 1, n] = False
    return out


def _smooth(x: np.ndarray) -> np.ndarray:
    if len(x) < 3:
        return x
    return np.convolve(np.r_[x[0], x, x[-1]], np.ones(3) / 3, mode="valid")


def _merge(events: dict[int, set], merge_frames: int) -> list[int]:
    """Event frames (start, end, contact, release, moved) all stay; a pause within ``merge_frames`` of an event
    or of a kept pause is dropped."""
    hard = sorted(f for f, k in events.items() if k - {"pause"})
    keep = list(hard)
    for f in sorted(f for f, k in events.items() if k == {"pause"}):
        if all(abs(f - g) > merge_frames for g in keep):
            keep.append(f)
    for f in list(events):
        if f not in keep:
            events.pop(f)
    return sorted(keep)


def build_flow(
    perception,
    frames: np.ndarray,
    fps: float,
    config: FlowConfig | None = None,
    depth: np.ndarray | None = None,
    camera=None,
    batch: int = 16,
) -> SemanticFlow:
    """Frames uint8 [T, H, W, 3] (RGB) -> SemanticFlow. ``depth`` [T, H, W] and ``camera`` optional."""
    from models.perception.tokens import frame_tokens

    cfg = config or FlowConfig()
    b = FlowBuilder(fps, cfg)
    S = perception.size
    cam = camera.resized(S, S) if camera is not None and (camera.width, camera.height) != (S, S) else camera
    for s in range(0, len(frames), batch):
        x, probs, heat = perception.infer(frames[s : s + batch])
        for i in range(len(x)):
            d = None
            if depth is not None:
                d = depth[s + i]
                if d.shape != (S, S):
                    d = cv2.resize(d, (S, S), interpolation=cv2.INTER_NEAREST)
            ft = frame_tokens(x[i], probs[i], heat[i], perception.config.output_stride, cfg.tokens, d, cam)
            b.add(ft, x[i])
    return b.finish()
