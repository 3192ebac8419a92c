"""``vivla demo``: the main job (see ``vivla_ros.oneshot``);
``--scripted``: the sim arm runs a scripted motion in the task scene, on video (a smoke run without a policy).

Steps (each a function, so later stages can swap the scripted expert for ingest + policy + controller):

1. :func:`make_run_dir`      ``runs/<UTC timestamp>/``
2. :func:`bring_up`          the sim node through ``vivla_ros.bringup.Stack`` (thread or process mode)
3. :class:`Recorder`         agentview frames, joint states, arm error and task success from the topics
4. :func:`plan_motion`       a scripted touch of the task's first object (``sim_bridge.scripted``)
5. :func:`stream_motion`     one ``/franka/joint_command`` per 1 ms cycle, paced to wall time (the sim's
                             libfranka-style checks see a smooth stream), plus gripper commands
6. :func:`write_outputs`     ``agentview.mp4`` (imageio-ffmpeg) and ``summary.json``

``--json`` prints the summary as JSON (at least task, success, duration_s, run_dir).
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from vivla_ros import constants as C
from vivla_ros.core.paths import make_run_dir  # noqa: F401 - where the run folders are made
from vivla_ros.seeds import parse_seeds

DEFAULT_TASK = "touch_red"


@dataclass(frozen=True)
class DemoConfig:
    """Options of ``vivla demo``."""

    #: task of the suite (sim_bridge.tasks)
    task: str = DEFAULT_TASK
    #: layout seed
    seed: int = 0
    #: parent folder of the run folders
    out: str = "runs"
    #: most sim seconds to run the motion for (None: the script's own length + 1 s settle)
    duration: float | None = None
    #: camera image size (square), px
    image_size: int = 128
    #: camera frame rate (and video fps), Hz
    fps: float = 20.0
    #: bring-up mode: "thread" (one process) or "process" (the sim as a child process)
    mode: str = "thread"
    #: peak joint speed of the scripted motion, rad/s
    speed: float = 0.8
    #: bring-up deadline, s
    startup_timeout_s: float = 60.0

    def __post_init__(self) -> None:
        from sim_bridge.tasks import TASKS, get_task

        if self.task not in TASKS:
            get_task(self.task)  # ValueError quoting the unknown name (the suite has hundreds of tasks)
        if self.duration is not None and not 0.5 <= self.duration <= 600:
            raise ValueError(f"DemoConfig.duration must be in [0.5, 600] s, got {self.duration!r}")
        if not 16 <= self.image_size <= 640:
            raise ValueError(f"DemoConfig.image_size must be in [16, 640], got {self.image_size!r}")
        if not 1 <= self.fps <= 60:
            raise ValueError(f"DemoConfig.fps must be in [1, 60], got {self.fps!r}")
        if self.mode not in ("thread", "process"):
            raise ValueError(f"DemoConfig.mode must be 'thread' or 'process', got {self.mode!r}")
        if not 0.05 <= self.speed <= 2.0:
            raise ValueError(f"DemoConfig.speed must be in [0.05, 2.0] rad/s, got {self.speed!r}")


def bring_up(cfg: DemoConfig):
    from vivla_ros.bringup import NodeSpec, Stack

    params = {
        "task": cfg.task,
        "seed": int(cfg.seed),
        "image_width": cfg.image_size,
        "image_height": cfg.image_size,
        "camera_rate": float(cfg.fps),
        "real_time_factor": 1.0,
    }
    return Stack([NodeSpec("sim", params=params)], mode=cfg.mode, timeout_s=cfg.startup_timeout_s)


class Recorder:
    """Collects what the demo reports, from the sim's topics (callbacks only store)."""

    def __init__(self, node, max_frames: int):
        from rclpy.qos import qos_profile_sensor_data
        from sensor_msgs.msg import Image, JointState
        from std_msgs.msg import Bool, String

        from sim_bridge.node import LATCHED_QOS, STATE_QOS

        self._lock = threading.Lock()
        self.frames: list[np.ndarray] = []
        self.max_frames = max_frames
        self.joint_state = None
        self.sim_time = 0.0
        self.success = False
        self.ever_succeeded = False
        self.errors: list[str] = []
        self.recording = True
        node.create_subscription(Image, C.TOPIC_AGENTVIEW_IMAGE, self._on_image, qos_profile_sensor_data)
        node.create_subscription(JointState, C.TOPIC_JOINT_STATES, self._on_js, STATE_QOS)
        node.create_subscription(Bool, C.TOPIC_TASK_SUCCESS, self._on_success, LATCHED_QOS)
        node.create_subscription(String, C.TOPIC_ARM_ERROR, self._on_error, LATCHED_QOS)

    def _on_image(self, msg) -> None:
        if msg.encoding != "rgb8":
            return
        img = np.frombuffer(bytes(msg.data), dtype=np.uint8).reshape(msg.height, msg.width, 3)
        with self._lock:
            if self.recording and len(self.frames) < self.max_frames:
                self.frames.append(img)

    def _on_js(self, msg) -> None:
        with self._lock:
            self.joint_state = msg
            self.sim_time = msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec

    def _on_success(self, msg) -> None:
        with self._lock:
            self.success = bool(msg.data)
            self.ever_succeeded |= self.success

    def _on_error(self, msg) -> None:
        if msg.data:
            with self._lock:
                if not self.errors or self.errors[-1] != msg.data:
                    self.errors.append(msg.data)

    def q(self) -> np.ndarray | None:
        with self._lock:
            js = self.joint_state
        if js is None:
            return None
        pos = dict(zip(js.name, js.position))
        return np.array([pos[n] for n in C.ARM_JOINTS])


