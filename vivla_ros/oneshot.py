"""The main job (``vivla demo``): learn an unseen task from one video of another embodiment, in sim.

1. :func:`expert_video`   render the task's expert demonstration by another embodiment (``ur5`` by default)
                          in another layout, or read the operator's own ``--video FILE``
2. :func:`bring_up`       sim (lockstep) + controller + ingest + policy through ``vivla_ros.bringup.Stack``;
                          controller and policy run on the sim's clock, so a busy CPU slows the world down
                          instead of making commands late
3. :class:`RunMonitor`    what the run folder needs, from the topics (callbacks only store), and a rosbag2
                          of every topic (``vivla_ros.record.TopicRecorder``)
4. publish the demo frame by frame on ``/demo/video`` with ``start``/``end`` exactly as an operator would
   (``vivla_ros.publish_demo.DemoPublisher``), the instruction on ``/instruction`` (latched)
5. the policy drives the Franka until ``/sim/task_success`` or the timeout (sim seconds)
6. :func:`write_run_folder`  ``side_by_side.mp4`` (demo | robot), ``joints.png`` (commanded vs measured, chunk
                          boundaries marked), ``bag/`` (rosbag2), ``summary.json``
"""

from __future__ import annotations

import json
import threading
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from vivla_ros import constants as C

#: bring-up layouts of ``vivla demo`` (see OneShotConfig.mode)
BRINGUP_MODES = ("process", "container", "thread")


def default_task() -> str:
    from sim_bridge.tasks import NAMED_UNSEEN

    return NAMED_UNSEEN[0]


@dataclass(frozen=True)
class OneShotConfig:
    """Options of the one-shot ``vivla demo``."""

    #: task of the suite; None = the first unseen task
    task: str | None = None
    #: layout seed of the robot's scene
    seed: int = 0
    #: embodiment that performs the expert demonstration (panda, ur5, allegro_hand)
    demo_embodiment: str = "ur5"
    #: the demo is rendered in the layout of seed + this offset (another layout than the robot's)
    demo_seed_offset: int = 1000
    #: the operator's own demo video (or rosbag2) instead of a rendered one
    video: str | None = None
    #: policy checkpoint folder ("" = the shipped token policy, models/checkpoints/token_policy)
    checkpoint: str = ""
    #: publish the task's instruction on /instruction
    instruction: bool = True
    #: parent folder of the run folders
    out: str = "runs"
    #: most sim seconds the policy may drive before the run counts as failed
    timeout_s: float = 40.0
    #: bring-up: "process" (a child process per node: real parallelism), "container" (ingest + policy composed in
    #: one child process, sim and controller one each) or "thread" (all in this process)
    mode: str = "process"
    #: camera image size (square, px) of the sim; None = the policy's training image size (from the checkpoint)
    image_size: int | None = None
    #: camera frame rate (sim Hz) and output video fps
    camera_rate: float = 10.0
    #: speed of publishing the demo relative to its own frame rate (1 = as recorded)
    publish_speed: float = 1.0
    #: write a rosbag2 of every topic into the run folder
    record_bag: bool = True
    #: torch device of the policy
    device: str = "cpu"
    #: bring-up deadline, wall seconds
    startup_timeout_s: float = 180.0

    def __post_init__(self) -> None:
        from sim_bridge.robots import ROBOTS
        from sim_bridge.tasks import get_task

        if self.task is not None:
            get_task(self.task)  # ValueError quoting the unknown name
        if self.demo_embodiment not in ROBOTS:
            raise ValueError(f"demo_embodiment must be one of {sorted(ROBOTS)}, got {self.demo_embodiment!r}")
        if self.video is not None and not Path(self.video).exists():
            raise ValueError(f"--video {self.video!r} does not exist")
        if not 1.0 <= self.timeout_s <= 3600.0:
            raise ValueError(f"timeout_s must be in [1, 3600], got {self.timeout_s!r}")
        if self.mode not in BRINGUP_MODES:
            raise ValueError(f"mode must be one of {BRINGUP_MODES}, got {self.mode!r}")
        if self.image_size is not None and not 16 <= self.image_size <= 640:
            raise ValueError(f"image_size must be in [16, 640], got {self.image_size!r}")
        if not 1.0 <= self.camera_rate <= 60.0:
            raise ValueError(f"camera_rate must be in [1, 60], got {self.camera_rate!r}")
        if not 0.0 <= self.publish_speed <= 100.0:
            raise ValueError(f"publish_speed must be in [0, 100] (0 = as fast as possible), got {self.publish_speed!r}")
        if self.checkpoint and not Path(self.checkpoint).is_dir():
            raise ValueError(f"checkpoint {self.checkpoint!r} is not a folder")

    @property
    def task_name(self) -> str:
        return self.task or default_task()

    @property
    def checkpoint_dir(self) -> Path:
        return Path(self.checkpoint).resolve() if self.checkpoint else C.DEFAULT_POLICY_CHECKPOINT


