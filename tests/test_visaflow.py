"""ViSA-Flow: grounding mask sources, LK tracking, Eq. 1-2 amplification, preprocessor, encoder and checkpoints."""

from __future__ import annotations

import numpy as np
import pytest

from models.synthetic import SEG_MANIPULATOR, SEG_OBJECT, make_video
from models.visaflow import (
    PointTracker,
    SaliencyMaskSource,
    SamMaskSource,
    SegmentationMaskSource,
    ViSAFlowPreprocessor,
)
from models.visaflow.amplify import amplification_mask, amplify


# ------------------------------------------------------------------ grounding
def test_segmentation_mask_source_ids_and_mujoco_layout():
    seg = np.zeros((8, 10), np.int32)
    seg[1:3, 2:4] = 5
    seg[5, 5] = 7
    seg[6, 6] = 9
    src = SegmentationMaskSource([5, 7])
    m = src.mask(None, seg)
    assert m.dtype == bool and m.shape == (8, 10)
    assert m.sum() == 5 and m[1, 2] and m[5, 5] and not m[6, 6]
    mj = np.stack([seg, np.ones_like(seg)], axis=-1)  # MuJoCo render: [H, W, 2] (id, type)
    assert np.array_equal(src.mask(None, mj), m)
    assert SegmentationMaskSource([7], dilate=1).mask(None, seg).sum() == 9
    with pytest.raises(ValueError, match="segmentation id image"):
        src.mask(np.zeros((8, 10, 3), np.uint8))
    with pytest.raises(ValueError, match="at least one id"):
        SegmentationMaskSource([])


def test_saliency_source_finds_moving_coloured_manipulator():
    v = make_video(4, 96, embodiment=0, motions=[0, 0, 0], speed=3.0, seed=3)
    src = SaliencyMaskSource()
    masks = [src.mask(f) for f in v["frames"]]
    truth = v["seg"][2] == SEG_MANIPULATOR
    iou = (masks[2] & truth).sum() / (masks[2] | truth).sum()
    assert masks[2].dtype == bool and iou > 0.3, iou
    assert (masks[2] & truth).sum() / truth.sum() > 0.8  # covers most of the manipulator
    src.reset()
    with pytest.raises(ValueError, match="uint8"):
        src.mask(v["frames"][0].astype(np.float32))


