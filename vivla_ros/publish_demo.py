"""``vivla publish-demo FILE``: publish a demo video (a video file or a rosbag2) frame by frame, as an operator would.

Sends ``start`` on ``/demo/control``, the frames on ``/demo/video`` (sensor_msgs/Image rgb8) or, with
``--compressed jpeg|png``, on ``/demo/video/compressed``, then ``end``; waits (bounded) for the ingest node
to subscribe first, and afterwards for its verdict on ``/demo/status`` (``published`` or ``refused``).
Frame stamps are ``now + (t_i - t_0)`` where ``t_i`` is the frame's time in the file (``i / fps`` for a video
file, the header stamp for a bag), so the processed demo does not depend on ``--speed``.

Reusable: ``DemoPublisher(node)`` publishes frames from any iterable (``vivla demo`` uses it for the
rendered expert demonstration).
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import threading
import time
from typing import Iterable, Iterator

import numpy as np

from vivla_ros import constants as C


def status_reader_qos():
    """QoS of a reader of the ingest node's ``/demo/status``: reliable, volatile (no history of earlier demos'
    statuses, only what comes after it subscribes), 50 deep."""
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)


class DemoPublisher:
    """Publishes demos on the ingest node's topics from an rclpy node (which must be spun by an executor
    for ``wait_result``; publishing itself needs no spinning)."""

    def __init__(
        self,
        node,
        *,
        compressed: str | None = None,
        topic: str | None = None,
        control_topic: str = C.TOPIC_DEMO_CONTROL,
        status_topic: str = C.TOPIC_DEMO_STATUS,
        encoding: str = "rgb8",
    ):
        from sensor_msgs.msg import CompressedImage, Image
        from std_msgs.msg import String

        from vivla_ros.nodes.ingest_node import CONTROL_QOS, video_qos

        if compressed not in (None, "jpeg", "png"):
            raise ValueError(f"compressed={compressed!r} must be None, 'jpeg' or 'png'")
        if encoding not in ("rgb8", "bgr8", "mono8"):
            raise ValueError(f"encoding={encoding!r} must be rgb8, bgr8 or mono8")
        self.node = node
        self.compressed = compressed
        self.encoding = encoding
        self.topic = topic or (C.TOPIC_DEMO_VIDEO_COMPRESSED if compressed else C.TOPIC_DEMO_VIDEO)
        self.video = node.create_publisher(CompressedImage if compressed else Image, self.topic, video_qos())
        self.control = node.create_publisher(String, control_topic, CONTROL_QOS)
        self._String = String
        self._events: list[dict] = []
        self._cond = threading.Condition()
        self._sent_start = False  # the last publish_frames opened its demo with 'start'
        self.status_topic = status_topic
        self.status_sub = node.create_subscription(String, status_topic, self._on_status, status_reader_qos())

    def _on_status(self, msg) -> None:
        try:
            event = json.loads(msg.data)
        except ValueError:
            return
        with self._cond:
            self._events.append(event)
            self._cond.notify_all()

    # ------------------------------------------------------------------ steps
    def wait_for_subscribers(self, timeout_s: float = 10.0) -> bool:
        """True once the frame and control topics each have a subscriber and the status topic a publisher (within
        ``timeout_s``): the status is volatile, so a verdict sent before the ingest node's status writer knows our
        reader would never reach ``wait_result`` (a fresh process on a busy machine can take a second for that)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if (
                self.video.get_subscription_count() > 0
                and self.control.get_subscription_count() > 0
                and self.node.count_publishers(self.status_topic) > 0
            ):
                return True
            time.sleep(0.05)
        return False

    def _acked(self, pub, timeout_s: float) -> bool:
        """True once every subscriber acknowledged what ``pub`` sent, within ``timeout_s``. Polled: rclpy's
        ``wait_for_all_acked`` holds the GIL while it blocks, which froze every other thread of this process (the
        run's recorder lost 3.5 s of every topic while the ingest node was busy acknowledging)."""
        from rclpy.duration import Duration

        deadline = time.monotonic() + float(timeout_s)
        while True:
            if pub.wait_for_all_acked(Duration(seconds=0)):
                return True
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.005)

    def send_control(self, cmd: str, timeout_s: float = 5.0) -> bool:
        self.control.publish(self._String(data=cmd))
        return self._acked(self.control, timeout_s)

    def publish_frames(
        self,
        frames: Iterable[tuple[np.ndarray, int]],
        *,
        speed: float = 1.0,
        control: bool = True,
        progress=None,
        ack_timeout_s: float = 10.0,
    ) -> dict:
        """Publish (rgb uint8 [H, W, 3], t_ns in the video) items; ``speed`` 0 = as fast as possible.

        Returns {"frames": n, "duration_s": span, "acked": bool}.
        """
        from vivla_ros.conversions import array_to_compressed_msg, array_to_image_msg

        with self._cond:
            self._events.clear()
            self._sent_start = bool(control)
        acked = True
        if control:
            acked &= self.send_control("start")
        t0_ns = self.node.get_clock().now().nanoseconds
        wall0 = time.monotonic()
        first = None
        n = 0
        rel = 0
        for rgb, t_ns in frames:
            first = t_ns if first is None else first
            rel = int(t_ns) - int(first)
            if speed > 0:
                delay = wall0 + rel * 1e-9 / speed - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            stamp = t0_ns + rel
            if self.compressed:
                msg = array_to_compressed_msg(rgb, self.compressed, stamp=stamp)
            else:
                msg = array_to_image_msg(rgb, self.encoding, stamp=stamp)
            self.video.publish(msg)
            n += 1
            if progress is not None:
                progress(n)
        acked &= self._acked(self.video, ack_timeout_s)  # every frame delivered before 'end'
        if control:
            acked &= self.send_control("end")
        return {"frames": n, "duration_s": rel * 1e-9, "acked": bool(acked)}

    def wait_result(self, timeout_s: float = 60.0) -> dict | None:
        """The ingest node's verdict on this demo: its ``published`` or ``refused`` status (or None).

        The ingest numbers each demo it assembles from the topics (``session`` in its statuses). The demo of
        ``publish_frames`` is the one its ``start`` opened (a ``started`` status with ``opened_by_start``; without
        control messages, the first one started); a verdict on another demo (stray frames that
        opened one of their own, e.g. during a hostile run, refused while ours was being sent) is not ours. An
        ingest node that sends no ``session`` gets the first verdict, as before."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                ours = self._our_session()
                for e in self._events:
                    if e.get("event") not in ("published", "refused"):
                        continue
                    session = e.get("session")
                    if session is None:  # a file's verdict, or an ingest node that numbers no demo
                        return e
                    if ours is None and self._sent_start:
                        continue  # ours has not started yet: a verdict on an earlier demo
                    if ours is None or session == ours:
                        return e
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return None
                self._cond.wait(min(remaining, 0.1))

    def _our_session(self) -> int | None:
        for e in self._events:
            if (
                e.get("event") == "started"
                and e.get("session") is not None
                and (not self._sent_start or e.get("opened_by_start"))
            ):
                return int(e["session"])
        return None

    def events(self) -> list[dict]:
        with self._cond:
            return list(self._events)


def iter_file_frames(
    path: str, fps: float | None = None, bag_topic: str = C.TOPIC_DEMO_VIDEO, max_side: int = 4096
) -> Iterator[tuple[np.ndarray, int]]:
    """(rgb, t_ns) of a video file or a rosbag2; bad bag messages are skipped with a warning on stderr."""
    from pathlib import Path

    from vivla_ros.core.demo_processing import FrameRefused, is_bag_path, iter_rosbag_frames, iter_video_frames

    p = Path(path)
    if is_bag_path(p):
        for rgb, t in iter_rosbag_frames(p, bag_topic, max_side=max_side):
            if isinstance(rgb, FrameRefused):
                print(f"vivla publish-demo: skipping a bag message: {rgb.reason}", file=sys.stderr)
                continue
            yield rgb, t
    else:
        yield from iter_video_frames(p, fps=fps, max_side=max_side)


# ---------------------------------------------------------------------- CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", help="video file (mp4, avi, ...) or rosbag2 (folder, .db3 or .mcap)")
    parser.add_argument(
        "--fps",
        type=float,
        default=None,
        help="frame rate of the video file (default: the container's); bags use their stamps",
    )
    parser.add_argument(
        "--compressed",
        choices=("jpeg", "png"),
        default=None,
        help="publish sensor_msgs/CompressedImage on /demo/video/compressed instead",
    )
    parser.add_argument("--topic", default=None, help="frame topic (default /demo/video, or .../compressed)")
    parser.add_argument("--bag-topic", default=C.TOPIC_DEMO_VIDEO, help="image topic to read from a bag")
    parser.add_argument(
        "--encoding", choices=("rgb8", "bgr8", "mono8"), default="rgb8", help="raw image encoding on the wire"
    )
    parser.add_argument(
        "--speed", type=float, default=1.0, help="playback speed (1 = real time, 0 = as fast as possible)"
    )
    parser.add_argument("--wait-s", type=float, default=10.0, help="how long to wait for a subscriber")
    parser.add_argument(
        "--wait-result",
        type=float,
        default=60.0,
        help="how long to wait for the ingest node's verdict (0: do not wait)",
    )
    parser.add_argument("--no-control", action="store_true", help="send no start/end on /demo/control")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")


def main(args) -> int:
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node

    from vivla_ros.core.demo_processing import DemoRefused, check_demo_path

    try:
        path = check_demo_path(args.file)
    except DemoRefused as exc:
        print(f"vivla publish-demo: {exc.reason}", file=sys.stderr)
        return 2
    if args.speed < 0 or (args.fps is not None and not args.fps > 0):
        print(f"vivla publish-demo: --speed={args.speed} must be >= 0 and --fps={args.fps} > 0", file=sys.stderr)
        return 2
    # open the file and read its first frame before anything is sent (a bad file sends nothing)
    frames = iter_file_frames(str(path), args.fps, args.bag_topic)
    try:
        first = next(frames)
    except StopIteration:
        print(f"vivla publish-demo: {path} has no frames to publish", file=sys.stderr)
        return 2
    except DemoRefused as exc:
        print(f"vivla publish-demo: {exc.reason}", file=sys.stderr)
        return 2
    frames = itertools.chain([first], frames)
    context = rclpy.Context()
    rclpy.init(context=context)
    node = Node("vivla_publish_demo", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    spin = threading.Thread(target=lambda: _spin_quietly(executor), daemon=True)
    code = 0
    try:
        # entities first, then spin: creating subscriptions while rclpy 7.1.6's executor waits can kill its spin
        # thread ('NoneType' object has no attribute 'handle'), and then no status verdict ever arrives
        pub = DemoPublisher(node, compressed=args.compressed, topic=args.topic, encoding=args.encoding)
        spin.start()
        if not pub.wait_for_subscribers(args.wait_s):
            print(
                f"vivla publish-demo: no subscriber on {pub.topic} and {C.TOPIC_DEMO_CONTROL} after "
                f"{args.wait_s:g} s (is `vivla node ingest` running, with the same ROS_DOMAIN_ID?)",
                file=sys.stderr,
            )
            return 1
        from tqdm import tqdm

        bar = tqdm(desc="publishing demo", unit="frame", disable=args.json or not sys.stderr.isatty())
        try:
            summary = pub.publish_frames(
                frames,
                speed=args.speed,
                control=not args.no_control,
                progress=lambda n: bar.update(1),
            )
        except DemoRefused as exc:  # the file failed mid-way: discard the partial demo ('clear')
            print(f"vivla publish-demo: {exc.reason}; sent 'clear'", file=sys.stderr)
            if not args.no_control:
                pub.send_control("clear")
            return 2
        finally:
            bar.close()
        summary["file"] = str(path)
        summary["topic"] = pub.topic
        if args.wait_result > 0 and not args.no_control:
            result = pub.wait_result(args.wait_result)
            summary["result"] = result
            if result is None:
                code = 1
                print(
                    f"vivla publish-demo: no verdict on {C.TOPIC_DEMO_STATUS} within {args.wait_result:g} s",
                    file=sys.stderr,
                )
            elif result.get("event") == "refused":
                code = 1
                print(f"vivla publish-demo: the ingest node refused the demo: {result.get('reason')}", file=sys.stderr)
        if not summary["acked"]:
            print("vivla publish-demo: warning: not every message was acknowledged by the subscriber", file=sys.stderr)
        if args.json:
            print(json.dumps(summary, default=str))
        else:
            res = summary.get("result") or {}
            print(
                f"published {summary['frames']} frames ({summary['duration_s']:.2f} s) from {path} on {pub.topic}"
                + (
                    f"; ingest: {res.get('event')} {res.get('demo_id', '')} {res.get('reason', '')}".rstrip()
                    if res
                    else ""
                )
            )
        return code
    finally:
        executor.shutdown(timeout_sec=2.0)
        node.destroy_node()
        if context.ok():
            rclpy.shutdown(context=context)
        if spin.is_alive():
            spin.join(timeout=3.0)


def _spin_quietly(executor) -> None:
    from rclpy.executors import ExternalShutdownException

    try:
        executor.spin()
    except (ExternalShutdownException, Exception):  # context shut down under us at exit
        pass


if __name__ == "__main__":
    from vivla_ros.cli import main as _cli

    sys.exit(_cli(["publish-demo", *sys.argv[1:]]))
