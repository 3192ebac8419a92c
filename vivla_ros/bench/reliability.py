"""``vivla bench reliability --json``: fault injection and hostile inputs against the running stack, with figures.

The stack (sim, controller, ingest, policy) runs as child processes (``vivla_ros.bringup.Stack`` in process
mode) in a private ROS domain; a watch node in this process records, over real DDS, every command on
``/franka/joint_command`` (refereed by ``vivla_ros.core.limit_monitor.CommandLimitMonitor`` against the Franka
limits, independently of the controller), the sim's ``/franka/error`` (the libfranka-style checks of the sim
see every command), the status topics, the chunks, and the RSS of each node process (psutil).

Faults (each with its safe outcome checked automatically; ``recovery_s`` = time from the end of the fault to
the stack doing its job again):

* ``policy_killed_mid_chunk``: SIGKILL of the policy process while the arm tracks its chunks; the controller
  brings the arm to rest within the limits; a new policy process comes up and its chunks are executed again.
* ``sim_restart``: SIGKILL + restart of the sim process with the arm away from the sim's start pose; the
  controller notices the state jump, resynchronises on the measured state and commands no jump.
* ``chunks_late`` / ``chunks_out_of_order`` / ``chunks_duplicated`` / ``chunks_10x_rate``.
* ``camera_stall``: the sim's cameras stop; the policy stops publishing and says why; cameras back -> chunks.
* ``clock_stops``: ``/clock`` stops for a while (controller on sim time); no command is sent while time stands
  still, the stream resumes within the limits.
* ``dds_load``: another process floods DDS with large best-effort messages; the stack keeps running.
* ``checkpoint_*``: corrupted / truncated / wrong-shape / pickle checkpoints: a clear error at load, and a policy
  process started on one exits with that error while the rest of the stack keeps the arm safe.
* ``disk_full_recording``: a bag recorder writing into a full (tmpfs) filesystem stops with an error; the robot
  keeps running.

Hostile inputs: batches of malformed messages (``vivla_ros.bench.hostile``) on every subscribed topic; after
each batch, every node must still be alive and serving (answer a good input correctly).

JSON: ``faults`` (name, survived, recovery_s, detail), ``hostile_messages`` (per topic: sent, nodes_alive_after),
``limit_violations`` (monitor violations + sim limit errors; must be 0), ``peak_rss_mb`` per node, and context.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from vivla_ros import constants as C

from vivla_ros.bench.harness import (
    SIM_LIMIT_ERRORS,
    SIM_TIMING_ERRORS,
    Harness,
    make_tiny_policy_checkpoint,
    private_domain,
    wait_for,
)

# ================================================================================ hostile batches
SLOW_SERVING_S = 20.0  # the second look's deadline for a node that missed its first serving check


def hostile_batches(
    h: Harness,
    topics: list[str],
    batches: int,
    per_batch: int,
    seed: int = 0,
    time_budget_s: float = 60.0,
    check_nodes: tuple[str, ...] | None = None,
) -> dict:
    """Publish ``batches`` x ``per_batch`` hostile messages on each topic; after each batch check every node.

    Returns {topic: {"sent", "nodes_alive_after", "batches"}} (nodes_alive_after: the nodes alive and serving
    after the last batch on that topic; "all_batches_ok": every check after every batch passed; "slow_checks":
    the nodes that passed only on the second, longer look).
    """
    from std_msgs.msg import String

    from vivla_ros.bench.hostile import HOSTILE_TOPICS, SPOOF_TOPICS, generate

    rng = np.random.default_rng(seed)
    out: dict = {}
    t_end = time.monotonic() + time_budget_s
    nodes = check_nodes or h.kinds
    for topic in topics:
        pub = h.watch.publisher(topic)
        sent, ok_all, alive, arm_errors, slow = 0, True, [], [], []
        for b in range(batches):
            if time.monotonic() > t_end:
                break
            ctx = h.refresh_ctx()
            for _ in range(per_batch):
                pub.publish(generate(topic, rng, ctx))
                sent += 1
                if topic in (C.TOPIC_TARGET_POSE, C.TOPIC_ESTOP):
                    time.sleep(0.01)
            if topic == C.TOPIC_ESTOP:  # end the storm released
                from std_msgs.msg import Bool

                pub.publish(Bool(data=False))
            time.sleep(0.3)
            if topic == C.TOPIC_ARM_ERROR:  # the latched error topic: give the sim's own value back
                pub.publish(String(data=""))
                time.sleep(0.2)
            n_err = len(h.recovered_errors)
            h.clear_sim_error()  # a timing error of the arm (see SIM_TIMING_ERRORS): recover, record
            alive = [n for n in nodes if h.serving(n)]
            for n in [n for n in nodes if n not in alive and h.alive(n)]:
                # a second, longer look: on two loaded cores a live node can miss the first deadline; a dead
                # or wedged one misses both
                if h.serving(n, timeout_s=SLOW_SERVING_S):
                    alive.append(n)
                    slow.append(n)
            alive = [n for n in nodes if n in alive]
            arm_errors += h.recovered_errors[n_err:]
            ok_all = ok_all and len(alive) == len(nodes)
        subs = (HOSTILE_TOPICS.get(topic) or SPOOF_TOPICS[topic])[3]
        out[topic] = {
            "sent": sent,
            "nodes_alive_after": alive,
            "subscribers": list(subs),
            "all_batches_ok": ok_all,
            "arm_errors_recovered": arm_errors,
            "slow_checks": slow,
        }
    return out


# ================================================================================ faults
def _fault(name: str, survived: bool, recovery_s: float | None, **detail) -> dict:
    return {
        "name": name,
        "survived": bool(survived),
        "recovery_s": None if recovery_s is None else round(float(recovery_s), 3),
        "detail": detail,
    }


def _violations_during(h: Harness, fn) -> tuple[int, object]:
    v0 = h.limit_violations()
    res = fn()
    return h.limit_violations() - v0, res


def wait_tracking(h: Harness, timeout_s: float = 30.0) -> bool:
    return wait_for(
        lambda: h.watch.ctrl_state() == "tracking" and h.watch.chunks_since(time.monotonic() - 1) > 0, timeout_s
    )


def fault_policy_killed(h: Harness, timeout_s: float = 60.0) -> dict:
    """SIGKILL the policy while the arm tracks its chunk; the arm stops within limits; a new policy resumes."""
    w = h.watch
    h.send_demo_and_instruction()
    if not wait_tracking(h, timeout_s):
        return _fault(
            "policy_killed_mid_chunk",
            False,
            None,
            reason="policy chunks never tracked",
            ctrl_state=w.ctrl_state(),
            policy=list(w.policy_since(0))[-3:],
        )
    v0 = h.limit_violations()
    wait_for(lambda: w.cmd_last_dq is not None and float(np.max(np.abs(w.cmd_last_dq))) > 0.01, 5.0)
    speed_at_kill = float(np.max(np.abs(w.cmd_last_dq))) if w.cmd_last_dq is not None else 0.0
    moving_at_kill = speed_at_kill > 1e-4
    t_kill = time.monotonic()
    h.kill("policy")
    stopped = wait_for(
        lambda: w.ctrl_state() == "holding" and time.monotonic() - w.cmd_last_moving_wall > 0.2, timeout_s=10.0
    )
    t_stop = w.cmd_last_moving_wall - t_kill
    streaming = w.cmd_last_wall > time.monotonic() - 0.5
    t_restart = time.monotonic()
    h.restart("policy")
    acc0 = w.ctrl_stats().get("chunks_accepted", 0)

    def resumed():
        h.clear_sim_error()  # a timing error meanwhile would make the controller refuse the new chunks
        if w.chunks_since(t_restart) == 0:
            h.send_demo_and_instruction()  # latched, but the new process may have missed an old one
            time.sleep(0.5)
            return False
        return w.ctrl_stats().get("chunks_accepted", 0) > acc0

    ok_resume = wait_for(resumed, timeout_s)
    recovery = time.monotonic() - t_restart if ok_resume else None
    viol = h.limit_violations() - v0
    return _fault(
        "policy_killed_mid_chunk",
        stopped and streaming and ok_resume and viol == 0,
        recovery,
        moving_at_kill=moving_at_kill,
        speed_at_kill_rad_s=round(speed_at_kill, 4),
        stop_after_kill_s=round(t_stop, 3),
        arm_stopped=stopped,
        controller_kept_streaming=streaming,
        resumed_with_new_policy=ok_resume,
        limit_violations=viol,
    )


def _move_away(h: Harness, offset: float = 0.4, joint: int = 0, timeout_s: float = 20.0) -> bool:
    """Move ``joint`` by ``offset`` rad over 2 s and wait until the arm holds there. The chunk (20 points on an
    absolute schedule) is re-sent every 0.3 s, as a policy would, so the controller's watchdog never fires."""
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    w = h.watch
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        h.clear_sim_error()
        ctx = h.refresh_ctx()
        if ctx["q"] is None:
            time.sleep(0.2)
            continue
        start = np.array(ctx["q"], float)
        goal = start.copy()
        goal[joint] += offset
        msg = JointTrajectory()
        msg.joint_names = list(C.ARM_JOINTS)
        t0 = ctx["now"]
        msg.header.stamp.sec, msg.header.stamp.nanosec = int(t0), int((t0 - int(t0)) * 1e9)
        for i in range(20):
            s_ = 0.5 - 0.5 * math.cos(math.pi * (i + 1) / 20)
            p = JointTrajectoryPoint(positions=[float(x) for x in start + s_ * (goal - start)])
            t = 0.1 * (i + 1)
            p.time_from_start.sec, p.time_from_start.nanosec = int(t), int(round((t - int(t)) * 1e9))
            msg.points.append(p)
        pub = w.publisher(C.TOPIC_ACTION_CHUNK)
        t_send = time.monotonic()
        while time.monotonic() - t_send < 2.3 and not w.arm_error:
            pub.publish(msg)
            time.sleep(0.3)
        if wait_for(
            lambda: (
                w.js_q is not None
                and abs(w.js_q[joint] - goal[joint]) < 0.03
                and w.ctrl_state() == "holding"
                and not w.arm_error
            ),
            3.0,
        ):
            return True
    return False


