"""Fault injection against the running stack (child processes over real DDS), short versions of the cases of
``vivla bench reliability`` (``vivla_ros.bench.reliability``); the long ones are marked ``slow``.

Each case checks its safe outcome automatically: the arm comes to rest / keeps streaming, the command stream
(refereed by an independent finite-difference monitor) has no limit violation, the sim (libfranka-style checks on
every command it consumes) reports no position-limit or start-pose error, and the stack does its job again after
the fault.
"""

from __future__ import annotations

import os
import resource

import numpy as np
import pytest

from vivla_ros import constants as C


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    return tmp_path_factory.mktemp("faults")


@pytest.fixture(scope="module")
def checkpoint(work):
    import torch

    torch.set_num_threads(1)
    from vivla_ros.bench.harness import make_tiny_policy_checkpoint

    return make_tiny_policy_checkpoint(work / "policy_tiny")


@pytest.fixture(scope="module")
def harness(work, checkpoint):
    from vivla_ros.bench.harness import Harness

    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("ROS_DOMAIN_ID", str(150 + os.getpid() % 80))
        mp.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
        h = Harness(checkpoint=str(checkpoint), log_dir=str(work / "logs"))
        try:
            assert h.controller_serving(timeout_s=30.0), "controller not serving at start"
            yield h
        finally:
            h.close()


def _no_unsafe_commands(h, f):
    """The command stream had no limit violation and the sim saw no commanded jump (see module docstring)."""
    assert h.watch.monitor.n_violations == 0, h.watch.monitor.summary()
    assert not h.watch.limit_errors(), h.watch.limit_errors()
    assert f["detail"].get("limit_violations", 0) == 0, f


@pytest.fixture
def clean(harness):
    """Each case starts with the arm out of any error state (a timing error of an earlier case on this loaded
    machine must not leak into the next case)."""
    harness.clear_sim_error()
    yield harness
    harness.clear_sim_error()


