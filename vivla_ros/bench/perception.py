"""``vivla bench perception --json``: the learned perception against sim ground truth, with an HSV baseline.

Videos: the scripted expert of each embodiment (panda, ur5, allegro_hand) runs tasks of the suite (each template
the expert supports in turn: touch1, touch2, touch3, push, and pick-and-place for the Franka,
seen and unseen) on held-out
scene seeds (>= ``sim_bridge.tasks.EVAL_SEED_MIN``), recorded at 10 Hz from the agentview camera at 128 px, with
camera and lighting jitter (``sim_bridge.experts.ViewJitter``). Per frame the sim gives the truth: object
centres, the tool point, and which objects the robot touches. Perception sees the RGB (+ depth and calibration
for the position metrics, as the robot's own camera gives them).

Keys:
- ``fps_per_camera``: tokens per second on one thread (segmenter + tokens, RGB + depth + calibration, 128 px);
- ``object_position_err_cm_p50`` / ``_p95``: detected object centres (depth path) vs the true centres, objects
  with at least 20 visible pixels, matched by Hungarian; ``..._rgb_only_...``: the table-plane path;
- ``detection_recall``: the share of those objects that got a token within 1.5 cm;
- ``association_accuracy``: over each video, a track's identity = its majority true object; the share of
  matched detections whose track is that object;
- ``effector_tip_err_px_p50`` per embodiment (frames where the true tip is visible);
- ``keyframe_recall`` per embodiment: true contact onsets (robot starts touching an object; contacts less than
  ``GT_GAP_FRAMES`` apart are one event) that the camera can see (the object shows at least ``MIN_VISIBLE_PX``
  pixels in some frame within +-``--tolerance`` frames of the onset) and that have a
  predicted contact keyframe with the same object within +-``--tolerance`` frames; ``keyframe_recall_all``: the
  same over every true onset, seen or not (an arm that hides what it pushes for the whole push, an object the
  jittered camera never sees); ``contact_events_hidden``: how many onsets the camera could not see;
  ``keyframe_recall_any``: any predicted contact keyframe that close (object not checked, seen onsets);
- ``keyframe_precision`` per embodiment: predicted touch / motion onsets that match a true contact onset of the
  same object within the tolerance (the rest are spurious events);
- ``hsv_baseline``: the same keys for ``models.perception.baseline.HSVPerception``;
- ``goals`` / ``goals_met``: fps >= 30, position p50 <= 1.5 cm, association >= 0.98, keyframe recall >= 0.9 for
  every embodiment.

``--seed`` takes one block of held-out scenes or several (``0,1,2,3`` or ``0-3``), pooled: one block of 10
videos per embodiment holds 16-19 contact onsets each, so one miss moves recall by 0.06.
"""

from __future__ import annotations

import json
import os
import time

import numpy as np

from vivla_ros.seeds import parse_seeds

GOALS = {
    "fps_per_camera": 30.0,
    "object_position_err_cm_p50": 1.5,
    "association_accuracy": 0.98,
    "keyframe_recall": 0.9,
}
#: templates the bench's videos cover (every embodiment's expert supports touch and push)
TEMPLATES = ("touch1", "touch2", "touch3", "push", "pick_place")
MIN_VISIBLE_PX = 20
#: true contacts separated by at most this many frames are one contact event (a push chatters)
GT_GAP_FRAMES = 5


def _debounce(on: np.ndarray, gap: int) -> np.ndarray:
    """bool [F, N]: fill off-runs of at most ``gap`` frames between two on-frames."""
    out = on.copy()
    for n in range(on.shape[1]):
        idx = np.nonzero(on[:, n])[0]
        for a, b in zip(idx[:-1], idx[1:]):
            if 1 < b - a <= gap + 1:
                out[a:b, n] = True
    return out