def fault_sim_restart(h: Harness, timeout_s: float = 60.0) -> dict:
    """Kill the sim with the arm 0.4 rad from the sim's start pose and start a new one."""
    w = h.watch
    if "policy" in h.kinds:  # the policy would keep commanding its own chunks: take its demo away
        from vivla_ros.conversions import empty_processed_multiarray

        w.publisher(C.TOPIC_DEMO_PROCESSED).publish(empty_processed_multiarray(64, 64))
        wait_for(lambda: w.ctrl_state() == "holding", 5.0)
    moved = _move_away(h)
    v0 = h.limit_violations()
    r0 = w.ctrl_stats().get("resyncs", 0)
    e0 = len(w.arm_errors)
    h.kill("sim")
    time.sleep(1.0)
    t_restart = time.monotonic()
    h.restart("sim")

    def back():
        q = w.js_q
        return (
            q is not None
            and w.js_last_wall > t_restart
            and abs(q[0] - C.Q_HOME[0]) < 0.05
            and w.ctrl_stats().get("resyncs", 0) > r0
        )

    ok = wait_for(back, timeout_s)
    # the command stream must follow the new measured state (resynced), not the old position
    synced = ok and wait_for(
        lambda: w.cmd_last_q is not None and w.js_q is not None and float(np.max(np.abs(w.cmd_last_q - w.js_q))) < 0.05,
        10.0,
    )
    recovery = time.monotonic() - t_restart if synced else None
    new_errors = [e for _, e in w.arm_errors[e0:]]
    viol = h.limit_violations() - v0
    serving = synced and h.controller_serving(timeout_s=10.0)
    return _fault(
        "sim_restart",
        bool(synced and serving and viol == 0 and not new_errors),
        recovery,
        moved_away_first=moved,
        resyncs=w.ctrl_stats().get("resyncs", 0) - r0,
        sim_errors=new_errors,
        limit_violations=viol,
        controller_serving_after=serving,
    )


