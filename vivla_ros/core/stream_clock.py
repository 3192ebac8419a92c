"""The controller's 1 kHz stream clock, ROS-free: which command stamps are due now, and what a late, stalled or
restarted clock means for the stream.

The controller node's 1 kHz thread asks ``StreamClock.plan`` once per pass with the node clock's time and how fresh
the measured arm state is. The answer (``StreamStep``) is to wait (``sleep_s``), or to send every due stamp
(``take`` while ``due``), and it says what to log and what to tell the chunk executor: a stall long enough to restart
the motion from rest, a clock that went back (a sim reset: the arm state is lost until the next joint state), or no
joint state for ``state_timeout_s`` (the stream pauses). Stamps are integer ns: a float of seconds since 1970 holds
the 1 ms grid only to ~240 ns, so its stamps would step by 999,936 ns.

Wall clock: stamp ``t`` is due once the clock reaches ``t``. Sim time: up to ``lead_ns`` ahead of /clock, so a sim
that steps per command (lockstep) always has a few queued and a sim that runs on its own never gets more than it
consumes. Up to ``max_catchup`` late stamps are sent back to back; after a longer stall the stream skips ahead
(positions stay continuous: the executor samples its trajectory at the new stamps).
"""

from __future__ import annotations

import dataclasses
import time

#: a clock this far behind the stream (beyond the lead) went back, not just jittered (ns)
CLOCK_BACK_NS = 500_000_000
#: a clock that stays back this long is a restarted robot or sim, not a glitch (s of monotonic time)
CLOCK_BACK_CONFIRM_S = 0.2
#: a stall that skipped more stamps than this is logged as a re-anchor even below ``stall_restart_s``
SKIP_REPORT = 50


@dataclasses.dataclass(frozen=True)
class StreamClockConfig:
    """How the stream keeps time (from the controller node's parameters)."""

    #: stream period (ns); 1 kHz: 1,000,000
    dt_ns: int = 1_000_000
    #: the node runs on sim time (/clock): stamps go out up to ``lead_ns`` ahead of it
    sim_time: bool = False
    #: on sim time, how far ahead of /clock commands are sent (ns; 0 on wall time)
    lead_ns: int = 0
    #: a stall at least this long restarts the motion from rest (s; 0: never)
    stall_restart_s: float = 0.25
    #: no joint state for this long pauses the stream until one comes (s; 0: never)
    state_timeout_s: float = 0.1
    #: late stamps sent back to back before the stream skips ahead
    max_catchup: int = 100

    def __post_init__(self):
        if not (isinstance(self.dt_ns, int) and self.dt_ns > 0):
            raise ValueError(f"dt_ns={self.dt_ns!r} must be a positive integer (ns)")
        if not (isinstance(self.lead_ns, int) and self.lead_ns >= 0):
            raise ValueError(f"lead_ns={self.lead_ns!r} must be an integer >= 0 (ns)")
        if not self.stall_restart_s >= 0:
            raise ValueError(f"stall_restart_s={self.stall_restart_s!r} must be >= 0")
        if not self.state_timeout_s >= 0:
            raise ValueError(f"state_timeout_s={self.state_timeout_s!r} must be >= 0")
        if not (isinstance(self.max_catchup, int) and self.max_catchup >= 1):
            raise ValueError(f"max_catchup={self.max_catchup!r} must be an integer >= 1")


@dataclasses.dataclass
class StreamStats:
    """What the stream did (the ``loop`` block of the controller's status)."""

    cycles: int = 0  #: commands sent
    bursts: int = 0  #: passes that sent more than one command back to back
    reanchors: int = 0  #: stalls and clock jumps the stream re-anchored after
    rate_hz: float = 0.0  #: commands per second over the last second
    max_burst: int = 0  #: most commands sent in one pass
    ahead_ms: float = 0.0  #: how far the next stamp is ahead of the clock after the last pass (ms)
    skipped: int = 0  #: stamps skipped after stalls
    last_reanchor: str = ""  #: why the stream last re-anchored


@dataclasses.dataclass
class StreamStep:
    """One pass's answer: what to log, what to tell the executor, and whether to send or wait."""

    #: wait this long before the next pass (s); 0: send the due stamps now (``StreamClock.due`` / ``take``)
    sleep_s: float = 0.0
    #: why the stream re-anchored in this pass ("" if it did not; for a rate-limited warning, the stats count it)
    reanchored: str = ""
    #: restart the motion from rest at the measured state, for this reason
    restart_from_rest: str = ""
    #: the arm state became lost in this pass (clock went back, or no joint state): pause until the next joint state
    #: (False while it stays lost: the node's joint-state callback clears it, and a pass must not undo that)
    lose_state: bool = False
    #: the stream is paused in this pass (no arm state)
    paused: bool = False
    #: an error to log once (the state timed out)
    error: str = ""


