"""The Franka controller node: action chunks / Cartesian targets -> Ruckig-smoothed 1 kHz joint commands.

A lifecycle (managed) node. In: ``/vivla/action_chunk`` (trajectory_msgs/JointTrajectory, ros2_control
convention; ``panda_finger_joint1`` = gripper channel, finger position = half the width), ``/franka/target_pose``
(geometry_msgs/PoseStamped in ``panda_link0``, solved with Pinocchio IK), ``/joint_states``, ``/franka/estop``
(std_msgs/Bool). Out: ``/franka/joint_command`` (sensor_msgs/JointState, position + velocity, 1 kHz, only while
active), ``/franka/gripper_command`` (std_msgs/Float64, width in m), ``/franka/controller_status`` (std_msgs/String,
JSON) and ``/diagnostics``.

The command stream starts only once the arm state is known: ``on_activate`` fails without a joint state, and
with ``autostart`` (default) the node configures and activates itself on the first joint state; with
``autostart:=false`` an external lifecycle manager drives it (``ros2 lifecycle set /vivla_controller ...``).
The 1 kHz loop is a dedicated thread paced by the node clock (sim time when ``use_sim_time``): every elapsed
millisecond yields exactly one command, late cycles are caught up in a burst (the robot consumes one per ms).
Bad input is logged, reported on the status topic with its reason, and ignored; the arm keeps its last
safe motion. While the arm reports an error (``/franka/error`` non-empty) the command follows the measured pose
at rest and chunks are refused, so the stream restarts cleanly once the error is cleared.

With the MuJoCo sim: run this node with ``use_sim_time:=true``. With the sim in ``lockstep`` the stream is
flow-controlled by /clock (``sim_lead_time`` ahead) and every command is consumed in order whatever the load;
with a free-running sim the controller follows the sim's clock but cannot see the sim's inbox, so a sim
process that receives commands late builds up a backlog (measured here: fine in separate processes, a dropped
command after a minute with sim + controller on one MultiThreadedExecutor on a loaded 2-core machine).
"""

from __future__ import annotations

import collections
import dataclasses
import json
import math
import sys
import threading
import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool, Float64, String
from trajectory_msgs.msg import JointTrajectory

from vivla_ros import constants as C
from vivla_ros.taken import ClockTaker
from vivla_ros.throttle import LogGate
from vivla_ros.core.kinematics import PandaKinematics
from vivla_ros.core.safety import ChunkValidator, SafetyConfig, WorkspaceGuard, workspace_violation
from vivla_ros.core.stream_clock import StreamClock, StreamClockConfig, StreamStats
from vivla_ros.core.smoothing import ChunkExecutor, ExecutorConfig, State, measured_state_problem
from vivla_ros.params import Param, ParamTable
from vivla_ros.qos import COMMAND_QOS, LATCHED_QOS

#: chunks / targets / e-stop: reliable, a few queued (the newest chunk preempts anyway)
INPUT_QOS = QoSProfile(reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST, depth=10)
STATUS_QOS = QoSProfile(reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST, depth=10)
#: most cycles computed back to back to catch up after a stall; beyond, the stream skips ahead (each command is
#: one Ruckig step from the previous one, so skipping cycles never makes the commanded positions jump, but it
#: leaves a gap in the stream's 1 kHz stamps). 100 (was 10) closed those gaps in ``vivla bench e2e``: about 250
#: missing cycles of ~35,000 a run with 10, 0-31 with 100. (The CI failures once blamed on it were the reliability
#: watch's: see ``vivla_ros.bench.harness.JS_HISTORY``.)
MAX_CATCHUP = 100


