"""One spelling of the recipe flags for every trainer (``models.train_args``): ``--preset NAME``, ``--config JSON``."""

from __future__ import annotations

import argparse
import json

import pytest

from models.train_args import config_overrides, known_fields, take_legacy_preset


def test_config_is_a_json_object_inline_or_in_a_file(tmp_path):
    assert config_overrides(None) == {} and config_overrides("") == {}
    assert config_overrides('{"steps": 10, "lr": 0.001}') == {"steps": 10, "lr": 0.001}
    f = tmp_path / "recipe.json"
    f.write_text('{"steps": 7}')
    assert config_overrides(str(f)) == {"steps": 7}


@pytest.mark.parametrize(
    "text,match",
    [
        ("steps=10", r"--config 'steps=10' is neither a JSON file nor a JSON object"),
        ("[1, 2]", r"must hold a JSON object of field overrides, got list: '\[1, 2\]'"),
        ("tiny", r"--config 'tiny' is neither a JSON file nor a JSON object"),
    ],
)
def test_bad_config_quotes_the_value(text, match):
    with pytest.raises(ValueError, match=match):
        config_overrides(text)


def test_a_bad_config_file_is_named(tmp_path):
    f = tmp_path / "bad.json"
    f.write_text("{steps: 1}")
    with pytest.raises(ValueError, match=str(f)):
        config_overrides(str(f))


def test_unknown_fields_are_named():
    assert known_fields({"a": 1}, ["a", "b"], "X") == {"a": 1}
    with pytest.raises(ValueError, match=r"\['stepz'\] are not fields of X"):
        known_fields({"stepz": 1}, ["steps"], "X")


def test_the_old_preset_spelling_is_read_as_preset_with_a_warning(capsys):
    args = argparse.Namespace(preset="tiny", config="paper")
    take_legacy_preset(args, ("tiny", "paper"), "vivla train lat")
    assert args.preset == "paper" and args.config is None
    assert "deprecated, use --preset paper" in capsys.readouterr().err
    args = argparse.Namespace(preset="tiny", config='{"dim": 8}')
    take_legacy_preset(args, ("tiny", "paper"), "vivla train lat")
    assert args.preset == "tiny" and args.config == '{"dim": 8}'


@pytest.mark.parametrize(
    "module",
    [
        "models.train_lat",
        "models.train_mae",
        "models.train_policy",
        "vivla_ros.perception_cli",
        "vivla_ros.learning.token_cli",
    ],
)
def test_every_trainer_spells_preset_and_config_the_same(module):
    import importlib

    p = argparse.ArgumentParser()
    importlib.import_module(module).add_arguments(p)
    flags = {a.dest: a for a in p._actions}
    assert "preset" in flags and "config" in flags
    assert flags["config"].metavar == "JSON" and flags["config"].choices is None
    args = p.parse_args(["--config", json.dumps({"steps": 3})])
    assert config_overrides(args.config) == {"steps": 3}


def test_the_shipped_checkpoints_name_their_preset_and_it_is_what_ran():
    import dataclasses

    from models.perception.config import TRAIN_PRESETS as SEG_PRESETS
    from models.tokenpolicy.config import TRAIN_PRESETS as TOKEN_PRESETS
    from vivla_ros import constants as C

    meta = json.loads((C.CHECKPOINTS_DIR / "token_policy" / "config.json").read_text())["meta"]
    preset = dataclasses.asdict(TOKEN_PRESETS[meta["train_preset"]])
    assert meta["preset"] == "shipped"
    run_only = ("seed", "threads")  # how it ran (torch CPU threads), not what the recipe trains
    assert {k: v for k, v in meta["train"].items() if k not in run_only} == {
        k: v for k, v in preset.items() if k in meta["train"] and k not in run_only
    }
    # the data recipe's latent actions: the policy decodes them, and the LAT it learned them from is shipped beside it
    from models.tokenpolicy.config import TokenPolicyConfig
    from vivla_ros.learning.token_cli import DATA_PRESETS
    from vivla_ros.learning.token_lat import load_lat

    cfg = json.loads((C.CHECKPOINTS_DIR / "token_policy" / "config.json").read_text())["config"]
    latents = DATA_PRESETS[meta["preset"]].get("latents", False)
    assert TokenPolicyConfig.from_dict(cfg).latent_actions == latents
    if latents:
        lat = (C.CHECKPOINTS_DIR / "token_policy" / meta["lat"]).resolve()
        assert lat == (C.CHECKPOINTS_DIR / "flow_lat").resolve()
        assert load_lat(lat)[0].cfg.codebook_size == TokenPolicyConfig.from_dict(cfg).latent_codebook
    meta = json.loads((C.CHECKPOINTS_DIR / "segmenter" / "config.json").read_text())["meta"]
    assert meta["preset"] in SEG_PRESETS
