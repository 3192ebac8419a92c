"""The run folder's pictures (ROS-free): ``side_by_side.mp4`` an operator can read, and the top view of the path.

``side_by_side.mp4``: two panels of ``PANEL_PX`` (384 px) each, H.264 (yuv420p, what browsers and common players
open), written by imageio-ffmpeg's ffmpeg after the run (nothing of it on the hot path):

* **demo** (left): the demo video as published, with the ViSA-Flow semantic flow the ingest node sent
  (``/demo/semantic_flow``): the learned segmenter's masks of every frame (objects tinted in their colour, the
  effector in blue), the effector track so far (the LK track of the flow), contact events and keyframes;
* **robot** (right): the robot's camera (the policy's 128 px input, upscaled), with what the policy saw
  (``/vivla/objects``, projected with the camera's ``CameraInfo`` and pose), the chunk it sent last
  (``/vivla/ee_chunk``, projected, older points fading), the task stage of the sim's success predicate
  (``/sim/task_stage``; ground truth, shown only), the plan (``/vivla/plan``) and a red banner for a second
  after each chunk the controller refused, with its reason.

``plot_top_view``: the end-effector path (forward kinematics of the measured joints) over the table seen from
above, against the objects the policy perceived first, marked where each chunk arrived.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

#: px per panel side (>= 320: an operator can read it)
PANEL_PX = 384
#: s a refused chunk's banner stays on the robot panel
REFUSAL_SHOW_S = 1.0
EFFECTOR_RGB = (60, 120, 255)


@dataclass
class RobotOverlay:
    """What the robot panel shows, each list in time order: (sim time, value)."""

    #: PinholeCamera of the robot's agentview camera, or None (then nothing is projected)
    camera: object = None
    #: (t, [(position xyz in panda_link0, rgb 0..1, label, solid)]) from /vivla/objects
    objects: list = field(default_factory=list)
    #: (t, [k, 3] TCP targets in panda_link0) from /vivla/ee_chunk
    ee_chunks: list = field(default_factory=list)
    #: (t, dict of /sim/task_stage)
    stages: list = field(default_factory=list)
    #: (t, reason) of every chunk the controller refused
    refusals: list = field(default_factory=list)
    #: the plan text the policy decoded
    plan: str = ""


def _latest(items: list, t: float):
    """The value of the newest (time, value) at or before ``t`` (None if none)."""
    best = None
    for ti, v in items:
        if ti > t + 1e-9:
            break
        best = v
    return best


def _text(img, text: str, org, scale: float = 0.5, colour=(255, 255, 255), thick: int = 1) -> None:
    import cv2

    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), thick + 2, cv2.LINE_AA)
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, colour, thick, cv2.LINE_AA)


def _upscale(frame: np.ndarray, size: int) -> np.ndarray:
    import cv2

    return cv2.resize(np.ascontiguousarray(frame[..., :3]), (size, size), interpolation=cv2.INTER_CUBIC)


# ------------------------------------------------------------------------------------------ demo panel
def demo_masks(frames: list[np.ndarray], segmenter: str | Path | None = None) -> list:
    """The learned segmenter's masks of every demo frame: per frame [(bool mask [S, S], rgb 0..255, solid)] for the
    objects and the effector mask (or None). Runs after the run, off the hot path; [] when it cannot load."""
    import cv2

    from models.perception.tokens import DEFAULT_SEGMENTER, Perception
    from vivla_ros.core.scene_perception import lab_to_rgb

    try:
        perception = Perception.load(Path(segmenter) if segmenter else DEFAULT_SEGMENTER)
    except Exception:  # noqa: BLE001 - no masks is a poorer video, not a failed run
        return []
    out = []
    for f in frames:
        rgb = f[..., :3]
        if rgb.shape[0] != perception.size:
            rgb = cv2.resize(rgb, (perception.size, perception.size), interpolation=cv2.INTER_AREA)
        tok = perception.tokens(np.ascontiguousarray(rgb), keep_masks=True)
        objs = [
            (o.mask, tuple(int(255 * c) for c in lab_to_rgb(o.lab)), bool(o.solid))
            for o in tok.objects
            if o.mask is not None
        ]
        eff = tok.effector.mask if tok.effector is not None else None
        out.append((objs, eff))
    return out


def demo_panel(frame: np.ndarray, index: int, flow=None, masks=None, size: int = PANEL_PX) -> np.ndarray:
    """One demo frame with the semantic flow drawn on it (see the module docstring)."""
    import cv2

    img = _upscale(frame, size)
    if masks:
        objs, eff = masks
        tint = img.astype(np.float32)
        for m, colour, solid in objs:
            mm = cv2.resize(m.astype(np.uint8), (size, size), interpolation=cv2.INTER_NEAREST).astype(bool)
            tint[mm] = 0.45 * tint[mm] + 0.55 * np.array(colour, np.float32)
            contours, _ = cv2.findContours(mm.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
            img_c = tint.astype(np.uint8)
            cv2.drawContours(img_c, contours, -1, (255, 255, 255) if solid else (230, 230, 230), 2)
            tint = img_c.astype(np.float32)
        if eff is not None:
            mm = cv2.resize(eff.astype(np.uint8), (size, size), interpolation=cv2.INTER_NEAREST).astype(bool)
            tint[mm] = 0.5 * tint[mm] + 0.5 * np.array(EFFECTOR_RGB, np.float32)
        img = tint.clip(0, 255).astype(np.uint8)
    if flow is not None and len(flow.effector_track):
        k = min(index, len(flow.effector_track) - 1)
        pts = flow.effector_track[: k + 1] * size
        ok = np.all(np.isfinite(pts), axis=1)
        for a, b in zip(pts[:-1][ok[:-1] & ok[1:]], pts[1:][ok[:-1] & ok[1:]]):
            cv2.line(img, tuple(int(x) for x in a), tuple(int(x) for x in b), EFFECTOR_RGB, 2, cv2.LINE_AA)
        if ok[k]:
            cv2.circle(img, tuple(int(x) for x in pts[k]), 5, (255, 255, 255), -1, cv2.LINE_AA)
        for kf in flow.keyframes:
            if (
                kf.index <= k
                and ("contact" in kf.kinds or "moved" in kf.kinds)
                and kf.index < len(pts)
                and ok[kf.index]
            ):
                cv2.circle(img, tuple(int(x) for x in pts[kf.index]), 8, (255, 220, 0), 2, cv2.LINE_AA)
        touched = [t for f, t, kind in flow.events if f <= k and kind == "touch"]
        if touched:
            _text(img, "touched: " + ", ".join(f"#{t}" for t in touched), (8, size - 12))
    _text(img, f"demo  frame {index}", (8, 22), 0.65, thick=2)
    return img


# ------------------------------------------------------------------------------------------ robot panel
def robot_panel(frame: np.ndarray, t: float, t0: float, ov: RobotOverlay, size: int = PANEL_PX) -> np.ndarray:
    """The robot's camera at sim time ``t`` with what the policy saw and did (see the module docstring)."""
    import cv2

    img = _upscale(frame, size)
    cam = ov.camera
    if cam is not None:
        cam = cam.resized(size, size)
        for p, rgb, label, solid in _latest(ov.objects, t) or []:
            uv = cam.project(np.asarray(p, float))
            if not np.all(np.isfinite(uv)):
                continue
            c = tuple(int(255 * x) for x in rgb)
            u, v = int(uv[0]), int(uv[1])
            if solid:
                cv2.rectangle(img, (u - 11, v - 11), (u + 11, v + 11), c, 2)
            else:
                cv2.circle(img, (u, v), 14, c, 2)
            _text(img, label, (u + 13, v - 10), 0.4)
        ee = _latest(ov.ee_chunks, t)
        if ee is not None and len(ee):
            uv = cam.project(np.asarray(ee, float)[:, :3])
            ok = np.all(np.isfinite(uv), axis=1)
            n = len(uv)
            for i in range(n - 1):
                if ok[i] and ok[i + 1]:
                    g = int(255 * (1 - i / max(1, n - 1)))
                    cv2.line(
                        img,
                        (int(uv[i, 0]), int(uv[i, 1])),
                        (int(uv[i + 1, 0]), int(uv[i + 1, 1])),
                        (255, g, 0),
                        2,
                        cv2.LINE_AA,
                    )
            for i in np.flatnonzero(ok):
                cv2.circle(img, (int(uv[i, 0]), int(uv[i, 1])), 3, (255, 255, 0), -1, cv2.LINE_AA)
    stage = _latest(ov.stages, t)
    if stage:
        steps, done = stage.get("steps"), len(stage.get("done") or [])
        _text(
            img,
            f"stage {done}/{steps}: {stage.get('waiting_for') or ('done' if stage.get('success') else '')}",
            (8, size - 12),
            0.5,
            (120, 255, 120) if stage.get("success") else (255, 255, 255),
        )
    recent = [r for tr, r in ov.refusals if t - REFUSAL_SHOW_S <= tr <= t]
    if recent:
        cv2.rectangle(img, (0, 30), (size, 56), (200, 0, 0), -1)
        _text(img, f"REFUSED: {recent[-1][:44]}", (6, 49), 0.5)
    if ov.plan:
        _text(img, f"plan: {ov.plan[:44]}", (8, size - 36), 0.45, (255, 230, 150))
    _text(img, f"robot  t={t - t0:5.1f} s", (8, 22), 0.65, thick=2)
    return img


