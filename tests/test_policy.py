"""ViVLA policy: shapes, no leakage of parallel decoding, overfitting, checkpoints, AR variant, inference API."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from models.policy.config import ViVLAConfig
from models.policy.data import collate, to_model
from models.policy.inference import ViVLAPolicy
from models.policy.losses import compute_losses, localization_target, plan_for
from models.policy.lora import LoRALinear
from models.policy.model import ViVLA
from models.policy.sequence import attention_mask
from models.policy.synthetic import SyntheticConfig, SyntheticPairs

torch.set_num_threads(1)


def small_cfg(**kw) -> ViVLAConfig:
    base = dict(dim=64, depth=2, heads=4, max_n=32, tokens_per_frame=2)
    base.update(kw)
    return ViVLAConfig(**base)


def batch(n=4, seed=0, instruction="", **kw):
    ds = SyntheticPairs(SyntheticConfig(num_samples=n, seed=seed, instruction=instruction, **kw))
    return to_model(collate([ds[i] for i in range(n)]))


@pytest.fixture(scope="module")
def data():
    return batch(4)


# ------------------------------------------------------------------------------------------------ config
@pytest.mark.parametrize(
    "field,value",
    [
        ("mask_time_max", 0.7),
        ("p_demo_only", 1.5),
        ("backbone", "gpt"),
        ("decoding", "beam"),
        ("chunk_size", 0),
        ("dim", 130),
    ],
)
def test_config_rejects_bad_values_quoting_them(field, value):
    with pytest.raises(ValueError, match=repr(value) if isinstance(value, str) else str(value)):
        ViVLAConfig(**{field: value})


def test_config_json_round_trip():
    cfg = ViVLAConfig.paper()
    back = ViVLAConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert back == cfg and back.vision.dim == 768


# ------------------------------------------------------------------------------------------------ shapes
@pytest.mark.parametrize("with_demo", [True, False])
@pytest.mark.parametrize("instruction", ["", "push the red block"])
@pytest.mark.parametrize("masking", [True, False])
def test_shapes_for_every_input_combination(with_demo, instruction, masking):
    torch.manual_seed(0)
    cfg = small_cfg()
    model = ViVLA(cfg).train()
    inp, tg = batch(3, instruction=instruction)
    if not with_demo:
        inp.demo = inp.demo_time = inp.demo_len = None
    B, K, k, A = 3, cfg.codebook_size, cfg.chunk_size, cfg.action_dim
    modes = ["full", "demo_only", "no_demo"] if with_demo else ["no_demo"]
    for mode in modes:
        loss, m = compute_losses(model, inp, tg, mode=mode, masking=masking)
        assert torch.isfinite(loss) and m["mode_" + mode] == 1.0
        loss.backward()
        out = model.forward_outputs(
            inp,
            plan_for(model, mode, tg),
            mode,
            time_ratio=0.5 if masking else 0.0,
            space_ratio=0.5 if masking else 0.0,
        )
        if mode != "no_demo":
            assert out["demo_lat_logits"].shape == (B, tg.demo_latents[0].numel(), K)
        if mode != "demo_only":
            assert out["agent_lat_logits"].shape == (B, cfg.num_latent_tokens, K)
            assert out["act"].shape == (B, k, A)
            assert out["progress_logit"].shape == (B,)
        else:
            assert "act" not in out and out["progress_logit"] is None
        if with_demo and mode != "no_demo":
            Tk = out["info"]["demo_time"].shape[1]
            assert out["info"]["demo_tokens"].shape == (B, Tk * cfg.tokens_per_frame, cfg.dim)
            if not masking:
                assert Tk == inp.demo.shape[1]  # no frame dropped without masking
    model.eval()
    dec = model.decode(inp, counts={"demo_lat": 16, "agent_lat": 4, "act": k})
    assert dec.actions.shape == (B, k, A) and dec.agent_latents.shape == (B, 4)
    assert (dec.demo_latents is not None) == with_demo
    assert ((dec.progress >= 0) & (dec.progress <= 1)).all()


def test_observation_patch_tokens_reach_the_backbone(tmp_path, data):
    """obs_patch_tokens: the agentview's patch tokens follow the pooled camera tokens, get gradients, and the option
    survives a checkpoint."""
    torch.manual_seed(0)
    cfg = small_cfg(obs_patch_tokens=True)
    model = ViVLA(cfg).eval()
    inp, tg = data
    obs = model.encode_observation(inp)
    P, Np = cfg.tokens_per_frame, cfg.vision.num_patches
    assert obs.shape == (inp.batch, 2 * P + 1 + Np, cfg.dim)
    assert ViVLA(small_cfg()).encode_observation(inp).shape == (inp.batch, 2 * P + 1, cfg.dim)
    loss, _ = compute_losses(model.train(), inp, tg, mode="full", masking=False)
    loss.backward()
    assert model.obs_encoder.patch_proj.weight.grad.abs().sum() > 0
    pol = ViVLAPolicy(model.eval())
    pol.save(tmp_path / "p")
    assert ViVLAPolicy.from_checkpoint(tmp_path / "p").model.cfg.obs_patch_tokens is True


def test_spatial_keypoints_find_a_coloured_blob():
    """A red detector (hand-set weights) -> its keypoint sits on the red blob, in [-1, 1] image coordinates."""
    from models.policy.encoders import SpatialKeypoints

    kp = SpatialKeypoints(2, 8, hidden=4)
    with torch.no_grad():
        for m in kp.net:
            if isinstance(m, torch.nn.Conv2d):
                m.weight.zero_()
                m.bias.zero_()
        kp.net[0].weight[0, :, 1, 1] = torch.tensor([10.0, -10.0, -10.0])  # red minus green and blue
        kp.net[2].weight[0, 0] = 1.0
        kp.net[4].weight[0, 0] = 20.0
        kp.log_temperature.fill_(-1.0)
    img = torch.zeros(2, 3, 64, 64)
    img[0, 0, 8:12, 40:44] = 1.0  # red blob at x ~ 42/63, y ~ 10/63
    img[1, 0, 50:54, 4:8] = 1.0
    f = kp.net(F.adaptive_avg_pool2d(img, 32) * 2 - 1)
    assert f.shape == (2, 2, 32, 32)
    xy = []
    for b in range(2):  # the soft-argmax as the module computes it
        prob = (f[b, 0].flatten() / kp.log_temperature.exp()).softmax(0).view(32, 32)
        g = torch.linspace(-1, 1, 32)
        xy.append(((prob.sum(0) * g).sum().item(), (prob.sum(1) * g).sum().item()))
    assert xy[0][0] == pytest.approx(2 * 41.5 / 63 - 1, abs=0.08) and xy[0][1] == pytest.approx(
        2 * 9.5 / 63 - 1, abs=0.08
    )
    assert xy[1][0] == pytest.approx(2 * 5.5 / 63 - 1, abs=0.08) and xy[1][1] == pytest.approx(
        2 * 51.5 / 63 - 1, abs=0.08
    )
    out = kp(img)
    assert out.shape == (2, 2, 8) and torch.isfinite(out).all()
    # the token moves with the blob: the two images give different keypoint tokens for the red detector
    assert not torch.allclose(out[0, 0], out[1, 0])
    cfg = small_cfg(obs_keypoints=3)
    inp, _ = batch(2)
    assert ViVLA(cfg).encode_observation(inp).shape == (2, 2 * cfg.tokens_per_frame + 1 + 2 * 3, cfg.dim)
    with pytest.raises(ValueError, match="obs_keypoints"):
        small_cfg(obs_keypoints=-1)


def test_delta_action_mode_is_relative_to_the_current_joints(data):
    torch.manual_seed(0)
    inp, tg = data
    model = ViVLA(small_cfg(action_mode="delta")).eval()
    d = tg.actions - inp.proprio[:, None, :8]
    model.set_normalization(d.flatten(0, 1), inp.proprio)
    z = model.normalize_actions(tg.actions, inp.proprio)
    torch.testing.assert_close(model.denormalize_actions(z, inp.proprio), tg.actions)
    assert z.abs().mean() < 5  # deltas normalised by delta statistics
    # the same network output means "the same motion" from wherever the arm is
    dec = model.decode(inp, counts={"demo_lat": 16, "agent_lat": 4, "act": 8})
    inp2 = type(inp)(**{**inp.__dict__, "proprio": inp.proprio + 0.1})
    dec2 = model.decode(inp2, counts={"demo_lat": 16, "agent_lat": 4, "act": 8})
    assert not torch.allclose(dec.actions, dec2.actions)
    with pytest.raises(ValueError, match="delta"):
        model.normalize_actions(tg.actions)
    with pytest.raises(ValueError, match="action_mode"):
        small_cfg(action_mode="velocity")
    # without proprio as an input, the network's output does not depend on the joints (only the delta base does)
    blind = ViVLA(small_cfg(action_mode="delta", use_proprio=False)).eval()
    blind.set_normalization(d.flatten(0, 1), inp.proprio)
    a1 = blind.decode(inp, counts={"demo_lat": 16, "agent_lat": 4, "act": 8}).actions
    a2 = blind.decode(inp2, counts={"demo_lat": 16, "agent_lat": 4, "act": 8}).actions
    torch.testing.assert_close(a2 - a1, torch.full_like(a1, 0.1), rtol=0, atol=1e-5)


def test_future_flow_head():
    torch.manual_seed(0)
    model = ViVLA(small_cfg(future_flow=True)).train()
    inp, tg = batch(2)
    assert tg.next_agentview is not None
    loss, m = compute_losses(model, inp, tg, mode="full", masking=False)
    loss.backward()
    assert m["loss_flow"] > 0 and model.flow_head.weight.grad.abs().sum() > 0
    _, m0 = compute_losses(ViVLA(small_cfg()), inp, tg, mode="full", masking=False)
    assert "loss_flow" not in m0  # off by default


def test_masking_keeps_original_time_codes():
    torch.manual_seed(0)
    model = ViVLA(small_cfg())
    inp, _ = batch(2)
    gen = torch.Generator().manual_seed(3)
    tok, t = model.encode_demo(inp.demo, inp.demo_time, time_ratio=0.5, space_ratio=0.5, generator=gen)
    assert t.shape == (2, 4) and tok.shape == (2, 4 * 2, 64)
    assert (t[:, 1:] > t[:, :-1]).all() and t.max() <= 7 and t.dtype == torch.float32
    assert not torch.equal(t[0], torch.arange(4.0))  # real frame indices, not renumbered 0..3 (seeded draw)


def test_mixed_instructions_in_one_batch():
    model = ViVLA(small_cfg()).eval()
    inp, tg = batch(2)
    inp.instruction = ["open the drawer", None]
    loss, _ = compute_losses(model, inp, tg, mode="full", masking=False)
    assert torch.isfinite(loss)


# ------------------------------------------------------------------------------------------------ no leakage
def perturbed(tg, cfg):
    g = torch.Generator().manual_seed(123)
    t = type(tg)(**vars(tg))
    t.demo_latents = torch.randint(0, cfg.codebook_size, tg.demo_latents.shape, generator=g)
    t.agent_latents = torch.randint(0, cfg.codebook_size, tg.agent_latents.shape, generator=g)
    t.actions = tg.actions + torch.randn(tg.actions.shape, generator=g)
    return t


@pytest.mark.parametrize("decoding,leaks", [("parallel", False), ("autoregressive", True)])
def test_ground_truth_actions_do_not_leak_into_parallel_outputs(data, decoding, leaks):
    """Changing the ground-truth latent/action inputs must not change a parallel-decoded batch's outputs; the
    teacher-forced AR variant (the control) does change, which shows the check can detect leakage."""
    torch.manual_seed(0)
    cfg = small_cfg(decoding=decoding)
    model = ViVLA(cfg).eval()
    inp, tg = data
    plan = plan_for(model, "full", tg)
    a = model.forward_outputs(inp, plan, "full", targets=tg)
    b = model.forward_outputs(inp, plan, "full", targets=perturbed(tg, cfg))
    keys = ("demo_lat_logits", "agent_lat_logits", "act")
    same = all(torch.equal(a[k], b[k]) for k in keys) and all(
        torch.equal(x[2], y[2]) for x, y in zip(a["start_logits"], b["start_logits"])
    )
    assert same != leaks
    assert torch.equal(a["h_eop"], b["h_eop"])  # the prefix never sees any block, in either variant


def test_attention_pattern():
    seg = torch.tensor([0, 0, 0, 1, 1, 1, 2, 2])
    valid = torch.ones(1, 8, dtype=torch.bool)
    valid[0, 2] = False  # a padding key
    par = attention_mask(seg, valid, causal_blocks=False)[0]
    ar = attention_mask(seg, valid, causal_blocks=True)[0]
    assert not par[:3, 3:].any()  # prefix never attends to a START / query token
    assert par[3:, :2].all() and not par[3:, 2].any()  # blocks read the prefix, not its padding
    assert par[3:6, 3:6].all() and not par[3:6, 6:].any()  # bidirectional inside a block, blind to later ones
    assert par[6:, 3:].all()  # the action block reads the latent block
    assert not ar[3, 4] and ar[4, 3] and ar[5, 4] and not ar[6, 7]  # AR: causal inside a block
    assert par[2, 2]  # even a padding token sees itself (no empty row)


def test_prefix_encoding_independent_of_decoded_blocks(data):
    torch.manual_seed(0)
    model = ViVLA(small_cfg()).eval()
    inp, tg = data
    a = model.forward_outputs(inp, [("agent_lat", 4)], "full")["h_eop"]
    b = model.forward_outputs(inp, plan_for(model, "full", tg), "full")["h_eop"]
    torch.testing.assert_close(a, b, rtol=0, atol=1e-5)


# ------------------------------------------------------------------------------------------------ learning
def test_overfits_a_handful_of_pairs():
    torch.manual_seed(0)
    cfg = small_cfg()
    model = ViVLA(cfg)
    inp, tg = batch(4, seed=1)
    model.set_normalization(tg.actions.flatten(0, 1), inp.proprio)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    model.train()
    first = None
    for step in range(200):
        loss, m = compute_losses(model, inp, tg, mode="full", masking=False)
        first = first or m
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()
    _, m = compute_losses(model, inp, tg, mode="full", masking=False)
    assert m["loss"] < 0.05 < first["loss"], (first, m)  # all objectives together, near zero
    assert m["loss_latent"] < 0.05 < first["loss_latent"], (first, m)
    assert m["loss_action"] < 0.1 < first["loss_action"], (first, m)
    assert m["acc_demo_lat"] == 1.0 and m["acc_agent_lat"] == 1.0
    dec = model.decode(inp)  # block lengths from the START tokens, now learnt
    assert dec.counts == {"demo_lat": 16, "agent_lat": 4, "act": cfg.chunk_size}
    assert torch.equal(dec.agent_latents, tg.agent_latents)
    err = (dec.actions - tg.actions).abs() / model.action_scale  # de-normalised chunk in joint units
    assert err.mean() < 0.1


def test_localization_target_points_at_the_agents_time(data):
    inp, tg = data
    info = {"demo_time": torch.tensor([[0.0, 2.0, 5.0, 7.0]] * 4)}
    tg2 = type(tg)(**vars(tg))
    tg2.progress = torch.tensor([0.0, 0.3, 0.7, 1.0])
    idx = localization_target(info, inp, tg2, torch.full((4,), 8.0))
    assert idx.tolist() == [0, 1, 2, 3]


# ------------------------------------------------------------------------------------------------ AR variant
def test_autoregressive_variant_shapes_and_kv_cache(data):
    torch.manual_seed(0)
    cfg = small_cfg(decoding="autoregressive")
    model = ViVLA(cfg).eval()
    inp, tg = data
    out = model.forward_outputs(inp, plan_for(model, "full", tg), "full", targets=tg)
    assert out["act"].shape == (4, cfg.chunk_size, 8) and out["agent_lat_logits"].shape == (4, 4, 16)
    counts = {"demo_lat": 16, "agent_lat": 4, "act": cfg.chunk_size}
    cached = model.decode(inp, counts=counts, use_cache=True)
    plain = model.decode(inp, counts=counts, use_cache=False)
    assert torch.equal(cached.demo_latents, plain.demo_latents)
    assert torch.equal(cached.agent_latents, plain.agent_latents)
    torch.testing.assert_close(cached.actions, plain.actions, rtol=1e-4, atol=1e-5)
    par_c = model.decode(inp, "parallel", counts, use_cache=True)
    par_p = model.decode(inp, "parallel", counts, use_cache=False)
    torch.testing.assert_close(par_c.actions, par_p.actions, rtol=1e-4, atol=1e-5)


def test_teacher_forcing_matches_greedy_decoding(data):
    """AR training pass fed with its own greedy outputs reproduces the KV-cached decoder's predictions."""
    torch.manual_seed(0)
    model = ViVLA(small_cfg(decoding="autoregressive")).eval()
    inp, tg = data
    dec = model.decode(inp, counts={"demo_lat": 16, "agent_lat": 4, "act": 8})
    t = type(tg)(**vars(tg))
    t.demo_latents = dec.demo_latents.view(4, 4, 4)
    t.agent_latents = dec.agent_latents
    t.actions = dec.actions
    out = model.forward_outputs(inp, plan_for(model, "full", t), "full", targets=t)
    assert torch.equal(out["demo_lat_logits"].argmax(-1), dec.demo_latents)
    assert torch.equal(out["agent_lat_logits"].argmax(-1), dec.agent_latents)
    torch.testing.assert_close(model.denormalize_actions(out["act"]), dec.actions, rtol=1e-4, atol=1e-4)


