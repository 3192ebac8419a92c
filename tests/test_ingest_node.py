"""The ingest node over real DDS: topic demos, file/bag demos, bad inputs refused while it keeps serving."""

from __future__ import annotations

import json
import threading
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rclpy")

from rclpy.node import Node  # noqa: E402
from std_msgs.msg import String, UInt8MultiArray  # noqa: E402

from vivla_ros import constants as C  # noqa: E402
from vivla_ros.conversions import (
    array_to_compressed_msg,
    array_to_image_msg,  # noqa: E402
    multiarray_to_processed_demo,
)
from vivla_ros.core.demo_processing import PROCESSED_LABELS  # noqa: E402
from vivla_ros.nodes.ingest_node import (
    CONTROL_QOS,
    PROCESSED_QOS,
    STATUS_QOS,
    IngestNode,  # noqa: E402
    video_qos,
)
from vivla_ros.testing import wait_until  # noqa: E402

VIDEO_FPS = 20.0


@pytest.fixture(autouse=True)
def _own_ros_domain(monkeypatch):
    """A ROS domain of this test process (set before the ros_context fixture), so that test runs of other
    people on this machine (default domain 0, the same topic names) cannot cross-talk; subprocesses inherit it."""
    import os
    import random

    monkeypatch.setenv("ROS_DOMAIN_ID", str(random.Random(os.getpid()).randint(1, 100)))


# the image path: synthetic blobs hold no robot
FAST = {"preprocess": "identity", "encoder": "image", "end_settle_s": 0.3, "end_gap_s": 0.0}


