"""``vivla bench latched --json``: how late latched messages arrive when DDS loses a sample, per DDS profile.

The ingest publishes a demo's flow, overlay and processed demo (latched: reliable, transient local) within 0.1 s
of each other, to readers (the policy, the recorder) that also take the 1 kHz command stream. When Fast DDS loses
one of those samples, the reader learns of it from the writer's next heartbeat: 3 s by default. That is how the
flow reached the policy 2.9-3.0 s late in some `vivla demo` runs (docs/latency.md).

This bench rebuilds that traffic without the stack, once per profile, in the same run:
- one writer process: a 1 kHz stream of small reliable messages and, every ``--gap`` s, a burst of three latched
  messages (3 MB, 300 KB, 60 KB);
- ``--readers`` reader processes: each takes the three latched topics and the stream, and spends 1.5 ms on each
  stream message (a busy reader);
- ``--hogs`` busy-loop processes beside them (default 2: the stack keeps this 2-core host's cores busy);
- profiles: ``fastdds_default`` (no profile file) and ``vivla`` (``vivla_ros/fastdds_profiles.xml``: reliable
  writers heartbeat every 100 ms).

Keys per profile: ``deliveries`` of ``expected``, ``late`` (deliveries more than ``--late`` s after publishing),
``missing``, ``delay_ms_p50`` / ``p99`` / ``max``. ``late_ratio``: late deliveries with the stack's profile over
those without it. A lost sample is rare: expect a few per hundred deliveries, so compare counts over a run of
several bursts, not one delivery.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from dataclasses import asdict, dataclass

import numpy as np

from vivla_ros.dds import PROFILES_ENV, PROFILES_FILE

#: the latched topics of one burst and their payload sizes (bytes): a processed demo, an overlay, a flow
TOPICS = {
    "/vivla_bench/latched_big": 3_000_000,
    "/vivla_bench/latched_mid": 300_000,
    "/vivla_bench/latched_small": 60_000,
}
STREAM_TOPIC = "/vivla_bench/stream"
PROFILES = ("fastdds_default", "vivla")


@dataclass
class LatchedBenchConfig:
    """The traffic of one profile's run."""

    #: reader processes
    readers: int = 3
    #: bursts of three latched messages
    bursts: int = 8
    #: s between bursts (the 1 kHz stream runs throughout)
    gap_s: float = 3.5
    #: s after publishing beyond which a delivery counts as late
    late_s: float = 0.5
    #: s the writer waits for discovery before the first burst
    settle_s: float = 3.0
    #: busy-loop processes beside the traffic (the stack's sim and policy keep the cores busy; an idle host
    #: seldom loses a sample)
    hogs: int = 2

    def __post_init__(self) -> None:
        if self.readers < 1 or self.bursts < 1:
            raise ValueError(f"need readers >= 1 and bursts >= 1, got {self.readers!r}, {self.bursts!r}")
        if self.hogs < 0:
            raise ValueError(f"hogs must be >= 0, got {self.hogs!r}")
        if not (self.gap_s > self.late_s > 0 and self.settle_s >= 0):
            raise ValueError(f"need gap_s > late_s > 0 and settle_s >= 0, got {self.gap_s!r}, {self.late_s!r}")


def _writer(cfg: LatchedBenchConfig) -> None:
    import rclpy
    from std_msgs.msg import String

    from vivla_ros.qos import COMMAND_QOS, LATCHED_QOS

    rclpy.init()
    node = rclpy.create_node(f"vivla_bench_latched_writer_{os.getpid()}")
    pubs = {t: node.create_publisher(String, t, LATCHED_QOS) for t in TOPICS}
    stream = node.create_publisher(String, STREAM_TOPIC, COMMAND_QOS)
    tick = String(data="y" * 200)

    def run_stream(seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            stream.publish(tick)
            time.sleep(0.0008)

    run_stream(cfg.settle_s)
    for k in range(cfg.bursts):
        for topic, size in TOPICS.items():
            pubs[topic].publish(String(data=f"{k}|{time.time():.6f}|" + "x" * size))
        run_stream(cfg.gap_s)
    node.destroy_node()
    rclpy.shutdown()


def _reader(seconds: float) -> None:
    import rclpy
    from std_msgs.msg import String

    from vivla_ros.qos import COMMAND_QOS, LATCHED_QOS

    rclpy.init()
    node = rclpy.create_node(f"vivla_bench_latched_reader_{os.getpid()}")

    def on_latched(topic):
        def cb(msg) -> None:
            k, stamp, _ = msg.data.split("|", 2)
            print(json.dumps({"topic": topic, "burst": int(k), "delay_s": time.time() - float(stamp)}), flush=True)

        return cb

    for topic in TOPICS:
        node.create_subscription(String, topic, on_latched(topic), LATCHED_QOS)
    node.create_subscription(String, STREAM_TOPIC, lambda _m: time.sleep(0.0015), COMMAND_QOS)
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=0.05)
    node.destroy_node()
    rclpy.shutdown()


