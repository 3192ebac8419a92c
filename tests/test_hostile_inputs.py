"""Hostile inputs (property-based, bounded): first against the ROS-free cores, then against running nodes.

Every property is: a hostile input is refused with a clear error of the module's own exception type (never an
unexpected exception, never a hang, never an unbounded allocation), and whatever gets through is safe (images
have the claimed shape, accepted chunks produce a command stream inside the Franka limits, poses outside the
workspace never become motion). Hypothesis runs are bounded (``max_examples`` small, ``deadline=None``); the long
versions are marked ``slow``.
"""

from __future__ import annotations

import math
import struct
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from vivla_ros import constants as C

SHORT = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
LONG = settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# ================================================================================ images
_u32 = st.integers(min_value=0, max_value=2**32 - 1)
_small = st.integers(min_value=0, max_value=64)
_encodings = st.sampled_from(
    [
        "rgb8",
        "bgr8",
        "mono8",
        "rgba8",
        "16UC1",
        "",
        "RGB8",
        "rgb8 ",
        "jpeg",
        "x" * 300,
        "mono16",
        "yuv422",
        "\u00e9\u00e9",
    ]
)


@st.composite
def raw_images(draw):
    """A sensor_msgs/Image that may lie about every field."""
    from sensor_msgs.msg import Image

    m = Image()
    m.encoding = draw(_encodings)
    honest = draw(st.booleans())
    w = draw(st.one_of(_small, _u32)) if not honest else draw(st.integers(1, 40))
    h = draw(st.one_of(_small, _u32)) if not honest else draw(st.integers(1, 40))
    ch = {"rgb8": 3, "bgr8": 3, "mono8": 1}.get(m.encoding, 3)
    pad = draw(st.integers(0, 8))
    step = (w * ch + pad) if honest else draw(st.one_of(_small, _u32, st.just(min(w * ch, 2**32 - 1))))
    m.width, m.height, m.step = int(w), int(h), int(min(step, 2**32 - 1))
    n = (m.step * m.height) if honest and m.step * m.height < 200_000 else draw(st.integers(0, 5000))
    n += draw(st.sampled_from([0, 0, 0, 1, -1])) if n else 0
    m.data = bytes(draw(st.integers(0, 255)) for _ in range(min(n, 16))) * (max(n, 0) // 16) + bytes(max(n, 0) % 16)
    return m


def _check_image_result(msg, out):
    assert out.dtype == np.uint8 and out.ndim == 3 and out.shape == (msg.height, msg.width, 3)


@SHORT
@given(msg=raw_images())
def test_raw_image_lies_are_refused(msg):
    from vivla_ros.conversions import ImageValidationError, image_msg_to_array

    t0 = time.perf_counter()
    try:
        out = image_msg_to_array(msg)
    except ImageValidationError as exc:
        assert str(exc)
    else:
        _check_image_result(msg, out)
    assert time.perf_counter() - t0 < 5.0  # no pathological work on a lying header


def test_huge_claimed_sizes_allocate_nothing():
    """A header claiming a 4 GB image over a 12-byte payload is refused before any allocation."""
    import psutil
    from sensor_msgs.msg import Image

    from vivla_ros.conversions import ImageValidationError, image_msg_to_array

    rss0 = psutil.Process().memory_info().rss
    for w, h, step in [
        (2**32 - 1, 2**32 - 1, 2**32 - 1),
        (4096, 4096, 4096 * 3),
        (65535, 1, 65535 * 3),
        (1, 2**31, 3),
        (2**16, 2**16, 2**32 - 1),
    ]:
        m = Image(encoding="rgb8", width=w, height=h, step=step, data=b"x" * 12)
        with pytest.raises(ImageValidationError):
            image_msg_to_array(m)
    assert psutil.Process().memory_info().rss - rss0 < 64 * 1024 * 1024


def _jpeg(w=16, h=12):
    import cv2

    ok, buf = cv2.imencode(".jpg", np.full((h, w, 3), 90, np.uint8))
    return buf.tobytes()


def _png(w=16, h=12):
    import cv2

    ok, buf = cv2.imencode(".png", np.full((h, w, 3), 90, np.uint8))
    return buf.tobytes()


@st.composite
def compressed_images(draw):
    from sensor_msgs.msg import CompressedImage

    fmt = draw(
        st.sampled_from(
            [
                "jpeg",
                "png",
                "bgr8; jpeg compressed bgr8",
                "rgb8; png compressed",
                "",
                "tiff",
                "jpeg png",
                "JPEG",
                "x" * 500,
            ]
        )
    )
    base = draw(st.sampled_from(["jpeg", "png", "random"]))
    data = _jpeg() if base == "jpeg" else _png() if base == "png" else b""
    op = draw(st.sampled_from(["none", "truncate", "flip", "random", "lie_size", "append", "empty", "magic_only"]))
    if op == "truncate" and data:
        data = data[: draw(st.integers(0, len(data) - 1))]
    elif op == "flip" and data:
        b = bytearray(data)
        for _ in range(draw(st.integers(1, 20))):
            i = draw(st.integers(0, len(b) - 1))
            b[i] = draw(st.integers(0, 255))
        data = bytes(b)
    elif op == "random":
        data = draw(st.binary(max_size=400))
    elif op == "lie_size" and base == "png":
        data = data[:16] + struct.pack(">II", 100_000, 100_000) + data[24:]
    elif op == "lie_size" and base == "jpeg":
        i = data.find(b"\xff\xc0")
        if i > 0:
            data = data[: i + 5] + struct.pack(">HH", 60_000, 60_000) + data[i + 9 :]
    elif op == "append":
        data = data + draw(st.binary(max_size=200))
    elif op == "empty":
        data = b""
    elif op == "magic_only":
        data = draw(st.sampled_from([b"\xff\xd8\xff", b"\x89PNG\r\n\x1a\n", b"\x89PNG\r\n\x1a\n" + b"\x00" * 16]))
    return CompressedImage(format=fmt, data=data)


@SHORT
@given(msg=compressed_images())
def test_compressed_garbage_is_refused(msg):
    from vivla_ros.conversions import ImageValidationError, compressed_msg_to_array

    try:
        out = compressed_msg_to_array(msg)
    except ImageValidationError as exc:
        assert str(exc)
    else:
        assert out.dtype == np.uint8 and out.ndim == 3 and out.shape[2] == 3
        assert out.shape[0] <= 4096 and out.shape[1] <= 4096


@SHORT
@given(
    dims=st.lists(
        st.tuples(
            st.sampled_from(["frame", "height", "width", "channel", "x", ""]),
            st.integers(0, 2**32 - 1) | st.integers(0, 8),
            st.integers(0, 2**32 - 1) | st.integers(0, 600),
        ),
        max_size=5,
    ),
    offset=st.integers(0, 2**32 - 1) | st.integers(0, 4),
    n=st.integers(0, 3000),
)
def test_processed_demo_layout_lies_are_refused(dims, offset, n):
    from std_msgs.msg import MultiArrayDimension, UInt8MultiArray

    from vivla_ros.conversions import MultiArrayValidationError, multiarray_to_processed_demo

    m = UInt8MultiArray()
    m.layout.dim = [MultiArrayDimension(label=label, size=s, stride=r) for label, s, r in dims]
    m.layout.data_offset = offset
    m.data = bytes(n)
    try:
        demo = multiarray_to_processed_demo(m)
    except MultiArrayValidationError as exc:
        assert str(exc)
    else:
        assert demo is None or demo.frames.shape[0] >= 1


# ================================================================================ chunks -> command stream
_KIN = None


def _kin():
    global _KIN
    if _KIN is None:
        from vivla_ros.core.kinematics import PandaKinematics

        _KIN = PandaKinematics()
    return _KIN


_QMIN, _QMAX, _HOME = np.array(C.Q_MIN), np.array(C.Q_MAX), np.array(C.Q_HOME)
_weird = st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -1e308, 1e9])


