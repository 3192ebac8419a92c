"""Policy node over real DDS: holds without a demo, publishes stamped chunks once it has one, stops on stale inputs."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from rclpy.qos import qos_profile_sensor_data  # noqa: E402
from sensor_msgs.msg import Image, JointState  # noqa: E402
from std_msgs.msg import Int32MultiArray, String  # noqa: E402
from trajectory_msgs.msg import JointTrajectory  # noqa: E402

from vivla_ros import constants as C  # noqa: E402
from vivla_ros.bringup import NodeSpec, Stack  # noqa: E402
from vivla_ros.conversions import array_to_image_msg, processed_demo_to_multiarray  # noqa: E402
from vivla_ros.core.demo_processing import ProcessedDemo  # noqa: E402
from vivla_ros.nodes.policy_node import LATCHED, STATUS_QOS  # noqa: E402
from vivla_ros.testing import wait_until  # noqa: E402


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    from models.policy.config import ViVLAConfig
    from models.policy.inference import ViVLAPolicy
    from models.policy.model import ViVLA

    torch.manual_seed(0)
    d = tmp_path_factory.mktemp("policy") / "ckpt"
    ViVLAPolicy(ViVLA(ViVLAConfig.tiny())).save(d)
    return d


def _demo_msg(n: int = 6, seed: int = 0):
    rng = np.random.default_rng(seed)
    arr = rng.integers(0, 255, (n, 64, 64, 4), dtype=np.uint8)
    return processed_demo_to_multiarray(ProcessedDemo.from_array4(arr))


class _Inputs:
    """Publishes camera frames and joint states from a thread until stopped (a stand-in camera/arm)."""

    def __init__(self, node):
        self.node = node
        self.pubs = {
            c: node.create_publisher(Image, t, qos_profile_sensor_data)
            for c, t in (("agentview", C.TOPIC_AGENTVIEW_IMAGE), ("wrist", C.TOPIC_WRIST_IMAGE))
        }
        self.joints = node.create_publisher(JointState, C.TOPIC_JOINT_STATES, qos_profile_sensor_data)
        self.running = threading.Event()
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        img = np.full((64, 64, 3), 100, np.uint8)
        while not self.stop.wait(0.02):
            if not self.running.is_set():
                continue
            for pub in self.pubs.values():
                pub.publish(array_to_image_msg(img))
            js = JointState(name=list(C.ALL_JOINTS), position=list(C.Q_HOME) + [0.02, 0.02])
            self.joints.publish(js)

    def close(self):
        self.stop.set()
        self.thread.join(timeout=2)


def test_policy_node_chunks_only_with_demo_and_fresh_inputs(checkpoint):
    params = {"checkpoint": str(checkpoint), "require_demo": True, "max_obs_age_s": 0.3, "chunk_size": 8}
    with Stack([NodeSpec("policy", params=params)], mode="thread", timeout_s=60) as stack:
        node = stack.node
        chunks: list[JointTrajectory] = []
        statuses: list[dict] = []
        latents: list[Int32MultiArray] = []
        node.create_subscription(JointTrajectory, C.TOPIC_ACTION_CHUNK, chunks.append, 10)
        node.create_subscription(
            String, C.TOPIC_POLICY_STATUS, lambda m: statuses.append(json.loads(m.data)), STATUS_QOS
        )
        node.create_subscription(Int32MultiArray, C.TOPIC_LATENT_ACTIONS, latents.append, 10)
        diags: list[dict] = []
        node.create_subscription(
            DiagnosticArray,
            C.TOPIC_DIAGNOSTICS,
            lambda m: diags.extend(
                {kv.key: float(kv.value) for kv in s.values} for s in m.status if "inference" in s.name
            ),
            10,
        )
        inputs = _Inputs(node)
        try:
            inputs.running.set()
            wait_until(lambda: any("no demo" in s["detail"] for s in statuses), 20, what="'no demo' status")
            assert not chunks, "a chunk was published without a demo although require_demo is true"

            demo_pub = node.create_publisher(type(_demo_msg()), C.TOPIC_DEMO_PROCESSED, LATCHED)
            demo_pub.publish(_demo_msg())
            wait_until(lambda: len(chunks) >= 2, 60, what="two action chunks")
            msg = chunks[0]
            assert list(msg.joint_names) == list(C.CHUNK_JOINTS)
            assert len(msg.points) == 8
            times = [p.time_from_start.sec + p.time_from_start.nanosec * 1e-9 for p in msg.points]
            assert np.all(np.diff(times) > 0) and times[0] > 0
            assert all(np.all(np.isfinite(p.positions)) and len(p.positions) == 8 for p in msg.points)
            stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
            assert abs(stamp - time.time()) < 30, "chunk stamp is not the observation time on the node clock"
            wait_until(lambda: len(latents) >= 1, 10, what="latent actions")
            assert all(0 <= v < 64 for v in latents[0].data)
            # its /diagnostics say how fast it infers and what glibc holds for it (live, free-but-kept, mapped)
            wait_until(lambda: any(d.get("chunks_published", 0) > 0 for d in diags), 10, what="policy diagnostics")
            d = diags[-1]
            assert d["inference_ms_p50"] > 0 and d["malloc_in_use_mb"] > 1.0, d
            assert d["malloc_free_mb"] >= 0 and d["malloc_mmapped_mb"] >= 0, d

            # camera and joints stall -> the node stops publishing and says why
            inputs.running.clear()
            wait_until(lambda: any("stale" in s["detail"] for s in statuses), 10, what="'stale input' status")
            n = len(chunks)
            time.sleep(1.0)
            assert len(chunks) <= n + 1, "chunks kept coming from stale inputs"
        finally:
            inputs.close()


def test_policy_node_refuses_bad_inputs_and_keeps_serving(checkpoint):
    params = {"checkpoint": str(checkpoint), "require_demo": False}
    with Stack([NodeSpec("policy", params=params)], mode="thread", timeout_s=60) as stack:
        node = stack.node
        statuses: list[dict] = []
        chunks: list[JointTrajectory] = []
        node.create_subscription(
            String, C.TOPIC_POLICY_STATUS, lambda m: statuses.append(json.loads(m.data)), STATUS_QOS
        )
        node.create_subscription(JointTrajectory, C.TOPIC_ACTION_CHUNK, chunks.append, 10)
        bad_img = Image(height=64, width=64, encoding="rgb8", step=10, data=bytes(100))
        node.create_publisher(Image, C.TOPIC_AGENTVIEW_IMAGE, qos_profile_sensor_data).publish(bad_img)
        bad_js = JointState(name=["nope"], position=[float("nan")])
        jp = node.create_publisher(JointState, C.TOPIC_JOINT_STATES, qos_profile_sensor_data)
        wait_until(lambda: jp.get_subscription_count() > 0, 10, what="policy joint_states subscription")
        jp.publish(bad_js)
        wait_until(lambda: sum(s["state"] == "rejected" for s in statuses) >= 1, 10, what="rejection status")
        inputs = _Inputs(node)
        try:
            inputs.running.set()
            wait_until(lambda: len(chunks) >= 1, 60, what="a chunk after bad inputs (no demo required)")
        finally:
            inputs.close()


class _SlowPolicy:
    """The real tiny policy on a slow host: each chunk takes ``delay_s`` longer than the model needs."""

    def __init__(self, inner, delay_s: float):
        self.inner, self.delay_s = inner, delay_s

    def predict_chunk(self, *args, **kwargs):
        time.sleep(self.delay_s)
        return self.inner.predict_chunk(*args, **kwargs)

    def __getattr__(self, name):
        return getattr(self.inner, name)


def test_on_sim_time_a_chunk_slower_than_its_horizon_is_not_published(checkpoint, ros_context, executor):
    """/clock moves while the policy thinks: a chunk whose 8 points (0.8 s) all lie behind the clock once it is
    done is held back with a 'late' status, images that arrive meanwhile carry the clock of their arrival, and a
    fast chunk is published with its points ahead of the clock."""
    import rclpy
    from rclpy.parameter import Parameter
    from rosgraph_msgs.msg import Clock

    from models.policy.inference import ViVLAPolicy
    from vivla_ros.conversions import ns_to_stamp
    from vivla_ros.nodes.policy_node import PolicyNode

    slow = _SlowPolicy(ViVLAPolicy.from_checkpoint(checkpoint), delay_s=1.2)
    params = {"use_sim_time": True, "require_demo": False, "chunk_size": 8, "action_rate_hz": 10.0}
    pol = PolicyNode(
        context=ros_context, parameter_overrides=[Parameter(k, value=v) for k, v in params.items()], policy=slow
    )
    probe = rclpy.create_node("probe_late", context=ros_context)
    received: list[tuple[float, float]] = []  # (chunk stamp + its last point's time, sim clock at reception)
    statuses: list[dict] = []
    t_sim0 = time.monotonic()

    def sim_now() -> float:  # the sim runs at wall speed from 100 s on
        return 100.0 + time.monotonic() - t_sim0

    def on_chunk(m: JointTrajectory):
        last = m.points[-1].time_from_start
        received.append(
            (m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec + last.sec + 1e-9 * last.nanosec, sim_now())
        )

    probe.create_subscription(JointTrajectory, C.TOPIC_ACTION_CHUNK, on_chunk, 10)
    probe.create_subscription(String, C.TOPIC_POLICY_STATUS, lambda m: statuses.append(json.loads(m.data)), STATUS_QOS)
    clock = probe.create_publisher(Clock, "/clock", 10)
    inputs = _Inputs(probe)
    stop = threading.Event()

    def tick():
        while not stop.wait(0.002):
            clock.publish(Clock(clock=ns_to_stamp(int(sim_now() * 1e9))))

    ticker = threading.Thread(target=tick, daemon=True)
    for n in (pol, probe):
        executor.add_node(n)
    ticker.start()
    try:
        inputs.running.set()
        wait_until(
            lambda: sum("chunk not published" in s["detail"] for s in statuses) >= 2, 60, what="two 'late' statuses"
        )
        assert not received, f"{len(received)} chunk(s) published although each took 1.2 s of a 0.8 s horizon"
        lags = []  # an image that arrives while the policy thinks is stamped with the clock of its arrival
        for _ in range(20):
            time.sleep(0.1)
            newest = pol._cache.latest("agentview")
            lags.append(sim_now() - newest[1])
        assert max(lags) < 0.3, f"images stamped up to {max(lags):.2f} s behind the sim clock"
        slow.delay_s = 0.0
        wait_until(lambda: len(received) >= 3, 60, what="three chunks once inference is fast")
        assert all(end > at for end, at in received), received
    finally:
        stop.set()
        ticker.join(timeout=2)
        inputs.close()
        for n in (probe, pol):
            executor.remove_node(n)
        pol.destroy_node()
        probe.destroy_node()
