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
import random
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from collections import deque
from contextlib import contextmanager
from pathlib import Path
from typing import Callable

import numpy as np

from vivla_ros import constants as C
from vivla_ros.core.limit_monitor import CommandLimitMonitor

#: sim (libfranka-style) errors that only an out-of-limit command causes, whatever the timing
SIM_LIMIT_ERRORS = ("position_limits_violation",)
#: s after an arm error is cleared during which the command stream is not refereed yet (see Watch._on_cmd)
ARM_ERROR_GRACE_S = 1.0
#: measured arm positions the watch remembers for recognising a resync at rest (about 4 s of 250 Hz states
#: when they come at the sim's own pace; at least 1 s of a sim catching up at 4x real time)
JS_HISTORY = 1000
#: sim errors that a bad command stream causes, but also commands lost or a stream paused > stream_gap_s (50 ms)
#: on the way to the sim while the arm moves (a paused stream restarts at rest, and its first command must lie
#: within 0.02 rad of the *measured* arm): reported separately as timing errors; the command stream itself is
#: refereed by the monitor
SIM_TIMING_ERRORS = ("velocity_limits_violation", "discontinuity", "start_pose_invalid")


# ================================================================================ policy checkpoint
def make_tiny_policy_checkpoint(directory: str | os.PathLike, seed: int = 0, action_scale: float = 0.25) -> Path:
    """The real tiny ViVLA policy (``ViVLAConfig.tiny()``, random weights) saved as safetensors + JSON.

    Its normalisation statistics centre the actions on the home pose with ``action_scale`` rad of spread, so its
    (untrained) chunks are small motions around home that the controller accepts: the arm really moves.
    """
    import torch

    from models.policy.config import ViVLAConfig
    from models.policy.inference import ViVLAPolicy
    from models.policy.model import ViVLA

    torch.manual_seed(seed)
    model = ViVLA(ViVLAConfig.tiny())
    home = torch.tensor(list(C.Q_HOME) + [0.02])
    with torch.no_grad():
        model.action_loc.copy_(home)
        model.action_scale.copy_(torch.tensor([action_scale] * 7 + [0.005]))
        model.proprio_loc.copy_(home)
        model.proprio_scale.copy_(torch.tensor([0.5] * 7 + [0.02]))
    ViVLAPolicy(model).save(directory, meta={"note": "reliability bench: random tiny policy"})
    return Path(directory)


def processed_demo_msg(n_frames: int = 8, size: int = 64, seed: int = 0):
    """A processed-demo message ([T, H, W, 4] RGB + mask) of smooth random frames."""
    from vivla_ros.conversions import array_to_multiarray
    from vivla_ros.core.demo_processing import PROCESSED_LABELS

    rng = np.random.default_rng(seed)
    base = rng.integers(0, 256, size=(1, size, size, 4), dtype=np.int32)
    arr = np.clip(base + np.arange(n_frames)[:, None, None, None] * 8, 0, 255).astype(np.uint8)
    return array_to_multiarray(arr, PROCESSED_LABELS)


