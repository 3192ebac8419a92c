"""``SimNode``: the rclpy wrapper of ``FrankaSim`` (``vivla node sim`` / ``ros2 run vivla sim``).

Publishes (names from ``vivla_ros.constants``):

* ``/joint_states`` sensor_msgs/JointState, all 9 joints (position, velocity, effort), ``joint_state_rate`` Hz
  of sim time (default 250), reliable depth 10.
* ``/camera/{agentview,wrist}/image_raw`` sensor_msgs/Image rgb8 and ``.../camera_info``, ``camera_rate`` Hz
  (default 30), sensor-data QoS (best effort).
* ``/camera/agentview/depth/image_raw`` sensor_msgs/Image 32FC1 (metres along the optical axis) and
  ``.../depth/camera_info``, with the RGB (parameter ``depth``, default on), sensor-data QoS.
* ``/camera/agentview/pose`` geometry_msgs/PoseStamped: the agentview optical frame (x right, y down, z forward)
  in ``panda_link0``, latched (reliable, transient local; again after each reset). There is no tf2 in our wheels.
* ``/clock`` rosgraph_msgs/Clock, sim time, every ``clock_period_steps`` physics steps (best effort), while it
  has a subscriber.
* ``/diagnostics`` diagnostic_msgs/DiagnosticArray, once a second: the command stream's counters (commands
  received and rejected, gaps in their 1 kHz stamps and the cycles missing in them, holds skipped and queue
  overflows while behind, commands waiting; ``SimNode.command_stream_stats``).
* ``/sim/task_success`` std_msgs/Bool (reliable, transient local: late joiners get the latest), 10 Hz.
* ``/franka/error`` std_msgs/String: the arm's error reason, "" when it is fine (reliable, transient local;
  published on every change and once a second).

Subscribes ``/franka/joint_command`` (sensor_msgs/JointState: position and, optionally, velocity for the 7
arm joints, matched by name; reliable depth 1000: publish reliably, ``sim_bridge.node.COMMAND_QOS``; the
physics thread takes these messages itself every step, in order, instead of an executor callback) and
``/franka/gripper_command`` (std_msgs/Float64, width in m). Malformed commands (unknown or missing names,
wrong lengths, NaN/inf) are logged and ignored: they never reach the arm. Each valid command is one 1 kHz
control cycle for the sim's libfranka-style limit checks (see ``sim_bridge.sim``).

Services: ``/sim/reset`` (std_srvs/Trigger; rebuilds the scene from the ``task`` and ``seed`` parameters and
clears any error) and ``/sim/clear_error`` (std_srvs/Trigger; leaves the error state, keeps the scene).

Physics, rendering and publishing run on one dedicated thread (one GL context), stepping 1 ms per step;
``real_time_factor`` paces it (1 = real time, 2 = twice as fast, 0 = as fast as possible), ``lockstep``
instead advances one step per received joint command (deterministic runs over DDS for tests/eval). Paced, the
sim never lets its commands wait: with more than ``CATCHUP_AFTER_S`` of them queued it steps without sleeping,
skips the queued ones that only hold the arm still, and renders at the camera rate of wall time, until it has
caught up (a real arm executes a command when it is sent, not seconds later).
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import sys
import threading
import time

import numpy as np
from rcl_interfaces.msg import SetParametersResult
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from rosgraph_msgs.msg import Clock
from geometry_msgs.msg import PoseStamped
from sensor_msgs.msg import CameraInfo, Image, JointState
from std_msgs.msg import Bool, Float64, String
from std_srvs.srv import Trigger

from sim_bridge.scene import EMBODIMENTS, SceneConfig
from sim_bridge.sim import FrankaSim, SimConfig
from sim_bridge.tasks import DEFAULT_TASK, TASKS
from vivla_ros import constants as C
from vivla_ros.throttle import LogGate
from vivla_ros.heap import release_free_heap
from vivla_ros.params import Param, ParamTable
from vivla_ros.qos import COMMAND_QOS, LATCHED_QOS  # noqa: F401 - LATCHED_QOS is imported from here too
from vivla_ros.spin import node_main

#: s of commands (at 1 kHz) that may wait before the sim catches up on its stream (no sleep, holds and frames
#: skipped)
CATCHUP_AFTER_S = 0.02
#: rad: queued commands this close to the last one fed (and at zero velocity) hold the arm, and may be skipped
HOLD_TOL_RAD = 1e-9
#: s of wall time between counts of /clock's readers (no reader: no /clock; a new one waits at most this long)
CLOCK_READERS_CHECK_S = 0.1
#: after a reset, commands of the old sim-time stream are told apart by stamp only when the old timeline ran at least
#: this long (s): in-flight commands of the old stream are stamped within a few ms of where it stopped
STALE_MIN_GAP_S = 0.1
#: QoS of /joint_states
STATE_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
#: QoS of /clock (as rclpy's TimeSource subscribes: best effort)
CLOCK_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT)
#: image and camera_info QoS
IMAGE_QOS = qos_profile_sensor_data

CAMERA_TOPICS = {
    "agentview": (C.TOPIC_AGENTVIEW_IMAGE, C.TOPIC_AGENTVIEW_INFO),
    "wrist": (C.TOPIC_WRIST_IMAGE, C.TOPIC_WRIST_INFO),
}
SERVICE_SIM_CLEAR_ERROR = C.SERVICE_SIM_CLEAR_ERROR

#: the sim node's parameters (``config/vivla_sim.yaml`` is generated from this table: ``vivla node params``)
SIM_PARAMS = ParamTable(
    C.NODE_SIM,
    [
        Param(
            "task",
            DEFAULT_TASK,
            f"task of the suite (sim_bridge.tasks, {len(TASKS)} tasks; `vivla tasks` lists "
            "them); applied by /sim/reset",
        ),
        Param("seed", 0, "layout seed; applied by /sim/reset"),
        Param("embodiment", "panda", "robot at the table", choices=tuple(EMBODIMENTS), read_only=True),
        Param(
            "joint_state_rate", 250.0, "Hz of sim time for /joint_states (>= 100 for the controller)", lo=1.0, hi=1000.0
        ),
        Param("camera_rate", 30.0, "Hz of sim time for the camera images; 0 disables the cameras", lo=0.0, hi=200.0),
        Param("image_width", 128, "camera image width, px", lo=16, hi=640),
        Param("image_height", 128, "camera image height, px", lo=16, hi=640),
        Param(
            "depth",
            True,
            "publish the agentview depth image (32FC1, m) and its camera_info with the RGB",
            read_only=True,
            cli=False,
        ),
        Param(
            "real_time_factor",
            1.0,
            "sim speed vs wall clock: 1 real time, >1 faster, 0 as fast as possible",
            lo=0.0,
            hi=1000.0,
        ),
        Param(
            "lockstep",
            False,
            "advance one 1 ms step per received joint command (ignores real_time_factor)",
            read_only=True,
        ),
        Param(
            "clock_period_steps",
            1,
            "publish /clock every this many physics steps; 0 disables /clock",
            lo=0,
            hi=1000,
            cli=False,
        ),
        Param("success_rate", 10.0, "Hz of sim time for /sim/task_success", lo=0.1, hi=1000.0, cli=False),
        Param(
            "check_limits", True, "libfranka-style limit checks on every command (off only for debugging)", cli=False
        ),
    ],
)


class SimNode(Node):
    """The simulated Franka as a ROS 2 node.

    Constructor convention of every vivla node (see ``vivla_ros.bringup``): keyword-only ``context`` and
    ``parameter_overrides`` (a list of ``rclpy.parameter.Parameter``), forwarded to ``rclpy.node.Node``.
    """

    #: ``vivla_ros.spin.run_node`` spins this node on a SingleThreadedExecutor (see there why)
    EXECUTOR_THREADS = 1

    def __init__(self, *, node_name: str = C.NODE_SIM, context=None, parameter_overrides=None, **kwargs):
        super().__init__(node_name, context=context, parameter_overrides=parameter_overrides, **kwargs)
        self._log_gate = LogGate()  # repeated log lines: see vivla_ros.throttle
        # the physics thread gives up the GIL several times per 1 ms step (DDS take/publish, MuJoCo, sleep); with
        # executor threads busy in the same process, CPython's default 5 ms switch interval lets it get the GIL
        # back only every few ms and the sim crawls (measured: 0.07x real time with one /joint_states subscriber
        # in-process; 1.0x with 0.2 ms)
        sys.setswitchinterval(min(sys.getswitchinterval(), 2e-4))
        self._params = SIM_PARAMS.declare(self)
        self._validate(self._params)
        self.add_on_set_parameters_callback(self._on_set_parameters)

        embodiment = self._params["embodiment"]
        cfg = SimConfig(check_limits=bool(self._params["check_limits"]), scene=SceneConfig(embodiment=embodiment))
        self.sim = FrankaSim(self._params["task"], int(self._params["seed"]), cfg)
        self._lock = threading.Lock()  # guards the inboxes and the request slots below
        self._last_cmd_stamp: float | None = None  # stamp of the newest command taken (s)
        self._drop_after: float | None = None  # after a reset: commands stamped later belong to the old stream
        self._stale_dropped = 0  # such commands dropped
        self._commands: collections.deque = collections.deque(maxlen=2000)  # (q, dq, stamp s)
        self._fed_stamps: collections.deque = collections.deque(maxlen=6)  # stamps of the last commands fed
        self._last_fed_q: np.ndarray | None = None  # positions of the last command fed
        self._held_skipped = 0  # commands of a hold skipped while catching up (_skip_held_commands)
        self._overflows = 0  # commands dropped from a full queue (each one a jump for the arm)
        self._queued_max = 0  # most commands waiting since the last diagnostics
        self._last_diag_pub = -math.inf
        self._clock_checked = -math.inf  # wall time /clock's readers were last counted
        self._clock_readers = 0
        self._gripper: float | None = None
        self._request: tuple[str, threading.Event, list] | None = None
        self._rejected = 0  # malformed commands ignored
        self._received = 0  # valid joint commands received
        self._stamp_gaps = 0  # gaps (1.5 ms .. 1 s) between the stamps of consecutive commands taken
        self._stamp_gap_missing = 0  # 1 ms cycles inside those gaps

        self.pub_joint_states = self.create_publisher(JointState, C.TOPIC_JOINT_STATES, STATE_QOS)
        self.pub_clock = self.create_publisher(Clock, C.TOPIC_CLOCK, CLOCK_QOS)
        self.pub_success = self.create_publisher(Bool, C.TOPIC_TASK_SUCCESS, LATCHED_QOS)
        self.pub_stage = self.create_publisher(String, C.TOPIC_TASK_STAGE, LATCHED_QOS)
        self.pub_error = self.create_publisher(String, C.TOPIC_ARM_ERROR, LATCHED_QOS)
        self.pub_diag = self.create_publisher(DiagnosticArray, C.TOPIC_DIAGNOSTICS, 10)
        self.pub_images = {}
        for cam in self.sim.cameras:
            if cam in CAMERA_TOPICS:
                img_topic, info_topic = CAMERA_TOPICS[cam]
                self.pub_images[cam] = (
                    self.create_publisher(Image, img_topic, IMAGE_QOS),
                    self.create_publisher(CameraInfo, info_topic, IMAGE_QOS),
                )
        self.pub_depth = None
        self.pub_camera_pose = None
        if "agentview" in self.sim.cameras:
            if self._params["depth"]:
                self.pub_depth = (
                    self.create_publisher(Image, C.TOPIC_AGENTVIEW_DEPTH, IMAGE_QOS),
                    self.create_publisher(CameraInfo, C.TOPIC_AGENTVIEW_DEPTH_INFO, IMAGE_QOS),
                )
            self.pub_camera_pose = self.create_publisher(PoseStamped, C.TOPIC_AGENTVIEW_POSE, LATCHED_QOS)
            self._publish_camera_pose()

        group = MutuallyExclusiveCallbackGroup()
        # The 1 kHz command stream bypasses the executor: the sim thread takes the messages itself, every step
        # (an rclpy executor costs ~0.3-1 ms per callback on a busy CPU, which cannot keep up with 1 kHz).
        # The subscription is removed from the node's list so no executor waits on it.
        self._cmd_sub = self.create_subscription(
            JointState, C.TOPIC_JOINT_COMMAND, self._on_joint_command, COMMAND_QOS, callback_group=group
        )
        self._subscriptions.remove(self._cmd_sub)
        for handler in self._cmd_sub.event_handlers:  # its QoS events too: nothing of it in any wait set
            self.remove_waitable(handler)
        self.create_subscription(
            Float64, C.TOPIC_GRIPPER_COMMAND, self._on_gripper_command, COMMAND_QOS, callback_group=group
        )
        services = MutuallyExclusiveCallbackGroup()
        self.create_service(Trigger, C.SERVICE_SIM_RESET, self._on_reset, callback_group=services)
        self.create_service(Trigger, SERVICE_SIM_CLEAR_ERROR, self._on_clear_error, callback_group=services)

        self._arm_index = {
            n: i
            for i, n in enumerate(
                self.sim.joint_names[: len(C.ARM_JOINTS)] if self.sim.is_panda else self.sim.joint_names
            )
        }
        self._arm_names = list(self._arm_index)  # in index order: the fast path of _on_joint_command
        self._running = True
        self._thread = threading.Thread(target=self._loop, name="vivla_sim_physics", daemon=True)
        self._thread.start()
        self.get_logger().info(
            f"sim up: task={self.sim.task.name} seed={self.sim.seed} embodiment={embodiment} "
            f"rtf={self._params['real_time_factor']} lockstep={self._params['lockstep']} "
            f"image={self._params['image_width']}x{self._params['image_height']}@{self._params['camera_rate']}Hz"
        )

    @property
    def commands_received(self) -> int:
        """Valid joint commands received so far."""
        return self._received

    @property
    def held_commands_skipped(self) -> int:
        """Queued commands that held the arm still, skipped while the sim was behind real time."""
        return self._held_skipped

    @property
    def commands_rejected(self) -> int:
        """Malformed commands ignored so far."""
        return self._rejected

    # ------------------------------------------------------------------ parameters
    @staticmethod
    def _validate(p: dict) -> None:
        if p["task"] not in TASKS:
            raise ValueError(
                f"parameter task={p['task']!r} is not a task of the suite ({len(TASKS)} tasks, e.g. "
                f"{list(TASKS)[:4]}; `vivla tasks` lists them)"
            )

    def _on_set_parameters(self, params: list[Parameter]) -> SetParametersResult:
        new = dict(self._params)
        for p in params:
            problem = SIM_PARAMS.check(p.name, p.value)
            if problem:
                return SetParametersResult(successful=False, reason=problem)
            new[p.name] = p.value
        try:
            self._validate(new)
        except ValueError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        self._params = new
        return SetParametersResult(successful=True)

    # ------------------------------------------------------------------ callbacks (short: validate, enqueue)
    def _reject(self, why: str) -> None:
        self._rejected += 1
        if self._log_gate.due("reject", 1.0):
            self.get_logger().error(f"ignored command: {why}")

    def _on_joint_command(self, msg: JointState) -> None:
        stamp = msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec
        if self._drop_after is not None:  # just reset: a command of the stream before the reset is stale
            if stamp > self._drop_after:
                self._stale_dropped += 1
                return
            self._drop_after = None
            if self._stale_dropped:
                self.get_logger().info(f"dropped {self._stale_dropped} commands of the stream before the reset")
                self._stale_dropped = 0
        last = self._last_cmd_stamp
        if last is not None and 0.0015 < stamp - last < 1.0:  # a 1 kHz stream with commands missing (or skipped)
            self._stamp_gaps += 1
            self._stamp_gap_missing += int(round((stamp - last) * 1e3)) - 1
            if self._log_gate.due("stamp_gap", 1.0):
                self.get_logger().warn(
                    f"command stream gap: {1e3 * (stamp - last):.1f} ms between consecutive commands "
                    f"({self._stamp_gaps} gaps, {self._stamp_gap_missing} cycles missing so far; a controller that "
                    "skipped cycles after a stall also leaves gaps, a lost command makes the arm see a jump)"
                )
        self._last_cmd_stamp = stamp
        n = len(self._arm_index)
        pos, vel = msg.position, msg.velocity
        # fast path (the controller's own commands, 1 kHz on the sim thread): arm joints in index order, sizes
        # right, a finite sum (NaN/inf, or values so large that the sum overflows, take the full check below)
        if msg.name == self._arm_names and len(pos) == n and len(vel) in (0, n) and math.isfinite(sum(pos) + sum(vel)):
            self._enqueue(np.array(pos, float), np.array(vel, float) if len(vel) else np.zeros(n))
            return
        names = list(msg.name)
        if len(names) != n or set(names) != set(self._arm_index):
            unknown = sorted(set(names) - set(self._arm_index))
            missing = sorted(set(self._arm_index) - set(names))
            self._reject(
                f"joint names must be the {n} arm joints {list(self._arm_index)}; unknown={unknown} missing={missing}"
            )
            return
        if len(msg.position) != n or len(msg.velocity) not in (0, n):
            self._reject(f"need {n} positions and 0 or {n} velocities, got {len(msg.position)} and {len(msg.velocity)}")
            return
        order = [self._arm_index[name] for name in names]
        q = np.empty(n)
        q[order] = msg.position
        dq = np.zeros(n)
        if len(msg.velocity):
            dq[order] = msg.velocity
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(dq))):
            self._reject(f"non-finite values in position={list(msg.position)} velocity={list(msg.velocity)}")
            return
        self._enqueue(q, dq)

    def _enqueue(self, q: np.ndarray, dq: np.ndarray) -> None:
        if len(self._commands) == self._commands.maxlen:
            self._overflows += 1
            if self._log_gate.due("behind", 1.0):
                self.get_logger().error(
                    f"sim is {len(self._commands)} commands behind its command stream: dropping "
                    "the oldest (the arm will see a jump); stream no faster than the sim's /clock"
                )
        self._commands.append((q, dq, self._last_cmd_stamp))
        self._received += 1
        if len(self._commands) > self._queued_max:
            self._queued_max = len(self._commands)

    def _on_gripper_command(self, msg: Float64) -> None:
        width = float(msg.data)
        if not math.isfinite(width):
            self._reject(f"gripper width {width!r} is not finite")
            return
        if not 0.0 <= width <= C.GRIPPER_WIDTH_MAX:
            if self._log_gate.due("gripper", 1.0):
                self.get_logger().warn(f"gripper width {width:.4f} clipped to [0, {C.GRIPPER_WIDTH_MAX}]")
        self._gripper = min(max(width, 0.0), C.GRIPPER_WIDTH_MAX)

    def _run_on_sim_thread(self, what: str, timeout_s: float = 10.0) -> tuple[bool, str]:
        done = threading.Event()
        result: list = []
        with self._lock:
            if self._request is not None:
                return False, "another request is in progress"
            self._request = (what, done, result)
        if not done.wait(timeout_s):
            return False, f"{what} timed out after {timeout_s}s"
        return result[0]

    def _on_reset(self, request, response):
        response.success, response.message = self._run_on_sim_thread("reset")
        return response

    def _on_clear_error(self, request, response):
        response.success, response.message = self._run_on_sim_thread("clear_error")
        return response

    # ------------------------------------------------------------------ the sim thread
    def _handle_request(self) -> None:
        with self._lock:
            req, self._request = self._request, None
        if req is None:
            return
        what, done, result = req
        try:
            if what == "reset":
                task, seed = self._params["task"], int(self._params["seed"])
                # the commands DDS still holds belong to the stream before the reset (from where the arm was): a
                # reset arm takes the next command as the first of a new motion, so none of them may reach it
                while self._poll_commands():
                    self._commands.clear()
                t_old = self.sim.time
                self.sim.reset(task, seed)
                self._commands.clear()
                self._last_fed_q = None
                # commands still in flight arrive after the drain; a stream stamped on this sim's clock (a
                # controller on sim time) says which ones: stamps from the old timeline are dropped until the
                # first command stamped on the new one (a stream on the wall clock cannot be told apart: the
                # controller's resync restarts that one). The cut lies halfway between the two timelines (at most
                # 0.5 s into the new one), so an old stream of only a few tenths of a second is told apart too
                gap = t_old - self.sim.time
                if (
                    self._last_cmd_stamp is not None
                    and abs(self._last_cmd_stamp - t_old) < 1.0
                    and gap > STALE_MIN_GAP_S
                ):
                    self._drop_after = self.sim.time + min(0.5, gap / 2)
                self._gripper = None
                self._next = {k: self.sim.time for k in self._next}
                self._publish_camera_pose()
                # the old scene's model, data and renders are garbage now: give their pages back (a soak saw the
                # sim's RSS step up by 12.5 MB once, from a peak glibc kept)
                release_free_heap()
                msg = f"reset to task={task} seed={seed}"
            else:
                was = self.sim.error
                self.sim.clear_error()
                self._commands.clear()
                self._last_fed_q = None
                msg = f"cleared error: {was}" if was else "no error to clear"
            result.append((True, msg))
            self.get_logger().info(msg)
        except Exception as exc:  # noqa: BLE001 - a failed reset must answer the service, not kill the thread
            result.append((False, f"{what} failed: {exc}"))
            self.get_logger().error(f"{what} failed: {exc}")
        finally:
            done.set()

    def _skip_held_commands(self) -> int:
        """Behind real time: drop queued commands that hold the arm where the last one fed left it (the same
        positions, zero velocity), keeping the last of them. Skipping a hold moves nothing, so the stream stays
        continuous; a queue that built up while the CPU was short (bring-up) is gone at once instead of being
        executed seconds late. A queued motion is never skipped: the sim catches up on it step by step."""
        if not self._fed_stamps or not self.sim.is_panda or self.sim.queued_commands:
            return 0
        q_last = self._last_fed_q
        n = 0
        while len(self._commands) > 1 and q_last is not None:
            q, dq, _ = self._commands[0]
            if not (np.max(np.abs(q - q_last)) < HOLD_TOL_RAD and not np.any(dq)):
                break
            self._commands.popleft()
            n += 1
        if n:
            self._held_skipped += n
        return n

    def _feed_commands(self, limit: int | None = None) -> int:
        fed = 0
        while self._commands and (limit is None or fed < limit):
            q, dq, stamp = self._commands.popleft()
            self._fed_stamps.append(stamp)
            self._last_fed_q = q
            if self.sim.is_panda:
                self.sim.set_command(q, dq)
            else:
                self.sim.set_joint_targets(q)
            fed += 1
        if self._gripper is not None and self.sim.is_panda:
            self.sim.set_gripper(self._gripper)
            self._gripper = None
        return fed

    def _loop(self) -> None:
        try:
            self._loop_inner()
        except Exception as exc:  # noqa: BLE001 - report, do not die silently
            if self._running and self.context.ok():
                self.get_logger().fatal(f"sim thread crashed: {exc!r}")
                raise
        finally:
            self.sim.close()  # GL contexts must be released on the thread that made them current

    def _publish_status(self, t: float) -> None:
        """Task success (at success_rate of sim time, or once a second of wall time while idle) and the arm
        error (on change and once a second)."""
        now = time.monotonic()
        if t + 1e-9 >= self._next["success"] or now - self._last_success_pub > 1.0:
            success = self.sim.task_success()
            self.pub_success.publish(Bool(data=bool(success)))
            if success and not self._last_success:
                self.get_logger().info(f"task {self.sim.task.name} solved at t={t:.3f}s")
            self._last_success = success
            self._last_success_pub = now
            stage = self.sim.tracker.state()
            if stage != self._last_stage or now - self._last_stage_pub > 1.0:  # on change, and once a second
                self.pub_stage.publish(String(data=json.dumps(stage)))
                self._last_stage, self._last_stage_pub = stage, now
            self._next["success"] = t + 1.0 / self._params["success_rate"]
        if now - self._last_diag_pub >= 1.0:
            self._publish_diagnostics()
            self._last_diag_pub = now
        err = self.sim.error
        if err != self._last_error or now - self._last_error_pub > 1.0:
            if err != self._last_error and err:
                st = list(self._fed_stamps)
                gaps = ", ".join(f"{1e3 * (b - a):.1f}" for a, b in zip(st, st[1:]))
                self.get_logger().error(
                    f"arm error: {err} (stamp gaps of the last commands fed, ms: {gaps}; 1.0 = "
                    f"a gapless 1 kHz stream; last stamp {st[-1] if st else None!r})"
                )
            self.pub_error.publish(String(data=err or ""))
            self._last_error, self._last_error_pub = err, now

    def _loop_inner(self) -> None:
        self._next = {"js": 0.0, "cam": 0.0, "success": 0.0}
        self._last_error: str | None = "<unset>"
        self._last_error_pub = -math.inf
        self._last_success: bool | None = None
        self._last_success_pub = -math.inf
        self._last_stage: dict | None = None
        self._last_stage_pub = -math.inf
        wall0, sim0 = time.monotonic(), self.sim.time
        last_idle_pub = -math.inf
        last_render = last_js = -math.inf
        catching_up = False
        dt = C.SIM_TIMESTEP_S
        while self._running and self.context.ok():
            self._handle_request()
            p = self._params
            lockstep = bool(p["lockstep"])
            self._poll_commands()
            if lockstep:
                if not self._commands:
                    idle_until = time.monotonic() + 0.05
                    while not self._commands and time.monotonic() < idle_until and self._request is None:
                        time.sleep(0.0005)
                        self._poll_commands()
                    now = time.monotonic()
                    if now - last_idle_pub > 0.1:  # keep late subscribers fed while waiting for commands
                        self._publish_joint_states()
                        if int(p["clock_period_steps"]):  # the time too: after a reset, the controller learns of
                            self.pub_clock.publish(Clock(clock=_stamp(self.sim.time)))  # it from the clock only
                        self._publish_status(self.sim.time)
                        last_idle_pub = now
                    if not self._commands:
                        continue
            if catching_up:
                self._skip_held_commands()
            # the sim consumes one command per step: feed one, keep the rest here (in order, bounded)
            self._feed_commands(limit=1 if self.sim.queued_commands == 0 else 0)
            self.sim.step(1)
            t = self.sim.time
            steps = int(round(t / dt))
            cps = int(p["clock_period_steps"])
            if cps and steps % cps == 0 and self._clock_wanted():
                self.pub_clock.publish(Clock(clock=_stamp(t)))
            if t + 1e-9 >= self._next["js"]:
                # catching up: states at the rate of wall time, as frames below (each publish wakes every reader
                # on these 2 cores; py-spy: a quarter of this thread at 250 Hz), the newest one at that
                if not catching_up or time.monotonic() - last_js >= 1.0 / p["joint_state_rate"]:
                    self._publish_joint_states()
                    last_js = time.monotonic()
                self._next["js"] = t + 1.0 / p["joint_state_rate"]
            if p["camera_rate"] > 0 and self.pub_images and t + 1e-9 >= self._next["cam"]:
                # catching up (behind the wall clock, commands queued): a frame of the past is of no use to
                # anyone and rendering it slows the catch-up, so render at the camera rate of wall time only
                if not catching_up or time.monotonic() - last_render >= 1.0 / p["camera_rate"]:
                    self._publish_images(int(p["image_width"]), int(p["image_height"]))
                    last_render = time.monotonic()
                self._next["cam"] = t + 1.0 / p["camera_rate"]
            self._publish_status(t)
            # pacing
            rtf = float(p["real_time_factor"])
            if not lockstep and rtf > 0:
                target = wall0 + (t - sim0) / rtf
                delay = target - time.monotonic()
                # behind the stream: commands wait (a burst, or a stream the sim fell behind of) longer than
                # CATCHUP_AFTER_S. The commands are stamped on the wall clock; a sim that let them wait would
                # execute them later and later (seconds, measured) and, once its queues were full, lose them (an
                # arm error). So it steps without sleeping, skips holds and frames of the past, until they are
                # consumed.
                catching_up = len(self._commands) > CATCHUP_AFTER_S / dt
                if catching_up:
                    if delay > 0:  # ahead of the clock on commands of the past (a burst): the stream sets the
                        wall0, sim0 = time.monotonic(), t  # pace, or the sim would sleep off a queue of them
                elif delay > 0.0003:
                    time.sleep(delay)
                elif delay < -0.2:  # behind the clock (heavy rendering, busy CPU) but not the stream: no
                    wall0, sim0 = time.monotonic(), t  # catching up, the time lost is lost
            else:  # lockstep (commands queue by design: the controller leads), or unpaced
                wall0, sim0 = time.monotonic(), t
                catching_up = False

    def _poll_commands(self, limit: int = 5000) -> int:
        """Take the joint commands DDS has delivered (validated by ``_on_joint_command``), in order.

        All of them, even when the queue is full (``_enqueue`` then drops its oldest, loudly): a command left in
        DDS is pushed out of the reader's history (keep-last) without a word, and the arm sees the jump."""
        sub = self._cmd_sub
        n = 0
        while sub is not None and n < limit:
            try:
                with sub.handle:
                    got = sub.handle.take_message(sub.msg_type, False)
            except Exception:  # noqa: BLE001 - destroyed at shutdown
                return n
            if got is None:
                return n
            self._on_joint_command(got[0])
            n += 1
        return n

    def command_stream_stats(self) -> dict[str, int]:
        """Counters of the joint command stream, as ``/diagnostics`` reports them once a second."""
        return {
            "commands_received": self._received,
            "stamp_gaps": self._stamp_gaps,
            "missing_cycles": self._stamp_gap_missing,
            "held_commands_skipped": self._held_skipped,
            "queue_overflows": self._overflows,
            "queued": len(self._commands),
            "queued_max": self._queued_max,
            "commands_rejected": self._rejected,
        }

    def _publish_diagnostics(self) -> None:
        stats = self.command_stream_stats()
        self._queued_max = len(self._commands)
        st = DiagnosticStatus(name=f"{self.get_name()}: command stream", hardware_id="vivla_sim")
        behind = stats["queued"] > CATCHUP_AFTER_S / C.SIM_TIMESTEP_S
        st.level = DiagnosticStatus.WARN if behind or self.sim.error else DiagnosticStatus.OK
        st.message = (f"{stats['queued']} commands waiting" if behind else "keeping up") + (
            f"; arm error: {self.sim.error}" if self.sim.error else ""
        )
        st.values = [KeyValue(key=k, value=str(v)) for k, v in stats.items()]
        st.values.append(KeyValue(key="sim_time", value=f"{self.sim.time:.3f}"))
        self.pub_diag.publish(DiagnosticArray(status=[st]))

    def _clock_wanted(self) -> bool:
        """Whether /clock has a subscriber (checked at most every CLOCK_READERS_CHECK_S of wall time). A stack on
        the wall clock reads no /clock, and publishing it each step was a fifth of this 1 kHz thread (py-spy)."""
        now = time.monotonic()
        if now - self._clock_checked > CLOCK_READERS_CHECK_S:
            self._clock_checked = now
            self._clock_readers = self.pub_clock.get_subscription_count()
        return self._clock_readers > 0

    def _publish_joint_states(self) -> None:
        t, names, q, dq, effort = self.sim.joint_state()
        msg = JointState()
        msg.header.stamp = _stamp(t)
        msg.name = list(names)
        msg.position = q.tolist()
        msg.velocity = dq.tolist()
        msg.effort = effort.tolist()
        self.pub_joint_states.publish(msg)

    def _publish_images(self, width: int, height: int) -> None:
        """Render and publish what some node subscribes to (a lazy publisher, as image_transport does): a camera
        nobody reads is not rendered (the token policy reads no wrist camera; an offscreen render is a few ms of
        this 1 kHz thread on a 2-core machine). Camera info goes out with its image or to its own subscribers."""
        from std_msgs.msg import Header

        stamp = _stamp(self.sim.time)
        for cam, (pub_img, pub_info) in self.pub_images.items():
            header = Header(stamp=stamp, frame_id=f"{cam}_optical_frame")
            info = camera_info(header, width, height, self.sim.camera_fovy(cam))
            if pub_img.get_subscription_count() > 0:
                rgb = self.sim.render(cam, width, height)
                img = Image()
                img.header = header
                img.height, img.width = rgb.shape[0], rgb.shape[1]
                img.encoding = "rgb8"
                img.is_bigendian = 0
                img.step = rgb.shape[1] * 3
                img.data = rgb.tobytes()
                pub_img.publish(img)
                pub_info.publish(info)
            elif pub_info.get_subscription_count() > 0:
                pub_info.publish(info)
            if cam == "agentview" and self.pub_depth is not None:
                if self.pub_depth[0].get_subscription_count() > 0:
                    depth = self.sim.render_depth(cam, width, height)
                    d = Image()
                    d.header = header
                    d.height, d.width = depth.shape
                    d.encoding = "32FC1"
                    d.is_bigendian = 0
                    d.step = depth.shape[1] * 4
                    d.data = depth.astype("<f4").tobytes()
                    self.pub_depth[0].publish(d)
                if self.pub_depth[0].get_subscription_count() > 0 or self.pub_depth[1].get_subscription_count() > 0:
                    self.pub_depth[1].publish(info)

    def _publish_camera_pose(self) -> None:
        """The agentview optical frame in panda_link0, latched (what a hand-eye calibration gives)."""
        if self.pub_camera_pose is None:
            return
        T = self.sim.camera_pose("agentview")
        msg = PoseStamped()
        msg.header.stamp = _stamp(self.sim.time)
        msg.header.frame_id = C.BASE_FRAME
        msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (float(v) for v in T[:3, 3])
        w, x, y, z = _quat_wxyz(T[:3, :3])
        msg.pose.orientation.w, msg.pose.orientation.x, msg.pose.orientation.y, msg.pose.orientation.z = w, x, y, z
        self.pub_camera_pose.publish(msg)

    # ------------------------------------------------------------------ teardown
    def destroy_node(self):
        self._running = False
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout=5.0)
        if self._cmd_sub is not None:
            self._subscriptions.append(self._cmd_sub)  # so that Node.destroy_node destroys it (and its handlers)
            for handler in self._cmd_sub.event_handlers:
                self.add_waitable(handler)
            self._cmd_sub = None
        return super().destroy_node()


