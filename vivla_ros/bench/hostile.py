"""Hostile ROS messages for every topic the stack subscribes to (seeded numpy generators, no hypothesis).

``HOSTILE_TOPICS`` maps each subscribed topic to (message type, QoS kind, generator, subscribers). A generator
``gen(rng, ctx)`` returns one message, drawn from malformed / adversarial families (lying image headers, wrong
encodings, huge sizes, CompressedImage garbage, JointState NaN/inf/wrong lengths/unknown names, JointTrajectory
NaN/huge point counts/negative or decreasing times/out-of-limit positions, PoseStamped outside the workspace, very
long or weird-unicode strings, demo-control strings of every kind, lying multi-array layouts). ``ctx`` holds
what a generator may want to know (the current measured arm position, so some trajectories are *plausible* and
exercise the accept path too).

The families are deliberately malformed: a *well-formed* but wrong measurement on ``/joint_states`` (a spoofed
robot state) or a well-formed jump on ``/franka/joint_command`` is not malformed input but an attacker with write
access to the control loop; that is what DDS security (SROS2) is for (see the README), and it is not sent here.
"""

from __future__ import annotations

import math
import struct

import numpy as np

from vivla_ros import constants as C

WEIRD_FLOATS = (math.nan, math.inf, -math.inf, 1e308, -1e308, 1e20, -4.5e15)
WEIRD_TEXT = (
    "",
    " ",
    "\x00",
    "\x00" * 64,
    "\u202e\u202dstart",
    "\ufeffstart",
    "START",
    " start ",
    "start\n",
    "st\u0430rt",
    "🤖" * 50,
    "e\u0301" * 200,
    "\r\n\t" * 10,
    '{"cmd": "start"}',
    "start; end; clear",
    "x" * 5000,
    "clear" * 100,
    "end",
    "start",
    "clear",
    "\\u0000",
    "%s%s%s%n",
    "' OR 1=1 --",
    "\U0010ffff" * 10,
    "\u0000start",
    "Ｓｔａｒｔ",
)


def _qos(kind: str):
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

    if kind == "latched":
        from vivla_ros.qos import LATCHED_QOS

        return LATCHED_QOS
    if kind == "best_effort":
        return QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT, history=HistoryPolicy.KEEP_LAST)
    return QoSProfile(depth=200, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)


def _pick(rng, seq):
    return seq[int(rng.integers(len(seq)))]


# ------------------------------------------------------------------------------------------ images
def hostile_image(rng, ctx=None):
    from sensor_msgs.msg import Image

    m = Image()
    kind = _pick(
        rng,
        [
            "lie_w",
            "lie_h",
            "lie_step",
            "short",
            "long",
            "encoding",
            "huge",
            "zero",
            "honest_big",
            "honest_small",
            "mono",
        ],
    )
    w, h = int(rng.integers(1, 64)), int(rng.integers(1, 64))
    m.encoding = "rgb8"
    m.width, m.height, m.step = w, h, w * 3
    n = w * h * 3
    if kind == "lie_w":
        m.width = int(_pick(rng, [w + 1, 2**32 - 1, 4097, 0]))
    elif kind == "lie_h":
        m.height = int(_pick(rng, [h + 1, 2**31, 100000, 0]))
    elif kind == "lie_step":
        m.step = int(_pick(rng, [w * 3 - 1, 0, 2**32 - 1, w * 3 + 5000]))
    elif kind == "short":
        n = max(0, n - int(rng.integers(1, 50)))
    elif kind == "long":
        n += int(rng.integers(1, 5000))
    elif kind == "encoding":
        m.encoding = _pick(rng, ["rgba8", "16UC1", "", "RGB8", "jpeg", "yuv422", "x" * 300, "\u00e9", "bgr8\x00"])
    elif kind == "huge":
        m.width, m.height, m.step = 4096, 4096, 4096 * 3
        n = int(rng.integers(0, 1000))
    elif kind == "zero":
        m.width = m.height = m.step = 0
        n = 0
    elif kind == "honest_big":  # valid, large (1024 x 768): must be handled, not choke the node
        m.width, m.height, m.step = 1024, 768, 1024 * 3
        n = 1024 * 768 * 3
    elif kind == "mono":
        m.encoding, m.step = "mono8", w
        n = w * h
    m.data = rng.integers(0, 256, size=n, dtype=np.uint8).tobytes()
    return m