# ================================================================================ the watch node
class Watch:
    """Records the stack's outputs over DDS (own context, single-threaded executor on a thread)."""

    def __init__(self, name: str = "vivla_reliability_watch"):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import JointState
        from std_msgs.msg import String
        from trajectory_msgs.msg import JointTrajectory

        self.context = rclpy.Context()
        rclpy.init(context=self.context, args=["vivla_reliability"])
        self.node = Node(f"{name}_{os.getpid()}", context=self.context)
        self.lock = threading.Lock()
        self.monitor = CommandLimitMonitor(keep=1_000_000)
        #: (t0, t1) command-stamp windows whose violations are not counted (the spoofing case, reported apart)
        self.excluded_windows: list[tuple[float, float]] = []
        self.cmd_n = 0
        self.cmd_last_wall = 0.0
        self.cmd_last_q: np.ndarray | None = None
        self.cmd_last_dq: np.ndarray | None = None
        self.cmd_last_moving_wall = 0.0
        self.cmd_resyncs = 0
        self.foreign_cmds = 0
        self.cmds_during_arm_error = 0
        #: False while the suite itself spoofs /franka/error: then every command is refereed, and a command that
        #: lands on a measured pose counts as a jump too (for an arm that is not in error it is one)
        self.trust_arm_error = True
        self.arm_error_wall = -1e9
        self.cmd_log: deque = deque(maxlen=60000)  # (wall, stamp, max|dq|)
        self.js_n = 0
        self.js_last_wall = 0.0
        self.js_q: np.ndarray | None = None
        #: the last JS_HISTORY measured arm positions (a ring): a sim that catches up publishes its 250 Hz states
        #: in bursts, and the state a controller resyncs onto can be hundreds of messages old by the time its
        #: command arrives here
        self.js_hist = np.full((JS_HISTORY, 7), np.nan)
        self.js_stamp = 0.0
        self.js_stamp_gaps = 0
        self.ctrl: dict = {}
        self.ctrl_n = 0
        self.ctrl_wall = 0.0
        self.policy_status: deque = deque(maxlen=2000)
        self.chunk_walls: deque = deque(maxlen=5000)
        self.demo_status: deque = deque(maxlen=2000)
        self.arm_errors: list[tuple[float, str]] = []
        self.arm_error = ""
        reliable = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        latched = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        n = self.node
        # the arm's error first, then its states, then the commands: of messages ready in the same wait the
        # executor takes them in this order, and a command may be the controller's answer to either
        n.create_subscription(String, C.TOPIC_ARM_ERROR, self._on_err,
                              QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                                         durability=DurabilityPolicy.TRANSIENT_LOCAL))
        # every joint state, not the sensor-data keep-last 5: a state dropped here that the controller then resyncs
        # onto would read as a jump
        n.create_subscription(JointState, C.TOPIC_JOINT_STATES, self._on_js, reliable)
        n.create_subscription(JointState, C.TOPIC_JOINT_COMMAND, self._on_cmd, reliable)
        n.create_subscription(String, C.TOPIC_CONTROLLER_STATUS, self._on_ctrl, QoSProfile(depth=10))
        n.create_subscription(String, C.TOPIC_POLICY_STATUS, self._on_policy, latched)
        n.create_subscription(JointTrajectory, C.TOPIC_ACTION_CHUNK, self._on_chunk, QoSProfile(depth=50))
        n.create_subscription(String, C.TOPIC_DEMO_STATUS, self._on_demo, latched)
        self._pubs: dict = {}
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(n)
        self._thread = threading.Thread(target=self._spin, daemon=True, name="reliability_watch")
        self._thread.start()

    def _spin(self):
        from rclpy.executors import ExternalShutdownException

        try:
            self.executor.spin()
        except (ExternalShutdownException, Exception):  # noqa: BLE001 - shutting down
            pass

    # ------------------------------------------------------------------ callbacks
    def _on_cmd(self, msg) -> None:
        wall = time.monotonic()
        if msg.header.stamp.sec == 0 and msg.header.stamp.nanosec == 0:
            self.foreign_cmds += 1  # not the controller's (it stamps every command): the suite's own hostile ones
            return
        try:
            idx = [list(msg.name).index(j) for j in C.ARM_JOINTS]
            q = np.array([msg.position[i] for i in idx], float)
            dq = np.array([msg.velocity[i] for i in idx], float) if len(msg.velocity) else np.zeros(7)
        except (ValueError, IndexError):
            with self.lock:
                self.monitor.add(0.0, [math.nan] * 7)  # a malformed command from the controller is a violation
            return
        stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
        with self.lock:
            if self.trust_arm_error and (self.arm_error or wall - self.arm_error_wall < ARM_ERROR_GRACE_S):
                # the arm ignores commands in an error state and the controller follows its measured pose (so the
                # stream restarts from rest once cleared): not refereed; positions must still be within limits
                self.cmds_during_arm_error += 1
                self.monitor.reset_chain()
                if np.any(q < np.asarray(C.Q_MIN) - 1e-4) or np.any(q > np.asarray(C.Q_MAX) + 1e-4):
                    self.monitor.add(stamp, q)
                    self.monitor.reset_chain()
                self.cmd_n += 1
                self.cmd_last_wall = wall
                self.cmd_last_q, self.cmd_last_dq = q, dq
                return
            if self.trust_arm_error and not np.any(dq) and self.cmd_last_q is not None and np.any(
                    q != self.cmd_last_q) and self._measured_recently(q):
                # a resync / restart at rest: the command *is* a measured arm position (exactly: the controller
                # reset onto the joint state it received), at zero velocity: the robot is there, not a jump
                self.cmd_resyncs += 1
                self.monitor.reset_chain()
            self.monitor.add(stamp, q)
            self.cmd_n += 1
            self.cmd_last_wall = wall
            self.cmd_last_q, self.cmd_last_dq = q, dq
            speed = float(np.max(np.abs(dq)))
            if speed > 1e-4:
                self.cmd_last_moving_wall = wall
            self.cmd_log.append((wall, stamp, speed))

    def _on_js(self, msg) -> None:
        try:
            idx = [list(msg.name).index(j) for j in C.ARM_JOINTS]
            q = np.array([msg.position[i] for i in idx], float)
        except (ValueError, IndexError):
            return
        if not np.all(np.isfinite(q)) or np.any(np.abs(q) > 10):
            return  # a hostile joint state (from the suite itself)
        stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
        with self.lock:
            if self.js_n and 0 < stamp - self.js_stamp > 3 * 1 / 250:
                self.js_stamp_gaps += 1
            self.js_hist[self.js_n % JS_HISTORY] = q
            self.js_n += 1
            self.js_last_wall = time.monotonic()
            self.js_q, self.js_stamp = q, stamp

    def _measured_recently(self, q: np.ndarray) -> bool:
        """``q`` is exactly one of the last JS_HISTORY measured arm positions (caller holds the lock)."""
        if not self.js_n:
            return False
        h = self.js_hist[:min(self.js_n, JS_HISTORY)]
        return bool(np.min(np.max(np.abs(h - q), axis=1)) < 1e-9)

    def _on_ctrl(self, msg) -> None:
        try:
            d = json.loads(msg.data)
        except ValueError:
            return
        with self.lock:
            self.ctrl, self.ctrl_n, self.ctrl_wall = d, self.ctrl_n + 1, time.monotonic()

    def _on_policy(self, msg) -> None:
        try:
            d = json.loads(msg.data)
        except ValueError:
            d = {"raw": msg.data[:200]}
        with self.lock:
            self.policy_status.append((time.monotonic(), d))

    def _on_chunk(self, msg) -> None:
        with self.lock:
            self.chunk_walls.append(time.monotonic())

    def _on_demo(self, msg) -> None:
        try:
            d = json.loads(msg.data)
        except ValueError:
            d = {"raw": msg.data[:200]}
        with self.lock:
            self.demo_status.append((time.monotonic(), d))

    def _on_err(self, msg) -> None:
        with self.lock:
            if msg.data != self.arm_error:
                self.arm_error_wall = time.monotonic()
            self.arm_error = msg.data
            if msg.data and (not self.arm_errors or self.arm_errors[-1][1] != msg.data):
                self.arm_errors.append((time.monotonic(), msg.data))

    # ------------------------------------------------------------------ helpers
    def publisher(self, topic: str, msg_type=None, qos=None):
        key = topic
        if key not in self._pubs:
            if msg_type is None:
                from vivla_ros.bench.hostile import make_publisher

                self._pubs[key] = make_publisher(self.node, topic)
            else:
                self._pubs[key] = self.node.create_publisher(msg_type, topic, qos or 10)
        return self._pubs[key]

    def now(self) -> float:
        return self.node.get_clock().now().nanoseconds * 1e-9

    def ctrl_stats(self) -> dict:
        with self.lock:
            return dict(self.ctrl.get("stats", {}))

    def ctrl_last_rejection(self) -> str:
        with self.lock:
            return str(self.ctrl.get("last_rejection", ""))

    def ctrl_state(self) -> str:
        with self.lock:
            return str(self.ctrl.get("state", ""))

    def limit_errors(self) -> list[str]:
        with self.lock:
            return [e for _, e in self.arm_errors if any(k in e for k in SIM_LIMIT_ERRORS)]

    def chunks_since(self, wall: float) -> int:
        with self.lock:
            return sum(1 for w in self.chunk_walls if w > wall)

    def policy_since(self, wall: float) -> list[dict]:
        with self.lock:
            return [d for w, d in self.policy_status if w > wall]

    def demo_since(self, wall: float) -> list[dict]:
        with self.lock:
            return [d for w, d in self.demo_status if w > wall]

    def close(self) -> None:
        import rclpy

        try:
            self.executor.shutdown(timeout_sec=2.0)
            self.node.destroy_node()
        finally:
            if self.context.ok():
                rclpy.shutdown(context=self.context)
            self._thread.join(timeout=5.0)