def _stamp(t: float):
    from builtin_interfaces.msg import Time

    ns = int(round(t * 1e9))  # round once, then split: never 1 s early just below a whole second
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def _quat_wxyz(R) -> tuple[float, float, float, float]:
    import mujoco

    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.asarray(R, float).reshape(-1))
    return tuple(float(v) for v in q)


def camera_info(header, width: int, height: int, fovy_deg: float) -> CameraInfo:
    """Pinhole intrinsics of a MuJoCo camera (square pixels, principal point at the centre)."""
    f = 0.5 * height / math.tan(math.radians(fovy_deg) / 2)
    cx, cy = (width - 1) / 2, (height - 1) / 2
    info = CameraInfo()
    info.header = header
    info.width, info.height = width, height
    info.distortion_model = "plumb_bob"
    info.d = [0.0] * 5
    info.k = [f, 0.0, cx, 0.0, f, cy, 0.0, 0.0, 1.0]
    info.r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    info.p = [f, 0.0, cx, 0.0, 0.0, f, cy, 0.0, 0.0, 0.0, 1.0, 0.0]
    return info


# ---------------------------------------------------------------------- command line
def add_arguments(parser: argparse.ArgumentParser) -> None:
    SIM_PARAMS.add_arguments(parser)
    parser.add_argument(
        "--ros-args",
        dest="ros_args",
        nargs=argparse.REMAINDER,
        default=[],
        help="ROS arguments, e.g. --ros-args -p task:=push_red_to_green -r __ns:=/robot1 "
        "--params-file config/vivla_sim.yaml",
    )


def main(args: argparse.Namespace | None = None) -> int:
    """``vivla node sim [options] [--ros-args ...]``; with no ``args`` (``ros2 run vivla sim``) it reads sys.argv."""
    return node_main(SimNode, SIM_PARAMS, add_arguments, args, "sim", "MuJoCo simulated Franka node")


if __name__ == "__main__":
    sys.exit(main())