def plan_motion(cfg: DemoConfig, q_start: np.ndarray):
    """The scripted expert: touch the first object the task names (stage 1)."""
    from sim_bridge.scene import build_scene
    from sim_bridge.scripted import touch_script
    from sim_bridge.tasks import get_task, sample_layout

    task = get_task(cfg.task)
    layout = sample_layout(task, cfg.seed)
    scene = build_scene(task, cfg.seed, layout=layout)
    target = next(o for step in task.steps for o in step.objects() if task.object(o).kind == "object")
    script = touch_script(scene.model, layout, target, q_start, speed=cfg.speed)
    if cfg.duration is not None and script.duration_s > cfg.duration:
        scale = cfg.duration / script.duration_s  # faster, still min-jerk: check the peaks stay in limits
        script.durations = [d * scale for d in script.durations]
        script.gripper = [(t * scale, w) for t, w in script.gripper]
        v, a = script.peak_rates()
        if np.any(v > 0.8 * np.array(C.DQ_MAX)) or np.any(a > 0.8 * np.array(C.DDQ_MAX)):
            raise ValueError(
                f"--duration {cfg.duration} s is too short for the scripted motion "
                f"(peak speed {v.max():.2f} rad/s, acceleration {a.max():.2f} rad/s^2 would exceed 80% "
                f"of Franka's limits)"
            )
    return script, target