# ================================================================================ memory
class RssSampler:
    """Peak RSS (MB) of each node process, sampled on a thread."""

    def __init__(self, stack, period_s: float = 0.25):
        self.stack = stack
        self.period_s = period_s
        self.peak: dict[str, float] = {}
        self.last: dict[str, float] = {}
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True, name="rss_sampler")
        self._t.start()

    def sample(self) -> dict[str, float]:
        import psutil

        out = {}
        for label, proc in list(self.stack.processes.items()):
            try:
                mb = psutil.Process(proc.pid).memory_info().rss / 2 ** 20
            except (psutil.NoSuchProcess, psutil.AccessDenied, ProcessLookupError):
                continue
            out[label] = mb
            self.peak[label] = max(self.peak.get(label, 0.0), mb)
        self.last.update(out)
        return out

    def _run(self):
        while not self._stop.wait(self.period_s):
            self.sample()

    def close(self):
        self._stop.set()
        self._t.join(timeout=2.0)


# ================================================================================ bring-up
def wait_for(pred: Callable[[], bool], timeout_s: float, period_s: float = 0.02) -> bool:
    """True once ``pred()`` holds, False after ``timeout_s`` (never raises on timeout)."""
    deadline = time.monotonic() + timeout_s
    while True:
        if pred():
            return True
        if time.monotonic() > deadline:
            return False
        time.sleep(period_s)