#: smallest side of a rendered demo video (the learned perception reads 128 px frames)
DEMO_VIDEO_MIN_PX = 128


def policy_demo_settings(checkpoint: Path) -> dict:
    """What the checkpoint says about the demos it was trained on: image size and preprocessing."""
    cfg = json.loads((checkpoint / "config.json").read_text())
    meta = cfg.get("meta", {}) if isinstance(cfg, dict) else {}
    if meta.get("kind") == "token_policy":  # policy v2: 128 px RGB + depth, the demo as a SemanticFlow
        return {"image_size": 128, "preprocess": "identity", "fps": 10.0, "tokens": True}
    model = cfg.get("config", cfg) if isinstance(cfg, dict) else {}
    size = int(model.get("vision", {}).get("img_size", 64)) if isinstance(model.get("vision"), dict) else 64
    return {
        "image_size": size,
        "preprocess": str(meta.get("demo_preprocess", "identity")),
        "fps": float(meta.get("action_rate_hz", 10.0)),
    }


# ------------------------------------------------------------------------------------------ 1. the demo video
def expert_video(cfg: OneShotConfig, image_size: int) -> tuple[list[tuple[np.ndarray, int]], str]:
    """(frames with video time in ns, a description); rendered by the expert or read from --video."""
    if cfg.video:
        from vivla_ros.publish_demo import iter_file_frames

        frames = list(iter_file_frames(cfg.video))
        if not frames:
            raise ValueError(f"--video {cfg.video!r} holds no readable frames")
        return frames, f"operator video {cfg.video}"
    from vivla_ros.learning.rollout import make_demo

    video, _ep = make_demo(
        cfg.task_name, cfg.seed + cfg.demo_seed_offset, embodiment=cfg.demo_embodiment, image_size=image_size
    )
    period_ns = int(1e9 / 10.0)  # experts record at the policy's 10 Hz
    return [
        (f, i * period_ns) for i, f in enumerate(video)
    ], f"{cfg.demo_embodiment} expert, layout seed {cfg.seed + cfg.demo_seed_offset}"


# ------------------------------------------------------------------------------------------ 2. bring-up
def bring_up(cfg: OneShotConfig, demo: dict, log_dir: Path):
    from vivla_ros.bringup import NodeSpec, Stack

    sim = {
        "task": cfg.task_name,
        "seed": int(cfg.seed),
        "lockstep": True,
        "image_width": cfg.image_size,
        "image_height": cfg.image_size,
        "camera_rate": float(cfg.camera_rate),
    }
    controller = {"use_sim_time": True}
    ingest = {
        "fps": float(demo["fps"]),
        "height": int(demo["image_size"]),
        "width": int(demo["image_size"]),
        "preprocess": demo["preprocess"],
    }
    policy = {
        "use_sim_time": True,
        "checkpoint": str(cfg.checkpoint_dir),
        "device": cfg.device,
        "require_demo": True,
        "demo_fps": float(demo["fps"]),
        "action_rate_hz": float(demo["fps"]),
    }
    specs = [
        NodeSpec("sim", params=sim),
        NodeSpec("controller", params=controller),
        NodeSpec("ingest", params=ingest),
        NodeSpec("policy", params=policy),
    ]
    # the helper node (run monitor, recorder discovery, demo publisher) spins on one thread: the high-rate topics
    # are taken by the recorder's own thread, nothing here needs more
    return Stack(
        specs,
        mode="thread" if cfg.mode == "thread" else "process",
        timeout_s=cfg.startup_timeout_s,
        log_dir=log_dir,
        num_threads=1 if cfg.mode != "thread" else 8,
        compose=("ingest", "policy") if cfg.mode == "container" else (),
    )