def stream_motion(node, script, stop: threading.Event, sim_time=None, lead_s: float = 0.05) -> int:
    """Publish the script one command per 1 ms cycle; returns the cycles sent.

    Flow control: command ``k`` is sent once the sim's clock (``sim_time()``, from /joint_states) is within
    ``lead_s`` of its cycle, so a sim slower than real time (busy CPU, rendering) is never flooded; without
    ``sim_time`` it is paced to wall time."""
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64

    from sim_bridge.node import COMMAND_QOS

    pub = node.create_publisher(JointState, C.TOPIC_JOINT_COMMAND, COMMAND_QOS)
    grip = node.create_publisher(Float64, C.TOPIC_GRIPPER_COMMAND, COMMAND_QOS)
    deadline = time.monotonic() + 10.0  # the sim's subscription must be matched before the first command
    while pub.get_subscription_count() == 0 and time.monotonic() < deadline:
        time.sleep(0.01)
    t0 = time.monotonic()
    sim0 = sim_time() if sim_time is not None else 0.0
    sent = 0
    for k in range(1, script.n_cycles + 1):
        if stop.is_set():
            break
        if sim_time is not None:
            stall_deadline = time.monotonic() + 10.0
            while sim0 + k * C.CONTROL_PERIOD_S > sim_time() + lead_s and not stop.is_set():
                if time.monotonic() > stall_deadline:
                    raise RuntimeError("the sim's clock stopped advancing for 10 s")
                time.sleep(0.002)
        q, dq = script.sample(k)
        pub.publish(JointState(name=list(C.ARM_JOINTS), position=q.tolist(), velocity=dq.tolist()))
        width = script.gripper_at(k)
        if width is not None:
            grip.publish(Float64(data=float(width)))
        sent += 1
        if sim_time is None:
            ahead = t0 + k * C.CONTROL_PERIOD_S - time.monotonic()
            if ahead > 0.002:  # sleep in ~2 ms slices: the sim queues, each command is one cycle
                time.sleep(ahead)
    return sent


def write_outputs(run_dir: Path, frames: list[np.ndarray], fps: float, summary: dict) -> None:
    if frames:
        import imageio.v2 as imageio

        path = run_dir / "agentview.mp4"
        with imageio.get_writer(
            path, fps=fps, codec="libx264", quality=8, macro_block_size=16, ffmpeg_log_level="error"
        ) as writer:
            for f in frames:
                writer.append_data(f)
        summary["video"] = str(path)
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")


def run_demo(cfg: DemoConfig, progress=print) -> dict:
    wall0 = time.monotonic()
    stop = threading.Event()
    with bring_up(cfg) as stack:
        rec = Recorder(stack.node, max_frames=int(600 * cfg.fps))
        deadline = time.monotonic() + 20.0
        while rec.q() is None and time.monotonic() < deadline:
            time.sleep(0.02)
        q_start = rec.q()
        if q_start is None:
            raise RuntimeError("no /joint_states from the sim within 20 s")
        script, target = plan_motion(cfg, q_start)
        progress(
            f"[vivla demo] task {cfg.task!r} seed {cfg.seed}: touching {target} "
            f"({script.duration_s:.1f} s scripted motion), recording agentview at {cfg.fps:g} Hz"
        )
        sim_t0 = rec.sim_time
        sent = stream_motion(stack.node, script, stop, sim_time=lambda: rec.sim_time)
        settle_until = sim_t0 + script.duration_s + 1.0
        if cfg.duration is not None:
            settle_until = min(settle_until, sim_t0 + cfg.duration)
        deadline = time.monotonic() + 30.0
        while rec.sim_time < settle_until and time.monotonic() < deadline:
            time.sleep(0.02)
        rec.recording = False
        q_end = rec.q()
        summary = {
            "task": cfg.task,
            "instruction": _instruction(cfg.task),
            "seed": cfg.seed,
            "success": bool(rec.ever_succeeded),
            "duration_s": round(rec.sim_time - sim_t0, 3),
            "wall_s": round(time.monotonic() - wall0, 3),
            "commands_sent": sent,
            "frames": len(rec.frames),
            "arm_errors": list(rec.errors),
            "final_joint_error_rad": None if q_end is None else float(np.abs(q_end - script.waypoints[-1]).max()),
            "run_dir": None,  # set below, once there is something to write
            "mode": cfg.mode,
            "config": asdict(cfg),
        }
        frames = list(rec.frames)
    run_dir = make_run_dir(cfg.out)
    summary["run_dir"] = str(run_dir)
    write_outputs(run_dir, frames, cfg.fps, summary)
    return summary