#: the controller's parameters (``config/vivla_controller.yaml`` is generated from this table: ``vivla node params``)
CONTROLLER_PARAMS = ParamTable(
    C.NODE_CONTROLLER,
    [
        Param("autostart", True, "configure + activate on the first joint state (false: wait for a lifecycle manager)"),
        Param(
            "safety_factor",
            0.5,
            "fraction of the Franka velocity/acceleration/jerk limits used for motion",
            lo=0.01,
            hi=1.0,
        ),
        Param(
            "estop_factor",
            1.0,
            "fraction of the Franka acceleration/jerk limits used to brake on e-stop",
            lo=0.1,
            hi=1.0,
        ),
        Param(
            "watchdog_timeout",
            1.0,
            "s without a valid chunk/target before a moving arm is stopped (0 = off)",
            lo=0.0,
            hi=60.0,
        ),
        Param(
            "resync_tolerance", 0.25, "rad between measured and commanded joints that forces a resync", lo=0.01, hi=3.0
        ),
        Param("max_points", 256, "most points a chunk may hold", lo=1, hi=100000),
        Param(
            "out_of_limits",
            "reject",
            "positions outside the joint limits: 'clamp' them or 'reject' the chunk",
            choices=("clamp", "reject"),
        ),
        Param(
            "outside_workspace",
            "reject",
            "a chunk waypoint outside the box / below the table: 'reject' the chunk "
            "or 'truncate' it before that waypoint",
            choices=("reject", "truncate"),
        ),
        Param("check_workspace", True, "check end-effector waypoints and the streamed command against the box"),
        Param(
            "workspace_min",
            tuple(float(x) for x in C.WORKSPACE_MIN),
            "m, workspace box lower corner (x, y, z) in panda_link0",
        ),
        Param(
            "workspace_max",
            tuple(float(x) for x in C.WORKSPACE_MAX),
            "m, workspace box upper corner (x, y, z) in panda_link0",
        ),
        Param("table_height", float(C.TABLE_HEIGHT), "m, table top z in panda_link0", lo=-2.0, hi=2.0),
        Param("table_margin", 0.01, "m, clearance the end effector keeps above the table", lo=0.0, hi=0.5),
        Param(
            "sim_lead_time",
            0.02,
            "s; with use_sim_time, stream at most this far ahead of /clock (flow control: a "
            "lockstep sim advances one step per command)",
            lo=0.001,
            hi=0.5,
        ),
        Param(
            "stall_restart_time",
            0.0,
            "s; 0 = off: after a stall the stream resumes where it left off (positions "
            "continuous). > 0: a gap this long restarts the motion from rest at the measured pose, for a robot driver "
            "that starts a new motion after a gap",
            lo=0.0,
            hi=10.0,
        ),
        Param(
            "state_timeout",
            1.0,
            "s without a joint state: the robot is gone (driver/sim down), the stream pauses; "
            "the next joint state restarts it at rest (from the measured pose when that is more than 0.02 rad from "
            "the last command: a restarted robot) (0 = off)",
            lo=0.0,
            hi=10.0,
        ),
        Param("status_rate", 10.0, "Hz, status topic rate (diagnostics at 1 Hz)", lo=0.1, hi=100.0),
    ],
)