def _encoded(kind: str, w: int = 16, h: int = 12) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".jpg" if kind == "jpeg" else ".png", np.full((h, w, 3), 100, np.uint8))
    return buf.tobytes()


def hostile_compressed(rng, ctx=None):
    from sensor_msgs.msg import CompressedImage

    base = _pick(rng, ["jpeg", "png"])
    data = _encoded(base)
    op = _pick(rng, ["truncate", "flip", "random", "lie_size", "append", "empty", "magic", "format", "ok"])
    fmt = base
    if op == "truncate":
        data = data[: int(rng.integers(0, len(data)))]
    elif op == "flip":
        b = bytearray(data)
        for i in rng.integers(0, len(b), size=int(rng.integers(1, 30))):
            b[int(i)] = int(rng.integers(0, 256))
        data = bytes(b)
    elif op == "random":
        data = rng.integers(0, 256, size=int(rng.integers(0, 3000)), dtype=np.uint8).tobytes()
    elif op == "lie_size":
        if base == "png":
            data = data[:16] + struct.pack(">II", 100000, 100000) + data[24:]
        else:
            i = data.find(b"\xff\xc0")
            data = data[: i + 5] + struct.pack(">HH", 65000, 65000) + data[i + 9 :] if i > 0 else data
    elif op == "append":
        data = data + rng.integers(0, 256, size=500, dtype=np.uint8).tobytes()
    elif op == "empty":
        data = b""
    elif op == "magic":
        data = _pick(rng, [b"\xff\xd8\xff", b"\x89PNG\r\n\x1a\n", b"\x89PNG\r\n\x1a\n" + bytes(16)])
    elif op == "format":
        fmt = _pick(rng, ["", "tiff", "jpeg png", "x" * 500, "bgr8; compressed", "\u00e9"])
    return CompressedImage(format=fmt, data=data)


# ------------------------------------------------------------------------------------------ joint states
def hostile_joint_state(rng, ctx=None):
    """Malformed JointState (never a well-formed plausible state: see the module docstring)."""
    from sensor_msgs.msg import JointState

    m = JointState()
    names = list(C.ALL_JOINTS)
    # positions are the true measured ones (ctx["q"]) where a message stays readable: malformed, never a spoof
    q_true = ctx.get("q") if ctx else None
    q = list(np.asarray(C.Q_HOME if q_true is None else q_true, float)[:7]) + [0.04, 0.04]
    kind = _pick(rng, ["nan", "inf", "short_pos", "long_names", "unknown", "empty", "dup", "absurd", "vel_nan", "huge"])
    if kind in ("nan", "inf"):
        q[int(rng.integers(0, 7))] = math.nan if kind == "nan" else _pick(rng, [math.inf, -math.inf])
    elif kind == "short_pos":
        q = q[: int(rng.integers(0, 7))]
    elif kind == "long_names":
        names = names + ["extra_joint_%d" % i for i in range(int(rng.integers(1, 20)))]
    elif kind == "unknown":
        names = ["joint_%d" % i for i in range(9)]
    elif kind == "empty":
        names, q = [], []
    elif kind == "dup":
        names = [C.ARM_JOINTS[0]] * 9
    elif kind == "absurd":
        q[int(rng.integers(0, 7))] = float(_pick(rng, [1e308, -4.5e15, 100.0, -50.0]))
    elif kind == "huge":
        names = ["j%d" % i for i in range(20000)]
        q = [0.0] * 20000
    m.name = names
    m.position = [float(x) for x in q]
    if kind == "vel_nan":
        m.velocity = [math.nan] * len(q)
    return m


