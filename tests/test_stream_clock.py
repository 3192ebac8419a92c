"""The controller's 1 kHz stream clock without DDS (``vivla_ros.core.stream_clock``): a fake node clock and a fake
monotonic clock drive it pass by pass."""

from __future__ import annotations

import pytest

from vivla_ros.core.stream_clock import StreamClock, StreamClockConfig, StreamStats

MS = 1_000_000


class FakeMono:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def drain(clock: StreamClock) -> list[int]:
    out = []
    while clock.due():
        out.append(clock.take())
    return out


def make(**kw) -> tuple[StreamClock, FakeMono]:
    mono = FakeMono()
    cfg = StreamClockConfig(**{"stall_restart_s": 0.0, "state_timeout_s": 1.0, **kw})
    return StreamClock(cfg, t0_ns=10_000 * MS, monotonic=mono), mono


def test_wall_clock_sends_each_stamp_once_on_the_integer_grid():
    clock, mono = make()
    sent = []
    for k in range(0, 50):
        now = 10_000 * MS + k * MS + 300_000  # each pass 0.3 ms after a grid point
        step = clock.plan(now, t_meas_s=now * 1e-9, state_lost=False)
        assert step.sleep_s == 0 and not step.lose_state and not step.reanchored
        sent += drain(clock)
        clock.end_pass(len(sent), now)
    assert sent == [10_000 * MS + k * MS for k in range(50)]
    assert clock.stats.cycles == 50 and clock.stats.skipped == 0


def test_early_pass_waits_at_most_one_period():
    clock, _ = make()
    drain(clock) if clock.plan(10_000 * MS, 10.0, False).sleep_s == 0 else None
    step = clock.plan(10_000 * MS + 200_000, 10.0, False)  # the next stamp is 0.8 ms away
    assert step.sleep_s == pytest.approx(0.8e-3)
    assert not clock.due()


def test_a_short_stall_is_caught_up_back_to_back_and_counted_as_a_burst():
    clock, _ = make(max_catchup=100)
    clock.plan(10_000 * MS, 10.0, False)
    drain(clock)
    now = 10_000 * MS + 40 * MS  # 40 ms late: under max_catchup
    step = clock.plan(now, now * 1e-9, False)
    sent = drain(clock)
    clock.end_pass(len(sent), now)
    assert step.sleep_s == 0 and not step.reanchored
    assert len(sent) == 40 and sent[-1] == now
    assert clock.stats.bursts == 1 and clock.stats.max_burst == 40 and clock.stats.skipped == 0


def test_a_long_stall_skips_ahead_and_restarts_from_rest_past_stall_restart():
    clock, _ = make(max_catchup=100, stall_restart_s=0.25)
    clock.plan(10_000 * MS, 10.0, False)
    drain(clock)
    now = 10_000 * MS + 400 * MS
    step = clock.plan(now, now * 1e-9, False)
    sent = drain(clock)
    assert step.restart_from_rest.startswith("command stream stalled for 399 ms; restarting")
    assert step.reanchored == step.restart_from_rest and clock.stats.reanchors == 1
    assert len(sent) == 101  # the stamps of the last max_catchup periods, both ends in, ending at now
    assert sent[-1] == now and clock.stats.skipped == 299


def test_a_stall_below_stall_restart_resumes_where_it_left_off():
    clock, _ = make(max_catchup=100, stall_restart_s=0.0)
    clock.plan(10_000 * MS, 10.0, False)
    drain(clock)
    now = 10_000 * MS + 200 * MS
    step = clock.plan(now, now * 1e-9, False)
    assert not step.restart_from_rest
    assert step.reanchored and "resuming where it left off" in step.reanchored  # skipped 99 > 50
    assert len(drain(clock)) == 101