class ControllerNode(LifecycleNode):
    """Ruckig-smoothed 1 kHz Franka controller (lifecycle node ``vivla_controller``)."""

    #: ``vivla_ros.spin.run_node`` spins this node on a SingleThreadedExecutor (see there why)
    EXECUTOR_THREADS = 1

    #: bring-up waits for a publisher on these
    READY_TOPICS = (C.TOPIC_CONTROLLER_STATUS,)

    def __init__(self, *, context=None, parameter_overrides=None, node_name: str = C.NODE_CONTROLLER, **kwargs) -> None:
        super().__init__(node_name, context=context, parameter_overrides=parameter_overrides or [], **kwargs)
        self._log_gate = LogGate()  # repeated log lines: see vivla_ros.throttle
        # the 1 kHz thread must get the GIL back within a cycle when executor threads share the process
        # (CPython's default switch interval is 5 ms): see sim_bridge.node
        sys.setswitchinterval(min(sys.getswitchinterval(), 2e-4))
        CONTROLLER_PARAMS.declare(self)
        self._state_lost = False
        self._configs()  # fail fast on bad parameters (ValueError with the bad value)
        self._lock = threading.Lock()  # guards the executor (1 kHz thread vs callbacks)
        self._q_meas: np.ndarray | None = None
        self._gripper_meas: float | None = None
        self._t_meas = 0.0
        self._executor_core: ChunkExecutor | None = None
        self._validator: ChunkValidator | None = None
        self._kin: PandaKinematics | None = None
        self._safety_cfg: SafetyConfig | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._lifecycle = "unconfigured"
        self._chunk_seq = 0
        #: chunks accepted after the validator cut waypoints off (truncated) or clamped them into the limits
        self._edited = {"truncated": 0, "clamped": 0}
        #: (chunk seq, ms from its stamp to its acceptance here) of the last stamped chunks taken: the age of the
        #: observation a chunk acts on when the next 1 kHz cycle starts following it (``vivla bench e2e``)
        self._chunk_ages: collections.deque = collections.deque(maxlen=32)
        self._last_rejection = ""
        self._arm_error = ""
        self._stream_stats = StreamStats()  # the 1 kHz stream's counts, over all activations (status "loop")
        self._autostarting = False
        self._in_group = ReentrantCallbackGroup()
        self._slow_group = MutuallyExclusiveCallbackGroup()  # IK and validation off the joint-state path
        self._status_pub = self.create_publisher(String, C.TOPIC_CONTROLLER_STATUS, STATUS_QOS)
        self._diag_pub = self.create_publisher(DiagnosticArray, C.TOPIC_DIAGNOSTICS, STATUS_QOS)
        self.create_subscription(
            JointState,
            C.TOPIC_JOINT_STATES,
            self._on_joint_state,
            qos_profile_sensor_data,
            callback_group=self._in_group,
        )
        self.create_subscription(
            JointTrajectory, C.TOPIC_ACTION_CHUNK, self._on_chunk, INPUT_QOS, callback_group=self._slow_group
        )
        self.create_subscription(
            PoseStamped, C.TOPIC_TARGET_POSE, self._on_target_pose, INPUT_QOS, callback_group=self._slow_group
        )
        # e-stop messages must be applied in arrival order (a reentrant group could finish an older "engage" after a
        # newer "release", or the reverse): their own mutually exclusive group
        self.create_subscription(
            Bool, C.TOPIC_ESTOP, self._on_estop, INPUT_QOS, callback_group=MutuallyExclusiveCallbackGroup()
        )
        self._estop_requested = False
        # the arm's own error state (sim / robot driver: std_msgs/String, "" = fine), reported in status/diagnostics
        self.create_subscription(
            String, C.TOPIC_ARM_ERROR, self._on_arm_error, LATCHED_QOS, callback_group=self._in_group
        )
        self._cmd_pub = self.create_lifecycle_publisher(JointState, C.TOPIC_JOINT_COMMAND, COMMAND_QOS)
        self._grip_pub = self.create_lifecycle_publisher(Float64, C.TOPIC_GRIPPER_COMMAND, INPUT_QOS)
        timer_group = MutuallyExclusiveCallbackGroup()
        self._status_timer = self.create_timer(
            1.0 / float(self.get_parameter("status_rate").value), self.publish_status, callback_group=timer_group
        )
        self._diag_timer = self.create_timer(1.0, self._publish_diagnostics, callback_group=timer_group)
        self._autostart_timer = None
        self.get_logger().info(
            "controller ready (unconfigured); waiting for the arm state on "
            f"{C.TOPIC_JOINT_STATES}" + ("" if self.get_parameter("autostart").value else " and a lifecycle manager")
        )

    # ------------------------------------------------------------ lifecycle

    def _configs(self) -> tuple[ExecutorConfig, SafetyConfig]:
        """The executor and safety configs from the parameters (ValueError quoting a bad value)."""
        gp = lambda n: self.get_parameter(n).value  # noqa: E731
        ex_cfg = ExecutorConfig(
            safety_factor=float(gp("safety_factor")),
            estop_factor=float(gp("estop_factor")),
            watchdog_timeout_s=float(gp("watchdog_timeout")),
            resync_tolerance=float(gp("resync_tolerance")),
        )
        safety = SafetyConfig(
            max_points=int(gp("max_points")),
            out_of_limits=str(gp("out_of_limits")),
            check_workspace=bool(gp("check_workspace")),
            outside_workspace=str(gp("outside_workspace")),
            workspace_min=tuple(float(x) for x in gp("workspace_min")),
            workspace_max=tuple(float(x) for x in gp("workspace_max")),
            table_height=float(gp("table_height")),
            table_margin=float(gp("table_margin")),
        )
        return ex_cfg, safety

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            ex_cfg, self._safety_cfg = self._configs()
            self._kin = PandaKinematics()
            guard_kin = PandaKinematics()  # own Pinocchio data: the 1 kHz thread never shares it with callbacks
            self._validator = ChunkValidator(self._safety_cfg, self._kin)
            self._executor_core = ChunkExecutor(
                ex_cfg, guard=WorkspaceGuard(guard_kin, self._safety_cfg, ex_cfg.safety_factor)
            )
        except (ValueError, RuntimeError, FileNotFoundError) as exc:
            self.get_logger().error(f"configure failed: {exc}")
            self._last_rejection = f"configure failed: {exc}"
            return TransitionCallbackReturn.FAILURE
        self._lifecycle = "inactive"
        self.get_logger().info(
            f"configured: safety_factor={ex_cfg.safety_factor}, "
            f"watchdog={ex_cfg.watchdog_timeout_s}s, "
            f"out_of_limits={self._safety_cfg.out_of_limits}"
        )
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        if self._q_meas is None:
            self.get_logger().error("activate refused: no joint state received yet (the arm state must be known)")
            self._last_rejection = "activate refused: no joint state yet"
            return TransitionCallbackReturn.FAILURE
        with self._lock:
            self._executor_core.reset(self._q_meas, self._now(), self._gripper_meas)
            if self._estop_requested:
                self._executor_core.set_estop(True)
        ret = super().on_activate(state)
        if ret != TransitionCallbackReturn.SUCCESS:
            return ret
        self._stop.clear()
        # on sim time the 1 kHz thread takes /clock itself (vivla_ros.taken.ClockTaker): through the executor the
        # 1 kHz clock of a lockstep sim kept this node's main thread at about half a core
        self._clock_taker = ClockTaker(self)
        self._thread = threading.Thread(target=self._control_loop, name="vivla_controller_1khz", daemon=True)
        self._thread.start()
        self._lifecycle = "active"
        self.get_logger().info(
            f"active: streaming {C.TOPIC_JOINT_COMMAND} at {1 / C.CONTROL_PERIOD_S:.0f} Hz "
            f"from q={np.round(self._q_meas, 3).tolist()}"
        )
        self.publish_status()
        return TransitionCallbackReturn.SUCCESS

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._stop_loop()
        with self._lock:
            if self._executor_core is not None:
                self._executor_core.deactivate()
        self._lifecycle = "inactive"
        self.get_logger().info("deactivated: command stream stopped")
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._stop_loop()
        self._executor_core = self._validator = self._kin = None
        self._lifecycle = "unconfigured"
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._stop_loop()
        self._lifecycle = "finalized"
        return TransitionCallbackReturn.SUCCESS

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._stop_loop()
        self._lifecycle = "unconfigured"
        return TransitionCallbackReturn.SUCCESS

    def destroy_node(self):
        self._stop_loop()
        return super().destroy_node()

    @property
    def lifecycle_state(self) -> str:
        return self._lifecycle

    # ------------------------------------------------------------ 1 kHz loop

    def _now(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def _now_ns(self) -> int:
        return self.get_clock().now().nanoseconds

    def _stop_loop(self) -> None:
        self._stop.set()
        t = self._thread
        if t is not None and t is not threading.current_thread():
            t.join(timeout=2.0)
        self._thread = None
        taker, self._clock_taker = getattr(self, "_clock_taker", None), None
        if taker is not None:  # the executor delivers /clock again
            taker.restore()

    def _control_loop(self) -> None:
        """One command per millisecond of the node clock (``vivla_ros.core.stream_clock`` says which are due)."""
        gp = lambda n: self.get_parameter(n).value  # noqa: E731
        sim_time = bool(gp("use_sim_time"))
        clock = StreamClock(
            StreamClockConfig(
                dt_ns=int(round(C.CONTROL_PERIOD_S * 1e9)),
                sim_time=sim_time,
                lead_ns=int(round(float(gp("sim_lead_time")) * 1e9)) if sim_time else 0,
                stall_restart_s=float(gp("stall_restart_time")),
                state_timeout_s=float(gp("state_timeout")),
                max_catchup=MAX_CATCHUP,
            ),
            self._now_ns(),
            stats=self._stream_stats,
        )
        msg = JointState()
        msg.name = list(C.ARM_JOINTS)
        grip = Float64()
        last_grip = math.nan
        try:
            taker = self._clock_taker
            while not self._stop.is_set():
                if taker is not None:
                    taker.update()
                now = self._now_ns()
                step = clock.plan(now, self._t_meas, self._state_lost)
                if step.reanchored and self._log_gate.due("reanchor", 1.0):
                    self.get_logger().warn(f"1 kHz stream re-anchored: {step.reanchored}")
                if step.restart_from_rest:
                    with self._lock:
                        if self._executor_core is not None:
                            self._executor_core.restart_from_rest(step.restart_from_rest, self._q_meas)
                if step.lose_state:  # only on the pass it became lost: the joint-state callback clears it
                    self._state_lost = True
                if step.error:
                    self.get_logger().error(step.error)
                if step.sleep_s > 0:
                    time.sleep(step.sleep_s)
                    continue
                n = 0
                while clock.due() and not self._stop.is_set():
                    with self._lock:
                        core = self._executor_core
                        if core is None or not core.initialised:
                            break
                        t_next = clock.take()
                        q, dq = core.update(t_next * 1e-9)
                        width = core.gripper_width
                    msg.header.stamp.sec, msg.header.stamp.nanosec = t_next // 1_000_000_000, t_next % 1_000_000_000
                    msg.position = q.tolist()
                    msg.velocity = dq.tolist()
                    self._cmd_pub.publish(msg)
                    n += 1
                    if abs(width - last_grip) > 1e-6 or clock.stats.cycles % 100 == 0:
                        grip.data = float(width)
                        self._grip_pub.publish(grip)
                        last_grip = width
                clock.end_pass(n, now)
        except Exception as exc:  # context shut down under us, or a bug: never leave silently
            if self.context.ok():
                self.get_logger().error(f"1 kHz loop stopped: {exc!r}")

    # ------------------------------------------------------------ inputs

    def _on_joint_state(self, msg: JointState) -> None:
        if len(msg.position) != len(msg.name) or len(set(msg.name)) != len(msg.name):
            if self._log_gate.due("malformed_state", 5.0):
                self.get_logger().warn(
                    f"malformed joint state ignored: {len(msg.name)} names ({len(set(msg.name))} "
                    f"distinct) for {len(msg.position)} positions"
                )
            return
        try:
            idx = [msg.name.index(j) for j in C.ARM_JOINTS]
            q = np.array([msg.position[i] for i in idx], float)
        except (ValueError, IndexError):
            return  # a joint state without the arm joints (another robot, a gripper driver)
        problem = measured_state_problem(q)
        if problem:  # NaN/inf or far outside the limits: never stored, so no reset / restart / hold can land on it
            if self._log_gate.due("impossible_state", 5.0):
                self.get_logger().warn(f"joint state ignored: {problem}")
            return
        width = None
        if all(f in msg.name for f in C.FINGER_JOINTS):
            try:
                width = sum(msg.position[msg.name.index(f)] for f in C.FINGER_JOINTS)
            except IndexError:
                width = None
        self._q_meas, self._gripper_meas, self._t_meas = q, width, self._now()
        core = self._executor_core
        if core is not None and self._lifecycle == "active" and self._state_lost:
            with self._lock:
                core.resume_after_state_loss(q, self._now(), width)
            self._state_lost = False
            self.get_logger().warn(core.last_reason)
            return
        if core is not None and self._lifecycle == "active":
            if self._arm_error:  # the arm ignores commands and holds still: follow it, so it restarts from rest
                with self._lock:
                    core.reset(q, self._now(), width)
                return
            with self._lock:
                resynced = core.observe(q, self._now(), width)
            if resynced:
                self.get_logger().warn(core.last_reason)
        elif self._lifecycle == "unconfigured" and self.get_parameter("autostart").value and not self._autostarting:
            self._autostarting = True
            # transitions run from a one-shot timer, not inside this subscription callback
            self._autostart_timer = self.create_timer(0.0, self._autostart, callback_group=self._slow_group)

    def _autostart(self) -> None:
        if self._autostart_timer is not None:
            self._autostart_timer.cancel()
            self.destroy_timer(self._autostart_timer)
            self._autostart_timer = None
        if self._lifecycle == "unconfigured":
            self.trigger_configure()
        if self._lifecycle == "inactive":
            self.trigger_activate()

    def _reject(self, reason: str) -> None:
        self._last_rejection = reason
        if self._log_gate.due("rejected", 0.2):  # a storm of bad chunks must not cost 2.5 ms of log per chunk
            self.get_logger().error(f"rejected: {reason}{self._log_gate.suffix()}")
        core = self._executor_core
        if core is not None:
            with self._lock:
                core.note_rejection(reason)
        self.publish_status()

    def _on_chunk(self, msg: JointTrajectory) -> None:
        self._chunk_seq += 1
        seq = self._chunk_seq
        if self._lifecycle != "active" or self._validator is None:
            self._reject(f"chunk {seq} ignored: controller is {self._lifecycle}")
            return
        stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
        now = self._now()
        stamped = stamp != 0.0
        if not stamped:  # "now on arrival" (see Chunk.stamped)
            stamp = now
        if stamp > now + self._safety_cfg.max_horizon_s:
            self._reject(
                f"chunk {seq}: stamped {stamp - now:.1f} s in the future (clock skew or a bad stamp; "
                f"> max_horizon_s={self._safety_cfg.max_horizon_s})"
            )
            return
        times = [p.time_from_start.sec + p.time_from_start.nanosec * 1e-9 for p in msg.points]
        v = self._validator.validate(
            list(msg.joint_names),
            times,
            [list(p.positions) for p in msg.points],
            [list(p.velocities) for p in msg.points],
            stamp=stamp,
            chunk_id=seq,
        )
        if not v.ok:
            self._reject(f"chunk {seq}: {v.reason}")
            return
        if v.clamped or v.truncated:
            if self._log_gate.due("chunk_clamped", 2.0):
                self.get_logger().warn(f"chunk {seq}: {v.reason}")
        if self._arm_error:
            self._reject(f"chunk {seq} ignored: the arm reports an error ({self._arm_error})")
            return
        if not stamped:
            v.chunk.stamped = False
        with self._lock:
            ok, reason = self._executor_core.set_chunk(v.chunk, self._now())
        if not ok:
            self._reject(f"chunk {seq}: {reason}")
            return
        if stamped:
            self._chunk_ages.append((seq, round((self._now() - stamp) * 1e3, 3)))
        if v.clamped or v.truncated:
            self._edited["truncated" if v.truncated else "clamped"] += 1

    def _on_target_pose(self, msg: PoseStamped) -> None:
        self._chunk_seq += 1
        seq = self._chunk_seq
        if self._lifecycle != "active" or self._kin is None:
            self._reject(f"target {seq} ignored: controller is {self._lifecycle}")
            return
        frame = msg.header.frame_id
        if frame not in ("", C.BASE_FRAME):
            self._reject(f"target {seq}: frame '{frame}' not supported, give the pose in {C.BASE_FRAME}")
            return
        import pinocchio as pin

        p, o = msg.pose.position, msg.pose.orientation
        quat = np.array([o.x, o.y, o.z, o.w], float)
        pos = np.array([p.x, p.y, p.z], float)
        if not (np.all(np.isfinite(quat)) and np.all(np.isfinite(pos))) or np.linalg.norm(quat) < 1e-6:
            self._reject(f"target {seq}: pose has NaN/inf or a zero quaternion")
            return
        quat /= np.linalg.norm(quat)
        target = pin.SE3(pin.Quaternion(quat[3], quat[0], quat[1], quat[2]).toRotationMatrix(), pos)
        why = workspace_violation(pos, self._safety_cfg) if self._safety_cfg.check_workspace else ""
        if why:
            self._reject(f"target {seq}: {why}")
            return
        if self._arm_error:
            self._reject(f"target {seq} ignored: the arm reports an error ({self._arm_error})")
            return
        with self._lock:
            seed = self._executor_core.q.copy()
        res = self._kin.ik(target, seed)
        if not res.success:
            self._reject(f"target {seq}: {res.reason}")
            return
        with self._lock:
            ok, reason = self._executor_core.set_target(res.q, self._now(), source="target_pose", chunk_id=seq)
        if not ok:
            self._reject(f"target {seq}: {reason}")
        else:
            self.get_logger().info(f"target {seq}: IK ok ({1e3 * res.pos_error:.3f} mm, {res.iterations} iterations)")

    def _on_estop(self, msg: Bool) -> None:
        engaged = bool(msg.data)
        if engaged and not self._estop_requested:
            self.get_logger().error("E-STOP engaged: braking as fast as the limits allow, then holding")
        elif not engaged and self._estop_requested:
            self.get_logger().warn("e-stop released")
        self._estop_requested = engaged
        core = self._executor_core
        if core is not None:
            with self._lock:
                core.set_estop(engaged)
        self.publish_status()

    def _on_arm_error(self, msg: String) -> None:
        if msg.data != self._arm_error:
            if msg.data:
                self.get_logger().error(f"arm reports an error: {msg.data}; holding at the measured pose until cleared")
            else:
                self.get_logger().warn("arm error cleared")
            self._arm_error = msg.data
            if (
                msg.data
                and self._q_meas is not None
                and self._executor_core is not None
                and self._lifecycle == "active"
            ):
                with self._lock:
                    self._executor_core.reset(self._q_meas, self._now(), self._gripper_meas)
            self.publish_status()

    # ------------------------------------------------------------ status

    def status_dict(self) -> dict:
        core = self._executor_core
        base = {
            "lifecycle": self._lifecycle,
            "state": State.UNINITIALISED,
            "estop": self._estop_requested,
            "active_chunk": None,
            "last_rejection": self._last_rejection,
            "last_reason": "",
            "arm_error": self._arm_error,
            "loop": dataclasses.asdict(self._stream_stats),
            "stats": {},
        }
        if core is not None:
            with self._lock:
                s = core.status()
            base.update(
                state=s["state"], active_chunk=s["active_chunk"], last_reason=s["last_reason"], stats=s["stats"]
            )
        base["stats"] = {
            **base["stats"],
            "chunks_truncated": self._edited["truncated"],
            "chunks_clamped": self._edited["clamped"],
        }
        base["chunk_ages_ms"] = [list(x) for x in list(self._chunk_ages)[-8:]]
        if self._lifecycle != "active":
            base["state"] = f"{self._lifecycle}:{base['state']}"
        return base

    def publish_status(self) -> None:
        try:
            self._status_pub.publish(String(data=json.dumps(self.status_dict())))
        except Exception:  # context shutting down
            pass

    def _publish_diagnostics(self) -> None:
        s = self.status_dict()
        st = DiagnosticStatus(name=f"{C.NODE_CONTROLLER}: controller", hardware_id="franka_panda")
        if s["arm_error"] or s["estop"]:
            st.level, st.message = DiagnosticStatus.ERROR, s["arm_error"] or "e-stop engaged"
        elif self._lifecycle != "active":
            st.level, st.message = DiagnosticStatus.WARN, f"{self._lifecycle}: waiting for the arm state"
        elif s["stats"].get("watchdog_stops") or s["last_rejection"]:
            st.level, st.message = DiagnosticStatus.WARN, s["last_rejection"] or s["last_reason"]
        else:
            st.level, st.message = DiagnosticStatus.OK, s["state"]
        vals = {
            "state": s["state"],
            "command_rate_hz": f"{s['loop']['rate_hz']:.1f}",
            "bursts": str(s["loop"]["bursts"]),
            "reanchors": str(s["loop"]["reanchors"]),
        }
        vals.update({k: str(v) for k, v in s["stats"].items()})
        st.values = [KeyValue(key=k, value=v) for k, v in vals.items()]
        arr = DiagnosticArray(status=[st])
        arr.header.stamp = self.get_clock().now().to_msg()
        try:
            self._diag_pub.publish(arr)
        except Exception:
            pass


# ---------------------------------------------------------------- entry points


def add_arguments(parser) -> None:
    CONTROLLER_PARAMS.add_arguments(parser)


def main(args=None) -> int:
    """``vivla node controller [--no-autostart] [--safety-factor F ...] [--ros-args ...]``; with no ``args``
    (ros2 run) it reads sys.argv."""
    from vivla_ros.spin import node_main

    return node_main(
        ControllerNode, CONTROLLER_PARAMS, add_arguments, args, "controller", "Ruckig-smoothed 1 kHz Franka controller"
    )


if __name__ == "__main__":
    raise SystemExit(main())
