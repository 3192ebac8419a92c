"""Subscriptions taken on a thread of the node's own instead of through its executor.

Each message an rclpy executor delivers costs ~1-2 ms of Python on this 2-core machine (it rebuilds its wait set
after every wake), so a 250 Hz or 1 kHz topic kept a node's executor thread at half a core or more (py-spy on the
running stack). A subscription that is *detached* from the executor is in no wait set; the node's own worker
thread takes its messages when it needs them (``take``), at a few microseconds each. The sim does this with the
1 kHz command stream (``sim_bridge/node.py``, which may not import this package).

    sub = node.create_subscription(JointState, "/joint_states", lambda _m: None, qos)
    detach(node, sub)                      # from now on only take() reads it
    while (msg := take(sub)) is not None:  # on the worker thread
        ...
    reattach(node, sub)                    # before node.destroy_node(), so that rclpy destroys it

``ClockTaker`` does the same for the ``/clock`` subscription of a node on sim time (``use_sim_time``): the worker
thread that needs the time takes the newest clock message itself and hands it to rclpy's ``TimeSource``, so the
node's clock, its timers and its time jumps behave as before.
"""

from __future__ import annotations

import threading


def detach(node, sub) -> None:
    """Take ``sub`` (and its QoS event handlers) out of the node's lists, so that no executor waits on it."""
    if sub in node._subscriptions:
        node._subscriptions.remove(sub)
        for handler in sub.event_handlers:
            node.remove_waitable(handler)


def reattach(node, sub) -> None:
    """Put a detached ``sub`` back (Node.destroy_node / destroy_subscription only destroy what is in the list)."""
    if sub not in node._subscriptions:
        node._subscriptions.append(sub)
        for handler in sub.event_handlers:
            node.add_waitable(handler)


def take(sub, raw: bool = False):
    """The next message DDS holds for ``sub`` (CDR bytes when ``raw``), or None when there is none or the
    subscription is being destroyed."""
    try:
        with sub.handle:
            got = sub.handle.take_message(sub.msg_type, raw)
    except Exception:  # noqa: BLE001 - destroyed at shutdown
        return None
    return None if got is None else got[0]


class ClockTaker:
    """The ``/clock`` of a sim-time node, taken by the thread that needs the time (see the module docstring).

    ``update()`` takes every clock message waiting and applies the newest; it is a no-op for a node on the wall
    clock. Any thread may call it (the worker before each decision, a callback before it stamps what it received):
    one at a time, so that messages are applied in the order DDS gave them (a thread that took an older one cannot
    apply it after another thread applied a newer one). Call ``restore()`` before the node is destroyed."""

    def __init__(self, node):
        self._node = node
        self._lock = threading.Lock()
        ts = getattr(node, "_time_source", None)
        self._ts = ts
        self._sub = getattr(ts, "_clock_sub", None) if ts is not None else None
        if self._sub is not None:
            detach(node, self._sub)

    @property
    def active(self) -> bool:
        return self._sub is not None

    def update(self) -> bool:
        """Apply the newest waiting clock message; True when there was one."""
        if self._sub is None:
            return False
        with self._lock:
            last = None
            for _ in range(1000):
                msg = take(self._sub)
                if msg is None:
                    break
                last = msg
            if last is None:
                return False
            self._ts.clock_callback(last)
            return True

    def restore(self) -> None:
        if self._sub is not None:
            reattach(self._node, self._sub)
            self._sub = None