@st.composite
def trajectories(draw):
    """(joint_names, times, positions, velocities) as a JointTrajectory would carry them, often hostile."""
    kind = draw(
        st.sampled_from(
            ["good", "good", "good", "near_limits", "outside_limits", "names", "nan", "times", "huge", "ragged"]
        )
    )
    names = list(C.CHUNK_JOINTS)
    if draw(st.booleans()):
        names = draw(st.permutations(names))
    if kind == "names":
        names = draw(
            st.sampled_from(
                [
                    names[:-2],
                    names + ["panda_joint1"],
                    names[:6] + ["elbow"],
                    [],
                    ["panda_joint%d" % i for i in range(1, 8)],
                    names + ["wrist_cam"],
                ]
            )
        )
    n = draw(st.integers(1, 12))
    if kind == "huge":
        n = draw(st.sampled_from([0, 257, 2000]))
    dt = draw(st.sampled_from([0.1, 0.1, 0.05, 0.01, 0.5, 1e-4]))
    times = [dt * (i + 1) for i in range(n)]
    if kind == "times":
        times = draw(
            st.sampled_from(
                [[-0.1] + times[1:], times[::-1], [0.1] * n, [t - 0.5 for t in times], [t * 1000 for t in times]]
            )
        )
    amp = draw(st.sampled_from([0.05, 0.3, 1.0]))
    steps = draw(st.lists(st.lists(st.floats(-1, 1), min_size=7, max_size=7), min_size=n, max_size=n))
    if kind == "near_limits":
        side = draw(st.sampled_from([_QMIN, _QMAX]))
        arm = [side + 0.01 * (_HOME - side) + 0.005 * np.array(s) for s in steps]
    else:
        arm = [_HOME + amp * np.cumsum(steps[: i + 1], axis=0)[-1] / max(1, i + 1) for i in range(n)]
    if kind == "outside_limits" and n:
        i, j = draw(st.integers(0, n - 1)), draw(st.integers(0, 6))
        arm[i] = arm[i].copy()
        arm[i][j] = (C.Q_MAX[j] if draw(st.booleans()) else C.Q_MIN[j]) + draw(st.sampled_from([-1, 1])) * draw(
            st.sampled_from([0.0005, 0.01, 0.5, 3.0])
        )
    grip = [draw(st.floats(-0.1, 0.2)) for _ in range(n)]
    positions = []
    for i in range(n):
        row = {C.ARM_JOINTS[j]: float(arm[i][j]) for j in range(7)}
        row[C.GRIPPER_CHANNEL] = grip[i]
        positions.append([row.get(nm, 0.0) for nm in names])
    if kind == "nan" and n:
        i = draw(st.integers(0, n - 1))
        positions[i][draw(st.integers(0, len(names) - 1)) if names else 0 :][:1] = [draw(_weird)]
        if draw(st.booleans()):
            times[draw(st.integers(0, n - 1))] = draw(_weird)
    if kind == "ragged" and n:
        positions[draw(st.integers(0, n - 1))] = positions[0][:-1]
    velocities = None
    if draw(st.integers(0, 4)) == 0:
        velocities = [[draw(st.floats(-5, 5)) for _ in names] for _ in range(n)]
    return names, times, positions, velocities