def make_frames(n: int = 24, h: int = 48, w: int = 64, seed: int = 0) -> np.ndarray:
    """Smooth moving-blob frames (compress well, differ from each other). uint8 [n, h, w, 3]."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w]
    base = rng.integers(40, 200, size=3)
    out = []
    for i in range(n):
        cx, cy = 8 + i * (w - 16) / max(1, n - 1), h / 2 + 10 * np.sin(i / 3)
        blob = np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / 40.0)
        img = base[None, None, :] * (0.5 + 0.5 * xx[..., None] / w) + 255 * blob[..., None] * np.array([1, 0.3, 0.1])
        out.append(np.clip(img, 0, 255).astype(np.uint8))
    return np.stack(out)


def stamp_ns(i: int, t0_ns: int = 1_000_000_000, fps: float = VIDEO_FPS) -> int:
    return t0_ns + int(round(i * 1e9 / fps))


class Operator:
    """A client node: publishes frames/control, collects /demo/status and /demo/processed."""

    def __init__(self, context, executor):
        self.node = Node("test_operator", context=context)
        self.video = self.node.create_publisher(
            type(array_to_image_msg(np.zeros((2, 2, 3), np.uint8))), C.TOPIC_DEMO_VIDEO, video_qos()
        )
        from sensor_msgs.msg import CompressedImage

        self.compressed = self.node.create_publisher(CompressedImage, C.TOPIC_DEMO_VIDEO_COMPRESSED, video_qos())
        self.control = self.node.create_publisher(String, C.TOPIC_DEMO_CONTROL, CONTROL_QOS)
        self.lock = threading.Lock()
        self.status: list[dict] = []
        self.processed: list[UInt8MultiArray] = []
        self.node.create_subscription(String, C.TOPIC_DEMO_STATUS, self._on_status, STATUS_QOS)
        self.node.create_subscription(UInt8MultiArray, C.TOPIC_DEMO_PROCESSED, self._on_processed, PROCESSED_QOS)
        executor.add_node(self.node)

    def _on_status(self, msg):
        with self.lock:
            self.status.append(json.loads(msg.data))

    def _on_processed(self, msg):
        with self.lock:
            self.processed.append(msg)

    def events(self, event: str) -> list[dict]:
        with self.lock:
            return [s for s in self.status if s["event"] == event]

    def wait_matched(self):
        wait_until(
            lambda: (
                self.video.get_subscription_count() > 0
                and self.control.get_subscription_count() > 0
                and self.compressed.get_subscription_count() > 0
            ),
            10.0,
            what="ingest subscriptions",
        )

    def send_control(self, cmd: str):
        self.control.publish(String(data=cmd))

    def publish_demo(
        self,
        frames: np.ndarray,
        encoding: str = "rgb8",
        stamps=None,
        compressed: str | None = None,
        control: bool = True,
    ):
        if control:
            self.send_control("start")
            from rclpy.duration import Duration

            assert self.control.wait_for_all_acked(Duration(seconds=5.0)), "'start' not acknowledged"

        for i, f in enumerate(frames):
            st = stamps[i] if stamps is not None else stamp_ns(i)
            if compressed:
                self.compressed.publish(array_to_compressed_msg(f, compressed, stamp=st))
            else:
                self.video.publish(array_to_image_msg(f, encoding, stamp=st))
        if control:
            from rclpy.duration import Duration

            pub = self.compressed if compressed else self.video
            assert pub.wait_for_all_acked(Duration(seconds=5.0)), "frames not acknowledged"
            self.send_control("end")

    def wait_event(self, event: str, n: int = 1, timeout: float = 15.0):
        wait_until(lambda: len(self.events(event)) >= n, timeout, what=f"{n} '{event}' status message(s)")
        return self.events(event)[n - 1]

    def wait_processed(self, n: int, timeout: float = 15.0) -> UInt8MultiArray:
        wait_until(lambda: len(self.processed) >= n, timeout, what=f"{n} processed demo(s)")
        with self.lock:
            return self.processed[n - 1]


@pytest.fixture
def stack(ros_context, executor):
    nodes = []

    def make(**params):
        node = IngestNode(context=ros_context, parameter_overrides={**FAST, **params})
        executor.add_node(node)
        nodes.append(node)
        op = Operator(ros_context, executor)
        nodes.append(op.node)
        op.wait_matched()
        return node, op

    yield make
    for n in nodes:
        executor.remove_node(n)
        n.destroy_node()


def test_topic_demo_is_processed_and_latched(stack):
    node, op = stack(preprocess="visaflow")
    frames = make_frames(24)
    op.publish_demo(frames, "bgr8")
    msg = op.wait_processed(1)
    assert [d.label for d in msg.layout.dim] == list(PROCESSED_LABELS)
    # 24 frames at 20 fps span 1.15 s -> 12 frames at 10 fps, 128x128, RGB + mask
    assert [d.size for d in msg.layout.dim] == [12, 128, 128, 4]
    assert msg.layout.dim[0].stride == 12 * 128 * 128 * 4
    published = op.wait_event("published")
    demo = multiarray_to_processed_demo(msg)
    assert published["demo_id"] == demo.demo_id and published["n_frames"] == 12
    assert published["n_input_frames"] == 24 and published["n_refused_frames"] == 0
    # (a frame may be handled before 'start': then 'start' joins it and says so in a second 'started')
    events = [e["event"] for e in op.status if e["event"] != "started"]
    assert op.status[0]["event"] == "started" and events[:3] == ["accepted", "processing", "published"]
    assert published["preprocessor"] == "visaflow" and published["has_flow_mask"]
    # every status of this demo carries its number: a verdict can be told from one on another demo
    sessions = {e.get("session") for e in op.status if e["event"] in ("started", "accepted", "processing", "published")}
    assert len(sessions) == 1 and isinstance(sessions.pop(), int), op.status
    # the frames are the input's (every other frame, resized), ViSA-Flow amplified (alpha 1, renormalised):
    # full brightness inside the flow mask M_t, half outside
    import cv2

    ref = cv2.resize(frames[4], (128, 128), interpolation=cv2.INTER_LINEAR).astype(float)
    mask = demo.flow_mask[2] > 0
    assert 0.0 < mask.mean() < 0.8
    assert np.abs(demo.frames[2][mask] - ref[mask]).mean() < 2.0
    assert np.abs(demo.frames[2][~mask] - ref[~mask] / 2).mean() < 2.0
    # latched: a late subscriber gets the demo
    late = []
    sub_node = Node("late_subscriber", context=node.context)
    sub_node.create_subscription(UInt8MultiArray, C.TOPIC_DEMO_PROCESSED, late.append, PROCESSED_QOS)
    from rclpy.executors import SingleThreadedExecutor

    ex = SingleThreadedExecutor(context=node.context)
    ex.add_node(sub_node)
    try:
        wait_until(lambda: len(late) == 1, 10.0, executor=ex, what="latched processed demo")
    finally:
        ex.shutdown()
        sub_node.destroy_node()
    assert multiarray_to_processed_demo(late[0]).demo_id == demo.demo_id


def _write_ffv1(path: Path, frames: np.ndarray, fps: float) -> None:
    import cv2

    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), fps, (frames.shape[2], frames.shape[1]))
    assert vw.isOpened(), "OpenCV cannot write FFV1 here"
    for f in frames:
        vw.write(np.ascontiguousarray(f[:, :, ::-1]))
    vw.release()


def _write_bag(path: Path, frames: np.ndarray, encoding: str = "rgb8") -> None:
    from rclpy.serialization import serialize_message
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    with Writer(path, version=8) as w:
        conn = w.add_connection(C.TOPIC_DEMO_VIDEO, "sensor_msgs/msg/Image", typestore=ts)
        for i, f in enumerate(frames):
            t = stamp_ns(i, t0_ns=5_000_000_000)
            w.write(conn, t, serialize_message(array_to_image_msg(f, encoding, stamp=t)))


def test_file_and_bag_demos_match_topic_demo(stack, tmp_path):
    from rcl_interfaces.srv import SetParameters  # noqa: F401  (set_parameters via the node API)
    from rclpy.parameter import Parameter
    from std_srvs.srv import Trigger

    frames = make_frames(20, seed=3)
    video = tmp_path / "demo.avi"
    _write_ffv1(video, frames, VIDEO_FPS)
    bag = tmp_path / "demo_bag"
    _write_bag(bag, frames, "bgr8")

    node, op = stack()
    op.publish_demo(frames)
    topic_demo = multiarray_to_processed_demo(op.wait_processed(1))

    # the video file: named by the parameter (set at run time) -> loaded
    result = node.set_parameters([Parameter("demo_file", value=str(video))])[0]
    assert result.successful, result.reason
    file_demo = multiarray_to_processed_demo(op.wait_processed(2))
    # FFV1 is lossless: the same frames -> the same processed demo
    assert file_demo.demo_id == topic_demo.demo_id
    # the status message travels on its own topic: it may arrive after the processed demo
    assert op.wait_event("published", 2)["source"].startswith("file:")

    # the bag: through the /demo/load service
    node.set_parameters([Parameter("demo_file", value=str(bag))])
    op.wait_processed(3)
    client = op.node.create_client(Trigger, C.SERVICE_DEMO_LOAD)
    assert client.wait_for_service(timeout_sec=5.0)
    future = client.call_async(Trigger.Request())
    wait_until(future.done, 20.0, what="/demo/load response")
    assert future.result().success, future.result().message
    bag_demo = multiarray_to_processed_demo(op.wait_processed(4))
    assert bag_demo.demo_id == topic_demo.demo_id
    assert op.wait_event("published", 4)["source"].startswith("bag:")

    # a missing file is refused by the parameter callback, with a reason
    bad = node.set_parameters([Parameter("demo_file", value=str(tmp_path / "nope.mp4"))])[0]
    assert not bad.successful and "does not exist" in bad.reason


def test_bad_inputs_refused_node_keeps_serving(stack):
    from sensor_msgs.msg import CompressedImage, Image

    node, op = stack(max_frames=16, overflow="refuse")
    frames = make_frames(12, seed=1)

    def refused_reasons():
        return [e["reason"] for e in op.events("frame_refused")]

    op.send_control("start")
    wait_until(lambda: len(op.events("started")) == 1, 5.0, what="started")
    good = array_to_image_msg(frames[0], "rgb8", stamp=stamp_ns(0))
    op.video.publish(good)
    # wrong encoding
    bad = array_to_image_msg(frames[1], "rgb8", stamp=stamp_ns(1))
    bad.encoding = "32FC1"
    op.video.publish(bad)
    # step mismatch
    bad = array_to_image_msg(frames[1], "rgb8", stamp=stamp_ns(1))
    bad.step = bad.step + 3
    op.video.publish(bad)
    # zero-size image
    op.video.publish(Image(encoding="rgb8", width=0, height=0, step=0))
    # garbage compressed data
    op.compressed.publish(CompressedImage(format="jpeg", data=b"\xff\xd8\xff" + bytes(range(256)) * 4))
    op.compressed.publish(CompressedImage(format="png", data=b"not a png at all"))
    # non-monotonic stamp (earlier than frame 0)
    op.video.publish(array_to_image_msg(frames[1], "rgb8", stamp=stamp_ns(0) - 1000))
    # unknown control string
    op.send_control("launch the missiles")
    wait_until(
        lambda: len(refused_reasons()) >= 6 and op.events("control_refused"),
        10.0,
        what="six frame refusals and a control refusal",
    )
    reasons = " | ".join(refused_reasons())
    for needle in (
        "unsupported encoding '32FC1'",
        "step mismatch",
        "zero-size image",
        "garbage compressed data",
        "non-monotonic stamp",
    ):
        assert needle in reasons, (needle, reasons)
    assert "unknown control" in op.events("control_refused")[0]["reason"]
    # the rest of this demo is fine: it is still published, with the refusals counted
    for i in range(1, 12):
        op.video.publish(array_to_image_msg(frames[i], "rgb8", stamp=stamp_ns(i)))
    op.send_control("end")
    published = op.wait_event("published")
    assert published["n_refused_frames"] == 6 and published["n_input_frames"] == 18

    # an oversized video (more than max_frames with overflow=refuse) is refused as a whole
    op.publish_demo(make_frames(24, seed=2))
    refused = op.wait_event("refused")
    assert "oversized video" in refused["reason"]
    # non-monotonic stamps with on_non_monotonic=refuse_demo refuse the demo
    from rclpy.parameter import Parameter

    assert node.set_parameters([Parameter("on_non_monotonic", value="refuse_demo")])[0].successful
    stamps = [stamp_ns(i) for i in range(8)]
    stamps[5] = stamps[3]
    op.publish_demo(frames[:8], stamps=stamps)
    refused = op.wait_event("refused", 2)
    assert "non-monotonic stamp" in refused["reason"]
    op.wait_event("ended")  # the rest of the refused demo is ignored until its 'end'
    # a bad parameter value is refused with the value quoted
    res = node.set_parameters([Parameter("overflow", value="explode")])[0]
    assert not res.successful and "'explode'" in res.reason
    # and a good demo afterwards still works (jpeg this time)
    op.publish_demo(frames, compressed="jpeg")
    published = op.wait_event("published", 2)
    assert published["n_frames"] == 6 and published["n_refused_frames"] == 0
    assert node.processed_count == 2


def test_clear_and_gap_end(stack):
    node, op = stack(end_gap_s=0.5)
    frames = make_frames(10)
    op.publish_demo(frames, control=False)  # no start/end: the first frame starts, the gap ends it
    first = op.wait_processed(1)
    assert first.layout.dim[0].size == 5
    assert "end_gap_s" in op.events("accepted")[0]["reason"]
    op.send_control("clear")
    cleared = op.wait_processed(2)
    assert cleared.layout.dim[0].size == 0 and multiarray_to_processed_demo(cleared) is None
    op.wait_event("cleared")


def test_demo_publisher_takes_the_verdict_on_its_own_demo(ros_context):
    """A verdict on another demo (stray frames that opened one of their own and were refused while ours was being
    sent: a clean soak episode after a hostile one got \"no effector found in 0 of 256 frames\") is not ours."""
    import json

    from rclpy.node import Node
    from std_msgs.msg import String

    from vivla_ros.publish_demo import DemoPublisher

    node = Node("verdicts", context=ros_context)
    try:
        pub = DemoPublisher(node)
        pub._sent_start = True  # as publish_frames(control=True) leaves it
        for e in (
            {"event": "started", "reason": "first frame without 'start'", "session": 4, "opened_by_start": False},
            {"event": "accepted", "reason": "ended by no frames for end_gap_s=2 s", "session": 4},
            {"event": "restarted", "reason": "'start' discarded a demo in progress (4 frames)"},
            {"event": "started", "reason": "", "session": 5, "opened_by_start": True},
            {"event": "refused", "reason": "no effector found", "session": 4},
        ):
            pub._on_status(String(data=json.dumps(e)))
        assert pub.wait_result(0.2) is None  # the refusal is session 4's; ours (5) has no verdict yet
        pub._on_status(String(data=json.dumps({"event": "published", "session": 5, "n_frames": 5})))
        assert pub.wait_result(1.0) == {"event": "published", "session": 5, "n_frames": 5}
        # an ingest node that numbers no demo: the first verdict, as before
        pub._events.clear()
        pub._on_status(String(data=json.dumps({"event": "refused", "reason": "too short"})))
        assert pub.wait_result(1.0)["reason"] == "too short"
    finally:
        node.destroy_node()


def test_publish_demo_cli_gives_the_same_demo_as_the_file(stack, tmp_path):
    """`vivla publish-demo FILE` (another process, over DDS) -> the same processed demo as loading FILE."""
    import os
    import subprocess
    import sys

    from rclpy.parameter import Parameter

    repo = Path(__file__).resolve().parent.parent
    frames = make_frames(16, seed=5)
    video = tmp_path / "op.avi"
    _write_ffv1(video, frames, VIDEO_FPS)
    node, op = stack()
    assert node.set_parameters([Parameter("demo_file", value=str(video))])[0].successful
    file_demo = multiarray_to_processed_demo(op.wait_processed(1))
    env = dict(os.environ, PYTHONPATH=str(repo))
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "vivla_ros.cli",
            "publish-demo",
            str(video),
            "--speed",
            "0",
            "--json",
            "--wait-result",
            "30",
        ],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
        cwd=str(repo),
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["frames"] == 16 and summary["result"]["event"] == "published"
    assert summary["result"]["demo_id"] == file_demo.demo_id

    # in this process (its own rclpy context): compressed png frames, real-time pacing (speed 4x)
    import argparse

    from vivla_ros import publish_demo

    parser = argparse.ArgumentParser()
    publish_demo.add_arguments(parser)
    args = parser.parse_args([str(video), "--compressed", "png", "--speed", "4", "--json", "--wait-result", "30"])
    assert publish_demo.main(args) == 0
    published = op.wait_event("published", 3)
    assert published["demo_id"] == file_demo.demo_id
    # a file that is not a video: a clear error, exit code 2
    bad = tmp_path / "notes.txt"
    bad.write_text("not a video")
    n_status = len(op.status)
    assert publish_demo.main(parser.parse_args([str(bad), "--speed", "0", "--wait-s", "5"])) == 2
    import time

    time.sleep(0.5)
    assert len(op.status) == n_status  # nothing was sent: the latched demo is untouched


