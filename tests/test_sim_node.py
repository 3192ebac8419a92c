"""The sim node over real rclpy/DDS: commands move the arm, images, reset, error state, bad input."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import qos_profile_sensor_data
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import CameraInfo, Image, JointState
from std_msgs.msg import Bool, Float64, String
from std_srvs.srv import Trigger

from sim_bridge.node import COMMAND_QOS, LATCHED_QOS, SERVICE_SIM_CLEAR_ERROR, SimNode
from sim_bridge.tasks import sample_layout
from vivla_ros import constants as C
from vivla_ros.testing import wait_until

Q_HOME = np.array(C.Q_HOME)


class Probe:
    """A helper node recording the sim's outputs."""

    def __init__(self, context, executor):
        self.node = Node("probe", context=context)
        self.latest: dict[str, object] = {}
        self.counts: dict[str, int] = {}
        self.errors: list[str] = []
        self._clients: dict = {}
        self._lock = threading.Lock()
        self._sub(JointState, C.TOPIC_JOINT_STATES, 10, "js")
        self._sub(Image, C.TOPIC_AGENTVIEW_IMAGE, qos_profile_sensor_data, "agentview")
        self._sub(Image, C.TOPIC_WRIST_IMAGE, qos_profile_sensor_data, "wrist")
        self._sub(CameraInfo, C.TOPIC_AGENTVIEW_INFO, qos_profile_sensor_data, "agentview_info")
        self._sub(Clock, C.TOPIC_CLOCK, qos_profile_sensor_data, "clock")
        self._sub(Bool, C.TOPIC_TASK_SUCCESS, LATCHED_QOS, "success")
        self.node.create_subscription(String, C.TOPIC_ARM_ERROR, self._on_error, LATCHED_QOS)
        self.cmd = self.node.create_publisher(JointState, C.TOPIC_JOINT_COMMAND, COMMAND_QOS)
        self.grip = self.node.create_publisher(Float64, C.TOPIC_GRIPPER_COMMAND, 10)
        executor.add_node(self.node)

    def _sub(self, msg_type, topic, qos, key):
        def cb(msg):
            with self._lock:
                self.latest[key] = msg
                self.counts[key] = self.counts.get(key, 0) + 1

        self.node.create_subscription(msg_type, topic, cb, qos)

    def _on_error(self, msg):
        with self._lock:
            self.errors.append(msg.data)
            self.latest["error"] = msg.data

    def q(self) -> np.ndarray:
        return np.array(self.latest["js"].position)

    def send(self, q, dq=None, names=C.ARM_JOINTS, stamp_ns=None):
        msg = JointState(name=list(names), position=[float(x) for x in q])
        if stamp_ns is not None:
            msg.header.stamp.sec, msg.header.stamp.nanosec = stamp_ns // 1_000_000_000, stamp_ns % 1_000_000_000
        if dq is not None:
            msg.velocity = [float(x) for x in dq]
        self.cmd.publish(msg)

    def call(self, name, timeout_s=10.0):
        # clients are kept (destroying one while the executor spins on another thread races in rclpy)
        client = self._clients.get(name) or self._clients.setdefault(name, self.node.create_client(Trigger, name))
        assert client.wait_for_service(timeout_sec=timeout_s), name
        done = threading.Event()
        fut = client.call_async(Trigger.Request())
        fut.add_done_callback(lambda _f: done.set())
        assert done.wait(timeout_s), f"{name} did not answer"
        return fut.result()


def min_jerk(q0, q1, n_steps):
    T = n_steps * C.CONTROL_PERIOD_S
    for k in range(1, n_steps + 1):
        s = k / n_steps
        yield q0 + (q1 - q0) * (10 * s**3 - 15 * s**4 + 6 * s**5), (q1 - q0) * (30 * s**2 - 60 * s**3 + 30 * s**4) / T


def make_sim(context, executor, **params):
    defaults = {"image_width": 64, "image_height": 48, "camera_rate": 20.0}
    defaults.update(params)
    node = SimNode(context=context, parameter_overrides=[Parameter(k, value=v) for k, v in defaults.items()])
    executor.add_node(node)
    return node


