"""Learned perception (models.perception): geometry, the segmenter's training and checkpoint round trip, tokens in
the right frame on a scene of known geometry, the flow's structure from a video and from an mp4 re-encoded by
ffmpeg, and the ingest stage's refusal of a video without an effector."""

from __future__ import annotations

import itertools
import subprocess

import numpy as np
import pytest

SHIPPED = "models/checkpoints/segmenter"


# ------------------------------------------------------------------------------------------ geometry
def test_camera_project_backproject_round_trip():
    from models.perception.camera import PinholeCamera, matrix_to_quat, mujoco_camera_pose, pose_to_matrix

    rng = np.random.default_rng(0)
    R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    R *= np.sign(np.linalg.det(R))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [0.9, 0.1, 0.7]
    cam = PinholeCamera.from_fovy(42.0, 128, 96, T)
    uv = rng.uniform([0, 0], [127, 95], size=(50, 2))
    depth = rng.uniform(0.3, 2.0, size=50)
    p = cam.backproject_depth(uv, depth)
    np.testing.assert_allclose(cam.project(p), uv, atol=1e-9)
    hit = cam.intersect_plane_z(uv, 0.0)
    ok = np.isfinite(hit[:, 0])
    np.testing.assert_allclose(hit[ok, 2], 0.0, atol=1e-9)
    np.testing.assert_allclose(cam.project(hit[ok]), uv[ok], atol=1e-6)
    # resizing keeps the rays: a pixel's ray at 128 px is the ray of the same image point at 256 px
    big = cam.resized(256, 192)
    np.testing.assert_allclose(big.ray((uv + 0.5) * 2 - 0.5), cam.ray(uv), atol=1e-9)
    np.testing.assert_allclose(pose_to_matrix(T[:3, 3], matrix_to_quat(R)), T, atol=1e-9)
    # MuJoCo's camera frame (-z forward, y up) -> the optical frame (z forward, y down)
    Tm = mujoco_camera_pose([0, 0, 1], np.eye(3))
    np.testing.assert_allclose(Tm[:3, 2], [0, 0, -1])
    np.testing.assert_allclose(Tm[:3, 1], [0, -1, 0])


_SPHERE_MJCF = """
<mujoco>
  <visual><global offwidth="256" offheight="256"/></visual>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1" directional="true"/>
    <camera name="cam" pos="0.9 0.2 0.7" xyaxes="-0.2 0.98 0 -0.6 -0.12 0.79"/>
    <geom name="ball" type="sphere" size="0.03" pos="0.42 -0.08 0.03" rgba="1 0 0 1"/>
    <geom name="floor" type="plane" size="2 2 0.1" rgba="0.3 0.3 0.3 1"/>
  </worldbody>
</mujoco>
"""


def test_mujoco_camera_model_matches_the_render():
    """A tiny inline MJCF: the projected centre of a sphere is the centroid of its silhouette, and the depth
    image back-projected at the sphere's front point lands on its surface."""
    import mujoco

    from models.perception.camera import PinholeCamera, mujoco_camera_pose

    m = mujoco.MjModel.from_xml_string(_SPHERE_MJCF)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    S = 128
    r = mujoco.Renderer(m, S, S)
    try:
        r.update_scene(d, camera="cam")
        r.enable_segmentation_rendering()
        r.update_scene(d, camera="cam")
        seg = r.render().copy()
        r.disable_segmentation_rendering()
        r.enable_depth_rendering()
        r.update_scene(d, camera="cam")
        depth = r.render().copy()
    finally:
        r.close()
    cam = PinholeCamera.from_fovy(float(m.cam_fovy[0]), S, S, mujoco_camera_pose(d.cam_xpos[0], d.cam_xmat[0]))
    centre = np.array([0.42, -0.08, 0.03])
    ball = (seg[..., 0] == mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "ball")) & (
        seg[..., 1] == mujoco.mjtObj.mjOBJ_GEOM
    )
    ys, xs = np.nonzero(ball)
    uv = cam.project(centre)
    assert np.hypot(xs.mean() - uv[0], ys.mean() - uv[1]) < 0.6, (xs.mean(), ys.mean(), uv)
    u, v = int(round(uv[0])), int(round(uv[1]))
    p = cam.backproject_depth(np.array([u, v], float), depth[v, u])
    assert abs(np.linalg.norm(p - centre) - 0.03) < 0.004