def test_event_queue_bounds_count_and_bytes_and_keeps_control():
    from vivla_ros.core.ingest_queue import EventQueue

    q = EventQueue(maxlen=4, max_bytes=100)
    for i in range(3):
        assert q.put("frame", i, 40)  # the third pushes the first out (bytes)
    assert len(q) == 2 and q.bytes == 80 and q.dropped_frames == 1
    assert q.put("control", "end") and q.put("frame", 9, 40)
    assert [q.get(0) for _ in range(4)] == [("frame", 2), ("control", "end"), ("frame", 9), None]
    assert q.bytes == 0 and q.take_dropped() == 2 and q.take_dropped() == 0
    assert not q.put("frame", "huge", 1000) and q.take_dropped() == 1
    for i in range(8):  # control is never dropped for a frame; bounded at 2 x maxlen
        assert q.put("control", i)
    assert not q.put("control", "one too many") and not q.put("frame", "x", 1)


def test_status_token_bucket_lets_a_rate_through_and_counts_the_rest():
    from vivla_ros.core.ingest_queue import TokenBucket

    b = TokenBucket(rate_hz=20.0, burst=20.0, now=0.0)
    assert all(b.take(0.0) == (True, 0) for _ in range(20))  # the burst
    assert [b.take(0.0) for _ in range(5)] == [(False, 0)] * 5  # then refused, counted
    assert b.take(0.06) == (True, 5)  # 1.2 tokens back after 60 ms: one goes, and says 5 were held back
    assert b.take(0.06) == (False, 0)
    assert sum(b.take(10.0 + k / 1000)[0] for k in range(1001)) == 20 + 20  # a 1 kHz flood for 1 s: burst + 20/s
    with pytest.raises(ValueError, match="rate_hz"):
        TokenBucket(rate_hz=0.0, burst=5.0)