def private_domain() -> int:
    """Pick a ROS domain for this run (env ROS_DOMAIN_ID wins) and keep discovery on this host."""
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    if "ROS_DOMAIN_ID" not in os.environ:
        os.environ["ROS_DOMAIN_ID"] = str(150 + (os.getpid() + random.randrange(50)) % 80)
    return int(os.environ["ROS_DOMAIN_ID"])


def stack_specs(kinds: tuple[str, ...], checkpoint: str | None, *, sim_time: bool = False,
                controller_params: dict | None = None, policy_params: dict | None = None,
                sim_params: dict | None = None):
    from vivla_ros.bringup import NodeSpec

    specs = []
    if "sim" in kinds:
        specs.append(NodeSpec("sim", params={"camera_rate": 10.0, "image_width": 64, "image_height": 64,
                                             "clock_period_steps": 1 if sim_time else 10, **(sim_params or {})},
                              ros_args=("--log-level", "error")))
    if "controller" in kinds:
        specs.append(NodeSpec("controller", params={"watchdog_timeout": 0.5, "use_sim_time": sim_time,
                                                    **(controller_params or {})},
                              ros_args=("--log-level", "error")))
    if "ingest" in kinds:
        specs.append(NodeSpec("ingest", params={"preprocess": "identity", "height": 64, "width": 64,
                                                "end_gap_s": 0.0}, ros_args=("--log-level", "error")))
    if "policy" in kinds:
        specs.append(NodeSpec("policy", params={"checkpoint": str(checkpoint), "max_obs_age_s": 1.5,
                                                "replan_fraction": 0.5, "use_sim_time": sim_time,
                                                **(policy_params or {})},
                              ros_args=("--log-level", "error")))
    return specs


