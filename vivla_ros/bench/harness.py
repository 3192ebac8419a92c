"""The stack under test and its referee, for ``vivla bench reliability``, ``vivla bench soak`` and the tests.

* :class:`Watch`: a node in this process (its own context, an executor on a thread) that records over real DDS
  every command on ``/franka/joint_command`` (refereed by ``vivla_ros.core.limit_monitor.CommandLimitMonitor``
  against the Franka limits, independently of the controller), the joint states, the sim's ``/franka/error``,
  the status topics and the chunks;
* :class:`Harness`: a process-mode stack (``vivla_ros.bringup.Stack``) in a private ROS domain, with a watch and an
  RSS sampler, whose nodes can be killed, restarted and asked whether they serve;
* helpers: a tiny policy checkpoint, a processed-demo message, bounded waits.

The faults themselves are in ``vivla_ros.bench.reliability``.
"""

from __future__ import annotations

import json
import math
import os
import random
import threading
import time
from collections import deque
from pathlib import Path
from typing import Callable

import numpy as np

from vivla_ros import constants as C
from vivla_ros.core.limit_monitor import CommandLimitMonitor
from vivla_ros.qos import LATCHED_QOS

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
        latched = QoSProfile(
            depth=10, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL
        )
        n = self.node
        # the arm's error first, then its states, then the commands: of messages ready in the same wait the
        # executor takes them in this order, and a command may be the controller's answer to either
        n.create_subscription(
            String,
            C.TOPIC_ARM_ERROR,
            self._on_err,
            LATCHED_QOS,
        )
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
            if (
                self.trust_arm_error
                and not np.any(dq)
                and self.cmd_last_q is not None
                and np.any(q != self.cmd_last_q)
                and self._measured_recently(q)
            ):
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
        h = self.js_hist[: min(self.js_n, JS_HISTORY)]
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
                mb = psutil.Process(proc.pid).memory_info().rss / 2**20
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


def stack_specs(
    kinds: tuple[str, ...],
    checkpoint: str | None,
    *,
    sim_time: bool = False,
    controller_params: dict | None = None,
    policy_params: dict | None = None,
    sim_params: dict | None = None,
):
    from vivla_ros.bringup import NodeSpec

    specs = []
    if "sim" in kinds:
        specs.append(
            NodeSpec(
                "sim",
                params={
                    "camera_rate": 10.0,
                    "image_width": 64,
                    "image_height": 64,
                    "clock_period_steps": 1 if sim_time else 10,
                    **(sim_params or {}),
                },
                ros_args=("--log-level", "error"),
            )
        )
    if "controller" in kinds:
        specs.append(
            NodeSpec(
                "controller",
                params={"watchdog_timeout": 0.5, "use_sim_time": sim_time, **(controller_params or {})},
                ros_args=("--log-level", "error"),
            )
        )
    if "ingest" in kinds:
        specs.append(
            NodeSpec(
                "ingest",
                params={"preprocess": "identity", "height": 64, "width": 64, "end_gap_s": 0.0},
                ros_args=("--log-level", "error"),
            )
        )
    if "policy" in kinds:
        specs.append(
            NodeSpec(
                "policy",
                params={
                    "checkpoint": str(checkpoint),
                    "max_obs_age_s": 1.5,
                    "replan_fraction": 0.5,
                    "use_sim_time": sim_time,
                    **(policy_params or {}),
                },
                ros_args=("--log-level", "error"),
            )
        )
    return specs


class Harness:
    """A process-mode stack + watch + RSS sampler; ``kill``/``restart`` single nodes."""

    def __init__(
        self,
        kinds=("sim", "controller", "ingest", "policy"),
        checkpoint: str | None = None,
        timeout_s: float = 90.0,
        log_dir: str | None = None,
        **spec_kw,
    ):
        from vivla_ros.bringup import Stack

        private_domain()
        self.kinds = tuple(kinds)
        self.checkpoint = checkpoint
        self.specs = {s.label: s for s in stack_specs(self.kinds, checkpoint, **spec_kw)}
        self.watch = Watch()
        self.stack = Stack(
            list(self.specs.values()), mode="process", timeout_s=timeout_s, log_dir=log_dir, stop_timeout_s=5.0
        )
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
        ok = wait_for(
            lambda: any(
                d.get("state") == "instruction" and "red cube" in str(d.get("detail"))
                for d in self.watch.policy_since(t0)
            ),
            timeout_s,
        )
        if ok and need_chunks:
            ok = wait_for(lambda: self.watch.chunks_since(t0) >= 1, timeout_s)
        return ok

    def serving(self, label: str, **kw) -> bool:
        return {
            "sim": self.sim_serving,
            "controller": self.controller_serving,
            "ingest": self.ingest_serving,
            "policy": self.policy_serving,
        }[label](**kw)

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