def side_by_side(
    demo: list[np.ndarray],
    robot: list[np.ndarray],
    robot_times: list[float],
    fps: float,
    demo_fps: float,
    t0: float,
    flow=None,
    masks=None,
    overlay: RobotOverlay | None = None,
    size: int = PANEL_PX,
) -> list[np.ndarray]:
    """Frames [size, 2 size, 3]: the demo (at its own rate, then held on its last frame) | the robot."""
    if not robot:
        return []
    ov = overlay or RobotOverlay()
    out = []
    for i, frame in enumerate(robot):
        k = min(int(i * demo_fps / fps), len(demo) - 1) if demo else -1
        left = (
            demo_panel(demo[k], k, flow, masks[k] if masks and k < len(masks) else None, size)
            if k >= 0
            else np.zeros((size, size, 3), np.uint8)
        )
        t = robot_times[i] if i < len(robot_times) else t0 + i / fps
        out.append(np.concatenate([left, robot_panel(frame, t, t0, ov, size)], axis=1))
    return out


def write_mp4(path: Path, frames: list[np.ndarray], fps: float) -> None:
    """H.264 in an mp4 (yuv420p, +faststart), with imageio-ffmpeg's ffmpeg binary."""
    import imageio.v2 as imageio

    with imageio.get_writer(
        path,
        fps=fps,
        codec="libx264",
        pixelformat="yuv420p",
        macro_block_size=16,
        ffmpeg_log_level="error",
        output_params=["-movflags", "+faststart"],
    ) as writer:
        for f in frames:
            writer.append_data(f)