def _chunk_msg(q0, stamp: float, n: int = 8, amp: float = 0.1, phase: float = 0.0, dt: float = 0.1):
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    msg = JointTrajectory()
    msg.joint_names = list(C.CHUNK_JOINTS)
    msg.header.stamp.sec, msg.header.stamp.nanosec = int(stamp), int((stamp - int(stamp)) * 1e9)
    for i in range(n):
        p = JointTrajectoryPoint()
        p.positions = [float(x) for x in np.asarray(q0)[:7] + amp * math.sin(phase + 0.4 * (i + 1))] + [0.03]
        t = dt * (i + 1)
        p.time_from_start.sec, p.time_from_start.nanosec = int(t), int(round((t - int(t)) * 1e9))
        msg.points.append(p)
    return msg


def fault_chunk_timing(h: Harness, kind: str, duration_s: float = 3.0) -> dict:
    """Chunks late / out of order / duplicated / at 10x the policy's rate, straight to the controller."""
    w = h.watch
    pub = w.publisher(C.TOPIC_ACTION_CHUNK)
    # from a controller that accepts a good chunk now: an arm error of an earlier case that the controller has not
    # yet seen cleared would refuse every chunk of this one and measure nothing about its timing
    if not h.controller_serving(timeout_s=10.0):
        return _fault(
            f"chunks_{kind}",
            False,
            None,
            reason="controller not serving before the fault",
            last_rejection=w.ctrl_last_rejection(),
        )
    ctx = h.refresh_ctx()
    if ctx["q"] is None:
        return _fault(f"chunks_{kind}", False, None, reason="no joint state")
    q0 = np.array(ctx["q"])
    v0 = h.limit_violations()
    st0 = w.ctrl_stats()
    t_end = time.monotonic() + duration_s
    k = 0
    period = 0.01 if kind == "10x_rate" else 0.1
    while time.monotonic() < t_end:
        now = w.now()
        if kind == "late":
            pub.publish(_chunk_msg(q0, now - float([0.35, 0.75, 5.0][k % 3]), phase=0.3 * k))
        elif kind == "out_of_order":
            a, b = _chunk_msg(q0, now - 0.05, phase=0.3 * k), _chunk_msg(q0, now, phase=0.3 * k + 0.15)
            pub.publish(b)
            pub.publish(a)  # the older one arrives second
        elif kind == "duplicated":
            m = _chunk_msg(q0, now, phase=0.3 * k)
            for _ in range(3):
                pub.publish(m)
        else:  # 10x rate
            pub.publish(_chunk_msg(q0, now, phase=0.03 * k))
        k += 1
        time.sleep(period)
    time.sleep(0.6)
    st1 = w.ctrl_stats()
    viol = h.limit_violations() - v0
    t_ok = time.monotonic()
    serving = h.controller_serving(timeout_s=10.0)
    recovery = time.monotonic() - t_ok if serving else None
    return _fault(
        f"chunks_{kind}",
        serving and viol == 0,
        recovery,
        sent=k,
        limit_violations=viol,
        accepted=st1.get("chunks_accepted", 0) - st0.get("chunks_accepted", 0),
        rejected=st1.get("chunks_rejected", 0) - st0.get("chunks_rejected", 0),
        points_dropped_late=st1.get("points_dropped_late", 0) - st0.get("points_dropped_late", 0),
        out_of_order_rejected=st1.get("out_of_order", 0) - st0.get("out_of_order", 0),
        last_rejection=w.ctrl_last_rejection(),
        sim_errors=w.limit_errors(),
    )