# ------------------------------------------------------------------------------------------------ checkpoints
def test_save_load_round_trip_gives_identical_outputs(tmp_path, data):
    torch.manual_seed(0)
    model = ViVLA(small_cfg())
    inp, tg = data
    model.set_normalization(tg.actions.flatten(0, 1) * 3 + 1, inp.proprio)
    pol = ViVLAPolicy(model)
    s = SyntheticPairs(SyntheticConfig(num_samples=1, seed=5))[0]
    obs = {"agentview": s["agent_agentview"], "wrist": s["agent_wrist"], "joint_positions": s["proprio"]}
    golden = pol.predict_chunk(s["demo_frames"], obs, "push", counts={"demo_lat": 16, "agent_lat": 4, "act": 8})
    pol.save(tmp_path / "ckpt", meta={"step": 7})
    assert not list((tmp_path / "ckpt").glob("*.pt")) and (tmp_path / "ckpt" / "model.safetensors").is_file()
    back = ViVLAPolicy.from_checkpoint(tmp_path / "ckpt")
    again = back.predict_chunk(s["demo_frames"], obs, "push", counts={"demo_lat": 16, "agent_lat": 4, "act": 8})
    np.testing.assert_array_equal(golden.chunk, again.chunk)
    np.testing.assert_array_equal(golden.demo_latents, again.demo_latents)
    assert golden.progress == again.progress and back.meta["step"] == 7
    torch.testing.assert_close(back.model.action_scale, model.action_scale, rtol=0, atol=0)
    assert back.meta["normalization"]["action_loc"] == pytest.approx(model.action_loc.tolist())