def _instruction(task: str) -> str:
    from sim_bridge.tasks import get_task

    return get_task(task).instruction


# ---------------------------------------------------------------------------------------------- CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--task", default=None, help="task of the suite (default: the first unseen task; with --scripted: touch_red)"
    )
    parser.add_argument(
        "--seed",
        type=parse_seeds,
        default=(0,),
        help="layout seed of the robot's scene, or several (0..4, 0-4, 0,2,4): one run after another, each in its "
        "own run folder, then a tally of successes and refused chunks (default 0)",
    )
    parser.add_argument(
        "--embodiment",
        default="ur5",
        help="embodiment of the rendered expert demo: panda, ur5, allegro_hand (default ur5)",
    )
    parser.add_argument("--video", default=None, help="use the operator's own demo video (or rosbag2) instead")
    parser.add_argument("--checkpoint", default="", help="policy checkpoint folder (default: the shipped tiny one)")
    parser.add_argument(
        "--no-instruction",
        dest="no_instruction",
        action="store_true",
        help="publish no instruction: the policy learns the task from the video alone",
    )
    parser.add_argument("--timeout", type=float, default=40.0, help="sim seconds the policy may drive (default 40)")
    parser.add_argument("--out", default="runs", help="parent folder of the run folder (default runs/)")
    parser.add_argument(
        "--root", default=".", help="folder that --out must resolve inside (default: the current folder)"
    )
    parser.add_argument(
        "--image-size",
        dest="image_size",
        type=int,
        default=None,
        help="camera size, px (default: the policy's training size; scripted 128)",
    )
    parser.add_argument("--fps", type=float, default=None, help="camera rate and video fps (default 10; scripted 20)")
    parser.add_argument(
        "--mode",
        choices=("thread", "process", "container"),
        default=None,
        help="nodes as child processes (default), ingest + policy composed in one child process "
        "(container), or all in this process (thread; default with --scripted)",
    )
    parser.add_argument("--no-bag", dest="no_bag", action="store_true", help="do not record a rosbag2")
    parser.add_argument("--device", default="cpu", help="policy device: cpu or cuda (default cpu)")
    parser.add_argument(
        "--scripted", action="store_true", help="stage-1 smoke run: the sim arm runs a scripted touch, no policy"
    )
    parser.add_argument(
        "--duration",
        type=float,
        default=None,
        help="--scripted only: sim seconds for the motion (default: its length + 1 s)",
    )
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")


def _scripted_config(args: argparse.Namespace, seed: int) -> DemoConfig:
    return DemoConfig(
        task=args.task or DEFAULT_TASK,
        seed=seed,
        out=args.out,
        duration=args.duration,
        image_size=args.image_size or 128,
        fps=args.fps or 20.0,
        mode=args.mode or "thread",
    )


def _oneshot_config(args: argparse.Namespace, seed: int):
    from vivla_ros.oneshot import OneShotConfig

    return OneShotConfig(
        task=args.task,
        seed=seed,
        demo_embodiment=args.embodiment,
        video=args.video,
        checkpoint=args.checkpoint,
        instruction=not args.no_instruction,
        out=args.out,
        timeout_s=args.timeout,
        mode=args.mode or "process",
        image_size=args.image_size,
        camera_rate=args.fps or 10.0,
        record_bag=not args.no_bag,
        device=args.device,
    )


def _print_run(summary: dict, scripted: bool) -> None:
    if scripted:
        print(
            f"[vivla demo] {summary['task']}: success={summary['success']} "
            f"sim {summary['duration_s']:.1f} s in {summary['wall_s']:.1f} s wall, {summary['frames']} frames, "
            f"arm errors: {summary['arm_errors'] or 'none'}"
        )
        print(f"[vivla demo] video: {summary.get('video', '(no frames)')}")
    else:
        print(
            f"[vivla demo] {summary['task']} ({summary['split']}): success={summary['success']} after "
            f"{summary['duration_s']:.1f} sim s ({summary['wall_s']:.0f} s wall), {summary['chunks']} chunks, "
            f"arm errors: {summary['arm_errors'] or 'none'}"
        )
        print(f"[vivla demo] side by side: {summary.get('video', '(no frames)')}")
        print(f"[vivla demo] joints plot: {summary.get('plot')}")
    print(f"[vivla demo] run folder: {summary['run_dir']}")


