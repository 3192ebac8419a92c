"""Chunk validation (every rejection case) and the workspace guard."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vivla_ros import constants as C
from vivla_ros.core.kinematics import PandaKinematics
from vivla_ros.core.safety import ChunkValidator, SafetyConfig, WorkspaceGuard, outside_distance, workspace_violation
from vivla_ros.core.smoothing import Chunk, ChunkExecutor, ExecutorConfig, State

NAMES = list(C.CHUNK_JOINTS)
HOME = list(C.Q_HOME) + [0.02]


@pytest.fixture(scope="module")
def kin():
    return PandaKinematics()


@pytest.fixture
def validator(kin):
    return ChunkValidator(SafetyConfig(max_points=10), kin)


def test_valid_chunk_is_converted(validator):
    pts = [HOME, [q + 0.05 for q in C.Q_HOME] + [0.04]]
    v = validator.validate(list(reversed(NAMES)), [0.1, 0.2], [list(reversed(p)) for p in pts], stamp=5.0)
    assert v.ok, v.reason
    assert np.allclose(v.chunk.positions[0], C.Q_HOME)  # reordered to ARM_JOINTS
    assert np.allclose(v.chunk.gripper, [0.04, 0.08])  # width = 2 x finger position
    assert v.chunk.stamp == 5.0 and v.chunk.velocities is None


@pytest.mark.parametrize(
    "case, kwargs, needle",
    [
        ("nan", dict(positions=[HOME[:3] + [math.nan] + HOME[4:]]), "NaN or inf"),
        ("inf time", dict(times=[math.inf]), "NaN or inf"),
        ("inf velocity", dict(velocities=[[math.inf] * 8]), "NaN or inf"),
        ("unknown joint", dict(joint_names=NAMES[:7] + ["elbow"]), "unknown joint names"),
        ("missing joint", dict(joint_names=NAMES[1:], positions=[HOME[1:]]), "missing joint names"),
        ("duplicate joint", dict(joint_names=NAMES[:7] + ["panda_joint1"]), "duplicate"),
        ("wrong length", dict(positions=[HOME[:7]]), "positions for 8 joint names"),
        ("wrong velocity length", dict(velocities=[[0.0] * 3]), "velocities must be empty"),
        ("no points", dict(positions=[], times=[]), "no points"),
        ("times mismatch", dict(times=[0.1, 0.2]), "2 times for 1 points"),
        ("negative time", dict(times=[-0.1]), "negative"),
        ("out of limits", dict(positions=[[3.5] + HOME[1:]]), "outside the joint limits"),
        ("below table", dict(positions=[[0.0, 1.7, 0.0, -0.2, 0.0, 1.0, 0.0, 0.02]]), "below the table"),
    ],
)
def test_each_rejection_case(validator, case, kwargs, needle):
    args = dict(joint_names=NAMES, times=[0.1], positions=[HOME], velocities=None)
    args.update(kwargs)
    v = validator.validate(**args)
    assert not v.ok and needle in v.reason, f"{case}: {v.reason!r}"
    assert v.chunk is None


def test_non_increasing_times_and_too_many_points(validator):
    v = validator.validate(NAMES, [0.1, 0.2, 0.2], [HOME] * 3)
    assert not v.ok and "strictly increasing at point 2" in v.reason
    v = validator.validate(NAMES, [0.1 * (i + 1) for i in range(11)], [HOME] * 11)
    assert not v.ok and "more than max_points=10" in v.reason


def test_outside_workspace_box_rejected(validator, kin):
    q = np.array(C.Q_HOME)
    q[0] = 1.4  # swing the arm to the side: y beyond the box or x below its minimum
    v = validator.validate(NAMES, [0.1], [list(q) + [0.02]])
    assert not v.ok and "outside the workspace" in v.reason


def test_clamp_mode_clamps_out_of_limit_positions(kin):
    val = ChunkValidator(SafetyConfig(out_of_limits="clamp", check_workspace=False), kin)
    v = val.validate(NAMES, [0.1], [[3.5] + HOME[1:]])
    assert v.ok and v.clamped and v.chunk.positions[0, 0] == pytest.approx(C.Q_MAX[0])


def test_truncate_mode_keeps_the_waypoints_before_the_first_one_below_the_table(kin):
    below = [0.0, 1.7, 0.0, -0.2, 0.0, 1.0, 0.0, 0.03]
    ok1 = [q + 0.02 for q in C.Q_HOME] + [0.04]
    pts, times = [HOME, ok1, below, HOME], [0.1, 0.2, 0.3, 0.4]
    val = ChunkValidator(SafetyConfig(outside_workspace="truncate"), kin)
    v = val.validate(NAMES, times, pts)
    assert v.ok and v.truncated == 2 and "truncated to 2 of 4 points" in v.reason and "below the table" in v.reason
    assert v.chunk.positions.shape == (2, 7) and np.allclose(v.chunk.times, [0.1, 0.2])
    assert np.allclose(v.chunk.positions[1], ok1[:7]) and np.allclose(v.chunk.gripper, [0.04, 0.08])
    for q in v.chunk.positions:  # nothing kept is outside
        assert workspace_violation(kin.position(q), val.config) == ""
    v = val.validate(NAMES, [0.1, 0.2], [below, HOME])  # nothing safe before the first bad waypoint
    assert not v.ok and "point 0" in v.reason and "below the table" in v.reason
    reject = ChunkValidator(SafetyConfig(), kin).validate(NAMES, times, pts)  # the default refuses the chunk
    assert not reject.ok and reject.reason.startswith("point 2:")
    assert ChunkValidator(SafetyConfig(outside_workspace="truncate"), kin).validate(NAMES, [0.1], [HOME]).truncated == 0


def test_config_validation_quotes_value():
    with pytest.raises(ValueError, match="'sometimes'"):
        SafetyConfig(out_of_limits="sometimes")
    with pytest.raises(ValueError, match="'maybe'"):
        SafetyConfig(outside_workspace="maybe")
    with pytest.raises(ValueError, match="0"):
        SafetyConfig(max_points=0)


def test_workspace_guard_stops_a_stream_heading_out_of_the_box(kin):
    cfg = SafetyConfig()
    guard = WorkspaceGuard(kin, cfg, safety_factor=0.5)
    ex = ChunkExecutor(ExecutorConfig(safety_factor=0.5, watchdog_timeout_s=0.0), guard=guard)
    ex.reset(C.Q_HOME, 0.0)
    # shoulder forward, wrist bent: the TCP dives through the table top (the target lies below it)
    target = np.array(C.Q_HOME) + np.array([0.0, 1.5, 0.0, 0.2, 0.0, 0.7, 0.0])
    assert workspace_violation(kin.position(target), cfg)
    ok, _ = ex.set_chunk(Chunk(0.0, np.array([1.0]), target[None]), 0.0)
    assert ok  # the executor alone does not know the workspace: the guard must catch it
    Z = []
    for i in range(3000):
        q, _ = ex.update(i * 1e-3)
        Z.append(kin.position(q)[2])
    assert ex.stats.guard_stops == 1 and "workspace guard" in ex.last_reason and ex.state == State.HOLDING
    assert min(Z) >= cfg.z_floor, f"TCP went down to z={min(Z):.4f} m"


def test_outside_distance_is_the_norm_of_the_excess_inside_and_out():
    """The 1 kHz shortcut (0 inside the box) gives what the norm gives, on the faces, inside and outside."""
    cfg = SafetyConfig()
    lo = np.array([cfg.workspace_min[0], cfg.workspace_min[1], cfg.z_floor])
    hi = np.asarray(cfg.workspace_max, float)
    rng = np.random.default_rng(0)
    pts = rng.uniform(lo - 0.2, hi + 0.2, (2000, 3))
    pts = np.concatenate([pts, lo[None], hi[None], np.array([[lo[0], hi[1], lo[2]], [np.nan, 0.0, 0.3]])])
    for p in pts:
        want = float(np.linalg.norm(np.maximum(lo - p, 0.0) + np.maximum(p - hi, 0.0)))
        got = outside_distance(p, cfg)
        assert got == want or (np.isnan(got) and np.isnan(want)), (p, got, want)
    assert outside_distance((lo + hi) / 2, cfg) == 0.0 and outside_distance(hi + [0.0, 0.0, 0.1], cfg) > 0.09
