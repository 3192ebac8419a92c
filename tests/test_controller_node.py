"""ControllerNode over real DDS: activation on the arm state, the 1 kHz stream, rejections with reasons,
e-stop, an external lifecycle manager, Cartesian targets, and end to end with the MuJoCo sim node.

The controller spins on a SingleThreadedExecutor of the test's context. The 1 kHz stream is recorded by a
stand-in arm in its own process (``vivla_ros.testing.ArmProcess``), as a robot driver would take it: a recorder
in the controller's process competes with its 1 kHz loop for the GIL, and on two loaded cores it took fewer than
half of the commands.
Every test runs in its own ROS domain so that nodes of parallel runs never see each other.
"""

from __future__ import annotations

import json
import os
import threading

import numpy as np
import pytest

from vivla_ros import constants as C
from vivla_ros.testing import wait_until

DT = C.CONTROL_PERIOD_S


@pytest.fixture(autouse=True)
def private_domain(monkeypatch):
    monkeypatch.setenv("ROS_DOMAIN_ID", str(120 + os.getpid() % 100))


@pytest.fixture
def spin(ros_context):
    """A SingleThreadedExecutor on the test's context, spinning on a thread; yields add(node)."""
    from rclpy.executors import SingleThreadedExecutor

    ex = SingleThreadedExecutor(context=ros_context)
    nodes = []
    stopping = threading.Event()
    errors: list[BaseException] = []

    def run():
        try:
            ex.spin()
        except BaseException as exc:  # noqa: BLE001 - teardown races of rclpy are fine, anything else is not
            if not stopping.is_set():
                errors.append(exc)

    t = threading.Thread(target=run, daemon=True)
    started = []

    def add(node):
        nodes.append(node)
        ex.add_node(node)
        if not started:
            t.start()
            started.append(True)
        return node

    yield add
    stopping.set()
    ex.shutdown(timeout_sec=2.0)
    if started:
        t.join(timeout=5.0)
    for n in reversed(nodes):
        n.destroy_node()
    assert not errors, f"the executor failed while the test ran: {errors!r}"


@pytest.fixture
def make_arm(ros_context):
    """Yields Arm(...) for the test's context; every arm process is stopped at teardown."""
    arms = []

    def make(**kw):
        arms.append(Arm(ros_context, **kw))
        return arms[-1]

    yield make
    for a in arms:
        a.close()


class Arm:
    """Test-side arm: an :class:`ArmProcess` (its own process) records the 1 kHz commands and echoes them as joint
    states; this node in the test's process sends chunks, targets and e-stops and records the status."""

    def __init__(self, context, loopback: bool = True, publish_states: bool = True):
        import rclpy
        from geometry_msgs.msg import PoseStamped
        from std_msgs.msg import Bool, String
        from trajectory_msgs.msg import JointTrajectory

        from vivla_ros.testing import ArmProcess

        self.proc = ArmProcess(loopback=loopback, publish_states=publish_states)
        self.node = rclpy.create_node("controller_test_arm", context=context)
        self.status: list[dict] = []
        self.node.create_subscription(String, C.TOPIC_CONTROLLER_STATUS, self._on_status, 50)
        self.chunk_pub = self.node.create_publisher(JointTrajectory, C.TOPIC_ACTION_CHUNK, 10)
        self.pose_pub = self.node.create_publisher(PoseStamped, C.TOPIC_TARGET_POSE, 10)
        self.estop_pub = self.node.create_publisher(Bool, C.TOPIC_ESTOP, 10)

    def _on_status(self, msg):
        self.status.append(json.loads(msg.data))

    def set(self, key: str, value) -> None:
        """``q`` (the measured position the arm publishes), ``loopback`` or ``publish_states``."""
        self.proc.set(key, value)

    def commands(self):
        return self.proc.commands()

    def last_q(self) -> np.ndarray:
        last = self.proc.last()
        return np.full(7, np.nan) if last is None else last[0]

    def last_dq(self) -> np.ndarray:
        last = self.proc.last()
        return np.full(7, np.nan) if last is None else last[1]

    def gripper(self) -> list[float]:
        return self.proc.gripper()

    def n(self) -> int:
        return self.proc.n()

    def close(self) -> None:
        self.proc.close()

    def send_chunk(self, times, positions, names=C.CHUNK_JOINTS, gripper=0.04):
        from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

        msg = JointTrajectory()
        msg.joint_names = list(names)
        for t, q in zip(times, positions):
            p = JointTrajectoryPoint()
            vals = [float(x) for x in q]
            p.positions = vals + [gripper] if len(names) == len(vals) + 1 else vals
            p.time_from_start.sec = int(t)
            p.time_from_start.nanosec = int(round((t - int(t)) * 1e9))
            msg.points.append(p)
        self.chunk_pub.publish(msg)

    def last_status(self) -> dict:
        return self.status[-1] if self.status else {}