def _run_chunks(chunks, check_workspace: bool, extra_s: float = 1.0, max_cycles: int = 6000):
    """Validate each (arrival_s, traj, stamp_offset_s), feed the accepted ones to a ChunkExecutor at their arrival
    time, stream at 1 kHz and referee the stream with CommandLimitMonitor. Returns (monitor, executor, results)."""
    from vivla_ros.core.limit_monitor import CommandLimitMonitor
    from vivla_ros.core.safety import ChunkValidator, SafetyConfig, WorkspaceGuard
    from vivla_ros.core.smoothing import ChunkExecutor

    kin = _kin()
    cfg = SafetyConfig(check_workspace=check_workspace)
    validator = ChunkValidator(cfg, kinematics=kin)
    ex = ChunkExecutor(guard=WorkspaceGuard(kin, cfg) if check_workspace else None)
    mon = CommandLimitMonitor()
    t, dt = 0.0, C.CONTROL_PERIOD_S
    ex.observe(_HOME, t)
    pending = sorted(chunks, key=lambda c: c[0])
    results = []
    end = max([a for a, _, _ in pending] + [0.0]) + extra_s
    cycles = 0
    k = 0
    while (t < end or ex.state in ("tracking", "stopping")) and cycles < max_cycles:
        while pending and pending[0][0] <= t:
            arrival, (names, times, positions, vel), stamp_off = pending.pop(0)
            v = validator.validate(names, times, positions, vel, stamp=t + stamp_off, chunk_id=k)
            k += 1
            if v.ok:
                results.append(("accepted",) + ex.set_chunk(v.chunk, t))
            else:
                assert v.reason
                ex.note_rejection(v.reason)
                results.append(("rejected", False, v.reason))
            if v.ok and v.chunk is not None:
                assert np.all(np.isfinite(v.chunk.positions))
                assert np.all(v.chunk.positions >= _QMIN) and np.all(v.chunk.positions <= _QMAX)
        q, dq = ex.update(t)
        mon.add(t, q)
        assert np.all(np.isfinite(dq))
        t = round(t + dt, 9)
        cycles += 1
    return mon, ex, results


