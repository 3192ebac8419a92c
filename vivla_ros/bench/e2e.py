"""``vivla bench e2e --json``: camera frame to first smoothed command, over a run of the whole stack in sim.

The stack (sim, controller, ingest, policy) runs on the wall clock (the sim at real time, not lockstep), with a
demo published on ``/demo/video`` as an operator would, once per bring-up layout, in the same run:

* ``container`` (the default bring-up of ``vivla demo``): sim, ingest and policy composed in one child process on
  one executor (``vivla node container sim,ingest,policy``), the 1 kHz controller in a process of its own;
* ``process`` (the old layout): a child process per node.

A probe node measures, per chunk on ``/vivla/action_chunk``:

* ``e2e_ms``: from the chunk's ``header.stamp`` (the policy node's reception time of the oldest camera frame /
  joint state it used) to the controller's acceptance of it (``chunk_ages_ms`` in ``/franka/controller_status``;
  its next 1 kHz cycle follows the chunk); ``--command-probe`` also times it to the first ``/franka/joint_command``
  cycle after the chunk reached the probe (``command_e2e_ms``), at the cost of a 1 kHz Python subscriber;
* ``obs_age_ms``: from the chunk's stamp to its arrival at the probe (the age of the observation it acts on when
  it can act); ``policy_obs_age_ms_p95``: the policy node's own figure (``/diagnostics``, its last 200 chunks);
* ``chunk_hz``: chunks per second;
* ``command_stream``: the sim's counters of the 1 kHz command stream over the window (its ``/diagnostics``):
  commands received, gaps in their stamps and the cycles missing in them (``missed_cycle_fraction``, target at
  most 0.001), holds skipped and queue overflows while it was behind, the most commands waiting.

The top-level figures are those of the first layout measured (``--layouts``, default ``container,process``);
``layouts`` holds each layout's, ``process_over_container`` the ratios. Baseline in the same run: the same
checkpoint's ``predict_chunk`` called in this process on a real sim frame (``inference_ms_p50``);
``e2e_over_inference`` says what the DDS pipeline, scheduling and smoothing add.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from vivla_ros import constants as C


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="print only the JSON object")
    p.add_argument("--duration", type=float, default=20.0, help="wall seconds of measured run (default 20)")
    p.add_argument("--checkpoint", default="", help="policy checkpoint (default: the shipped token policy)")
    p.add_argument("--task", default=None, help="task (default: the first unseen task)")
    p.add_argument(
        "--image-size",
        dest="image_size",
        type=int,
        default=None,
        help="camera size, px (default: the checkpoint's image size)",
    )
    p.add_argument("--camera-rate", dest="camera_rate", type=float, default=15.0, help="camera Hz (default 15)")
    p.add_argument(
        "--joint-state-rate",
        dest="joint_state_rate",
        type=float,
        default=None,
        help="/joint_states Hz of the sim (default: the sim's)",
    )
    p.add_argument("--repeats", type=int, default=20, help="in-process inference calls for the baseline")
    p.add_argument(
        "--policy-threads",
        dest="policy_threads",
        type=int,
        default=1,
        help="torch threads of the policy node (its parameter threads; default 1)",
    )
    p.add_argument(
        "--log-dir",
        dest="log_dir",
        default=None,
        help="keep the nodes' logs under DIR/<layout>/ (default: a temporary folder)",
    )
    p.add_argument(
        "--command-probe",
        dest="command_probe",
        action="store_true",
        help="also subscribe to the 1 kHz commands here and time chunk -> first command after it "
        "(command_e2e_ms_*; costs the stack under test a good part of a core)",
    )
    p.add_argument(
        "--compose",
        default="ingest,policy",
        help="nodes the container layout puts in one process (default ingest,policy; the sim's 1 kHz "
        "physics thread shares the GIL badly: sim,ingest,policy measured a 2.5x worse e2e p95)",
    )
    p.add_argument(
        "--layouts",
        default="container,process",
        help="bring-up layouts to measure, in order, comma-separated: container, process "
        "(default container,process; the first gives the top-level figures)",
    )


def _pct(x, q) -> float | None:
    return float(np.percentile(np.asarray(x), q)) if len(x) else None


class _Probe:
    """What the bench reads: chunks (arrival), the controller's status (its acceptance of each chunk) and the
    policy's diagnostics; with ``commands`` also every 1 kHz command (a Python subscriber at 1 kHz costs a good part
    of a core here, which the stack under test then lacks: off by default)."""

    def __init__(self, node, commands: bool = False):
        from diagnostic_msgs.msg import DiagnosticArray
        from sensor_msgs.msg import JointState
        from std_msgs.msg import String
        from trajectory_msgs.msg import JointTrajectory

        from sim_bridge.node import LATCHED_QOS
        from vivla_ros.nodes.controller_node import STATUS_QOS

        self.node = node
        self._lock = threading.Lock()
        self.pending: list[tuple[float, float]] = []  # (chunk stamp, arrival at the probe) awaiting a command
        self.e2e_ms: list[float] = []  # chunk stamp -> the controller's acceptance (its status)
        self._seen: set[int] = set()
        self.command_e2e_ms: list[float] = []  # chunk stamp -> first command cycle after its arrival here
        self.chunk_times: list[float] = []
        self.obs_age_p95: list[float] = []
        self.obs_age_ms: list[float] = []  # chunk arrival at the probe - chunk stamp
        self.policy_diag: dict[str, float] = {}  # the policy node's last /diagnostics values
        self.sim_diag: dict[str, float] = {}  # the sim's last command-stream counters (/diagnostics)
        self.sim_queued_max = 0.0  # most commands waiting in the sim, since clear()
        self.commands = 0
        self.controller: dict = {}  # the controller's refusals (last status)
        self.arm_errors: list[str] = []

        node.create_subscription(JointTrajectory, C.TOPIC_ACTION_CHUNK, self._on_chunk, 10)
        node.create_subscription(String, C.TOPIC_CONTROLLER_STATUS, self._on_status, STATUS_QOS)
        node.create_subscription(DiagnosticArray, C.TOPIC_DIAGNOSTICS, self._on_diag, 10)
        node.create_subscription(String, C.TOPIC_ARM_ERROR, self._on_arm_error, LATCHED_QOS)
        if commands:
            node.create_subscription(JointState, C.TOPIC_JOINT_COMMAND, self._on_cmd, 1000)

    def _now(self) -> float:
        return self.node.get_clock().now().nanoseconds * 1e-9

    def clear(self) -> None:
        with self._lock:
            for x in (self.e2e_ms, self.command_e2e_ms, self.chunk_times, self.obs_age_p95, self.obs_age_ms):
                x.clear()
            self.sim_queued_max = 0.0

    def _on_chunk(self, msg) -> None:
        now = self._now()
        stamp = msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec
        with self._lock:
            self.pending.append((stamp, now))
            self.chunk_times.append(now)
            self.obs_age_ms.append((now - stamp) * 1e3)

    def _on_status(self, msg) -> None:
        try:
            st = json.loads(msg.data)
            ages = st.get("chunk_ages_ms", [])
        except (ValueError, AttributeError):
            return
        with self._lock:
            self.controller = {
                "chunks_rejected": st.get("stats", {}).get("chunks_rejected"),
                "last_rejection": st.get("last_rejection"),
            }
            for seq, ms in ages:
                if int(seq) not in self._seen:
                    self._seen.add(int(seq))
                    self.e2e_ms.append(float(ms))

    def _on_arm_error(self, msg) -> None:
        if msg.data:
            with self._lock:
                if msg.data not in self.arm_errors:
                    self.arm_errors.append(msg.data)

    def _on_cmd(self, msg) -> None:
        # the controller stamps each command with its 1 kHz cycle time: the first cycle after the chunk reached
        # the probe closes the measurement (a backlog in the probe's own command queue does not count)
        t_cmd = msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec
        with self._lock:
            self.commands += 1
            while self.pending and t_cmd >= self.pending[0][1]:
                stamp, _arrival = self.pending.pop(0)
                self.command_e2e_ms.append((t_cmd - stamp) * 1e3)

    def _on_diag(self, msg) -> None:
        for st in msg.status:
            if st.hardware_id == "vivla_sim":
                with self._lock:
                    self.sim_diag = {kv.key: float(kv.value) for kv in st.values}
                    self.sim_queued_max = max(self.sim_queued_max, self.sim_diag.get("queued_max", 0.0))
            if st.hardware_id == "vivla_policy":
                values = {kv.key: float(kv.value) for kv in st.values}
                with self._lock:
                    self.policy_diag = values
                    if "obs_age_ms_p95" in values:
                        self.obs_age_p95.append(values["obs_age_ms_p95"])


def _stream_delta(before: dict, after: dict) -> dict:
    """The sim's command-stream counters over the measured window; ``missed_cycle_fraction``: cycles missing from
    the 1 kHz stamps the sim received, over received + missing (target at most 0.001)."""
    keys = ("commands_received", "stamp_gaps", "missing_cycles", "held_commands_skipped", "queue_overflows")
    if not before or not after:
        return {"error": "no /diagnostics from the sim in the window"}
    out = {k: int(after.get(k, 0) - before.get(k, 0)) for k in keys}
    n = out["commands_received"] + out["missing_cycles"]
    out["missed_cycle_fraction"] = out["missing_cycles"] / n if n else None
    out["queued_max"] = int(after.get("queued_max", 0))
    return out


def _baseline_inference_ms(checkpoint: Path, image_size: int, repeats: int) -> float:
    """Median ms of one ``predict_chunk`` in this process: the token policy on a real sim frame + depth (the demo's
    flow cached, as in the node), or the legacy pixel policy on noise images."""
    import torch

    from models.tokenpolicy.io import KIND as TOKEN_KIND, checkpoint_kind

    if checkpoint_kind(checkpoint) == TOKEN_KIND:
        from vivla_ros.bench.policy import bench_token_policy

        torch.set_num_threads(1)
        return float(bench_token_policy(str(checkpoint), repeats, warmup=2)["chunk_ms_p50"])
    from models.policy.inference import ViVLAPolicy

    torch.set_num_threads(1)
    pol = ViVLAPolicy.from_checkpoint(checkpoint)
    rng = np.random.default_rng(0)
    demo = rng.integers(0, 255, (16, image_size, image_size, 3), dtype=np.uint8)
    obs = {
        "agentview": rng.integers(0, 255, (image_size, image_size, 3), dtype=np.uint8),
        "wrist": rng.integers(0, 255, (image_size, image_size, 3), dtype=np.uint8),
        "joint_positions": np.array(list(C.Q_HOME) + [0.02, 0.02]),
    }
    pol.predict_chunk(demo, obs, "warm up")
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        pol.predict_chunk(demo, obs, "touch the red cube")
        ts.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(ts))


def _sim_clock(stack) -> tuple[float, float]:
    """(wall, sim time) now, from one joint state (a short-lived subscription: 250 Hz would load this process)."""
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import JointState

    msg = stack.wait_for_message(C.TOPIC_JOINT_STATES, JointState, timeout_s=5.0, qos=qos_profile_sensor_data)
    return time.monotonic(), msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec


LAYOUTS = ("container", "process")
#: figures compared between layouts
FIGURES = ("e2e_ms_p50", "e2e_ms_p95", "obs_age_ms_p95", "chunk_hz")


def measure_layout(layout: str, args, cfg, settings: dict, frames: list, image_size: int) -> dict:
    """Bring the stack up in ``layout``, publish the demo, measure for ``args.duration`` wall seconds."""
    from vivla_ros.bringup import NodeSpec, Stack
    from vivla_ros.publish_demo import DemoPublisher

    specs = [
        NodeSpec(
            "sim",
            params={
                "task": cfg.task_name,
                "seed": 0,
                "real_time_factor": 1.0,
                "image_width": image_size,
                "image_height": image_size,
                "camera_rate": float(args.camera_rate),
                **({"joint_state_rate": float(args.joint_state_rate)} if args.joint_state_rate else {}),
            },
        ),
        NodeSpec("controller"),
        NodeSpec(
            "ingest",
            params={
                "fps": settings["fps"],
                "height": settings["image_size"],
                "width": settings["image_size"],
                "preprocess": settings["preprocess"],
            },
        ),
        NodeSpec(
            "policy",
            params={
                "checkpoint": str(cfg.checkpoint_dir),
                "require_demo": True,
                "threads": int(args.policy_threads),
                "demo_fps": settings["fps"],
                "action_rate_hz": settings["fps"],
            },
        ),
    ]
    compose = tuple(x.strip() for x in args.compose.split(",") if x.strip()) if layout == "container" else ()
    with (
        tempfile.TemporaryDirectory() as tmp,
        Stack(
            specs,
            mode="process",
            timeout_s=180,
            log_dir=Path(args.log_dir) / layout if args.log_dir else tmp,
            compose=compose,
            num_threads=1,
        ) as stack,
    ):
        probe = _Probe(stack.node, commands=args.command_probe)
        pub = DemoPublisher(stack.node)
        if not pub.wait_for_subscribers(30):
            raise RuntimeError("ingest node not subscribed to /demo/video")
        pub.publish_frames(frames, speed=0.0)
        result = pub.wait_result(60)
        if not result or result.get("event") != "published":
            raise RuntimeError(f"demo not accepted: {result}")
        time.sleep(2.0)  # warm-up: first chunks include model warm-up
        probe.clear()
        clock0 = _sim_clock(stack)
        with probe._lock:
            errors0 = len(probe.arm_errors)
            stream0 = dict(probe.sim_diag)
        time.sleep(args.duration)
        time.sleep(1.2)  # the controller's status on the last chunks, the sim's next counters
        with probe._lock:
            stream1 = dict(probe.sim_diag, queued_max=probe.sim_queued_max)
            e2e, chunks, cmds = list(probe.e2e_ms), list(probe.chunk_times), probe.commands
            ages, node_ages, diag = list(probe.obs_age_ms), list(probe.obs_age_p95), dict(probe.policy_diag)
            cmd_e2e = list(probe.command_e2e_ms)
            controller = dict(probe.controller)
            arm_errors = probe.arm_errors[errors0:]
        clock1 = _sim_clock(stack)
    sim_rtf = (clock1[1] - clock0[1]) / (clock1[0] - clock0[0]) if clock0 and clock1 and clock1[0] > clock0[0] else None
    chunk_hz = (len(chunks) - 1) / (chunks[-1] - chunks[0]) if len(chunks) > 1 else 0.0
    out = {
        "e2e_ms_p50": _pct(e2e, 50),
        "e2e_ms_p95": _pct(e2e, 95),
        "chunk_hz": chunk_hz,
        "obs_age_ms_p50": _pct(ages, 50),
        "obs_age_ms_p95": _pct(ages, 95),
        "policy_obs_age_ms_p95": node_ages[-1] if node_ages else None,
        "chunks": len(chunks),
        "chunks_accepted": len(e2e),
        "controller": controller,
        "arm_errors": arm_errors,
        "sim_real_time_factor": sim_rtf,
        "policy_diagnostics": diag,
        "command_stream": _stream_delta(stream0, stream1),
    }
    if args.command_probe:
        out.update(
            {"command_e2e_ms_p50": _pct(cmd_e2e, 50), "command_e2e_ms_p95": _pct(cmd_e2e, 95), "commands_seen": cmds}
        )
    return out


def run(args) -> dict:
    from vivla_ros.oneshot import OneShotConfig, expert_video, policy_demo_settings

    layouts = [x.strip() for x in str(args.layouts).split(",") if x.strip()]
    bad = [x for x in layouts if x not in LAYOUTS]
    if not layouts or bad:
        raise ValueError(f"--layouts must name some of {LAYOUTS}, got {args.layouts!r}")
    cfg = OneShotConfig(task=args.task, checkpoint=args.checkpoint, image_size=args.image_size)
    settings = policy_demo_settings(cfg.checkpoint_dir)
    image_size = int(args.image_size or settings["image_size"])
    frames, what = expert_video(cfg, max(image_size, 128))
    per = {layout: measure_layout(layout, args, cfg, settings, frames, image_size) for layout in layouts}
    inference = _baseline_inference_ms(cfg.checkpoint_dir, image_size, args.repeats)
    top = per[layouts[0]]
    res = {
        **top,
        "layout": layouts[0],
        "inference_ms_p50": inference,
        "e2e_over_inference": (top["e2e_ms_p50"] / inference) if top["e2e_ms_p50"] and inference else None,
        "layouts": per,
    }
    if "container" in per and "process" in per:
        res["process_over_container"] = {
            k: (per["process"][k] / per["container"][k]) if per["process"][k] and per["container"][k] else None
            for k in FIGURES
        }
    res.update(
        {
            "duration_s": args.duration,
            "image_size": image_size,
            "camera_rate": args.camera_rate,
            "policy_threads": args.policy_threads,
            "task": cfg.task_name,
            "demo": what,
            "checkpoint": str(cfg.checkpoint_dir),
        }
    )
    return res


def main(args) -> int:
    res = run(args)
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        for layout, r in res["layouts"].items():
            print(
                f"{layout:9s}: e2e p50 {r['e2e_ms_p50']} ms, p95 {r['e2e_ms_p95']} ms, "
                f"chunks {r['chunk_hz']:.2f} Hz, "
                f"obs age p95 {r['obs_age_ms_p95']} ms"
            )
        print(f"in-process inference p50 {res['inference_ms_p50']:.1f} ms (e2e/inference {res['e2e_over_inference']})")
    return 0


if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="vivla bench e2e")
    add_arguments(parser)
    raise SystemExit(main(parser.parse_args()))
