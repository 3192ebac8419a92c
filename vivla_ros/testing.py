"""Bounded waiting helpers for tests and bring-up. Every wait has a deadline."""

from __future__ import annotations

import time
from typing import Callable

import numpy as np


class WaitTimeout(AssertionError):
    pass


def wait_until(
    predicate: Callable[[], bool], timeout_s: float, *, executor=None, period_s: float = 0.01, what: str = "condition"
) -> None:
    """Return once ``predicate()`` is true; raise WaitTimeout after ``timeout_s`` seconds.

    With an ``executor`` the wait spins it (``spin_once``); without one it sleeps (use that when the
    executor already spins on another thread).
    """
    deadline = time.monotonic() + timeout_s
    while True:
        if predicate():
            return
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            raise WaitTimeout(f"timed out after {timeout_s:.1f}s waiting for {what}")
        if executor is not None:
            executor.spin_once(timeout_sec=min(period_s, remaining))
        else:
            time.sleep(min(period_s, remaining))


# ------------------------------------------------------------------ a stand-in arm in its own process


def _arm_main(conn, domain_id: int, loopback: bool, publish_states: bool, depth: int) -> None:
    """Child of :class:`ArmProcess`: record every command, echo the newest as the measured state at 100 Hz."""
    import os
    import threading

    os.environ["ROS_DOMAIN_ID"] = str(domain_id)
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64

    from vivla_ros import constants as C

    ctx = rclpy.Context()
    rclpy.init(context=ctx, args=[])
    node = rclpy.create_node("vivla_test_arm", context=ctx)
    lock = threading.Lock()
    st = {"q": list(C.Q_HOME), "loopback": loopback, "publish_states": publish_states}
    stamps: list[int] = []
    pos: list[list[float]] = []
    vel: list[list[float]] = []
    grip: list[float] = []

    def on_cmd(m):
        p = list(m.position)
        with lock:
            stamps.append(m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec)
            pos.append(p)
            vel.append(list(m.velocity))
            if st["loopback"]:
                st["q"] = p

    def on_grip(m):
        with lock:
            grip.append(m.data)

    js = node.create_publisher(JointState, C.TOPIC_JOINT_STATES, 10)

    def publish_state():
        with lock:
            if not st["publish_states"]:
                return
            q = [float(x) for x in st["q"]]
        js.publish(JointState(name=list(C.ALL_JOINTS), position=q + [0.04, 0.04]))

    qos = QoSProfile(reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST, depth=depth)
    node.create_subscription(JointState, C.TOPIC_JOINT_COMMAND, on_cmd, qos)
    node.create_subscription(Float64, C.TOPIC_GRIPPER_COMMAND, on_grip, 100)
    node.create_timer(0.01, publish_state)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    threading.Thread(target=ex.spin, daemon=True).start()
    conn.send("ready")
    try:
        while True:
            if not conn.poll(1.0):
                continue
            op, arg = conn.recv()
            with lock:
                if op == "stop":
                    break
                if op == "n":
                    out = len(stamps)
                elif op == "since":
                    out = (stamps[arg:], pos[arg:], vel[arg:])
                elif op == "last":
                    out = (pos[-1], vel[-1]) if pos else None
                elif op == "gripper":
                    out = list(grip)
                elif op == "set":
                    st[arg[0]] = arg[1]
                    out = True
                else:
                    out = f"unknown op {op!r}"
            conn.send(out)
    except (EOFError, OSError):  # the test process went away
        pass
    finally:
        ex.shutdown(timeout_sec=1.0)
        node.destroy_node()
        rclpy.shutdown(context=ctx)


class ArmProcess:
    """A stand-in arm in its own process: it records every command of the 1 kHz stream and, with ``loopback``,
    publishes the newest one as the measured joint state at 100 Hz.

    A recorder in the controller's own process competes with the 1 kHz loop for the GIL: on two loaded cores it
    took fewer than half of the commands, which then read as missing cycles. Here the recorder has its own
    interpreter and a deep reliable queue, as a robot driver would, so a missing stamp is a cycle the controller
    did not send.
    """

    def __init__(
        self, *, loopback: bool = True, publish_states: bool = True, depth: int = 50_000, timeout_s: float = 30.0
    ):
        import multiprocessing as mp
        import os

        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(
            target=_arm_main,
            name="vivla_test_arm",
            daemon=True,
            args=(child, int(os.environ.get("ROS_DOMAIN_ID", "0")), loopback, publish_states, depth),
        )
        self._proc.start()
        child.close()
        if not self._conn.poll(timeout_s):
            self.close()
            raise WaitTimeout(f"the arm process did not come up in {timeout_s:.0f} s")
        assert self._conn.recv() == "ready"
        self._stamps: list[int] = []
        self._pos: list[list[float]] = []
        self._vel: list[list[float]] = []

    def _call(self, op: str, arg=None, timeout_s: float = 10.0):
        self._conn.send((op, arg))
        if not self._conn.poll(timeout_s):
            raise WaitTimeout(f"the arm process did not answer {op!r} in {timeout_s:.0f} s")
        return self._conn.recv()

    def set(self, key: str, value) -> None:
        """``q`` (the measured position it publishes), ``loopback`` or ``publish_states``."""
        self._call("set", (key, [float(x) for x in value] if key == "q" else bool(value)))

    def n(self) -> int:
        return self._call("n")

    def last(self):
        """(q[7], dq[7]) of the newest command, or None."""
        out = self._call("last")
        return None if out is None else (np.array(out[0]), np.array(out[1]))

    def gripper(self) -> list[float]:
        return self._call("gripper")

    def commands(self):
        """(t s since the first command, q[N,7], dq[N,7]) of every command so far."""
        s, p, v = self._call("since", len(self._stamps))
        self._stamps += s
        self._pos += p
        self._vel += v
        ns = np.array(self._stamps, dtype=np.int64)
        t = (ns - ns[0]) * 1e-9 if len(ns) else np.zeros(0)
        return t, np.array(self._pos), np.array(self._vel)

    def stamps_ns(self) -> np.ndarray:
        self.commands()
        return np.array(self._stamps, dtype=np.int64)

    def close(self) -> None:
        try:
            self._conn.send(("stop", None))
            self._conn.poll(5.0)
        except (OSError, EOFError, BrokenPipeError):
            pass
        self._proc.join(timeout=5.0)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(timeout=2.0)
        self._conn.close()