def test_sam_source_never_downloads(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothing is downloaded"):
        SamMaskSource(tmp_path / "sam_vit_b.pth")
    ck = tmp_path / "sam.pth"
    ck.write_bytes(b"x")
    try:
        import segment_anything  # noqa: F401
    except ImportError:
        with pytest.raises(ImportError, match="segment_anything"):
            SamMaskSource(ck)


# ------------------------------------------------------------------ tracking
def test_tracking_recovers_true_displacement_within_a_pixel():
    motions = [0] * 4 + [2] * 4 + [1] * 3  # right, down, left
    v = make_video(12, 128, embodiment=0, motions=motions, speed=2.0, seed=5, start=(50, 50))
    tr = PointTracker(stride=3, fb_threshold=1.0)
    first = None
    for t, (frame, seg) in enumerate(zip(v["frames"], v["seg"])):
        tracks = tr.step(frame, seg == SEG_MANIPULATOR if t == 0 else None)
        if t == 0:
            first = tracks.points.copy()
            assert tracks.reseeded and len(first) >= 9
            continue
        ok = tracks.valid
        assert ok.mean() > 0.5, (t, ok.mean())
        est = np.median(tracks.points[ok] - first[ok], axis=0)
        true = v["positions"][t] - v["positions"][0]
        assert np.abs(est - true).max() < 1.0, (t, est, true)


def test_forward_backward_check_drops_points_and_reseeds():
    v = make_video(3, 96, embodiment=0, motions=[0, 0], speed=2.0, seed=2, start=(40, 40))
    mask = v["seg"][0] == SEG_MANIPULATOR
    tr = PointTracker(stride=2, fb_threshold=0.5, reseed_fraction=0.5)
    tr.step(v["frames"][0], mask)
    rng = np.random.default_rng(0)
    scrambled = rng.integers(0, 256, size=v["frames"][1].shape, dtype=np.uint8)  # content gone: LK cannot match
    t1 = tr.step(scrambled, None)
    assert t1.valid.mean() < 0.5 and not t1.reseeded
    t2 = tr.step(v["frames"][2], lambda: v["seg"][2] == SEG_MANIPULATOR)
    assert t2.reseeded and t2.valid.all()
    assert np.all(v["seg"][2][t2.points[:, 1].astype(int), t2.points[:, 0].astype(int)] == SEG_MANIPULATOR)


# ------------------------------------------------------------------ amplification (Eq. 1-2)
def test_amplification_mask_is_union_of_discs():
    pts = np.array([[10.3, 5.7], [20.0, 20.0]])
    m = amplification_mask(pts, (32, 40), radius=3.0)
    ys, xs = np.mgrid[0:32, 0:40]
    brute = np.zeros((32, 40), bool)
    for x, y in pts:
        brute |= (xs - x) ** 2 + (ys - y) ** 2 <= 9.0
    assert m.dtype == np.float32 and np.array_equal(m > 0, brute)
    assert amplification_mask(np.zeros((0, 2)), (4, 4), 2.0).sum() == 0


def test_amplify_eq2_renormalised_and_clipped():
    f = np.full((4, 4, 3), 0.6, np.float32)
    m = np.zeros((4, 4), np.float32)
    m[0, 0] = 1
    out = amplify(f, m, alpha=1.0)
    assert out.dtype == np.float32 and out.max() <= 1.0
    assert np.isclose(out[0, 0, 0], 0.6) and np.isclose(out[1, 1, 0], 0.3)  # ratio 1 + alpha kept
    clipped = amplify(f, m, alpha=1.0, renormalise=False)
    assert np.isclose(clipped[0, 0, 0], 1.0) and np.isclose(clipped[1, 1, 0], 0.6)
    with pytest.raises(ValueError, match="alpha"):
        amplify(f, m, alpha=-1)


# ------------------------------------------------------------------ preprocessor
def test_preprocessor_video_equals_streaming_and_highlights_manipulator():
    v = make_video(6, 64, embodiment=1, speed=2.0, seed=4)
    src = SegmentationMaskSource([SEG_MANIPULATOR, SEG_OBJECT])
    pp = ViSAFlowPreprocessor(src, radius=3.0, alpha=1.0, stride=3)
    amp, tracks = pp.process_video(v["frames"], segs=v["seg"])
    assert amp.shape == v["frames"].shape and amp.dtype == np.float32 and 0 <= amp.min() and amp.max() <= 1
    assert len(tracks) == 6
    pp.reset()
    for t in range(6):
        ff = pp.step(v["frames"][t], seg=v["seg"][t])
        assert np.array_equal(ff.amplified, amp[t])
    # tracked entities keep their brightness, the background is dimmed by 1 / (1 + alpha)
    bg = (v["seg"][-1] == 0) & (ff.amp_mask == 0)
    plain = v["frames"][-1].astype(np.float32) / 255
    assert np.allclose(amp[-1][bg], plain[bg] / 2, atol=1e-6)
    assert ff.amp_mask[v["seg"][-1] == SEG_MANIPULATOR].mean() > 0.9
    with pytest.raises(ValueError, match="needs masks"):
        ViSAFlowPreprocessor().process_video(v["frames"])
    with pytest.raises(ValueError, match="uint8"):
        pp.process_video(amp)


# ------------------------------------------------------------------ encoder
@pytest.fixture(autouse=True)
def _threads():
    import torch

    torch.set_num_threads(1)


def test_encoder_shapes_and_torch_eq2_matches_numpy():
    import torch

    from models.visaflow import ViSAFlowConfig, ViSAFlowEncoder

    torch.manual_seed(0)
    enc = ViSAFlowEncoder(ViSAFlowConfig()).eval()  # default: 128 px, patch 16, width 128
    frames = torch.rand(2, 3, 128, 128)
    mask = (torch.rand(2, 1, 128, 128) > 0.7).float()
    toks = enc.encode(frames, mask)
    assert toks.shape == (2, 64, 128) and toks.dtype == torch.float32
    z = enc.pool(toks)
    assert z.shape == (2, 128)
    pre = np.stack([amplify(f.permute(1, 2, 0).numpy(), m[0].numpy(), enc.cfg.alpha) for f, m in zip(frames, mask)])
    with torch.no_grad():
        t2, z2 = enc.encode_numpy(pre)
    assert torch.allclose(t2, toks.detach(), atol=1e-5)
    assert not torch.allclose(enc.encode(frames), toks, atol=1e-3)  # amplification changes the encoding
    with pytest.raises(ValueError, match="does not match"):
        enc.encode(frames, mask[:, :, :64])


def test_config_validation_quotes_value():
    from models.visaflow import ViSAFlowConfig

    with pytest.raises(ValueError, match="radius=-1"):
        ViSAFlowConfig(radius=-1)
    with pytest.raises(ValueError, match="pretrained_path"):
        ViSAFlowConfig(pretrained_kind="mae")


def test_encoder_golden_save_load_and_mae_weights(tmp_path):
    import torch
    from safetensors.torch import save_file

    from models.checkpoint import CheckpointError
    from models.visaflow import ViSAFlowConfig, ViSAFlowEncoder
    from models.vit import MAE

    torch.manual_seed(1)
    cfg = ViSAFlowConfig.tiny()
    enc = ViSAFlowEncoder(cfg).eval()
    x = torch.rand(2, 3, 64, 64)
    with torch.no_grad():
        golden = enc.encode(x)
    enc.save(tmp_path / "enc")
    enc2 = ViSAFlowEncoder.load(tmp_path / "enc")
    with torch.no_grad():
        assert torch.equal(enc2.encode(x), golden)
    # MAE pre-training output (full MAE state dict with encoder.* keys) loads as phi
    mae = MAE(cfg.vit)
    save_file(mae.state_dict(), str(tmp_path / "mae.safetensors"))
    enc3 = ViSAFlowEncoder(
        ViSAFlowConfig.tiny(pretrained_kind="mae", pretrained_path=str(tmp_path / "mae.safetensors"))
    )
    with torch.no_grad():
        assert torch.equal(enc3.eval().encode(x), mae.encoder.eval().forward_features(x))
    with pytest.raises(CheckpointError):
        ViSAFlowEncoder(ViSAFlowConfig.tiny(pretrained_kind="mae", pretrained_path=str(tmp_path / "none.safetensors")))


def test_dinov2_from_local_directory_only(tmp_path):
    import torch
    from transformers import Dinov2Config, Dinov2Model

    from models.visaflow import ViSAFlowConfig, ViSAFlowEncoder

    Dinov2Model(
        Dinov2Config(
            hidden_size=32,
            num_hidden_layers=1,
            num_attention_heads=2,
            intermediate_size=64,
            patch_size=8,
            image_size=64,
        )
    ).save_pretrained(tmp_path / "dino")
    enc = ViSAFlowEncoder(ViSAFlowConfig.tiny(pretrained_kind="dinov2", pretrained_path=str(tmp_path / "dino")))
    toks = enc.encode(torch.rand(2, 3, 64, 64))
    assert toks.shape == (2, 64, 32) and enc.embed_dim == 32
    with pytest.raises(FileNotFoundError, match="nothing is downloaded"):
        ViSAFlowEncoder(ViSAFlowConfig.tiny(pretrained_kind="dinov2", pretrained_path=str(tmp_path / "missing")))
