"""models/checkpoint.py: safetensors + JSON round trip and clear errors on bad directories."""

from __future__ import annotations

import json

import pytest
import torch

from models.checkpoint import CheckpointError, check_state_dict, load_checkpoint, load_into, save_checkpoint


def _model():
    torch.manual_seed(0)
    return torch.nn.Sequential(torch.nn.Linear(4, 3), torch.nn.LayerNorm(3))


def test_round_trip_golden_output(tmp_path):
    m = _model()
    x = torch.randn(2, 4)
    y = m(x)
    save_checkpoint(tmp_path / "ck", m.state_dict(), {"dim": 3}, {"step": 7})
    state, cfg, meta = load_checkpoint(tmp_path / "ck")
    assert cfg == {"dim": 3} and meta == {"step": 7}
    m2 = torch.nn.Sequential(torch.nn.Linear(4, 3), torch.nn.LayerNorm(3))
    assert not torch.equal(m2(x), y)
    load_into(m2, state)
    assert torch.equal(m2(x), y)


def test_shared_storage_and_noncontiguous(tmp_path):
    w = torch.randn(3, 4)
    save_checkpoint(tmp_path, {"a": w, "b": w, "c": w.t()}, {})
    state, _, _ = load_checkpoint(tmp_path)
    assert torch.equal(state["a"], w) and torch.equal(state["c"], w.t())


def test_missing_dir_and_files(tmp_path):
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "nope")
    save_checkpoint(tmp_path, _model().state_dict(), {})
    (tmp_path / "config.json").unlink()
    with pytest.raises(CheckpointError, match="config.json is missing"):
        load_checkpoint(tmp_path)


def test_corrupt_files(tmp_path):
    save_checkpoint(tmp_path, _model().state_dict(), {})
    (tmp_path / "model.safetensors").write_bytes(b"\x00garbage" * 10)
    with pytest.raises(CheckpointError, match="corrupt"):
        load_checkpoint(tmp_path)
    save_checkpoint(tmp_path, _model().state_dict(), {})
    (tmp_path / "config.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="not valid JSON"):
        load_checkpoint(tmp_path)
    (tmp_path / "config.json").write_text(json.dumps({"hello": 1}))
    with pytest.raises(CheckpointError, match="not a vivla-checkpoint"):
        load_checkpoint(tmp_path)


def test_wrong_shape_and_keys_named():
    m = _model()
    state = {k: v.clone() for k, v in m.state_dict().items()}
    state["0.weight"] = torch.zeros(5, 4)
    state["extra"] = torch.zeros(1)
    del state["1.bias"]
    with pytest.raises(CheckpointError) as ei:
        check_state_dict(m, state)
    msg = str(ei.value)
    assert "0.weight" in msg and "(5, 4)" in msg and "extra" in msg and "1.bias" in msg


def test_non_tensor_and_non_json_rejected(tmp_path):
    with pytest.raises(CheckpointError, match="not a tensor"):
        save_checkpoint(tmp_path, {"a": 3}, {})
    with pytest.raises(CheckpointError, match="JSON"):
        save_checkpoint(tmp_path, {"a": torch.zeros(1)}, {"bad": object()})
