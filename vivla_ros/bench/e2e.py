"""``vivla bench e2e --json``: camera frame to first smoothed command, over a run of the whole stack in sim.

The stack (sim, controller, ingest, policy) runs as child processes through the launch-free bring-up, all on
the wall clock (the sim at real time, not lockstep), with a demo published on ``/demo/video`` as an operator
would. A probe node measures, per chunk on ``/vivla/action_chunk``:

* ``e2e_ms``: from the chunk's ``header.stamp`` (the policy node's reception time of the oldest camera frame /
  joint state it used) to the first ``/franka/joint_command`` cycle (its stamp) after the chunk reached the probe;
* ``chunk_hz``: chunks per second; ``obs_age_ms_p95`` from the policy node's ``/diagnostics`` (observation age
  when its chunk was published).

Baseline in the same run: the same checkpoint's ``predict_chunk`` called in this process on the same image
size (``inference_ms_p50``); ``e2e_over_inference`` says what the DDS pipeline, scheduling and smoothing add.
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
    p.add_argument("--checkpoint", default="", help="policy checkpoint (default: the shipped tiny one)")
    p.add_argument("--task", default=None, help="task (default: the first unseen task)")
    p.add_argument("--image-size", dest="image_size", type=int, default=64, help="camera size, px (default 64)")
    p.add_argument("--camera-rate", dest="camera_rate", type=float, default=15.0, help="camera Hz (default 15)")
    p.add_argument("--repeats", type=int, default=20, help="in-process inference calls for the baseline")


def _pct(x, q) -> float | None:
    return float(np.percentile(np.asarray(x), q)) if len(x) else None


class _Probe:
    def __init__(self, node):
        from diagnostic_msgs.msg import DiagnosticArray
        from sensor_msgs.msg import JointState
        from trajectory_msgs.msg import JointTrajectory

        self.node = node
        self._lock = threading.Lock()
        self.pending: list[tuple[float, float]] = []  # (chunk stamp, arrival at the probe) awaiting a command
        self.e2e_ms: list[float] = []
        self.chunk_times: list[float] = []
        self.obs_age_p95: list[float] = []
        self.commands = 0
        node.create_subscription(JointTrajectory, C.TOPIC_ACTION_CHUNK, self._on_chunk, 10)
        node.create_subscription(JointState, C.TOPIC_JOINT_COMMAND, self._on_cmd, 1000)
        node.create_subscription(DiagnosticArray, C.TOPIC_DIAGNOSTICS, self._on_diag, 10)

    def _now(self) -> float:
        return self.node.get_clock().now().nanoseconds * 1e-9

    def _on_chunk(self, msg) -> None:
        with self._lock:
            self.pending.append((msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec, self._now()))
            self.chunk_times.append(self._now())

    def _on_cmd(self, msg) -> None:
        # the controller stamps each command with its 1 kHz cycle time: the first cycle after the chunk reached
        # the probe closes the measurement (a backlog in the probe's own command queue does not count)
        t_cmd = msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec
        with self._lock:
            self.commands += 1
            while self.pending and t_cmd >= self.pending[0][1]:
                stamp, _arrival = self.pending.pop(0)
                self.e2e_ms.append((t_cmd - stamp) * 1e3)

    def _on_diag(self, msg) -> None:
        for st in msg.status:
            if st.hardware_id == "vivla_policy":
                for kv in st.values:
                    if kv.key == "obs_age_ms_p95":
                        with self._lock:
                            self.obs_age_p95.append(float(kv.value))


def _baseline_inference_ms(checkpoint: Path, image_size: int, repeats: int) -> float:
    import torch

    from models.policy.inference import ViVLAPolicy

    torch.set_num_threads(1)
    pol = ViVLAPolicy.from_checkpoint(checkpoint)
    rng = np.random.default_rng(0)
    demo = rng.integers(0, 255, (16, image_size, image_size, 3), dtype=np.uint8)
    obs = {"agentview": rng.integers(0, 255, (image_size, image_size, 3), dtype=np.uint8),
           "wrist": rng.integers(0, 255, (image_size, image_size, 3), dtype=np.uint8),
           "joint_positions": np.array(list(C.Q_HOME) + [0.02, 0.02])}
    pol.predict_chunk(demo, obs, "warm up")
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        pol.predict_chunk(demo, obs, "touch the red cube")
        ts.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(ts))


def run(args) -> dict:
    from vivla_ros.bringup import NodeSpec, Stack
    from vivla_ros.oneshot import OneShotConfig, expert_video, policy_demo_settings
    from vivla_ros.publish_demo import DemoPublisher

    cfg = OneShotConfig(task=args.task, checkpoint=args.checkpoint, image_size=args.image_size)
    settings = policy_demo_settings(cfg.checkpoint_dir)
    frames, what = expert_video(cfg, args.image_size)
    specs = [
        NodeSpec("sim", params={"task": cfg.task_name, "seed": 0, "real_time_factor": 1.0,
                                "image_width": args.image_size, "image_height": args.image_size,
                                "camera_rate": float(args.camera_rate)}),
        NodeSpec("controller"),
        NodeSpec("ingest", params={"fps": settings["fps"], "height": settings["image_size"],
                                   "width": settings["image_size"], "preprocess": settings["preprocess"]}),
        NodeSpec("policy", params={"checkpoint": str(cfg.checkpoint_dir), "require_demo": True,
                                   "demo_fps": settings["fps"], "action_rate_hz": settings["fps"]}),
    ]
    with tempfile.TemporaryDirectory() as logs, Stack(specs, mode="process", timeout_s=180, log_dir=logs) as stack:
        probe = _Probe(stack.node)
        pub = DemoPublisher(stack.node)
        if not pub.wait_for_subscribers(30):
            raise RuntimeError("ingest node not subscribed to /demo/video")
        pub.publish_frames(frames, speed=0.0)
        result = pub.wait_result(60)
        if not result or result.get("event") != "published":
            raise RuntimeError(f"demo not accepted: {result}")
        time.sleep(2.0)  # warm-up: first chunks include model warm-up
        with probe._lock:
            probe.e2e_ms.clear()
            probe.chunk_times.clear()
            probe.obs_age_p95.clear()
        time.sleep(args.duration)
        with probe._lock:
            e2e, chunks, ages, cmds = list(probe.e2e_ms), list(probe.chunk_times), list(probe.obs_age_p95), probe.commands
    chunk_hz = (len(chunks) - 1) / (chunks[-1] - chunks[0]) if len(chunks) > 1 else 0.0
    inference = _baseline_inference_ms(cfg.checkpoint_dir, args.image_size, args.repeats)
    p50 = _pct(e2e, 50)
    return {
        "e2e_ms_p50": p50, "e2e_ms_p95": _pct(e2e, 95), "chunk_hz": chunk_hz,
        "obs_age_ms_p95": max(ages) if ages else None, "chunks": len(chunks), "commands_seen": cmds,
        "inference_ms_p50": inference, "e2e_over_inference": (p50 / inference) if p50 and inference else None,
        "duration_s": args.duration, "image_size": args.image_size, "camera_rate": args.camera_rate,
        "task": cfg.task_name, "demo": what, "checkpoint": str(cfg.checkpoint_dir),
    }


def main(args) -> int:
    res = run(args)
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        print(f"e2e p50 {res['e2e_ms_p50']:.1f} ms, p95 {res['e2e_ms_p95']:.1f} ms, chunks {res['chunk_hz']:.2f} Hz, "
              f"obs age p95 {res['obs_age_ms_p95']} ms; in-process inference p50 {res['inference_ms_p50']:.1f} ms "
              f"(e2e/inference {res['e2e_over_inference']:.2f})")
    return 0


if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="vivla bench e2e")
    add_arguments(parser)
    raise SystemExit(main(parser.parse_args()))
