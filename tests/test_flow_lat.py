"""Flow LAT (latent actions over the semantic flow, with A3C): config, transition arrays, the agreement metric,
a training run on synthetic transitions that must separate the actions, and the A3C step's parts."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from models.lat.flow_lat import (
    OBJ_CTX,
    OBJ_MOT,
    FlowLAT,
    FlowLATConfig,
    FlowLATTrainer,
    code_agreement,
    train_flow_lat,
    transition_arrays,
)


@pytest.fixture(autouse=True)
def _threads():
    torch.set_num_threads(1)
    torch.manual_seed(0)


def test_config_refuses_bad_values_and_quotes_them():
    with pytest.raises(ValueError, match="codebook_size must be an int >= 1, got 0"):
        FlowLATConfig(codebook_size=0)
    with pytest.raises(ValueError, match="tau must be > 0, got -1"):
        FlowLATConfig(tau=-1)
    with pytest.raises(ValueError, match="cycle_weight must be >= 0"):
        FlowLATConfig(cycle_weight=-0.1)
    c = FlowLATConfig(n_objects=4)
    assert c.ctx_dim == 2 + 4 * OBJ_CTX and c.mot_dim == 2 + 4 * OBJ_MOT and c.to_dict()["n_objects"] == 4


def test_transition_arrays_read_the_flow():
    from models.perception.flow import SemanticFlow, Track

    T = 10
    eff = np.stack([np.linspace(0.2, 0.6, T), np.full(T, 0.5)], 1).astype(np.float32)
    eff[3] = np.nan  # a frame without the tip: filled from the one before
    obj = np.zeros((T, 2, 2), np.float32)
    obj[:, 0] = [0.6, 0.5]
    obj[6:, 0] = [0.7, 0.5]  # pushed at frame 6
    obj[:, 1] = np.nan  # never seen
    contacts = np.zeros((T, 2), bool)
    contacts[8, 0] = True
    tracks = [
        Track(0, True, np.array([50.0, 64.0, -32.0], np.float32), obj[0, 0], 0),
        Track(1, False, np.array([60.0, 0.0, 0.0], np.float32), np.zeros(2, np.float32), 0),
    ]
    flow = SemanticFlow(10.0, T, 128, tracks, [], effector_track=eff, object_tracks=obj, contacts=contacts)
    ctx, mot = transition_arrays(flow, 0, 9, n_objects=3)
    assert ctx.shape == (2 + 3 * OBJ_CTX,) and mot.shape == (2 + 3 * OBJ_MOT,)
    np.testing.assert_allclose(ctx[:2], [0.2, 0.5])
    np.testing.assert_allclose(mot[:2], [0.4, 0.0], atol=1e-6)
    o = ctx[2 : 2 + OBJ_CTX]
    np.testing.assert_allclose(o[:2], [0.4, 0.0], atol=1e-6)  # relative to the tip
    np.testing.assert_allclose(o[2:5], [0.5, 0.5, -0.25])
    assert o[5] == 1.0 and o[6] == 1.0
    np.testing.assert_allclose(mot[2 : 2 + OBJ_MOT], [0.1, 0.0, 1.0], atol=1e-6)  # moved, in contact near the end
    assert not ctx[2 + OBJ_CTX :].any() and not mot[2 + OBJ_MOT :].any()  # unseen track and the padded slot
    c2, _ = transition_arrays(flow, 3, 5, n_objects=3)
    np.testing.assert_allclose(c2[:2], eff[2])


def test_code_agreement_against_a_hand_count():
    # 4 steps, 2 embodiments; codes agree on 3 of 4; each embodiment uses codes 0 and 1 half the time
    codes = np.array([0, 0, 1, 1, 0, 1, 1, 0])
    keys = ["a", "a", "b", "b", "c", "c", "d", "d"]
    emb = np.array([0, 1, 0, 1, 0, 1, 0, 1])
    r = code_agreement(codes, keys, emb, K=2)
    p = r["pairs"]["0-1"]
    assert p["n"] == 4 and p["agreement"] == 0.5 and p["chance"] == 0.5 and p["kappa"] == 0.0
    codes[5] = 0  # now 3 of 4 agree
    r = code_agreement(codes, keys, emb, K=2)
    p = r["pairs"]["0-1"]
    assert p["agreement"] == 0.75 and abs(p["chance"] - 0.5) < 1e-9 and abs(p["kappa"] - 0.5) < 1e-9
    assert code_agreement(np.zeros(8, int), keys, emb, K=2)["kappa"] == 0.0  # a collapsed codebook scores 0


def _synthetic(n: int, seed: int, cfg: FlowLATConfig):
    """n / 2 steps, each shown by 2 embodiments (rows 2i, 2i + 1): one of 4 actions (the tip moves left / right /
    up / down by 0.1; "right" pushes the object along). The embodiments' tips sit at different offsets and start
    points: a nuisance the codes should ignore."""
    rng = np.random.default_rng(seed)
    act = np.repeat(rng.integers(0, 4, n // 2), 2)
    emb = np.tile([0, 1], n // 2)
    keys = [str(i // 2) for i in range(n)]
    dirs = np.array([[-1, 0], [1, 0], [0, -1], [0, 1]], np.float32) * 0.1
    ctx = np.zeros((n, cfg.ctx_dim), np.float32)
    mot = np.zeros((n, cfg.mot_dim), np.float32)
    ctx[:, :2] = rng.uniform(0.3, 0.7, (n, 2)) + emb[:, None] * 0.05
    ctx[:, 2:4] = np.repeat(rng.uniform(-0.2, 0.2, (n // 2, 2)), 2, 0)  # the object, relative to the tip
    ctx[:, 4:7] = [0.5, 0.3, 0.1]
    ctx[:, 7], ctx[:, 8] = 1.0, 1.0
    mot[:, :2] = dirs[act] + rng.normal(0, 0.005, (n, 2))
    mot[:, 2:4] = np.where((act == 1)[:, None], dirs[1], 0.0)
    mot[:, 4] = act == 1
    return ctx, mot, emb, keys, act


def test_training_separates_the_actions_and_a3c_runs():
    cfg = FlowLATConfig(n_objects=2, steps=400, batch_size=64, codebook_size=8, hidden=32)
    ctx, mot, emb, keys, act = _synthetic(600, 0, cfg)
    model, curve = train_flow_lat(ctx, mot, emb, cfg)
    assert curve[-1]["recon"] < curve[0]["recon"], curve
    assert "cycle_acc" in curve[-1]
    tctx, tmot, temb, tkeys, tact = _synthetic(200, 1, cfg)
    with torch.no_grad():
        codes = model.encode(torch.as_tensor(tctx), torch.as_tensor(tmot))[:, 0].numpy()
    # the same action by the two embodiments mostly gets the same code, far above chance
    r = code_agreement(codes, tkeys, temb, cfg.codebook_size)
    assert r["kappa"] > 0.5 and r["codes_used"] >= 3, r


def test_a3c_step_trains_the_generator_not_the_discriminator():
    cfg = FlowLATConfig(n_objects=2, batch_size=16, hidden=16, codebook_size=4)
    model = FlowLAT(cfg)
    tr = FlowLATTrainer(model)
    ctx, mot, emb, _, _ = _synthetic(32, 2, cfg)
    X, Y, E = torch.as_tensor(ctx), torch.as_tensor(mot), torch.as_tensor(emb)
    first = tr.step(X[:16], Y[:16], E[:16])  # empty buffer: no cycle term yet
    assert "cycle_acc" not in first and len(tr.buffer) == 1
    d0 = [p.detach().clone() for p in tr.disc.parameters()]
    second = tr.step(X[16:], Y[16:], E[16:])
    assert "cycle_acc" in second
    assert all(p.grad is None for p in tr.disc.parameters())  # its own step ran, then its grads were cleared
    assert any(not torch.equal(a, p) for a, p in zip(d0, tr.disc.parameters()))  # it did learn in its own step
    off = FlowLATTrainer(
        FlowLAT(FlowLATConfig(n_objects=2, batch_size=16, hidden=16, cycle_weight=0.0, adv_weight=0.0))
    )
    assert off.disc is None
    off.step(X[:16], Y[:16], E[:16])
    assert "cycle_acc" not in off.step(X[16:], Y[16:], E[16:])


def test_bench_a3c_refuses_bad_arguments():
    import argparse

    from vivla_ros.bench import a3c

    p = argparse.ArgumentParser()
    a3c.add_arguments(p)
    assert a3c.main(p.parse_args(["--layouts", "2"])) == 2
    assert a3c.main(p.parse_args(["--test-fraction", "1.5"])) == 2


@pytest.mark.slow
def test_bench_a3c_end_to_end(tmp_path, capsys):
    """Real expert demos of three embodiments in sim, the shipped segmenter, both arms trained: the JSON holds
    both arms' agreement figures and the transitions come in triples of the same step."""
    import argparse
    import json

    from vivla_ros.bench import a3c

    p = argparse.ArgumentParser()
    a3c.add_arguments(p)
    rc = a3c.main(
        p.parse_args(
            [
                "--layouts",
                "4",
                "--seeds",
                "1",
                "--steps",
                "30",
                "--cache",
                str(tmp_path),
                "--workers",
                "1",
                "--json",
                "--no-progress",
            ]
        )
    )
    assert rc == 0
    r = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(r["arms"]) == {"no_a3c", "a3c"} and r["transitions"] >= 9 and r["test_layouts"] == 1
    for arm in r["arms"].values():
        assert 0.0 <= arm["agreement"] <= 1.0 and arm["kappa"] is not None
    assert list(tmp_path.glob("transitions_*.npz"))  # cached for the next run
