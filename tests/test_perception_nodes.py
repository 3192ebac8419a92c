"""Perception over DDS: the sim's depth image and camera pose, the ingest node's SemanticFlow (and its refusal of a
video without an effector), the policy node's objects on /vivla/objects. Real rclpy nodes, real MuJoCo."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
from rclpy.parameter import Parameter

from vivla_ros import constants as C
from vivla_ros.testing import wait_until


class _Inbox:
    def __init__(self):
        self.lock = threading.Lock()
        self.msgs: dict[str, list] = {}

    def cb(self, topic):
        def f(msg):
            with self.lock:
                self.msgs.setdefault(topic, []).append(msg)

        return f

    def get(self, topic):
        with self.lock:
            return list(self.msgs.get(topic, []))


def _sub(node, inbox, msg_type, topic, qos):
    node.create_subscription(msg_type, topic, inbox.cb(topic), qos)


def test_sim_publishes_depth_and_a_latched_camera_pose(ros_context, executor):
    """32FC1 depth with the RGB, its camera_info, and the agentview pose in panda_link0: the centre pixel
    back-projected with its depth lands on the table (z ~ 0) in front of the robot."""
    from geometry_msgs.msg import PoseStamped
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import CameraInfo, Image

    from models.perception.camera import PinholeCamera, pose_to_matrix
    from sim_bridge.node import LATCHED_QOS, SimNode

    sim = SimNode(
        context=ros_context,
        parameter_overrides=[Parameter("camera_rate", value=10.0), Parameter("real_time_factor", value=1.0)],
    )
    executor.add_node(sim)
    probe = __import__("rclpy").create_node("probe", context=ros_context)
    inbox = _Inbox()
    _sub(probe, inbox, Image, C.TOPIC_AGENTVIEW_DEPTH, qos_profile_sensor_data)
    _sub(probe, inbox, CameraInfo, C.TOPIC_AGENTVIEW_DEPTH_INFO, qos_profile_sensor_data)
    _sub(probe, inbox, PoseStamped, C.TOPIC_AGENTVIEW_POSE, LATCHED_QOS)
    executor.add_node(probe)
    try:
        wait_until(
            lambda: (
                inbox.get(C.TOPIC_AGENTVIEW_DEPTH)
                and inbox.get(C.TOPIC_AGENTVIEW_POSE)
                and inbox.get(C.TOPIC_AGENTVIEW_DEPTH_INFO)
            ),
            30.0,
            what="depth, camera_info and pose",
        )
        d = inbox.get(C.TOPIC_AGENTVIEW_DEPTH)[-1]
        info = inbox.get(C.TOPIC_AGENTVIEW_DEPTH_INFO)[-1]
        pose = inbox.get(C.TOPIC_AGENTVIEW_POSE)[-1]
        assert d.encoding == "32FC1" and d.step == d.width * 4
        depth = np.frombuffer(bytes(d.data), "<f4").reshape(d.height, d.width)
        assert np.all(np.isfinite(depth)) and 0.3 < float(np.median(depth)) < 2.0
        assert pose.header.frame_id == C.BASE_FRAME
        p, q = pose.pose.position, pose.pose.orientation
        cam = PinholeCamera.from_k(
            info.k, info.width, info.height, pose_to_matrix((p.x, p.y, p.z), (q.w, q.x, q.y, q.z))
        )
        v, u = d.height - 8, d.width // 2  # near the bottom edge: the table in front of the robot
        pt = cam.backproject_depth(np.array([u, v], float), depth[v, u])
        assert abs(pt[2] - C.TABLE_HEIGHT) < 0.01 and 0.2 < pt[0] < 1.0, pt
    finally:
        for n in (probe, sim):
            executor.remove_node(n)
            n.destroy_node()


def _ingest(ros_context, executor, **params):
    from vivla_ros.nodes.ingest_node import IngestNode

    node = IngestNode(
        context=ros_context,
        parameter_overrides={"end_settle_s": 0.3, "end_gap_s": 0.0, "preprocess": "identity", **params},
    )
    executor.add_node(node)
    return node


def _send(probe, frames):
    from rclpy.duration import Duration
    from std_msgs.msg import String

    from vivla_ros.conversions import array_to_image_msg
    from vivla_ros.nodes.ingest_node import CONTROL_QOS, video_qos

    video = probe.create_publisher(type(array_to_image_msg(frames[0])), C.TOPIC_DEMO_VIDEO, video_qos())
    control = probe.create_publisher(String, C.TOPIC_DEMO_CONTROL, CONTROL_QOS)
    wait_until(
        lambda: video.get_subscription_count() > 0 and control.get_subscription_count() > 0,
        15.0,
        what="ingest subscriptions",
    )
    control.publish(String(data="start"))
    assert control.wait_for_all_acked(Duration(seconds=5.0))
    for i, f in enumerate(frames):
        video.publish(array_to_image_msg(f, "rgb8", stamp=1_000_000_000 + i * 100_000_000))
    assert video.wait_for_all_acked(Duration(seconds=10.0))
    control.publish(String(data="end"))


def _status_events(inbox):
    return [json.loads(m.data) for m in inbox.get(C.TOPIC_DEMO_STATUS)]


def _policy_details(inbox):
    """The ``detail`` of every /vivla/policy_status the inbox holds, in order."""
    return [json.loads(m.data)["detail"] for m in inbox.get(C.TOPIC_POLICY_STATUS)]


def test_ingest_publishes_the_semantic_flow_of_a_robot_video(ros_context, executor):
    import rclpy
    from sensor_msgs.msg import Image
    from std_msgs.msg import String

    from models.perception.flow import SemanticFlow
    from vivla_ros.bench.perception import record_video
    from vivla_ros.nodes.ingest_node import PROCESSED_QOS, STATUS_QOS

    v = record_video("ur5", "touch_green_then_red", 1_000_000_019, camera_jitter=0.0, lighting_jitter=0.0)
    frames = np.stack([f["rgb"] for f in v["frames"]])
    node = _ingest(ros_context, executor, height=64, width=64)
    probe = rclpy.create_node("probe", context=ros_context)
    inbox = _Inbox()
    _sub(probe, inbox, String, C.TOPIC_DEMO_STATUS, STATUS_QOS)
    _sub(probe, inbox, String, C.TOPIC_DEMO_FLOW, PROCESSED_QOS)
    _sub(probe, inbox, Image, C.TOPIC_DEMO_FLOW_IMAGE, PROCESSED_QOS)
    executor.add_node(probe)
    try:
        _send(probe, frames)
        wait_until(
            lambda: any(e["event"] in ("published", "refused") for e in _status_events(inbox)),
            60.0,
            what="the demo's outcome",
        )
        ev = [e for e in _status_events(inbox) if e["event"] in ("published", "refused")][-1]
        assert ev["event"] == "published", ev
        assert ev["encoder"] == "tokens" and ev["n_objects"] >= 4 and len(ev["contact_order"]) == 2, ev
        assert ev["height"] == 64  # the image path stays at the policy's size
        wait_until(
            lambda: inbox.get(C.TOPIC_DEMO_FLOW) and inbox.get(C.TOPIC_DEMO_FLOW_IMAGE), 10.0, what="flow and overlay"
        )
        doc = json.loads(inbox.get(C.TOPIC_DEMO_FLOW)[-1].data)
        flow = SemanticFlow.from_dict(doc)
        assert doc["demo_id"] == ev["demo_id"] and flow.contact_order() == ev["contact_order"]
        img = inbox.get(C.TOPIC_DEMO_FLOW_IMAGE)[-1]
        assert img.encoding == "rgb8" and img.width == img.height * min(8, len(flow.keyframes))
    finally:
        for n in (probe, node):
            executor.remove_node(n)
            n.destroy_node()


def test_ingest_refuses_a_video_with_no_effector(ros_context, executor):
    """Frames of the table and objects with no robot in view: refused with the reason, the node keeps serving
    (a following 'clear' is answered), nothing is published on the flow topic."""
    import mujoco
    import rclpy
    from std_msgs.msg import String

    from sim_bridge.sim import FrankaSim
    from vivla_ros.nodes.ingest_node import CONTROL_QOS, PROCESSED_QOS, STATUS_QOS

    sim = FrankaSim("touch_red", 1_000_000_023)
    try:
        m = sim.model
        for b in sim.scene.robot_body_ids:
            m.geom_rgba[m.body_geomadr[b] : m.body_geomadr[b] + m.body_geomnum[b], 3] = 0.0
        mujoco.mj_forward(m, sim.data)
        frames = np.stack([sim.render("agentview", 128, 128)] * 10)
    finally:
        sim.close()
    node = _ingest(ros_context, executor)
    probe = rclpy.create_node("probe", context=ros_context)
    inbox = _Inbox()
    _sub(probe, inbox, String, C.TOPIC_DEMO_STATUS, STATUS_QOS)
    _sub(probe, inbox, String, C.TOPIC_DEMO_FLOW, PROCESSED_QOS)
    executor.add_node(probe)
    try:
        _send(probe, frames)
        wait_until(lambda: any(e["event"] == "refused" for e in _status_events(inbox)), 60.0, what="refusal")
        ev = [e for e in _status_events(inbox) if e["event"] == "refused"][-1]
        assert "no effector" in ev["reason"], ev
        assert not any(e["event"] == "published" for e in _status_events(inbox))
        assert not inbox.get(C.TOPIC_DEMO_FLOW)
        control = probe.create_publisher(String, C.TOPIC_DEMO_CONTROL, CONTROL_QOS)
        wait_until(lambda: control.get_subscription_count() > 0, 10.0, what="control subscription")
        control.publish(String(data="clear"))
        wait_until(lambda: any(e["event"] == "cleared" for e in _status_events(inbox)), 15.0, what="cleared")
    finally:
        for n in (probe, node):
            executor.remove_node(n)
            n.destroy_node()


def test_policy_node_publishes_the_objects_it_sees(ros_context, executor):
    """sim + policy in one process: /vivla/objects holds one marker per object within 2 cm of its true position
    (the policy's perception reads RGB + depth + calibration only)."""
    import rclpy
    from visualization_msgs.msg import Marker, MarkerArray

    from sim_bridge.node import SimNode
    from vivla_ros.nodes.policy_node import PolicyNode

    sim = SimNode(
        context=ros_context,
        parameter_overrides=[Parameter("camera_rate", value=10.0), Parameter("seed", value=1_000_000_029)],
    )
    pol = PolicyNode(context=ros_context, parameter_overrides=[Parameter("perception_rate_hz", value=5.0)])
    probe = rclpy.create_node("probe", context=ros_context)
    inbox = _Inbox()
    _sub(probe, inbox, MarkerArray, C.TOPIC_OBJECTS, 10)
    for n in (sim, pol, probe):
        executor.add_node(n)
    try:
        wait_until(lambda: any(len(m.markers) > 2 for m in inbox.get(C.TOPIC_OBJECTS)), 60.0, what="markers")
        arr = [m for m in inbox.get(C.TOPIC_OBJECTS) if len(m.markers) > 2][-1]
        assert arr.markers[0].action == Marker.DELETEALL
        placed = {m.ns: [] for m in arr.markers}
        for m in arr.markers[1:]:
            placed[m.ns].append(np.array([m.pose.position.x, m.pose.position.y, m.pose.position.z]))
            assert m.header.frame_id == C.BASE_FRAME
        truth = {
            o.spec.name: (np.asarray(sim.sim.object_position(o.spec.name)), o.spec.kind) for o in sim.sim.layout.objects
        }
        solids = placed.get("objects", []) + placed.get("targets", [])
        assert len(solids) == len(truth), (len(solids), list(truth))
        for name, (p, _kind) in truth.items():
            assert min(np.linalg.norm(q - p) for q in solids) < 0.02, name
    finally:
        for n in (probe, pol, sim):
            executor.remove_node(n)
            n.destroy_node()


def test_token_policy_node_plans_waits_for_go_and_publishes_both_chunks(ros_context, executor, tmp_path):
    """sim + token policy (policy v2) in one process, require_confirm on: with a SemanticFlow demo it publishes the
    decoded plan on /vivla/plan (latched) and holds; after 'go' on /demo/control it publishes joint chunks and the
    end-effector chunk (nav_msgs/Path, same stamp and length, inside the workspace above the table floor)."""
    import rclpy
    from nav_msgs.msg import Path as PathMsg
    from std_msgs.msg import String
    from trajectory_msgs.msg import JointTrajectory

    from models.perception.flow import build_flow
    from models.perception.tokens import DEFAULT_SEGMENTER, Perception
    from vivla_ros.learning.rollout import make_demo
    from vivla_ros.core.safety import SafetyConfig
    from vivla_ros.nodes.policy_node import LATCHED, STATUS_QOS

    frames, _ = make_demo("touch_red", 1_000_000_031, "ur5", 128)
    flow = build_flow(Perception.load(DEFAULT_SEGMENTER), frames, 10.0)
    sim, pol = _token_sim_and_policy(ros_context, tmp_path, require_confirm=True)
    probe = rclpy.create_node("probe_tokens", context=ros_context)
    inbox = _Inbox()
    _sub(probe, inbox, JointTrajectory, C.TOPIC_ACTION_CHUNK, 10)
    _sub(probe, inbox, PathMsg, C.TOPIC_EE_CHUNK, 10)
    _sub(probe, inbox, String, C.TOPIC_PLAN, LATCHED)
    _sub(probe, inbox, String, C.TOPIC_POLICY_STATUS, STATUS_QOS)
    flow_pub = probe.create_publisher(String, C.TOPIC_DEMO_FLOW, LATCHED)
    control = probe.create_publisher(String, C.TOPIC_DEMO_CONTROL, 10)
    for n in (sim, pol, probe):
        executor.add_node(n)
    try:
        flow_pub.publish(String(data=flow.to_json()))
        wait_until(lambda: inbox.get(C.TOPIC_PLAN), 120.0, what="a plan on /vivla/plan")
        assert isinstance(inbox.get(C.TOPIC_PLAN)[-1].data, str)
        wait_until(
            lambda: any("waiting for 'go'" in d for d in _policy_details(inbox)),
            60.0,
            what="holding for go",
        )
        assert not inbox.get(C.TOPIC_ACTION_CHUNK)
        control.publish(String(data="go"))

        def pair():  # a joint chunk and the end-effector chunk published with it (same stamp)
            ees = {(p.header.stamp.sec, p.header.stamp.nanosec): p for p in inbox.get(C.TOPIC_EE_CHUNK)}
            for j in inbox.get(C.TOPIC_ACTION_CHUNK):
                key = (j.header.stamp.sec, j.header.stamp.nanosec)
                if key in ees:
                    return j, ees[key]
            return None

        wait_until(
            lambda: len(inbox.get(C.TOPIC_ACTION_CHUNK)) >= 2 and pair() is not None,
            120.0,
            what="joint and end-effector chunks with the same stamp after go",
        )
        jc, ee = pair()
        assert len(ee.poses) == len(jc.points) and ee.header.frame_id == C.BASE_FRAME
        floor = SafetyConfig().z_floor
        assert all(ps.pose.position.z > floor for ps in ee.poses)
        assert list(jc.joint_names) == list(C.CHUNK_JOINTS)
    finally:
        for n in (probe, pol, sim):
            executor.remove_node(n)
            n.destroy_node()


def _token_sim_and_policy(ros_context, tmp_path, **params):
    """A sim and a token policy node on an untrained TokenViVLA checkpoint (perception loop off; ``params``: more
    policy parameters)."""
    import torch

    from models.checkpoint import save_checkpoint
    from models.tokenpolicy.config import TokenPolicyConfig
    from models.tokenpolicy.io import KIND
    from models.tokenpolicy.model import TokenViVLA
    from sim_bridge.node import SimNode
    from vivla_ros.nodes.policy_node import PolicyNode

    torch.manual_seed(0)
    m = TokenViVLA(TokenPolicyConfig())
    save_checkpoint(tmp_path / "tp", m.state_dict(), m.config.to_dict(), {"kind": KIND})
    sim = SimNode(
        context=ros_context,
        parameter_overrides=[Parameter("camera_rate", value=10.0), Parameter("seed", value=1_000_000_033)],
    )
    pol = PolicyNode(
        context=ros_context,
        parameter_overrides=[
            Parameter("checkpoint", value=str(tmp_path / "tp")),
            Parameter("perception_rate_hz", value=0.0),
            Parameter("max_obs_age_s", value=1.0),
            *(Parameter(k, value=v) for k, v in params.items()),
        ],
    )
    return sim, pol


def test_token_policy_node_takes_the_ingest_flow_and_builds_one_only_when_none_comes(ros_context, executor, tmp_path):
    """A processed demo alone (no node on /demo/semantic_flow): the token policy builds the flow from its frames and
    plans. With a flow publisher (the ingest), a flow named for the demo that follows it is kept; a new demo whose
    flow has not come yet waits for it (status 'waiting for the semantic flow') instead of acting on the last
    demo's flow or building a second one."""
    import rclpy
    from std_msgs.msg import String, UInt8MultiArray

    from models.perception.flow import build_flow
    from models.perception.tokens import DEFAULT_SEGMENTER, Perception
    from vivla_ros.conversions import processed_demo_to_multiarray
    from vivla_ros.core.demo_processing import ProcessedDemo
    from vivla_ros.learning.rollout import make_demo
    from vivla_ros.nodes.policy_node import LATCHED, STATUS_QOS

    perception = Perception.load(DEFAULT_SEGMENTER)

    def processed(frames):
        arr = np.concatenate([frames, np.full(frames.shape[:3] + (1,), 255, np.uint8)], axis=3)
        demo = ProcessedDemo.from_array4(arr)
        return processed_demo_to_multiarray(demo), demo.demo_id

    def flow_msg(frames, demo_id):  # as the ingest sends it: the flow, named for its processed demo
        doc = build_flow(perception, frames, 10.0).to_dict()
        doc["demo_id"] = demo_id
        return String(data=json.dumps(doc))

    frames_a, _ = make_demo("touch_red", 1_000_000_031, "ur5", 128)
    frames_b, _ = make_demo("touch_red", 1_000_000_035, "panda", 128)
    frames_c, _ = make_demo("touch_red", 1_000_000_037, "allegro_hand", 128)
    (msg_a, id_a), (msg_b, id_b), (msg_c, id_c) = processed(frames_a), processed(frames_b), processed(frames_c)
    assert len({id_a, id_b, id_c}) == 3
    sim, pol = _token_sim_and_policy(ros_context, tmp_path)
    probe = rclpy.create_node("probe_flow_wait", context=ros_context)
    inbox = _Inbox()
    _sub(probe, inbox, String, C.TOPIC_PLAN, LATCHED)
    _sub(probe, inbox, String, C.TOPIC_POLICY_STATUS, STATUS_QOS)
    demo_pub = probe.create_publisher(UInt8MultiArray, C.TOPIC_DEMO_PROCESSED, LATCHED)

    def waiting():
        return sum("waiting for the semantic flow" in d for d in _policy_details(inbox))

    for n in (sim, pol, probe):
        executor.add_node(n)
    try:
        demo_pub.publish(msg_a)
        wait_until(lambda: inbox.get(C.TOPIC_PLAN), 120.0, what="a plan from the demo's frames")
        assert len(pol._policy._flows) == 1, "no flow publisher: the policy builds the flow itself"
        assert not waiting()

        # the ingest's order: the flow (named for its demo), then the processed demo; the flow is kept
        flow_pub = probe.create_publisher(String, C.TOPIC_DEMO_FLOW, LATCHED)
        wait_until(lambda: pol.count_publishers(C.TOPIC_DEMO_FLOW) > 0, 10.0, what="the flow publisher")
        flow_pub.publish(flow_msg(frames_b, id_b))
        wait_until(lambda: any("semantic flow with" in d for d in _policy_details(inbox)), 30.0, what="flow B taken")
        demo_pub.publish(msg_b)
        wait_until(lambda: pol._demo is not None and pol._demo.demo_id == id_b, 30.0, what="demo B taken")
        time.sleep(1.0)
        assert not waiting() and pol._flow is not None, "the flow of the demo that came was dropped"

        # a new demo before its flow: the last demo's flow is not used; the policy waits, builds nothing
        n_plans = len(inbox.get(C.TOPIC_PLAN))
        demo_pub.publish(msg_c)
        wait_until(waiting, 30.0, what="waiting for the flow of demo C")
        assert pol._flow is None, "the policy kept the last demo's flow for a new demo"
        time.sleep(1.0)
        assert len(pol._policy._flows) == 1, "a second flow was built while the ingest's was on its way"
        flow_pub.publish(flow_msg(frames_c, id_c))
        wait_until(lambda: len(inbox.get(C.TOPIC_PLAN)) > n_plans, 60.0, what="a plan from the ingest's flow")
        assert len(pol._policy._flows) == 1
    finally:
        for n in (probe, pol, sim):
            executor.remove_node(n)
            n.destroy_node()


def test_token_policy_node_stops_when_the_ingest_clears_the_demo(ros_context, executor, tmp_path):
    """The ingest's 'clear' publishes an empty processed demo and an empty flow: the token policy forgets the flow
    (status 'semantic flow cleared', no error) and publishes no chunk after it."""
    import rclpy
    from std_msgs.msg import String, UInt8MultiArray
    from trajectory_msgs.msg import JointTrajectory

    from models.perception.flow import build_flow
    from models.perception.tokens import DEFAULT_SEGMENTER, Perception
    from vivla_ros.conversions import empty_processed_multiarray
    from vivla_ros.learning.rollout import make_demo
    from vivla_ros.nodes.policy_node import LATCHED, STATUS_QOS

    frames, _ = make_demo("touch_red", 1_000_000_031, "ur5", 128)
    flow = build_flow(Perception.load(DEFAULT_SEGMENTER), frames, 10.0)
    sim, pol = _token_sim_and_policy(ros_context, tmp_path)
    probe = rclpy.create_node("probe_clear", context=ros_context)
    inbox = _Inbox()
    _sub(probe, inbox, JointTrajectory, C.TOPIC_ACTION_CHUNK, 10)
    _sub(probe, inbox, String, C.TOPIC_POLICY_STATUS, STATUS_QOS)
    flow_pub = probe.create_publisher(String, C.TOPIC_DEMO_FLOW, LATCHED)
    demo_pub = probe.create_publisher(UInt8MultiArray, C.TOPIC_DEMO_PROCESSED, LATCHED)

    for n in (sim, pol, probe):
        executor.add_node(n)
    try:
        flow_pub.publish(String(data=flow.to_json()))
        wait_until(lambda: len(inbox.get(C.TOPIC_ACTION_CHUNK)) >= 2, 120.0, what="chunks from the flow")
        demo_pub.publish(empty_processed_multiarray(128, 128))
        flow_pub.publish(String(data=""))
        wait_until(lambda: any("semantic flow cleared" in d for d in _policy_details(inbox)), 30.0, what="cleared")
        wait_until(lambda: any("no demo yet" in d for d in _policy_details(inbox)), 30.0, what="holding: no demo")
        n = len(inbox.get(C.TOPIC_ACTION_CHUNK))
        time.sleep(2.0)
        assert len(inbox.get(C.TOPIC_ACTION_CHUNK)) == n, "chunks kept coming after the demo was cleared"
        assert not any("semantic flow refused" in d for d in _policy_details(inbox))
    finally:
        for n in (probe, pol, sim):
            executor.remove_node(n)
            n.destroy_node()
