"""Launch-free bring-up: the sim node in this process and as a child process, up and cleanly down."""

from __future__ import annotations

import pytest
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from vivla_ros import constants as C
from vivla_ros.bringup import NodeSpec, Stack, _param_arg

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
