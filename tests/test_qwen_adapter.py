"""The Qwen2.5-VL backbone adapter with a tiny random-initialised model built from a config (fully offline)."""

from __future__ import annotations

import pytest
import torch

pytest.importorskip("transformers")

from models.policy.config import ViVLAConfig  # noqa: E402
from models.policy.data import collate, to_model  # noqa: E402
from models.policy.inference import ViVLAPolicy  # noqa: E402
from models.policy.losses import compute_losses, plan_for  # noqa: E402
from models.policy.lora import LoRALinear  # noqa: E402
from models.policy.model import ViVLA  # noqa: E402
from models.policy.qwen_backbone import QwenBackbone, tiny_qwen_config  # noqa: E402
from models.policy.synthetic import SyntheticConfig, SyntheticPairs  # noqa: E402

torch.set_num_threads(1)
COUNTS = {"demo_lat": 16, "agent_lat": 4, "act": 8}


def qwen_cfg(**kw) -> ViVLAConfig:
    base = dict(
        backbone="qwen2_5_vl",
        qwen_config=tiny_qwen_config(hidden_size=64, layers=2),
        dim=64,
        heads=4,
        max_n=32,
        tokens_per_frame=2,
    )
    base.update(kw)
    return ViVLAConfig(**base)


@pytest.fixture(scope="module")
def data():
    ds = SyntheticPairs(SyntheticConfig(num_samples=2, instruction="push it"))
    return to_model(collate([ds[0], ds[1]]))


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return ViVLA(qwen_cfg()).eval()


def test_adapter_wraps_the_qwen_language_model(model):
    assert isinstance(model.backbone, QwenBackbone)
    assert type(model.backbone.lm).__name__ == "Qwen2_5_VLTextModel"
    assert model.backbone.lm.config.hidden_size == 64 and len(model.backbone.lm.layers) == 2


def test_forward_pass_and_loss_backward(model, data):
    inp, tg = data
    model.train()
    loss, m = compute_losses(model, inp, tg, mode="full", masking=True)
    loss.backward()
    model.eval()
    assert torch.isfinite(loss) and "loss_action" in m and "loss_localization" in m
    g = model.backbone.lm.layers[0].self_attn.q_proj.weight.grad
    assert g is not None and g.abs().sum() > 0  # gradients reach the Qwen weights
    model.zero_grad(set_to_none=True)
    out = model.forward_outputs(inp, plan_for(model, "full", tg), "full")
    assert out["act"].shape == (2, 8, 8) and out["demo_lat_logits"].shape == (2, 16, 16)


def test_custom_mask_reaches_qwen_attention(model, data):
    """The non-causal pattern is used: prefix outputs do not depend on blocks; query outputs do depend on later
    queries of their own block (bidirectional), which Qwen's default causal mask would forbid."""
    inp, tg = data
    plan = plan_for(model, "full", tg)
    a = model.forward_outputs(inp, plan, "full")
    b = model.forward_outputs(inp, [("demo_lat", 16)], "full")
    torch.testing.assert_close(a["h_eop"], b["h_eop"], rtol=0, atol=1e-5)
    # prefix tokens at the start (demo) see the text/obs after them: bidirectional prefix
    with torch.no_grad():
        seq, _ = model.build_prefix(inp, True, True)
        x, valid, seg = seq.tensors()
        from models.policy.sequence import attention_mask

        h1, _ = model.backbone(x, attention_mask(seg, valid, False))
        x2 = x.clone()
        x2[:, -2] += 1.0  # change a late prefix token
        h2, _ = model.backbone(x2, attention_mask(seg, valid, False))
    assert not torch.allclose(h1[:, 0], h2[:, 0])  # an early token saw the change: not causal


def test_no_leakage_and_cached_decoding(model, data):
    inp, tg = data
    t = type(tg)(**vars(tg))
    t.actions = tg.actions + 5.0
    t.agent_latents = (tg.agent_latents + 1) % 16
    a = model.forward_outputs(inp, plan_for(model, "full", tg), "full", targets=tg)
    b = model.forward_outputs(inp, plan_for(model, "full", tg), "full", targets=t)
    assert torch.equal(a["act"], b["act"]) and torch.equal(a["agent_lat_logits"], b["agent_lat_logits"])
    cached = model.decode(inp, "parallel", COUNTS, use_cache=True)
    plain = model.decode(inp, "parallel", COUNTS, use_cache=False)
    torch.testing.assert_close(cached.actions, plain.actions, rtol=1e-4, atol=1e-4)
    assert torch.equal(cached.agent_latents, plain.agent_latents)
    st = model.prefill(inp)
    fork = st.fork()  # a cloned cache decodes the same block independently
    torch.testing.assert_close(
        model.decode_block(st, "act", 8, "parallel"), model.decode_block(fork, "act", 8, "parallel"), rtol=0, atol=1e-6
    )
    ar_c = model.decode(inp, "autoregressive", COUNTS, use_cache=True)
    ar_p = model.decode(inp, "autoregressive", COUNTS, use_cache=False)
    assert torch.equal(ar_c.demo_latents, ar_p.demo_latents)
    torch.testing.assert_close(ar_c.actions, ar_p.actions, rtol=1e-4, atol=1e-4)


def test_lora_on_qwen_and_checkpoint_round_trip(tmp_path, data):
    torch.manual_seed(1)
    m = ViVLA(qwen_cfg())
    names = m.post_training_mode(rank=2)
    assert any(isinstance(x, LoRALinear) for x in m.backbone.lm.modules())
    assert all("lora_" in n or n.startswith("action_decoder.") for n in names)
    with torch.no_grad():
        for x in m.backbone.modules():
            if isinstance(x, LoRALinear):
                x.lora_b.normal_(std=0.1)
    pol = ViVLAPolicy(m)
    pol.save(tmp_path / "q")
    back = ViVLAPolicy.from_checkpoint(tmp_path / "q")
    inp, _ = data
    assert torch.equal(m.eval().decode(inp, counts=COUNTS).actions, back.model.decode(inp, counts=COUNTS).actions)


def test_qwen_config_validation():
    with pytest.raises(ValueError, match="qwen_path"):
        ViVLAConfig(backbone="qwen2_5_vl")