def run_profile(profile: str, cfg: LatchedBenchConfig) -> dict:
    """One run of the traffic with ``profile``'s DDS settings -> its keys."""
    env = dict(os.environ)
    env.pop(PROFILES_ENV, None)
    if profile == "vivla":
        env[PROFILES_ENV] = str(PROFILES_FILE)
    me = [sys.executable, "-m", "vivla_ros.bench.latched"]
    # the readers outlive the last burst by 7 s: a sample resent on the default 3 s heartbeat still counts as late,
    # not as missing (the writer starts 1 s after them and takes about 1 s to come up)
    span = cfg.settle_s + cfg.bursts * cfg.gap_s + 7.0
    hogs = [subprocess.Popen(me + ["_hog", str(span + 2.0)]) for _ in range(cfg.hogs)]
    try:
        return _measure(me, env, span, cfg)
    finally:
        for h in hogs:
            h.kill()
            h.wait()


def _measure(me: list[str], env: dict, span: float, cfg: LatchedBenchConfig) -> dict:
    readers = [
        subprocess.Popen(
            me + ["_reader", str(span)], env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True
        )
        for _ in range(cfg.readers)
    ]
    time.sleep(1.0)
    writer = subprocess.run(
        me + ["_writer", json.dumps(asdict(cfg))], env=env, capture_output=True, text=True, timeout=span + 60
    )
    if writer.returncode != 0:
        for r in readers:
            r.kill()
        raise RuntimeError(f"bench latched: the writer failed: {writer.stderr[-2000:]}")
    delays = []
    for r in readers:
        out, _ = r.communicate(timeout=span + 60)
        delays += [json.loads(line)["delay_s"] for line in out.splitlines() if line.startswith("{")]
    d = np.asarray(delays) * 1e3
    expected = cfg.readers * cfg.bursts * len(TOPICS)
    return {
        "deliveries": len(delays),
        "expected": expected,
        "missing": expected - len(delays),
        "late": int((d > cfg.late_s * 1e3).sum()),
        "delay_ms_p50": round(float(np.percentile(d, 50)), 1) if d.size else None,
        "delay_ms_p99": round(float(np.percentile(d, 99)), 1) if d.size else None,
        "delay_ms_max": round(float(d.max()), 1) if d.size else None,
    }


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--readers", type=int, default=3, help="reader processes")
    p.add_argument("--bursts", type=int, default=8, help="bursts of three latched messages per profile")
    p.add_argument("--gap", type=float, default=3.5, help="s between bursts")
    p.add_argument("--late", type=float, default=0.5, help="s after which a delivery counts as late")
    p.add_argument("--hogs", type=int, default=2, help="busy-loop processes beside the traffic")
    p.add_argument("--repeats", type=int, default=1, help="runs of each profile, alternating")
    p.add_argument("--json", action="store_true", help="print only the JSON object")


def main(args) -> int:
    from vivla_ros.bench.harness import private_domain

    try:
        cfg = LatchedBenchConfig(
            readers=args.readers, bursts=args.bursts, gap_s=args.gap, late_s=args.late, hogs=args.hogs
        )
    except ValueError as exc:
        print(f"vivla bench latched: {exc}", file=sys.stderr)
        return 2
    if args.repeats < 1:
        print(f"vivla bench latched: --repeats must be >= 1, got {args.repeats}", file=sys.stderr)
        return 2
    domain = private_domain()
    t0 = time.monotonic()
    runs: dict[str, list[dict]] = {p: [] for p in PROFILES}
    for _ in range(args.repeats):
        for profile in PROFILES:
            runs[profile].append(run_profile(profile, cfg))
            if not args.json:
                print(f"{profile}: {runs[profile][-1]}", file=sys.stderr, flush=True)
    pooled = {}
    for profile, rs in runs.items():
        pooled[profile] = {k: sum(r[k] for r in rs) for k in ("deliveries", "expected", "missing", "late")} | {
            "delay_ms_max": max((r["delay_ms_max"] or 0.0) for r in rs),
            "runs": rs,
        }
    late_default = pooled["fastdds_default"]["late"]
    out = {
        "config": asdict(cfg),
        "repeats": args.repeats,
        "ros_domain_id": domain,
        "profile_file": str(PROFILES_FILE),
        **pooled,
        "late_ratio": round(pooled["vivla"]["late"] / late_default, 3) if late_default else None,
        "wall_s": round(time.monotonic() - t0, 1),
    }
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":  # the writer, reader and hog processes of run_profile
    role = sys.argv[1]
    if role == "_writer":
        _writer(LatchedBenchConfig(**json.loads(sys.argv[2])))
    elif role == "_reader":
        _reader(float(sys.argv[2]))
    elif role == "_hog":
        end = time.monotonic() + float(sys.argv[2])
        while time.monotonic() < end:
            sum(i * i for i in range(10_000))
    else:
        raise SystemExit(f"usage: python -m vivla_ros.bench.latched _writer CONFIG | _reader S | _hog S (got {role!r})")