def hostile_joint_command(rng, ctx=None):
    """Malformed commands straight to the robot (sim): wrong names/lengths, NaN/inf. Stamp 0 (the controller
    stamps every command; the watch tells them apart by that)."""
    from sensor_msgs.msg import JointState

    m = hostile_joint_state(rng, ctx)
    kind = _pick(rng, ["as_state", "arm_nan", "arm_short_vel", "arm_unknown"])
    if kind == "as_state":
        return m
    names = list(C.ARM_JOINTS)
    q = list(ctx["q"]) if ctx and ctx.get("q") is not None else list(C.Q_HOME)
    if kind == "arm_nan":
        q[int(rng.integers(0, 7))] = _pick(rng, WEIRD_FLOATS[:3])
        m = JointState(name=names, position=[float(x) for x in q])
    elif kind == "arm_short_vel":
        m = JointState(name=names, position=[float(x) for x in q], velocity=[0.0] * int(rng.integers(1, 7)))
    else:
        names[int(rng.integers(0, 7))] = "not_a_joint"
        m = JointState(name=names, position=[float(x) for x in q])
    return m


def hostile_gripper(rng, ctx=None):
    from std_msgs.msg import Float64

    return Float64(data=float(_pick(rng, list(WEIRD_FLOATS) + [-1.0, 5.0, -0.0, 0.04])))


# ------------------------------------------------------------------------------------------ trajectories
def _duration(t: float):
    from builtin_interfaces.msg import Duration

    if not math.isfinite(t) or abs(t) > 2**31 - 1:
        return Duration(sec=2**31 - 1 if not t < 0 else -(2**31), nanosec=0)
    sec = math.floor(t)
    return Duration(sec=int(sec), nanosec=int(round((t - sec) * 1e9)) % 1_000_000_000)


def hostile_trajectory(rng, ctx=None):
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    q0 = np.asarray(ctx["q"] if ctx and ctx.get("q") is not None else C.Q_HOME, float)[:7]
    kind = _pick(
        rng,
        [
            "nan",
            "inf_time",
            "huge",
            "negative_t",
            "decreasing_t",
            "equal_t",
            "out_of_limits",
            "names",
            "ragged",
            "empty",
            "vel_mismatch",
            "plausible",
            "plausible",
            "far_future",
            "stale",
            "outside_workspace",
        ],
    )
    names = list(C.CHUNK_JOINTS)
    n = int(rng.integers(1, 10))
    if kind == "huge":
        n = int(_pick(rng, [257, 5000]))
    times = [0.1 * (i + 1) for i in range(n)]
    pos = [np.concatenate([q0 + 0.05 * rng.standard_normal(7), [0.02]]) for _ in range(n)]
    stamp_off = 0.0
    if kind == "nan":
        pos[int(rng.integers(0, n))][int(rng.integers(0, 8))] = _pick(rng, WEIRD_FLOATS[:3])
    elif kind == "inf_time":
        times[int(rng.integers(0, n))] = 1e12
    elif kind == "negative_t":
        times = [t - 0.5 for t in times]
    elif kind == "decreasing_t":
        times = times[::-1]
    elif kind == "equal_t":
        times = [0.1] * n
    elif kind == "out_of_limits":
        j = int(rng.integers(0, 7))
        pos[int(rng.integers(0, n))][j] = (
            (C.Q_MAX[j] + float(_pick(rng, [0.01, 1.0, 100.0]))) if rng.random() < 0.5 else (C.Q_MIN[j] - 0.5)
        )
    elif kind == "names":
        names = _pick(rng, [names[:5], names + ["ghost"], ["a"] * 8, [], [n_.upper() for n_ in names]])
    elif kind == "ragged":
        pos[int(rng.integers(0, n))] = pos[0][: int(rng.integers(0, 8))]
    elif kind == "empty":
        n, times, pos = 0, [], []
    elif kind == "far_future":
        stamp_off = 3600.0
    elif kind == "stale":
        stamp_off = -float(_pick(rng, [0.3, 5.0, 3600.0]))
    elif kind == "outside_workspace":
        pos = [np.concatenate([[q0[0], 1.7, q0[2], -0.1, q0[4], 3.7, q0[6]], [0.02]]) for _ in range(n)]
    msg = JointTrajectory()
    now = ctx.get("now", 0.0) if ctx else 0.0
    t = now + stamp_off
    if t > 0:
        msg.header.stamp.sec = int(t)
        msg.header.stamp.nanosec = int((t - int(t)) * 1e9)
    msg.header.frame_id = C.BASE_FRAME
    msg.joint_names = names
    for i in range(n):
        p = JointTrajectoryPoint()
        p.positions = [float(x) for x in pos[i]]
        if kind == "vel_mismatch":
            p.velocities = [0.1] * int(rng.integers(1, 8))
        p.time_from_start = _duration(times[i])
        msg.points.append(p)
    return msg