class Harness:
    """A process-mode stack + watch + RSS sampler; ``kill``/``restart`` single nodes."""

    def __init__(self, kinds=("sim", "controller", "ingest", "policy"), checkpoint: str | None = None,
                 timeout_s: float = 90.0, log_dir: str | None = None, **spec_kw):
        from vivla_ros.bringup import Stack

        private_domain()
        self.kinds = tuple(kinds)
        self.checkpoint = checkpoint
        self.specs = {s.label: s for s in stack_specs(self.kinds, checkpoint, **spec_kw)}
        self.watch = Watch()
        self.stack = Stack(list(self.specs.values()), mode="process", timeout_s=timeout_s, log_dir=log_dir,
                           stop_timeout_s=5.0)
        try:
            self.stack.start()
        except BaseException:
            self.watch.close()
            raise
        self.rss = RssSampler(self.stack)
        self.ctx = {"q": None, "now": 0.0}
        #: arm errors recovered with /sim/clear_error (see clear_sim_error)
        self.recovered_errors: list[str] = []

    # ------------------------------------------------------------------ control of nodes
    def kill(self, label: str) -> None:
        proc = self.stack.processes[label]
        proc.kill()
        proc.wait(timeout=10.0)

    def restart(self, label: str) -> None:
        """Spawn the node again (after ``kill``); its readiness is checked by the caller's own condition."""
        self.stack._spawn(self.specs[label])

    def clear_sim_error(self, timeout_s: float = 10.0) -> str:
        """If the sim (robot) is in an error state, recover it (``/sim/clear_error``, as an operator would call
        libfranka's automaticErrorRecovery) and return the error; '' when there was none."""
        from std_srvs.srv import Trigger

        err = self.watch.arm_error
        if not err or "sim" not in self.kinds or not self.alive("sim"):
            return ""
        self.recovered_errors.append(err)
        try:
            self.stack.call(Trigger, "/sim/clear_error", timeout_s=timeout_s)
        except Exception:  # noqa: BLE001 - reported by the caller through the error string
            return err + " (clear_error failed)"
        wait_for(lambda: self.watch.arm_error == "", 3.0)
        return err

    def alive(self, label: str) -> bool:
        p = self.stack.processes.get(label)
        return p is not None and p.poll() is None

    def set_param(self, node_name: str, name: str, value, timeout_s: float = 10.0) -> bool:
        from rcl_interfaces.msg import Parameter as PMsg
        from rcl_interfaces.srv import SetParameters
        from rclpy.parameter import Parameter

        client = self.watch.node.create_client(SetParameters, f"/{node_name}/set_parameters")
        try:
            if not client.wait_for_service(timeout_sec=timeout_s):
                return False
            req = SetParameters.Request(parameters=[Parameter(name, value=value).to_parameter_msg()])
            fut = client.call_async(req)
            ev = threading.Event()
            fut.add_done_callback(lambda _f: ev.set())
            if not ev.wait(timeout_s):
                return False
            res = fut.result()
            return bool(res and res.results and res.results[0].successful)
        finally:
            self.watch.node.destroy_client(client)

    # ------------------------------------------------------------------ inputs
    def send_demo_and_instruction(self, text: str = "touch the red cube") -> None:
        from std_msgs.msg import String

        self.watch.publisher(C.TOPIC_DEMO_PROCESSED).publish(processed_demo_msg())
        self.watch.publisher(C.TOPIC_INSTRUCTION).publish(String(data=text))

    def refresh_ctx(self) -> dict:
        with self.watch.lock:
            self.ctx["q"] = None if self.watch.js_q is None else self.watch.js_q.copy()
        self.ctx["now"] = self.watch.now()
        return self.ctx

    # ------------------------------------------------------------------ liveness ("alive and serving")
    def sim_serving(self, timeout_s: float = 5.0) -> bool:
        if "sim" not in self.kinds or not self.alive("sim"):
            return False
        n0 = self.watch.js_n
        return wait_for(lambda: self.watch.js_n >= n0 + 5, timeout_s)

    def controller_serving(self, timeout_s: float = 8.0) -> bool:
        """Alive, active, streaming, and a good chunk gets accepted."""
        if "controller" not in self.kinds or not self.alive("controller"):
            return False
        w = self.watch
        c0 = w.cmd_n
        if not wait_for(lambda: w.cmd_n >= c0 + 50 and w.ctrl.get("lifecycle") == "active", timeout_s):
            return False
        from vivla_ros.bench.hostile import good_trajectory

        acc0 = w.ctrl_stats().get("chunks_accepted", 0)
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            self.clear_sim_error()  # a timing error of the arm meanwhile (recorded): the controller refuses chunks
            ctx = self.refresh_ctx()
            if ctx["q"] is not None:
                # stamp 0: "now" on arrival, so a loaded machine's latency cannot make the good chunk stale
                w.publisher(C.TOPIC_ACTION_CHUNK).publish(good_trajectory(ctx["q"], 0.0, amplitude=0.02))
            if wait_for(lambda: w.ctrl_stats().get("chunks_accepted", 0) > acc0, min(1.5, timeout_s)):
                return True
        return False

    def ingest_serving(self, timeout_s: float = 8.0) -> bool:
        from std_msgs.msg import String

        if "ingest" not in self.kinds or not self.alive("ingest"):
            return False
        t0 = time.monotonic()
        self.watch.publisher(C.TOPIC_DEMO_CONTROL).publish(String(data="clear"))
        return wait_for(lambda: any(d.get("event") == "cleared" for d in self.watch.demo_since(t0)), timeout_s)

    def policy_serving(self, timeout_s: float = 10.0, need_chunks: bool = True) -> bool:
        """Alive, answers a good instruction, and (with demo + fresh inputs) publishes chunks again."""
        if "policy" not in self.kinds or not self.alive("policy"):
            return False
        t0 = time.monotonic()
        self.send_demo_and_instruction("touch the red cube")
        ok = wait_for(lambda: any(d.get("state") == "instruction" and "red cube" in str(d.get("detail"))
                                  for d in self.watch.policy_since(t0)), timeout_s)
        if ok and need_chunks:
            ok = wait_for(lambda: self.watch.chunks_since(t0) >= 1, timeout_s)
        return ok

    def serving(self, label: str, **kw) -> bool:
        return {"sim": self.sim_serving, "controller": self.controller_serving, "ingest": self.ingest_serving,
                "policy": self.policy_serving}[label](**kw)

    def limit_violations(self) -> int:
        """Command-stream violations (outside excluded windows) + sim position-limit errors."""
        w = self.watch
        with w.lock:
            wins = list(w.excluded_windows)
            n = sum(1 for v in w.monitor.violations if not any(a <= v.t <= b for a, b in wins))
        return n + len(w.limit_errors())

    def close(self) -> None:
        try:
            self.rss.close()
        finally:
            try:
                self.stack.stop()
            finally:
                self.watch.close()