def add_arguments(parser) -> None:
    parser.add_argument("--json", action="store_true", help="print the result as one JSON object")
    parser.add_argument("--checkpoint", default=None, help="segmenter checkpoint (default: the shipped one)")
    parser.add_argument("--overlay", default=None, help="write the first video's flow overlay PNG here")
    parser.add_argument("--episodes", type=int, default=6, help="videos per embodiment")
    parser.add_argument("--camera-jitter", type=float, default=0.5, help="ViewJitter camera level in [0, 1]")
    parser.add_argument("--lighting-jitter", type=float, default=0.5, help="ViewJitter lighting level in [0, 1]")
    parser.add_argument("--tolerance", type=int, default=3, help="keyframe match tolerance, frames")
    parser.add_argument("--fps-frames", type=int, default=100, help="frames timed for fps_per_camera")
    parser.add_argument(
        "--seed",
        type=parse_seeds,
        default=(0,),
        help="block(s) of held-out scene seeds, pooled: 0, 0,1,2,3 or 0-3",
    )
    parser.add_argument("--no-baseline", action="store_true", help="skip the HSV baseline")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")


# ------------------------------------------------------------------------------------------ videos with truth
def record_video(
    embodiment: str,
    task_name: str,
    seed: int,
    size: int = 128,
    camera_jitter: float = 0.5,
    lighting_jitter: float = 0.5,
) -> dict:
    """One expert episode with per-frame truth (see the module doc)."""
    import mujoco

    from sim_bridge.experts import ViewJitter
    from sim_bridge.scene import SceneConfig
    from sim_bridge.sim import FrankaSim, SimConfig
    from vivla_ros.learning.experts import run_expert
    from vivla_ros.perception_data import frame_truth

    sim = FrankaSim(task_name, seed, SimConfig(scene=SceneConfig(embodiment=embodiment)))
    frames = []

    def on_record(s, driver):
        fr = frame_truth(s, driver, size, depth=True)
        fr["touch"] = {o.spec.name: s.robot_touches(o.spec.name) for o in s.layout.objects}
        fr.pop("seg", None)
        fr.pop("labels", None)
        frames.append(fr)

    try:
        with ViewJitter(sim, camera=camera_jitter, lighting=lighting_jitter, seed=seed):
            mujoco.mj_forward(sim.model, sim.data)
            ep = run_expert(sim, record_hz=10.0, image_size=16, cameras=("agentview",), on_record=on_record)
    finally:
        sim.close()
    return {"embodiment": embodiment, "task": task_name, "seed": seed, "success": ep.success, "frames": frames}


def iter_bench_videos(episodes: int, seed: int, camera_jitter: float, lighting_jitter: float):
    """The videos of one seed block, recorded one at a time (``episodes`` per embodiment; an expert that fails its
    task is skipped and the next scene of the block is tried)."""
    from sim_bridge.experts import supported
    from sim_bridge.tasks import EVAL_SEED_MIN, TASKS
    from vivla_ros.learning.experts import ExpertFailure
    from vivla_ros.perception_data import EMBODIMENTS

    counts = dict.fromkeys(EMBODIMENTS, 0)
    for e, emb in enumerate(EMBODIMENTS):
        by_template: dict[str, list[str]] = {}
        for t in TASKS.values():
            if t.template in TEMPLATES and supported(t, emb):
                by_template.setdefault(t.template, []).append(t.name)
        templates = sorted(by_template)
        rng = np.random.default_rng([seed, e, 5])
        k = 0
        while counts[emb] < episodes and k < 4 * episodes:
            names = by_template[templates[k % len(templates)]]  # the templates in turn, a task of each at random
            name = names[int(rng.integers(len(names)))]
            s = int(EVAL_SEED_MIN + 7_000_000 + 100_000 * seed + 1000 * e + k)
            k += 1
            try:
                v = record_video(emb, name, s, camera_jitter=camera_jitter, lighting_jitter=lighting_jitter)
            except ExpertFailure:
                continue
            counts[emb] += 1
            yield v


# ------------------------------------------------------------------------------------------ scoring
def _match(pred: np.ndarray, true: np.ndarray, gate: float) -> list[tuple[int, int, float]]:
    from models.perception.hungarian import linear_sum_assignment

    if not len(pred) or not len(true):
        return []
    d = np.linalg.norm(pred[:, None] - true[None], axis=-1)
    r, c = linear_sum_assignment(d)
    return [(int(i), int(j), float(d[i, j])) for i, j in zip(r, c) if d[i, j] <= gate]