def test_hungarian_matches_brute_force():
    from models.perception.hungarian import linear_sum_assignment

    rng = np.random.default_rng(1)
    for _ in range(200):
        n, m = (int(x) for x in rng.integers(1, 6, 2))
        c = rng.normal(size=(n, m))
        if rng.uniform() < 0.3:
            c[rng.uniform(size=c.shape) < 0.3] = np.inf
        r, cc = linear_sum_assignment(c)
        k = min(n, m)
        assert len(r) == k and len(set(r)) == k and len(set(cc)) == k
        best = min(
            sum(c[i, j] for i, j in (zip(range(k), perm) if n <= m else zip(perm, range(k))))
            for perm in itertools.permutations(range(max(n, m)), k)
        )
        got = c[r, cc].sum()
        assert (np.isinf(best) and np.isinf(got)) or abs(got - best) < 1e-9


# ------------------------------------------------------------------------------------------ training
def test_mask_colour_on_a_crop_equals_the_whole_image_erosion():
    """``_lab_pixels`` erodes on the mask's bounding box; it must give what the erosion of the whole image gives,
    also for masks on the image's edges and corners and for tiny ones."""
    import cv2

    from models.perception.tokens import _lab_pixels

    rng = np.random.default_rng(3)
    rgb = rng.integers(0, 256, (64, 64, 3), dtype=np.uint8)
    for k in range(60):
        m = np.zeros((64, 64), np.uint8)
        cy, cx = rng.choice([0, 1, 20, 62, 63]), rng.choice([0, 2, 31, 63])
        r = int(rng.integers(0, 7))
        cv2.circle(m, (int(cx), int(cy)), r, 1, -1)
        if k % 3 == 0:
            m[rng.integers(0, 64, 5), rng.integers(0, 64, 5)] = 1  # stray pixels
        ys, xs = np.nonzero(m)
        ref = m.astype(bool)
        if ref.sum() > 8:
            er = cv2.erode(m, np.ones((3, 3), np.uint8)).astype(bool)
            if er.sum() >= 3:
                ref = er
        mean = rgb[ref].reshape(-1, 3).astype(np.float32).mean(0) / 255.0
        want = cv2.cvtColor(mean.reshape(1, 1, 3), cv2.COLOR_RGB2LAB).reshape(3)
        assert np.array_equal(_lab_pixels(rgb, ys, xs), want), (k, cy, cx, r)


def test_segmenter_trains_a_few_steps_and_round_trips(tmp_path):
    """Render tiny labelled data in sim (all three embodiments), train a few steps: the loss falls; the
    checkpoint (safetensors + JSON) loads back to identical outputs."""
    import torch

    from models.checkpoint import save_checkpoint
    from models.perception.config import SegmenterConfig, SegmenterTrainConfig
    from models.perception.tokens import Perception
    from models.perception.train import make_batch, train_segmenter
    from vivla_ros.perception_data import EMBODIMENTS, Stills, render_stills

    st = Stills.concat([render_stills(e, [11], per_scene=3, size=64) for e in EMBODIMENTS])
    assert len(st) >= 6 and set(np.unique(st.labels)) == {0, 1, 2, 3}
    assert np.isfinite(st.points[:, 1, :, 0]).any() and np.isfinite(st.points[:, 0, 0, 0]).any()
    path = tmp_path / "stills.npz"
    st.save(path)
    back = Stills.load(path)
    assert np.array_equal(back.rgb, st.rgb) and np.array_equal(back.points, st.points, equal_nan=True)
    cfg = SegmenterConfig(image_size=64, base_channels=8)
    tcfg = SegmenterTrainConfig(steps=30, batch_size=6, warmup_steps=2, lr=5e-3, p_hue=0.0, p_flip=0.0)
    model, hist = train_segmenter(st, st, cfg, tcfg, eval_every=1000)
    assert hist["steps_done"] == 30
    assert np.mean(hist["loss"][-5:]) < 0.7 * np.mean(hist["loss"][:5]), hist["loss"]
    save_checkpoint(tmp_path / "seg", model.state_dict(), cfg.to_dict(), {"kind": "segmenter"})
    p = Perception.load(tmp_path / "seg")
    x = st.rgb[:3]
    a, b = model.predict(x), p.model.predict(x)
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    xb, lab, hm = make_batch(st, np.arange(2), cfg, tcfg, np.random.default_rng(0), augment=False)
    assert xb.shape == (2, 3, 64, 64) and lab.shape == (2, 64, 64) and hm.shape == (2, 4, 32, 32)
    assert float(hm.max()) == 1.0