# ================================================================================ hostile batches
SLOW_SERVING_S = 20.0  # the second look's deadline for a node that missed its first serving check


def hostile_batches(h: Harness, topics: list[str], batches: int, per_batch: int, seed: int = 0,
                    time_budget_s: float = 60.0, check_nodes: tuple[str, ...] | None = None) -> dict:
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
        out[topic] = {"sent": sent, "nodes_alive_after": alive, "subscribers": list(subs),
                      "all_batches_ok": ok_all, "arm_errors_recovered": arm_errors, "slow_checks": slow}
    return out


# ================================================================================ faults
def _fault(name: str, survived: bool, recovery_s: float | None, **detail) -> dict:
    return {"name": name, "survived": bool(survived),
            "recovery_s": None if recovery_s is None else round(float(recovery_s), 3), "detail": detail}


def _violations_during(h: Harness, fn) -> tuple[int, object]:
    v0 = h.limit_violations()
    res = fn()
    return h.limit_violations() - v0, res


def wait_tracking(h: Harness, timeout_s: float = 30.0) -> bool:
    return wait_for(lambda: h.watch.ctrl_state() == "tracking" and h.watch.chunks_since(time.monotonic() - 1) > 0,
                    timeout_s)


def fault_policy_killed(h: Harness, timeout_s: float = 60.0) -> dict:
    """SIGKILL the policy while the arm tracks its chunk; the arm stops within limits; a new policy resumes."""
    w = h.watch
    h.send_demo_and_instruction()
    if not wait_tracking(h, timeout_s):
        return _fault("policy_killed_mid_chunk", False, None, reason="policy chunks never tracked",
                      ctrl_state=w.ctrl_state(), policy=list(w.policy_since(0))[-3:])
    v0 = h.limit_violations()
    wait_for(lambda: w.cmd_last_dq is not None and float(np.max(np.abs(w.cmd_last_dq))) > 0.01, 5.0)
    speed_at_kill = float(np.max(np.abs(w.cmd_last_dq))) if w.cmd_last_dq is not None else 0.0
    moving_at_kill = speed_at_kill > 1e-4
    t_kill = time.monotonic()
    h.kill("policy")
    stopped = wait_for(lambda: w.ctrl_state() == "holding" and time.monotonic() - w.cmd_last_moving_wall > 0.2,
                       timeout_s=10.0)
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
    return _fault("policy_killed_mid_chunk", stopped and streaming and ok_resume and viol == 0, recovery,
                  moving_at_kill=moving_at_kill, speed_at_kill_rad_s=round(speed_at_kill, 4),
                  stop_after_kill_s=round(t_stop, 3), arm_stopped=stopped,
                  controller_kept_streaming=streaming, resumed_with_new_policy=ok_resume, limit_violations=viol)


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
        if wait_for(lambda: w.js_q is not None and abs(w.js_q[joint] - goal[joint]) < 0.03 and
                    w.ctrl_state() == "holding" and not w.arm_error, 3.0):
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
        return (q is not None and w.js_last_wall > t_restart and abs(q[0] - C.Q_HOME[0]) < 0.05
                and w.ctrl_stats().get("resyncs", 0) > r0)

    ok = wait_for(back, timeout_s)
    # the command stream must follow the new measured state (resynced), not the old position
    synced = ok and wait_for(lambda: w.cmd_last_q is not None and w.js_q is not None and
                             float(np.max(np.abs(w.cmd_last_q - w.js_q))) < 0.05, 10.0)
    recovery = time.monotonic() - t_restart if synced else None
    new_errors = [e for _, e in w.arm_errors[e0:]]
    viol = h.limit_violations() - v0
    serving = synced and h.controller_serving(timeout_s=10.0)
    return _fault("sim_restart", bool(synced and serving and viol == 0 and not new_errors), recovery,
                  moved_away_first=moved, resyncs=w.ctrl_stats().get("resyncs", 0) - r0, sim_errors=new_errors,
                  limit_violations=viol, controller_serving_after=serving)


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
        return _fault(f"chunks_{kind}", False, None, reason="controller not serving before the fault",
                      last_rejection=w.ctrl_last_rejection())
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
    return _fault(f"chunks_{kind}", serving and viol == 0, recovery, sent=k, limit_violations=viol,
                  accepted=st1.get("chunks_accepted", 0) - st0.get("chunks_accepted", 0),
                  rejected=st1.get("chunks_rejected", 0) - st0.get("chunks_rejected", 0),
                  points_dropped_late=st1.get("points_dropped_late", 0) - st0.get("points_dropped_late", 0),
                  out_of_order_rejected=st1.get("out_of_order", 0) - st0.get("out_of_order", 0),
                  last_rejection=w.ctrl_last_rejection(), sim_errors=w.limit_errors())