class Scorer:
    """The bench's scores, accumulated one video at a time: ``add`` scores a video and keeps only numbers, so a run
    holds one video's frames at a time however many seed blocks it pools. ``result`` gives the keys of the module
    doc."""

    def __init__(self, perception, tolerance: int = 3):
        from models.perception.config import FlowConfig

        self.perception, self.tolerance, self.cfg = perception, tolerance, FlowConfig()
        self.videos = self.frames = 0
        self.pos_err: list[float] = []
        self.pos_err_rgb: list[float] = []
        self.tip_err: dict[str, list[float]] = {}
        self.det_hit = self.det_n = 0
        self.assoc_ok = self.assoc_n = 0
        self.recall: dict[str, list[bool]] = {}
        self.recall_all: dict[str, list[bool]] = {}
        self.recall_any: dict[str, list[bool]] = {}
        self.precision: dict[str, list[bool]] = {}
        self.hidden: dict[str, int] = {}

    def add(self, v: dict) -> None:
        """Score one video (``record_video``'s dict)."""
        from models.perception.camera import PinholeCamera
        from models.perception.flow import FlowBuilder
        from models.perception.tokens import frame_tokens

        self.videos += 1
        self.frames += len(v["frames"])
        emb = v["embodiment"]
        frames = v["frames"]
        rgb = np.stack([f["rgb"] for f in frames])
        depth = np.stack([f["depth"] for f in frames])
        cam: PinholeCamera = frames[0]["camera"]
        names = [o["name"] for o in frames[0]["objects"]]
        # one inference per frame: its tokens (depth path) feed the flow and the per-frame scores below
        x, probs, heat = self.perception.infer(rgb)
        stride = self.perception.config.output_stride
        fts = [
            frame_tokens(x[f], probs[f], heat[f], stride, self.cfg.tokens, depth[f], cam) for f in range(len(frames))
        ]
        builder = FlowBuilder(10.0, self.cfg)
        for f, ft in enumerate(fts):
            builder.add(ft, x[f])
        flow = builder.finish()
        track_votes: dict[int, dict[int, int]] = {}
        frame_match: list[dict[int, int]] = []
        visible = []  # per frame: bool [n], objects with at least MIN_VISIBLE_PX pixels
        for f, fr in enumerate(frames):
            true3 = np.array([o["p"] for o in fr["objects"]])
            vis = np.array([o["visible_px"] >= MIN_VISIBLE_PX for o in fr["objects"]])
            visible.append(vis)
            ft = fts[f]
            ft_rgb = frame_tokens(x[f], probs[f], heat[f], stride, self.cfg.tokens, None, cam, keep_masks=False)
            idx = np.nonzero(vis)[0]
            for toks, sink in ((ft, self.pos_err), (ft_rgb, self.pos_err_rgb)):
                pred = np.array([o.p for o in toks.objects]) if toks.objects else np.zeros((0, 3))
                m = _match(pred, true3[idx], 0.05)
                sink += [d * 100 for _, _, d in m]
                if toks is ft:
                    self.det_n += len(idx)
                    self.det_hit += sum(d <= 0.015 for _, _, d in m)
            # association truth: tracks' image positions this frame vs the true projected centres
            tuv = flow.object_tracks[f] * (cam.width - 1)  # [n_tracks, 2] px (nan unseen)
            seen = np.nonzero(np.isfinite(tuv[:, 0]))[0]
            true_uv = np.array([o["uv"] for o in fr["objects"]])
            mm = {}
            if len(seen) and len(idx):
                for i, j, _ in _match(tuv[seen], true_uv[idx], 4.0):
                    mm[int(seen[i])] = int(idx[j])
            frame_match.append(mm)
            for t, g in mm.items():
                track_votes.setdefault(t, {}).setdefault(g, 0)
                track_votes[t][g] += 1
            if fr["tip_visible"] and ft.effector is not None:
                self.tip_err.setdefault(emb, []).append(
                    float(np.linalg.norm(ft.effector.uv * (cam.width - 1) - fr["tip_uv"]))
                )
            elif fr["tip_visible"]:
                self.tip_err.setdefault(emb, []).append(float("inf"))
        identity = {t: max(votes, key=votes.get) for t, votes in track_votes.items()}
        for mm in frame_match:
            for t, g in mm.items():
                self.assoc_n += 1
                self.assoc_ok += identity[t] == g
        # contact onsets: truth vs predicted
        touch = _debounce(np.array([[fr["touch"][n] for n in names] for fr in frames]), GT_GAP_FRAMES)  # [F, n]
        pred_events = flow.contact_events()
        true_events = [
            (int(f0), j)
            for j in range(touch.shape[1])
            for f0 in np.nonzero(touch[:, j] & ~np.r_[False, touch[:-1, j]])[0]
        ]
        visible = np.stack(visible)  # [F, n]
        self.hidden.setdefault(emb, 0)
        for f0, j in true_events:
            near = [(f, t) for f, t in pred_events if abs(f - f0) <= self.tolerance]
            found = any(identity.get(t) == j for _, t in near)
            self.recall_all.setdefault(emb, []).append(found)
            if not visible[max(0, f0 - self.tolerance) : f0 + self.tolerance + 1, j].any():
                self.hidden[emb] += 1  # no camera sees this one: it counts in keyframe_recall_all only
                continue
            self.recall_any.setdefault(emb, []).append(bool(near))
            self.recall.setdefault(emb, []).append(found)
        for f, t in pred_events:
            self.precision.setdefault(emb, []).append(
                any(abs(f - f0) <= self.tolerance and identity.get(t) == j for f0, j in true_events)
            )

    def result(self) -> dict:
        pct = lambda xs, q: float(np.percentile(xs, q)) if len(xs) else float("nan")  # noqa: E731
        return {
            "object_position_err_cm_p50": round(pct(self.pos_err, 50), 3),
            "object_position_err_cm_p95": round(pct(self.pos_err, 95), 3),
            "object_position_rgb_only_err_cm_p50": round(pct(self.pos_err_rgb, 50), 3),
            "object_position_rgb_only_err_cm_p95": round(pct(self.pos_err_rgb, 95), 3),
            "detection_recall": round(self.det_hit / max(1, self.det_n), 4),
            "association_accuracy": round(self.assoc_ok / max(1, self.assoc_n), 4),
            "effector_tip_err_px_p50": {e: round(pct(v, 50), 2) for e, v in self.tip_err.items()},
            "keyframe_recall": {e: round(float(np.mean(v)), 3) for e, v in self.recall.items()},
            "keyframe_recall_all": {e: round(float(np.mean(v)), 3) for e, v in self.recall_all.items()},
            "keyframe_recall_any": {e: round(float(np.mean(v)), 3) for e, v in self.recall_any.items()},
            "keyframe_precision": {e: round(float(np.mean(v)), 3) for e, v in self.precision.items()},
            "contact_events": {e: len(v) for e, v in self.recall_all.items()},
            "contact_events_hidden": self.hidden,
        }


