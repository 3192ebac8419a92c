"""The main job end to end: launch-free bring-up of the whole stack (sim, controller, ingest, policy as child
processes), a demo video published frame by frame on /demo/video, chunks on /vivla/action_chunk, the arm
moving in sim without tripping its libfranka-style limit checks, and the run folder."""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from vivla_ros import constants as C  # noqa: E402
from vivla_ros.oneshot import OneShotConfig, run_oneshot  # noqa: E402
from vivla_ros.run_video import PANEL_PX, RobotOverlay, side_by_side, write_mp4  # noqa: E402


@pytest.fixture(scope="module")
def safe_policy(tmp_path_factory):
    """A tiny random-init policy whose de-normalised outputs stay near the home pose (within joint limits)."""
    from models.policy.config import ViVLAConfig
    from models.policy.inference import ViVLAPolicy
    from models.policy.model import ViVLA

    torch.manual_seed(0)
    model = ViVLA(ViVLAConfig.tiny())
    rng = np.random.default_rng(0)
    home = np.array(list(C.Q_HOME) + [0.02])
    actions = torch.tensor(home + rng.normal(0, 0.05, (64, 8)) * np.r_[np.ones(7), 0.1], dtype=torch.float32)
    model.set_normalization(actions, actions.clone())
    d = tmp_path_factory.mktemp("policy") / "ckpt"
    ViVLAPolicy(model).save(d)
    return d


def test_whole_stack_demo_to_motion(safe_policy, tmp_path):
    cfg = OneShotConfig(
        checkpoint=str(safe_policy),
        out=str(tmp_path),
        timeout_s=3.0,
        mode="process",
        image_size=64,
        camera_rate=10.0,
        publish_speed=4.0,
        demo_embodiment="ur5",
    )
    summary = run_oneshot(cfg, progress=lambda *_: None)
    assert summary["arm_errors"] == [], f"the sim's limit check tripped: {summary['arm_errors']}"
    assert summary["chunks"] >= 3, summary
    assert summary["demo_frames_sent"] >= 10
    run = tmp_path / summary["run_dir"]
    saved = json.loads((run / "summary.json").read_text())
    assert {"task", "success", "duration_s", "run_dir"} <= set(saved)
    # the summary explains the run: refusals by reason, edited chunks, arm errors, time to the first chunk after
    # the demo was accepted, the sim's success predicate (steps done of all, what it waited for), a timeout
    assert summary["refused_chunks"] == sum(summary["refusals"].values())
    assert summary["truncated_chunks"] >= 0 and summary["clamped_chunks"] >= 0
    assert summary["time_to_first_chunk_s"] is not None and 0.0 <= summary["time_to_first_chunk_s"] < 3.0
    # the drive starts when the ingest published the flow: no chunk before it, none late, a duration >= 0
    assert summary["timing"]["chunks_before_drive"] == 0 and summary["duration_s"] >= 0.0, summary["timing"]
    assert summary["late_chunks_not_published"] >= 0
    st = summary["stage"]
    assert st["steps"] >= 1 and 0 <= st["stage"] <= st["steps"] and len(st["done"]) == st["stage"], st
    assert st["success"] == summary["success"] and (st["waiting_for"] is None) == st["success"], st
    assert summary["timed_out"] == (not summary["success"] and not summary["arm_errors"])
    assert saved["stage"] == st and saved["time_to_first_chunk_s"] == summary["time_to_first_chunk_s"]
    assert (run / "joints.png").stat().st_size > 1000
    assert (run / "side_by_side.mp4").stat().st_size > 1000
    assert (run / "top_view.png").stat().st_size > 1000
    assert summary["video_size"][0] >= 2 * 320 and summary["video_size"][1] >= 320
    assert (run / "bag" / "metadata.yaml").is_file()
    counts = summary["bag"]["messages"]
    for topic in (C.TOPIC_ACTION_CHUNK, C.TOPIC_JOINT_COMMAND, C.TOPIC_JOINT_STATES, C.TOPIC_DEMO_VIDEO):
        assert counts.get(topic, 0) > 0, f"{topic} missing from the bag: {counts}"
    # the arm moved: commanded joint positions left the start pose (the controller accepted chunks)
    from rosbags.highlevel import AnyReader

    q = []
    with AnyReader([run / "bag"]) as reader:
        conns = [c for c in reader.connections if c.topic == C.TOPIC_JOINT_STATES]
        for conn, _t, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            q.append(np.asarray(msg.position[:7]))
    q = np.array(q)
    assert np.abs(q - q[0]).max() > 0.005, "the arm never moved"