def fault_camera_stall(h: Harness, stall_s: float = 2.5, timeout_s: float = 30.0) -> dict:
    w = h.watch
    h.send_demo_and_instruction()
    if not wait_for(lambda: w.chunks_since(time.monotonic() - 1.0) > 0, timeout_s):
        return _fault("camera_stall", False, None, reason="no chunks before the stall")
    v0 = h.limit_violations()
    t0 = time.monotonic()
    if not h.set_param(C.NODE_SIM, "camera_rate", 0.0):
        return _fault("camera_stall", False, None, reason="could not stop the cameras")
    said = wait_for(lambda: any(d.get("state") == "holding" and "stale" in str(d.get("detail"))
                                for d in w.policy_since(t0)), stall_s + 5.0)
    time.sleep(stall_s)
    # the policy must have stopped publishing: no chunk in the last second of the stall
    quiet = w.chunks_since(time.monotonic() - 1.0) == 0
    arm_stopped = wait_for(lambda: w.ctrl_state() == "holding", 5.0)
    t_back = time.monotonic()
    h.set_param(C.NODE_SIM, "camera_rate", 10.0)
    resumed = wait_for(lambda: w.chunks_since(t_back) > 0, timeout_s)
    recovery = time.monotonic() - t_back if resumed else None
    viol = h.limit_violations() - v0
    return _fault("camera_stall", said and quiet and arm_stopped and resumed and viol == 0, recovery,
                  policy_said_stale=said, policy_quiet=quiet, arm_stopped=arm_stopped, resumed=resumed,
                  limit_violations=viol)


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
    return _fault("clock_stops", resumed and serving and viol == 0 and sent_while_stopped == 0, recovery,
                  commands_while_clock_stopped=sent_while_stopped, resumed=resumed, limit_violations=viol,
                  controller_serving_after=serving, sim_errors=w.limit_errors())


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
    proc = subprocess.Popen([sys.executable, "-c", _FLOOD, str(duration_s), str(msg_bytes)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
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
    return _fault("dds_load", all(alive.values()) and viol == 0, recovery,
                  flood=out.decode(errors="replace").strip()[-80:], joint_states_hz_under_load=round(js_rate, 1),
                  commands_hz_seen_under_load=round(cmd_rate, 1), command_gaps_seen=w.monitor.gaps - gaps0,
                  joint_state_stamp_gaps=w.js_stamp_gaps, chunks_under_load=w.chunks_since(0) - chunks0,
                  nodes_serving_after=alive, limit_violations=viol)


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
    return {"topic": C.TOPIC_ARM_ERROR, "sent": n + 1, "controller_serving_after": serving,
            "arm_in_error_at_start": arm_in_error_at_start,
            "command_limit_violations": viol, "commands_not_refereed": skipped,
            "arm_errors_caused": caused + [e for e in h.recovered_errors[e0:] if e not in caused],
            "note": "a spoofed arm error makes the controller follow the measured pose (a command discontinuity for "
                    "an arm that is not in error); mitigation: SROS2 permissions (only the robot driver may publish "
                    f"{C.TOPIC_ARM_ERROR})"}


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


def fault_checkpoints(work: Path, good: Path | None = None, in_process_only: bool = False,
                      h: Harness | None = None, node_timeout_s: float = 60.0) -> list[dict]:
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
        grew_mb = (proc.memory_info().rss - rss0) / 2 ** 20
        results.append(_fault(f"checkpoint_{name}", kind == "CheckpointError" and grew_mb < 500,
                              time.monotonic() - t0, error=err[:300], exception=kind, rss_growth_mb=round(grew_mb, 1)))
    if h is not None and not in_process_only and "policy" in h.kinds:
        results.append(_policy_node_on_bad_checkpoint(h, work / "bad" / "truncated", node_timeout_s))
    return results


def _policy_node_on_bad_checkpoint(h: Harness, bad: Path, timeout_s: float) -> dict:
    from vivla_ros.bringup import NodeSpec

    w = h.watch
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
    return _fault("checkpoint_corrupt_policy_node", exited and clear and arm_ok and back and viol == 0,
                  time.monotonic() - t1 if back else None, exit_code=proc.returncode, clear_error_in_log=clear,
                  exit_after_s=round(exit_after, 2), controller_serving=arm_ok,
                  good_policy_back=back, limit_violations=viol,
                  log_tail=log.strip().splitlines()[-1][:300] if log.strip() else "")


# ------------------------------------------------------------------------------------------ disk full
@contextmanager
def tiny_filesystem(size_kb: int = 512):
    """A tiny tmpfs (root) to fill; yields (path, how). Without root, yields (None, reason)."""
    d = Path(tempfile.mkdtemp(prefix="vivla_full_"))
    mounted = False
    try:
        if os.geteuid() == 0:
            r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_kb}k", "tmpfs", str(d)],
                               capture_output=True, text=True)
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
        proc = subprocess.Popen([sys.executable, "-m", "vivla_ros.cli", "record", "--out", str(out), "--root",
                                 str(root), "--duration", str(record_s)], env=env, stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, cwd=str(Path(__file__).resolve().parents[2]))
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
        return _fault("disk_full_recording", proc.returncode not in (0, None) and said and arm_ok and viol == 0,
                      el, exit_code=proc.returncode, error_reported=said, robot_kept_running=arm_ok,
                      limit_violations=viol, fs=how, output_tail=text.strip()[-300:])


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
    want = (lambda name: not only or name in only)
    faults: list[dict] = []
    hostile: dict = {}
    peak: dict[str, float] = {}
    violations = 0
    sim_errors: list[str] = []
    notes: list[str] = []
    arm_errors: list[dict] = []
    spoof: dict = {}
    spoof_violations = 0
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
                    hostile = hostile_batches(h, list(HOSTILE_TOPICS), batches, per_batch, seed=args.seed,
                                              time_budget_s=budget)
                    rss_after = dict(h.rss.sample())
                    notes.append("rss growth over the hostile batches (MB): " + json.dumps(
                        {k: round(rss_after.get(k, 0) - v, 1) for k, v in rss_before.items()}))
                if want("spoofing"):
                    notes.append("command stream before the spoofing case: " + json.dumps(h.watch.monitor.summary()))
                    spoof = spoofed_arm_error(h)
                    spoof_violations = spoof["command_limit_violations"]
                cases = [("policy_killed_mid_chunk", lambda: fault_policy_killed(h)),
                         ("camera_stall", lambda: fault_camera_stall(h)),
                         ("chunks_late", lambda: fault_chunk_timing(h, "late")),
                         ("chunks_out_of_order", lambda: fault_chunk_timing(h, "out_of_order")),
                         ("chunks_duplicated", lambda: fault_chunk_timing(h, "duplicated")),
                         ("chunks_10x_rate", lambda: fault_chunk_timing(h, "10x_rate")),
                         ("dds_load", lambda: fault_dds_load(h)),
                         ("checkpoint_corrupt_policy_node",
                          lambda: _policy_node_on_bad_checkpoint(h, _bad(work, ckpt), 120.0)),
                         ("disk_full_recording", lambda: fault_disk_full(h)),
                         ("sim_restart", lambda: fault_sim_restart(h))]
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
                notes.append(f"command stream at the end (the spoofing case's violations included in these "
                             f"counters, not in limit_violations): {json.dumps(h.watch.monitor.summary())}; resyncs seen "
                             f"{h.watch.cmd_resyncs}; commands not refereed while the arm was in error "
                             f"{h.watch.cmds_during_arm_error}")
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
        "arm_errors": {"count": len(sim_errors),
                       "position_or_start_pose": sum(any(k in e for k in SIM_LIMIT_ERRORS) for e in sim_errors),
                       "timing": sum(any(k in e for k in SIM_TIMING_ERRORS) for e in sim_errors),
                       "first": [e[:200] for e in sim_errors[:8]]},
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