def assert_stream_within_limits(P: np.ndarray, scale: float = 1.0, T: np.ndarray | None = None) -> None:
    """Velocity, acceleration and jerk of the received stream as finite differences on the 1 ms grid.

    ``T`` (s, the stamps; default the 1 ms grid) splits the stream into chains of consecutive cycles: a cycle the
    controller skipped after a stall of the machine is not a time step of the motion (each command is one Ruckig
    step from the previous one), so no difference is taken across it. That every missing cycle is a skipped one,
    not a lost one, is :func:`assert_every_cycle_accounted_for`'s check."""
    P = np.asarray(P, float)
    T = np.arange(len(P)) * DT if T is None else np.asarray(T, float)
    assert len(T) == len(P)
    cuts = np.flatnonzero(np.round(np.diff(T) / DT).astype(int) != 1) + 1
    lims = (C.DQ_MAX, C.DDQ_MAX, C.DDDQ_MAX)
    for chain in np.split(P, cuts):
        f = chain
        for k, (lim, what) in enumerate(zip(lims, ("velocity", "acceleration", "jerk")), start=1):
            f = np.diff(f, axis=0) / DT
            ratio = float(np.max(np.abs(f) / np.array(lim))) if len(f) else 0.0
            assert ratio <= scale * 1.001, f"{what} of the received command stream reached {ratio:.3f} x the limit"


def assert_every_cycle_accounted_for(T: np.ndarray, ctrl) -> None:
    """Stamps advance in whole milliseconds; every missing millisecond is a cycle the node reports as skipped
    (after a stall of the machine), so no command was lost in transport."""
    steps = np.diff(T) / DT
    gaps = np.round(steps).astype(int)
    assert np.allclose(steps, gaps, rtol=0, atol=1e-6) and np.all(gaps >= 1), "stamps are not on the 1 ms grid"
    missing = int(np.sum(gaps - 1))
    skipped = ctrl._stream_stats.skipped
    assert missing <= skipped, f"{missing} commands missing, only {skipped} skipped"


def make_controller(ros_context, **params):
    from rclpy.parameter import Parameter

    from vivla_ros.nodes.controller_node import ControllerNode

    return ControllerNode(context=ros_context, parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])


def wait_active(arm, ctrl, timeout=15.0):
    wait_until(lambda: ctrl.lifecycle_state == "active" and arm.n() > 50, timeout, what="controller active + commands")


# ---------------------------------------------------------------- tests


def test_activates_on_joint_state_and_streams_every_millisecond(ros_context, spin, make_arm):
    arm = make_arm()
    arm.set("publish_states", False)
    ctrl = spin(make_controller(ros_context))
    spin(arm.node)
    wait_until(lambda: arm.status, 10.0, what="a status message")
    import time

    time.sleep(0.3)
    assert ctrl.lifecycle_state == "unconfigured" and arm.n() == 0, "commands before the arm state was known"
    assert arm.last_status()["lifecycle"] == "unconfigured"
    arm.set("publish_states", True)
    wait_active(arm, ctrl)
    n0 = arm.n()
    wait_until(lambda: arm.n() > n0 + 500, 15.0, what="500 more commands")
    T, P, V = arm.commands()
    assert_every_cycle_accounted_for(T, ctrl)
    assert np.allclose(P, C.Q_HOME, atol=1e-12) and np.all(V == 0)
    wait_until(lambda: arm.last_status().get("lifecycle") == "active", 5.0, what="active status")
    assert arm.last_status()["state"] == "holding"