def test_side_by_side_composes_demo_and_robot_frames_with_overlays():
    from models.perception.camera import PinholeCamera

    demo = [np.full((32, 32, 3), 40 * i, np.uint8) for i in range(3)]
    robot = [np.full((64, 64, 3), 200, np.uint8) for _ in range(10)]
    times = [0.1 * i for i in range(10)]
    out = side_by_side(demo, robot, times, fps=10.0, demo_fps=5.0, t0=0.0)
    assert len(out) == 10 and out[0].shape == (PANEL_PX, 2 * PANEL_PX, 3) and PANEL_PX >= 320
    mid = (PANEL_PX // 2, PANEL_PX // 2)
    # the demo plays at its own rate, then holds its last frame
    assert out[0][mid][0] == 0 and out[2][mid][0] == 40 and out[9][mid][0] == 80
    assert (out[0][100:300, PANEL_PX + 100 : PANEL_PX + 300] == 200).all()  # no overlay without data
    # a camera looking down the z axis of panda_link0 from 1 m: an object at (0, 0, 0) projects to the centre
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[2, 3] = 1.0
    cam = PinholeCamera.from_fovy(45.0, 64, 64, T)
    ov = RobotOverlay(
        camera=cam,
        objects=[(0.0, [((0.0, 0.0, 0.0), (1.0, 0.0, 0.0), "0", True)])],
        ee_chunks=[(0.0, np.array([[0.0, 0.0, 0.0], [0.05, 0.0, 0.0]]))],
        stages=[(0.0, {"steps": 2, "done": ["a"], "waiting_for": "touch b", "success": False})],
        refusals=[(0.45, "end effector below the table floor")],
        plan="touch red -> touch blue",
    )
    out = side_by_side(demo, robot, times, fps=10.0, demo_fps=5.0, t0=0.0, overlay=ov)
    right = [f[:, PANEL_PX:].astype(int) for f in out]
    box = right[0][PANEL_PX // 2 - 11, PANEL_PX // 2 - 5 : PANEL_PX // 2 + 5]  # the object's red box edge
    assert (box[:, 0] > 180).all() and (box[:, 1] < 80).all(), box
    banner = lambda f: (f[30:50, :, 0] > 150).mean() > 0.5 and (f[30:50, :, 1] < 80).mean() > 0.3  # noqa: E731
    assert banner(right[5]) and not banner(right[3])  # the refusal at 0.45 s shows for a second after it


def test_the_video_is_h264_that_other_decoders_read(tmp_path):
    """Written by imageio-ffmpeg's ffmpeg; read back by PyAV (libav) and by OpenCV's own FFmpeg build."""
    import av
    import cv2

    frames = [np.full((PANEL_PX, 2 * PANEL_PX, 3), (10 * i, 100, 200 - 10 * i), np.uint8) for i in range(12)]
    path = tmp_path / "v.mp4"
    write_mp4(path, frames, fps=10.0)
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        assert stream.codec_context.name == "h264" and stream.codec_context.pix_fmt == "yuv420p"
        decoded = [f.to_ndarray(format="rgb24") for f in container.decode(stream)]
    assert len(decoded) == 12 and decoded[0].shape == (PANEL_PX, 2 * PANEL_PX, 3)
    assert np.abs(decoded[5].astype(int) - frames[5]).mean() < 6  # the colours survive the encoding
    cap = cv2.VideoCapture(str(path))
    n = 0
    while True:
        ok, bgr = cap.read()
        if not ok:
            break
        n += 1
        assert bgr.shape == (PANEL_PX, 2 * PANEL_PX, 3)
    cap.release()
    assert n == 12


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="task"):
        OneShotConfig(task="nope")
    with pytest.raises(ValueError, match="demo_embodiment"):
        OneShotConfig(demo_embodiment="octopus")
    with pytest.raises(ValueError, match="video"):
        OneShotConfig(video="/nonexistent.mp4")


def test_summary_helpers_and_the_predicate_state():
    from sim_bridge.tasks import SuccessTracker, get_task
    from vivla_ros.oneshot import first_chunk_delay, stage_reached

    assert first_chunk_delay([0.5, 2.25, 3.0], 2.0) == 0.25 and first_chunk_delay([0.5], 2.0) is None
    assert stage_reached({}) == {"stage": None, "steps": None, "done": [], "waiting_for": None, "success": None}
    task = get_task("touch_green_then_red")
    tr = SuccessTracker(task)
    st = tr.state()
    assert st["stage"] == 0 and st["steps"] == len(task.steps) and st["done"] == [] and not st["success"]
    assert "green" in st["waiting_for"], st
    tr.stage = 1
    st = stage_reached(tr.state())
    assert st["done"] and "green" in st["done"][0] and "red" in st["waiting_for"], st
    tr.stage = len(task.steps)
    assert tr.state()["success"] and tr.state()["waiting_for"] is None