def good_trajectory(q0, now: float, amplitude: float = 0.05, n: int = 8, rng=None):
    """A plausible small chunk around ``q0`` (used to check the controller still accepts good input)."""
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    rng = rng or np.random.default_rng(0)
    msg = JointTrajectory()
    msg.header.stamp.sec = int(now)
    msg.header.stamp.nanosec = int((now - int(now)) * 1e9)
    msg.header.frame_id = C.BASE_FRAME
    msg.joint_names = list(C.CHUNK_JOINTS)
    q0 = np.asarray(q0, float)[:7]
    for i in range(n):
        p = JointTrajectoryPoint()
        p.positions = [float(x) for x in q0 + amplitude * np.sin(0.5 * (i + 1)) * np.ones(7)] + [0.03]
        p.time_from_start = _duration(0.1 * (i + 1))
        msg.points.append(p)
    return msg


# ------------------------------------------------------------------------------------------ poses
def hostile_pose(rng, ctx=None):
    from geometry_msgs.msg import PoseStamped

    m = PoseStamped()
    m.header.frame_id = _pick(rng, [C.BASE_FRAME, "", "world", "x" * 300, "\u00e9"])
    lo, hi = np.array(C.WORKSPACE_MIN), np.array(C.WORKSPACE_MAX)
    p = lo + rng.random(3) * (hi - lo)
    kind = _pick(rng, ["outside", "below", "far", "nan", "zero_quat", "nan_quat"])
    quat = [1.0, 0.0, 0.0, 0.0]  # x, y, z, w: pointing down
    if kind == "outside":
        ax = int(rng.integers(0, 3))
        p[ax] = hi[ax] + 0.05 + rng.random() if rng.random() < 0.5 else lo[ax] - 0.05 - rng.random()
    elif kind == "below":
        p[2] = -rng.random()
    elif kind == "far":
        p[int(rng.integers(0, 3))] = float(_pick(rng, [10.0, 1e6, -1e9]))
    elif kind == "nan":
        p[int(rng.integers(0, 3))] = _pick(rng, WEIRD_FLOATS[:3])
    elif kind == "zero_quat":
        quat = [0.0, 0.0, 0.0, 0.0]
    else:
        quat = [math.nan, 0.0, 0.0, 1.0]
    m.pose.position.x, m.pose.position.y, m.pose.position.z = map(float, p)
    (m.pose.orientation.x, m.pose.orientation.y, m.pose.orientation.z, m.pose.orientation.w) = map(float, quat)
    return m