def test_segmenter_config_refuses_bad_values():
    from models.perception.config import FlowConfig, SegmenterConfig, SegmenterTrainConfig, TokenConfig

    with pytest.raises(ValueError, match="image_size"):
        SegmenterConfig(image_size=100)
    with pytest.raises(ValueError, match="class_weights"):
        SegmenterTrainConfig(class_weights=(1.0, 1.0))
    with pytest.raises(ValueError, match="touch_threshold"):
        TokenConfig(touch_threshold=1.5)
    with pytest.raises(ValueError, match="contact_hold"):
        FlowConfig(contact_hold=0)


# ------------------------------------------------------------------------------------------ tokens and flow
@pytest.fixture(scope="module")
def perception():
    from models.perception.tokens import Perception

    return Perception.load(SHIPPED)


def _sim_frame(task: str, seed: int, embodiment: str = "panda"):
    from sim_bridge.scene import SceneConfig
    from sim_bridge.sim import FrankaSim, SimConfig
    from models.perception.camera import PinholeCamera

    sim = FrankaSim(task, seed, SimConfig(scene=SceneConfig(embodiment=embodiment)))
    try:
        rgb, depth = sim.render("agentview", 128, 128), sim.render_depth("agentview", 128, 128)
        cam = PinholeCamera.from_fovy(sim.camera_fovy("agentview"), 128, 128, sim.camera_pose("agentview"))
        truth = {o.spec.name: (np.asarray(sim.object_position(o.spec.name)), o.spec.kind) for o in sim.layout.objects}
    finally:
        sim.close()
    return rgb, depth, cam, truth


def test_tokens_come_out_in_the_base_frame(perception):
    """Every object of a sim scene (known geometry) gets one token whose 3D position lies within 2 cm of the
    object's true centre in panda_link0, from depth and from RGB alone (the table plane); solid vs flat is right."""
    rgb, depth, cam, truth = _sim_frame("touch_red", 1_000_000_007)
    for d in (depth, None):
        ft = perception.tokens(rgb, d, cam)
        assert len(ft.objects) == len(truth), ([o.uv for o in ft.objects], list(truth))
        for name, (p, kind) in truth.items():
            dist = [np.linalg.norm(o.p - p) for o in ft.objects]
            o = ft.objects[int(np.argmin(dist))]
            assert min(dist) < 0.02, (name, min(dist), "depth" if d is not None else "rgb")
            assert o.solid == (kind == "object"), name
    assert ft.effector is not None and ft.effector.area > 0
    # without calibration: 2D tokens only
    ft2 = perception.tokens(rgb)
    assert all(o.p is None for o in ft2.objects) and len(ft2.objects) == len(truth)
    v = ft2.object_array()
    assert v.shape[1] == 14 and np.all((v[:, :2] >= 0) & (v[:, :2] <= 1))


@pytest.fixture(scope="module")
def touch2_video():
    from vivla_ros.bench.perception import record_video

    v = record_video("panda", "touch_red_then_blue", 1_000_000_011, camera_jitter=0.0, lighting_jitter=0.0)
    assert v["success"]
    return v