def test_hostile_batch_then_good_demo(stack):
    """A seeded batch of random messages on every input topic; the node keeps serving."""
    from sensor_msgs.msg import CompressedImage, Image

    node, op = stack(max_frames=64)
    rng = np.random.default_rng(123)
    sent: list[str] = []
    encodings = ["rgb8", "bgr8", "mono8", "rgba8", "16UC1", "", "x" * 300, "RGB8"]
    controls = ["start", "end", "clear", "START ", "stop", "", "\x00\x01", "é" * 500, "end" * 1000, "{json}"]
    for i in range(60):
        kind = i % 3
        if kind == 0:
            w, h = int(rng.integers(0, 70)), int(rng.integers(0, 70))
            lie = rng.integers(0, 3)
            msg = Image(
                encoding=str(rng.choice(encodings)),
                width=w if lie else 10**6,
                height=h,
                step=int(rng.integers(0, 250)),
                data=rng.integers(0, 256, int(rng.integers(0, 5000)), dtype=np.uint8).tobytes(),
            )
            msg.header.stamp.sec = int(rng.integers(0, 3))
            op.video.publish(msg)
        elif kind == 1:
            head = [b"", b"\xff\xd8\xff", b"\x89PNG\r\n\x1a\n"][int(rng.integers(0, 3))]
            op.compressed.publish(
                CompressedImage(
                    format=str(rng.choice(["jpeg", "png", "tiff", ""])),
                    data=head + rng.integers(0, 256, int(rng.integers(0, 800)), dtype=np.uint8).tobytes(),
                )
            )
        else:
            sent.append(str(rng.choice(controls)))
            op.send_control(sent[-1])
    wait_until(
        lambda: len(op.events("control_refused")) >= 5 and len(op.events("frame_refused")) >= 10,
        15.0,
        what="control and frame refusals",
    )
    # 'clear' (ordered by publication time) drops whatever of the batch is still queued. The batch has 'clear's
    # of its own: ours is handled once there is one 'cleared' more than the batch sent (the control topic keeps
    # its order), and then no control of the batch is left to act on our demo
    n_clear = sum(c.strip().lower() == "clear" for c in sent)
    op.send_control("clear")
    wait_until(lambda: len(op.events("cleared")) >= n_clear + 1, 10.0, what="our 'clear' handled")
    n_started = len(op.events("started"))
    frames = make_frames(10, seed=9)
    op.publish_demo(frames)

    # ours is the demo its 'start' opened (a stray frame of the batch may have opened one of its own)
    def our_sessions():
        return [e["session"] for e in op.events("started")[n_started:] if e["opened_by_start"]]

    wait_until(our_sessions, 10.0, what="our demo started")
    ours = our_sessions()
    wait_until(
        lambda: any(e.get("session") == ours[-1] for e in op.events("published")), 20.0, what="our demo published"
    )
    published = next(e for e in op.events("published") if e.get("session") == ours[-1])
    assert published["n_frames"] == 5 and published["n_refused_frames"] == 0


@pytest.mark.parametrize(
    "params, needle",
    [
        ({"fps": -1.0}, "fps=-1.0"),
        ({"video_reliability": "sometimes"}, "video_reliability='sometimes'"),
        ({"preprocess": "magic"}, "preprocess='magic'"),
        ({"queue_size": 0}, "queue_size=0"),
        ({"overflow": "explode"}, "overflow='explode'"),
    ],
)
def test_bad_parameters_refuse_to_start(ros_context, params, needle):
    with pytest.raises(ValueError) as err:
        IngestNode(context=ros_context, parameter_overrides=params)
    assert needle in str(err.value)