def test_lora_checkpoint_round_trip(tmp_path, data):
    torch.manual_seed(0)
    model = ViVLA(small_cfg(lora_rank=4))
    assert any(isinstance(m, LoRALinear) for m in model.backbone.modules())
    with torch.no_grad():
        for m in model.backbone.modules():
            if isinstance(m, LoRALinear):
                m.lora_b.normal_()
    pol = ViVLAPolicy(model)
    pol.save(tmp_path / "c")
    back = ViVLAPolicy.from_checkpoint(tmp_path / "c")
    inp, _ = data
    c = {"demo_lat": 16, "agent_lat": 4, "act": 8}
    assert torch.equal(model.eval().decode(inp, counts=c).actions, back.model.decode(inp, counts=c).actions)


def test_vision_encoder_loads_visaflow_phi_weights(tmp_path, data):
    from models.checkpoint import CheckpointError, save_checkpoint
    from models.vit import ViT, ViTConfig

    torch.manual_seed(0)
    model = ViVLA(small_cfg()).eval()
    phi = ViT(model.cfg.vision)
    save_checkpoint(tmp_path / "visaflow", {f"phi.{k}": v for k, v in phi.state_dict().items()}, {}, {})
    model.load_vision_encoder(tmp_path / "visaflow")
    x = data[0].agentview
    torch.testing.assert_close(model.frames.vision(x), phi(x), rtol=0, atol=0)
    with pytest.raises(CheckpointError, match="wrong shape"):
        model.load_vision_encoder(ViT(ViTConfig(img_size=64, patch_size=16, dim=32, depth=2, heads=4)))