@SHORT
@given(traj=trajectories(), check_workspace=st.booleans())
def test_hostile_trajectory_never_breaks_limits(traj, check_workspace):
    mon, ex, results = _run_chunks([(0.0, traj, 0.0)], check_workspace)
    assert mon.n_violations == 0, mon.summary()
    assert ex.state in ("holding", "tracking", "stopping")


_arrivals = st.lists(
    st.tuples(st.floats(0.0, 1.5), trajectories(), st.sampled_from([0.0, 0.0, -0.05, -0.3, -2.0, 0.2, 5.0, 3600.0])),
    min_size=2,
    max_size=6,
)


def test_far_future_chunk_does_not_kill_the_stream():
    """Regression (found over DDS): a chunk stamped an hour ahead made Ruckig raise RuckigError (minimum_duration
    3600 s from a state with tiny velocities) and the controller's 1 kHz loop died. Now: braking, no exception."""
    from vivla_ros.core.limit_monitor import CommandLimitMonitor
    from vivla_ros.core.smoothing import Chunk, ChunkExecutor

    q = np.array(
        [
            -0.002848237911416726,
            -0.7768209233558852,
            0.03259229571205809,
            -2.367463116479417,
            0.01232632209930252,
            1.571142307123732,
            0.8146512211190686,
        ]
    )
    goal = np.array(
        [
            -0.04220392648677107,
            -0.823229098792999,
            0.05246114933575094,
            -2.303757108079593,
            0.04663103072732437,
            1.556162603107078,
            0.7973673973254044,
        ]
    )
    v = np.array(
        [
            -1.266152631345524e-05,
            1.655502021416164e-05,
            -1.329036776202743e-05,
            5.810924183469526e-06,
            5.521307929289357e-06,
            -1.3406025636006e-05,
            -5.705744341711477e-06,
        ]
    )
    ex = ChunkExecutor()
    ex.observe(q, 0.0)
    ex.dq = v.copy()
    ex._set_current(q, v, np.zeros(7))  # the arm state of the failure: at rest but for tiny velocities
    mon = CommandLimitMonitor()
    t = 0.0
    ok, _ = ex.set_chunk(Chunk(t + 3599.87, np.array([0.1]), goal[None]), t)  # minimum_duration 3599.97 s
    assert ok
    ex.update(t)
    # the exact Ruckig input of the failure (a numerically hard case: Ruckig raises instead of returning)
    inp = ex._inp
    inp.current_position, inp.current_velocity, inp.current_acceleration = list(q), list(v), [0.0] * 7
    inp.target_position, inp.target_velocity = list(goal), [0.0] * 7
    inp.minimum_duration = 3599.965997
    ex.q, ex.dq = q.copy(), v.copy()
    for i in range(500):
        qc, dq = ex.update(t)  # must not raise
        mon.add(t, qc)
        t = round(t + 1e-3, 9)
    assert mon.n_violations == 0, mon.summary()
    assert np.all(np.isfinite(qc))


@SHORT
@given(chunks=_arrivals)
def test_late_out_of_order_duplicate_chunks_never_break_limits(chunks):
    """Chunks arrive late (stamped in the past), out of order, duplicated: the stream stays within limits."""
    if len(chunks) >= 2:
        chunks = chunks + [(chunks[0][0] + 0.01, chunks[0][1], chunks[0][2])]  # a duplicate
    mon, ex, results = _run_chunks(chunks, check_workspace=False)
    assert mon.n_violations == 0, mon.summary()


