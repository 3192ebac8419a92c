"""Launch-free bring-up: the sim node in this process and as a child process, up and cleanly down."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from vivla_ros import constants as C
from vivla_ros.bringup import REPO_ROOT, NodeSpec, Stack, _param_arg

SIM_PARAMS = {"camera_rate": 5.0, "image_width": 32, "image_height": 32, "task": "touch_blue", "seed": 3}


@pytest.mark.parametrize("mode", ["thread", "process"])
def test_stack_starts_sim_sees_joint_states_and_shuts_down(mode):
    stack = Stack([NodeSpec("sim", params=SIM_PARAMS)], mode=mode, timeout_s=60.0)
    with stack:
        assert stack.node.count_publishers(C.TOPIC_JOINT_STATES) >= 1
        msg = stack.wait_for_message(C.TOPIC_JOINT_STATES, JointState, timeout_s=20.0)
        assert list(msg.name) == list(C.ALL_JOINTS)
        r = stack.call(Trigger, C.SERVICE_SIM_RESET, timeout_s=20.0)
        assert r.success and "task=touch_blue seed=3" in r.message  # the parameters reached the node
        if mode == "thread":
            assert stack.get("sim").sim.task.name == "touch_blue"
        else:
            assert stack.processes["sim"].poll() is None
    if mode == "process":
        assert stack.returncodes() == {"sim": 0}, stack.log_tail("sim")  # exited on SIGINT, not killed
    else:
        assert stack.nodes == {} and not stack.context.ok()
    stack.stop()  # idempotent


def test_child_that_fails_to_start_is_reported_with_its_log():
    stack = Stack([NodeSpec("sim", params={"task": "no_such_task"})], mode="process", timeout_s=60.0)
    with pytest.raises(RuntimeError, match="no_such_task"):
        stack.start()
    assert all(code is not None for code in stack.returncodes().values())


def test_node_spec_validation_and_param_formatting():
    with pytest.raises(ValueError, match="kind"):
        NodeSpec("teleporter")
    with pytest.raises(ValueError, match="params"):
        NodeSpec("sim", params={"bad": {"nested": 1}})
    with pytest.raises(ValueError, match="unique"):
        Stack([NodeSpec("sim"), NodeSpec("sim")])
    assert _param_arg("task", "touch_red") == 'task:="touch_red"'
    assert _param_arg("seed", 3) == "seed:=3"
    assert _param_arg("real_time_factor", 2.0) == "real_time_factor:=2.0"
    assert _param_arg("lockstep", True) == "lockstep:=true"
    assert NodeSpec("sim").resolve().__name__ == "SimNode"


def test_container_runs_two_nodes_in_one_process_with_a_params_file_and_exits_on_sigint():
    """Composition: sim + controller in one child process, each with its own section of the params file."""
    from std_msgs.msg import String

    from vivla_ros.nodes.controller_node import STATUS_QOS

    specs = [NodeSpec("sim", params=SIM_PARAMS), NodeSpec("controller", params={"status_rate": 20.0})]
    stack = Stack(specs, mode="process", timeout_s=90.0, compose=("sim", "controller"))
    with stack:
        assert set(stack.processes) == {"container"}  # one child for both
        r = stack.call(Trigger, C.SERVICE_SIM_RESET, timeout_s=20.0)
        assert r.success and "task=touch_blue seed=3" in r.message  # the sim's own section reached it
        status = stack.wait_for_message(
            C.TOPIC_CONTROLLER_STATUS,
            String,
            timeout_s=30.0,
            qos=STATUS_QOS,
            predicate=lambda m: '"lifecycle": "active"' in m.data,
        )
        assert "active" in status.data  # the controller streams to the composed sim
        assert stack.processes["container"].poll() is None
        params = (stack._log_dir() / "container_params.yaml").read_text()
        assert '"vivla_sim"' in params and '"vivla_controller"' in params
    assert stack.returncodes() == {"container": 0}, stack.log_tail("container")


def test_container_node_list_and_compose_validation():
    from vivla_ros.bringup import container_params_yaml, parse_container_nodes

    specs = parse_container_nodes("sim, ingest=my_ingest ,policy")
    assert [(s.kind, s.name) for s in specs] == [("sim", None), ("ingest", "my_ingest"), ("policy", None)]
    for bad, why in (("", "at least one"), ("sim,sim", "distinct"), ("sim,teleporter", "kind")):
        with pytest.raises(ValueError, match=why):
            parse_container_nodes(bad)
    with pytest.raises(ValueError, match="process"):
        Stack([NodeSpec("sim")], mode="thread", compose=("sim",))
    with pytest.raises(ValueError, match="not among"):
        Stack([NodeSpec("sim")], mode="process", compose=("policy",))
    import json

    doc = json.loads(
        container_params_yaml(
            [
                NodeSpec("sim", params={"seed": 3, "task": "touch_red"}),
                NodeSpec("ingest", name="my_ingest", params={"fps": 10.0}),
            ]
        )
    )
    assert doc == {
        "vivla_sim": {"ros__parameters": {"seed": 3, "task": "touch_red"}},
        "my_ingest": {"ros__parameters": {"fps": 10.0}},
    }


def test_vivla_node_container_refuses_a_bad_node_list(capsys):
    from vivla_ros.cli import main

    assert main(["node", "container", "sim,teleporter"]) == 2
    assert "teleporter" in capsys.readouterr().err


def test_sim_reset_with_the_controller_streaming_restarts_at_the_reset_pose_without_an_arm_error():
    """/sim/reset while the arm is away from home (lockstep, sim time): the commands still queued from before the
    reset never reach the reset arm, and the controller restarts its stream at rest from the reset pose."""
    import time

    import numpy as np
    from geometry_msgs.msg import PoseStamped
    from rclpy.qos import qos_profile_sensor_data
    from std_msgs.msg import String

    from sim_bridge.node import LATCHED_QOS

    specs = [
        NodeSpec("sim", params={**SIM_PARAMS, "lockstep": True, "camera_rate": 0.0}),
        NodeSpec("controller", params={"use_sim_time": True}),
    ]
    with Stack(specs, mode="process", timeout_s=90.0, num_threads=1) as stack:
        errors: list[str] = []
        stack.node.create_subscription(
            String, C.TOPIC_ARM_ERROR, lambda m: m.data and errors.append(m.data), LATCHED_QOS
        )
        target = stack.node.create_publisher(PoseStamped, C.TOPIC_TARGET_POSE, 10)
        home = np.array(C.Q_HOME)

        def q_now():
            msg = stack.wait_for_message(C.TOPIC_JOINT_STATES, JointState, timeout_s=20.0, qos=qos_profile_sensor_data)
            return np.array(msg.position[:7])

        pose = PoseStamped()
        pose.header.frame_id = C.BASE_FRAME
        pose.pose.position.x, pose.pose.position.y, pose.pose.position.z = 0.45, 0.25, 0.35
        pose.pose.orientation.x, pose.pose.orientation.w = 1.0, 0.0  # fingers down
        deadline = time.monotonic() + 60.0
        while np.abs(q_now() - home).max() < 0.2:  # move the arm well away from the reset pose
            assert time.monotonic() < deadline, "the arm never moved to the target pose"
            target.publish(pose)
            time.sleep(0.5)
        assert not errors, errors
        r = stack.call(Trigger, C.SERVICE_SIM_RESET, timeout_s=20.0)
        assert r.success, r.message
        deadline = time.monotonic() + 30.0
        while np.abs(q_now() - home).max() > 0.02:
            assert time.monotonic() < deadline, "the arm did not come back to the reset pose"
            time.sleep(0.2)
        t_reset = stack.wait_for_message(
            C.TOPIC_JOINT_STATES, JointState, timeout_s=20.0, qos=qos_profile_sensor_data
        ).header.stamp
        deadline = time.monotonic() + 30.0  # the stream runs again: sim time advances past 1 s after the reset
        while True:
            st = stack.wait_for_message(
                C.TOPIC_JOINT_STATES, JointState, timeout_s=20.0, qos=qos_profile_sensor_data
            ).header.stamp
            if st.sec + 1e-9 * st.nanosec > t_reset.sec + 1e-9 * t_reset.nanosec + 1.0:
                break
            assert time.monotonic() < deadline, "the command stream did not resume after the reset"
            time.sleep(0.1)
        time.sleep(0.5)
        assert not errors, f"the reset arm refused the controller's stream: {errors}"


@pytest.mark.parametrize("before_ms", [1500, 400])
def test_a_reset_sim_drops_commands_stamped_on_the_timeline_before_the_reset(before_ms):
    """Lockstep sim fed by this test: after /sim/reset, a late command of the old stream (stamped on the old
    timeline, far from the reset pose) is dropped, not taken as the first of a new motion; the new stream runs.
    ``before_ms``: how long the old stream ran (a short one, under 1 s, once reached the reset arm)."""
    import time

    import numpy as np
    from rclpy.qos import qos_profile_sensor_data
    from std_msgs.msg import String

    from sim_bridge.node import COMMAND_QOS, LATCHED_QOS

    with Stack(
        [NodeSpec("sim", params={**SIM_PARAMS, "lockstep": True, "camera_rate": 0.0})],
        mode="process",
        timeout_s=60.0,
        num_threads=1,
    ) as stack:
        errors: list[str] = []
        stack.node.create_subscription(
            String, C.TOPIC_ARM_ERROR, lambda m: m.data and errors.append(m.data), LATCHED_QOS
        )
        pub = stack.node.create_publisher(JointState, C.TOPIC_JOINT_COMMAND, COMMAND_QOS)
        deadline = time.monotonic() + 10.0
        while pub.get_subscription_count() == 0:
            assert time.monotonic() < deadline
            time.sleep(0.05)

        def send(q, t_ms: int) -> None:
            msg = JointState(name=list(C.ARM_JOINTS), position=[float(x) for x in q])
            msg.header.stamp.sec, msg.header.stamp.nanosec = t_ms // 1000, (t_ms % 1000) * 1_000_000
            pub.publish(msg)

        def sim_time() -> float:
            st = stack.wait_for_message(
                C.TOPIC_JOINT_STATES, JointState, timeout_s=10.0, qos=qos_profile_sensor_data
            ).header.stamp
            return st.sec + 1e-9 * st.nanosec

        home = np.array(C.Q_HOME)
        for t in range(1, before_ms + 1):  # a stream on the sim's clock, holding home
            send(home, t)
            if t % 100 == 0:
                time.sleep(0.05)
        deadline = time.monotonic() + 30.0
        while sim_time() < before_ms * 1e-3 - 0.05:
            assert time.monotonic() < deadline, "the sim did not take the stream"
            time.sleep(0.1)
        r = stack.call(Trigger, C.SERVICE_SIM_RESET, timeout_s=20.0)
        assert r.success, r.message
        away = home + np.r_[0.3, np.zeros(6)]
        for t in range(before_ms + 1, before_ms + 6):  # late commands of the old stream, far from the reset pose
            send(away, t)
        time.sleep(0.5)
        for t in range(1, 301):  # the new stream, stamped on the new timeline, from the reset pose
            send(home, t)
        deadline = time.monotonic() + 20.0
        while sim_time() < 0.25:
            assert time.monotonic() < deadline, "the new stream was not taken"
            time.sleep(0.1)
        time.sleep(0.3)
        assert not errors, errors
        assert "dropped 5 commands of the stream before the reset" in stack.log_tail("sim")


# ------------------------------------------------------------------------------------------ DDS profile
_LATCHED_WRITER = (
    "import rclpy; from std_msgs.msg import String; from vivla_ros.qos import LATCHED_QOS; rclpy.init(); "
    "n = rclpy.create_node('vivla_profile_probe'); p = n.create_publisher(String, '/vivla_probe', LATCHED_QOS); "
    "p.publish(String(data='x')); n.destroy_node(); rclpy.shutdown(); print('ok')"
)


def _probe(profile: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "FASTRTPS_DEFAULT_PROFILES_FILE": profile}
    return subprocess.run(
        [sys.executable, "-c", _LATCHED_WRITER],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,  # Fast DDS logs to stdout
        text=True,
        timeout=60,
        cwd=REPO_ROOT,
    )


def test_the_shipped_dds_profile_loads_cleanly_and_a_broken_one_is_reported(tmp_path):
    """Fast DDS parses the stack's profile without a word (a profile it cannot parse makes it log XMLPARSER errors,
    which the same probe sees), and ``use_profiles`` keeps a profile the caller chose."""
    from vivla_ros.dds import PROFILES_ENV, PROFILES_FILE, use_profiles

    good = _probe(str(PROFILES_FILE))
    assert good.returncode == 0 and good.stdout.strip() == "ok", good.stdout
    broken = tmp_path / "broken.xml"
    broken.write_text(PROFILES_FILE.read_text().replace("<nanosec>", "<nanosecs>", 1))
    bad = _probe(str(broken))
    assert "XMLPARSER" in bad.stdout and "Error" in bad.stdout, bad.stdout
    env = {}
    assert use_profiles(env) == str(PROFILES_FILE) == env[PROFILES_ENV]
    mine = {PROFILES_ENV: str(broken)}
    assert use_profiles(mine) == str(broken)