@pytest.fixture
def sim_and_probe(ros_context, executor):
    created = []

    def factory(**params):
        node = make_sim(ros_context, executor, **params)
        probe = Probe(ros_context, executor)
        created.extend([node, probe.node])
        wait_until(
            lambda: "js" in probe.latest and "error" in probe.latest, 20.0, what="first joint state and error status"
        )
        return node, probe

    yield factory
    executor.shutdown(timeout_sec=2.0)  # stop spinning before the nodes go away
    for n in created:
        n.destroy_node()


def test_joint_command_moves_measured_joints_toward_it(sim_and_probe):
    node, probe = sim_and_probe()
    goal = Q_HOME + np.array([0.3, 0.2, -0.2, 0.25, 0.0, -0.2, 0.3])
    for q, dq in min_jerk(Q_HOME, goal, 1000):  # one command per 1 ms cycle, as a 1 kHz controller would
        probe.send(q, dq)
        time.sleep(0.0008)
    wait_until(lambda: np.abs(probe.q()[:7] - goal).max() < 5e-3, 20.0, what="arm to reach the commanded pose")
    assert probe.latest["error"] == "" and node.sim.error is None
    js = probe.latest["js"]
    assert list(js.name) == list(C.ALL_JOINTS) and len(js.velocity) == 9 and len(js.effort) == 9
    # the gripper follows a width command
    probe.grip.publish(Float64(data=0.03))
    wait_until(lambda: abs(probe.q()[7] + probe.q()[8] - 0.03) < 2e-3, 20.0, what="gripper width 0.03")


def test_images_camera_info_clock_and_rates(sim_and_probe):
    node, probe = sim_and_probe()
    wait_until(
        lambda: {"agentview", "wrist", "agentview_info", "clock", "success"} <= set(probe.latest),
        20.0,
        what="images, camera_info, clock and success",
    )
    for cam in ("agentview", "wrist"):
        img = probe.latest[cam]
        assert (img.width, img.height, img.encoding, img.step) == (64, 48, "rgb8", 64 * 3)
        pixels = np.frombuffer(bytes(img.data), dtype=np.uint8).reshape(48, 64, 3)
        assert pixels.std() > 1.0
    info = probe.latest["agentview_info"]
    assert (info.width, info.height) == (64, 48) and info.k[0] > 0 and info.k[8] == 1.0
    assert probe.latest["success"].data is False
    # joint states at >= 100 Hz of sim time: count over one second of sim time
    t0, n0 = node.sim.time, probe.counts["js"]
    wait_until(lambda: node.sim.time - t0 > 1.0, 20.0, what="one second of sim time")
    rate = (probe.counts["js"] - n0) / (node.sim.time - t0)
    assert rate >= 100.0, rate


def test_jump_command_triggers_error_state_and_clear_and_reset(sim_and_probe):
    node, probe = sim_and_probe()
    traj = list(min_jerk(Q_HOME, Q_HOME + 0.1, 300))
    for q, dq in traj[:100]:
        probe.send(q, dq)
        time.sleep(0.0008)
    wait_until(lambda: node.sim.queued_commands == 0 and len(node._commands) == 0, 10.0, what="stream consumed")
    probe.send(traj[100][0] + 0.2, traj[100][1])  # 0.2 rad jump in one cycle
    wait_until(
        lambda: "discontinuity" in str(probe.latest.get("error")) or "velocity" in str(probe.latest.get("error")),
        10.0,
        what="arm error published",
    )
    held = probe.q()[:7].copy()
    for q, dq in traj[101:]:  # ignored while in error
        probe.send(q, dq)
    wait_until(lambda: node.commands_received >= len(traj), 20.0, what="all commands delivered")
    time.sleep(0.3)
    assert np.abs(probe.q()[:7] - held).max() < 0.02 and node.sim.error
    r = probe.call(SERVICE_SIM_CLEAR_ERROR)
    assert r.success, r.message
    wait_until(lambda: probe.latest["error"] == "", 10.0, what="error cleared")
    # a far first command of a new stream is refused (start pose), then reset clears it and homes the arm
    probe.send(Q_HOME + 0.5)
    wait_until(lambda: "start_pose_invalid" in probe.latest["error"], 10.0, what="start pose error")
    r = probe.call(C.SERVICE_SIM_RESET)
    assert r.success, r.message
    wait_until(
        lambda: probe.latest["error"] == "" and np.abs(probe.q()[:7] - Q_HOME).max() < 1e-3,
        10.0,
        what="reset to home without error",
    )