def test_no_joint_state_pauses_the_stream_and_reports_once():
    clock, _ = make(state_timeout_s=0.1)
    clock.plan(10_000 * MS, 10.0, False)
    drain(clock)
    now = 10_000 * MS + 5 * MS
    step = clock.plan(now, t_meas_s=9.5, state_lost=False)
    assert step.lose_state and step.paused and step.error.startswith("no joint state for 0.51 s")
    assert step.sleep_s == pytest.approx(1e-3) and not clock.due()
    # still lost: paused again, no second error; the grid follows the clock so nothing piles up
    step = clock.plan(now + 30 * MS, t_meas_s=9.5, state_lost=True)
    assert step.paused and not step.lose_state and not step.error  # already lost: nothing to (re)set
    assert clock.t_next == now + 30 * MS
    # the state is back (the node's joint-state callback cleared state_lost): the next stamp is the clock's
    step = clock.plan(now + 31 * MS, t_meas_s=(now + 31 * MS) * 1e-9, state_lost=False)
    assert step.sleep_s == 0 and drain(clock) == [now + 30 * MS, now + 31 * MS]


def test_a_clock_glitch_back_is_waited_out_but_a_reset_loses_the_state():
    clock, mono = make()
    clock.plan(12_000 * MS, 12.0, False)
    t_next = clock.t_next
    drain(clock)
    step = clock.plan(10_000 * MS, 12.0, False)  # 2 s back
    assert step.sleep_s == pytest.approx(2e-4) and not step.lose_state and not step.reanchored
    mono.t += 0.1
    assert not clock.plan(10_000 * MS, 12.0, False).lose_state  # still within the confirm window
    mono.t += 0.15
    step = clock.plan(10_001 * MS, 12.0, False)  # back for 0.25 s: a restarted sim
    assert step.lose_state and step.paused and step.reanchored and "clock jumped back" in step.reanchored
    assert clock.t_next == 10_001 * MS < t_next
    assert not step.error  # the reason is the re-anchor, not a state timeout


def test_a_glitch_that_recovers_resets_the_confirm_window():
    clock, mono = make()
    clock.plan(12_000 * MS, 12.0, False)
    drain(clock)
    clock.plan(10_000 * MS, 12.0, False)
    mono.t += 0.15
    assert clock.plan(12_001 * MS, 12.0, False).sleep_s == 0  # back to normal
    drain(clock)
    mono.t += 0.1
    clock.plan(10_000 * MS, 12.0, False)  # back again: a new window starts
    mono.t += 0.15
    assert not clock.plan(10_000 * MS, 12.0, False).lose_state


def test_sim_time_runs_lead_ahead_of_the_clock_and_polls():
    clock, _ = make(sim_time=True, lead_ns=20 * MS)
    step = clock.plan(10_000 * MS, 10.0, False)
    assert step.sleep_s == 0
    assert len(drain(clock)) == 21  # stamps up to 20 ms ahead of /clock
    step = clock.plan(10_000 * MS, 10.0, False)  # /clock has not moved: poll, do not sleep a period
    assert step.sleep_s == pytest.approx(2e-4)


def test_stats_are_shared_across_activations_and_rate_is_measured():
    stats = StreamStats()
    mono = FakeMono()
    for _ in range(2):
        clock = StreamClock(StreamClockConfig(state_timeout_s=0.0), 0, stats=stats, monotonic=mono)
        for k in range(1000):
            clock.plan(k * MS, 0.0, False)
            n = len(drain(clock))
            mono.t += 1e-3
            clock.end_pass(n, k * MS)
    assert stats.cycles == 2000
    assert stats.rate_hz == pytest.approx(1000.0, rel=0.01)


@pytest.mark.parametrize(
    "field,value",
    [
        ("dt_ns", 0),
        ("dt_ns", 1.5),
        ("lead_ns", -1),
        ("max_catchup", 0),
        ("stall_restart_s", -1.0),
        ("state_timeout_s", float("nan")),
    ],
)
def test_config_quotes_the_bad_value(field, value):
    with pytest.raises(ValueError, match=f"{field}={value!r}"):
        StreamClockConfig(**{field: value})