# ------------------------------------------------------------------------------------------ top view
def draw_top_view(
    ax, measured: list, objects: list, chunk_times: list[float], t0: float, workspace=None, colorbar_fig=None
) -> None:
    """Draw the end-effector path seen from above (x, y in panda_link0) against the first objects the policy
    perceived, on matplotlib axes ``ax`` (chunk arrivals marked +)."""
    import matplotlib.pyplot as plt

    from vivla_ros.core.kinematics import PandaKinematics

    if measured:
        kin = PandaKinematics()
        step = max(1, len(measured) // 600)
        ts = np.array([t for t, _ in measured[::step]])
        xyz = np.array([kin.position(np.asarray(q, float)) for _, q in measured[::step]])
        sc = ax.scatter(xyz[:, 0], xyz[:, 1], c=ts - t0, s=4, cmap="viridis", zorder=2)
        ax.plot(xyz[:, 0], xyz[:, 1], lw=0.6, color="0.5", zorder=1)
        if colorbar_fig is not None:
            colorbar_fig.colorbar(sc, ax=ax, label="sim time since the demo was processed [s]", shrink=0.8)
        for tc in chunk_times:
            j = int(np.searchsorted(ts, tc))
            if 0 <= j < len(xyz):
                ax.plot(xyz[j, 0], xyz[j, 1], "k+", ms=6, zorder=3)
        ax.plot(xyz[0, 0], xyz[0, 1], "ko", ms=7, mfc="none", label="start")
        ax.legend(loc="upper right", fontsize=8)
    first = next((objs for _, objs in objects if objs), [])
    for p, rgb, label, solid in first:
        ax.scatter(
            [p[0]],
            [p[1]],
            s=260 if solid else 600,
            marker="s" if solid else "o",
            color=rgb,
            edgecolors="k",
            alpha=0.9 if solid else 0.5,
            zorder=0,
        )
        ax.annotate(label, (p[0], p[1]), textcoords="offset points", xytext=(8, 8), fontsize=8)
    if workspace is not None:
        (x0, y0), (x1, y1) = workspace
        ax.add_patch(plt.Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, ls="--", color="0.6"))
    ax.set_xlabel("x [m] (panda_link0)")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal")


def plot_top_view(
    path: Path, measured: list, objects: list, chunk_times: list[float], t0: float, title: str, workspace=None
) -> None:
    """``draw_top_view`` alone, in a file of its own."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 6))
    draw_top_view(ax, measured, objects, chunk_times, t0, workspace, colorbar_fig=fig)
    ax.set_title(title + "\n(+: chunk arrivals; objects as the policy first perceived them)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