def test_bench_keyframe_recall_counts_what_the_camera_sees_and_all_onsets_beside(perception, touch2_video):
    """The bench scores both contact onsets of a touch-red-then-blue video. Marked as unseen in the truth around
    its onset (as when an arm hides what it pushes), the red onset leaves ``keyframe_recall`` and is counted in
    ``contact_events_hidden``; ``keyframe_recall_all`` still holds it. Both videos streamed as one run pool their
    onsets. ``--seed`` parses blocks and ranges."""
    import argparse
    import copy

    from vivla_ros.bench.perception import score
    from vivla_ros.seeds import parse_seeds

    res = one = score(perception, [touch2_video])
    assert res["contact_events"] == {"panda": 2} and res["contact_events_hidden"] == {"panda": 0}
    assert res["keyframe_recall"] == res["keyframe_recall_all"] == {"panda": 1.0}
    hid = copy.deepcopy(touch2_video)
    frames = hid["frames"]
    red = next(j for j, o in enumerate(frames[0]["objects"]) if o["name"].startswith("red"))
    f0 = next(f for f, fr in enumerate(frames) if fr["touch"][frames[0]["objects"][red]["name"]])
    for fr in frames[max(0, f0 - 3) : f0 + 4]:
        fr["objects"][red]["visible_px"] = 0
    res = score(perception, [hid])
    assert res["contact_events"] == {"panda": 2} and res["contact_events_hidden"] == {"panda": 1}
    assert res["keyframe_recall"] == {"panda": 1.0} and res["keyframe_recall_all"] == {"panda": 1.0}
    # the bench streams: a generator of videos is scored one at a time, pooled, with nothing carried between them
    pooled = score(perception, (v for v in (touch2_video, hid)))
    assert pooled["contact_events"] == {"panda": 4} and pooled["contact_events_hidden"] == {"panda": 1}
    lo, hi = sorted((one["association_accuracy"], res["association_accuracy"]))  # pooled: between the two
    assert pooled["keyframe_recall_all"] == {"panda": 1.0}
    assert lo - 1e-4 <= pooled["association_accuracy"] <= hi + 1e-4
    assert parse_seeds("0") == (0,) and parse_seeds("0,2") == (0, 2) and parse_seeds("1-3") == (1, 2, 3)
    for bad in ("x", "1,1", "-1", ""):
        with pytest.raises(argparse.ArgumentTypeError, match="--seed"):
            parse_seeds(bad)


def test_bench_perception_streams_its_videos_and_prints_every_key(tmp_path, capsys):
    """``vivla bench perception --json`` end to end on one video per embodiment: the issue's keys, the HSV
    baseline in the same run, the goals, and the overlay PNG; videos are scored as they are recorded."""
    import argparse
    import json

    from vivla_ros.bench import perception as bench

    p = argparse.ArgumentParser()
    bench.add_arguments(p)
    args = p.parse_args(["--json", "--episodes", "1", "--fps-frames", "5", "--overlay", str(tmp_path / "o.png")])
    assert bench.main(args) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["videos"] == 3 and res["frames"] > 30 and res["embodiments"] == ["allegro_hand", "panda", "ur5"]
    for key in ("fps_per_camera", "object_position_err_cm_p50", "association_accuracy", "keyframe_recall"):
        assert key in res and key in res["goals_met"] and key in res["hsv_baseline"]
    assert set(res["effector_tip_err_px_p50"]) == {"allegro_hand", "panda", "ur5"}
    assert res["fps_per_camera"] > 0 and 0 < res["wall_s"]["record"] < res["wall_s"]["total"]
    assert (tmp_path / "o.png").stat().st_size > 1000


def _contact_colours(flow) -> list[np.ndarray]:
    return [flow.tracks[t].lab for t in flow.contact_order()]


def test_flow_finds_the_demo_structure(perception, touch2_video):
    """touch red, then blue: two contact keyframes, on the red object first, then the blue one; the JSON form
    round-trips."""

    from models.perception.flow import SemanticFlow, build_flow

    frames = np.stack([f["rgb"] for f in touch2_video["frames"]])
    flow = build_flow(perception, frames, 10.0)
    order = _contact_colours(flow)
    assert len(order) == 2, flow.describe()
    hue = [np.degrees(np.arctan2(lab[2], lab[1])) % 360 for lab in order]
    assert hue[0] < 60 or hue[0] > 330, hue  # red first
    assert 200 < hue[1] < 330, hue  # then blue
    back = SemanticFlow.from_json(flow.to_json())
    assert back.contact_order() == flow.contact_order() and len(back.keyframes) == len(flow.keyframes)
    np.testing.assert_allclose(back.keyframes[1].objects, flow.keyframes[1].objects, atol=1e-4)
    arr = flow.arrays()
    assert arr["objects"].shape == (16, 8, 14) and arr["keyframe_mask"].sum() == min(16, len(flow.keyframes))


