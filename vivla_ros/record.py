"""``vivla record``: record the stack's topics into a rosbag2 (written with ``rosbags``; no ROS install needed).

    vivla record --out runs/bag1 --duration 30            # the stack's topics (STACK_TOPICS) that exist
    vivla record --topics /joint_states /demo/status      # these topics
    vivla record --all --storage mcap                     # every topic seen (rediscovered every second)

Two reusable parts (``vivla demo`` uses them for its run folder):

* ``BagRecorder`` (ROS-free): a rosbag2 writer around ``rosbags.rosbag2.Writer``: ``add_topic``,
  ``write(topic, t_ns, cdr_bytes)``, ``close()``. Thread-safe. A write error (disk full, I/O error, the
  ``max_bytes`` bound) stops the recording with ``error`` set and a clear message; later writes are ignored
  and nothing is raised into the caller's callbacks.
* ``TopicRecorder(node, recorder, topics)``: raw (already serialised CDR) subscriptions on an rclpy node, QoS
  matched to the publishers (reliable / transient local when every publisher is), taken by a thread of its own
  instead of the node's executor, a bounded queue (oldest dropped and counted) and a writer thread, so a slow
  disk never blocks anything. Through an executor, each message cost ~1-2 ms of Python here: the 1 kHz command
  stream overflowed the DDS queues and 9 of 10 commands never reached the bag (a ``vivla demo`` bag held 1209
  of ~12,600), uncounted.
"""

from __future__ import annotations

import argparse
import collections
import concurrent.futures
import importlib
import json
import sys
import threading
import time
from pathlib import Path
from typing import Any, Iterable

from vivla_ros.taken import detach, reattach, take

from vivla_ros import constants as C

#: the stack's topics (recorded by default when they exist)
STACK_TOPICS: tuple[str, ...] = (
    C.TOPIC_JOINT_STATES,
    C.TOPIC_JOINT_COMMAND,
    C.TOPIC_GRIPPER_COMMAND,
    C.TOPIC_TARGET_POSE,
    C.TOPIC_ESTOP,
    C.TOPIC_CONTROLLER_STATUS,
    C.TOPIC_ARM_ERROR,
    C.TOPIC_DIAGNOSTICS,
    C.TOPIC_CLOCK,
    C.TOPIC_AGENTVIEW_IMAGE,
    C.TOPIC_AGENTVIEW_INFO,
    C.TOPIC_WRIST_IMAGE,
    C.TOPIC_WRIST_INFO,
    C.TOPIC_TASK_SUCCESS,
    C.TOPIC_ACTION_CHUNK,
    C.TOPIC_LATENT_ACTIONS,
    C.TOPIC_TASK_PROGRESS,
    C.TOPIC_POLICY_STATUS,
    C.TOPIC_INSTRUCTION,
    C.TOPIC_DEMO_VIDEO,
    C.TOPIC_DEMO_VIDEO_COMPRESSED,
    C.TOPIC_DEMO_CONTROL,
    C.TOPIC_DEMO_STATUS,
    C.TOPIC_DEMO_PROCESSED,
)
#: never recorded by --all
IGNORED_TOPICS: tuple[str, ...] = ("/rosout", "/parameter_events")


class RecordingError(RuntimeError):
    """The recording could not be opened or had to stop."""


