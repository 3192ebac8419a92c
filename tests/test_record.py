"""`vivla record`: BagRecorder round trip, write errors stop the recording cleanly, TopicRecorder over DDS."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rclpy")

from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402
from sensor_msgs.msg import Image  # noqa: E402
from std_msgs.msg import String  # noqa: E402

from vivla_ros.conversions import array_to_image_msg, image_msg_to_array  # noqa: E402
from vivla_ros.record import BagRecorder, RecordingError, TopicRecorder  # noqa: E402
from vivla_ros.testing import wait_until  # noqa: E402

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(autouse=True)
def _own_ros_domain(monkeypatch):
    """A ROS domain of this test process (set before the ros_context fixture), so that test runs of other
    people on this machine (default domain 0, the same topic names) cannot cross-talk; subprocesses inherit it."""
    import os
    import random

    monkeypatch.setenv("ROS_DOMAIN_ID", str(random.Random(os.getpid()).randint(1, 100)))


def read_bag(path: Path) -> dict[str, list[tuple[int, bytes, str]]]:
    from rosbags.rosbag2 import Reader

    out: dict[str, list] = {}
    with Reader(path) as r:
        for conn, t, raw in r.messages():
            out.setdefault(conn.topic, []).append((t, bytes(raw), conn.msgtype))
    return out


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_bag_round_trip(tmp_path, storage):
    rec = BagRecorder(tmp_path / "bag", storage=storage)
    assert rec.add_topic("/img", "sensor_msgs/msg/Image") and rec.add_topic("/s", "std_msgs/msg/String")
    assert not rec.add_topic("/x", "my_pkg/msg/Unknown") and "not in the Jazzy typestore" in rec.skipped["/x"]
    img = np.arange(4 * 5 * 3, dtype=np.uint8).reshape(4, 5, 3)
    for i in range(3):
        assert rec.write("/img", 1000 + i, serialize_message(array_to_image_msg(img, "bgr8", stamp=float(i))))
    assert rec.write("/s", 2000, serialize_message(String(data="hello")))
    assert not rec.write("/not_added", 1, b"x")
    summary = rec.close()
    assert summary["messages"] == {"/img": 3, "/s": 1} and summary["error"] is None
    bag = read_bag(tmp_path / "bag")
    assert [t for t, _, _ in bag["/img"]] == [1000, 1001, 1002] and bag["/img"][0][2] == "sensor_msgs/msg/Image"
    # rclpy reads back what rosbags wrote, and so does the rosbags typestore
    back = deserialize_message(bag["/img"][2][1], Image)
    assert np.array_equal(image_msg_to_array(back), img) and back.header.stamp.sec == 2
    assert deserialize_message(bag["/s"][0][1], String).data == "hello"
    assert not rec.write("/s", 3000, b"late")  # closed
    with pytest.raises(RecordingError, match="already exists"):
        BagRecorder(tmp_path / "bag")


def test_size_limit_stops_recording(tmp_path):
    rec = BagRecorder(tmp_path / "bag", max_bytes=1000)
    rec.add_topic("/s", "std_msgs/msg/String")
    data = serialize_message(String(data="x" * 300))
    results = [rec.write("/s", i, data) for i in range(5)]
    assert results == [True, True, True, False, False]
    assert "size limit reached" in rec.error and "max_bytes=1000" in rec.error
    assert len(read_bag(tmp_path / "bag")["/s"]) == 3  # what was written before the limit is a valid bag


def test_disk_full_write_error_stops_cleanly(tmp_path):
    """A real write error (the file size limit of the process, EFBIG, as on a full disk) in a child process."""
    script = textwrap.dedent(f"""
        import resource, sys
        sys.path.insert(0, {str(REPO)!r})
        from vivla_ros.record import BagRecorder
        from rclpy.serialization import serialize_message
        from std_msgs.msg import String
        rec = BagRecorder({str(tmp_path / "bag")!r})
        rec.add_topic('/s', 'std_msgs/msg/String')
        resource.setrlimit(resource.RLIMIT_FSIZE, (200_000, 200_000))  # Python ignores SIGXFSZ: writes fail
        data = serialize_message(String(data='y' * 10_000))
        n = 0
        for i in range(200):
            if not rec.write('/s', i, data):
                break
            n += 1
        summary = rec.close()
        assert not rec.write('/s', 999, data)
        print('WROTE', n, 'ERROR', summary['error'])
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "ERROR recording to" in proc.stdout and "stopped" in proc.stdout, proc.stdout
    n = int(proc.stdout.split("WROTE")[1].split()[0])
    assert n < 200, proc.stdout


