"""A gate for repeated log lines on hot paths (a leaf module: no ROS, no vivla imports).

rclpy's ``throttle_duration_sec`` filters a line only after the logger has built its caller id with ``inspect``
(frame info, source lines), so every call costs what a printed line costs: 2.5 ms for a dropped line on this
2-core machine (measured: 200 calls of ``logger.warn('x', throttle_duration_sec=10)``). The sim's command path
called one per received command once it fell behind, and dropped from 1000 to ~4 physics steps per second. Ask
the gate first; call the logger only when it says the line is due::

    if self._log_gate.due("behind", 1.0):
        self.get_logger().error(f"... {expensive} ...")
"""

from __future__ import annotations

import time
from typing import Callable


class LogGate:
    """Per-key rate limit for log lines: ``due(key, period_s)`` is True at most once per ``period_s``."""

    def __init__(self, clock: Callable[[], float] = time.monotonic):
        self._clock = clock
        self._last: dict[str, float] = {}
        self._held: dict[str, int] = {}
        #: after ``due`` returned True: how many lines of that key it had held back before
        self.held_back = 0

    def due(self, key: str, period_s: float = 1.0) -> bool:
        now = self._clock()
        last = self._last.get(key)
        if last is not None and now - last < period_s:
            self._held[key] = self._held.get(key, 0) + 1
            return False
        self._last[key] = now
        self.held_back = self._held.pop(key, 0)
        return True

    def suffix(self) -> str:
        """ " (N similar lines held back)" after a ``due`` that held some back, else ""."""
        return f" ({self.held_back} similar lines held back)" if self.held_back else ""
