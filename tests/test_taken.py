"""Subscriptions taken on a worker thread instead of the executor (vivla_ros.taken), over real DDS."""

from __future__ import annotations

import time

from rclpy.node import Node
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock
from std_msgs.msg import String

from vivla_ros.taken import ClockTaker, detach, reattach, take


def _until(pred, timeout_s=10.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.01)
    return False


def test_a_detached_subscription_is_read_only_by_take(ros_context, executor):
    talker = Node("taken_talker", context=ros_context)
    listener = Node("taken_listener", context=ros_context)
    executor.add_node(listener)
    via_executor: list[str] = []
    sub = listener.create_subscription(String, "/taken/test", lambda m: via_executor.append(m.data), 10)
    detach(listener, sub)
    pub = talker.create_publisher(String, "/taken/test", 10)
    try:
        assert _until(lambda: pub.get_subscription_count() > 0)
        for i in range(5):
            pub.publish(String(data=f"m{i}"))
        got: list[str] = []
        assert _until(lambda: got.extend(m.data for m in iter(lambda: take(sub), None)) or len(got) >= 5)
        assert got == [f"m{i}" for i in range(5)] and via_executor == []
        pub.publish(String(data="raw"))
        raws: list = []
        assert _until(lambda: raws.append(take(sub, raw=True)) or raws[-1] is not None)
        assert isinstance(raws[-1], bytes) and b"raw" in raws[-1]  # CDR bytes, not a message
    finally:
        reattach(listener, sub)
        assert listener.destroy_subscription(sub)  # back in the node's list: destroyed as usual
        executor.remove_node(listener)
        listener.destroy_node()
        talker.destroy_node()


def test_clock_taker_drives_a_sim_time_node_clock(ros_context, executor):
    node = Node("taken_sim_time", context=ros_context, parameter_overrides=[Parameter("use_sim_time", value=True)])
    wall = Node("taken_wall", context=ros_context)
    executor.add_node(node)
    clock = ClockTaker(node)
    assert clock.active and not ClockTaker(wall).active
    pub = wall.create_publisher(Clock, "/clock", 10)
    try:
        assert _until(lambda: pub.get_subscription_count() > 0)
        msg = Clock()
        msg.clock.sec = 42
        pub.publish(msg)
        time.sleep(0.3)
        assert node.get_clock().now().nanoseconds != 42 * 10**9  # the executor no longer delivers /clock
        assert _until(lambda: clock.update() or node.get_clock().now().nanoseconds == 42 * 10**9)
        assert node.get_clock().now().nanoseconds == 42 * 10**9
    finally:
        clock.restore()
        executor.remove_node(node)
        node.destroy_node()
        wall.destroy_node()
