"""The MuJoCo simulated Franka without ROS: control, libfranka-style checks, tasks, scenes, rendering."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from sim_bridge.robots import package_dirs, urdf_path
from sim_bridge.scene import SceneConfig, build_scene
from sim_bridge.sim import FrankaSim, SimConfig
from sim_bridge.tasks import PLACE_X, PLACE_Y, SCENE, TASKS, Touch, feasible, get_task, sample_layout, task_names
from vivla_ros import constants as C

Q_HOME = np.array(C.Q_HOME)


def min_jerk(q0, q1, n_steps):
    """Positions and velocities of a min-jerk move from q0 to q1 in n_steps 1 ms cycles."""
    T = n_steps * C.CONTROL_PERIOD_S
    for k in range(1, n_steps + 1):
        s = k / n_steps
        p = 10 * s**3 - 15 * s**4 + 6 * s**5
        v = (30 * s**2 - 60 * s**3 + 30 * s**4) / T
        yield q0 + (q1 - q0) * p, (q1 - q0) * v


@pytest.fixture(scope="module")
def sim():
    s = FrankaSim("touch_red", seed=0)
    yield s
    s.close()


# ------------------------------------------------------------------------------ robot description
def test_urdf_limits_match_pinocchio_and_constants():
    import pinocchio as pin

    model = pin.buildModelFromUrdf(str(urdf_path("panda")))
    scene = build_scene("touch_red", 0)
    m = scene.model
    for i, name in enumerate(C.ARM_JOINTS):
        jid = model.getJointId(name)
        idx = model.joints[jid].idx_q
        lo, hi = model.lowerPositionLimit[idx], model.upperPositionLimit[idx]
        assert lo == pytest.approx(C.Q_MIN[i], abs=1e-4) and hi == pytest.approx(C.Q_MAX[i], abs=1e-4), name
        mj_range = m.joint(name).range
        assert mj_range[0] == pytest.approx(lo, abs=1e-9) and mj_range[1] == pytest.approx(hi, abs=1e-9), name
        assert model.velocityLimit[model.joints[jid].idx_v] == pytest.approx(C.DQ_MAX[i], abs=1e-3), name
    assert package_dirs() and urdf_path("panda").is_file()


def test_scene_has_joints_cameras_and_1ms_step():
    scene = build_scene("push_red_to_green", 3)
    m = scene.model
    assert m.opt.timestep == pytest.approx(C.SIM_TIMESTEP_S)
    assert scene.joint_names == C.ALL_JOINTS
    cams = {m.camera(i).name for i in range(m.ncam)}
    assert {"agentview", "wrist"} <= cams
    assert {"red_cube", "green_target"} <= {m.body(i).name for i in range(m.nbody)}


# ------------------------------------------------------------------------------ control
def test_holds_home_under_gravity(sim):
    sim.reset("touch_red", 0)
    sim.step(500)
    st = sim.state()
    assert sim.error is None
    assert np.abs(st.q[:7] - Q_HOME).max() < 1e-3
    assert st.gripper_width == pytest.approx(C.GRIPPER_WIDTH_MAX, abs=1e-3)
    assert np.all(np.abs(st.effort[:7]) <= np.array(C.TAU_MAX) + 1e-9)


def test_joint_command_moves_joints_toward_it(sim):
    sim.reset("touch_red", 0)
    goal = Q_HOME + np.array([0.4, 0.2, -0.3, 0.3, 0.2, -0.2, 0.5])
    for q, dq in min_jerk(Q_HOME, goal, 1500):
        sim.set_command(q, dq)
        sim.step()
    sim.step(300)
    st = sim.state()
    assert sim.error is None, sim.error
    assert np.abs(st.q[:7] - goal).max() < 5e-3
    assert np.abs(st.dq[:7]).max() < 0.05


def test_gripper_follows_width_command(sim):
    sim.reset("touch_red", 0)
    sim.set_gripper(0.02)
    sim.step(1000)
    assert sim.gripper_width() == pytest.approx(0.02, abs=2e-3)
    sim.set_gripper(5.0)  # clipped to the max
    sim.step(1000)
    assert sim.gripper_width() == pytest.approx(C.GRIPPER_WIDTH_MAX, abs=2e-3)
    with pytest.raises(ValueError):
        sim.set_gripper(float("nan"))


def test_jump_command_triggers_error_and_arm_holds_until_reset(sim):
    sim.reset("touch_red", 0)
    goal = Q_HOME + 0.2
    traj = list(min_jerk(Q_HOME, goal, 400))
    for q, dq in traj[:200]:
        sim.set_command(q, dq)
        sim.step()
    assert sim.error is None
    sim.set_command(traj[200][0] + np.array([0.05, 0, 0, 0, 0, 0, 0]), traj[200][1])  # a 50 mrad jump in 1 ms
    sim.step()
    assert sim.error is not None and "joint_motion_generator" in sim.error
    q_err = sim.state().q[:7].copy()
    for q, dq in traj[201:]:  # ignored while in error
        sim.set_command(q, dq)
        sim.step()
    sim.step(500)
    st = sim.state()
    assert sim.error is not None
    assert np.abs(st.q[:7] - q_err).max() < 0.02 and np.abs(st.dq[:7]).max() < 0.05
    sim.clear_error()
    assert sim.error is None
    sim.reset()
    assert sim.error is None and np.allclose(sim.state().q[:7], Q_HOME)


@pytest.mark.parametrize(
    "kind, q_offset, expect",
    [
        ("position", np.array([0, 0, 0, 3.5, 0, 0, 0]), "position_limits_violation"),
        ("start", np.array([0.3, 0, 0, 0, 0, 0, 0]), "start_pose_invalid"),
    ],
)
def test_invalid_commands_are_reflexes(sim, kind, q_offset, expect):
    sim.reset("touch_red", 0)
    sim.set_command(Q_HOME + q_offset)
    sim.step()
    assert sim.error is not None and expect in sim.error, (kind, sim.error)


def test_velocity_command_above_limit_and_acceleration_step_trip(sim):
    sim.reset("touch_red", 0)
    sim.set_command(Q_HOME, np.array([3.0, 0, 0, 0, 0, 0, 0]))
    sim.step()
    assert sim.error and "velocity_limits_violation" in sim.error
    sim.reset()
    # constant velocity from rest without ramping up: an acceleration (velocity) discontinuity
    for k in range(1, 5):
        sim.set_command(Q_HOME + np.array([0.5e-3 * k, 0, 0, 0, 0, 0, 0]))
        sim.step()
    assert sim.error and "discontinuity" in sim.error


def test_held_commands_and_jitter_do_not_flag(sim):
    """Zero-order hold: a smooth stream fed irregularly (0..3 steps between commands) is fine."""
    sim.reset("touch_red", 0)
    rng = np.random.default_rng(0)
    for q, dq in min_jerk(Q_HOME, Q_HOME + 0.3, 800):
        sim.set_command(q, dq)
        sim.step(int(rng.integers(0, 4)))
    sim.step(400 + sim.queued_commands)
    assert sim.error is None, sim.error
    assert np.abs(sim.state().q[:7] - (Q_HOME + 0.3)).max() < 0.01


def test_malformed_commands_raise_and_do_not_reach_the_arm(sim):
    sim.reset("touch_red", 0)
    for bad in (np.full(7, np.nan), np.zeros(6)):
        with pytest.raises(ValueError):
            sim.set_command(bad)
    assert sim.queued_commands == 0 and sim.error is None


def test_determinism_for_a_seed():
    def run(seed):
        s = FrankaSim("push_red_to_green", seed)
        for q, dq in min_jerk(Q_HOME, Q_HOME + np.array([0.3, 0.3, 0, -0.3, 0, 0.3, 0]), 600):
            s.set_command(q, dq)
            s.step()
        s.set_gripper(0.0)
        s.step(200)
        out = s.data.qpos.copy()
        s.close()
        return out

    a, b, c = run(5), run(5), run(6)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


@pytest.mark.parametrize("trip", ["none", "position", "velocity", "jerk"])
def test_the_1khz_fast_check_matches_the_checks_one_by_one(trip):
    """``step``'s fast path (every limit at once, on views) and the one-by-one checks it stands in for give the
    same arm, the same error and the same stream state, bit for bit, on a stream that trips each check."""
    rng = np.random.default_rng(3)
    traj = list(min_jerk(Q_HOME, Q_HOME + np.array([0.3, -0.2, 0.1, -0.3, 0.2, 0.3, -0.1]), 1200))
    bad = {
        "none": None,
        "position": (np.array([0, 0, 0, 3.5, 0, 0, 0]), np.zeros(7)),
        "velocity": (np.zeros(7), np.array([0, 3.0, 0, 0, 0, 0, 0])),
        "jerk": (np.array([0, 0, 0, 0, 2e-4, 0, 0]), np.zeros(7)),
    }[trip]

    def run(fast: bool):
        s = FrankaSim("touch_red", seed=0)
        if not fast:
            s._within_limits = lambda q, dq: False  # the reference: each check in turn, as before the fast path
        for k, (q, dq) in enumerate(traj):
            if bad is not None and k == 600:
                q, dq = q + bad[0], dq + bad[1]
            s.set_command(q, dq)
            s.step(int(rng.integers(0, 4)))  # irregular: the queue fills and drains, and holds in between
        s.set_gripper(0.01)
        s.step(300 + s.queued_commands)
        out = (s.data.qpos.copy(), s.data.qvel.copy(), s.state().effort.copy(), s.error, s._prev_q.copy())
        s.close()
        return out

    state = rng.bit_generator.state
    fast = run(True)
    rng.bit_generator.state = state
    slow = run(False)
    for a, b in zip(fast[:3] + fast[4:], slow[:3] + slow[4:]):
        assert np.array_equal(a, b)
    assert fast[3] == slow[3]
    assert (fast[3] is None) == (trip == "none"), fast[3]


# ------------------------------------------------------------------------------ tasks and layouts
def test_suite_shape():
    assert len(TASKS) >= 10
    assert len(task_names("unseen")) >= 2 and len(task_names("seen")) >= 8
    families = {t.family for t in TASKS.values()}
    assert {"touch", "push", "pick_place"} <= families
    with pytest.raises(ValueError, match="unknown task"):
        get_task("nope")


@pytest.mark.parametrize("name", sorted(TASKS))
def test_layouts_seeded_in_reach_and_separated(name):
    a, b, c = sample_layout(name, 1), sample_layout(name, 1), sample_layout(name, 2)
    assert a == b and a != c
    xy = np.array([o.position[:2] for o in a.objects])
    assert np.all((xy[:, 0] >= PLACE_X[0]) & (xy[:, 0] <= PLACE_X[1]))
    assert np.all((xy[:, 1] >= PLACE_Y[0]) & (xy[:, 1] <= PLACE_Y[1]))
    d = np.linalg.norm(xy[:, None] - xy[None], axis=-1)
    r = np.array([o.spec.footprint_radius for o in a.objects])
    off = ~np.eye(len(xy), dtype=bool)
    assert np.all(d[off] >= (r[:, None] + r[None] + SCENE.gap)[off] - 1e-9)
    task = get_task(name)
    for o in task.objects:  # the task's parts are in the scene, as specified
        assert a.get(o.name).spec == o and a.get(o.name).colour == o.colour
    solids = [o.colour for o in a.objects if o.spec.kind == "object"]
    targets = [o.colour for o in a.objects if o.spec.kind == "target"]
    assert 4 <= len(solids) <= 5 and len(set(solids)) == len(solids)
    assert 1 <= len(targets) <= 2 and len(set(targets)) == len(targets)
    assert feasible(task, a.objects)


def test_reset_restores_layout_for_a_seed(sim):
    sim.reset("touch_red", 4)
    start = {k: v[0].copy() for k, v in sim.state().objects.items()}
    sim.data.qpos[sim._obj_qpos["red_cube"]] += 0.05  # disturb an object, move the arm
    for q, dq in min_jerk(Q_HOME, Q_HOME + 0.2, 300):
        sim.set_command(q, dq)
        sim.step()
    sim.reset("touch_red", 4)
    again = {k: v[0] for k, v in sim.state().objects.items()}
    assert all(np.allclose(start[k], again[k]) for k in start)
    assert np.allclose(sim.state().q[:7], Q_HOME)
    layout = sample_layout("touch_red", 4)
    assert np.allclose(again["red_cube"], layout.get("red_cube").position, atol=1e-6)


def _put_object_at_tcp(sim, name):
    """Teleport the object between the fingers and narrow them onto it: a real contact with the robot."""
    import mujoco

    sim.set_gripper(0.03)
    sim.data.qpos[sim._finger_qpos] = 0.015
    mujoco.mj_forward(sim.model, sim.data)
    adr = sim._obj_qpos[name]
    sim.data.qpos[adr : adr + 3] = sim.tcp_position()
    sim.data.qvel[:] = 0.0
    mujoco.mj_forward(sim.model, sim.data)
    assert sim.robot_touches(name)


def test_touch_sequence_tracker_follows_order():
    s = FrankaSim("touch_red_then_blue", 0)
    assert isinstance(s.task.steps[0], Touch)
    _put_object_at_tcp(s, "blue_cube")  # wrong order first: blue, then red
    s.step(20)
    assert not s.task_success() and s.tracker.stage == 0
    s.reset()
    _put_object_at_tcp(s, "red_cube")
    s.step(20)
    assert s.tracker.stage == 1 and not s.task_success()
    s.reset(seed=0)
    s.tracker.stage = 1  # red already touched
    _put_object_at_tcp(s, "blue_cube")
    s.step(20)
    assert s.task_success()
    s.close()


def test_push_predicate_on_real_state():
    s = FrankaSim("push_red_to_green", 2)
    assert not s.task_success()
    adr = s._obj_qpos["red_cube"]
    goal = s.object_position("green_target")
    s.data.qpos[adr : adr + 2] = goal[:2]
    s.step(50)
    assert s.task_success()
    s.close()


# ------------------------------------------------------------------------------ rendering
def test_render_and_segmentation(sim):
    sim.reset("touch_red", 0)
    for cam in ("agentview", "wrist"):
        img = sim.render(cam, 64, 48)
        assert img.shape == (48, 64, 3) and img.dtype == np.uint8 and img.std() > 1.0
    seg, labels = sim.render_segmentation("agentview", 64, 64)
    assert seg.shape == (64, 64) and labels[:3] == ("background", "table", "robot")
    present = {labels[i] for i in np.unique(seg)}
    assert {"table", "robot", "red_cube"} <= present
    with pytest.raises(ValueError):
        sim.render("nope")


@pytest.mark.parametrize("embodiment", ["ur5", "allegro_hand"])
def test_other_embodiments_compile_render_and_move(embodiment):
    s = FrankaSim("touch_red", 0, SimConfig(scene=SceneConfig(embodiment=embodiment)))
    img0 = s.render("agentview", 64, 64)
    assert img0.shape == (64, 64, 3) and img0.std() > 1.0
    if embodiment == "ur5":
        target = np.array([0.3, -1.0, 1.0, -1.5, -1.5, 0.3])  # arm up, clear of the table
    else:
        lo, hi = s.model.jnt_range[[s.model.joint(n).id for n in s.joint_names]].T
        target = lo + 0.4 * (hi - lo)
    s.set_joint_targets(target)
    s.step(1500)
    assert np.abs(s.state().q - target).max() < 0.05
    if embodiment == "allegro_hand":
        s.set_mocap_pose([0.5, 0.1, 0.2])
        s.step(5)
        assert np.allclose(s.data.xpos[min(s.scene.robot_body_ids)], [0.5, 0.1, 0.2], atol=1e-6)
    with pytest.raises(RuntimeError):
        s.set_command(np.zeros(7))
    s.close()


def test_a_start_pose_set_before_the_first_step_restarts_the_success_tracker():
    """A UR5 reset lies in its zero configuration, across the table: in this layout it touches the red cube there.
    The expert then sets its home pose; that touch must not count as the first step of the episode."""
    from sim_bridge.tasks import get_task

    spec = get_task("touch_red_then_green")
    s = FrankaSim(spec, 1003, SimConfig(scene=SceneConfig(embodiment="ur5")))
    try:
        s.reset(spec, 1003)
        zero_pose_touch = s.robot_touches("red_cube")
        s.set_joint_positions([0.0, -1.57, 1.57, -1.57, -1.57, 0.0])  # the UR5 expert's home
        assert not s.robot_touches("red_cube") and s.tracker.stage == 0, (zero_pose_touch, s.tracker.state())
        s.step(20)
        s.set_joint_positions([0.0, -1.57, 1.57, -1.57, -1.57, 0.0])  # mid-episode: the tracker keeps its state
        assert s.tracker.stage == 0
    finally:
        s.close()


def test_core_imports_neither_torch_nor_rclpy():
    code = (
        "import sys, sim_bridge.sim, sim_bridge.scene, sim_bridge.tasks, sim_bridge.robots, sim_bridge.scripted; "
        "bad = [m for m in ('torch', 'rclpy') if m in sys.modules]; print(bad); sys.exit(1 if bad else 0)"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr


@pytest.mark.parametrize("resume", ["continue", "restart_from_rest", "jump"])
def test_after_a_stall_stream_may_continue_or_restart_from_rest(sim, resume):
    """A controller stalled for 40 ms either resumes its stream or restarts from rest at the measured pose."""
    sim.reset("touch_red", 0)
    traj = list(min_jerk(Q_HOME, Q_HOME + 0.3, 800))
    for q, dq in traj[:400]:  # mid-motion, ~0.56 rad/s
        sim.set_command(q, dq)
        sim.step()
    sim.step(40)  # the stream stalls: zero-order hold
    assert sim.error is None
    if resume == "continue":
        rest = traj[400:]
    elif resume == "restart_from_rest":
        q_meas = sim.state().q[:7]
        rest = list(min_jerk(q_meas, Q_HOME + 0.3, 600))
    else:
        rest = [(traj[400][0] + 0.05, traj[400][1])]
    for q, dq in rest:
        sim.set_command(q, dq)
        sim.step()
    if resume == "jump":
        assert sim.error is not None and "joint_motion_generator" in sim.error
    else:
        assert sim.error is None, sim.error
