"""Pinocchio kinematics of the Panda: IK reaches reachable poses, refuses unreachable ones, FK matches MuJoCo."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from vivla_ros import constants as C
from vivla_ros.core.kinematics import IKConfig, PandaKinematics


@pytest.fixture(scope="module")
def kin():
    return PandaKinematics()


def test_model_matches_constants(kin):
    assert kin.model.nq == 7 and kin.ee_frame == C.TCP_FRAME
    assert np.allclose(kin.q_min, C.Q_MIN) and np.allclose(kin.q_max, C.Q_MAX)


def test_ik_reaches_poses_of_random_in_limit_configurations(kin):
    rng = np.random.default_rng(7)
    for i in range(25):
        q_true = rng.uniform(kin.q_min + 0.05, kin.q_max - 0.05)
        target = kin.fk(q_true)
        seed = None if i % 2 else np.clip(q_true + rng.normal(0, 0.4, 7), kin.q_min, kin.q_max)
        res = kin.ik(target, seed)
        assert res.success, res.reason
        reached = kin.fk(res.q)
        assert np.linalg.norm(reached.translation - target.translation) < 1e-3
        assert np.linalg.norm(pin.log3(reached.rotation.T @ target.rotation)) < 0.01
        assert np.all(res.q >= kin.q_min) and np.all(res.q <= kin.q_max)


def test_ik_refuses_unreachable_poses_cleanly(kin):
    far = pin.SE3(np.eye(3), np.array([2.0, 0.0, 0.3]))  # 2 m away
    res = kin.ik(far, C.Q_HOME)
    assert not res.success and "unreachable" in res.reason and res.iterations == 0
    below = pin.SE3(np.eye(3), np.array([0.0, 0.0, -0.55]))  # inside the reach sphere, but through the base
    res = kin.ik(below, C.Q_HOME)
    assert not res.success and "did not converge" in res.reason and res.pos_error > 1e-3
    nan = pin.SE3(np.eye(3), np.array([np.nan, 0.0, 0.3]))
    assert "not finite" in kin.ik(nan).reason


def test_jacobian_matches_finite_differences(kin):
    q = np.array(C.Q_HOME) + 0.1
    J = kin.jacobian(q)  # [6, 7], LOCAL_WORLD_ALIGNED
    eps = 1e-6
    for j in range(7):
        dq = np.zeros(7)
        dq[j] = eps
        dp = (kin.position(q + dq) - kin.position(q - dq)) / (2 * eps)
        assert np.allclose(J[:3, j], dp, atol=1e-6)


def test_fk_matches_mujoco_for_the_same_urdf():
    mujoco = pytest.importorskip("mujoco")
    from sim_bridge.robots import mujoco_urdf_text

    m = mujoco.MjModel.from_xml_string(mujoco_urdf_text("panda"))
    d = mujoco.MjData(m)
    k7 = PandaKinematics(ee_frame="panda_link7")
    rng = np.random.default_rng(3)
    for _ in range(10):
        q = rng.uniform(k7.q_min, k7.q_max)
        d.qpos[:7] = q
        mujoco.mj_kinematics(m, d)
        body = m.body("panda_link7").id
        T = k7.fk(q)
        assert np.allclose(d.xpos[body], T.translation, atol=1e-6)
        assert np.allclose(d.xmat[body].reshape(3, 3), T.rotation, atol=1e-6)


def test_ik_config_validation_quotes_value():
    with pytest.raises(ValueError, match="-0.5"):
        IKConfig(pos_tol=-0.5)