def hostile_depth(rng, ctx=None):
    """Depth images: lying sizes, wrong encodings, NaN / inf / negative depths."""
    from sensor_msgs.msg import Image

    m = Image()
    w, h = int(rng.integers(1, 64)), int(rng.integers(1, 64))
    m.width, m.height, m.encoding, m.step = w, h, "32FC1", 4 * w
    d = rng.uniform(0.3, 2.0, size=(h, w)).astype("<f4")
    kind = _pick(rng, ["nan", "inf", "negative", "lie_w", "short", "encoding", "huge", "zero"])
    if kind == "nan":
        d[rng.random(d.shape) < 0.5] = np.nan
    elif kind == "inf":
        d[:] = np.inf
    elif kind == "negative":
        d = -d
    elif kind == "lie_w":
        m.width = int(_pick(rng, [w + 1, 2**32 - 1, 0]))
    elif kind == "encoding":
        m.encoding = _pick(rng, ["16UC1", "rgb8", "", "32FC3"])
    elif kind == "huge":
        m.width, m.height, m.step = 8192, 8192, 8192 * 4
    elif kind == "zero":
        m.width = m.height = m.step = 0
        d = d[:0]
    data = d.tobytes()
    if kind == "short":
        data = data[: max(0, len(data) - 7)]
    m.data = data
    return m


def hostile_camera_info(rng, ctx=None):
    """CameraInfo with NaN / zero / negative focal lengths, a short K, absurd sizes."""
    from sensor_msgs.msg import CameraInfo

    m = CameraInfo()
    m.width, m.height = 128, 128
    k = [150.0, 0.0, 63.5, 0.0, 150.0, 63.5, 0.0, 0.0, 1.0]
    kind = _pick(rng, ["nan", "zero_f", "negative_f", "size", "inf"])
    if kind == "nan":
        k[0] = math.nan
    elif kind == "zero_f":
        k[0] = k[4] = 0.0
    elif kind == "negative_f":
        k[4] = -150.0
    elif kind == "size":
        m.width, m.height = 0, int(_pick(rng, [0, 2**31 - 1]))
    else:
        k[2] = math.inf
    m.k = k
    return m


# ------------------------------------------------------------------------------------------ strings / arrays
def hostile_text(rng, ctx=None):
    from std_msgs.msg import String

    kind = _pick(rng, ["list", "random_unicode", "long"])
    if kind == "list":
        s = _pick(rng, WEIRD_TEXT)
    elif kind == "random_unicode":
        cps = rng.integers(1, 0x10FFFF, size=int(rng.integers(1, 200)))
        s = "".join(chr(int(c)) for c in cps if not 0xD800 <= c <= 0xDFFF)  # lone surrogates cannot be sent
    else:
        s = "pick up the red cube " * int(rng.integers(100, 5000))
    return String(data=s)


def hostile_multiarray(rng, ctx=None):
    from std_msgs.msg import MultiArrayDimension, UInt8MultiArray

    m = UInt8MultiArray()
    labels = ["frame", "height", "width", "channel"]
    kind = _pick(rng, ["lie_size", "lie_stride", "labels", "offset", "channels", "empty_dims", "huge", "valid_noise"])
    T, H, W, Cc = int(rng.integers(1, 4)), 16, 16, 4
    sizes = [T, H, W, Cc]
    n = T * H * W * Cc
    if kind == "lie_size":
        sizes[int(rng.integers(0, 4))] += int(rng.integers(1, 1000))
    elif kind == "labels":
        labels = _pick(rng, [["a", "b", "c", "d"], labels[::-1], labels[:3]])
        sizes = sizes[: len(labels)]
    elif kind == "channels":
        sizes[3] = 3
        n = T * H * W * 3
    elif kind == "huge":
        sizes = [2**31, 2**16, 2**16, 4]
    strides = [int(np.prod(sizes[i:], dtype=object)) % (2**32) for i in range(len(sizes))]
    if kind == "lie_stride":
        strides[1] += 7
    m.layout.dim = (
        []
        if kind == "empty_dims"
        else [
            MultiArrayDimension(label=lab, size=int(s) % (2**32), stride=int(st))
            for lab, s, st in zip(labels, sizes, strides)
        ]
    )
    m.layout.data_offset = int(rng.integers(1, 100)) if kind == "offset" else 0
    m.data = rng.integers(0, 256, size=n, dtype=np.uint8).tobytes()
    return m


