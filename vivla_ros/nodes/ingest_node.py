"""Demo-video ingestion node (``vivla node ingest``).

Topics (names from ``vivla_ros.constants``)

==========================  =============================  ==========================================
``/demo/video``             in  sensor_msgs/Image            rgb8 / bgr8 / mono8 frames of the demo
``/demo/video/compressed``  in  sensor_msgs/CompressedImage  jpeg / png frames of the demo
``/demo/control``           in  std_msgs/String              ``start``, ``end``, ``clear``
``/demo/processed``         out std_msgs/UInt8MultiArray     [frame, height, width, channel=4]: RGB of
                                                             the ViSA-Flow amplified frame + flow mask;
                                                             reliable, transient local, depth 1 (latched)
``/demo/semantic_flow``     out std_msgs/String (JSON)       the demo's SemanticFlow (token encoder):
                                                             keyframes of effector + object tokens,
                                                             contacts, displacements; latched
``/demo/flow_image``        out sensor_msgs/Image rgb8       keyframes with masks, effector track,
                                                             contacts (for RViz / Foxglove); latched
``/demo/status``            out std_msgs/String (JSON)       what was accepted/refused and why;
                                                             reliable, transient local, depth 50
``/demo/load``              srv std_srvs/Trigger             load the file named by parameter demo_file
==========================  =============================  ==========================================

Demo life cycle (``vivla_ros.core.ingest_session``, unit-tested without DDS)
- ``start`` begins a demo (discarding one in progress); without ``start`` the first frame begins one
  (unless ``require_start``). ``end`` ends it; a gap of ``end_gap_s`` without frames ends it too.
  DDS does not order messages across topics, so frames and control are ordered by their publication
  time (DDS source timestamp): a frame belongs to the demo whose ``start`` was published before it and
  whose ``end`` after it; frames handled up to ``end_settle_s`` after ``end`` still join their demo.
  With ``encoder`` = ``tokens`` (the default) the resampled frames also go through the learned perception
  (``vivla_ros.core.flow_stage``): a video in which no effector or no object is found is refused with the
  reason; otherwise its SemanticFlow and an overlay image are published (latched) with the processed demo.
  (With frames and control from two hosts, their clocks should agree to better than a frame period.)
  The demo is then validated, resampled to ``fps``, resized,
  preprocessed (ViSA-Flow) on a worker thread and published on ``/demo/processed``.
- ``clear`` discards the demo in progress and publishes an empty array (frame size 0) on
  ``/demo/processed``: latched consumers then know there is no demo (see
  ``vivla_ros.conversions.multiarray_to_processed_demo``, which returns None for it).
- A file (video, or rosbag2 folder / .db3 / .mcap) is loaded when parameter ``demo_file`` is set (at
  start or at run time) or when ``/demo/load`` is called; it goes through the same assembler.

Status JSON (``/demo/status``, reliable, transient local, depth 50; per-message refusals are limited to about
20/s, the number left out since the previous one is in ``suppressed_before``; every demo-level event
carries the counts): ``{"event": ..., "reason": ..., "source": ..., ...}`` with event one of
``started``, ``restarted``, ``frame_refused``, ``control_refused``, ``accepted``, ``refused``,
``processing``, ``published``, ``cleared``, ``ended``; ``published`` adds ``demo_id``, ``n_frames``,
``fps``, ``height``, ``width``, ``n_input_frames``, ``n_refused_frames``, ``n_dropped_frames``,
``preprocessor``; with the token encoder also ``encoder``, ``n_objects``, ``n_keyframes``, ``n_contacts``,
``contact_order`` (track ids, in the order their first contact began) and ``flow`` (a one-line summary).

Consuming ``/demo/processed`` (e.g. the policy node)::

    from vivla_ros.conversions import multiarray_to_processed_demo
    from vivla_ros.nodes.ingest_node import PROCESSED_QOS      # reliable, transient local, depth 1
    node.create_subscription(UInt8MultiArray, C.TOPIC_DEMO_PROCESSED, on_demo, PROCESSED_QOS)
    def on_demo(msg):
        demo = multiarray_to_processed_demo(msg)   # None after 'clear'; raises MultiArrayValidationError
        demo.frames     # uint8 [T, H, W, 3] ViSA-Flow amplified RGB at 10 Hz (``fps`` of the status JSON)
        demo.flow_mask  # uint8 [T, H, W] M_t (0 / 255); demo.demo_id equals the status's demo_id

QoS of the frame topics: demo frames must not be lost, so the subscriptions are reliable with a deep
history (``video_depth``, keep last). A reliable subscription does not match a best-effort publisher
(e.g. a camera driver with the sensor-data profile); for those, set ``video_reliability:=best_effort``
(a best-effort subscription matches both kinds of publisher, but then delivery is best effort).

Threads: subscription callbacks only put messages on a bounded queue (``queue_size`` messages,
``queue_max_bytes`` bytes; when full the oldest frame is dropped and counted in ``n_dropped_frames``,
control messages are kept); an assembler thread converts and
validates frames; a processing thread runs resampling + ViSA-Flow + publishing, so the node keeps
serving (frames of the next demo, control, service, status) while a demo is processed.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import threading
import time

import numpy as np
from rcl_interfaces.msg import SetParametersResult
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CompressedImage, Image
from std_msgs.msg import String, UInt8MultiArray
from std_srvs.srv import Trigger

from vivla_ros import constants as C
from vivla_ros.throttle import LogGate
from vivla_ros.conversions import (
    ImageValidationError,
    compressed_msg_to_array,
    empty_processed_multiarray,
    array_to_image_msg,
    image_msg_to_array,
    processed_demo_to_multiarray,
    stamp_to_ns,
)
from vivla_ros.core.ingest_queue import EventQueue, TokenBucket
from vivla_ros.core.ingest_session import DemoSessions, UndecodableFrame
from vivla_ros.params import Param, ParamTable
from vivla_ros.qos import LATCHED_QOS
from vivla_ros.core.demo_processing import (
    DemoConfig,
    DemoRefused,
    FileLimits,
    Preprocessor,
    RawDemo,
    check_demo_path,
    load_demo_file,
    make_preprocessor,
    process_demo,
    resample_demo,
    resize_frame,
)
from vivla_ros.core.flow_stage import flow_overlay
from vivla_ros.heap import release_free_heap

#: the ingest node's parameters (``config/vivla_ingest.yaml`` is generated from this table: ``vivla node params``)
INGEST_PARAMS = ParamTable(
    C.NODE_INGEST,
    [
        Param("fps", 10.0, "policy frame rate the demo is resampled to (Hz)"),
        Param("height", 128, "policy image height (px)"),
        Param("width", 128, "policy image width (px)"),
        Param(
            "resize_mode",
            "stretch",
            "stretch (whole frame) or crop (centre crop to the aspect ratio first)",
            choices=("stretch", "crop"),
        ),
        Param("max_frames", 600, "bound on frames held while a demo is assembled"),
        Param("max_bytes", 64 * 1024 * 1024, "bound on bytes of frames held while a demo is assembled"),
        Param("max_duration_s", 120.0, "a demo whose stamps span more than this is refused (s)"),
        Param("max_output_frames", 256, "bound on frames of the processed demo"),
        Param("min_frames", 2, "a demo with fewer accepted frames is refused"),
        Param(
            "overflow",
            "subsample",
            "too many frames: subsample (uniform, bounded memory) or refuse",
            choices=("subsample", "refuse"),
        ),
        Param(
            "on_non_monotonic",
            "drop_frame",
            "a frame whose stamp is not after the previous: drop_frame or refuse_demo",
            choices=("drop_frame", "refuse_demo"),
        ),
        Param("max_image_side", 4096, "frames with a larger width or height are refused (px)"),
        Param(
            "max_compressed_bytes",
            32 * 1024 * 1024,
            "CompressedImage payloads larger than this are refused (bytes)",
            lo=1,
        ),
        Param("end_gap_s", 2.0, "a demo ends after this long without frames (s; 0 disables)", lo=0.0, hi=1e6),
        Param(
            "end_settle_s",
            0.2,
            "after 'end', frames arriving within this time still belong to the demo (s)",
            lo=0.0,
            hi=1e6,
        ),
        Param("require_start", False, "frames outside a demo are refused instead of starting one"),
        Param("preprocess", "visaflow", "preprocessing stage: visaflow or identity", choices=("visaflow", "identity")),
        Param(
            "encoder",
            "tokens",
            "demo encoding: tokens (SemanticFlow from the learned segmenter, plus the image "
            "path) or image (the /demo/processed frames only)",
            choices=("tokens", "image"),
            read_only=True,
        ),
        Param(
            "segmenter",
            "",
            "segmenter checkpoint folder of the token encoder (empty: models/checkpoints/segmenter)",
            read_only=True,
        ),
        Param("demo_file", "", "video file or rosbag2 to load as the demo (set at run time to load)"),
        Param("bag_topic", C.TOPIC_DEMO_VIDEO, "image topic read from a rosbag2 demo file"),
        Param("file_fps", 0.0, "frame rate for a video file's stamps (0: the container's rate)", lo=0.0, hi=1e6),
        Param("allowed_root", "", "when set, demo files must lie inside this folder"),
        Param("max_file_bytes", 2 * 1024**3, "demo files larger than this are refused (bytes)"),
        Param("max_file_frames", 100_000, "demo files with more frames than this are refused"),
        Param("load_timeout_s", 120.0, "how long /demo/load waits for the result before answering (s)", lo=0.0, hi=1e6),
        Param(
            "video_reliability",
            "reliable",
            "QoS reliability of the frame subscriptions: reliable or best_effort",
            choices=("reliable", "best_effort"),
            read_only=True,
        ),
        Param("video_depth", 100, "QoS history depth of the frame subscriptions", lo=1, hi=100000, read_only=True),
        Param(
            "queue_size",
            256,
            "bound on messages waiting for the assembler thread (oldest frame dropped)",
            lo=1,
            hi=1000000,
            read_only=True,
        ),
        Param(
            "queue_max_bytes",
            256 * 1024 * 1024,
            "bound on bytes of frames waiting for the assembler thread",
            lo=1,
            read_only=True,
        ),
    ],
)
CONFIG_FIELDS = (
    "fps",
    "height",
    "width",
    "resize_mode",
    "max_frames",
    "max_bytes",
    "max_duration_s",
    "max_output_frames",
    "min_frames",
    "overflow",
    "on_non_monotonic",
    "max_image_side",
)
FILE_FIELDS = ("max_file_bytes", "max_file_frames", "allowed_root")

#: /demo/status: reliable + transient local; a late subscriber gets the last 50 events
STATUS_QOS = QoSProfile(
    depth=50,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
    history=HistoryPolicy.KEEP_LAST,
)
#: /demo/processed, /demo/semantic_flow, /demo/flow_image: latched (the stack's LATCHED_QOS)
PROCESSED_QOS = LATCHED_QOS
CONTROL_QOS = QoSProfile(
    depth=20,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
    history=HistoryPolicy.KEEP_LAST,
)


def video_qos(reliability: str = "reliable", depth: int = 100) -> QoSProfile:
    """QoS of the demo frame topics (publishers should use the same: reliable, keep last ``depth``)."""
    rel = ReliabilityPolicy.RELIABLE if reliability == "reliable" else ReliabilityPolicy.BEST_EFFORT
    return QoSProfile(
        depth=int(depth), reliability=rel, durability=DurabilityPolicy.VOLATILE, history=HistoryPolicy.KEEP_LAST
    )


class IngestNode(Node):
    """The demo-video ingestion node (see the module docstring)."""

    READY_TOPICS = (C.TOPIC_DEMO_STATUS,)

    def __init__(
        self,
        *,
        context=None,
        parameter_overrides=None,
        preprocessor: Preprocessor | None = None,
        node_name: str = C.NODE_INGEST,
        **kw,
    ):
        """The bring-up convention (``vivla_ros.bringup``); ``parameter_overrides`` may also be a dict.

        ``preprocessor``: an already built preprocessing stage to use instead of parameter ``preprocess``.
        Raises ValueError on bad parameter values.
        """
        if isinstance(parameter_overrides, dict):
            parameter_overrides = [Parameter(k, value=v) for k, v in parameter_overrides.items()]
        super().__init__(node_name, context=context, parameter_overrides=parameter_overrides, **kw)
        self._log_gate = LogGate()  # repeated log lines: see vivla_ros.throttle
        INGEST_PARAMS.declare(self)  # ValueError naming a bad value: refuse to start
        self._lock = threading.RLock()
        self._status_lock = threading.Lock()
        self._status_buckets = {e: TokenBucket(rate_hz=20.0, burst=20.0) for e in ("frame_refused", "control_refused")}
        self._config = self._build_config({})  # raises ValueError on bad overrides: refuse to start
        self._limits = self._build_limits({})
        self._preprocessor = preprocessor if preprocessor is not None else make_preprocessor(self._p("preprocess"))
        if self._p("encoder") not in ("tokens", "image"):
            raise ValueError(f"encoder={self._p('encoder')!r} must be 'tokens' or 'image'")
        self._flow_stage = None
        if self._p("encoder") == "tokens":
            from vivla_ros.core.flow_stage import SemanticFlowStage

            self._flow_stage = SemanticFlowStage(self._p("segmenter") or None)  # raises on a bad checkpoint

        self._pub_status = self.create_publisher(String, C.TOPIC_DEMO_STATUS, STATUS_QOS)
        self._pub_processed = self.create_publisher(UInt8MultiArray, C.TOPIC_DEMO_PROCESSED, PROCESSED_QOS)
        self._pub_flow = self.create_publisher(String, C.TOPIC_DEMO_FLOW, PROCESSED_QOS)
        self._pub_flow_image = self.create_publisher(Image, C.TOPIC_DEMO_FLOW_IMAGE, PROCESSED_QOS)
        self.last_flow = None  # the last SemanticFlow published

        self._queue = EventQueue(self._p("queue_size"), self._p("queue_max_bytes"))
        self._jobs: collections.deque = collections.deque()
        self._jobs_cond = threading.Condition()
        self._stop = threading.Event()
        # the demo life cycle of the topics (vivla_ros.core.ingest_session), driven by the assembler thread
        self._sessions = DemoSessions(
            queue=self._queue,
            setting=self._p,
            assembly_config=self._current_assembly_config,
            process_config=self._process_config,
            decode=self._decode,
            status=self._status,
            submit=self._submit,
            on_clear=self._clear,
        )
        self._generation = 0  # bumped by 'clear': jobs of older generations are not published
        self.processed_count = 0  # demos published (for tests/bench)
        self.last_demo = None  # the last ProcessedDemo published

        self._cb_in = MutuallyExclusiveCallbackGroup()
        self._cb_srv = MutuallyExclusiveCallbackGroup()
        vq = video_qos(self._p("video_reliability"), self._p("video_depth"))
        self.create_subscription(Image, C.TOPIC_DEMO_VIDEO, self._on_image, vq, callback_group=self._cb_in)
        self.create_subscription(
            CompressedImage, C.TOPIC_DEMO_VIDEO_COMPRESSED, self._on_compressed, vq, callback_group=self._cb_in
        )
        self.create_subscription(
            String, C.TOPIC_DEMO_CONTROL, self._on_control, CONTROL_QOS, callback_group=self._cb_in
        )
        self.create_service(Trigger, C.SERVICE_DEMO_LOAD, self._on_load, callback_group=self._cb_srv)
        self.add_on_set_parameters_callback(self._on_set_parameters)

        self._threads = [
            threading.Thread(target=self._assemble_loop, name="ingest-assemble", daemon=True),
            threading.Thread(target=self._process_loop, name="ingest-process", daemon=True),
        ]
        for t in self._threads:
            t.start()
        demo_file = self._p("demo_file")
        if demo_file:
            self._schedule_file(demo_file)
        self.get_logger().info(
            f"ingest node ready: fps={self._config.fps:g}, {self._config.width}x{self._config.height}, "
            f"preprocess={getattr(self._preprocessor, 'name', '?')}, video QoS {self._p('video_reliability')}"
        )

    # ------------------------------------------------------------------ parameters
    def _p(self, name: str):
        return self.get_parameter(name).value

    def _build_config(self, changes: dict) -> DemoConfig:
        vals = {k: changes.get(k, self._p(k)) for k in CONFIG_FIELDS}
        return DemoConfig(**vals)

    def _build_limits(self, changes: dict) -> FileLimits:
        vals = {k: changes.get(k, self._p(k)) for k in FILE_FIELDS}
        return FileLimits(**vals)

    def _on_set_parameters(self, params: list[Parameter]) -> SetParametersResult:
        changes = {p.name: p.value for p in params}
        try:
            for name, value in changes.items():
                problem = INGEST_PARAMS.check(name, value)
                if problem:
                    raise ValueError(problem)
            if "preprocess" in changes:
                make_preprocessor(changes["preprocess"])  # validates the name
            for name in ("end_gap_s", "end_settle_s", "load_timeout_s", "file_fps"):
                if name in changes and not (isinstance(changes[name], float) and 0.0 <= changes[name] < 1e6):
                    raise ValueError(f"{name}={changes[name]!r} must be a number in [0, 1e6)")
            config = self._build_config(changes)
            limits = self._build_limits(changes)
            if changes.get("demo_file"):
                check_demo_path(changes["demo_file"], limits)
        except (ValueError, TypeError) as exc:
            reason = getattr(exc, "reason", str(exc))
            self.get_logger().warning(f"parameter change refused: {reason}")
            return SetParametersResult(successful=False, reason=reason)
        with self._lock:
            self._config, self._limits = config, limits
            if "preprocess" in changes and changes["preprocess"] != getattr(self._preprocessor, "name", None):
                self._preprocessor = make_preprocessor(changes["preprocess"])
        if changes.get("demo_file"):
            self._schedule_file(changes["demo_file"])
        return SetParametersResult(successful=True)

    # ------------------------------------------------------------------ status
    def _status(self, event: str, reason: str = "", **fields) -> None:
        bucket = self._status_buckets.get(event)
        if bucket is not None:  # per-message events: at most ~20/s each
            with self._status_lock:
                ok, suppressed = bucket.take(time.monotonic())
            if not ok:
                return
            if suppressed:
                fields["suppressed_before"] = suppressed
        payload = {
            "event": event,
            "reason": reason,
            **fields,
            "stamp": round(self.get_clock().now().nanoseconds * 1e-9, 6),
        }
        msg = String(data=json.dumps(payload, default=str))
        with self._status_lock:
            try:
                self._pub_status.publish(msg)
            except Exception:  # context shutting down
                pass
        log = self.get_logger()
        if event in ("frame_refused", "control_refused"):
            if self._log_gate.due(event, 1.0):
                log.warning(f"{event}: {reason}")
        elif event == "refused":
            log.error(f"demo refused: {reason}")
        else:
            log.info(f"{event}" + (f": {reason}" if reason else ""))

    # ------------------------------------------------------------------ callbacks (short: enqueue only)
    @staticmethod
    def _source_ns(info) -> int:
        """The publisher's send time (DDS source timestamp, system clock, ns); the receive time without one."""
        try:
            return int(info.get("source_timestamp") or info.get("received_timestamp") or time.time_ns())
        except Exception:
            return time.time_ns()

    def _enqueue_frame(self, kind: str, msg, info) -> None:
        recv_ns = self.get_clock().now().nanoseconds
        self._sessions.note_frame_arrival()
        self._queue.put("frame", (kind, msg, recv_ns, self._source_ns(info)), len(msg.data))

    def _on_image(self, msg: Image, info) -> None:
        self._enqueue_frame("raw", msg, info or {})

    def _on_compressed(self, msg: CompressedImage, info) -> None:
        self._enqueue_frame("compressed", msg, info or {})

    def _on_control(self, msg: String, info) -> None:
        if not self._queue.put("control", (msg.data, self._source_ns(info or {}))):
            self._status("control_refused", "control queue full")

    def _on_load(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        path = self._p("demo_file")
        if not path:
            response.success, response.message = False, "parameter demo_file is empty: set it to a video or rosbag2"
            self._status("refused", response.message, source="file")
            return response
        done = self._schedule_file(path)
        if done is None:
            response.success, response.message = False, "load refused (see /demo/status)"
            return response
        if not done["event"].wait(timeout=float(self._p("load_timeout_s"))):
            response.success, response.message = False, f"still processing {path!r} (result on /demo/status)"
            return response
        response.success, response.message = done["ok"], done["message"]
        return response

    # ------------------------------------------------------------------ assembler thread
    def _assemble_loop(self) -> None:
        while not self._stop.is_set():
            item = self._queue.get(timeout=0.05)
            try:
                if item is not None:
                    self._sessions.handle(*item)
                self._sessions.check_end()
            except Exception as exc:  # never let the thread die
                self.get_logger().error(f"ingest assembler error: {exc!r}")

    def _decode(self, kind: str, msg, side: int) -> tuple[np.ndarray, int]:
        """A demo frame message as RGB and its header stamp (ns; 0 if unset)."""
        try:
            if kind == "raw":
                rgb = image_msg_to_array(msg, max_width=side, max_height=side)
            else:
                rgb = compressed_msg_to_array(
                    msg, max_width=side, max_height=side, max_bytes=int(self._p("max_compressed_bytes"))
                )
        except ImageValidationError as exc:
            raise UndecodableFrame(str(exc)) from exc
        return rgb, stamp_to_ns(msg.header.stamp)

    def _current_assembly_config(self) -> DemoConfig:
        with self._lock:
            return self._assembly_config(self._config)

    def _process_config(self, assembled_at: DemoConfig) -> DemoConfig:
        """Frames held at the perception's size are processed at the policy's (the current config)."""
        if self._flow_stage is None:
            return assembled_at
        with self._lock:
            return self._config

    def _clear(self) -> None:
        """'clear': jobs waiting or in progress are stale; latched consumers are told there is no demo."""
        with self._lock:  # a demo being published finishes first (see _run_job); later ones are stale
            self._generation += 1
            config = self._config
            with self._jobs_cond:
                self._jobs.clear()
            try:
                self._pub_processed.publish(empty_processed_multiarray(config.height, config.width))
                if self._flow_stage is not None:
                    self._pub_flow.publish(String(data=""))  # latched consumers: no demo
            except Exception:
                pass
            self._status("cleared", "demo discarded; empty array published on " + C.TOPIC_DEMO_PROCESSED)

    def _assembly_config(self, config: DemoConfig) -> DemoConfig:
        """Frames are held at the policy size, or at the perception's size when the token encoder needs more
        (the image path's frames are resized down after the flow is built)."""
        if self._flow_stage is None:
            return config
        S = self._flow_stage.perception.size
        if config.height >= S and config.width >= S:
            return config
        return dataclasses.replace(config, height=max(config.height, S), width=max(config.width, S))

    # ------------------------------------------------------------------ processing thread
    def _submit(self, job: dict) -> None:
        with self._lock:
            job["generation"] = self._generation
        with self._jobs_cond:
            while len(self._jobs) >= 2:  # bounded: the oldest waiting demo is superseded
                old = self._jobs.popleft()
                self._status(
                    "refused",
                    "superseded by a newer demo while processing",
                    source=old.get("path", "topic"),
                    session=old.get("session"),
                )
                self._finish_job(old, False, "superseded by a newer demo")
            self._jobs.append(job)
            self._jobs_cond.notify()

    def _schedule_file(self, path: str) -> dict | None:
        with self._lock:
            limits, config = self._limits, self._config
        try:
            p = check_demo_path(path, limits)
        except DemoRefused as exc:
            self._status("refused", exc.reason, source=f"file:{path}")
            return None
        done = {"event": threading.Event(), "ok": False, "message": ""}
        self._submit({"kind": "file", "path": str(p), "config": config, "limits": limits, "done": done, "dropped": 0})
        return done

    @staticmethod
    def _finish_job(job: dict, ok: bool, message: str) -> None:
        done = job.get("done")
        if done is not None:
            done["ok"], done["message"] = ok, message
            done["event"].set()

    def _process_loop(self) -> None:
        while not self._stop.is_set():
            with self._jobs_cond:
                if not self._jobs:
                    self._jobs_cond.wait(0.1)
                if not self._jobs:
                    continue
                job = self._jobs.popleft()
            try:
                self._run_job(job)
            except Exception as exc:  # a bug or a preprocessor failure: report, keep serving
                self._status(
                    "refused",
                    f"processing failed: {exc!r}",
                    source=job.get("path", "topic"),
                    session=job.get("session"),
                )
                self._finish_job(job, False, f"processing failed: {exc!r}")
            finally:
                del job
                release_free_heap()  # the job's frames and arrays are garbage now: give their pages back

    def _run_job(self, job: dict) -> None:
        config: DemoConfig = job["config"]
        if job["kind"] == "file":
            source = job["path"]
            self._status("processing", f"loading {source}", source=f"file:{source}")
            fps = float(self._p("file_fps")) or None
            try:
                raw: RawDemo = load_demo_file(
                    source, self._assembly_config(config), limits=job["limits"], topic=self._p("bag_topic"), fps=fps
                )
            except DemoRefused as exc:
                self._status("refused", exc.reason, source=f"file:{source}")
                self._finish_job(job, False, exc.reason)
                return
        else:
            raw = job["raw"]
            self._status(
                "processing", "", source=raw.source, n_frames_in=int(raw.frames.shape[0]), session=job.get("session")
            )
        with self._lock:
            pre = self._preprocessor
        flow = None
        try:
            if self._flow_stage is not None:
                frames, fps = resample_demo(raw, config)
                flow, class_maps = self._flow_stage(frames, fps)
                if raw.frames.shape[1:3] != (config.height, config.width):  # the image path at the policy size
                    raw = dataclasses.replace(
                        raw, frames=np.stack([resize_frame(f, config.height, config.width) for f in raw.frames])
                    )
            demo = process_demo(raw, config, pre)
        except DemoRefused as exc:
            self._status("refused", exc.reason, source=raw.source, session=job.get("session"))
            self._finish_job(job, False, exc.reason)
            return
        extra = {}
        if flow is not None:
            doc = flow.to_dict()
            doc["demo_id"] = demo.demo_id
            flow_msg = String(data=json.dumps(doc, separators=(",", ":")))
            overlay_msg = array_to_image_msg(flow_overlay(frames, flow, class_maps), "rgb8", frame_id="demo")
            kinds = [k for kf in flow.keyframes for k in kf.kinds]
            extra = {
                "encoder": "tokens",
                "n_objects": flow.n_objects,
                "n_keyframes": len(flow.keyframes),
                "n_contacts": kinds.count("contact"),
                "contact_order": flow.contact_order(),
                "flow": flow.describe(),
            }
        processed_msg = processed_demo_to_multiarray(demo)
        # the check and the publishing under one lock with 'clear' (which bumps the generation under it, then
        # publishes the empty demo): a 'clear' that comes while this demo is being published waits for it, so
        # the latched topics end with what the last 'clear' or demo said, never with a demo cleared before
        with self._lock:
            stale = job["generation"] != self._generation
            if not stale:
                if flow is not None:
                    self._pub_flow.publish(flow_msg)
                    self._pub_flow_image.publish(overlay_msg)
                    self.last_flow = flow
                self._pub_processed.publish(processed_msg)
                self.processed_count += 1
                self.last_demo = demo
                self._status(
                    "published",
                    "",
                    n_dropped_frames=int(job.get("dropped", 0)),
                    session=job.get("session"),
                    **demo.summary(),
                    **extra,
                )  # before any 'cleared'
        if stale:
            self._status(
                "refused",
                "cleared while processing",
                source=raw.source,
                demo_id=demo.demo_id,
                session=job.get("session"),
            )
            self._finish_job(job, False, "cleared while processing")
            return
        self._finish_job(job, True, f"published demo {demo.demo_id}: {demo.n_frames} frames at {demo.fps:g} fps")

    # ------------------------------------------------------------------ teardown
    def destroy_node(self):
        self._stop.set()
        with self._jobs_cond:
            self._jobs_cond.notify_all()
        for t in self._threads:
            t.join(timeout=5.0)
        return super().destroy_node()


# ---------------------------------------------------------------------- CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    INGEST_PARAMS.add_arguments(parser)
    parser.add_argument(
        "--ros-args",
        dest="ros_args",
        nargs=argparse.REMAINDER,
        default=[],
        help="ROS arguments (remappings, -p name:=value, --params-file FILE, --log-level), as for ros2 run",
    )


def main(args=None) -> int:
    """``vivla node ingest`` (``args`` from argparse) or ``ros2 run`` / ``python -m`` (``args`` None: sys.argv)."""
    from vivla_ros.spin import node_main

    return node_main(IngestNode, INGEST_PARAMS, add_arguments, args, "ingest", "demo-video ingestion node")


if __name__ == "__main__":
    raise SystemExit(main())