# ------------------------------------------------------------------------------------------------ post-training
def test_post_training_trains_lora_and_decoder_only(data):
    torch.manual_seed(0)
    model = ViVLA(small_cfg()).eval()
    inp, tg = data
    c = {"demo_lat": 16, "agent_lat": 4, "act": 8}
    before = model.decode(inp, counts=c).actions
    names = model.post_training_mode(rank=4)
    assert names and all("lora_" in n or n.startswith("action_decoder.") for n in names)
    assert any(n.startswith("action_decoder.") for n in names) and any("lora_" in n for n in names)
    torch.testing.assert_close(model.decode(inp, counts=c).actions, before, rtol=0, atol=1e-6)  # B = 0 at start
    frozen = {n: p.detach().clone() for n, p in model.named_parameters() if not p.requires_grad}
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-2)
    model.train()
    for _ in range(3):
        loss, _ = compute_losses(model, inp, tg, mode="full", masking=False)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert all(torch.equal(p, frozen[n]) for n, p in model.named_parameters() if n in frozen)
    assert not torch.equal(model.eval().decode(inp, counts=c).actions, before)


# ------------------------------------------------------------------------------------------------ inference API
def test_predict_chunk_api_and_demo_cache():
    torch.manual_seed(0)
    pol = ViVLAPolicy(ViVLA(small_cfg()), device="cpu")
    s = SyntheticPairs(SyntheticConfig(num_samples=1))[0]
    q9 = np.r_[s["proprio"], s["proprio"][7]]
    obs = {"agentview": s["agent_agentview"], "wrist": s["agent_wrist"], "joint_positions": q9}
    p1 = pol.predict_chunk(s["demo_frames"], obs, "push")
    p2 = pol.predict_chunk(s["demo_frames"].copy(), dict(obs, joint_positions=s["proprio"]), "push")
    assert p1.chunk.shape == (8, 8) and p1.chunk.dtype == np.float64 and p1.agent_latents.dtype == np.int64
    assert not p1.demo_cached and p2.demo_cached  # same bytes -> cached encoding
    np.testing.assert_array_equal(p1.chunk, p2.chunk)  # 9 joints (2 fingers) == 8 (gripper channel)
    assert 0.0 <= p1.progress <= 1.0
    p3 = pol.predict_chunk(None, obs)
    assert p3.demo_latents is None and p3.chunk.shape == (8, 8)
    long_demo = np.repeat(s["demo_frames"], 5, axis=0)  # 40 frames > max_demo_frames: subsampled
    assert pol.predict_chunk(long_demo, obs).chunk.shape == (8, 8)
    for bad, what in [
        ((s["demo_frames"].astype(np.float32), obs), "demo must be uint8"),
        ((None, dict(obs, wrist=s["agent_wrist"][..., :2])), "wrist"),
        ((None, dict(obs, joint_positions=[0.0] * 5)), "joint_positions"),
        ((None, dict(obs, joint_positions=[float("nan")] * 8)), "finite"),
        ((None, {"agentview": s["agent_agentview"]}), "missing"),
    ]:
        with pytest.raises(ValueError, match=what):
            pol.predict_chunk(*bad)


