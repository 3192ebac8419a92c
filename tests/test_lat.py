"""Latent action tokenizer: shapes (tiny + paper configs), VQ straight-through, buffer, losses,
checkpoints, learning."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from models.checkpoint import CheckpointError
from models.lat import LATConfig, LatentActionBuffer, LatentActionTokenizer
from models.lat.networks import LocalGlobalDiscriminator
from models.lat.trainer import LATTrainer
from models.lat.vq import VectorQuantizer, perplexity

# a small, fast variant of the tiny preset for unit tests (the trained tests use their own settings below)
SMALL = dict(
    img_size=32,
    patch_size=8,
    dim=32,
    heads=2,
    st_depth=1,
    decoder_depth=1,
    disc_depth=1,
    code_dim=16,
    cycle_start_step=0,
    disc_start_step=0,
)  # all losses from step 0


@pytest.fixture(autouse=True)
def _threads():
    torch.set_num_threads(1)
    torch.manual_seed(0)


def _pairs(n, size=32, seed=0):
    from models.synthetic import make_pairs

    d = make_pairs(n, size=size, seed=seed)
    return {k: torch.from_numpy(v) for k, v in d.items()}


# ------------------------------------------------------------------ config
def test_presets_and_validation():
    p = LATConfig.paper()
    assert (p.st_depth, p.dim, p.decoder_depth, p.disc_depth, p.codebook_size, p.buffer_batches) == (
        12,
        768,
        12,
        12,
        16,
        4,
    )
    assert (p.lr, p.weight_decay) == (1e-4, 1e-2)
    t = LATConfig.tiny()
    assert t.img_size == 64 and t.patch_size == 8 and t.num_latent_tokens == 4 and t.codebook_size == 16
    assert LATConfig.from_dict(t.to_dict()) == t
    with pytest.raises(ValueError, match="discriminator_mode='both'"):
        LATConfig.tiny(discriminator_mode="both")
    with pytest.raises(ValueError, match="img_size=30"):
        LATConfig.tiny(img_size=30)
    with pytest.raises(ValueError, match="dinov2_path"):
        LATConfig.tiny(feature_source="dinov2")
    with pytest.raises(ValueError, match="unknown keys"):
        LATConfig.from_dict({"bogus": 1})


# ------------------------------------------------------------------ shapes
def test_tiny_preset_shapes_and_dtypes():
    cfg = LATConfig.tiny()
    m = LatentActionTokenizer(cfg).eval()
    a, b = torch.rand(3, 3, 64, 64), torch.rand(3, 3, 64, 64)
    codes = m.encode(a, b)
    assert codes.dtype == torch.long and codes.shape == (3, cfg.num_latent_tokens)
    assert int(codes.min()) >= 0 and int(codes.max()) < cfg.codebook_size
    a8, b8 = (a * 255).round().to(torch.uint8), (b * 255).round().to(torch.uint8)
    assert torch.equal(m.encode(a8, b8), m.encode(a8.float() / 255, b8.float() / 255))  # uint8 accepted
    assert m.encode(torch.rand(2, 3, 96, 80), torch.rand(2, 3, 96, 80)).shape == (2, 4)  # any size is resized
    video = torch.rand(10, 3, 64, 64)
    assert m.encode_video(video, gap=3).shape == (7, 4)
    assert m.encode_video(video[:2], gap=3).shape == (0, 4)
    assert torch.equal(m.encode_video(video, gap=3)[2], m.encode(video[2:3], video[5:6])[0])
    pred = m.decode(a, codes)
    assert pred.shape == (3, 3, 64, 64) and pred.dtype == torch.float32
    out = m(a, b, cycle_frames=a[:2], cycle_codes=codes[:2])
    assert out.z_e.shape == (3, 4, cfg.code_dim) and out.recon.shape == (3, 3, 64, 64)
    assert out.generated.shape == (2, 3, 64, 64) and out.cycle_z_e.shape == (2, 4, cfg.code_dim)
    with pytest.raises(ValueError, match="codes must be in"):
        m.decode(a, torch.full((3, 4), 16, dtype=torch.long))
    with pytest.raises(ValueError, match="differ"):
        m.encode(a, b[:2])


def test_paper_config_shapes_on_meta_device():
    cfg = LATConfig.paper()
    with torch.device("meta"):
        m = LatentActionTokenizer(cfg)
        disc = LocalGlobalDiscriminator(cfg)
        a = torch.rand(2, 3, 224, 224)
        b = torch.rand(2, 3, 224, 224)
        z_e = m.encoder(a, b)
        recon = m.decoder(a, m.vq.lookup(torch.zeros(2, 4, dtype=torch.long)))
        local, glob = disc(recon)
    assert z_e.shape == (2, cfg.num_latent_tokens, cfg.code_dim) and z_e.device.type == "meta"
    assert recon.shape == (2, 3, 224, 224)
    assert local.shape == (2, cfg.num_patches) and glob.shape == (2,)
    n_params = sum(p.numel() for p in m.parameters())
    assert n_params > 200e6  # ~ViT-B feature net + 12 ST blocks (2 attn blocks each) + 12-block decoder


def test_discriminator_modes():
    for mode, has_global in (("local_global", True), ("local", False)):
        cfg = LATConfig.tiny(**SMALL, discriminator_mode=mode)
        d = LocalGlobalDiscriminator(cfg)
        local, glob = d(torch.rand(2, 3, 32, 32))
        assert local.shape == (2, cfg.num_patches)
        assert (glob is not None and glob.shape == (2,)) == has_global
        assert hasattr(d, "conv") == has_global


# ------------------------------------------------------------------ VQ
def test_vq_straight_through_and_losses_have_gradients():
    vq = VectorQuantizer(8, 4)
    z_e = torch.randn(3, 2, 4, requires_grad=True)
    z_q, codes, losses = vq(z_e)
    assert torch.allclose(z_q, vq.lookup(codes))  # forward value = nearest code
    w = torch.randn_like(z_q)
    (z_q * w).sum().backward(retain_graph=True)
    assert torch.allclose(z_e.grad, w)  # straight-through: identity gradient
    assert vq.codebook.grad is None
    losses["codebook"].backward(retain_graph=True)
    assert vq.codebook.grad is not None and vq.codebook.grad.abs().sum() > 0
    z_e.grad = None
    losses["commitment"].backward()
    assert z_e.grad.abs().sum() > 0


def test_dead_code_restart_and_usage():
    vq = VectorQuantizer(4, 2, usage_decay=0.0)
    vq.codebook.data = torch.tensor([[0.0, 0.0], [10.0, 10.0], [20.0, 20.0], [30.0, 30.0]])
    z = torch.tensor([[0.1, 0.0], [0.0, 0.1], [9.0, 9.0]])
    vq.update_usage(vq.quantize_codes(z))  # codes 0, 0, 1 used; 2 and 3 dead
    dead_before = int((vq.usage < 0.1 / 4).sum())
    assert dead_before == 2
    n = vq.restart_dead_codes(z, threshold=0.1, generator=torch.Generator().manual_seed(0))
    assert n == 2
    d = torch.cdist(vq.codebook.data[2:], z).min(1).values
    assert (d < 0.5).all()  # restarted codes sit on encoder outputs
    assert perplexity(torch.zeros(10, dtype=torch.long), 4) == pytest.approx(1.0)
    assert perplexity(torch.arange(8) % 4, 4) == pytest.approx(4.0)


# ------------------------------------------------------------------ A3C buffer
def test_buffer_keeps_exactly_last_b_batches_and_samples_across_embodiments():
    buf = LatentActionBuffer(4)
    for i in range(7):
        buf.push(torch.full((3, 2), i), torch.full((3,), i % 2))
        assert len(buf) == min(i + 1, 4)
    codes, emb = buf.contents()
    assert codes.shape == (12, 2) and sorted(set(codes[:, 0].tolist())) == [3, 4, 5, 6]
    assert codes[:3, 0].tolist() == [3, 3, 3] and codes[-3:, 0].tolist() == [6, 6, 6]
    g = torch.Generator().manual_seed(0)
    target = torch.tensor([0, 1] * 50)
    s_codes, s_emb = buf.sample(target, cross_embodiment=True, generator=g)
    assert s_codes.shape == (100, 2) and (s_emb != target).all()
    _, s_emb = buf.sample(target, cross_embodiment=False, generator=g)
    assert (s_emb == target).any()  # without cross-embodiment preference both kinds appear
    one = LatentActionBuffer(2)
    one.push(torch.zeros(2, 2, dtype=torch.long), torch.zeros(2, dtype=torch.long))
    _, e = one.sample(torch.zeros(5, dtype=torch.long), generator=g)  # no other embodiment stored: falls back
    assert (e == 0).all()
    with pytest.raises(ValueError, match="num_batches=0"):
        LatentActionBuffer(0)


# ------------------------------------------------------------------ trainer
@pytest.mark.parametrize(
    "over",
    [
        dict(),
        dict(use_cycle=False),
        dict(use_discriminator=False),
        dict(discriminator_mode="local"),
        dict(use_buffer=False),
    ],
)
def test_trainer_steps_and_ablation_switches(over):
    cfg = LATConfig.tiny(**SMALL, **over)
    tr = LATTrainer(LatentActionTokenizer(cfg), seed=0)
    batch = _pairs(8)
    disc_before = None if tr.disc is None else [p.detach().clone() for p in tr.disc.parameters()]
    m1 = tr.train_step(batch)
    m2 = tr.train_step(batch)
    for k in ("recon", "commitment", "codebook", "perplexity", "codes_used"):
        assert np.isfinite(m2[k])
    # cycle needs a filled buffer (from step 2) unless it samples the current batch
    assert ("cycle_acc" in m2) == cfg.use_cycle
    assert ("cycle_acc" in m1) == (cfg.use_cycle and not cfg.use_buffer)
    assert ("d_loss" in m2) == cfg.use_discriminator
    if disc_before is not None:
        assert any(not torch.equal(a, b) for a, b in zip(disc_before, tr.disc.parameters()))
    assert len(tr.buffer) == 2 and tr.step == 2


def test_motion_weighted_reconstruction_loss():
    """With motion_weight, an error on the pixels that moved costs more than the same error on static pixels."""
    tr = LATTrainer(LatentActionTokenizer(LATConfig.tiny(**SMALL, motion_weight=20.0)), seed=0)
    plain = LATTrainer(LatentActionTokenizer(LATConfig.tiny(**SMALL)), seed=0)
    ft = torch.zeros(1, 3, 32, 32)
    target = ft.clone()
    target[..., :4, :4] = 1.0  # a small part moved
    err_moving, err_static = target.clone(), target.clone()
    err_moving[..., :4, :4] -= 0.5  # the same squared error mass, on the moved pixels ...
    err_static[..., 20:24, 20:24] += 0.5  # ... or on static ones
    assert tr.recon_loss(ft, err_moving, target) > 5 * tr.recon_loss(ft, err_static, target)
    assert torch.isclose(plain.recon_loss(ft, err_moving, target), plain.recon_loss(ft, err_static, target))
    assert torch.isclose(tr.recon_loss(ft, target, target), torch.tensor(0.0))
    with pytest.raises(ValueError, match="motion_weight"):
        LATConfig.tiny(motion_weight=-1.0)


def test_cycle_loss_is_cross_entropy_over_negative_distances():
    from models.lat.trainer import cycle_loss

    codebook = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 3.0]])
    z = torch.tensor([[[0.9, 0.1]]])
    loss, acc = cycle_loss(z, torch.tensor([[1]]), codebook, tau=0.5)
    d = ((z[0, 0] - codebook) ** 2).sum(1)
    expected = -torch.log_softmax(-d / 0.5, 0)[1]
    assert torch.isclose(loss, expected) and acc == 1.0


# ------------------------------------------------------------------ checkpoints
def test_golden_save_load_round_trip(tmp_path):
    cfg = LATConfig.tiny(**SMALL)
    tr = LATTrainer(LatentActionTokenizer(cfg), seed=0)
    batch = _pairs(8)
    tr.train_step(batch)
    m = tr.model.eval()
    with torch.no_grad():
        z_golden = m.encode_continuous(batch["frame_t"], batch["frame_tH"])
        codes = m.encode(batch["frame_t"], batch["frame_tH"])
        pred = m.decode(batch["frame_t"], codes)
    m.save(tmp_path / "lat")
    m2 = LatentActionTokenizer.load(tmp_path / "lat")
    assert m2.cfg == cfg
    with torch.no_grad():
        assert torch.equal(m2.encode_continuous(batch["frame_t"], batch["frame_tH"]), z_golden)
        assert torch.equal(m2.decode(batch["frame_t"], codes), pred)
    # full training state (optimisers included) resumes exactly
    tensors, meta = tr.state_tensors()
    tr2 = LATTrainer(LatentActionTokenizer(cfg), seed=0)
    tr2.load_state_tensors(tensors, meta)
    assert tr2.step == 1
    assert tr2.opt_g.state_dict()["state"][0]["exp_avg"].equal(tr.opt_g.state_dict()["state"][0]["exp_avg"])
    # errors name the problem
    (tmp_path / "lat" / "model.safetensors").write_bytes(b"junk")
    with pytest.raises(CheckpointError, match="corrupt"):
        LatentActionTokenizer.load(tmp_path / "lat")
    other = LatentActionTokenizer(LATConfig.tiny(**{**SMALL, "dim": 64}))
    other.save(tmp_path / "other")
    import json

    cj = tmp_path / "other" / "config.json"
    doc = json.loads(cj.read_text())
    doc["config"]["dim"] = 32  # config says 32, tensors are 64 wide
    cj.write_text(json.dumps(doc))
    with pytest.raises(CheckpointError, match="wrong shape"):
        LatentActionTokenizer.load(tmp_path / "other")


def test_dinov2_patch_features_from_local_directory(tmp_path):
    from transformers import Dinov2Config, Dinov2Model

    Dinov2Model(
        Dinov2Config(
            hidden_size=32,
            num_hidden_layers=1,
            num_attention_heads=2,
            intermediate_size=64,
            patch_size=8,
            image_size=32,
        )
    ).save_pretrained(tmp_path / "dino")
    cfg = LATConfig.tiny(**SMALL, feature_source="dinov2", dinov2_path=str(tmp_path / "dino"))
    m = LatentActionTokenizer(cfg)
    assert m.encode(torch.rand(2, 3, 32, 32), torch.rand(2, 3, 32, 32)).shape == (2, 4)
    assert not any(p.requires_grad for p in m.encoder.features.dino.parameters())  # frozen


def test_train_lat_cli_checkpoints_metrics_and_resume(tmp_path):
    import json

    from vivla_ros.cli import main as cli

    common = [
        "train",
        "lat",
        "--data",
        "synthetic",
        "--out",
        str(tmp_path),
        "--batch-size",
        "4",
        "--no-progress",
        "--log-every",
        "1",
        "--ckpt-every",
        "2",
        "--set",
    ] + [f"{k}={v}" for k, v in SMALL.items()]
    assert cli(common[:2] + ["--steps", "3"] + common[2:]) == 0
    assert (tmp_path / "lat" / "model.safetensors").is_file() and (tmp_path / "last" / "config.json").is_file()
    assert cli(common[:2] + ["--steps", "5", "--resume"] + common[2:]) == 0
    recs = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    steps = [r["step"] for r in recs if "recon" in r]
    assert steps == [1, 2, 3, 4, 5]  # resumed at 3, no step repeated
    for key in ("recon", "commitment", "codebook", "perplexity", "cycle_acc", "d_loss"):
        assert key in recs[-2], key  # step 5 (step 4 refills the A3C buffer after resume)
    assert any(r.get("event") == "final_eval" for r in recs)
    m = LatentActionTokenizer.load(tmp_path / "lat")
    assert m.cfg.img_size == 32
    meta = json.loads((tmp_path / "lat" / "config.json").read_text())["meta"]
    assert meta["step"] == 5 and meta["data"] == "synthetic" and meta["command"].startswith("vivla ")
    assert "git_revision" in meta and meta["overrides"]["img_size"] == 32
    assert (tmp_path / "curves.png").stat().st_size > 1000
    assert cli(["train", "lat", "--data", str(tmp_path / "missing"), "--out", str(tmp_path / "x"), "--steps", "1"]) == 2


# ------------------------------------------------------------------ learning on synthetic two-embodiment videos
# 32 px variant of the tiny preset (same schedules: reconstruction + VQ first, discriminator from step 300, A3C from
# step 600); chance level of the motion metrics is 1/4.
TRAINED = dict(img_size=32, dim=64, st_depth=2, decoder_depth=1, disc_depth=1)


def _train_and_eval(steps: int, seed: int = 0, **over) -> dict:
    from models.lat.metrics import encode_pairs, transfer_accuracy
    from models.synthetic import MOTIONS, SyntheticPairDataset, make_pairs

    torch.manual_seed(seed)
    cfg = LATConfig.tiny(**{**TRAINED, **over})
    tr = LATTrainer(LatentActionTokenizer(cfg), seed=seed)
    loader = torch.utils.data.DataLoader(
        SyntheticPairDataset(length=100_000, size=cfg.img_size, seed=seed),
        batch_size=32,
        shuffle=True,
        generator=torch.Generator().manual_seed(seed),
    )
    it = iter(loader)
    for _ in range(steps):
        last = tr.train_step(next(it))
    ev = make_pairs(600, size=cfg.img_size, seed=4242)
    codes = encode_pairs(tr.model, ev)
    res = transfer_accuracy(codes, ev["motion"], ev["embodiment"], cfg.codebook_size, len(MOTIONS))
    res["eval_perplexity"] = perplexity(torch.from_numpy(codes), cfg.codebook_size)
    res["train_perplexity"] = last["perplexity"]
    return res


def test_tiny_lat_maps_same_motion_across_embodiments_to_same_code():
    """300 steps (reconstruction + VQ phase of the tiny schedule): codes fitted on one embodiment predict the motion
    of the other well above chance (0.25), and the codebook has not collapsed."""
    res = _train_and_eval(300)
    print(res)
    assert res["cross_embodiment_acc"] > 0.40, res
    assert res["eval_perplexity"] > 4.0 and res["train_perplexity"] > 4.0, res


@pytest.mark.slow
def test_cycle_consistency_beats_genie_style_lam():
    """ViVLA Table V(a) on synthetic data: the full schedule with A3C vs the same run without (1000 steps each)."""
    with_cycle = _train_and_eval(1000)
    without = _train_and_eval(1000, use_cycle=False)
    print({"with_cycle": with_cycle, "without_cycle": without})
    assert with_cycle["eval_perplexity"] > 4.0
    assert with_cycle["cross_embodiment_acc"] >= without["cross_embodiment_acc"], (with_cycle, without)


def test_train_lat_takes_config_json_and_the_old_preset_spelling(tmp_path, capsys):
    import json

    from vivla_ros.cli import main as cli

    base = [
        "train",
        "lat",
        "--data",
        "synthetic",
        "--batch-size",
        "2",
        "--no-progress",
        "--steps",
        "1",
        "--ckpt-every",
        "1",
    ]
    assert cli(base + ["--out", str(tmp_path / "a"), "--preset", "tiny", "--config", json.dumps(SMALL)]) == 0
    meta = json.loads((tmp_path / "a" / "lat" / "config.json").read_text())["meta"]
    assert meta["preset"] == "tiny" and meta["overrides"] == SMALL
    assert LatentActionTokenizer.load(tmp_path / "a" / "lat").cfg.dim == SMALL["dim"]
    # the old spelling: --config NAME is the preset, with a warning
    assert (
        cli(base + ["--out", str(tmp_path / "b"), "--config", "tiny", "--set"] + [f"{k}={v}" for k, v in SMALL.items()])
        == 0
    )
    assert "use --preset tiny" in capsys.readouterr().err
    assert cli(base + ["--out", str(tmp_path / "c"), "--config", '{"dimm": 3}']) == 2
    assert "['dimm'] are not fields of LATConfig" in capsys.readouterr().err