def test_chunks_at_10x_rate_never_break_limits():
    """A flood of chunks (100 Hz, 10x the policy's rate), each preempting the last, jittering by 0.1 rad."""
    rng = np.random.default_rng(0)
    chunks = []
    for i in range(100):
        times = [0.1 * (k + 1) for k in range(8)]
        arm = [_HOME + 0.1 * rng.standard_normal(7) for _ in times]
        pos = [list(a) + [0.02] for a in arm]
        chunks.append((0.01 * i, (list(C.CHUNK_JOINTS), times, pos, None), 0.0))
    mon, ex, results = _run_chunks(chunks, check_workspace=False)
    assert mon.n_violations == 0, mon.summary()
    assert sum(r[0] == "accepted" and r[1] for r in results) == 100
    assert ex.stats.preemptions >= 90


@pytest.mark.slow
@LONG
@given(chunks=_arrivals, check_workspace=st.booleans())
def test_hostile_chunk_sequences_long(chunks, check_workspace):
    mon, ex, results = _run_chunks(chunks, check_workspace)
    assert mon.n_violations == 0, mon.summary()


# ================================================================================ joint states
_absurd = st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -4.5e15, 10.0, -7.0])


@st.composite
def measurements(draw):
    """A measured arm position: near home (a small or a large jump), inside the limits anywhere, or absurd."""
    kind = draw(st.sampled_from(["near", "near", "jump", "absurd"]))
    if kind == "near":
        return _HOME + np.array(draw(st.lists(st.floats(-0.2, 0.2), min_size=7, max_size=7)))
    u = np.array(draw(st.lists(st.floats(0.0, 1.0), min_size=7, max_size=7)))
    q = _QMIN + 0.02 + u * (_QMAX - _QMIN - 0.04)
    if kind == "absurd":
        q[draw(st.integers(0, 6))] = draw(_absurd)
    return q


@SHORT
@given(seq=st.lists(measurements(), min_size=1, max_size=30))
def test_measured_state_garbage_never_makes_a_jump(seq):
    """NaN/inf/absurd measurements are ignored; a jump of the measurement resyncs (hold at the measured position):
    the command never jumps relative to the measured robot, and stays within limits between resyncs."""
    from vivla_ros.core.limit_monitor import CommandLimitMonitor
    from vivla_ros.core.smoothing import ChunkExecutor

    ex = ChunkExecutor()
    mon = CommandLimitMonitor()
    t = 0.0
    ex.observe(_HOME, t)
    ex.set_target(_HOME + 0.2, t)
    for q_meas in seq:
        before = ex.q.copy()
        resync = ex.observe(q_meas, t)
        absurd = not np.all(np.isfinite(q_meas)) or np.any(q_meas < _QMIN - 0.05) or np.any(q_meas > _QMAX + 0.05)
        if absurd:
            assert not resync and np.array_equal(ex.q, before)
        if resync:
            assert np.array_equal(ex.q, q_meas) and not np.any(ex.dq)
            mon.reset_chain()
        for _ in range(20):
            q, _ = ex.update(t)
            mon.add(t, q)
            assert np.all(np.isfinite(q))
            t = round(t + 1e-3, 9)
    assert mon.n_violations == 0, mon.summary()


# ================================================================================ poses
@st.composite
def poses(draw):
    """A target end-effector position (often outside the workspace or not finite) and a quaternion (w, x, y, z)."""
    lo, hi = np.array(C.WORKSPACE_MIN), np.array(C.WORKSPACE_MAX)
    kind = draw(st.sampled_from(["outside", "outside", "below_table", "far", "weird"]))
    p = np.array([draw(st.floats(float(a), float(b))) for a, b in zip(lo, hi)])
    if kind == "outside":
        ax = draw(st.integers(0, 2))
        p[ax] = (lo[ax] - draw(st.floats(0.02, 2.0))) if draw(st.booleans()) else (hi[ax] + draw(st.floats(0.02, 2.0)))
    elif kind == "below_table":
        p[2] = draw(st.floats(-1.0, C.TABLE_HEIGHT))
    elif kind == "far":
        p[draw(st.integers(0, 2))] = draw(st.sampled_from([-1, 1])) * draw(st.floats(2.0, 1e6))
    else:
        p[draw(st.integers(0, 2))] = draw(_weird)
    quat = draw(
        st.sampled_from(
            [
                (0.0, 1.0, 0.0, 0.0),
                (1.0, 0.0, 0.0, 0.0),
                (0.0, 0.0, 0.0, 0.0),
                (math.nan, 0.0, 1.0, 0.0),
                (3.0, 1.0, 2.0, 0.5),
            ]
        )
    )
    return p, quat


