"""Bounded waiting helpers for tests and bring-up. Every wait has a deadline."""

from __future__ import annotations

import time
from typing import Callable


class WaitTimeout(AssertionError):
    pass


def wait_until(predicate: Callable[[], bool], timeout_s: float, *, executor=None, period_s: float = 0.01,
               what: str = "condition") -> None:
    """Return once ``predicate()`` is true; raise WaitTimeout after ``timeout_s`` seconds.

    With an ``executor`` the wait spins it (``spin_once``); without one it sleeps (use that when the
    executor already spins on another thread).
    """
    deadline = time.monotonic() + timeout_s
    while True:
        if predicate():
            return
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            raise WaitTimeout(f"timed out after {timeout_s:.1f}s waiting for {what}")
        if executor is not None:
            executor.spin_once(timeout_sec=min(period_s, remaining))
        else:
            time.sleep(min(period_s, remaining))