def test_topic_recorder_records_latched_and_streamed(ros_context, executor, tmp_path):
    from rclpy.node import Node
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    talker = Node("talker", context=ros_context)
    latched = talker.create_publisher(
        String,
        "/test_rec/latched",
        QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL),
    )
    stream = talker.create_publisher(String, "/test_rec/stream", 10)
    latched.publish(String(data="before the recorder"))
    rec_node = Node("recorder", context=ros_context)
    for n in (talker, rec_node):
        executor.add_node(n)
    rec = TopicRecorder(
        rec_node, BagRecorder(tmp_path / "bag"), ["/test_rec/latched", "/test_rec/stream"], discover_period_s=0.2
    )
    try:
        wait_until(
            lambda: stream.get_subscription_count() > 0 and latched.get_subscription_count() > 0,
            10.0,
            what="recorder subscriptions",
        )
        for i in range(20):
            stream.publish(String(data=f"m{i}"))
        wait_until(
            lambda: rec.recorder.counts["/test_rec/stream"] == 20 and rec.recorder.counts["/test_rec/latched"] == 1,
            10.0,
            what="all messages recorded",
        )
    finally:
        summary = rec.stop()
        for n in (talker, rec_node):
            executor.remove_node(n)
            n.destroy_node()
    assert summary["error"] is None and summary["dropped"] == 0
    bag = read_bag(tmp_path / "bag")
    assert [deserialize_message(raw, String).data for _, raw, _ in bag["/test_rec/stream"]] == [
        f"m{i}" for i in range(20)
    ]
    assert deserialize_message(bag["/test_rec/latched"][0][1], String).data == "before the recorder"


def test_record_cli_duration(tmp_path):
    out = tmp_path / "cli_bag"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "vivla_ros.cli",
            "record",
            "--out",
            str(out),
            "--duration",
            "1.5",
            "--json",
            "--root",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=90,
        env=env,
        cwd=str(REPO),
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert (out / "metadata.yaml").is_file()
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "vivla_ros.cli",
            "record",
            "--out",
            str(out),
            "--duration",
            "1",
            "--root",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=90,
        env=env,
        cwd=str(REPO),
    )
    assert proc.returncode == 2 and "already exists" in proc.stderr
    # --out must resolve inside the run folder (--root, default the current folder): no writing elsewhere
    for bad in (str(tmp_path / ".." / "escaped_bag"), "/etc/vivla_bag"):
        proc = subprocess.run(
            [sys.executable, "-m", "vivla_ros.cli", "record", "--out", bad, "--duration", "1", "--root", str(tmp_path)],
            capture_output=True,
            text=True,
            timeout=90,
            env=env,
            cwd=str(REPO),
        )
        assert proc.returncode == 2 and "outside the run folder" in proc.stderr, proc.stderr[-500:]
    assert not (tmp_path.parent / "escaped_bag").exists()


def test_topic_recorder_keeps_every_message_of_a_1khz_stream(ros_context, executor, tmp_path):
    """The recorder's own take thread keeps up with the controller's 1 kHz command stream (through an executor
    it lost 9 of 10 in a ``vivla demo`` run, uncounted)."""
    import time

    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    talker = Node("talker_1khz", context=ros_context)
    pub = talker.create_publisher(
        JointState, "/test_rec/cmd", QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    )
    rec_node = Node("recorder_1khz", context=ros_context)
    executor.add_node(rec_node)
    rec = TopicRecorder(rec_node, BagRecorder(tmp_path / "bag"), ["/test_rec/cmd"], discover_period_s=0.2)
    n = 2000
    try:
        wait_until(lambda: pub.get_subscription_count() > 0, 10.0, what="recorder subscription")
        msg = JointState(name=[f"j{i}" for i in range(7)])
        t_next = time.monotonic()
        for i in range(n):
            msg.header.stamp.nanosec = i
            msg.position = [float(i)] * 7
            pub.publish(msg)
            t_next += 1e-3
            time.sleep(max(0.0, t_next - time.monotonic()))
        wait_until(lambda: rec.recorder.counts.get("/test_rec/cmd", 0) >= n, 20.0, what=f"all {n} recorded")
    finally:
        summary = rec.stop()
        executor.remove_node(rec_node)
        rec_node.destroy_node()
        talker.destroy_node()
    assert summary["messages"]["/test_rec/cmd"] == n and summary["dropped"] == 0
    bag = read_bag(tmp_path / "bag")
    assert [deserialize_message(raw, JointState).header.stamp.nanosec for _, raw, _ in bag["/test_rec/cmd"]] == list(
        range(n)
    )