@settings(max_examples=12, deadline=None)
@given(pose=poses())
def test_pose_outside_workspace_never_becomes_motion(pose):
    """Outside the box, below the table, out of reach, NaN: IK refuses, or the validator rejects what IK found."""
    import pinocchio as pin

    from vivla_ros.core.safety import ChunkValidator, SafetyConfig, workspace_violation

    p, (w, x, y, z) = pose
    cfg = SafetyConfig()
    if np.all(np.isfinite(p)):
        assert workspace_violation(p, cfg)  # the box check alone already refuses it
    norm = math.sqrt(w * w + x * x + y * y + z * z) if all(map(math.isfinite, (w, x, y, z))) else 0.0
    R = (
        pin.Quaternion(w / norm, x / norm, y / norm, z / norm).toRotationMatrix()
        if norm > 1e-9
        else np.full((3, 3), np.nan)
    )
    res = _kin().ik(
        pin.SE3(R, np.nan_to_num(p, nan=np.nan)) if np.all(np.isfinite(R)) else pin.SE3(np.eye(3), np.array(p, float)),
        q_seed=_HOME,
    )
    assert res.reason or res.success
    if res.success:
        v = ChunkValidator(cfg, kinematics=_kin()).validate(C.ARM_JOINTS, [1.0], [list(res.q)])
        assert not v.ok and "workspace" in v.reason or "table" in v.reason


# ================================================================================ instructions
_texts = st.one_of(
    st.text(max_size=200),
    st.text(alphabet=st.characters(), min_size=0, max_size=50),
    st.sampled_from(
        [
            "\x00" * 10,
            "\ud800",
            "a\udfffb",
            "\u202e" * 5 + "evil",
            "\ufeff",
            "🤖" * 100,
            "e\u0301" * 100,
            "\r\n\t" * 30,
            "x" * 100_000,
        ]
    ),
)


@SHORT
@given(text=_texts)
def test_instruction_tokenizer_takes_any_text(text):
    """Any Python string (NUL, lone surrogates, RTL overrides, emoji, 100k chars) tokenizes within max_len ids."""
    from models.policy.text import BYTE_VOCAB, ByteTokenizer

    tok = ByteTokenizer(32)
    t0 = time.perf_counter()
    ids = tok.encode(text)
    assert len(ids) <= 32 and all(0 <= i < BYTE_VOCAB for i in ids)
    assert time.perf_counter() - t0 < 1.0
    ids_b, valid = tok.batch([text, None, ""])
    assert ids_b.shape[0] == 3 and not valid[1:].any()


# ================================================================================ demo frames
@SHORT
@given(
    frames=st.lists(
        st.tuples(
            st.sampled_from(["ok", "ok", "ok", "dtype", "shape", "big", "size_change", "zero"]), st.integers(-10, 10)
        ),
        min_size=1,
        max_size=60,
    )
)
def test_demo_assembler_bounded_under_hostile_frames(frames):
    from vivla_ros.core.demo_processing import DemoAssembler, DemoConfig, DemoRefused, FrameRefused

    cfg = DemoConfig(height=16, width=16, max_frames=8, max_image_side=64, max_duration_s=5.0)
    asm = DemoAssembler(cfg)
    stamp = 0
    for kind, dstamp in frames:
        img = {
            "ok": np.zeros((24, 32, 3), np.uint8),
            "dtype": np.zeros((24, 32, 3), np.float32),
            "shape": np.zeros((24, 32), np.uint8),
            "big": np.zeros((65, 8, 3), np.uint8),
            "size_change": np.zeros((20, 32, 3), np.uint8),
            "zero": np.zeros((0, 32, 3), np.uint8),
        }[kind]
        stamp += dstamp * 50_000_000
        try:
            asm.add_frame(img, stamp)
        except (FrameRefused, DemoRefused) as exc:
            assert exc.reason
        assert asm.n_held <= cfg.capacity and asm.held_bytes <= cfg.capacity * cfg.frame_bytes
    try:
        raw = asm.finish()
    except DemoRefused as exc:
        assert exc.reason
    else:
        assert raw.frames.shape[1:] == (16, 16, 3) and np.all(np.diff(raw.stamps_ns) > 0)