class BagRecorder:
    """A rosbag2 writer (see the module docstring). ``out_dir`` must not exist yet (rosbag2 convention)."""

    def __init__(
        self,
        out_dir: str | Path,
        *,
        storage: str = "sqlite3",
        max_bytes: int | None = None,
        version: int = 8,
        typestore=None,
    ):
        from rosbags.rosbag2 import StoragePlugin, Writer
        from rosbags.typesys import Stores, get_typestore

        if storage not in ("sqlite3", "mcap"):
            raise ValueError(f"storage={storage!r} must be 'sqlite3' or 'mcap'")
        if max_bytes is not None and (not isinstance(max_bytes, int) or max_bytes <= 0):
            raise ValueError(f"max_bytes={max_bytes!r} must be a positive int or None")
        self.path = Path(out_dir)
        if self.path.exists():
            raise RecordingError(f"bag folder {str(self.path)!r} already exists (choose a new --out)")
        self.max_bytes = max_bytes
        self.typestore = typestore or get_typestore(Stores.ROS2_JAZZY)
        self._lock = threading.Lock()
        self._conns: dict[str, Any] = {}
        self.counts: dict[str, int] = collections.Counter()
        self.bytes_written = 0
        self.error: str | None = None
        self.skipped: dict[str, str] = {}  # topic -> why it is not recorded
        self._closed = False
        # every Writer call runs on this one thread (the sqlite3 storage may only be used from the thread
        # that opened it), so write() may be called from any thread
        self._io = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="vivla-bag-io")
        plugin = StoragePlugin.SQLITE3 if storage == "sqlite3" else StoragePlugin.MCAP
        self._writer = Writer(self.path, version=version, storage_plugin=plugin)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._run(self._writer.open)
        except Exception as exc:
            self._io.shutdown(wait=False)
            raise RecordingError(f"cannot create bag {str(self.path)!r}: {exc}") from None

    def _run(self, fn, *args, **kwargs):
        return self._io.submit(fn, *args, **kwargs).result()

    @property
    def ok(self) -> bool:
        return self.error is None and not self._closed

    def topics(self) -> list[str]:
        with self._lock:
            return list(self._conns)

    def add_topic(self, topic: str, msgtype: str, offered_qos_profiles: Iterable = ()) -> bool:
        """Register ``topic`` of ROS type ``msgtype`` ('pkg/msg/Type'); False when it cannot be recorded."""
        with self._lock:
            if not self.ok:
                return False
            if topic in self._conns:
                return True
            if msgtype not in self.typestore.types:
                self.skipped[topic] = f"type {msgtype} is not in the Jazzy typestore"
                return False
            try:
                self._conns[topic] = self._run(
                    self._writer.add_connection,
                    topic,
                    msgtype,
                    typestore=self.typestore,
                    offered_qos_profiles=list(offered_qos_profiles),
                )
            except Exception as exc:
                self._fail(f"cannot add topic {topic}: {exc}")
                return False
            return True

    def write(self, topic: str, t_ns: int, data: bytes | memoryview) -> bool:
        """Write one serialised (CDR) message; False (and no exception) once the recording has stopped."""
        with self._lock:
            if not self.ok:
                return False
            conn = self._conns.get(topic)
            if conn is None:
                return False
            n = len(data)
            if self.max_bytes is not None and self.bytes_written + n > self.max_bytes:
                self._fail(f"size limit reached: {self.bytes_written + n} bytes > max_bytes={self.max_bytes}")
                return False
            try:
                self._run(self._writer.write, conn, int(t_ns), bytes(data))
            except Exception as exc:  # OSError (disk full, EFBIG), sqlite3 errors, ...
                self._fail(f"write failed on {topic}: {exc.__class__.__name__}: {exc}")
                return False
            self.bytes_written += n
            self.counts[topic] += 1
            return True

    def _fail(self, reason: str) -> None:
        if self.error is None:
            self.error = f"recording to {self.path} stopped: {reason}"
        self._close_writer()

    def _close_writer(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self._run(self._writer.close)
        except Exception as exc:  # the disk may still be full: say so, keep the first error
            if self.error is None:
                self.error = f"recording to {self.path} stopped: closing the bag failed: {exc}"
        finally:
            self._io.shutdown(wait=True)

    def close(self) -> dict:
        """Close the bag (idempotent); returns a summary dict (path, messages per topic, bytes, error)."""
        with self._lock:
            self._close_writer()
            return self.summary()

    def summary(self) -> dict:
        return {
            "path": str(self.path),
            "messages": dict(self.counts),
            "total_messages": int(sum(self.counts.values())),
            "bytes": int(self.bytes_written),
            "error": self.error,
            "skipped": dict(self.skipped),
        }


def import_msg_class(msgtype: str):
    """'pkg/msg/Type' -> the rclpy message class (None when not importable)."""
    try:
        pkg, kind, name = msgtype.split("/")
        return getattr(importlib.import_module(f"{pkg}.{kind}"), name)
    except (ValueError, ImportError, AttributeError):
        return None


class TopicRecorder:
    """Raw subscriptions on ``node`` feeding a ``BagRecorder`` (see the module docstring).

    ``topics``: names to record (those not yet published are picked up when they appear); None: every topic
    except ``IGNORED_TOPICS``. Discovery runs every ``discover_period_s`` on a timer of ``node``; the messages are
    taken by the ``vivla-record-take`` thread (the subscriptions are not in any executor's wait set), stamped with
    ``node``'s clock when taken.
    """

    def __init__(
        self,
        node,
        recorder: BagRecorder,
        topics: Iterable[str] | None = None,
        *,
        queue_size: int = 2000,
        discover_period_s: float = 1.0,
        depth: int = 100,
    ):
        from rclpy.callback_groups import MutuallyExclusiveCallbackGroup

        self.node = node
        self.recorder = recorder
        self.wanted = None if topics is None else list(topics)
        self.depth = int(depth)
        self._subs: dict[str, Any] = {}
        self._queue: collections.deque = collections.deque(maxlen=int(queue_size))
        self._cond = threading.Condition()
        self.dropped = 0
        self.tap_errors = 0
        self._stop = threading.Event()
        self._reported = False
        self._group = MutuallyExclusiveCallbackGroup()
        self._subs_lock = threading.Lock()
        self._taps: dict[str, list] = {}  # topic -> [fn(cdr bytes, t_ns)], called on the take thread
        self._thread = threading.Thread(target=self._write_loop, name="vivla-record-writer", daemon=True)
        self._thread.start()
        self._taker = threading.Thread(target=self._take_loop, name="vivla-record-take", daemon=True)
        self._taker.start()
        self.discover()
        self._timer = node.create_timer(discover_period_s, self.discover, callback_group=self._group)

    @property
    def failed(self) -> bool:
        return self.recorder.error is not None

    def _qos_for(self, topic: str):
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

        infos = self.node.get_publishers_info_by_topic(topic)
        reliable = bool(infos) and all(i.qos_profile.reliability == ReliabilityPolicy.RELIABLE for i in infos)
        latched = bool(infos) and all(i.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL for i in infos)
        return QoSProfile(
            history=HistoryPolicy.KEEP_LAST,
            depth=self.depth,
            reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
            durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
        )

    def discover(self) -> None:
        """Subscribe to wanted topics that have appeared (called periodically)."""
        if self._stop.is_set() or self.failed:
            return
        for topic, types in self.node.get_topic_names_and_types():
            if topic in self._subs or not types:
                continue
            if self.wanted is None:
                if topic in IGNORED_TOPICS:
                    continue
            elif topic not in self.wanted:
                continue
            if len(types) > 1:
                self.recorder.skipped[topic] = f"several types {types}"
                continue
            cls = import_msg_class(types[0])
            if cls is None or not self.recorder.add_topic(topic, types[0]):
                self.recorder.skipped.setdefault(topic, f"type {types[0]} cannot be imported")
                continue
            sub = self.node.create_subscription(
                cls,
                topic,
                lambda data, t=topic: self._on_message(t, data),
                self._qos_for(topic),
                callback_group=self._group,
                raw=True,
            )
            detach(self.node, sub)  # taken by the take thread: out of every executor's wait set
            with self._subs_lock:
                self._subs[topic] = sub

    def _on_message(self, topic: str, data: bytes, t_ns: int | None = None) -> None:
        t_ns = self.node.get_clock().now().nanoseconds if t_ns is None else t_ns
        with self._cond:
            if len(self._queue) == self._queue.maxlen:
                self.dropped += 1  # deque drops the oldest
            self._queue.append((topic, t_ns, data))
            self._cond.notify()

    def add_tap(self, topic: str, fn) -> None:
        """Also hand every message of ``topic`` (raw CDR bytes, the take time in ns) to ``fn``, on the take thread:
        a reader of a high-rate topic then costs no subscription and no executor callback of its own. ``fn`` must
        be quick; an exception in it is counted in ``tap_errors``, never raised."""
        self._taps.setdefault(topic, []).append(fn)

    def _tap(self, topic: str, data: bytes, t_ns: int) -> None:
        for fn in self._taps.get(topic, ()):
            try:
                fn(data, t_ns)
            except Exception:  # noqa: BLE001 - a reader's bug must not stop the recording
                self.tap_errors += 1

    def _take_loop(self) -> None:
        """Take every raw message DDS holds for each subscription, in turn; sleep 1 ms when there is none."""
        while not self._stop.is_set():
            with self._subs_lock:
                subs = list(self._subs.items())
            taken = 0
            for topic, sub in subs:
                for _ in range(500):  # bounded per round, so one busy topic cannot starve the others
                    data = take(sub, raw=True)
                    if data is None:
                        break
                    t_ns = self.node.get_clock().now().nanoseconds
                    self._on_message(topic, data, t_ns)
                    if topic in self._taps:
                        self._tap(topic, data, t_ns)
                    taken += 1
            if not taken:
                time.sleep(0.001)

    def _write_loop(self) -> None:
        while True:
            with self._cond:
                if not self._queue:
                    if self._stop.is_set():
                        return
                    self._cond.wait(0.1)
                    continue
                topic, t_ns, data = self._queue.popleft()
            if not self.recorder.write(topic, t_ns, data) and self.failed and not self._reported:
                self._reported = True
                self.node.get_logger().error(self.recorder.error)
                with self._cond:
                    self._queue.clear()

    def stop(self) -> dict:
        """Unsubscribe, write what is queued, close the bag; the summary dict."""
        self._stop.set()
        try:
            self._timer.cancel()
            self.node.destroy_timer(self._timer)
        except Exception:
            pass
        self._taker.join(timeout=5.0)
        with self._subs_lock:
            subs = list(self._subs.values())
            self._subs.clear()
        for sub in subs:
            try:
                reattach(self.node, sub)  # back in the node's list, so that it is destroyed properly
                self.node.destroy_subscription(sub)
            except Exception:
                pass
        with self._cond:
            self._cond.notify_all()
        self._thread.join(timeout=10.0)
        summary = self.recorder.close()
        summary["dropped"] = self.dropped
        return summary


# ---------------------------------------------------------------------- CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default=None, help="bag folder to create (default bags/vivla_<date>_<time>)")
    parser.add_argument(
        "--root",
        default=".",
        help="run folder: --out must resolve inside it (default: the current "
        "folder; symlinks and .. are resolved first)",
    )
    parser.add_argument(
        "--topics",
        nargs="+",
        default=None,
        metavar="TOPIC",
        help="topics to record (default: the stack's topics, see STACK_TOPICS)",
    )
    parser.add_argument("--all", action="store_true", help="record every topic seen")
    parser.add_argument("--duration", type=float, default=0.0, help="stop after this many seconds (0: Ctrl-C)")
    parser.add_argument("--storage", choices=("sqlite3", "mcap"), default="sqlite3", help="rosbag2 storage")
    parser.add_argument("--max-mb", type=float, default=0.0, help="stop recording beyond this size (MB; 0: none)")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")


def main(args) -> int:
    import rclpy
    from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
    from rclpy.node import Node

    if args.duration < 0 or args.max_mb < 0:
        print(f"vivla record: --duration={args.duration} and --max-mb={args.max_mb} must be >= 0", file=sys.stderr)
        return 2
    out = args.out or f"bags/vivla_{time.strftime('%Y%m%d_%H%M%S')}"
    from vivla_ros.core.paths import PathRefused, resolve_inside

    try:
        out = resolve_inside(out, getattr(args, "root", None) or ".", what="--out")
    except PathRefused as exc:
        print(f"vivla record: {exc}", file=sys.stderr)
        return 2
    try:
        recorder = BagRecorder(out, storage=args.storage, max_bytes=int(args.max_mb * 1e6) if args.max_mb > 0 else None)
    except (RecordingError, ValueError) as exc:
        print(f"vivla record: {exc}", file=sys.stderr)
        return 2
    topics = None if args.all else (args.topics or list(STACK_TOPICS))
    context = rclpy.Context()
    rclpy.init(context=context)
    node = Node("vivla_record", context=context)
    executor = MultiThreadedExecutor(num_threads=2, context=context)
    executor.add_node(node)
    rec = TopicRecorder(node, recorder, topics)
    deadline = time.monotonic() + args.duration if args.duration > 0 else None
    try:
        while context.ok() and not rec.failed and (deadline is None or time.monotonic() < deadline):
            executor.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        summary = rec.stop()
        executor.shutdown(timeout_sec=2.0)
        node.destroy_node()
        if context.ok():
            rclpy.shutdown(context=context)
    if args.json:
        print(json.dumps(summary))
    else:
        print(
            f"recorded {summary['total_messages']} messages ({summary['bytes']} bytes) on "
            f"{len(summary['messages'])} topics to {summary['path']}"
        )
    if summary["error"]:
        print(f"vivla record: {summary['error']}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    from vivla_ros.cli import main as _cli

    sys.exit(_cli(["record", *sys.argv[1:]]))