# ------------------------------------------------------------------------------------------ 3. monitoring
class RunMonitor:
    """Everything the run folder shows, collected from the topics (callbacks only append under a lock)."""

    def __init__(self, node, max_frames: int = 20000, recorder=None):
        """``recorder``: a ``TopicRecorder`` of the run; the 250 Hz joint states and the 1 kHz commands are then
        read from its take thread (``add_tap``) instead of by subscriptions of their own on ``node``'s executor,
        which cost ~1-2 ms of Python per message here and slowed the lockstep sim down."""
        from rclpy.qos import qos_profile_sensor_data
        from sensor_msgs.msg import Image, JointState
        from std_msgs.msg import Bool, String
        from trajectory_msgs.msg import JointTrajectory

        from sim_bridge.node import LATCHED_QOS

        self._lock = threading.Lock()
        self.max_frames = max_frames
        self.frames: list[np.ndarray] = []
        self.frame_times: list[float] = []  # sim time of each frame (its stamp)
        #: what the video draws (vivla_ros.run_video.RobotOverlay): objects, ee chunks, stages, refusals over time
        self.objects: list = []
        self.ee_chunks: list = []
        self.stages: list = []
        self.refusal_times: list = []
        self.camera_k: tuple | None = None  # (K 3x3 row-major, width, height) of the agentview camera
        self.camera_pose = None  # 4x4 optical frame in panda_link0
        self.flow_json: str | None = None  # the ingest node's SemanticFlow of the demo
        self.measured: list[tuple[float, np.ndarray]] = []  # (sim t, q[7]) at the joint-state rate
        self.commanded: list[tuple[float, np.ndarray]] = []  # (cycle time stamped by the controller, q[7]), every 10th
        self.chunks: list[float] = []  # arrival sim time of each chunk
        self.sim_time = 0.0
        self.success = False
        self.success_time: float | None = None
        self.errors: list[str] = []
        self.policy_status: list[dict] = []
        #: chunks the controller refused, and why (reason -> count), from /franka/controller_status
        self.refused = 0
        self.refusals: dict[str, int] = {}
        #: chunks the policy computed too late to publish (all points past; /vivla/policy_status "late")
        self.late = 0
        #: (sim, wall) time at which the ingest's "published" status arrived, per demo session (the drive starts there)
        self.published_at: dict = {}
        #: the plan the policy decoded from the demo (/vivla/plan)
        self.plan = ""
        #: chunks the controller accepted after cutting waypoints off / clamping them (controller status stats)
        self.truncated = 0
        self.clamped = 0
        #: the sim's success predicate, step by step (/sim/task_stage; ground truth, shown, never fed back)
        self.stage: dict = {}
        self._n_cmd = 0
        node.create_subscription(Image, C.TOPIC_AGENTVIEW_IMAGE, self._on_image, qos_profile_sensor_data)
        if recorder is not None:
            from rclpy.serialization import deserialize_message

            recorder.add_tap(C.TOPIC_JOINT_STATES, lambda data, _t: self._on_js(deserialize_message(data, JointState)))
            recorder.add_tap(C.TOPIC_JOINT_COMMAND, lambda data, _t: self._on_cmd(data, raw=JointState))
        else:
            node.create_subscription(JointState, C.TOPIC_JOINT_STATES, self._on_js, qos_profile_sensor_data)
            node.create_subscription(JointState, C.TOPIC_JOINT_COMMAND, self._on_cmd, 1000)
        node.create_subscription(JointTrajectory, C.TOPIC_ACTION_CHUNK, self._on_chunk, 10)
        node.create_subscription(Bool, C.TOPIC_TASK_SUCCESS, self._on_success, LATCHED_QOS)
        node.create_subscription(String, C.TOPIC_ARM_ERROR, self._on_error, LATCHED_QOS)
        from vivla_ros.nodes.policy_node import STATUS_QOS

        node.create_subscription(String, C.TOPIC_POLICY_STATUS, self._on_policy_status, STATUS_QOS)
        from vivla_ros.nodes.controller_node import STATUS_QOS as CONTROLLER_STATUS_QOS

        node.create_subscription(String, C.TOPIC_CONTROLLER_STATUS, self._on_controller_status, CONTROLLER_STATUS_QOS)
        from vivla_ros.nodes.policy_node import LATCHED

        node.create_subscription(String, C.TOPIC_PLAN, self._on_plan, LATCHED)
        node.create_subscription(String, C.TOPIC_TASK_STAGE, self._on_stage, LATCHED_QOS)
        from geometry_msgs.msg import PoseStamped
        from nav_msgs.msg import Path as PathMsg
        from sensor_msgs.msg import CameraInfo
        from visualization_msgs.msg import MarkerArray

        from vivla_ros.nodes.ingest_node import PROCESSED_QOS

        node.create_subscription(CameraInfo, C.TOPIC_AGENTVIEW_INFO, self._on_camera_info, qos_profile_sensor_data)
        node.create_subscription(PoseStamped, C.TOPIC_AGENTVIEW_POSE, self._on_camera_pose, LATCHED_QOS)
        node.create_subscription(MarkerArray, C.TOPIC_OBJECTS, self._on_objects, 10)
        node.create_subscription(PathMsg, C.TOPIC_EE_CHUNK, self._on_ee_chunk, 10)
        node.create_subscription(String, C.TOPIC_DEMO_FLOW, self._on_flow, PROCESSED_QOS)
        from vivla_ros.publish_demo import status_reader_qos

        node.create_subscription(String, C.TOPIC_DEMO_STATUS, self._on_demo_status, status_reader_qos())

    def _on_camera_info(self, msg) -> None:
        if self.camera_k is None and msg.width > 0 and msg.height > 0:
            self.camera_k = (list(msg.k), int(msg.width), int(msg.height))

    def _on_camera_pose(self, msg) -> None:
        from models.perception.camera import pose_to_matrix

        p, q = msg.pose.position, msg.pose.orientation
        try:
            self.camera_pose = pose_to_matrix((p.x, p.y, p.z), (q.w, q.x, q.y, q.z))
        except ValueError:
            pass

    def _on_objects(self, msg) -> None:
        labels = {m.id: m.text for m in msg.markers if m.ns == "labels"}
        objs = [
            (
                (m.pose.position.x, m.pose.position.y, m.pose.position.z),
                (m.color.r, m.color.g, m.color.b),
                labels.get(m.id, str(m.id)).split(" ")[0],
                m.ns == "objects",
            )
            for m in msg.markers
            if m.ns in ("objects", "targets")
        ]
        with self._lock:
            self.objects.append((self.sim_time, objs))

    def _on_ee_chunk(self, msg) -> None:
        pts = np.array([[ps.pose.position.x, ps.pose.position.y, ps.pose.position.z] for ps in msg.poses])
        with self._lock:
            self.ee_chunks.append((self.sim_time, pts))

    def _on_demo_status(self, msg) -> None:
        try:
            event = json.loads(msg.data)
        except ValueError:
            return
        if isinstance(event, dict) and event.get("event") == "published":
            with self._lock:  # the sim time the ingest's verdict came at, per demo session
                self.published_at.setdefault(event.get("session"), (self.sim_time, time.monotonic()))

    def published_time(self, session) -> tuple[float, float]:
        """(sim time, wall ``time.monotonic()``) at which the ingest's "published" status of ``session`` arrived
        (now, if it has not yet)."""
        with self._lock:
            return self.published_at.get(session, (self.sim_time, time.monotonic()))

    def _on_flow(self, msg) -> None:
        with self._lock:
            self.flow_json = msg.data

    def _on_stage(self, msg) -> None:
        try:
            stage = json.loads(msg.data)
        except ValueError:
            return
        if isinstance(stage, dict):
            with self._lock:
                self.stage = stage
                self.stages.append((self.sim_time, stage))

    def _on_controller_status(self, msg) -> None:
        try:
            st = json.loads(msg.data)
            stats = st.get("stats", {})
            n = int(stats.get("chunks_rejected", 0))
            truncated, clamped = int(stats.get("chunks_truncated", 0)), int(stats.get("chunks_clamped", 0))
        except (ValueError, TypeError, AttributeError):
            return
        with self._lock:
            self.truncated, self.clamped = max(self.truncated, truncated), max(self.clamped, clamped)
            if n > self.refused:
                reason = str(st.get("last_rejection") or "unknown")
                key = reason.split(": ", 1)[-1].split(" (")[0][:120]
                self.refusals[key] = self.refusals.get(key, 0) + n - self.refused
                self.refused = n
                self.refusal_times.append((self.sim_time, key))

    def _on_plan(self, msg) -> None:
        with self._lock:
            self.plan = msg.data

    def _on_image(self, msg) -> None:
        from vivla_ros.conversions import image_msg_to_array

        try:
            img = image_msg_to_array(msg)
        except ValueError:
            return
        with self._lock:
            if len(self.frames) < self.max_frames:
                self.frames.append(img)
                self.frame_times.append(msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec)

    def _on_js(self, msg) -> None:
        pos = dict(zip(msg.name, msg.position))
        try:
            q = np.array([pos[n] for n in C.ARM_JOINTS])
        except KeyError:
            return
        t = msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec
        with self._lock:
            self.sim_time = t
            self.measured.append((t, q))

    def _on_cmd(self, msg, raw=None) -> None:
        self._n_cmd += 1
        if self._n_cmd % 10:
            return
        if raw is not None:  # CDR bytes from the recorder's tap: only every 10th is decoded
            from rclpy.serialization import deserialize_message

            msg = deserialize_message(msg, raw)
        if len(msg.position) != 7:
            return
        t = msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec  # the 1 kHz cycle the command is for
        with self._lock:
            self.commanded.append((t if t > 0 else self.sim_time, np.asarray(msg.position, dtype=float)))

    def _on_chunk(self, msg) -> None:
        with self._lock:
            self.chunks.append(self.sim_time)

    def _on_success(self, msg) -> None:
        with self._lock:
            if msg.data and not self.success:
                self.success, self.success_time = True, self.sim_time

    def _on_error(self, msg) -> None:
        if msg.data:
            with self._lock:
                if not self.errors or self.errors[-1] != msg.data:
                    self.errors.append(msg.data)

    def _on_policy_status(self, msg) -> None:
        try:
            event = json.loads(msg.data)
        except ValueError:
            return
        with self._lock:
            self.policy_status = (self.policy_status + [event])[-50:]
            if isinstance(event, dict) and event.get("state") == "late":
                self.late += 1

    def snapshot(self) -> dict:
        with self._lock:
            return {
                "frames": list(self.frames),
                "frame_times": list(self.frame_times),
                "measured": list(self.measured),
                "commanded": list(self.commanded),
                "chunks": list(self.chunks),
                "errors": list(self.errors),
                "objects": list(self.objects),
                "ee_chunks": list(self.ee_chunks),
                "stages": list(self.stages),
                "refusal_times": list(self.refusal_times),
                "camera_k": self.camera_k,
                "camera_pose": self.camera_pose,
                "flow_json": self.flow_json,
                "plan": self.plan,
            }