def test_gaps_in_the_command_stamps_are_counted(sim_and_probe):
    """Commands missing from a stamped 1 kHz stream (lost on the way, or skipped by a stalled controller) are
    counted and logged: a lost command is what makes the arm see a velocity jump."""
    node, probe = sim_and_probe()
    t0 = 5_000_000_000
    stamps = [t0 + k * 1_000_000 for k in (0, 1, 2, 3, 7, 8, 9, 12)]  # 3 + 2 cycles missing, in 2 gaps
    for ns in stamps:
        probe.send(Q_HOME, np.zeros(7), stamp_ns=ns)
        time.sleep(0.001)
    wait_until(lambda: node.commands_received >= len(stamps), 10.0, what="commands delivered")
    assert (node._stamp_gaps, node._stamp_gap_missing) == (2, 5)
    # the same counters on /diagnostics, once a second
    got = []
    probe.node.create_subscription(
        DiagnosticArray,
        C.TOPIC_DIAGNOSTICS,
        lambda m: got.extend(s for s in m.status if s.hardware_id == "vivla_sim"),
        10,
    )
    wait_until(lambda: got, 5.0, what="the sim's diagnostics")
    values = {kv.key: kv.value for kv in got[-1].values}
    assert (values["stamp_gaps"], values["missing_cycles"]) == ("2", "5"), values
    assert int(values["commands_received"]) == len(stamps) and values["queue_overflows"] == "0", values
    assert got[-1].level == DiagnosticStatus.OK and got[-1].message == "keeping up", got[-1]


def test_a_backlog_of_holds_is_skipped_and_a_backlog_of_motion_is_caught_up(sim_and_probe):
    """A real-time sim whose commands pile up (a burst, a stream it fell behind of while the CPU was short) must
    not execute them seconds late, nor let them overflow (a lost command is a jump): queued commands that hold the
    arm still are skipped at once, a queued motion is executed in full (without sleeping), without error."""
    node, probe = sim_and_probe(real_time_factor=1.0, camera_rate=0.0)
    q0 = probe.q()[:7].copy()
    t0 = time.time_ns()
    n_hold = 1500  # 1.5 s of holding, sent as one burst
    for k in range(n_hold):
        probe.send(q0, np.zeros(7), stamp_ns=t0 + k * 1_000_000)
    wait_until(lambda: node.commands_received >= n_hold and not node._commands, 10.0, what="the hold burst taken")
    assert node.held_commands_skipped >= n_hold - 100, node.held_commands_skipped
    skipped = node.held_commands_skipped
    goal = q0 + np.array([0.05, 0.04, -0.04, 0.05, 0.0, -0.04, 0.05])
    motion = list(min_jerk(q0, goal, 800))
    t1 = t0 + n_hold * 1_000_000
    for k, (q, dq) in enumerate(motion):  # 0.8 s of motion as one burst
        probe.send(q, dq, stamp_ns=t1 + k * 1_000_000)
    wait_until(
        lambda: node.commands_received >= n_hold + len(motion) and not node._commands,
        10.0,
        what="the motion burst consumed",
    )
    wait_until(lambda: np.abs(probe.q()[:7] - goal).max() < 5e-3, 10.0, what="arm at the end of the motion")
    assert node.sim.error is None and probe.latest["error"] == "", probe.latest["error"]
    assert node.held_commands_skipped == skipped  # no command of the motion was skipped


def test_reset_restores_layout_for_seed_parameter(sim_and_probe):
    node, probe = sim_and_probe(task="push_red_to_green", seed=1)
    assert node.sim.layout == sample_layout("push_red_to_green", 1)
    res = node.set_parameters([Parameter("seed", value=7)])
    assert res[0].successful
    bad = node.set_parameters([Parameter("task", value="no_such_task")])
    assert not bad[0].successful and "no_such_task" in bad[0].reason
    r = probe.call(C.SERVICE_SIM_RESET)
    assert r.success and "seed=7" in r.message
    layout = sample_layout("push_red_to_green", 7)
    assert node.sim.layout == layout
    got = node.sim.state().objects["red_cube"][0]
    assert np.allclose(got[:2], layout.get("red_cube").position[:2], atol=1e-3)