def hostile_bool(rng, ctx=None):
    """An e-stop storm: engage / release toggles (every engage must brake within the limits)."""
    from std_msgs.msg import Bool

    return Bool(data=bool(rng.random() < 0.5))


def hostile_error_string(rng, ctx=None):
    return hostile_text(rng, ctx)


# ------------------------------------------------------------------------------------------ registry
def _types():
    from geometry_msgs.msg import PoseStamped
    from sensor_msgs.msg import CameraInfo, CompressedImage, Image, JointState
    from std_msgs.msg import Bool, Float64, String, UInt8MultiArray
    from trajectory_msgs.msg import JointTrajectory

    return {
        "Image": Image,
        "CompressedImage": CompressedImage,
        "JointState": JointState,
        "Float64": Float64,
        "Bool": Bool,
        "String": String,
        "UInt8MultiArray": UInt8MultiArray,
        "JointTrajectory": JointTrajectory,
        "PoseStamped": PoseStamped,
        "CameraInfo": CameraInfo,
    }


#: topic -> (type name, QoS kind, generator, nodes subscribed)
HOSTILE_TOPICS: dict[str, tuple[str, str, object, tuple[str, ...]]] = {
    C.TOPIC_JOINT_STATES: ("JointState", "reliable", hostile_joint_state, ("controller", "policy")),
    C.TOPIC_ACTION_CHUNK: ("JointTrajectory", "reliable", hostile_trajectory, ("controller",)),
    C.TOPIC_TARGET_POSE: ("PoseStamped", "reliable", hostile_pose, ("controller",)),
    C.TOPIC_ESTOP: ("Bool", "reliable", hostile_bool, ("controller",)),
    C.TOPIC_JOINT_COMMAND: ("JointState", "reliable", hostile_joint_command, ("sim",)),
    C.TOPIC_GRIPPER_COMMAND: ("Float64", "reliable", hostile_gripper, ("sim",)),
    C.TOPIC_AGENTVIEW_IMAGE: ("Image", "best_effort", hostile_image, ("policy",)),
    C.TOPIC_WRIST_IMAGE: ("Image", "best_effort", hostile_image, ("policy",)),
    C.TOPIC_AGENTVIEW_DEPTH: ("Image", "best_effort", hostile_depth, ("policy",)),
    C.TOPIC_AGENTVIEW_INFO: ("CameraInfo", "best_effort", hostile_camera_info, ("policy",)),
    C.TOPIC_AGENTVIEW_POSE: ("PoseStamped", "latched", hostile_pose, ("policy",)),
    C.TOPIC_INSTRUCTION: ("String", "latched", hostile_text, ("policy",)),
    C.TOPIC_DEMO_PROCESSED: ("UInt8MultiArray", "latched", hostile_multiarray, ("policy",)),
    C.TOPIC_DEMO_VIDEO: ("Image", "reliable", hostile_image, ("ingest",)),
    C.TOPIC_DEMO_VIDEO_COMPRESSED: ("CompressedImage", "reliable", hostile_compressed, ("ingest",)),
    C.TOPIC_DEMO_CONTROL: ("String", "reliable", hostile_text, ("ingest", "policy")),
}


#: well-formed messages from an unauthorised publisher (spoofing): every String on /franka/error is a valid arm
#: error report; measured separately (``vivla bench reliability``: ``spoofing``), the cure is DDS security
SPOOF_TOPICS: dict[str, tuple[str, str, object, tuple[str, ...]]] = {
    C.TOPIC_ARM_ERROR: ("String", "latched", hostile_error_string, ("controller",)),
}


def make_publisher(node, topic: str):
    """A publisher on ``topic`` with the type and a QoS that matches the stack's subscription."""
    type_name, qos_kind, _, _ = HOSTILE_TOPICS.get(topic) or SPOOF_TOPICS[topic]
    return node.create_publisher(_types()[type_name], topic, _qos(qos_kind))


def generate(topic: str, rng, ctx=None):
    return (HOSTILE_TOPICS.get(topic) or SPOOF_TOPICS[topic])[2](rng, ctx)