class StreamClock:
    """The 1 kHz stamp grid of one activation (see the module docstring)."""

    def __init__(
        self, config: StreamClockConfig, t0_ns: int, stats: StreamStats | None = None, monotonic=time.monotonic
    ):
        self.config = config
        self.t_next = int(t0_ns)  #: the next stamp to send (ns of the node clock)
        self.stats = stats if stats is not None else StreamStats()
        self._mono = monotonic
        self._horizon = int(t0_ns)
        self._back_since: float | None = None
        self._rate_t0, self._rate_n = monotonic(), 0

    def plan(self, now_ns: int, t_meas_s: float, state_lost: bool) -> StreamStep:
        """The pass at node time ``now_ns`` with the last joint state at ``t_meas_s`` (node time, s)."""
        cfg, st = self.config, self.stats
        step = StreamStep()
        horizon = now_ns + cfg.lead_ns
        if horizon < self.t_next - cfg.lead_ns - CLOCK_BACK_NS:  # clock jumped back: a sim reset if it stays back
            mono = self._mono()
            self._back_since = mono if self._back_since is None else self._back_since
            if mono - self._back_since <= CLOCK_BACK_CONFIRM_S:  # a one-off glitch of the clock: wait for it
                step.sleep_s = 2e-4
                return step
            self._reanchor(step, f"clock jumped back from {self.t_next * 1e-9:.3f} s to {now_ns * 1e-9:.3f} s")
            self.t_next = now_ns
            # a clock that went back is a restarted robot (a sim reset): it now stands where its reset put it and
            # takes the next command as the start of a motion, so the stream pauses until a joint state says where
            # that is and restarts at rest from there
            step.lose_state = state_lost = True
        self._back_since = None
        if horizon < self.t_next:
            step.sleep_s = min(self.t_next - horizon, cfg.dt_ns) * 1e-9 if not cfg.sim_time else 2e-4
            return step
        if self.t_next < horizon - cfg.dt_ns * cfg.max_catchup:  # stalled (or the clock leapt): skip ahead
            behind = (horizon - self.t_next) * 1e-9
            skipped = (horizon - self.t_next) // cfg.dt_ns - cfg.max_catchup
            st.skipped += skipped
            self.t_next += skipped * cfg.dt_ns
            if cfg.stall_restart_s > 0 and behind >= cfg.stall_restart_s:
                why = f"command stream stalled for {1e3 * behind:.0f} ms; restarting the motion from rest"
                self._reanchor(step, why)
                step.restart_from_rest = why
            elif skipped > SKIP_REPORT:
                self._reanchor(step, f"command stream stalled for {1e3 * behind:.0f} ms; resuming where it left off")
        now_s = now_ns * 1e-9
        if cfg.state_timeout_s > 0 and (state_lost or now_s - t_meas_s > cfg.state_timeout_s):
            # no measured state: never stream to a robot that may have restarted elsewhere (it would take the stale
            # command as a jump); the next joint state restarts the stream at rest from there
            if not state_lost:
                step.error = (
                    f"no joint state for {now_s - t_meas_s:.2f} s: command stream paused until the arm state is back"
                )
                step.lose_state = True
            step.paused = True
            self.t_next = horizon
            step.sleep_s = cfg.dt_ns * 1e-9
            return step
        self._horizon = horizon
        return step

    def due(self) -> bool:
        """Whether the next stamp is due in this pass."""
        return self.t_next <= self._horizon

    def take(self) -> int:
        """The next due stamp (ns); the grid moves on by one period."""
        t = self.t_next
        self.t_next += self.config.dt_ns
        self.stats.cycles += 1
        return t

    def end_pass(self, n: int, now_ns: int) -> None:
        """Book a pass that sent ``n`` stamps at node time ``now_ns``."""
        st = self.stats
        if n > 1:
            st.bursts += 1
            st.max_burst = max(st.max_burst, n)
        self._rate_n += n
        st.ahead_ms = 1e-6 * (self.t_next - now_ns)
        mono = self._mono()
        if mono - self._rate_t0 >= 1.0:
            st.rate_hz = self._rate_n / (mono - self._rate_t0)
            self._rate_t0, self._rate_n = mono, 0

    def _reanchor(self, step: StreamStep, why: str) -> None:
        self.stats.reanchors += 1
        self.stats.last_reanchor = why
        step.reanchored = why  # at most one a pass: a clock that went back leaves nothing to skip
