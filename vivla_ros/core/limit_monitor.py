"""Independent check of a joint command stream against the Franka limits (ROS-free).

``CommandLimitMonitor.add(t, q)`` takes each commanded arm position with its time (s) and checks, like libfranka
does on the real robot: position within [Q_MIN, Q_MAX], and the velocity / acceleration / jerk *implied by
consecutive commands* (finite differences) within DQ_MAX / DDQ_MAX / DDDQ_MAX (times ``1 + rel_tol``).
Differences are only taken across commands exactly one control period apart (a gap, e.g. a message lost on
the way to the monitor, or a pause in the stream, restarts the difference chain instead of producing a bogus
huge "velocity"); every restart is counted in ``gaps``. A non-finite command is a violation.

This is the reliability suite's referee: it shares no code with the controller it checks.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from vivla_ros import constants as C


@dataclass
class Violation:
    t: float
    kind: str  # "position", "velocity", "acceleration", "jerk", "non_finite"
    joint: int
    value: float
    limit: float

    def __str__(self) -> str:
        return (
            f"t={self.t:.4f}s {C.ARM_JOINTS[self.joint] if 0 <= self.joint < 7 else '?'} {self.kind} "
            f"{self.value:.4g} > limit {self.limit:.4g}"
        )


@dataclass
class CommandLimitMonitor:
    """Finite-difference limit check of a 1 kHz arm command stream."""

    #: s, the control period; consecutive commands further apart than this (+- period_tol) start a new chain
    period_s: float = C.CONTROL_PERIOD_S
    #: relative tolerance of the period match
    period_tol: float = 0.2
    #: relative tolerance on the velocity / acceleration / jerk limits (the sim uses 0.02)
    rel_tol: float = 0.02
    #: rad, tolerance on the position limits
    pos_tol: float = 1e-4
    #: keep at most this many violations (the count goes on)
    keep: int = 100
    violations: list[Violation] = field(default_factory=list)
    n_violations: int = 0
    n_commands: int = 0
    gaps: int = 0
    #: largest |v|/DQ_MAX, |a|/DDQ_MAX, |j|/DDDQ_MAX seen (1.0 = at the limit)
    peak_ratio: dict = field(default_factory=lambda: {"velocity": 0.0, "acceleration": 0.0, "jerk": 0.0})

    def __post_init__(self) -> None:
        self._qmin = np.asarray(C.Q_MIN) - self.pos_tol
        self._qmax = np.asarray(C.Q_MAX) + self.pos_tol
        self._lim = {
            "velocity": np.asarray(C.DQ_MAX),
            "acceleration": np.asarray(C.DDQ_MAX),
            "jerk": np.asarray(C.DDDQ_MAX),
        }
        self._hist: list[tuple[float, np.ndarray]] = []  # the current chain, last 4 commands

    def reset_chain(self) -> None:
        """Start a new difference chain (e.g. the stream was restarted on purpose)."""
        self._hist.clear()

    def _flag(self, t: float, kind: str, joint: int, value: float, limit: float) -> None:
        self.n_violations += 1
        if len(self.violations) < self.keep:
            self.violations.append(Violation(t, kind, joint, float(value), float(limit)))

    def add(self, t: float, q) -> int:
        """One command at time ``t`` (s); returns the number of new violations."""
        before = self.n_violations
        q = np.asarray(q, float).reshape(-1)[: len(C.ARM_JOINTS)]
        self.n_commands += 1
        if q.size != len(C.ARM_JOINTS) or not np.all(np.isfinite(q)) or not np.isfinite(t):
            self._flag(float(t) if np.isfinite(t) else 0.0, "non_finite", -1, float("nan"), 0.0)
            self._hist.clear()
            return self.n_violations - before
        for j in np.flatnonzero((q < self._qmin) | (q > self._qmax)):
            lim = C.Q_MIN[j] if q[j] < self._qmin[j] else C.Q_MAX[j]
            self._flag(t, "position", int(j), q[j], lim)
        if self._hist:
            dt = t - self._hist[-1][0]
            if abs(dt - self.period_s) > self.period_tol * self.period_s:
                self.gaps += 1
                self._hist.clear()
        self._hist.append((t, q))
        del self._hist[:-4]
        h = [x[1] for x in self._hist]
        dt = self.period_s
        derivs = []
        if len(h) >= 2:
            derivs.append(("velocity", (h[-1] - h[-2]) / dt))
        if len(h) >= 3:
            derivs.append(("acceleration", (h[-1] - 2 * h[-2] + h[-3]) / dt**2))
        if len(h) >= 4:
            derivs.append(("jerk", (h[-1] - 3 * h[-2] + 3 * h[-3] - h[-4]) / dt**3))
        for kind, d in derivs:
            lim = self._lim[kind]
            ratio = np.abs(d) / lim
            self.peak_ratio[kind] = max(self.peak_ratio[kind], float(np.max(ratio)))
            for j in np.flatnonzero(ratio > 1.0 + self.rel_tol):
                self._flag(t, kind, int(j), abs(d[j]), lim[j])
        return self.n_violations - before

    def add_stream(self, ts, qs) -> int:
        return sum(self.add(t, q) for t, q in zip(ts, qs))

    def summary(self) -> dict:
        return {
            "commands": self.n_commands,
            "violations": self.n_violations,
            "gaps": self.gaps,
            "peak_ratio": {k: round(v, 4) for k, v in self.peak_ratio.items()},
            "first_violations": [str(v) for v in self.violations[:5]],
        }
