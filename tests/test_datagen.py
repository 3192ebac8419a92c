"""Scripted experts, `vivla datagen` and the dataset readers: real MuJoCo, Pinocchio IK, Ruckig streaming."""

from __future__ import annotations

import argparse
import json

import h5py
import numpy as np
import pytest

from sim_bridge.scene import SceneConfig
from sim_bridge.sim import FrankaSim, SimConfig
from sim_bridge.tasks import task_names
from vivla_ros import datagen_cli
from vivla_ros.learning.experts import run_expert


def _args(**kw):
    p = argparse.ArgumentParser()
    datagen_cli.add_arguments(p)
    argv = []
    for k, v in kw.items():
        argv += [f"--{k.replace('_', '-')}", str(v)]
    return p.parse_args(argv + ["--no-progress"])


@pytest.mark.parametrize(
    "embodiment,task",
    [("panda", "touch_red"), ("panda", "push_red_to_green"), ("ur5", "touch_blue"), ("allegro_hand", "touch_red")],
)
def test_expert_solves_task(embodiment, task):
    sim = FrankaSim(task, 0, SimConfig(scene=SceneConfig(embodiment=embodiment)))
    wins = 0
    for seed in (1, 2):
        sim.reset(task, seed)
        ep = run_expert(sim, image_size=32)
        assert sim.error is None
        wins += ep.success
        assert ep.images["agentview"].shape[1:] == (32, 32, 3)
        assert ep.images["agentview"].shape[0] == ep.length > 10
        if embodiment == "panda":
            acts = ep.actions
            assert acts.shape == (ep.length, 8)
            # action t = command at t + 0.1 s: the measured joints follow the commands with a small lag
            err = np.abs(acts[:-1, :7] - ep.joint_pos[1:, :7]).max()
            assert err < 0.1, err
            assert np.all((acts[:, 7] >= 0) & (acts[:, 7] <= 0.04))
    sim.close()
    assert wins == 2


def test_datagen_dataset_and_readers(tmp_path):
    torch = pytest.importorskip("torch")
    torch.set_num_threads(1)
    out = tmp_path / "ds"
    args = _args(out=out, episodes=1, tasks="touch_red,touch_blue", embodiments="panda,ur5", image_size=32)
    assert datagen_cli.main(args) == 0
    files = sorted(p.name for p in (out / "train").glob("*.hdf5"))
    assert files == ["touch_blue.hdf5", "touch_red.hdf5"]
    with h5py.File(out / "train" / "touch_red.hdf5", "r") as h:
        assert h.attrs["format"] == datagen_cli.FORMAT and h.attrs["split"] == "seen"
        embs = {h["data"][d].attrs["embodiment"] for d in h["data"]}
        assert embs == {"panda", "ur5"}
        panda = [d for d in h["data"] if h["data"][d].attrs["embodiment"] == "panda"][0]
        g = h["data"][panda]
        T = g.attrs["num_samples"]
        assert g["obs/agentview"].shape == (T, 32, 32, 3) and g["obs/wrist"].shape == (T, 32, 32, 3)
        assert g["actions"].shape == (T, 8) and g["obs/joint_pos"].shape == (T, 7)
        assert [n.decode() for n in h["mask/panda"][()]] == [panda]
        names = json.loads(g.attrs["object_names"])
        assert g["obs/object_poses"].shape == (T, len(names), 7) and g["obs/tcp_pose"].shape == (T, 7)
        assert g["obs/stage"][-1] == 1 and "touch_red" in json.loads(g.attrs["scene_tasks"])
        assert {o["name"] for o in json.loads(g.attrs["layout"])} == set(names)
    stats = json.loads((out / "stats.json").read_text())
    a = stats["actions"]
    assert len(a["mean"]) == len(a["std"]) == len(a["min"]) == len(a["max"]) == 8
    assert all(lo <= m <= hi for lo, m, hi in zip(a["min"], a["mean"], a["max"]))
    assert a["count"] > 20

    # resumable: a second run writes nothing new
    def demos():
        with h5py.File(out / "train" / "touch_red.hdf5", "r") as h:
            return sorted((d, int(h["data"][d].attrs["seed"])) for d in h["data"])

    before = demos()
    assert datagen_cli.main(args) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["results"][0]["written"] == 0
    assert len(manifest["runs"]) == 2 and manifest["embodiments"] == ["panda", "ur5"]  # both runs kept
    assert demos() == before

    from models.dataset import LATPairDataset, PolicyDataset
    from models.lat.config import LATConfig
    from models.lat.model import LatentActionTokenizer
    from models.policy.data import collate, to_model

    lat_ds = LATPairDataset(out, gap=4)
    item = lat_ds[0]
    assert item["frame_t"].shape == (3, 32, 32) and item["frame_t"].dtype == np.float32
    assert int(item["embodiment"]) in (0, 1)
    lat = LatentActionTokenizer(LATConfig.tiny(img_size=32))
    pol = PolicyDataset(out, chunk_size=8, demo_frames=6, lat=lat)
    s = pol[0]
    assert s["demo_frames"].shape == (6, 32, 32, 3) and s["demo_frames"].dtype == np.uint8
    assert s["demo_latents"].shape == (5, 4) and s["agent_latents"].shape == (4,)
    assert s["actions"].shape == (8, 8) and s["proprio"].shape == (8,)
    assert 0.0 <= float(s["progress"]) <= 1.0
    # the paired expert demo always comes from another layout (seed) of the same task
    for i in range(0, len(pol), 7):
        a, _ = pol.index[i]
        e = pol.pick_expert(a, np.random.default_rng(i))
        assert pol.demos[e].task == pol.demos[a].task and pol.demos[e].seed != pol.demos[a].seed
    inp, tg = to_model(collate([pol[i] for i in range(3)]))
    assert inp.demo.shape == (3, 6, 3, 32, 32) and tg.actions.shape == (3, 8, 8)
    # held-out agent layouts: train and val partition the Franka episodes, by (task, seed), stably
    from models.dataset import is_validation

    panda = [d for d in pol.demos if d.embodiment == "panda"]
    frac = 0.5
    val_names = {d.name for d in panda if is_validation(d, frac)}
    assert {d.name for d in panda if is_validation(d, frac)} == val_names  # deterministic
    assert not any(is_validation(d, 0.0) for d in panda)
    if 0 < len(val_names) < len(panda):
        tr = PolicyDataset(out, chunk_size=8, demo_frames=6, demos=pol.demos, split="train", val_fraction=frac)
        va = PolicyDataset(out, chunk_size=8, demo_frames=6, demos=pol.demos, split="val", val_fraction=frac)
        tr_names = {tr.demos[a].name for a in tr.agents}
        va_names = {va.demos[a].name for a in va.agents}
        assert va_names == val_names and not tr_names & va_names and tr_names | va_names == {d.name for d in panda}
    with pytest.raises(ValueError, match="split"):
        PolicyDataset(out, chunk_size=8, demo_frames=6, demos=pol.demos, split="test")


