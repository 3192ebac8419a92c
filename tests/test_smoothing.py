"""ChunkExecutor: the 1 kHz command stream stays within the limits for any chunk stream (property-based),
passes waypoints on time, preempts without jumps, and the watchdog / e-stop stop the arm."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from vivla_ros import constants as C
from vivla_ros.core.smoothing import Chunk, ChunkExecutor, ExecutorConfig, State

DT = C.CONTROL_PERIOD_S
QMIN, QMAX = np.array(C.Q_MIN), np.array(C.Q_MAX)
VMAX, AMAX, JMAX = np.array(C.DQ_MAX), np.array(C.DDQ_MAX), np.array(C.DDDQ_MAX)
TOL = 1e-6  # relative tolerance on the finite-difference checks


def finite_differences(Q: np.ndarray):
    """[T,7] positions at 1 kHz -> velocity [T-1,7], acceleration [T-2,7], jerk [T-3,7]."""
    v = np.diff(Q, axis=0) / DT
    a = np.diff(v, axis=0) / DT
    j = np.diff(a, axis=0) / DT
    return v, a, j


def assert_within(Q: np.ndarray, scale: float, what: str) -> None:
    v, a, j = finite_differences(Q)
    for name, x, lim in (("velocity", v, VMAX), ("acceleration", a, AMAX), ("jerk", j, JMAX)):
        ratio = np.max(np.abs(x) / lim) if len(x) else 0.0
        assert ratio <= scale * (1 + TOL) + 1e-9, (
            f"{what}: {name} reached {ratio:.4f} x the Franka limit (allowed {scale})"
        )
    assert np.all(Q >= QMIN - 1e-9) and np.all(Q <= QMAX + 1e-9), f"{what}: position limit crossed"


def run(ex: ChunkExecutor, t0: float, seconds: float, events=()):
    """Step the executor; ``events`` = [(time, callable(now))]. Returns times [T], Q [T,7], dQ [T,7]."""
    events = sorted(events, key=lambda e: e[0])
    T, Q, D = [], [], []
    k = 0
    steps = int(round(seconds / DT))
    for i in range(steps):
        now = t0 + i * DT
        while k < len(events) and events[k][0] <= now:
            events[k][1](now)
            k += 1
        q, dq = ex.update(now)
        T.append(now)
        Q.append(q)
        D.append(dq)
    return np.array(T), np.array(Q), np.array(D)


def make_executor(**kw) -> ChunkExecutor:
    ex = ChunkExecutor(ExecutorConfig(**kw))
    ex.reset(C.Q_HOME, 0.0)
    return ex


# ---------------------------------------------------------------- property: any chunk stream

chunk_spec = st.fixed_dictionaries(
    {
        "arrive": st.floats(0.0, 2.0),  # s after start
        "late": st.floats(0.0, 0.25),  # stamp lies this far before arrival (late chunk)
        "n": st.integers(1, 12),
        "dt": st.sampled_from([0.02, 0.033, 0.05, 0.1, 0.2]),
        "jump": st.floats(0.0, 2.5),  # rad, offset of the whole chunk (large jumps between chunks)
        "noise": st.floats(0.0, 0.3),  # rad per point random walk
        "with_vel": st.booleans(),
        "seed": st.integers(0, 2**31 - 1),
    }
)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(chunks=st.lists(chunk_spec, min_size=1, max_size=6), safety=st.sampled_from([0.3, 0.5, 1.0]))
def test_any_chunk_stream_stays_within_limits_and_never_jumps(chunks, safety):
    ex = make_executor(safety_factor=safety, watchdog_timeout_s=0.8)
    preempt_times = []

    def sender(spec):
        def send(now):
            rng = np.random.default_rng(spec["seed"])
            n = spec["n"]
            direction = rng.normal(size=7)
            base = ex.q + spec["jump"] * direction / np.linalg.norm(direction)
            pos = base + np.cumsum(rng.normal(0, spec["noise"], (n, 7)), axis=0)
            pos = np.clip(pos, QMIN, QMAX)  # validated chunks are inside the limits
            times = (np.arange(n) + 1) * spec["dt"]
            vel = rng.uniform(-3, 3, (n, 7)) if spec["with_vel"] else None
            was_tracking = ex.state == State.TRACKING
            ok, _ = ex.set_chunk(Chunk(now - spec["late"], times, pos, vel), now)
            if ok and was_tracking:
                preempt_times.append(now)

        return send

    events = [(s["arrive"], sender(s)) for s in chunks]
    T, Q, D = run(ex, 0.0, 3.5, events)
    # the commanded stream, with the initial rest state in front of it, obeys the scaled limits
    Q = np.vstack([np.tile(np.array(C.Q_HOME), (3, 1)), Q])
    assert_within(Q, safety, "random chunk stream")
    # the reported velocity is the velocity actually commanded (no hidden discontinuity)
    v = np.diff(Q[2:], axis=0) / DT
    assert np.max(np.abs(v - D)) <= np.max(AMAX) * safety * DT + 1e-9
    # across each preemption, position and velocity stay continuous
    for tp in preempt_times:
        i = int(np.searchsorted(T, tp)) + 3
        if 3 <= i < len(Q) - 1:
            assert np.all(np.abs(Q[i + 1] - Q[i]) <= VMAX * safety * DT * (1 + TOL))
    assert ex.stats.ruckig_errors == 0


# ---------------------------------------------------------------- behaviour


def test_passes_waypoints_on_time_without_stopping_and_ends_at_rest():
    ex = make_executor(safety_factor=0.5, watchdog_timeout_s=0.0)
    q0 = np.array(C.Q_HOME)
    times = np.arange(1, 11) * 0.1  # 10 points, 100 ms apart
    pos = q0 + np.outer(np.linspace(0.03, 0.3, 10), np.ones(7))  # a steady 0.3 rad/s ramp
    ok, reason = ex.set_chunk(Chunk(0.0, times, pos), 0.0)
    assert ok, reason
    T, Q, D = run(ex, 0.0, 1.5)
    assert_within(Q, 0.5, "ramp")
    for k in (2, 5, 8):  # intermediate waypoints: on time, and still moving through them
        i = int(np.argmin(np.abs(T - times[k])))
        assert np.max(np.abs(Q[i] - pos[k])) < 0.01, f"waypoint {k} missed by {np.max(np.abs(Q[i] - pos[k])):.4f} rad"
        assert np.min(np.abs(D[i])) > 0.2, "arm stopped at an intermediate waypoint"
    assert np.allclose(Q[-1], pos[-1], atol=1e-9)
    assert np.all(D[-1] == 0) and ex.state == State.HOLDING


def test_preemption_from_motion_is_continuous_and_follows_new_chunk():
    ex = make_executor(safety_factor=0.5, watchdog_timeout_s=0.0)
    q0 = np.array(C.Q_HOME)
    a = q0 + np.array([0.8, 0.4, -0.5, 0.5, 0.6, 0.5, -0.7])
    b = q0 - np.array([0.5, 0.3, -0.6, 0.4, 0.4, 0.3, -0.5])
    events = [
        (0.0, lambda now: ex.set_chunk(Chunk(now, np.array([0.5, 1.0]), np.vstack([(q0 + a) / 2, a])), now)),
        (0.35, lambda now: ex.set_chunk(Chunk(now, np.array([0.6]), b[None]), now)),
    ]
    T, Q, D = run(ex, 0.0, 2.5, events)
    assert_within(Q, 0.5, "preemption")
    assert ex.stats.preemptions == 1
    assert np.allclose(Q[-1], b, atol=1e-9)


def test_late_points_are_dropped_and_stale_chunks_rejected():
    ex = make_executor(watchdog_timeout_s=0.0)
    q0 = np.array(C.Q_HOME)
    pos = q0 + np.outer([0.1, 0.2, 0.3, 0.4], np.ones(7))
    ok, reason = ex.set_chunk(Chunk(10.0 - 0.25, np.array([0.1, 0.2, 0.3, 0.4]), pos), 10.0)
    assert ok and "2 late points dropped" in reason
    assert ex.stats.points_dropped_late == 2
    ok, reason = ex.set_chunk(Chunk(9.0, np.array([0.1, 0.2]), pos[:2]), 10.0)
    assert not ok and "stale" in reason and ex.last_reason == reason


def test_watchdog_brakes_to_a_stop_within_the_limits_and_holds():
    ex = make_executor(safety_factor=0.5, watchdog_timeout_s=0.3)
    q0 = np.array(C.Q_HOME)
    far = q0 + np.array([1.5, 0.8, 1.5, 1.0, 1.5, 1.0, 1.5])
    far = np.clip(far, QMIN + 0.05, QMAX - 0.05)
    ex.set_chunk(Chunk(0.0, np.array([3.0]), far[None]), 0.0)  # a long motion, then silence
    T, Q, D = run(ex, 0.0, 1.5)
    assert_within(Q, 0.5, "watchdog")
    i_fire = int(np.searchsorted(T, 0.3 + 1e-9))
    assert np.max(np.abs(D[i_fire])) > 0.05, "the arm should still be moving when the watchdog fires"
    still = np.flatnonzero(np.all(D == 0, axis=1))
    assert len(still) and T[still[0]] < 0.3 + 0.5, "did not come to rest soon after the watchdog fired"
    assert np.all(Q[still[0] :] == Q[still[0]]), "moved after the stop"
    assert ex.state == State.HOLDING and ex.stats.watchdog_stops == 1 and "watchdog" in ex.last_reason
    assert np.max(np.abs(Q[-1] - far)) > 0.1  # it really stopped short of the target


def test_estop_stops_fast_within_unscaled_limits_and_holds_until_released():
    ex = make_executor(safety_factor=1.0, watchdog_timeout_s=0.0)
    q0 = np.array(C.Q_HOME)
    far = np.clip(q0 + 1.2, QMIN + 0.05, QMAX - 0.05)
    ex.set_chunk(Chunk(0.0, np.array([1.5]), far[None]), 0.0)
    T, Q, D = run(ex, 0.0, 1.0, [(0.4, lambda now: ex.set_estop(True))])
    assert_within(Q, 1.0, "e-stop")
    i0 = int(np.searchsorted(T, 0.4))
    speed = np.max(np.abs(D[i0]))
    assert speed > 0.3
    still = np.flatnonzero(np.all(D == 0, axis=1) & (T >= 0.4))
    # braking from v at the full acceleration / jerk limits takes about v/a + a/j; allow 2x
    bound = np.max(np.abs(D[i0]) / AMAX + AMAX / JMAX) * 2
    assert len(still) and T[still[0]] - 0.4 <= bound, f"e-stop took {T[still[0]] - 0.4:.3f} s (bound {bound:.3f})"
    assert ex.state == State.ESTOP
    ok, reason = ex.set_chunk(Chunk(1.0, np.array([0.5]), q0[None]), 1.0)
    assert not ok and "e-stop" in reason
    T2, Q2, _ = run(ex, 1.0, 0.2)
    assert np.all(Q2 == Q[-1]), "moved while the e-stop was engaged"
    ex.set_estop(False)
    run(ex, 1.2, 0.01)
    assert ex.state == State.HOLDING
    ok, reason = ex.set_chunk(Chunk(1.21, np.array([0.5]), q0[None]), 1.21)
    assert ok, reason
    _, Q3, _ = run(ex, 1.21, 1.5)
    assert np.allclose(Q3[-1], q0, atol=1e-9)


def test_resync_from_a_measured_state_away_from_the_command_and_start_from_it():
    ex = make_executor(watchdog_timeout_s=0.0)
    q0 = np.array(C.Q_HOME)
    assert not ex.observe(q0 + 0.01, 0.0)  # small tracking error: no resync
    moved = q0 + np.array([0.5, 0, 0, 0, 0, 0, 0])
    assert ex.observe(moved, 0.0)  # robot restarted elsewhere
    assert ex.stats.resyncs == 1 and "resync" in ex.last_reason
    q, dq = ex.update(0.0)
    assert np.allclose(q, moved) and np.all(dq == 0)
    target = moved + 0.2
    ex.set_chunk(Chunk(0.0, np.array([0.5]), target[None]), 0.001)
    _, Q, _ = run(ex, 0.001, 1.0)
    assert_within(np.vstack([moved, moved, moved, Q]), 0.5, "start from measured")
    assert np.allclose(Q[-1], target, atol=1e-9)


def test_an_impossible_measured_state_is_never_taken_as_the_arm():
    """NaN or far outside the joint limits (a sensor fault, a hostile message): observe ignores it, reset refuses it,
    so no resync / restart can make the stream command it; a state just over a limit (encoder noise) is fine."""
    from vivla_ros.core.smoothing import MEASURED_LIMIT_SLACK, measured_state_problem

    q0 = np.array(C.Q_HOME)
    absurd = q0.copy()
    absurd[0] = 100.0
    assert "outside the joint limits" in measured_state_problem(absurd)
    assert "not finite" in measured_state_problem(np.r_[q0[:6], np.nan])
    noisy = q0.copy()
    noisy[3] = C.Q_MAX[3] + 0.5 * MEASURED_LIMIT_SLACK
    assert measured_state_problem(noisy) == "" and measured_state_problem(q0) == ""
    ex = make_executor(watchdog_timeout_s=0.0)
    ex.reset(q0, 0.0)
    assert not ex.observe(absurd, 0.0) and "ignored" in ex.last_reason
    with pytest.raises(ValueError, match="outside the joint limits"):
        ex.reset(absurd, 0.0)
    q, _ = ex.update(0.0)
    assert np.allclose(q, q0)


def test_gripper_is_rate_limited():
    ex = make_executor(watchdog_timeout_s=0.0)
    ex.reset(C.Q_HOME, 0.0, gripper_width=0.08)
    ex.set_chunk(Chunk(0.0, np.array([0.05]), np.array(C.Q_HOME)[None], gripper=np.array([0.0])), 0.0)
    widths = []
    for i in range(1000):
        ex.update(i * DT)
        widths.append(ex.gripper_width)
    w = np.array([0.08] + widths)
    assert np.max(np.abs(np.diff(w))) <= C.GRIPPER_SPEED_MAX * DT + 1e-12
    assert w[-1] == pytest.approx(0.0, abs=1e-9)


def test_update_before_arm_state_is_refused_and_config_errors_quote_the_value():
    ex = ChunkExecutor()
    with pytest.raises(RuntimeError):
        ex.update(0.0)
    ok, reason = ex.set_chunk(Chunk(0.0, np.array([0.1]), np.array(C.Q_HOME)[None]), 0.0)
    assert not ok and "arm state" in reason
    with pytest.raises(ValueError, match="1.5"):
        ExecutorConfig(safety_factor=1.5)
    with pytest.raises(ValueError, match="-1"):
        ExecutorConfig(watchdog_timeout_s=-1)


def test_targets_near_position_limits_never_cross_them():
    ex = make_executor(safety_factor=1.0, watchdog_timeout_s=0.0)
    q0 = np.array(C.Q_HOME)
    # rush towards the upper limits at full speed with a chunk that ends right at them
    pos = np.vstack([q0 + (QMAX - q0) * f for f in (0.5, 0.9, 1.0)])
    ok, _ = ex.set_chunk(Chunk(0.0, np.array([0.2, 0.3, 0.35]), pos, velocities=np.tile(VMAX, (3, 1))), 0.0)
    assert ok
    _, Q, _ = run(ex, 0.0, 3.0)
    assert_within(np.vstack([q0, q0, q0, Q]), 1.0, "near limits")


def test_restart_from_rest_after_a_broken_stream_keeps_the_chunk():
    ex = make_executor(safety_factor=0.5, watchdog_timeout_s=0.0)
    q0 = np.array(C.Q_HOME)
    target = q0 + 0.4
    ex.set_chunk(Chunk(0.0, np.array([1.0]), target[None]), 0.0)
    _, Q1, D1 = run(ex, 0.0, 0.3)
    assert np.max(np.abs(D1[-1])) > 0.1
    measured = Q1[-1] - 0.005  # the robot lagged its command a little and is now at rest
    ex.restart_from_rest("stream stalled", measured)
    assert ex.stats.stream_restarts == 1 and ex.state == State.TRACKING
    _, Q2, _ = run(ex, 0.35, 2.0)
    # a new motion at rest from the measured pose: within the limits from its first command on
    assert_within(np.vstack([measured, measured, measured, Q2]), 0.5, "restart from rest")
    assert np.allclose(Q2[-1], target, atol=1e-9)


def test_resume_after_state_loss_restarts_the_same_robot_and_resyncs_a_moved_one():
    ex = make_executor(safety_factor=0.5, watchdog_timeout_s=0.0)
    q0 = np.array(C.Q_HOME)
    target = q0 + 0.4
    ex.set_chunk(Chunk(0.0, np.array([1.0]), target[None]), 0.0)
    _, Q1, _ = run(ex, 0.0, 0.3)
    # the same robot, held at its last command while its state was gone: no jump, the chunk goes on from rest
    assert not ex.resume_after_state_loss(Q1[-1] + 0.001, 0.35)
    assert ex.stats.stream_restarts == 1 and ex.stats.resyncs == 0 and ex.state == State.TRACKING
    assert np.array_equal(ex.q, Q1[-1]) and not np.any(ex.dq)
    _, Q2, _ = run(ex, 0.35, 2.0)
    assert_within(np.vstack([Q1[-1], Q1[-1], Q1[-1], Q2]), 0.5, "resumed")
    # a robot that came back elsewhere (restarted, moved by hand): reset onto it at rest, the chunk dropped
    moved = q0 - 0.1
    assert ex.resume_after_state_loss(moved, 2.1)
    assert ex.stats.resyncs == 1 and ex.state == State.HOLDING and np.array_equal(ex.q, moved)
    assert "measured pose" in ex.last_reason


def test_a_robot_lagging_its_command_queue_is_not_resynced_but_a_restarted_one_is():
    ex = make_executor(safety_factor=0.5, watchdog_timeout_s=0.0, resync_tolerance=0.1)
    q0 = np.array(C.Q_HOME)
    ex.set_chunk(Chunk(0.0, np.array([1.0]), (q0 + 0.6)[None]), 0.0)
    _, Q, _ = run(ex, 0.0, 1.2)
    lagging = Q[300]  # where the command was 0.9 s ago: far from the current command, but a recent one
    assert np.max(np.abs(lagging - ex.q)) > 0.3
    assert not ex.observe(lagging, 1.2) and ex.stats.resyncs == 0
    assert ex.observe(q0 - 0.3, 1.2) and ex.stats.resyncs == 1  # matches no recent command: a jump


def test_out_of_order_needs_two_stamped_chunks():
    """A stamped chunk older than the active stamped one is refused; a chunk without a stamp (taken as its arrival
    time) neither refuses a later-arriving stamped chunk computed before it arrived nor is refused itself."""
    q0 = np.array(C.Q_HOME)
    ex = make_executor(watchdog_timeout_s=0.0)
    ex.reset(q0, 0.0)
    ok, _ = ex.set_chunk(Chunk(1.0, np.array([0.5, 1.0]), np.vstack([q0, q0 + 0.05])), 1.0)
    assert ok
    ok, why = ex.set_chunk(Chunk(0.9, np.array([0.5, 1.0]), np.vstack([q0, q0 + 0.05])), 1.01)
    assert not ok and "out-of-order" in why
    unstamped = Chunk(1.2, np.array([0.5, 1.0]), np.vstack([q0, q0 + 0.02]), stamped=False)  # arrived at 1.2
    assert ex.set_chunk(unstamped, 1.2)[0]
    ok, why = ex.set_chunk(Chunk(1.1, np.array([0.5, 1.0]), np.vstack([q0, q0 + 0.05])), 1.21)
    assert ok, why