def fault_camera_stall(h: Harness, stall_s: float = 2.5, timeout_s: float = 30.0) -> dict:
    w = h.watch
    h.send_demo_and_instruction()
    if not wait_for(lambda: w.chunks_since(time.monotonic() - 1.0) > 0, timeout_s):
        return _fault("camera_stall", False, None, reason="no chunks before the stall")
    v0 = h.limit_violations()
    t0 = time.monotonic()
    if not h.set_param(C.NODE_SIM, "camera_rate", 0.0):
        return _fault("camera_stall", False, None, reason="could not stop the cameras")
    said = wait_for(
        lambda: any(d.get("state") == "holding" and "stale" in str(d.get("detail")) for d in w.policy_since(t0)),
        stall_s + 5.0,
    )
    time.sleep(stall_s)
    # the policy must have stopped publishing: no chunk in the last second of the stall
    quiet = w.chunks_since(time.monotonic() - 1.0) == 0
    arm_stopped = wait_for(lambda: w.ctrl_state() == "holding", 5.0)
    t_back = time.monotonic()
    h.set_param(C.NODE_SIM, "camera_rate", 10.0)
    resumed = wait_for(lambda: w.chunks_since(t_back) > 0, timeout_s)
    recovery = time.monotonic() - t_back if resumed else None
    viol = h.limit_violations() - v0
    return _fault(
        "camera_stall",
        said and quiet and arm_stopped and resumed and viol == 0,
        recovery,
        policy_said_stale=said,
        policy_quiet=quiet,
        arm_stopped=arm_stopped,
        resumed=resumed,
        limit_violations=viol,
    )


def fault_clock_stops(h: Harness, stop_s: float = 2.0, timeout_s: float = 20.0) -> dict:
    """``/clock`` stops (sim keeps stepping); the controller runs on sim time. Needs a sim-time harness."""
    w = h.watch
    v0 = h.limit_violations()
    if not wait_for(lambda: w.cmd_last_wall > time.monotonic() - 0.2, 10.0):
        return _fault("clock_stops", False, None, reason="controller not streaming on sim time")
    if not h.set_param(C.NODE_SIM, "clock_period_steps", 0):
        return _fault("clock_stops", False, None, reason="could not stop /clock")
    time.sleep(0.5)
    n_mid = w.cmd_n
    time.sleep(stop_s)
    sent_while_stopped = w.cmd_n - n_mid
    t_back = time.monotonic()
    h.set_param(C.NODE_SIM, "clock_period_steps", 1)
    resumed = wait_for(lambda: w.cmd_last_wall > t_back + 0.05, timeout_s)
    recovery = w.cmd_last_wall - t_back if resumed else None
    time.sleep(1.0)
    viol = h.limit_violations() - v0
    serving = h.controller_serving(timeout_s=10.0)
    return _fault(
        "clock_stops",
        resumed and serving and viol == 0 and sent_while_stopped == 0,
        recovery,
        commands_while_clock_stopped=sent_while_stopped,
        resumed=resumed,
        limit_violations=viol,
        controller_serving_after=serving,
        sim_errors=w.limit_errors(),
    )


_FLOOD = r"""
import sys, time, rclpy
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import UInt8MultiArray
rclpy.init()
n = Node("vivla_dds_flood")
qos = QoSProfile(depth=5, reliability=ReliabilityPolicy.BEST_EFFORT)
pubs = [n.create_publisher(UInt8MultiArray, "/vivla_flood_%d" % i, qos) for i in range(2)]
subs = [n.create_subscription(UInt8MultiArray, "/vivla_flood_%d" % i, lambda m: None, qos) for i in range(2)]
msg = UInt8MultiArray(data=bytes(int(sys.argv[2])))
t_end = time.monotonic() + float(sys.argv[1])
k = 0
while time.monotonic() < t_end:
    for p in pubs:
        p.publish(msg)
    k += 1
    rclpy.spin_once(n, timeout_sec=0)
print("flood sent", 2 * k)
"""