def test_chunk_executed_bad_chunks_reported_and_node_keeps_serving(ros_context, spin, make_arm):
    arm = make_arm()
    ctrl = spin(make_controller(ros_context, watchdog_timeout=5.0))
    spin(arm.node)
    wait_active(arm, ctrl)
    home = np.array(C.Q_HOME)
    # NaN
    bad = home.copy()
    bad[2] = float("nan")
    arm.send_chunk([0.2], [bad])
    wait_until(lambda: "NaN" in arm.last_status().get("last_rejection", ""), 5.0, what="NaN rejection in status")
    # unknown joint names
    arm.send_chunk([0.2], [home], names=list(C.ARM_JOINTS[:6]) + ["elbow_joint", C.GRIPPER_CHANNEL])
    wait_until(
        lambda: "unknown joint names" in arm.last_status().get("last_rejection", ""),
        5.0,
        what="unknown-joint rejection in status",
    )
    # non-increasing times
    arm.send_chunk([0.2, 0.2], [home, home])
    wait_until(
        lambda: "strictly increasing" in arm.last_status().get("last_rejection", ""),
        5.0,
        what="time rejection in status",
    )
    assert ctrl.lifecycle_state == "active"
    # still serving: a valid chunk is executed
    n0 = arm.n()
    target = home + np.array([0.3, -0.2, 0.25, 0.3, -0.3, 0.25, 0.4])
    pts = [home + (target - home) * f for f in (0.25, 0.5, 0.75, 1.0)]
    arm.send_chunk([0.2, 0.4, 0.6, 0.8], pts, gripper=0.01)
    wait_until(
        lambda: arm.n() > n0 and np.allclose(arm.last_q(), target, atol=1e-6),
        15.0,
        what="commands reaching the chunk's last point",
    )
    T, P, _ = arm.commands()
    assert_every_cycle_accounted_for(T, ctrl)
    assert_stream_within_limits(P[n0 - 3 :], scale=0.5, T=T[n0 - 3 :])
    wait_until(lambda: (g := arm.gripper()) and abs(g[-1] - 0.02) < 1e-6, 5.0, what="gripper width 0.02")


def test_estop_stops_and_holds_until_released(ros_context, spin, make_arm):
    from std_msgs.msg import Bool

    arm = make_arm()
    ctrl = spin(make_controller(ros_context, watchdog_timeout=10.0))
    spin(arm.node)
    wait_active(arm, ctrl)
    home = np.array(C.Q_HOME)
    far = home + np.array([0.5, 0.4, -0.5, 0.6, 0.6, -0.4, 1.0])  # TCP stays inside the workspace box
    arm.send_chunk([2.0], [far])
    wait_until(lambda: np.max(np.abs(arm.last_dq())) > 0.3, 10.0, what="the arm moving")
    arm.estop_pub.publish(Bool(data=True))
    wait_until(lambda: arm.last_status().get("state") == "estop", 5.0, what="estop state")
    wait_until(lambda: np.all(arm.last_dq() == 0), 5.0, what="zero commanded velocity")
    T, P, _ = arm.commands()
    assert_stream_within_limits(P, scale=1.0, T=T)
    held = P[-1].copy()
    arm.send_chunk([0.5], [home])
    wait_until(lambda: "e-stop" in arm.last_status().get("last_rejection", ""), 5.0, what="chunk refused in e-stop")
    n0 = arm.n()
    wait_until(lambda: arm.n() > n0 + 200, 10.0, what="commands while held")
    assert np.allclose(arm.commands()[1][n0:], held, atol=0), "moved while the e-stop was engaged"
    arm.estop_pub.publish(Bool(data=False))
    wait_until(lambda: arm.last_status().get("state") == "holding", 5.0, what="holding after release")
    arm.send_chunk([0.8], [home])
    wait_until(lambda: np.allclose(arm.last_q(), home, atol=1e-6), 15.0, what="moving again after release")


def test_resync_on_a_measured_jump_and_hold_while_the_arm_reports_an_error(ros_context, spin, make_arm):
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import String

    arm = make_arm()
    diags: list = []
    arm.node.create_subscription(DiagnosticArray, C.TOPIC_DIAGNOSTICS, diags.append, 10)
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    err_pub = arm.node.create_publisher(String, C.TOPIC_ARM_ERROR, latched)
    ctrl = spin(make_controller(ros_context, watchdog_timeout=10.0))
    spin(arm.node)
    wait_active(arm, ctrl)
    wait_until(
        lambda: any(st.name.startswith(C.NODE_CONTROLLER) for d in diags for st in d.status), 5.0, what="diagnostics"
    )
    # the robot restarted elsewhere: the command follows the measured pose, at rest, without a jump in motion
    arm.set("loopback", False)
    moved = np.array(C.Q_HOME) + np.array([0.4, 0, 0, 0, 0, 0, 0])
    arm.set("q", moved)
    wait_until(lambda: np.allclose(arm.last_q(), moved, atol=1e-9), 15.0, what="resync to measured")
    wait_until(lambda: arm.last_status().get("stats", {}).get("resyncs", 0) >= 1, 5.0, what="resync in status")
    assert np.all(arm.last_dq() == 0)
    # the arm reports an error: chunks are refused and the command follows the measured pose
    err_pub.publish(String(data="joint_motion_generator_velocity_discontinuity: test"))
    wait_until(lambda: "velocity_discontinuity" in arm.last_status().get("arm_error", ""), 5.0, what="arm error status")
    arm.send_chunk([0.5], [np.array(C.Q_HOME)])
    wait_until(
        lambda: "arm reports an error" in arm.last_status().get("last_rejection", ""),
        5.0,
        what="chunk refused during the arm error",
    )
    drift = moved + 0.01  # small drift under the error: below the resync tolerance, still followed
    arm.set("q", drift)
    wait_until(lambda: np.allclose(arm.last_q(), drift, atol=1e-9), 5.0, what="following the measured pose")
    wait_until(
        lambda: any(st.level == DiagnosticStatus.ERROR for d in diags[-3:] for st in d.status),
        5.0,
        what="an ERROR diagnostic",
    )
    err_pub.publish(String(data=""))
    wait_until(lambda: arm.last_status().get("arm_error", "x") == "", 5.0, what="error cleared")
    arm.set("loopback", True)  # the arm follows its commands again
    arm.send_chunk([0.5], [np.array(C.Q_HOME)])
    wait_until(lambda: np.allclose(arm.last_q(), C.Q_HOME, atol=1e-6), 10.0, what="moving after the error")