def test_reencoded_mp4_gives_the_same_task_structure(perception, touch2_video, tmp_path):
    """Frames -> mp4 (10 fps) -> re-encoded by the ffmpeg binary at 200x200 and 15 fps -> loaded like an
    operator's file: the same objects touched, in the same order."""
    import imageio.v2 as imageio
    import imageio_ffmpeg

    from vivla_ros.core.demo_processing import DemoConfig, load_video_file
    from vivla_ros.core.flow_stage import SemanticFlowStage
    from vivla_ros.core.demo_processing import resample_demo

    frames = np.stack([f["rgb"] for f in touch2_video["frames"]])
    src, dst = tmp_path / "demo.mp4", tmp_path / "reencoded.mp4"
    imageio.mimwrite(src, list(frames), fps=10, macro_block_size=1)
    subprocess.run(
        [
            imageio_ffmpeg.get_ffmpeg_exe(),
            "-y",
            "-loglevel",
            "error",
            "-i",
            str(src),
            "-vf",
            "scale=200:200",
            "-r",
            "15",
            "-c:v",
            "libx264",
            "-pix_fmt",
            "yuv420p",
            str(dst),
        ],
        check=True,
    )
    stage = SemanticFlowStage(SHIPPED)
    cfg = DemoConfig()
    flows = []
    for path in (src, dst):
        raw = load_video_file(path, cfg)
        fr, fps = resample_demo(raw, cfg)
        flows.append(stage(fr, fps)[0])
    a, b = (_contact_colours(f) for f in flows)
    assert len(a) == len(b) == 2, (flows[0].describe(), flows[1].describe())
    for x, y in zip(a, b):
        assert np.linalg.norm(x - y) < 12.0, (x, y)


def test_flow_stage_refuses_a_video_without_an_effector(perception):
    """The table and its objects, no robot in view: refused, and the reason says so."""
    import mujoco

    from sim_bridge.sim import FrankaSim
    from vivla_ros.core.demo_processing import DemoRefused
    from vivla_ros.core.flow_stage import SemanticFlowStage

    sim = FrankaSim("touch_red", 1_000_000_013)
    try:
        m = sim.model
        for b in range(m.nbody):  # hide the robot: every robot geom transparent
            if b in sim.scene.robot_body_ids:
                for g in range(m.body_geomadr[b], m.body_geomadr[b] + m.body_geomnum[b]):
                    m.geom_rgba[g, 3] = 0.0
        mujoco.mj_forward(m, sim.data)
        frames = np.stack([sim.render("agentview", 128, 128)] * 12)
    finally:
        sim.close()
    stage = SemanticFlowStage(SHIPPED)
    with pytest.raises(DemoRefused, match="no effector"):
        stage(frames, 10.0)
    with pytest.raises(DemoRefused, match="no object"):
        stage(_robot_without_objects(), 10.0)


def _robot_without_objects() -> np.ndarray:
    """A robot moving over a table with every object hidden: the effector is there, no object is."""
    from sim_bridge.sim import FrankaSim

    sim = FrankaSim("touch_red", 1_000_000_017)
    try:
        m = sim.model
        for o in sim.layout.objects:
            b = sim._obj_body[o.spec.name]
            m.geom_rgba[m.body_geomadr[b], 3] = 0.0
        frames = []
        for k in range(12):
            q = np.array(sim.state().q)
            q[0] += 0.02 * k
            sim.set_joint_positions(q)
            frames.append(sim.render("agentview", 128, 128))
    finally:
        sim.close()
    return np.stack(frames)


# ------------------------------------------------------------------------------------------ contact timing
def _synthetic_video(
    path: list[tuple[float, float]], obj_uv=(32, 32), touch_from: int | None = None, size: int = 64, obj_path=None
):
    """Tokens + images of a textured square effector (its tip at the centre) along ``path`` (top-left corners, px)
    over one solid object
    at ``obj_uv`` (or at ``obj_path[f]`` in frame f): the object is detected only while the effector does not cover
    its centre; its learned touch
    score is 0.9 from frame ``touch_from`` on (never, by default: a tool that hides what it touches)."""
    from models.perception.tokens import EffectorToken, FrameTokens, ObjectToken

    rng = np.random.default_rng(0)
    tex = rng.integers(0, 255, (12, 12), np.uint8)
    out = []
    for f, (x, y) in enumerate(path):
        img = np.full((size, size, 3), 128, np.uint8)
        xi, yi = int(round(x)), int(round(y))
        img[yi : yi + 12, xi : xi + 12] = tex[..., None]
        mask = np.zeros((size, size), bool)
        mask[yi : yi + 12, xi : xi + 12] = True
        eff = EffectorToken(np.array([x + 6, y + 6]) / (size - 1), 144 / size**2, 0.9, None, mask)
        objs = []
        if obj_path is not None:
            obj_uv = tuple(int(round(c)) for c in obj_path[f])
        if not mask[obj_uv[1], obj_uv[0]]:
            touch = 0.9 if touch_from is not None and f >= touch_from else 0.0
            objs.append(
                ObjectToken(
                    np.array(obj_uv, float) / (size - 1),
                    30 / size**2,
                    np.array([0.1, 0.1]),
                    np.array([50.0, 60.0, 40.0]),
                    True,
                    0.9,
                    touch=touch,
                )
            )
        out.append((FrameTokens(objs, eff, size), img))
    return out