def test_cuda_request_without_cuda_is_a_clear_error():
    if torch.cuda.is_available():
        pytest.skip("CUDA present")
    with pytest.raises(ValueError, match="CUDA is not available"):
        ViVLAPolicy(ViVLA(small_cfg()), device="cuda")


# ------------------------------------------------------------------------------------------------ CLI
def test_train_cli_checkpoints_metrics_and_resume(tmp_path):
    from models import train_policy

    p = argparse.ArgumentParser()
    train_policy.add_arguments(p)
    cfg = json.dumps({"dim": 64, "depth": 1, "heads": 4, "max_n": 32, "tokens_per_frame": 2})
    argv = [
        "--out",
        str(tmp_path),
        "--steps",
        "4",
        "--batch-size",
        "2",
        "--num-samples",
        "8",
        "--log-every",
        "2",
        "--ckpt-every",
        "2",
        "--no-progress",
        "--config",
        cfg,
        "--eval-samples",
        "4",
        "--aug-shift",
        "2",
    ]
    assert train_policy.main(p.parse_args(argv)) == 0
    assert (tmp_path / "step_000002" / "model.safetensors").is_file()
    meta = json.loads((tmp_path / "last" / "config.json").read_text())["meta"]
    assert meta["step"] == 4 and meta["seed"] == 0 and "normalization" in meta and meta["git_revision"]
    argv[argv.index("4")] = "6"
    assert train_policy.main(p.parse_args(argv + ["--resume"])) == 0
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    train = [r for r in rows if "kind" not in r]
    evals = [r for r in rows if r.get("kind") == "eval"]
    gates = [r for r in rows if r.get("kind") == "gate"]
    assert [r["step"] for r in train] == [2, 4, 6] and all(np.isfinite(r["loss"]) for r in train)
    assert [r["step"] for r in evals] == [4, 6] and all(np.isfinite(r["eval_action_mae"]) for r in evals)
    assert [r["step"] for r in gates] == [2, 4, 6]  # held-out gates at every checkpoint, for the curves
    assert all(np.isfinite(r["eval_action_mae_no_demo_no_instruction"]) for r in gates + evals)
    assert (tmp_path / "curves.png").stat().st_size > 1000
    assert json.loads((tmp_path / "last" / "config.json").read_text())["meta"]["step"] == 6
    # a warm start records where it started (and a resume of it keeps that record)
    warm = tmp_path / "warm"
    argv2 = [
        "--out",
        str(warm),
        "--steps",
        "2",
        "--batch-size",
        "2",
        "--num-samples",
        "8",
        "--no-progress",
        "--eval-samples",
        "0",
        "--ckpt-every",
        "2",
        "--init",
        str(tmp_path / "last"),
    ]
    assert train_policy.main(p.parse_args(argv2)) == 0
    init = json.loads((warm / "last" / "config.json").read_text())["meta"]["init"]
    assert (
        init["step"] == 6 and init["path"] == str(tmp_path / "last") and init["git_revision"] and init["init"] is None
    )
    argv2[argv2.index("2")] = "4"
    assert train_policy.main(p.parse_args(argv2[:-2] + ["--resume"])) == 0
    meta = json.loads((warm / "last" / "config.json").read_text())["meta"]
    assert meta["step"] == 4 and meta["init"] == init


