"""Shared fixtures: an rclpy context per test, headless rendering."""

from __future__ import annotations

import os

import pytest

from vivla_ros.dds import use_profiles

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
# a private DDS domain per pytest process (unless the caller chose one, as `./run tests` does), so concurrent
# test runs on one host never see each other's topics; discovery stays on this host
os.environ.setdefault("ROS_DOMAIN_ID", str(1 + os.getpid() % 100))
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
# the DDS profile the stack ships with, so that the tests' nodes run what `vivla` runs
use_profiles()


@pytest.fixture
def ros_context():
    """A fresh rclpy context for one test, shut down afterwards (nodes made on it die with it)."""
    import rclpy

    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    try:
        yield ctx
    finally:
        if ctx.ok():
            rclpy.shutdown(context=ctx)


@pytest.fixture
def executor(ros_context):
    """A multi-threaded executor on the test's context, spinning on a background thread."""
    import threading

    from rclpy.executors import MultiThreadedExecutor

    from rclpy.executors import ExternalShutdownException

    ex = MultiThreadedExecutor(num_threads=4, context=ros_context)
    stopping = threading.Event()

    def spin():
        # rclpy 7.1.6 races when entities are added or destroyed while its executor builds a wait set (e.g.
        # "'NoneType' object has no attribute 'handle'"): skip that round instead of losing the spin thread
        while not stopping.is_set() and ros_context.ok():
            try:
                ex.spin_once(timeout_sec=0.05)
            except ExternalShutdownException:
                return
            except (AttributeError, RuntimeError):
                if stopping.is_set():
                    return

    t = threading.Thread(target=spin, daemon=True)
    t.start()
    try:
        yield ex
    finally:
        stopping.set()
        t.join(timeout=5.0)
        ex.shutdown(timeout_sec=2.0)