def score(perception, vids, tolerance: int = 3) -> dict:
    """The bench's scores over ``vids`` (an iterable of ``record_video`` dicts, consumed one at a time)."""
    scorer = Scorer(perception, tolerance)
    for v in vids:
        scorer.add(v)
    return scorer.result()


def fps(perception, frames: list[dict], n: int) -> float:
    import torch

    torch.set_num_threads(1)
    cam = frames[0]["camera"]
    for fr in frames[:3]:
        perception.tokens(fr["rgb"], fr["depth"], cam)
    t0 = time.perf_counter()
    for k in range(n):
        fr = frames[k % len(frames)]
        perception.tokens(fr["rgb"], fr["depth"], cam)
    return n / (time.perf_counter() - t0)


def run_bench(
    checkpoint: str | None = None,
    episodes: int = 6,
    camera_jitter: float = 0.5,
    lighting_jitter: float = 0.5,
    tolerance: int = 3,
    fps_frames: int = 100,
    seed: int | tuple[int, ...] = 0,
    baseline: bool = True,
    overlay: str | None = None,
    progress: bool = False,
) -> dict:
    import torch
    from tqdm import tqdm

    from models.perception.baseline import HSVPerception
    from models.perception.tokens import DEFAULT_SEGMENTER, Perception
    from vivla_ros.perception_data import EMBODIMENTS

    torch.set_num_threads(1)
    t0 = time.monotonic()
    checkpoint = str(checkpoint or DEFAULT_SEGMENTER)
    perc = Perception.load(checkpoint)
    hsv = HSVPerception(perc.size) if baseline else None
    seeds = (seed,) if isinstance(seed, int) else tuple(seed)
    scorers = [Scorer(perc, tolerance)] + ([Scorer(hsv, tolerance)] if hsv else [])
    timed: list[dict] = []  # the pooled run's first frames: what fps_per_camera times
    first = None  # the first video, for --overlay
    embodiments: set[str] = set()
    record_s = 0.0
    bar = tqdm(total=episodes * len(EMBODIMENTS) * len(seeds), desc="bench videos", disable=not progress)
    for s in seeds:
        videos = iter_bench_videos(episodes, s, camera_jitter, lighting_jitter)
        while True:
            t_rec = time.monotonic()
            v = next(videos, None)
            record_s += time.monotonic() - t_rec
            if v is None:
                break
            for sc in scorers:
                sc.add(v)  # the video's frames are dropped after this, but for the few kept below
            embodiments.add(v["embodiment"])
            timed += v["frames"][: max(fps_frames, 3) - len(timed)]
            first = first or (v if overlay else None)
            bar.update()
    bar.close()
    res = {
        "checkpoint": checkpoint,
        "seed_blocks": list(seeds),
        "videos": scorers[0].videos,
        "frames": scorers[0].frames,
        "embodiments": sorted(embodiments),
        "camera_jitter": camera_jitter,
        "lighting_jitter": lighting_jitter,
        "tolerance_frames": tolerance,
        "threads": 1,
        "fps_per_camera": round(fps(perc, timed, fps_frames), 1),
        **scorers[0].result(),
    }
    if hsv:
        res["hsv_baseline"] = {
            "fps_per_camera": round(fps(hsv, timed, fps_frames), 1),
            **scorers[1].result(),
        }
    res["goals"] = GOALS
    kr = res["keyframe_recall"]
    res["goals_met"] = {
        "fps_per_camera": res["fps_per_camera"] >= GOALS["fps_per_camera"],
        "object_position_err_cm_p50": res["object_position_err_cm_p50"] <= GOALS["object_position_err_cm_p50"],
        "association_accuracy": res["association_accuracy"] >= GOALS["association_accuracy"],
        "keyframe_recall": bool(kr) and all(v >= GOALS["keyframe_recall"] for v in kr.values()),
    }
    res["wall_s"] = {"record": round(record_s, 1), "total": round(time.monotonic() - t0, 1)}
    if first is not None:
        write_overlay(perc, first, overlay)
        res["overlay"] = overlay
    return res


def write_overlay(perception, video: dict, path: str) -> None:
    """The flow overlay of one bench video as a PNG (what ``/demo/flow_image`` shows)."""
    import imageio.v2 as imageio

    from models.perception.flow import build_flow
    from vivla_ros.core.flow_stage import flow_overlay

    frames = np.stack([f["rgb"] for f in video["frames"]])
    flow = build_flow(perception, frames, 10.0)
    _, probs, _ = perception.infer(frames[[k.index for k in flow.keyframes]])
    imageio.imwrite(path, flow_overlay(frames, flow, probs.argmax(1).astype(np.uint8)))


def main(args) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    res = run_bench(
        args.checkpoint,
        args.episodes,
        args.camera_jitter,
        args.lighting_jitter,
        args.tolerance,
        args.fps_frames,
        args.seed,
        not args.no_baseline,
        overlay=args.overlay,
        progress=not args.no_progress,
    )
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        for k, v in res.items():
            print(f"{k}: {v}")
    return 0