def test_learning_rate_warmup_then_constant_or_cosine():
    from models import train_policy

    p = argparse.ArgumentParser()
    train_policy.add_arguments(p)
    const = p.parse_args(["--lr", "1e-3", "--warmup", "10", "--steps", "110"])
    cos = p.parse_args(
        ["--lr", "1e-3", "--warmup", "10", "--steps", "110", "--lr-schedule", "cosine", "--min-lr-ratio", "0.1"]
    )
    for a in (const, cos):
        assert train_policy.learning_rate(a, 0) == pytest.approx(1e-4) and train_policy.learning_rate(a, 9) == 1e-3
    assert train_policy.learning_rate(const, 109) == 1e-3
    lrs = [train_policy.learning_rate(cos, s) for s in range(10, 111)]
    assert all(b <= a for a, b in zip(lrs, lrs[1:]))  # monotone decay
    assert lrs[50] == pytest.approx(0.55e-3) and lrs[-1] == pytest.approx(1e-4)


def test_random_shift_translates_each_sample_and_keeps_a_video_rigid():
    import itertools

    import torch.nn.functional as F

    from models.policy.augment import augment_inputs, random_shift

    x = torch.rand(4, 3, 3, 10, 10)  # [B, T, C, H, W]
    y = random_shift(x, 2, torch.Generator().manual_seed(1))
    assert y.shape == x.shape
    padded = F.pad(x.reshape(12, 3, 10, 10), (2, 2, 2, 2), mode="replicate").reshape(4, 3, 3, 14, 14)
    offsets = []
    for b in range(4):  # every video is one crop of its padded frames: the same offset for all T frames
        hits = [
            (dy, dx)
            for dy, dx in itertools.product(range(5), repeat=2)
            if torch.equal(padded[b, :, :, dy : dy + 10, dx : dx + 10], y[b])
        ]
        assert hits, f"sample {b} is not a rigid shift of its input"
        offsets.append(hits[0])
    assert len(set(offsets)) > 1  # offsets differ between samples
    assert torch.equal(random_shift(x[:, 0], 0), x[:, 0])
    with pytest.raises(ValueError, match="shape"):
        random_shift(torch.rand(3, 10, 10), 2)
    inp, _ = batch(2, img_size=32)
    before = inp.agentview.clone()
    augment_inputs(inp, 3, torch.Generator().manual_seed(0))
    assert inp.agentview.shape == before.shape and not torch.equal(inp.agentview, before)