def test_unseen_tasks_never_in_training_data(tmp_path):
    unseen = task_names("unseen")
    assert unseen
    with pytest.raises(ValueError, match="held out"):
        datagen_cli.resolve_tasks(unseen[0], "touch,push,lift,pick_place")
    seen = datagen_cli.resolve_tasks("seen", "touch,push,lift,pick_place")
    assert not set(seen) & set(unseen)
    assert datagen_cli.main(_args(out=tmp_path / "x", episodes=1, tasks=unseen[0])) == 2
    assert not (tmp_path / "x" / "train").exists()


def test_validation_split_is_stable_and_sized():
    from models.dataset import Demo, is_validation

    z = np.zeros((1, 4, 4, 3), np.uint8)
    demos = [
        Demo(
            f"t{k % 3}/demo_{k}",
            f"t{k % 3}",
            "",
            "panda",
            k,
            z,
            None,
            np.zeros((1, 7), np.float32),
            np.zeros(1, np.float32),
            None,
        )
        for k in range(3000)
    ]
    val = [d for d in demos if is_validation(d, 0.1)]
    assert 0.08 < len(val) / len(demos) < 0.12
    assert {d.name for d in val} <= {d.name for d in demos if is_validation(d, 0.2)}  # nested fractions
    # the split depends on (task, seed) only, not on the episode's position in the file
    moved = Demo(
        "t0/demo_99999", demos[0].task, "", "panda", demos[0].seed, z, None, demos[0].joint_pos, demos[0].gripper, None
    )
    assert is_validation(moved, 0.1) == is_validation(demos[0], 0.1)


def test_recovery_data_start_pose_dart_and_per_step_labels():
    """Start offsets move the start pose off home; DART noise moves the executed command while the recorded label
    stays the expert's; per step the object poses, TCP pose and the tracker's stage are recorded."""
    from vivla_ros import constants as C

    sim = FrankaSim("touch_blue", 11)
    clean = run_expert(sim, image_size=32)
    sim.reset("touch_blue", 11)
    noisy = run_expert(sim, image_size=32, start_noise=0.15, dart_noise=0.02)
    assert clean.success and noisy.success and sim.error is None
    assert np.abs(clean.joint_pos[0] - np.asarray(C.Q_HOME)).max() < 1e-3
    off = np.abs(noisy.joint_pos[0] - np.asarray(C.Q_HOME))
    assert 0.01 < off.max() <= 0.15 + 1e-3
    # DART: measured joints depart from the labelled commands by more than tracking lag alone
    lag_clean = np.abs(clean.actions[:-1, :7] - clean.joint_pos[1:]).mean()
    lag_noisy = np.abs(noisy.actions[:-1, :7] - noisy.joint_pos[1:]).mean()
    assert lag_noisy > 1.5 * lag_clean
    T = noisy.length
    names = noisy.object_names
    assert "blue_cube" in names and noisy.object_poses.shape == (T, len(names), 7)
    assert noisy.tcp_pose.shape == (T, 7) and np.allclose(np.linalg.norm(noisy.tcp_pose[:, 3:], axis=1), 1, atol=1e-4)
    assert noisy.stage[0] == 0 and noisy.stage[-1] == 1 and np.all(np.diff(noisy.stage) >= 0)
    sim.close()