# ------------------------------------------------------------------------------------------ 6. outputs
def plot_joints(path: Path, measured, commanded, chunks, t0: float, title: str, objects=None, workspace=None) -> None:
    """Commanded vs measured joints (chunk arrivals marked), and beside them the end-effector path seen from above
    against the objects the policy perceived (``vivla_ros.run_video.draw_top_view``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from vivla_ros.run_video import draw_top_view

    fig = plt.figure(figsize=(16, 12))
    grid = fig.add_gridspec(7, 2, width_ratios=(1.6, 1.0))
    axes = [fig.add_subplot(grid[j, 0]) for j in range(7)]
    for ax in axes[1:]:
        ax.sharex(axes[0])
    tm = np.array([t for t, _ in measured]) - t0 if measured else np.zeros(0)
    qm = np.array([q for _, q in measured]) if measured else np.zeros((0, 7))
    tc = np.array([t for t, _ in commanded]) - t0 if commanded else np.zeros(0)
    qc = np.array([q for _, q in commanded]) if commanded else np.zeros((0, 7))
    for j, ax in enumerate(axes):
        if len(tc):
            ax.plot(tc, qc[:, j], lw=1.2, label="commanded")
        if len(tm):
            ax.plot(tm, qm[:, j], lw=0.8, ls="--", label="measured")
        for t in chunks:
            ax.axvline(t - t0, color="0.8", lw=0.5, zorder=0)
        ax.set_ylabel(f"j{j + 1} [rad]")
    axes[0].legend(loc="upper right", fontsize=8)
    axes[0].set_title(title + " (grey lines: chunk arrivals)")
    axes[-1].set_xlabel("sim time since the demo was processed [s]")
    top = fig.add_subplot(grid[1:6, 1])
    draw_top_view(top, measured, objects or [], chunks, t0, workspace, colorbar_fig=fig)
    top.set_title(
        "end-effector path from above (+: chunk arrivals; objects as the policy first perceived them)", fontsize=9
    )
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def write_run_folder(
    run_dir: Path, demo_frames: list[np.ndarray], snap: dict, summary: dict, fps: float, demo_fps: float, t0: float
) -> None:
    """``side_by_side.mp4`` (demo with its semantic flow | robot with what the policy saw and did), ``joints.png``,
    ``top_view.png`` and ``summary.json`` (see ``vivla_ros.run_video``); after the run, off the hot path."""
    from vivla_ros import run_video
    from vivla_ros.core.safety import SafetyConfig

    t_write = time.monotonic()
    flow = None
    if snap.get("flow_json"):
        from models.perception.flow import SemanticFlow

        try:
            flow = SemanticFlow.from_json(snap["flow_json"])
        except (ValueError, KeyError, TypeError):
            flow = None
    camera = None
    if snap.get("camera_k") and snap.get("camera_pose") is not None:
        from models.perception.camera import PinholeCamera

        k, w, h = snap["camera_k"]
        camera = PinholeCamera.from_k(k, w, h, snap["camera_pose"])
    overlay = run_video.RobotOverlay(
        camera=camera,
        objects=snap.get("objects", []),
        ee_chunks=snap.get("ee_chunks", []),
        stages=snap.get("stages", []),
        refusals=snap.get("refusal_times", []),
        plan=snap.get("plan", ""),
    )
    masks = run_video.demo_masks(demo_frames) if snap["frames"] else []
    frames = run_video.side_by_side(
        demo_frames,
        snap["frames"],
        snap.get("frame_times", []),
        fps,
        demo_fps,
        t0,
        flow=flow,
        masks=masks,
        overlay=overlay,
    )
    if frames:
        run_video.write_mp4(run_dir / "side_by_side.mp4", frames, fps)
        summary["video"] = str(run_dir / "side_by_side.mp4")
        summary["video_size"] = [int(frames[0].shape[1]), int(frames[0].shape[0])]
    sc = SafetyConfig()
    workspace = ((sc.workspace_min[0], sc.workspace_min[1]), (sc.workspace_max[0], sc.workspace_max[1]))
    plot_joints(
        run_dir / "joints.png",
        snap["measured"],
        snap["commanded"],
        snap["chunks"],
        t0,
        f"{summary['task']}: success={summary['success']}",
        objects=snap.get("objects", []),
        workspace=workspace,
    )
    summary["plot"] = str(run_dir / "joints.png")
    run_video.plot_top_view(
        run_dir / "top_view.png",
        snap["measured"],
        snap.get("objects", []),
        snap["chunks"],
        t0,
        f"{summary['task']}: success={summary['success']}",
        workspace=workspace,
    )
    summary["top_view"] = str(run_dir / "top_view.png")
    summary.setdefault("timing", {})["outputs_wall_s"] = round(time.monotonic() - t_write, 3)
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")


def first_chunk_delay(chunk_times: list[float], t0: float) -> float | None:
    """Sim seconds from the demo's acceptance (``t0``) to the first chunk after it; None if none came."""
    after = [t for t in chunk_times if t >= t0]
    return round(after[0] - t0, 3) if after else None


