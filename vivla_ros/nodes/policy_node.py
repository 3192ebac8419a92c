"""ViVLA policy node: cameras + joint states + processed demo + instruction -> action chunks.

Asynchronous chunking (``vivla_ros.core.chunking``): the next chunk is computed on the inference
thread while the controller executes the current one; each chunk is stamped with the time of the
observation it was computed from, so the controller drops the points that are already past.
Observations older than ``max_obs_age_s`` are never used; with stale inputs, or without a demo while
one is required, the node publishes no chunk and says why on its status topic.

With ``perception_rate_hz`` > 0 the learned perception (``vivla_ros.core.scene_perception``) also runs on the
agentview camera (RGB + ``/camera/agentview/depth/image_raw`` + ``camera_info`` + the latched camera pose) on its
own thread and publishes the objects it sees on ``/vivla/objects`` (visualization_msgs/MarkerArray, frame
``panda_link0``).

Input time stamps are the node clock's time at reception (robust to clock skew between machines and
to sim time), so an observation's age is measured on one clock.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from pathlib import Path

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Path as PathMsg
from sensor_msgs.msg import CameraInfo, Image, JointState
from std_msgs.msg import Float32, Int32MultiArray, String, UInt8MultiArray
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint
from visualization_msgs.msg import MarkerArray

from vivla_ros import constants as C
from vivla_ros.taken import ClockTaker, detach, reattach, take
from vivla_ros.throttle import LogGate
from vivla_ros.conversions import (
    ImageValidationError,
    image_msg_to_array,
    markers_to_msg,
    multiarray_to_processed_demo,
    ns_to_stamp,
)
from vivla_ros.core.chunking import ChunkingConfig, ChunkScheduler, ObservationCache
from vivla_ros.core.scene_perception import marker_specs
from vivla_ros.core.token_policy import POINTER_DECODING
from vivla_ros.heap import malloc_stats_mb, release_free_heap
from vivla_ros.params import Param, ParamTable
from vivla_ros.qos import LATCHED_QOS

LATCHED = LATCHED_QOS
STATUS_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
LEGACY_CHECKPOINT = C.LEGACY_POLICY_CHECKPOINT
MAX_FLOW_CHARS = 4_000_000
MAX_INSTRUCTION_CHARS = 1000
#: a frame received this recently (s) counts as fresh: the inference starts on it without waiting for the next
FRESH_FRAME_S = 0.01
#: while the inference published the scene's objects this recently (s), the perception loop does not segment again
PERCEPTION_YIELD_S = 1.0


#: the policy node's parameters (``config/vivla_policy.yaml`` is generated from this table: ``vivla node params``)
POLICY_PARAMS = ParamTable(
    C.NODE_POLICY,
    [
        Param(
            "checkpoint",
            "",
            "policy checkpoint folder (safetensors + JSON); '' = the shipped token policy "
            "(models/checkpoints/token_policy)",
        ),
        Param(
            "require_confirm",
            False,
            "hold the chunks of a new demo until 'go' arrives on /demo/control (the operator reads /vivla/plan first)",
        ),
        Param(
            "pointer_decoding",
            "hard",
            "token policy: how the action side reads the plan's object / goal pointers: hard = each step's argmax "
            "slot (as in training under teacher forcing), soft = the softmax mixture of the slots",
            choices=POINTER_DECODING,
        ),
        Param("device", "cpu", "torch device: cpu or cuda[:i]"),
        Param(
            "action_rate_hz", 10.0, "rate of the actions inside a chunk (the training data's rate)", lo=0.1, hi=1000.0
        ),
        Param("chunk_size", 8, "actions per published chunk (<= the model's chunk)", lo=1, hi=256),
        Param(
            "replan_fraction",
            0.5,
            "start the next inference once this fraction of a chunk has elapsed",
            lo=0.01,
            hi=1.0,
        ),
        Param("max_obs_age_s", 0.5, "inputs older than this are stale and not used", lo=0.001, hi=60.0),
        Param("require_demo", True, "publish nothing until a processed demo arrived"),
        Param("demo_fps", 10.0, "frame rate of the processed demo (the ingest node's fps)", lo=0.1, hi=240.0),
        Param(
            "flow_wait_s",
            5.0,
            "token policy: while a node publishes /demo/semantic_flow, a processed demo waits at most this long "
            "(wall s) for its flow before the policy builds the flow from the demo's frames itself (a lost DDS "
            "sample of the flow is resent after ~0.1 s with the stack's DDS profile, ~3 s with Fast DDS's defaults)",
            lo=0.0,
            hi=60.0,
        ),
        Param("threads", 1, "torch CPU threads for inference (0 = torch's default)", lo=0, hi=256),
        Param(
            "frame_wait_s",
            0.15,
            "when a chunk is due, wait at most this long (wall s) for a camera frame newer "
            "than the newest one, unless that one arrived within 10 ms (0 = infer on the newest frame as it is)",
            lo=0.0,
            hi=5.0,
        ),
        Param("loop_period_s", 0.01, "how often the inference thread checks whether a chunk is due", lo=0.001, hi=1.0),
        Param(
            "perception_rate_hz",
            5.0,
            "rate of the learned perception on the agentview camera (objects on /vivla/objects); 0 = off",
            lo=0.0,
            hi=100.0,
        ),
        Param("segmenter", "", "segmenter checkpoint folder; '' = models/checkpoints/segmenter"),
    ],
)


class PolicyNode(Node):
    """Runs ``models.policy.inference.ViVLAPolicy`` on the latest observations on its own thread."""

    READY_TOPICS = (C.TOPIC_POLICY_STATUS,)
    #: ``vivla_ros.spin.run_node`` spins this node on a SingleThreadedExecutor: its callbacks only store (the
    #: heavy work is on the perception and inference threads), and a MultiThreadedExecutor's main thread took about
    #: half a core here re-building its wait set for the 250 Hz joint states (py-spy, ``vivla bench e2e``)
    EXECUTOR_THREADS = 1

    def __init__(
        self, *, context=None, parameter_overrides=None, node_name: str = C.NODE_POLICY, policy=None, **kwargs
    ):
        super().__init__(node_name, context=context, parameter_overrides=parameter_overrides or [], **kwargs)
        self._log_gate = LogGate()  # repeated log lines: see vivla_ros.throttle
        # input callbacks must not wait for the inference thread's GIL slices (CPython's default is 5 ms)
        sys.setswitchinterval(min(sys.getswitchinterval(), 2e-4))
        POLICY_PARAMS.declare(self)
        gp = self.get_parameter
        self.cfg = ChunkingConfig(
            action_rate_hz=gp("action_rate_hz").value,
            chunk_size=gp("chunk_size").value,
            replan_fraction=gp("replan_fraction").value,
            max_obs_age_s=gp("max_obs_age_s").value,
            require_demo=gp("require_demo").value,
        )
        self._demo_fps = float(gp("demo_fps").value)
        self._flow_wait_s = float(gp("flow_wait_s").value)
        self._demo_at = 0.0  # monotonic time the current processed demo arrived
        self._period = max(0.001, float(gp("loop_period_s").value))

        if int(gp("threads").value) > 0:
            import torch

            torch.set_num_threads(int(gp("threads").value))
        self._policy = (
            policy
            if policy is not None
            else self._load_policy(
                gp("checkpoint").value, gp("device").value, gp("segmenter").value, gp("pointer_decoding").value
            )
        )
        #: the token policy (policy v2) reads RGB + depth + calibration and a SemanticFlow demo
        self._tokens = bool(getattr(self._policy, "needs_depth", False))
        self._require_confirm = bool(gp("require_confirm").value)
        self._confirmed = not self._require_confirm
        self._flow = None  # SemanticFlow of the current demo (token policy)
        self._flow_demo: str | None = None  # demo_id of the processed demo the flow belongs to (from the ingest)
        # the token policy reads the agentview camera only: the wrist camera is not subscribed to, not waited for
        self._cameras = ("agentview",) if self._tokens else C.CAMERAS
        self._cache = ObservationCache(self._cameras)
        self._scheduler = ChunkScheduler(self.cfg)
        self._lock = threading.Lock()
        self._demo = None  # ProcessedDemo | None
        self._instruction: str | None = None
        self._latencies: list[float] = []
        self._obs_ages: list[float] = []
        self._start_ages: list[float] = []  # observation age when its inference started
        self._frame_wait_s = max(0.0, float(gp("frame_wait_s").value))
        self._tokens_published = -1e9  # monotonic time the inference last published the scene's objects
        self._last_reason = ""
        self._errors = 0

        # inputs: cameras and joints best-effort (matches reliable and best-effort publishers); demo and
        # instruction latched so a late-joining policy node still gets them
        self.create_subscription(
            Image, C.TOPIC_AGENTVIEW_IMAGE, lambda m: self._on_image("agentview", m), qos_profile_sensor_data
        )
        if "wrist" in self._cameras:
            self.create_subscription(
                Image, C.TOPIC_WRIST_IMAGE, lambda m: self._on_image("wrist", m), qos_profile_sensor_data
            )
        # The joint states (250 Hz) bypass the executor: the inference thread takes them itself, before each
        # decision and every loop period (rclpy's executor spent ~70% of a core here re-building its wait set for
        # them: py-spy during ``vivla bench e2e``). Keep-last 10: a take after a long inference gets the newest.
        self._js_sub = self.create_subscription(
            JointState,
            C.TOPIC_JOINT_STATES,
            self._on_joints,
            QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT, durability=DurabilityPolicy.VOLATILE),
        )
        detach(self, self._js_sub)
        # on sim time, /clock too: the inference thread takes it every loop period (at 1 kHz through the executor
        # it cost about half a core here)
        self._clock_taker = ClockTaker(self)
        self.create_subscription(String, C.TOPIC_INSTRUCTION, self._on_instruction, LATCHED)
        # decoding a demo (a few MB) is not instant: its own callback group keeps images flowing meanwhile under a
        # multi-threaded executor
        self.create_subscription(
            UInt8MultiArray,
            C.TOPIC_DEMO_PROCESSED,
            self._on_demo,
            LATCHED,
            callback_group=MutuallyExclusiveCallbackGroup(),
        )
        self._pub_chunk = self.create_publisher(JointTrajectory, C.TOPIC_ACTION_CHUNK, 10)
        self._pub_latents = self.create_publisher(Int32MultiArray, C.TOPIC_LATENT_ACTIONS, 10)
        self._pub_progress = self.create_publisher(Float32, C.TOPIC_TASK_PROGRESS, 10)
        self._pub_status = self.create_publisher(String, C.TOPIC_POLICY_STATUS, STATUS_QOS)
        self._pub_diag = self.create_publisher(DiagnosticArray, C.TOPIC_DIAGNOSTICS, 10)
        self._pub_ee = self.create_publisher(PathMsg, C.TOPIC_EE_CHUNK, 10)
        self._pub_plan = self.create_publisher(String, C.TOPIC_PLAN, LATCHED)
        self._plan_text = ""
        if self._tokens:
            self.create_subscription(
                String, C.TOPIC_DEMO_FLOW, self._on_flow, LATCHED, callback_group=MutuallyExclusiveCallbackGroup()
            )
        self.create_subscription(String, C.TOPIC_DEMO_CONTROL, self._on_control, 10)
        self.create_timer(1.0, self._publish_diagnostics)

        # perception of the robot's own scene (RGB + depth + calibration), on its own thread
        self._perceiver = None
        self._depth = None  # (depth float32 [H, W], receive time)
        rate = float(gp("perception_rate_hz").value)
        if rate > 0 or self._tokens:
            from vivla_ros.core.scene_perception import ScenePerceiver

            self._perceiver = ScenePerceiver(
                gp("segmenter").value or None, perception=getattr(self._policy, "perception", None)
            )
            self._perception_period = 1.0 / rate if rate > 0 else None
            self.create_subscription(Image, C.TOPIC_AGENTVIEW_DEPTH, self._on_depth, qos_profile_sensor_data)
            self.create_subscription(CameraInfo, C.TOPIC_AGENTVIEW_INFO, self._on_camera_info, qos_profile_sensor_data)
            self.create_subscription(PoseStamped, C.TOPIC_AGENTVIEW_POSE, self._on_camera_pose, LATCHED)
            self._pub_objects = self.create_publisher(MarkerArray, C.TOPIC_OBJECTS, 10)
            self._perception_thread = threading.Thread(
                target=self._perception_loop, name="vivla_policy_perception", daemon=True
            )

        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._inference_loop, name="vivla_policy_inference", daemon=True)
        self._thread.start()
        if self._perceiver is not None and self._perception_period is not None:
            self._perception_thread.start()
        self._status("ready", "waiting for inputs")

    # ------------------------------------------------------------------ setup
    def _load_policy(self, checkpoint: str, device: str, segmenter: str = "", pointers: str = "hard"):
        from models.tokenpolicy.io import KIND as TOKEN_KIND, checkpoint_kind

        path = Path(checkpoint).expanduser().resolve() if checkpoint else C.DEFAULT_POLICY_CHECKPOINT
        if not checkpoint and not (path / "config.json").is_file():
            path = LEGACY_CHECKPOINT
        self.get_logger().info(f"loading policy checkpoint {path} on {device}")
        if checkpoint_kind(path) == TOKEN_KIND:
            from vivla_ros.core.token_policy import TokenPolicy

            policy = TokenPolicy(path, segmenter or None, chunking=self.cfg, pointers=pointers)
            if policy.flow_drift:
                self.get_logger().warning(
                    "the policy was trained on flows of other settings (it runs, on inputs it never saw): "
                    + "; ".join(policy.flow_drift)
                )
            return policy
        from models.policy.inference import ViVLAPolicy

        return ViVLAPolicy.from_checkpoint(path, device=device)

    def _now(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    # ------------------------------------------------------------------ callbacks (short: store only)
    def _on_image(self, camera: str, msg: Image) -> None:
        self._clock_taker.update()  # on sim time: stamped with the clock of now, not of the last inference
        try:
            self._cache.put_image(camera, image_msg_to_array(msg), self._now())
        except ImageValidationError as exc:
            self._errors += 1
            self._reject(f"{camera} image refused: {exc}")

    def _on_depth(self, msg: Image) -> None:
        if (
            msg.encoding != "32FC1"
            or msg.width * msg.height * 4 != len(msg.data)
            or msg.step != msg.width * 4
            or not 0 < msg.width <= 4096
            or not 0 < msg.height <= 4096
        ):
            self._errors += 1
            self._reject(
                f"depth image refused: need 32FC1 with width*height*4 bytes, got {msg.encoding!r} "
                f"{msg.width}x{msg.height} step {msg.step} ({len(msg.data)} bytes)"
            )
            return
        d = np.frombuffer(bytes(msg.data), dtype="<f4").reshape(msg.height, msg.width)
        self._clock_taker.update()
        self._depth = (d, self._now())

    def _on_camera_info(self, msg: CameraInfo) -> None:
        try:
            self._perceiver.set_intrinsics(list(msg.k), int(msg.width), int(msg.height))
        except ValueError as exc:
            self._errors += 1
            self._reject(f"camera_info refused: {exc}")

    def _on_camera_pose(self, msg: PoseStamped) -> None:
        from models.perception.camera import pose_to_matrix

        try:
            if msg.header.frame_id not in ("", C.BASE_FRAME):
                raise ValueError(f"frame {msg.header.frame_id!r} is not {C.BASE_FRAME!r} (no tf2 here)")
            p, q = msg.pose.position, msg.pose.orientation
            self._perceiver.set_pose(pose_to_matrix((p.x, p.y, p.z), (q.w, q.x, q.y, q.z)))
        except ValueError as exc:
            self._errors += 1
            self._reject(f"camera pose refused: {exc}")

    def _perception_loop(self) -> None:
        """Perceive the newest agentview frame (+ depth) at perception_rate_hz; publish the objects."""
        last_stamp = None
        while not self._stop.wait(self._perception_period):
            try:
                if time.monotonic() - self._tokens_published < max(self._perception_period, PERCEPTION_YIELD_S):
                    continue  # the inference perceives every frame it uses and publishes their objects itself
                img = self._cache.latest("agentview")
                if img is None or img[1] == last_stamp:
                    continue
                rgb, stamp = img
                last_stamp = stamp
                depth = self._depth
                d = depth[0] if depth is not None and abs(depth[1] - stamp) < 0.5 else None
                t0 = time.perf_counter()
                tokens = self._perceiver.update(rgb, d, stamp)
                self._perception_ms = (time.perf_counter() - t0) * 1e3
                self._pub_objects.publish(markers_to_msg(marker_specs(tokens), self.get_clock().now().to_msg()))
            except Exception as exc:  # noqa: BLE001 - perception must not take the policy down
                if not self.context.ok():  # shutting down (SIGINT): publishers are gone, nothing to report
                    return
                self._errors += 1
                self._reject(f"perception failed: {exc!r}")

    def _take_joint_states(self, limit: int = 50) -> int:
        """Take the joint states DDS holds (each through ``_on_joints``, stamped now), on the calling thread."""
        self._clock_taker.update()
        n = 0
        while n < limit:
            msg = take(self._js_sub)
            if msg is None:
                return n
            self._on_joints(msg)
            n += 1
        return n

    def _on_joints(self, msg: JointState) -> None:
        try:
            index = {n: i for i, n in enumerate(msg.name)}
            if len(msg.position) != len(msg.name):
                raise ValueError(f"{len(msg.name)} names but {len(msg.position)} positions")
            q = np.array([msg.position[index[n]] for n in C.ARM_JOINTS], dtype=np.float64)
            fingers = [msg.position[index[n]] for n in C.FINGER_JOINTS if n in index]
            q = np.concatenate([q, np.asarray(fingers[:1] or [0.0])])
            if not np.all(np.isfinite(q)):
                raise ValueError("non-finite joint positions")
        except (KeyError, ValueError) as exc:
            self._errors += 1
            self._reject(f"joint state refused: {exc!s}")
            return
        now = self._now()
        self._cache.put_joints(q, now)
        if self._tokens:
            self._policy.observe(q, now)  # the agent's own flow: TCP history and contacts between inferences

    def _on_flow(self, msg: String) -> None:
        from models.perception.flow import SemanticFlow

        if not msg.data:  # the ingest's 'clear' (an empty flow beside the empty processed demo): no demo
            with self._lock:
                self._flow, self._flow_demo = None, None
            self._scheduler.reset()
            self._status("demo", "semantic flow cleared")
            return
        try:
            if len(msg.data) > MAX_FLOW_CHARS:
                raise ValueError(f"{len(msg.data)} characters (most {MAX_FLOW_CHARS})")
            doc = json.loads(msg.data)
            flow = SemanticFlow.from_dict(doc)
            of_demo = doc.get("demo_id") if isinstance(doc.get("demo_id"), str) else None
        except (ValueError, KeyError, TypeError, AttributeError) as exc:
            self._errors += 1
            self._reject(f"semantic flow refused: {exc}")
            return
        with self._lock:
            self._flow = flow
            self._flow_demo = of_demo  # the processed demo it came with (the ingest names it), or None
        self._new_episode(f"semantic flow with {flow.n_objects} objects, {len(flow.keyframes)} keyframes")

    def _new_episode(self, what: str) -> None:
        """A new demo: the policy forgets the last one's scene memory; with require_confirm, chunks wait for go."""
        if self._tokens:
            self._policy.reset_episode()
        release_free_heap()  # the last episode's tensors and arrays are garbage now: give their pages back
        self._confirmed = not self._require_confirm
        self._plan_text = ""
        self._scheduler.reset()
        self._status("demo", what + (" (waiting for 'go' on /demo/control)" if self._require_confirm else ""))

    def _on_control(self, msg: String) -> None:
        if msg.data.strip().lower() == "go" and self._require_confirm:
            self._confirmed = True
            self._status("confirmed", f"go received; plan: {self._plan_text or '(not decoded yet)'}")

    def _on_instruction(self, msg: String) -> None:
        text = msg.data
        if len(text) > MAX_INSTRUCTION_CHARS:
            self._reject(f"instruction of {len(text)} characters truncated to {MAX_INSTRUCTION_CHARS}")
            text = text[:MAX_INSTRUCTION_CHARS]
        with self._lock:
            self._instruction = text.strip() or None
        self._status("instruction", repr(self._instruction))

    def _on_demo(self, msg: UInt8MultiArray) -> None:
        try:
            demo = multiarray_to_processed_demo(msg, fps=self._demo_fps)
        except ValueError as exc:
            self._errors += 1
            self._reject(f"processed demo refused: {exc}")
            return
        with self._lock:
            self._demo = demo
            self._demo_at = time.monotonic()
            stale_flow = self._flow is not None and self._flow_demo is not None and demo is not None
            if stale_flow and self._flow_demo != demo.demo_id:  # the last demo's flow: wait for this one's
                self._flow, self._flow_demo = None, None
        self._scheduler.reset()
        if demo is None:
            self._status("demo", "demo cleared")
        elif not self._tokens:
            self._status("demo", f"demo {demo.demo_id[:12]} with {demo.frames.shape[0]} frames")
        elif self._flow is None:  # the token policy builds the flow itself when the ingest node sends none
            self._new_episode(f"demo {demo.demo_id[:12]} with {demo.frames.shape[0]} frames")

    # ------------------------------------------------------------------ inference thread
    def _inference_loop(self) -> None:
        warm_up = getattr(self._policy, "warm_up", None)
        if warm_up is not None:  # before any demo: the first real chunk must not pay torch's first-call cost
            try:
                self.get_logger().info(f"policy warmed up in {warm_up():.0f} ms")
            except Exception as exc:  # noqa: BLE001 - a failed warm-up only costs the first chunk's latency
                self.get_logger().warn(f"policy warm-up failed: {exc!r}")
        while not self._stop.wait(self._period):
            if not self.context.ok():
                return
            try:
                self._maybe_infer()
            except Exception as exc:  # noqa: BLE001 - a bad step must not kill the thread
                if not self.context.ok():  # shutting down (SIGINT): publishers are gone, nothing to report
                    return
                self._errors += 1
                self._reject(f"inference failed: {type(exc).__name__}: {exc}")

    def _maybe_infer(self) -> None:
        self._take_joint_states()
        now = self._now()
        if not self._scheduler.due(now):
            return
        with self._lock:
            demo, instruction, flow = self._demo, self._instruction, self._flow
        if demo is None and flow is None and self.cfg.require_demo:
            self._hold("no demo yet (require_demo is true)")
            return
        if self._tokens and flow is None and demo is not None:
            waited = time.monotonic() - self._demo_at
            built = self._policy.has_demo_flow(demo.demo_id)
            if not built and waited < self._flow_wait_s and self.count_publishers(C.TOPIC_DEMO_FLOW) > 0:
                # the ingest node publishes a demo's flow with it: use that one, not a second one built here
                self._hold(f"waiting for the semantic flow of demo {demo.demo_id[:12]} (at most {self._flow_wait_s} s)")
                return
            # no flow came: the policy builds it from the demo's frames, before the observation is taken, so that
            # the chunk's latency, counted from that observation, holds the chunk's inference only
            self._policy.demo_flow(demo.frames, demo.demo_id)
            with self._lock:
                flow = self._flow  # the ingest's, when it came meanwhile
            self._take_joint_states()
            now = self._now()
        if self._frame_wait_s > 0:  # infer on a frame that has just arrived, not on one a camera period old
            newest = self._cache.latest(self._cameras[0])
            if newest is None or now - newest[1] > FRESH_FRAME_S:
                self._cache.wait_for_image(self._cameras[0], newest[1] if newest else None, self._frame_wait_s)
                self._take_joint_states()
                now = self._now()
        obs, reason = self._cache.snapshot(now, self.cfg.max_obs_age_s)
        if obs is None:
            self._hold(reason)
            return
        self._start_ages = (self._start_ages + [now - obs.stamp])[-200:]
        t0 = time.perf_counter()
        if self._tokens:
            if not self._perceiver.calibrated:
                self._hold("no camera calibration yet (camera_info + /camera/agentview/pose)")
                return
            rgb = obs.images["agentview"]
            depth = self._depth
            d = depth[0] if depth is not None and abs(depth[1] - obs.stamp) < self.cfg.max_obs_age_s else None
            if d is not None and d.shape != rgb.shape[:2]:
                d = None
            if d is not None:
                d = np.where(np.isfinite(d) & (d > 0), d, np.nan).astype(np.float32)
            observation = {
                "agentview": rgb,
                "depth": d,
                "camera": self._perceiver.camera(rgb.shape[1], rgb.shape[0]),
                "joint_positions": obs.joint_positions,
                "time": obs.stamp,
            }
            pred = self._policy.predict_chunk(
                flow if flow is not None else demo.frames,
                observation,
                instruction,
                demo_key=None if flow is not None else demo.demo_id,
            )
            if pred.plan_text != self._plan_text:
                self._plan_text = pred.plan_text
                self._pub_plan.publish(String(data=self._plan_text))
                self._status("plan", self._plan_text)
            if not self._confirmed:
                self._hold(f"waiting for 'go' on /demo/control (require_confirm); plan: {self._plan_text}")
                return
        else:
            pred = self._policy.predict_chunk(
                demo.frames if demo is not None else None,
                {
                    "agentview": obs.images["agentview"],
                    "wrist": obs.images["wrist"],
                    "joint_positions": obs.joint_positions,
                },
                instruction,
            )
        latency = time.perf_counter() - t0
        chunk = np.asarray(pred.chunk, dtype=np.float64)[: self.cfg.chunk_size]
        if chunk.ndim != 2 or chunk.shape[1] != len(C.CHUNK_JOINTS) or not np.all(np.isfinite(chunk)):
            self._hold(f"policy output of shape {chunk.shape} is not a finite [n, {len(C.CHUNK_JOINTS)}] chunk")
            return
        self._clock_taker.update()  # on sim time the clock moves only when taken: not the one from before inference
        done = self._now()
        if self.cfg.expired(obs.stamp, done, len(chunk)):  # the executor would refuse it: compute a fresh one
            self._scheduler.mark_late()
            reason = (
                f"chunk not published: it took {1e3 * latency:.0f} ms and all its points lie in the past "
                f"(observation {1e3 * (done - obs.stamp):.0f} ms old, chunk horizon "
                f"{1e3 * self.cfg.point_times(len(chunk))[-1]:.0f} ms); recomputing on a newer observation"
            )
            if self._log_gate.due("late", 1.0):
                self.get_logger().warn(reason)
            self._status("late", reason)
            return
        self._publish_chunk(chunk, obs.stamp)
        ee = getattr(pred, "ee_chunk", None)
        if ee is not None:
            self._publish_ee_chunk(np.asarray(ee, float)[: len(chunk)], obs.stamp)
        self._scheduler.mark_published(obs.stamp)
        self._latencies = (self._latencies + [latency])[-200:]
        self._obs_ages = (self._obs_ages + [self._now() - obs.stamp])[-200:]
        tokens = getattr(self._policy, "last_tokens", None) if self._tokens else None
        if tokens is not None and self._perceiver is not None:  # the objects the policy saw: no second segmentation
            self._perceiver.note(tokens, obs.stamp)
            self._pub_objects.publish(markers_to_msg(marker_specs(tokens), self.get_clock().now().to_msg()))
            self._tokens_published = time.monotonic()
        self._publish_latents(pred)
        progress = getattr(pred, "progress", None)
        if progress is not None:
            self._pub_progress.publish(Float32(data=float(progress)))
        if self._last_reason:
            self._status("running", "publishing chunks")

    def _publish_chunk(self, chunk: np.ndarray, stamp_s: float) -> None:
        msg = JointTrajectory()
        msg.header.stamp = ns_to_stamp(int(stamp_s * 1e9))
        msg.header.frame_id = C.BASE_FRAME
        msg.joint_names = list(C.CHUNK_JOINTS)
        for t, row in zip(self.cfg.point_times(len(chunk)), chunk):
            p = JointTrajectoryPoint()
            p.positions = [float(v) for v in row]
            p.time_from_start.sec = int(t)
            p.time_from_start.nanosec = int(round((t - int(t)) * 1e9))
            msg.points.append(p)
        self._pub_chunk.publish(msg)

    def _publish_ee_chunk(self, ee: np.ndarray, stamp_s: float) -> None:
        """nav_msgs/Path in panda_link0: one pose per chunk point (TCP target, fingers down), stamped with the
        observation's time + the point's time from start (the joint chunk's timing)."""
        from models.perception.camera import matrix_to_quat

        msg = PathMsg()
        msg.header.stamp = ns_to_stamp(int(stamp_s * 1e9))
        msg.header.frame_id = C.BASE_FRAME
        qw, qx, qy, qz = matrix_to_quat(self._policy.rot)
        for t, row in zip(self.cfg.point_times(len(ee)), ee):
            ps = PoseStamped()
            ps.header.frame_id = C.BASE_FRAME
            ps.header.stamp = ns_to_stamp(int((stamp_s + float(t)) * 1e9))
            ps.pose.position.x, ps.pose.position.y, ps.pose.position.z = (float(v) for v in row[:3])
            ps.pose.orientation.w, ps.pose.orientation.x = float(qw), float(qx)
            ps.pose.orientation.y, ps.pose.orientation.z = float(qy), float(qz)
            msg.poses.append(ps)
        self._pub_ee.publish(msg)

    def _publish_latents(self, pred) -> None:
        agent = getattr(pred, "agent_latents", None)
        if agent is None:
            return
        arr = np.asarray(agent, dtype=np.int32).reshape(-1)
        msg = Int32MultiArray()
        from std_msgs.msg import MultiArrayDimension

        msg.layout.dim = [MultiArrayDimension(label="token", size=int(arr.size), stride=int(arr.size))]
        msg.data = arr.tolist()
        self._pub_latents.publish(msg)

    # ------------------------------------------------------------------ status
    def _hold(self, reason: str) -> None:
        if reason != self._last_reason:
            self.get_logger().warn(f"not publishing chunks: {reason}")
            self._status("holding", reason)
        self._last_reason = reason

    def _reject(self, reason: str) -> None:
        if self._log_gate.due("reject", 1.0):
            self.get_logger().error(reason)
        self._status("rejected", reason)

    def _status(self, state: str, detail: str) -> None:
        if state != "holding":
            self._last_reason = "" if state == "running" else self._last_reason
        self._pub_status.publish(
            String(
                data=json.dumps(
                    {
                        "state": state,
                        "detail": detail,
                        "chunks": self._scheduler.published,
                        "plan": getattr(self, "_plan_text", ""),
                    }
                )
            )
        )

    def _publish_diagnostics(self) -> None:
        lat = np.array(self._latencies) * 1e3 if self._latencies else np.zeros(1)
        age = np.array(self._obs_ages) * 1e3 if self._obs_ages else np.zeros(1)
        start_age = np.array(self._start_ages) * 1e3 if self._start_ages else np.zeros(1)
        st = DiagnosticStatus(name=f"{self.get_name()}: inference", hardware_id="vivla_policy")
        st.level = DiagnosticStatus.OK if not self._last_reason else DiagnosticStatus.WARN
        st.message = self._last_reason or "publishing chunks"
        st.values = [
            KeyValue(key=k, value=f"{v:.3f}")
            for k, v in (
                ("inference_ms_p50", float(np.percentile(lat, 50))),
                ("inference_ms_p95", float(np.percentile(lat, 95))),
                ("obs_age_ms_p95", float(np.percentile(age, 95))),
                ("obs_age_at_start_ms_p95", float(np.percentile(start_age, 95))),
                ("chunk_hz", self._scheduler.chunk_rate_hz()),
                ("chunks_published", float(self._scheduler.published)),
                ("chunks_late", float(self._scheduler.late)),
                ("input_errors", float(self._errors)),
                ("perception_ms", float(getattr(self, "_perception_ms", 0.0))),
                ("perceived_frames", float(self._perceiver.n_frames if self._perceiver is not None else 0)),
            )
        ]
        heap = malloc_stats_mb()  # glibc's view: live, free-but-kept and mapped MB (vivla_ros.heap; None elsewhere)
        if heap is not None:
            st.values += [KeyValue(key=f"malloc_{k}_mb", value=f"{heap[k]:.2f}") for k in ("in_use", "free", "mmapped")]
        arr = DiagnosticArray(status=[st])
        arr.header.stamp = self.get_clock().now().to_msg()
        self._pub_diag.publish(arr)

    def destroy_node(self) -> None:
        self._stop.set()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout=5.0)
        reattach(self, self._js_sub)  # taken by the inference thread: give it back to be destroyed
        self._clock_taker.restore()
        pt = getattr(self, "_perception_thread", None)
        if pt is not None and pt.is_alive() and threading.current_thread() is not pt:
            pt.join(timeout=5.0)
        super().destroy_node()


# ---------------------------------------------------------------------- CLI
def add_arguments(parser) -> None:
    POLICY_PARAMS.add_arguments(parser)
    parser.epilog = "ROS arguments follow --ros-args, e.g. --ros-args -p checkpoint:=DIR -p device:=cuda"


def main(args=None) -> int:
    """``vivla node policy [--checkpoint DIR ...] [--ros-args ...]``;
    with no ``args`` (``ros2 run vivla policy``) it reads sys.argv."""
    from vivla_ros.spin import node_main

    return node_main(PolicyNode, POLICY_PARAMS, add_arguments, args, "policy", "ViVLA policy inference node")


if __name__ == "__main__":
    raise SystemExit(main())