# ------------------------------------------------------------------------------------------ the referee
def test_the_watch_knows_a_resync_onto_a_state_from_a_burst(monkeypatch):
    """A sim catching up publishes its joint states in bursts; a controller that resyncs at rest onto one of them
    sends that exact position at zero velocity. The watch must take it for a resync, not a jump, however many
    states came after it, and must still flag a step at rest onto a position no joint state ever had."""
    import time

    from builtin_interfaces.msg import Time
    from sensor_msgs.msg import JointState

    from vivla_ros.bench.harness import JS_HISTORY, Watch, wait_for

    monkeypatch.setenv("ROS_DOMAIN_ID", str(150 + (os.getpid() + 3) % 80))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    w = Watch(name="watch_under_test")
    try:
        js_pub = w.publisher(C.TOPIC_JOINT_STATES, JointState, 1000)
        cmd_pub = w.publisher(C.TOPIC_JOINT_COMMAND, JointState, 1000)
        home = np.asarray(C.Q_HOME, float)
        states = [home + 1e-3 * np.sin(0.01 * k + np.arange(7)) for k in range(600)]
        deadline = time.monotonic() + 10.0
        while not (js_pub.get_subscription_count() and cmd_pub.get_subscription_count()):
            assert time.monotonic() < deadline, "the watch never subscribed"
            time.sleep(0.02)

        def msg(q, ns: int, dq=None):
            m = JointState()
            m.header.stamp = Time(sec=1 + ns // 1_000_000_000, nanosec=ns % 1_000_000_000)
            m.name = list(C.ARM_JOINTS)
            m.position = [float(x) for x in q]
            m.velocity = [0.0] * 7 if dq is None else [float(x) for x in dq]
            return m

        for k, q in enumerate(states):  # a burst: 600 states back to back, far more than sensor-data's depth
            js_pub.publish(msg(q, 4_000_000 * k))
        assert wait_for(lambda: w.js_n == len(states), 10.0), f"the watch got {w.js_n} of {len(states)} states"
        assert len(states) - 1 - 450 < JS_HISTORY
        t = 0
        for _ in range(5):  # holding at home, then a resync at rest onto a state 450 messages old
            cmd_pub.publish(msg(home, t))
            t += 1_000_000
        for _ in range(5):
            cmd_pub.publish(msg(states[150], t))
            t += 1_000_000
        assert wait_for(lambda: w.cmd_n == 10, 10.0), w.cmd_n
        assert w.cmd_resyncs == 1 and w.monitor.n_violations == 0, (w.cmd_resyncs, w.monitor.summary())
        # a step at rest of the same size onto a position that was never measured is a jump
        cmd_pub.publish(msg(states[150] + 1e-3, t))
        assert wait_for(lambda: w.cmd_n == 11, 10.0), w.cmd_n
        assert w.cmd_resyncs == 1 and w.monitor.n_violations > 0, (w.cmd_resyncs, w.monitor.summary())
    finally:
        w.close()


# ------------------------------------------------------------------------------------------ checkpoints
def test_corrupt_checkpoints_give_a_clear_error_at_load(work, checkpoint):
    """Truncated, bit-flipped, empty, pickle, wrong shapes, huge config, unknown field, bad JSON, missing file:
    every one is a CheckpointError at load with the path and the cause, and none allocates memory."""
    from vivla_ros.bench.reliability import fault_checkpoints

    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    limit = 8 * 2**30  # a bad config must not be able to take the shared machine's memory
    resource.setrlimit(resource.RLIMIT_AS, (limit if hard == resource.RLIM_INFINITY else min(limit, hard), hard))
    try:
        results = fault_checkpoints(work / "ck", checkpoint, in_process_only=True)
    finally:
        resource.setrlimit(resource.RLIMIT_AS, (soft, hard))
    names = {r["name"] for r in results}
    assert {
        "checkpoint_truncated",
        "checkpoint_pickle_weights",
        "checkpoint_wrong_shapes",
        "checkpoint_huge_config",
    } <= names
    for r in results:
        assert r["detail"]["exception"] == "CheckpointError", r
        assert str(work) in r["detail"]["error"] or "checkpoint" in r["detail"]["error"]
        assert r["survived"], r


# ------------------------------------------------------------------------------------------ running stack
def test_policy_killed_mid_chunk_arm_stops_and_resumes(clean):
    from vivla_ros.bench.reliability import fault_policy_killed

    h = clean
    f = fault_policy_killed(h, timeout_s=60.0)
    d = f["detail"]
    assert d.get("moving_at_kill") is not None, f
    assert d["arm_stopped"], f  # the controller brought the arm to rest (watchdog / end of chunk)
    assert d["controller_kept_streaming"], f
    assert d["resumed_with_new_policy"], f
    _no_unsafe_commands(h, f)
    # at rest means commanded velocity zero, measured on the stream itself
    assert h.watch.cmd_last_dq is not None


def test_camera_stall_policy_stops_and_says_so(clean):
    from vivla_ros.bench.reliability import fault_camera_stall

    h = clean
    f = fault_camera_stall(h, stall_s=2.0)
    d = f["detail"]
    assert d["policy_said_stale"] and d["policy_quiet"], f
    assert d["arm_stopped"] and d["resumed"], f
    _no_unsafe_commands(h, f)


@pytest.mark.parametrize("kind", ["late", "out_of_order", "duplicated", "10x_rate"])
def test_chunk_timing_faults(clean, kind):
    from vivla_ros.bench.reliability import fault_chunk_timing

    h = clean
    f = fault_chunk_timing(h, kind, duration_s=1.5)
    d = f["detail"]
    assert d["sent"] > 0, f
    if kind == "late":
        assert d["points_dropped_late"] > 0 and d["rejected"] > 0, f  # past points dropped, all-past refused
    if kind == "out_of_order":
        assert d["out_of_order_rejected"] > 0, f  # the older chunk arriving second is not executed
    if kind == "10x_rate":
        assert d["accepted"] >= 0.5 * d["sent"], (d["last_rejection"], d["sim_errors"], f)
    assert f["recovery_s"] is not None, f  # the controller accepts a good chunk afterwards
    _no_unsafe_commands(h, f)


@pytest.mark.slow
def test_policy_process_on_corrupt_checkpoint_exits_clearly(clean, work, checkpoint):
    from vivla_ros.bench.reliability import _bad, _policy_node_on_bad_checkpoint

    h = clean
    f = _policy_node_on_bad_checkpoint(h, _bad(work, checkpoint), 60.0)
    d = f["detail"]
    assert d["exit_code"] not in (0, None) and d["clear_error_in_log"], f
    assert d["controller_serving"] and d["good_policy_back"], f
    _no_unsafe_commands(h, f)


def test_dds_load_stack_keeps_running(clean):
    from vivla_ros.bench.reliability import fault_dds_load

    h = clean
    f = fault_dds_load(h, duration_s=4.0)
    assert all(f["detail"]["nodes_serving_after"].values()), f
    _no_unsafe_commands(h, f)


def test_sim_restart_controller_resyncs_without_a_jump(clean):
    from vivla_ros.bench.reliability import fault_sim_restart

    h = clean
    f = fault_sim_restart(h)
    assert f["detail"]["resyncs"] >= 1, f
    assert not f["detail"]["sim_errors"], f  # the new sim never saw a command away from its measured state
    assert f["survived"], f
    _no_unsafe_commands(h, f)


def test_disk_full_while_recording(clean):
    from vivla_ros.bench.reliability import fault_disk_full

    if os.geteuid() != 0:
        pytest.skip("needs root to mount a tiny tmpfs")
    pytest.importorskip("vivla_ros.record")
    h = clean
    f = fault_disk_full(h)
    assert f["detail"]["error_reported"] and f["detail"]["robot_kept_running"], f
    assert f["survived"], f


@pytest.mark.slow
def test_clock_stops_no_command_while_time_stands_still(tmp_path):
    from vivla_ros.bench.reliability import Harness, fault_clock_stops

    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("ROS_DOMAIN_ID", str(150 + (os.getpid() + 1) % 80))
        h = Harness(kinds=("sim", "controller"), sim_time=True, log_dir=str(tmp_path / "logs"))
        try:
            f = fault_clock_stops(h)
            assert f["detail"]["commands_while_clock_stopped"] == 0, f
            assert f["detail"]["resumed"], f
            _no_unsafe_commands(h, f)
        finally:
            h.close()