def test_an_impossible_joint_state_after_a_gap_is_never_commanded(ros_context, spin, make_arm):
    """The arm state is lost (the stream pauses); the next states read 100 rad on joint 1 (a sensor fault or a
    malformed message): the stream stays paused instead of restarting there, and resumes on a real state."""
    import time

    arm = make_arm()
    ctrl = spin(make_controller(ros_context, watchdog_timeout=10.0, state_timeout=0.3))
    spin(arm.node)
    wait_active(arm, ctrl)
    arm.set("loopback", False)
    arm.set("publish_states", False)
    wait_until(lambda: ctrl._state_lost, 5.0, what="the stream paused without an arm state")
    absurd = np.array(C.Q_HOME)
    absurd[0] = 100.0
    arm.set("q", absurd)
    arm.set("publish_states", True)
    time.sleep(1.0)
    assert ctrl._state_lost, "an impossible joint state restarted the stream"
    arm.set("q", C.Q_HOME)
    wait_until(lambda: not ctrl._state_lost, 5.0, what="the stream back on a real state")
    n0 = arm.n()
    wait_until(lambda: arm.n() > n0 + 100, 10.0, what="commands after the real state")
    _, P, _ = arm.commands()
    assert np.all(P >= np.array(C.Q_MIN) - 1e-9) and np.all(P <= np.array(C.Q_MAX) + 1e-9), "commanded off limits"


def test_activation_is_refused_while_the_arm_state_is_unknown(ros_context):
    from rclpy.lifecycle import TransitionCallbackReturn

    ctrl = make_controller(ros_context, autostart=False, outside_workspace="truncate")
    try:
        assert ctrl.trigger_configure() == TransitionCallbackReturn.SUCCESS
        assert ctrl.trigger_activate() == TransitionCallbackReturn.FAILURE
        assert ctrl.lifecycle_state == "inactive" and "no joint state" in ctrl.status_dict()["last_rejection"]
        # the outside_workspace parameter reached the configured validator
        below = [0.0, 1.7, 0.0, -0.2, 0.0, 1.0, 0.0, 0.03]
        v = ctrl._validator.validate(list(C.CHUNK_JOINTS), [0.1, 0.2], [list(C.Q_HOME) + [0.02], below])
        assert v.ok and v.truncated == 1 and "below the table" in v.reason
    finally:
        ctrl.destroy_node()


def test_bad_parameters_fail_at_construction_with_the_value(ros_context):
    with pytest.raises(ValueError, match="'sometimes'"):
        make_controller(ros_context, out_of_limits="sometimes")
    with pytest.raises(ValueError, match="'maybe'"):
        make_controller(ros_context, outside_workspace="maybe")


def test_without_autostart_an_external_lifecycle_manager_activates_it(ros_context, spin, make_arm):
    import time

    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState, GetState

    arm = make_arm()
    ctrl = spin(make_controller(ros_context, autostart=False))
    spin(arm.node)
    wait_until(lambda: ctrl._q_meas is not None, 10.0, what="joint states at the controller")
    time.sleep(0.3)
    assert arm.n() == 0 and ctrl.lifecycle_state == "unconfigured"
    change = arm.node.create_client(ChangeState, f"/{C.NODE_CONTROLLER}/change_state")
    get = arm.node.create_client(GetState, f"/{C.NODE_CONTROLLER}/get_state")
    assert change.wait_for_service(timeout_sec=30.0)
    for tid in (Transition.TRANSITION_CONFIGURE, Transition.TRANSITION_ACTIVATE):
        fut = change.call_async(ChangeState.Request(transition=Transition(id=tid)))
        wait_until(fut.done, 10.0, what=f"transition {tid}")
        assert fut.result().success
    fut = get.call_async(GetState.Request())
    wait_until(fut.done, 10.0, what="get_state")
    assert fut.result().current_state.label == "active"
    wait_until(lambda: arm.n() > 100, 10.0, what="commands after external activation")