def stage_reached(stage: dict) -> dict:
    """The summary's view of the sim's success predicate (``/sim/task_stage``): steps done of all, what it waits for."""
    if not stage:
        return {"stage": None, "steps": None, "done": [], "waiting_for": None, "success": None}
    return {k: stage.get(k) for k in ("stage", "steps", "done", "waiting_for", "success")}


# ------------------------------------------------------------------------------------------ the run
def run_oneshot(cfg: OneShotConfig, progress=print) -> dict:
    from sim_bridge.tasks import get_task
    from vivla_ros.core.paths import make_run_dir
    from vivla_ros.publish_demo import DemoPublisher

    wall0 = time.monotonic()
    task = get_task(cfg.task_name)
    demo_settings = policy_demo_settings(cfg.checkpoint_dir)
    if cfg.image_size is None:
        cfg = replace(cfg, image_size=demo_settings["image_size"])
    run_dir = make_run_dir(cfg.out)
    progress(f"[vivla demo] task {task.name!r} ({task.split}): {task.instruction!r}; run folder {run_dir}")
    # the demo video is rendered at the perception's 128 px at least (the ingest resizes it for the image path)
    frames, what = expert_video(cfg, max(cfg.image_size, DEMO_VIDEO_MIN_PX))
    progress(f"[vivla demo] demo video: {what}, {len(frames)} frames")
    recorder = None
    with bring_up(cfg, demo_settings, run_dir / "logs") as stack:
        wall_up = time.monotonic()
        node = stack.node
        if cfg.record_bag:
            from vivla_ros.record import BagRecorder, TopicRecorder

            recorder = TopicRecorder(node, BagRecorder(run_dir / "bag"))
        mon = RunMonitor(node, recorder=recorder)
        if cfg.instruction:
            from std_msgs.msg import String

            from vivla_ros.nodes.policy_node import LATCHED

            node.create_publisher(String, C.TOPIC_INSTRUCTION, LATCHED).publish(String(data=task.instruction))
        pub = DemoPublisher(node)
        if not pub.wait_for_subscribers(30.0):
            raise RuntimeError("the ingest node's /demo/video subscription did not appear within 30 s")
        progress(f"[vivla demo] publishing the demo on {C.TOPIC_DEMO_VIDEO} ({len(frames)} frames)")
        sent = pub.publish_frames(frames, speed=cfg.publish_speed)
        result = pub.wait_result(120.0)
        if result is None or result.get("event") != "published":
            raise RuntimeError(f"the ingest node did not publish the demo: {result}")
        # the drive starts when the ingest published the flow (the policy acts on it from then on), not when this
        # thread woke up to the verdict: on a fast host the lockstep world runs seconds of sim time meanwhile
        t0, wall_accepted = mon.published_time(result.get("session"))
        progress(
            f"[vivla demo] demo accepted ({result.get('n_output_frames', '?')} frames); the policy drives "
            f"for at most {cfg.timeout_s:g} sim s"
        )
        wall_deadline = time.monotonic() + 20.0 * cfg.timeout_s + 60.0
        last_print = t0
        while time.monotonic() < wall_deadline:
            if mon.success or mon.sim_time - t0 >= cfg.timeout_s or mon.errors:
                break
            if mon.sim_time - last_print >= 5.0:
                last_print = mon.sim_time
                progress(f"[vivla demo]   sim t={mon.sim_time - t0:5.1f} s, {len(mon.chunks)} chunks")
            time.sleep(0.05)
        wall_end = time.monotonic()
        snap = mon.snapshot()
        bag = recorder.stop() if recorder is not None else None
        sim_s = mon.sim_time - t0
        summary = {
            "task": task.name,
            "split": task.split,
            "instruction": task.instruction if cfg.instruction else None,
            "seed": cfg.seed,
            "demo": what,
            "demo_frames_sent": sent["frames"],
            "success": bool(mon.success),
            "duration_s": round((mon.success_time if mon.success else mon.sim_time) - t0, 3),
            "sim_s": round(sim_s, 3),
            "wall_s": round(time.monotonic() - wall0, 3),
            "chunks": len(snap["chunks"]),
            "arm_errors": snap["errors"],
            "run_dir": str(run_dir),
            "checkpoint": str(cfg.checkpoint_dir),
            "bag": bag,
            "config": asdict(cfg),
            "policy_status_tail": mon.policy_status[-3:],
            "plan": mon.plan,
            "refused_chunks": mon.refused,
            "refusals": dict(mon.refusals),
            "late_chunks_not_published": mon.late,
            "truncated_chunks": mon.truncated,
            "clamped_chunks": mon.clamped,
            "time_to_first_chunk_s": first_chunk_delay(snap["chunks"], t0),
            "stage": stage_reached(mon.stage),
            "timed_out": not mon.success and not mon.errors and sim_s >= cfg.timeout_s,
            # wall seconds per phase; *_over_sim: wall time per sim second (lockstep: a busy CPU slows the world)
            "timing": {
                "bring_up_wall_s": round(wall_up - wall0, 3),
                "demo_wall_s": round(wall_accepted - wall_up, 3),
                "driving_wall_s": round(wall_end - wall_accepted, 3),
                "driving_sim_s": round(sim_s, 3),
                "driving_wall_over_sim": round((wall_end - wall_accepted) / sim_s, 3) if sim_s > 0 else None,
                "sim_total_s": round(mon.sim_time, 3),
                "wall_over_sim": round((wall_end - wall_up) / mon.sim_time, 3) if mon.sim_time > 0 else None,
                # chunks that arrived before the drive's start (0: the policy acts only on the published flow)
                "chunks_before_drive": sum(1 for t in snap["chunks"] if t < t0),
            },
        }
    write_run_folder(run_dir, [f for f, _ in frames], snap, summary, cfg.camera_rate, demo_settings["fps"], t0)
    return summary