# ================================================================================ running nodes over DDS
@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    """sim + controller + ingest + policy (the real tiny ViVLA policy) as child processes, in a private domain."""
    import os

    import torch

    from vivla_ros.bench.harness import Harness, make_tiny_policy_checkpoint

    torch.set_num_threads(1)
    work = tmp_path_factory.mktemp("hostile_stack")
    ckpt = make_tiny_policy_checkpoint(work / "policy_tiny")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("ROS_DOMAIN_ID", str(150 + (os.getpid() + 40) % 80))
        mp.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
        h = Harness(checkpoint=str(ckpt), log_dir=str(work / "logs"))
        try:
            assert h.controller_serving(timeout_s=30.0), "controller not serving at start"
            h.clear_sim_error()
            yield h
        finally:
            h.close()


def _check_stack_after(h, results, rss_before, max_growth_mb):
    for topic, r in results.items():
        assert r["sent"] > 0, (topic, r)
        assert r["all_batches_ok"], (topic, r)  # every node alive and answering a good input after each batch
        assert sorted(r["nodes_alive_after"]) == sorted(h.kinds), (topic, r)
    assert h.watch.monitor.n_violations == 0, h.watch.monitor.summary()
    assert not h.watch.limit_errors(), h.watch.limit_errors()
    rss_after = h.rss.sample()
    for node, mb in rss_before.items():
        assert rss_after.get(node, 0.0) - mb < max_growth_mb, (node, mb, rss_after)
    for node in h.kinds:
        assert h.alive(node), h.stack.log_tail(node)


def test_hostile_messages_on_every_subscribed_topic(stack):
    """One batch of malformed messages on each topic the stack subscribes to; after each batch every node is
    alive and serving, the command stream stays within the limits, memory stays bounded."""
    from vivla_ros.bench.hostile import HOSTILE_TOPICS
    from vivla_ros.bench.reliability import hostile_batches

    h = stack
    rss_before = h.rss.sample()
    res = hostile_batches(h, list(HOSTILE_TOPICS), batches=1, per_batch=12, seed=1, time_budget_s=75.0)
    assert set(res) == set(HOSTILE_TOPICS), f"time budget ran out after {list(res)}"
    _check_stack_after(h, res, rss_before, max_growth_mb=300.0)


@pytest.mark.slow
def test_hostile_messages_long(stack):
    from vivla_ros.bench.hostile import HOSTILE_TOPICS
    from vivla_ros.bench.reliability import hostile_batches

    h = stack
    rss_before = h.rss.sample()
    res = hostile_batches(h, list(HOSTILE_TOPICS), batches=5, per_batch=40, seed=2, time_budget_s=400.0)
    _check_stack_after(h, res, rss_before, max_growth_mb=300.0)


def test_limit_monitor_referee_catches_what_it_must():
    """The referee itself: a jump, an acceleration step, an out-of-limit or NaN command are violations; a smooth
    ramp near the limits and a gap in the stream (lost messages) are not."""
    from vivla_ros.core.limit_monitor import CommandLimitMonitor

    dt = C.CONTROL_PERIOD_S
    home = np.array(C.Q_HOME)
    # smooth: a 1 Hz sine of 0.05 rad (v 0.31 rad/s, a 2.0 rad/s^2, j 12 rad/s^3: well inside every limit)
    mon = CommandLimitMonitor(rel_tol=0.0)
    w = 2 * math.pi
    for k in range(2000):
        q = home + 0.05 * math.sin(w * k * dt)
        mon.add(k * dt, q)
    assert mon.n_violations == 0, mon.summary()
    v = 0.05 * w * math.cos(w * 1999 * dt) * np.ones(7)
    # a gap of 50 ms (lost messages), then the stream continues: no false spike
    mon.add(2049 * dt, q + 50 * v * dt)
    assert mon.n_violations == 0 and mon.gaps == 1
    # a position jump of 10 mrad in one cycle: 10 rad/s
    m2 = CommandLimitMonitor()
    m2.add_stream([0.0, dt, 2 * dt], [home, home, home + 0.01])
    assert m2.n_violations > 0 and {x.kind for x in m2.violations} >= {"velocity"}
    # out of the joint limits, and NaN
    m3 = CommandLimitMonitor()
    bad = home.copy()
    bad[3] = C.Q_MAX[3] + 0.01
    m3.add(0.0, bad)
    m3.add(dt, [math.nan] * 7)
    assert {x.kind for x in m3.violations} == {"position", "non_finite"}