def _flow(video, **cfg):
    from models.perception.config import FlowConfig
    from models.perception.flow import FlowBuilder

    b = FlowBuilder(10.0, FlowConfig(**cfg))
    for ft, img in video:
        b.add(ft, img)
    return b.finish()


def _glide(a, b, n):
    return [(a[0] + (b[0] - a[0]) * k / n, a[1] + (b[1] - a[1]) * k / n) for k in range(n)]


def test_an_object_hidden_under_a_resting_effector_is_touched():
    """The effector comes down on the object, rests on it for 10 frames (hiding it, with no learned touch score)
    and leaves: a touch event on that object inside the rest. Off (``occlusion_gap=0``), nothing is found."""
    path = _glide((4, 4), (26, 26), 8) + [(26, 26)] * 10 + _glide((26, 26), (4, 48), 8)
    video = _synthetic_video(path)
    flow = _flow(video)
    touches = [(f, t) for f, t, k in flow.events if k == "touch"]
    assert len(touches) == 1 and touches[0][1] == 0 and 8 <= touches[0][0] <= 17, flow.events
    assert not [e for e in _flow(video, occlusion_gap=0).events if e[2] == "touch"]


def test_an_effector_passing_over_an_object_does_not_touch_it():
    """The same object hidden for a few frames by an effector gliding over it without stopping: no touch."""
    video = _synthetic_video(_glide((4, 26), (50, 26), 24))
    flow = _flow(video)
    assert not [e for e in flow.events if e[2] == "touch"], flow.events


def test_a_grasp_onset_falls_inside_the_stop_not_where_the_touch_score_rises():
    """Open fingers reach around an object (the learned touch score rises at frame 6), stop over it for frames
    10-19, close and lift it (it moves with them from frame 20): the touch event is the middle of the stop
    (``onset_to_pause``); off, it is the score's onset. A plain touch (same motion, the object stays where it is)
    keeps the score's onset (``onset_to_pause_carried_only``)."""
    from models.perception.flow import _settle

    path = _glide((4, 40), (40, 40), 10) + [(40, 40)] * 10 + _glide((40, 40), (40, 4), 8)
    carried = [(20, 20)] * 20 + [(20, 20 - (40 - y)) for _, y in path[20:]]
    video = _synthetic_video(path, obj_uv=(20, 20), touch_from=6, obj_path=carried)
    assert any(k == "moved" for _, _, k in _flow(video).events)  # the lift is seen
    on = [f for f, t, k in _flow(video).events if k == "touch"]
    assert len(on) == 1 and 12 <= on[0] <= 16, on
    assert [f for f, t, k in _flow(video, onset_to_pause=0).events if k == "touch"] == [6]
    touched = _synthetic_video(path, obj_uv=(20, 20), touch_from=6)
    assert [f for f, t, k in _flow(touched).events if k == "touch"] == [6]
    on = [f for f, t, k in _flow(touched, onset_to_pause_carried_only=False).events if k == "touch"]
    assert len(on) == 1 and 12 <= on[0] <= 16, on
    speed = np.r_[np.ones(4), np.zeros(5), np.ones(3)]
    held = np.ones(12, bool)
    assert _settle(2, held, speed, 0.5, 10) == 6  # still frames 4-8: their middle
    assert _settle(2, held, speed, 0.5, 1) == 2  # no stop within reach: the onset stays
    assert _settle(2, np.r_[np.ones(3, bool), np.zeros(9, bool)], speed, 0.5, 10) == 2  # the touch ended first


