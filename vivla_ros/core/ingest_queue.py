"""ROS-free pieces of the ingest node: its bounded event queue and the rate limiter of its per-message statuses.

The node's subscriptions only put messages here (``EventQueue``); its assembly thread takes them in order. A
flood of refused frames or controls would flood ``/demo/status`` too: ``TokenBucket`` lets ~20 a second through
and counts the rest, so the next status says how many were held back.
"""

from __future__ import annotations

import collections
import threading
from typing import Any


class EventQueue:
    """Bounded FIFO of (kind, payload) by count and by bytes of frame payloads; when full, the oldest
    *frame* is dropped (and counted); control messages are kept (a flood of them is bounded at 2x)."""

    def __init__(self, maxlen: int, max_bytes: int = 256 * 1024 * 1024):
        self.maxlen = int(maxlen)
        self.max_bytes = int(max_bytes)
        self._items: collections.deque = collections.deque()  # (kind, payload, nbytes)
        self._cond = threading.Condition()
        self.bytes = 0
        self.dropped_frames = 0

    def _drop_oldest_frame(self) -> bool:
        for i, (k, _, nb) in enumerate(self._items):
            if k == "frame":
                del self._items[i]
                self.bytes -= nb
                self.dropped_frames += 1
                return True
        return False

    def put(self, kind: str, payload: Any, nbytes: int = 0) -> bool:
        with self._cond:
            if nbytes > self.max_bytes:
                self.dropped_frames += 1
                return False
            while self._items and (self.bytes + nbytes > self.max_bytes):
                if not self._drop_oldest_frame():
                    break
            if len(self._items) >= self.maxlen and not self._drop_oldest_frame():
                if kind == "frame" or len(self._items) >= 2 * self.maxlen:
                    return False  # full of control messages: refuse the new one
            self._items.append((kind, payload, nbytes))
            self.bytes += nbytes
            self._cond.notify()
            return True

    def get(self, timeout: float) -> tuple[str, Any] | None:
        with self._cond:
            if not self._items:
                self._cond.wait(timeout)
            if not self._items:
                return None
            kind, payload, nb = self._items.popleft()
            self.bytes -= nb
            return kind, payload

    def take_dropped(self) -> int:
        with self._cond:
            n, self.dropped_frames = self.dropped_frames, 0
            return n

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)


class TokenBucket:
    """A token bucket: ``rate_hz`` tokens a second, at most ``burst`` saved up; each event takes one."""

    def __init__(self, rate_hz: float, burst: float, now: float | None = None):
        if not (rate_hz > 0 and burst >= 1):
            raise ValueError(f"TokenBucket needs rate_hz > 0 and burst >= 1, got {rate_hz!r}, {burst!r}")
        self.rate_hz, self.burst = float(rate_hz), float(burst)
        self._tokens = self.burst
        self._last = now
        self._suppressed = 0

    def take(self, now: float) -> tuple[bool, int]:
        """(allowed, how many were refused since the last allowed one: reported with this one, then reset)."""
        if self._last is not None:
            self._tokens = min(self.burst, self._tokens + max(0.0, now - self._last) * self.rate_hz)
        self._last = now
        if self._tokens < 1.0:
            self._suppressed += 1
            return False, 0
        self._tokens -= 1.0
        n, self._suppressed = self._suppressed, 0
        return True, n