def test_cartesian_target_through_ik_and_unreachable_target_refused(ros_context, spin, make_arm):
    import pinocchio as pin
    from geometry_msgs.msg import PoseStamped

    from vivla_ros.core.kinematics import PandaKinematics

    arm = make_arm()
    ctrl = spin(make_controller(ros_context, watchdog_timeout=10.0))
    spin(arm.node)
    wait_active(arm, ctrl)
    kin = PandaKinematics()
    goal = kin.fk(np.array(C.Q_HOME) + np.array([0.2, 0.15, -0.1, 0.2, 0.1, -0.1, 0.3]))

    def pose(T, frame=C.BASE_FRAME):
        msg = PoseStamped()
        msg.header.frame_id = frame
        q = pin.Quaternion(T.rotation)
        msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = map(float, T.translation)
        msg.pose.orientation.x, msg.pose.orientation.y, msg.pose.orientation.z, msg.pose.orientation.w = (
            float(q.x),
            float(q.y),
            float(q.z),
            float(q.w),
        )
        return msg

    arm.pose_pub.publish(pose(goal))

    def reached():
        T = kin.fk(arm.last_q())
        return (
            np.linalg.norm(T.translation - goal.translation) < 1e-3
            and np.linalg.norm(pin.log3(T.rotation.T @ goal.rotation)) < 0.01
        )

    wait_until(reached, 15.0, what="the commanded TCP at the target pose")
    far = pin.SE3(goal.rotation, np.array([2.0, 0.0, 0.4]))
    arm.pose_pub.publish(pose(far))
    wait_until(
        lambda: (
            "target" in arm.last_status().get("last_rejection", "")
            and "outside the workspace" in arm.last_status().get("last_rejection", "")
        ),
        5.0,
        what="far target refused",
    )
    arm.pose_pub.publish(pose(goal, frame="camera_link"))
    wait_until(lambda: "camera_link" in arm.last_status().get("last_rejection", ""), 5.0, what="frame refused")
    assert ctrl.lifecycle_state == "active"


def test_end_to_end_with_the_sim_node_chunk_executed_without_limit_trip(ros_context, spin, make_arm):
    pytest.importorskip("mujoco")
    from rclpy.parameter import Parameter
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String

    from sim_bridge.node import SimNode

    # lockstep: the sim advances one 1 ms step per command; the controller runs on the sim's /clock and streams
    # at most sim_lead_time ahead of it, so every command is consumed in order whatever the machine's load
    sim = spin(
        SimNode(
            context=ros_context,
            parameter_overrides=[Parameter("camera_rate", value=0.0), Parameter("lockstep", value=True)],
        )
    )
    arm = make_arm(loopback=False, publish_states=False)  # the sim is the arm here
    measured: list[np.ndarray] = []
    errors: list[str] = []
    arm.node.create_subscription(
        JointState, C.TOPIC_JOINT_STATES, lambda m: measured.append(np.array(m.position[:7])), 50
    )
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    arm.node.create_subscription(String, C.TOPIC_ARM_ERROR, lambda m: errors.append(m.data), latched)
    ctrl = spin(make_controller(ros_context, watchdog_timeout=10.0, use_sim_time=True))
    spin(arm.node)
    wait_active(arm, ctrl, timeout=30.0)
    start = measured[-1].copy()
    target = start + np.array([0.4, 0.3, -0.3, 0.4, 0.3, -0.3, 0.5])
    pts = [start + (target - start) * f for f in (0.2, 0.4, 0.6, 0.8, 1.0)]
    arm.send_chunk([0.3, 0.6, 0.9, 1.2, 1.5], pts)
    wait_until(
        lambda: np.max(np.abs(measured[-1] - target)) < 0.02, 40.0, what="the simulated arm reaching the chunk's target"
    )
    assert sim.sim.error is None, f"sim limit check tripped: {sim.sim.error}"
    assert errors and all(e == "" for e in errors), f"arm error published: {[e for e in errors if e]}"
    assert arm.last_status().get("arm_error", "") == ""
    # the commands the sim consumed were continuous
    T, P, _ = arm.commands()
    assert_stream_within_limits(P, scale=0.5, T=T)