def test_malformed_commands_are_ignored_and_node_keeps_running(sim_and_probe):
    node, probe = sim_and_probe()
    probe.send(Q_HOME, names=[f"joint{i}" for i in range(7)])  # unknown names
    probe.send(Q_HOME[:6], names=C.ARM_JOINTS[:6])  # missing joint
    probe.send([float("nan")] * 7)  # NaN
    msg = JointState(name=list(C.ARM_JOINTS), position=list(Q_HOME), velocity=[0.0] * 3)  # wrong velocity length
    probe.cmd.publish(msg)
    probe.grip.publish(Float64(data=float("inf")))
    wait_until(lambda: node.commands_rejected >= 5, 10.0, what="5 rejected commands")
    n = probe.counts["js"]
    wait_until(lambda: probe.counts["js"] > n + 10, 10.0, what="joint states still flowing")
    assert node.sim.error is None and probe.latest["error"] == ""
    assert np.abs(probe.q()[:7] - Q_HOME).max() < 1e-3
    # joint order in a command does not matter: names are matched
    rev = list(reversed(C.ARM_JOINTS))
    probe.send(list(reversed(Q_HOME.tolist())), names=rev)
    time.sleep(0.2)
    assert node.sim.error is None


def test_lockstep_advances_one_step_per_command(sim_and_probe):
    node, probe = sim_and_probe(lockstep=True, camera_rate=0.0)
    t0 = node.sim.time
    time.sleep(0.3)
    assert node.sim.time == t0  # no commands, no time
    n = 250
    for q, dq in min_jerk(Q_HOME, Q_HOME + 0.05, n):
        probe.send(q, dq)
    wait_until(lambda: abs(node.sim.time - t0 - n * C.SIM_TIMESTEP_S) < 1e-9, 10.0, what=f"{n} lockstep steps")
    time.sleep(0.2)
    assert abs(node.sim.time - t0 - n * C.SIM_TIMESTEP_S) < 1e-9 and node.sim.error is None


def test_lockstep_runs_are_deterministic_for_a_seed(ros_context, executor):
    """Same seed, same command stream over DDS in lockstep: bit-identical physics."""
    probe = Probe(ros_context, executor)
    finals = []
    try:
        for _ in range(2):
            node = make_sim(ros_context, executor, lockstep=True, camera_rate=0.0, task="push_red_to_green", seed=4)
            wait_until(lambda: probe.cmd.get_subscription_count() > 0, 10.0, what="command subscription matched")
            n0 = node.commands_received
            traj = list(min_jerk(Q_HOME, Q_HOME + np.array([0.3, 0.3, 0.0, -0.3, 0.0, 0.3, 0.0]), 300))
            for q, dq in traj:
                probe.send(q, dq)
            wait_until(
                lambda: node.commands_received - n0 == len(traj) and abs(node.sim.time - len(traj) * 1e-3) < 1e-9,
                20.0,
                what="all lockstep commands consumed",
            )
            time.sleep(0.1)
            finals.append(node.sim.data.qpos.copy())
            executor.remove_node(node)
            node.destroy_node()
            wait_until(lambda: probe.cmd.get_subscription_count() == 0, 10.0, what="old subscription gone")
    finally:
        executor.remove_node(probe.node)
    assert np.array_equal(finals[0], finals[1])


def test_reset_to_another_task_rebuilds_the_scene_and_cameras_keep_flowing(sim_and_probe):
    node, probe = sim_and_probe(task="touch_red", camera_rate=20.0)
    wait_until(lambda: "agentview" in probe.latest, 20.0, what="first image")
    assert node.set_parameters([Parameter("task", value="pick_red_place_on_blue")])[0].successful
    r = probe.call(C.SERVICE_SIM_RESET)
    assert r.success and "pick_red_place_on_blue" in r.message
    assert node.sim.task.name == "pick_red_place_on_blue"
    n = probe.counts["agentview"]
    wait_until(lambda: probe.counts["agentview"] > n + 3, 20.0, what="images after the scene rebuild")
    assert probe.latest["error"] == ""