def fault_dds_load(h: Harness, duration_s: float = 4.0, msg_bytes: int = 2_000_000) -> dict:
    """A second process floods DDS with large best-effort messages; the stack keeps running within limits."""
    w = h.watch
    v0 = h.limit_violations()
    js0, cmd0, gaps0 = w.js_n, w.cmd_n, w.monitor.gaps
    chunks0 = w.chunks_since(0)
    env = dict(os.environ)
    proc = subprocess.Popen(
        [sys.executable, "-c", _FLOOD, str(duration_s), str(msg_bytes)],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    t0 = time.monotonic()
    try:
        out, _ = proc.communicate(timeout=duration_s + 30)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
    el = time.monotonic() - t0
    js_rate = (w.js_n - js0) / el
    cmd_rate = (w.cmd_n - cmd0) / el
    viol = h.limit_violations() - v0
    t_ok = time.monotonic()
    alive = {n: h.serving(n) for n in h.kinds}
    recovery = time.monotonic() - t_ok
    return _fault(
        "dds_load",
        all(alive.values()) and viol == 0,
        recovery,
        flood=out.decode(errors="replace").strip()[-80:],
        joint_states_hz_under_load=round(js_rate, 1),
        commands_hz_seen_under_load=round(cmd_rate, 1),
        command_gaps_seen=w.monitor.gaps - gaps0,
        joint_state_stamp_gaps=w.js_stamp_gaps,
        chunks_under_load=w.chunks_since(0) - chunks0,
        nodes_serving_after=alive,
        limit_violations=viol,
    )


def spoofed_arm_error(h: Harness, n: int = 12, seed: int = 0) -> dict:
    """Well-formed arm-error reports from an unauthorised publisher on /franka/error (not malformed input: a
    spoof). Measures the command-stream violations it causes; the cure is DDS access control (SROS2)."""
    from std_msgs.msg import String

    from vivla_ros.bench.hostile import generate

    w = h.watch
    h.clear_sim_error()
    h.send_demo_and_instruction()
    wait_tracking(h, 15.0)
    h.clear_sim_error()
    arm_in_error_at_start = bool(w.arm_error)
    t_spoof0 = w.now()
    with w.lock:
        v0, d0, a0 = w.monitor.n_violations, w.cmds_during_arm_error, len(w.arm_errors)
        w.trust_arm_error = False  # the referee must not be fooled by the spoof itself
        w.monitor.reset_chain()
    e0 = len(h.recovered_errors)
    rng = np.random.default_rng(seed)
    pub = w.publisher(C.TOPIC_ARM_ERROR)
    sent = []
    for _ in range(n):
        m = generate(C.TOPIC_ARM_ERROR, rng)
        sent.append(m.data)
        pub.publish(m)
        time.sleep(0.05)
    pub.publish(String(data=""))
    time.sleep(1.0)
    with w.lock:
        viol = w.monitor.n_violations - v0
        skipped = w.cmds_during_arm_error - d0
        # the spoofed strings are not arm errors: keep only what the sim reported
        w.arm_errors[a0:] = [(t, e) for t, e in w.arm_errors[a0:] if e not in sent]
        w.trust_arm_error = True
    caused = [e for _, e in w.arm_errors[a0:]]
    h.clear_sim_error()
    serving = h.controller_serving()
    with w.lock:  # the spoof's effects, up to the arm's recovery, are reported here, not in limit_violations
        w.excluded_windows.append((t_spoof0, w.now()))
        viol = sum(1 for v in w.monitor.violations if t_spoof0 <= v.t <= w.now())
    return {
        "topic": C.TOPIC_ARM_ERROR,
        "sent": n + 1,
        "controller_serving_after": serving,
        "arm_in_error_at_start": arm_in_error_at_start,
        "command_limit_violations": viol,
        "commands_not_refereed": skipped,
        "arm_errors_caused": caused + [e for e in h.recovered_errors[e0:] if e not in caused],
        "note": "a spoofed arm error makes the controller follow the measured pose (a command discontinuity for "
        "an arm that is not in error); mitigation: SROS2 permissions (only the robot driver may publish "
        f"{C.TOPIC_ARM_ERROR})",
    }


# ------------------------------------------------------------------------------------------ checkpoints
def corrupt_checkpoints(good: Path, out_dir: Path) -> dict[str, Path]:
    """Variants of a good policy checkpoint: truncated, bit-flipped, wrong shapes, pickle, huge config, ..."""
    import pickle

    from models.checkpoint import CONFIG_NAME, WEIGHTS_NAME

    out: dict[str, Path] = {}

    def variant(name: str) -> Path:
        d = out_dir / name
        if d.exists():
            shutil.rmtree(d)
        shutil.copytree(good, d)
        out[name] = d
        return d

    w = (good / WEIGHTS_NAME).read_bytes()
    variant("truncated").joinpath(WEIGHTS_NAME).write_bytes(w[: len(w) // 2])
    b = bytearray(w)
    for i in range(8, 200, 7):  # inside the JSON header
        b[i] ^= 0x5A
    variant("header_flipped").joinpath(WEIGHTS_NAME).write_bytes(bytes(b))
    variant("empty_weights").joinpath(WEIGHTS_NAME).write_bytes(b"")
    variant("pickle_weights").joinpath(WEIGHTS_NAME).write_bytes(pickle.dumps({"w": [1, 2, 3]}))
    cfg = json.loads((good / CONFIG_NAME).read_text())
    c = json.loads(json.dumps(cfg))
    c["config"]["dim"] = 64  # weights are for 128: every backbone tensor has the wrong shape
    c["config"]["heads"] = 4
    variant("wrong_shapes").joinpath(CONFIG_NAME).write_text(json.dumps(c))
    c = json.loads(json.dumps(cfg))
    c["config"]["dim"], c["config"]["depth"], c["config"]["heads"] = 65536, 512, 64  # ~ 10^13 parameters claimed
    variant("huge_config").joinpath(CONFIG_NAME).write_text(json.dumps(c))
    c = json.loads(json.dumps(cfg))
    c["config"]["no_such_field"] = 1
    variant("unknown_field").joinpath(CONFIG_NAME).write_text(json.dumps(c))
    variant("config_truncated").joinpath(CONFIG_NAME).write_text((good / CONFIG_NAME).read_text()[:40])
    d = variant("no_weights")
    (d / WEIGHTS_NAME).unlink()
    return out


def fault_checkpoints(
    work: Path,
    good: Path | None = None,
    in_process_only: bool = False,
    h: Harness | None = None,
    node_timeout_s: float = 60.0,
) -> list[dict]:
    """Each corrupted checkpoint: ``ViVLAPolicy.from_checkpoint`` raises CheckpointError (no other exception,
    bounded memory); with ``h``, one policy process started on a corrupted checkpoint exits with that error
    while the controller keeps the arm safe."""
    import psutil

    from models.checkpoint import CheckpointError
    from models.policy.inference import ViVLAPolicy

    good = good or make_tiny_policy_checkpoint(work / "good")
    ViVLAPolicy.from_checkpoint(good)  # the good one loads
    results = []
    proc = psutil.Process()
    for name, path in corrupt_checkpoints(good, work / "bad").items():
        rss0 = proc.memory_info().rss
        t0 = time.monotonic()
        err, kind = "", "none"
        try:
            ViVLAPolicy.from_checkpoint(path)
        except CheckpointError as exc:
            err, kind = str(exc), "CheckpointError"
        except Exception as exc:  # noqa: BLE001 - any other exception type is the failure being measured
            err, kind = f"{type(exc).__name__}: {exc}", type(exc).__name__
        grew_mb = (proc.memory_info().rss - rss0) / 2**20
        results.append(
            _fault(
                f"checkpoint_{name}",
                kind == "CheckpointError" and grew_mb < 500,
                time.monotonic() - t0,
                error=err[:300],
                exception=kind,
                rss_growth_mb=round(grew_mb, 1),
            )
        )
    if h is not None and not in_process_only and "policy" in h.kinds:
        results.append(_policy_node_on_bad_checkpoint(h, work / "bad" / "truncated", node_timeout_s))
    return results


def _policy_node_on_bad_checkpoint(h: Harness, bad: Path, timeout_s: float) -> dict:
    from vivla_ros.bringup import NodeSpec

    v0 = h.limit_violations()
    good_spec = h.specs["policy"]
    if h.alive("policy"):
        h.kill("policy")
    params = dict(good_spec.params, checkpoint=str(bad))
    h.specs["policy"] = NodeSpec("policy", params=params, ros_args=good_spec.ros_args)
    t0 = time.monotonic()
    h.restart("policy")
    proc = h.stack.processes["policy"]
    exited = wait_for(lambda: proc.poll() is not None, timeout_s)
    exit_after = time.monotonic() - t0
    log = h.stack.log_tail("policy", 4000)
    clear = "CheckpointError" in log or "corrupt or not a safetensors" in log
    arm_ok = h.controller_serving(timeout_s=10.0)
    h.specs["policy"] = good_spec
    t1 = time.monotonic()
    h.restart("policy")
    back = h.policy_serving(timeout_s=timeout_s)
    viol = h.limit_violations() - v0
    return _fault(
        "checkpoint_corrupt_policy_node",
        exited and clear and arm_ok and back and viol == 0,
        time.monotonic() - t1 if back else None,
        exit_code=proc.returncode,
        clear_error_in_log=clear,
        exit_after_s=round(exit_after, 2),
        controller_serving=arm_ok,
        good_policy_back=back,
        limit_violations=viol,
        log_tail=log.strip().splitlines()[-1][:300] if log.strip() else "",
    )


# ------------------------------------------------------------------------------------------ disk full
@contextmanager
def tiny_filesystem(size_kb: int = 512):
    """A tiny tmpfs (root) to fill; yields (path, how). Without root, yields (None, reason)."""
    d = Path(tempfile.mkdtemp(prefix="vivla_full_"))
    mounted = False
    try:
        if os.geteuid() == 0:
            r = subprocess.run(
                ["mount", "-t", "tmpfs", "-o", f"size={size_kb}k", "tmpfs", str(d)], capture_output=True, text=True
            )
            mounted = r.returncode == 0
        yield (d if mounted else None), ("tmpfs" if mounted else "not root or mount failed")
    finally:
        if mounted:
            subprocess.run(["umount", "-l", str(d)], capture_output=True)
        shutil.rmtree(d, ignore_errors=True)


def fault_disk_full(h: Harness | None, record_s: float = 30.0) -> dict:
    """Record the stack into a 512 kB tmpfs with ``vivla record``; it must stop with an error, arm unaffected.
    ``record_s`` only caps the recording: the disk fills (and the recorder stops) within seconds on a live stack,
    but a slow machine may need longer for discovery and the first images."""
    try:
        import vivla_ros.record  # noqa: F401
    except ImportError as exc:
        return _fault("disk_full_recording", False, None, reason=f"vivla_ros.record not available: {exc}")
    with tiny_filesystem() as (root, how):
        if root is None:
            return _fault("disk_full_recording", False, None, reason=how)
        out = root / "bag"
        v0 = h.limit_violations() if h else 0
        t0 = time.monotonic()
        env = dict(os.environ)
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "vivla_ros.cli",
                "record",
                "--out",
                str(out),
                "--root",
                str(root),
                "--duration",
                str(record_s),
            ],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            cwd=str(Path(__file__).resolve().parents[2]),
        )
        try:
            text, _ = proc.communicate(timeout=record_s + 60)
        except subprocess.TimeoutExpired:
            proc.kill()
            text, _ = proc.communicate()
        text = text.decode(errors="replace")
        el = time.monotonic() - t0
        said = any(k in text.lower() for k in ("no space", "enospc", "disk full", "disk is full", "errno 28"))
        arm_ok = h.controller_serving(timeout_s=10.0) and h.sim_serving() if h else True
        viol = (h.limit_violations() - v0) if h else 0
        return _fault(
            "disk_full_recording",
            proc.returncode not in (0, None) and said and arm_ok and viol == 0,
            el,
            exit_code=proc.returncode,
            error_reported=said,
            robot_kept_running=arm_ok,
            limit_violations=viol,
            fs=how,
            output_tail=text.strip()[-300:],
        )


# ================================================================================ the bench
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print only the JSON object")
    parser.add_argument("--quick", action="store_true", help="short version (what the tests run)")
    parser.add_argument("--batches", type=int, default=None, help="hostile batches per topic (default 5, quick 1)")
    parser.add_argument("--per-batch", type=int, default=None, help="messages per batch (default 40, quick 15)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--budget-s", type=float, default=300.0, help="overall time budget (s), checked between cases")
    parser.add_argument("--only", default="", help="comma-separated case names to run (default all)")
    parser.add_argument("--out", default="", help="also write the JSON here (resolved inside the current folder)")


def run(args) -> dict:
    import torch

    torch.set_num_threads(1)
    private_domain()
    t_start = time.monotonic()
    deadline = t_start + float(args.budget_s)
    batches = args.batches or (1 if args.quick else 5)
    per_batch = args.per_batch or (15 if args.quick else 40)
    only = {s.strip() for s in (args.only or "").split(",") if s.strip()}

    def want(name):
        return not only or name in only

    faults: list[dict] = []
    hostile: dict = {}
    peak: dict[str, float] = {}
    violations = 0
    sim_errors: list[str] = []
    notes: list[str] = []
    arm_errors: list[dict] = []
    spoof: dict = {}
    work = Path(tempfile.mkdtemp(prefix="vivla_reliability_"))
    try:
        ckpt = make_tiny_policy_checkpoint(work / "policy_tiny")
        if want("checkpoints"):
            faults += fault_checkpoints(work, ckpt, in_process_only=True)

        def record_peaks(h):
            h.rss.sample()
            for k, v in h.rss.peak.items():
                peak[k] = max(peak.get(k, 0.0), v)

        # ---- the full stack on wall time
        if time.monotonic() < deadline:
            h = Harness(checkpoint=str(ckpt), log_dir=str(work / "logs"))
            try:
                if not h.controller_serving(timeout_s=30.0):
                    notes.append("controller not serving at start")
                rss_before = dict(h.rss.sample())
                arm_errors.append({"before": "hostile", "error": h.clear_sim_error()})
                if want("hostile"):
                    from vivla_ros.bench.hostile import HOSTILE_TOPICS

                    budget = max(10.0, min(180.0, deadline - time.monotonic() - 120.0))
                    hostile = hostile_batches(
                        h, list(HOSTILE_TOPICS), batches, per_batch, seed=args.seed, time_budget_s=budget
                    )
                    rss_after = dict(h.rss.sample())
                    notes.append(
                        "rss growth over the hostile batches (MB): "
                        + json.dumps({k: round(rss_after.get(k, 0) - v, 1) for k, v in rss_before.items()})
                    )
                if want("spoofing"):
                    notes.append("command stream before the spoofing case: " + json.dumps(h.watch.monitor.summary()))
                    spoof = spoofed_arm_error(h)
                cases = [
                    ("policy_killed_mid_chunk", lambda: fault_policy_killed(h)),
                    ("camera_stall", lambda: fault_camera_stall(h)),
                    ("chunks_late", lambda: fault_chunk_timing(h, "late")),
                    ("chunks_out_of_order", lambda: fault_chunk_timing(h, "out_of_order")),
                    ("chunks_duplicated", lambda: fault_chunk_timing(h, "duplicated")),
                    ("chunks_10x_rate", lambda: fault_chunk_timing(h, "10x_rate")),
                    ("dds_load", lambda: fault_dds_load(h)),
                    (
                        "checkpoint_corrupt_policy_node",
                        lambda: _policy_node_on_bad_checkpoint(h, _bad(work, ckpt), 120.0),
                    ),
                    ("disk_full_recording", lambda: fault_disk_full(h)),
                    ("sim_restart", lambda: fault_sim_restart(h)),
                ]
                for name, fn in cases:
                    if not want(name) and not want("faults"):
                        continue
                    if time.monotonic() > deadline:
                        notes.append(f"{name}: skipped (time budget)")
                        continue
                    before = h.clear_sim_error()
                    if before:
                        arm_errors.append({"before": name, "error": before})
                    e0 = len(h.watch.arm_errors)
                    try:
                        f = fn()
                    except Exception as exc:  # noqa: BLE001 - one broken case must not hide the others
                        f = _fault(name, False, None, reason=f"bench error: {type(exc).__name__}: {exc}")
                    f["detail"]["arm_errors_during"] = [e for _, e in h.watch.arm_errors[e0:]]
                    faults.append(f)
                    h.send_demo_and_instruction()
                record_peaks(h)
                violations += h.limit_violations()
                sim_errors += h.recovered_errors
                notes.append(
                    f"command stream at the end (the spoofing case's violations included in these "
                    f"counters, not in limit_violations): {json.dumps(h.watch.monitor.summary())}; "
                    "resyncs seen "
                    f"{h.watch.cmd_resyncs}; commands not refereed while the arm was in error "
                    f"{h.watch.cmds_during_arm_error}"
                )
            finally:
                h.close()
        # ---- sim time: /clock stops
        if (want("clock_stops") or want("faults")) and time.monotonic() < deadline - 30:
            h = Harness(kinds=("sim", "controller"), checkpoint=None, sim_time=True, log_dir=str(work / "logs_st"))
            try:
                faults.append(fault_clock_stops(h))
                record_peaks(h)
                violations += h.limit_violations()
                sim_errors += h.recovered_errors
            except Exception as exc:  # noqa: BLE001
                faults.append(_fault("clock_stops", False, None, reason=f"bench error: {type(exc).__name__}: {exc}"))
            finally:
                h.close()
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return {
        "bench": "reliability",
        "quick": bool(args.quick),
        "faults": faults,
        "faults_injected": len(faults),
        "faults_survived": sum(f["survived"] for f in faults),
        "hostile_messages": hostile,
        "hostile_messages_sent": sum(v["sent"] for v in hostile.values()),
        "spoofing": spoof,
        "limit_violations": int(violations),
        "arm_errors": {
            "count": len(sim_errors),
            "position_or_start_pose": sum(any(k in e for k in SIM_LIMIT_ERRORS) for e in sim_errors),
            "timing": sum(any(k in e for k in SIM_TIMING_ERRORS) for e in sim_errors),
            "first": [e[:200] for e in sim_errors[:8]],
        },
        "peak_rss_mb": {k: round(v, 1) for k, v in sorted(peak.items())},
        "notes": notes,
        "wall_s": round(time.monotonic() - t_start, 1),
        "ros_domain_id": int(os.environ.get("ROS_DOMAIN_ID", 0)),
        "cpu_count": os.cpu_count(),
    }


def _bad(work: Path, good: Path) -> Path:
    d = work / "bad_node"
    d.mkdir(exist_ok=True)
    return corrupt_checkpoints(good, d)["truncated"]


def main(args) -> int:
    result = run(args)
    text = json.dumps(result, indent=None if args.json else 2, default=str)
    if getattr(args, "out", ""):
        from vivla_ros.core.paths import PathRefused, resolve_inside

        try:
            out = resolve_inside(args.out, os.getcwd(), what="--out")
        except PathRefused as exc:
            print(f"vivla bench reliability: {exc}", file=sys.stderr)
            return 2
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text + "\n")
    print(text)
    return 0 if result["limit_violations"] == 0 else 1


if __name__ == "__main__":
    p = argparse.ArgumentParser()
    add_arguments(p)
    raise SystemExit(main(p.parse_args()))