@pytest.mark.slow
def test_paper_preset_builds_and_runs():
    cfg = ViVLAConfig.paper()
    model = ViVLA(cfg).eval()
    inp, _ = batch(1, img_size=64)
    dec = model.decode(inp, counts={"demo_lat": 16, "agent_lat": 4, "act": cfg.chunk_size})
    assert dec.actions.shape == (1, cfg.chunk_size, 8)


def test_demo_gates_on_a_multi_task_layout(tmp_path):
    """The held-out gates: demo swapped for another task's demo valid in the same layout, first-chunk heading."""
    from models import train_policy
    from models.dataset import Demo, PolicyDataset
    from vivla_ros import constants as C

    rng = np.random.default_rng(0)
    S = small_cfg().vision.img_size

    def demo(task, emb, seed, scene, T=12):
        img = rng.integers(0, 255, (T, S, S, 3), dtype=np.uint8)
        q = (np.asarray(C.Q_HOME) + np.cumsum(rng.normal(0, 0.01, (T, 7)), 0)).astype(np.float32)
        acts = np.concatenate([q, np.full((T, 1), 0.02, np.float32)], 1) if emb == "panda" else None
        return Demo(
            f"{task}/demo_{seed}",
            task,
            f"touch the {task} cube",
            emb,
            seed,
            img,
            img if emb == "panda" else None,
            q,
            np.full(T, 0.02, np.float32),
            acts,
            scene_tasks=scene,
        )

    scene = ("a", "b")
    demos = [
        demo("a", "panda", 1, scene),
        demo("b", "panda", 1, scene),
        demo("a", "ur5", 2, scene),
        demo("b", "ur5", 3, scene),
    ]
    ds = PolicyDataset(tmp_path, chunk_size=small_cfg().chunk_size, demo_frames=4, demos=demos, p_drop_instruction=0.0)
    model = ViVLA(small_cfg())
    model.set_normalization(
        torch.randn(32, 8) * 0.1 + torch.tensor(list(C.Q_HOME) + [0.02]),
        torch.randn(32, 8) * 0.1 + torch.tensor(list(C.Q_HOME) + [0.02]),
    )
    ev = train_policy.evaluate(model, ds, "cpu", batch_size=4, max_samples=8)
    for k in (
        "eval_action_mae",
        "eval_action_mae_no_instruction",
        "eval_action_mae_no_demo",
        "eval_action_mae_no_demo_no_instruction",
        "demo_swap_sensitivity",
        "first_chunk_direction_error_deg",
    ):
        assert np.isfinite(ev[k]), k
    assert ev["demo_swap_pairs"] == 8 and ev["first_chunk_episodes"] == 2
    assert ev["demo_swap_sensitivity"] > 0 and ev["reads_demo"] == (ev["demo_swap_sensitivity"] >= 1e-3)
    assert 0.0 <= ev["first_chunk_direction_error_deg"] <= 180.0
    # the swapped demo is the other task's, never the agent's own
    a, _ = ds.index[0]
    e = ds.swap_expert(a, np.random.default_rng(1))
    assert ds.demos[e].task != ds.demos[a].task