def seed_tally(summaries: list[dict]) -> dict:
    """The runs of ``--seed A..B`` in one dict: per seed its success, refused and late chunks and run folder, the
    totals, and every run's summary (each is also in its run folder's ``summary.json``)."""
    rows = [
        {
            "seed": s["seed"],
            "success": bool(s["success"]),
            "refused_chunks": int(s.get("refused_chunks", 0)),
            "late_chunks_not_published": int(s.get("late_chunks_not_published", 0)),
            "arm_errors": len(s["arm_errors"]),
            "plan": s.get("plan"),
            "run_dir": s["run_dir"],
        }
        for s in summaries
    ]
    return {
        "task": summaries[0]["task"],
        "seeds": [r["seed"] for r in rows],
        "runs": len(rows),
        "successes": sum(r["success"] for r in rows),
        "refused_chunks": sum(r["refused_chunks"] for r in rows),
        "late_chunks_not_published": sum(r["late_chunks_not_published"] for r in rows),
        "arm_errors": sum(r["arm_errors"] for r in rows),
        "per_seed": rows,
        "summaries": summaries,
    }


def main(args: argparse.Namespace) -> int:
    from vivla_ros.core.paths import PathRefused, resolve_inside

    try:
        args.out = str(resolve_inside(args.out, getattr(args, "root", None) or ".", what="--out"))
    except PathRefused as exc:
        print(f"vivla demo: {exc}", file=sys.stderr)
        return 2
    seeds = args.seed if isinstance(args.seed, tuple) else (int(args.seed),)
    try:  # every run's config is checked before the first one starts
        cfgs = [(_scripted_config if args.scripted else _oneshot_config)(args, s) for s in seeds]
    except ValueError as exc:
        print(f"vivla demo: {exc}", file=sys.stderr)
        return 2
    quiet = getattr(args, "json", False)
    progress = (lambda *_: None) if quiet else print
    if not args.scripted:
        from vivla_ros.oneshot import run_oneshot
    summaries = []
    for cfg in cfgs:
        if args.scripted:
            try:
                summary = run_demo(cfg, progress=progress)
            except ValueError as exc:  # e.g. a --duration too short for the scripted motion
                print(f"vivla demo: {exc}", file=sys.stderr)
                return 2
        else:
            summary = run_oneshot(cfg, progress=progress)
        summaries.append(summary)
        if not quiet:
            _print_run(summary, args.scripted)
    if len(summaries) == 1:
        if quiet:
            print(json.dumps(summaries[0]))
    else:
        tally = seed_tally(summaries)
        # kept beside the run folders (each holds its own summary.json): <out>/<first run folder>_seeds.json
        path = Path(args.out) / f"{Path(summaries[0]['run_dir']).name}_seeds.json"
        path.write_text(json.dumps({k: v for k, v in tally.items() if k != "summaries"}, indent=1))
        tally["tally_file"] = str(path)
        if quiet:
            print(json.dumps(tally))
        else:
            print(
                f"[vivla demo] {tally['task']}, seeds {','.join(map(str, tally['seeds']))}: "
                f"{tally['successes']}/{tally['runs']} succeeded, {tally['refused_chunks']} refused and "
                f"{tally['late_chunks_not_published']} late chunks, {tally['arm_errors']} arm errors"
            )
            print(f"[vivla demo] tally: {path}")
    return 0 if not any(s["arm_errors"] for s in summaries) else 1


if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="vivla demo")
    add_arguments(parser)
    sys.exit(main(parser.parse_args()))