def test_an_object_that_moves_the_moment_a_resting_tool_does_was_touched_from_the_rest():
    """A tool comes to rest beside an object at frame 9 and pushes it from frame 15: the object moves with it from
    the first frame (it was resting against it), so the contact began at the rest (``rest_before_motion``);
    off, it is the motion onset. An object that starts moving only after the tool has moved for a while (it
    closed a gap first) keeps its motion onset."""
    from models.perception.flow import _rest_start

    path = _glide((4, 30), (20, 30), 8) + [(20, 30)] * 6 + _glide((20, 30), (44, 30), 12)
    pushed = [(33, 36)] * 14 + [(33 + x - 20, 36) for x, _ in path[14:]]
    video = _synthetic_video(path, obj_uv=(33, 36), obj_path=pushed)
    moved = [f for f, t, k in _flow(video).events if k == "moved"]
    assert moved and 8 <= moved[0] <= 10, moved  # the tool stops at frame 9
    off = [f for f, t, k in _flow(video, rest_before_motion=0).events if k == "moved"]
    assert off and off[0] >= 13, off
    speed = np.r_[np.ones(3), np.zeros(4), np.ones(5)]  # still at frames 3-6
    near, far = np.full(12, 0.05), np.full(12, 0.5)
    assert _rest_start(7, speed, near, 0.5, 8, 0.12) == 3  # moves as the rest ends: from the rest
    assert _rest_start(9, speed, near, 0.5, 8, 0.12) == 9  # the tool moved for two frames first: a gap closed
    assert _rest_start(7, speed, far, 0.5, 8, 0.12) == 7  # the tool rested far from it
    assert _rest_start(7, speed, near, 0.5, 2, 0.12) == 7  # the rest began too long before


def test_a_push_the_effector_hides_is_one_track_and_dated_where_the_tip_met_it():
    """The effector comes over an object (hiding it from frame 5), pushes it 20 px while covering it and lifts
    away: the object shows again farther than ``max_jump`` from where it was last seen. It stays one track
    (``reacquire_jump``), whose motion onset is dated inside the hidden spell, where the tip came closest to the
    object's last-seen spot (``hidden_motion_onset``). Off, the track kept is the
    object as it shows again, and no push is found."""
    from models.perception.flow import _hidden_onset

    path = _glide((2, 24), (14, 24), 6) + _glide((14, 24), (34, 24), 10) + _glide((34, 24), (34, 2), 8) + [(34, 2)] * 6
    pushed = [(20, 30)] * 6 + [(max(20, round(x) + 6), 30) for x, _ in path[6:16]] + [(40, 30)] * 14
    video = _synthetic_video(path, obj_uv=(20, 30), obj_path=pushed)
    hidden = [f for f, (ft, _) in enumerate(video) if not ft.objects]
    assert hidden and hidden[0] >= 3 and len(hidden) >= 8, hidden  # the push happens out of view
    flow = _flow(video)
    assert len(flow.tracks) == 1, flow.tracks
    moved = [f for f, t, k in flow.events if k == "moved"]
    assert moved and hidden[0] <= moved[0] <= hidden[0] + 3, (moved, hidden)
    off = _flow(video, reacquire_jump=0.0, hidden_motion_onset=0)
    assert not [e for e in off.events if e[2] == "moved"], off.events
    assert all(t.first_frame > hidden[0] for t in off.tracks)  # only the object as it shows again is kept
    track = np.array([[0.1, 0.1]] * 3 + [[np.nan, np.nan]] * 5 + [[0.4, 0.1]] * 2)
    tip = np.array([[0.0, 0.1]] * 3 + [[0.05, 0.1], [0.1, 0.1], [0.2, 0.1], [0.3, 0.1], [0.4, 0.1]] + [[0.4, 0.3]] * 2)
    assert _hidden_onset(8, track, tip, 4) == 4  # closest to the last-seen spot (0.1, 0.1) at frame 4
    assert _hidden_onset(8, track, tip, 6) is None  # unseen for 5 frames only
    assert _hidden_onset(8, track, tip, 0) is None  # off
    assert _hidden_onset(5, track, tip, 4) is None  # the onset does not follow the spell
