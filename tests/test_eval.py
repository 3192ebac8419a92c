"""`vivla eval` / the lockstep rollout core with a tiny random-initialised policy (real sim, controller core)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from vivla_ros import eval_cli  # noqa: E402
from vivla_ros.learning.rollout import RolloutConfig, make_demo, run_episode, wilson_interval  # noqa: E402


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    torch.set_num_threads(1)
    torch.manual_seed(0)
    from models.policy.config import ViVLAConfig
    from models.policy.io import save_policy
    from models.policy.model import ViVLA
    from vivla_ros import constants as C

    model = ViVLA(ViVLAConfig.tiny())
    home = torch.tensor(list(C.Q_HOME) + [0.02])
    rows = home[None] + 0.05 * torch.randn(64, 8)
    model.set_normalization(rows, rows.clone())
    d = tmp_path_factory.mktemp("ckpt") / "policy"
    save_policy(model, d, {"step": 0})
    return d


def test_wilson_interval():
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and 0.25 < hi < 0.35
    lo, hi = wilson_interval(10, 10)
    assert hi == 1.0 and 0.65 < lo < 0.75
    lo, hi = wilson_interval(5, 10)
    assert lo < 0.5 < hi and abs((0.5 - lo) - (hi - 0.5)) < 1e-9


def test_a_policy_that_reads_no_wrist_view_gets_none_and_the_same_agentview():
    """``observation(..., wrist=False)`` renders no wrist image and the same agentview, depth and joints (rendering
    does not touch the sim state); the token policy says it reads no wrist view (`needs_wrist`, which eval reads)."""
    from sim_bridge.sim import FrankaSim
    from vivla_ros.core.token_policy import TokenPolicy
    from vivla_ros.learning.rollout import observation

    sim = FrankaSim("touch_red", 0)
    sim.step(50)
    a = observation(sim, 32, depth=True)
    b = observation(sim, 32, depth=True, wrist=False)
    assert a["wrist"].shape == (32, 32, 3) and "wrist" not in b
    for k in ("agentview", "depth", "joint_positions"):
        assert np.array_equal(a[k], b[k]), k
    assert TokenPolicy.needs_wrist is False and RolloutConfig().wrist is True


def test_run_episode_streams_through_controller(tiny_checkpoint):
    from models.policy.inference import ViVLAPolicy

    policy = ViVLAPolicy.from_checkpoint(tiny_checkpoint)
    frames, ep = make_demo("touch_red", 123, "ur5", image_size=64, camera_jitter=0.5, lighting_jitter=0.5)
    assert ep.success and frames.dtype == np.uint8 and frames.shape[1:] == (64, 64, 3)
    res = run_episode(
        policy,
        "touch_red",
        5,
        frames,
        "touch the red cube",
        config=RolloutConfig(max_steps=12, record_frames=True, record_traces=True),
    )
    assert res.sim_error is None  # every command went through Ruckig: no libfranka limit trips
    assert res.steps == 12 and res.chunks == 3 and res.frames.shape == (12, 64, 64, 3)
    assert res.q_commanded.shape == res.q_measured.shape == (1200, 7)
    # the command stream is continuous (1 kHz, within the velocity limit)
    dq = np.abs(np.diff(res.q_commanded, axis=0)) / 1e-3
    assert dq.max() < 2.2


def test_eval_cli_json_schema(tiny_checkpoint, tmp_path, capsys):
    p = argparse.ArgumentParser()
    eval_cli.add_arguments(p)
    args = p.parse_args(
        [
            "--checkpoint",
            str(tiny_checkpoint),
            "--tasks",
            "touch_red",
            "--episodes",
            "1",
            "--max-steps",
            "6",
            "--out",
            str(tmp_path),
            "--json",
            "--no-progress",
        ]
    )
    assert eval_cli.main(args) == 0
    out = json.loads(capsys.readouterr().out)
    cells = out["cells"]
    assert len(cells) == 11  # (no_instruction, demo, wrong_demo) x 3 embodiments + no_demo, neither x 1
    keys = {
        "policy",
        "task",
        "split",
        "family",
        "condition",
        "demo_embodiment",
        "episodes",
        "successes",
        "success_rate",
        "ci95",
        "followed_demo",
        "followed_ci95",
    }
    for c in cells:
        assert keys <= set(c)
        assert c["task"] == "touch_red" and c["split"] == "seen" and c["episodes"] == 1
        assert 0.0 <= c["ci95"][0] <= c["success_rate"] <= c["ci95"][1] <= 1.0
        assert 0.0 <= c["followed_ci95"][0] <= c["followed_demo"] <= c["followed_ci95"][1] <= 1.0
    assert {(c["condition"], c["demo_embodiment"]) for c in cells} == (
        {(k, e) for k in ("demo", "no_instruction", "wrong_demo") for e in ("panda", "ur5", "allegro_hand")}
        | {("no_demo", "none"), ("no_demo_no_instruction", "none")}
    )
    neither = [e for e in json.loads((tmp_path / "eval.json").read_text())["episodes"]
               if e["condition"] == "no_demo_no_instruction"]  # fmt: skip
    assert neither and all(e.get("demo_task") is None for e in neither)
    assert (tmp_path / "eval.png").stat().st_size > 1000
    saved = json.loads((tmp_path / "eval.json").read_text())
    assert saved["cells"] == cells
    wrong = [e for e in saved["episodes"] if e["condition"] == "wrong_demo"]
    assert wrong and all(e["demo_task"] not in (None, "touch_red") for e in wrong)  # another task, same layout
    t = out["targets"]
    primary = next(c for c in cells if (c["condition"], c["demo_embodiment"]) == ("no_instruction", "panda"))
    assert t["seen_one_shot"]["value"] == primary["success_rate"] and t["seen_one_shot"]["min"] == 0.8
    assert t["unseen_one_shot_panda"]["met"] is None  # no unseen task was run
    assert t["unseen_plan_accuracy"]["met"] is None  # the tiny image policy decodes no plan


def test_expert_and_hold_bounds_through_the_rollout_loop(tmp_path, capsys):
    """The scripted expert, as a policy through the validator + Ruckig + sim, does the task the demo shows (in
    wrong_demo: the other one); holding still does nothing."""
    p = argparse.ArgumentParser()
    eval_cli.add_arguments(p)
    args = p.parse_args(
        [
            "--policy",
            "expert,hold",
            "--tasks",
            "touch_blue",
            "--episodes",
            "1",
            "--demo-embodiment",
            "panda",
            "--conditions",
            "no_instruction,wrong_demo",
            "--out",
            str(tmp_path),
            "--json",
            "--no-progress",
            "--plot",
            "none",
        ]
    )
    assert eval_cli.main(args) == 0
    out = json.loads(capsys.readouterr().out)
    cell = {(c["policy"], c["condition"]): c for c in out["cells"]}
    assert cell[("expert", "no_instruction")]["successes"] == 1
    assert cell[("expert", "wrong_demo")]["followed"] == 1 and cell[("expert", "wrong_demo")]["successes"] == 0
    assert cell[("hold", "no_instruction")]["successes"] == 0 and cell[("hold", "wrong_demo")]["followed"] == 0
    b = out["bounds"]
    assert b["expert_touch_panda"]["value"] == 1.0 and b["expert_touch_panda"]["met"]
    assert b["hold_touch_panda"]["value"] == 0.0
    md = eval_cli.format_markdown(out)
    assert "| expert | seen | no_instruction | 1/1 = 1.00" in md and "followed 1/1 = 1.00" in md


def test_targets_from_pooled_rows():
    def row(split, cond, emb, rate, plan=None):
        return {
            "policy": "checkpoint",
            "split": split,
            "family": "all",
            "condition": cond,
            "demo_embodiment": emb,
            "episodes": 10,
            "success_rate": rate,
            "followed_demo": rate,
            "plan_accuracy": plan,
            "plan_decoded": 10 if plan is not None else 0,
        }

    c = "no_instruction"
    summary = [
        row("seen", c, "panda", 0.8),
        row("seen", c, "ur5", 0.75),
        row("seen", c, "allegro_hand", 0.5),
        row("unseen", c, "panda", 0.7, 0.9),
        row("unseen", "no_demo", "none", 0.5),
        row("unseen", c, "ur5", 0.65, 0.7),
        row("unseen", c, "allegro_hand", 0.5, 0.8),
        row("unseen", "wrong_demo", "panda", 0.65),
    ]
    t = eval_cli.check_targets(summary)
    assert t["seen_one_shot"]["met"] and t["unseen_one_shot_panda"]["met"] and t["unseen_wrong_demo_followed"]["met"]
    assert t["unseen_one_shot_ur5"]["met"] and t["unseen_one_shot_allegro_hand"]["met"] is False
    assert (
        t["unseen_gain_over_no_demo"]["value"] == pytest.approx(0.2) and t["unseen_gain_over_no_demo"]["met"] is False
    )
    assert t["unseen_gain_over_no_input"]["value"] is None  # the layout-alone cell was not run
    t_floor = eval_cli.check_targets(summary + [row("unseen", "no_demo_no_instruction", "none", 0.25)])
    floor = t_floor["unseen_gain_over_no_input"]
    assert floor["value"] == pytest.approx(0.45) and floor["met"] is None and "informational" in floor["note"]
    assert t_floor["unseen_gain_over_no_demo"]["value"] == pytest.approx(0.2)  # the target itself is unchanged
    assert t["cross_embodiment_ur5"]["value"] == pytest.approx(0.05) and t["cross_embodiment_ur5"]["met"]
    assert (
        t["cross_embodiment_allegro_hand"]["value"] == pytest.approx(0.3)
        and not t["cross_embodiment_allegro_hand"]["met"]
    )
    assert t["unseen_plan_accuracy"]["value"] == pytest.approx(0.8) and t["unseen_plan_accuracy"]["met"]
    # a gap of exactly the bound meets it: 80/100 - 98/140 is 0.10000000000000009 in floats
    edge = [dict(r, success_rate=98 / 140) if r["demo_embodiment"] == "panda" else r for r in summary]
    edge = [dict(r, success_rate=80 / 100) if r["demo_embodiment"] == "ur5" else r for r in edge]
    t_edge = eval_cli.check_targets(edge)["cross_embodiment_ur5"]
    assert t_edge["value"] > 0.1 and t_edge["value"] == pytest.approx(0.1) and t_edge["met"] is True
    zero = [dict(r, success_rate=0.0) for r in summary]
    assert eval_cli.check_targets(zero)["cross_embodiment_ur5"]["met"] is None  # 0 vs 0 is no evidence
    # per family: the panda's unseen pick-and-place (which the UR5 cannot demo) is left out of the shared-family gap
    fam = lambda sp, f, e, rate, n=10: dict(row(sp, c, e, rate), family=f, episodes=n)  # noqa: E731
    by_family = summary + [
        fam("unseen", "touch", "panda", 0.9),
        fam("unseen", "pick_place", "panda", 0.1),
        fam("unseen", "touch", "ur5", 0.8),
        fam("seen", "touch", "panda", 0.7, 30),
        fam("seen", "push", "panda", 1.0, 10),
        fam("seen", "touch", "ur5", 0.7, 30),
        fam("seen", "push", "ur5", 0.8, 10),
    ]
    t = eval_cli.check_targets(by_family)
    shared = t["cross_embodiment_ur5_shared_families"]
    assert shared["value"] == pytest.approx(0.1) and shared["met"] is None and shared["max"] == 0.1
    assert t["cross_embodiment_ur5"]["value"] == pytest.approx(0.05)  # the target itself still compares whole cells
    assert t["cross_embodiment_allegro_hand_shared_families"]["value"] is None  # no family rows for the hand
    assert "target unseen_gain_over_no_demo: 0.20 (want >= 0.3) not met" in eval_cli.format_table(
        {"cells": [], "summary": [], "targets": t}
    )


def test_eval_seeds_never_overlap_training():
    from sim_bridge.tasks import EVAL_SEED_MIN, check_seeds

    agent, demo = eval_cli.eval_seeds(0, 10)
    assert min(agent + demo) >= EVAL_SEED_MIN and not set(agent) & set(demo)
    with pytest.raises(ValueError, match="eval seeds"):
        eval_cli.eval_seeds(-1, 10)
    with pytest.raises(ValueError, match="train seeds"):
        check_seeds([EVAL_SEED_MIN], "train")
    from vivla_ros.datagen_cli import episode_seed

    assert episode_seed(8_999, "allegro_hand", 29_999) < EVAL_SEED_MIN  # the largest datagen seed


def test_eval_cli_bad_arguments(tiny_checkpoint, tmp_path):
    p = argparse.ArgumentParser()
    eval_cli.add_arguments(p)
    assert eval_cli.main(p.parse_args(["--checkpoint", str(tiny_checkpoint), "--tasks", "nope"])) == 2
    assert eval_cli.main(p.parse_args(["--checkpoint", str(tmp_path / "missing")])) == 2
    assert eval_cli.main(p.parse_args(["--checkpoint", str(tiny_checkpoint), "--camera-jitter", "2"])) == 2
    assert eval_cli.main(p.parse_args(["--checkpoint", str(tiny_checkpoint), "--seed", "-5"])) == 2
    assert eval_cli.main(p.parse_args(["--policy", "oracle"])) == 2


def test_every_entry_point_defaults_to_the_shipped_policy():
    """`vivla eval`, `vivla demo` and the policy node all default to the shipped token policy (one definition)."""
    from models.tokenpolicy.io import KIND, checkpoint_kind
    from vivla_ros import constants as C
    from vivla_ros import oneshot
    from vivla_ros.core import token_policy

    p = argparse.ArgumentParser()
    eval_cli.add_arguments(p)
    assert Path(p.parse_args([]).checkpoint) == C.DEFAULT_POLICY_CHECKPOINT
    for mod in (oneshot, token_policy):  # one name for the default: vivla_ros.constants.DEFAULT_POLICY_CHECKPOINT
        assert not any(n.startswith("DEFAULT_") and n.endswith("CHECKPOINT") for n in vars(mod))
    assert checkpoint_kind(C.DEFAULT_POLICY_CHECKPOINT) == KIND
    assert (C.LEGACY_POLICY_CHECKPOINT / "config.json").is_file()


def _eval_args(argv):
    p = argparse.ArgumentParser()
    eval_cli.add_arguments(p)
    return p.parse_args(argv)


def test_readme_results_block_is_generated_from_the_committed_eval_json(monkeypatch):
    """The README's eval-table block is what its own command gives on the committed JSON (rerun with --check)."""
    import shlex

    from vivla_ros.readme_block import block_command

    root = Path(__file__).resolve().parent.parent
    command = block_command(root / "README.md", eval_cli.README_BLOCK)
    assert command and command.startswith("vivla eval --merge "), command
    argv = shlex.split(command)[2:]
    files = argv[argv.index("--merge") + 1 : argv.index("--readme")]
    assert len(files) >= 2 and all((root / f).is_file() for f in files), files
    monkeypatch.chdir(root)
    assert eval_cli.main(_eval_args(argv + ["--check"])) == 0, f"README results block is stale: run `{command}`"


def test_readme_block_write_check_and_refusals(tmp_path, capsys):
    """--readme writes the targets and pooled rows between the markers; --check says stale (1) once the JSON changes
    and leaves the file alone; a file without markers (2) and --readme without --merge (2) are refused."""
    from vivla_ros.readme_block import begin_marker, end_marker

    cells = [
        {"policy": "checkpoint", "task": "touch_green_then_red", "split": "unseen", "family": "touch",
         "condition": "no_instruction", "demo_embodiment": e, "episodes": 10, "successes": k, "followed": k,
         "ci95": [0.0, 1.0]}
        for e, k in (("panda", 7), ("ur5", 9), ("allegro_hand", 6))
    ]  # fmt: skip
    for c in cells:
        c["success_rate"] = c["followed_demo"] = c["successes"] / c["episodes"]
    shard = tmp_path / "a.json"
    shard.write_text(json.dumps({"cells": cells}))
    md = tmp_path / "R.md"
    md.write_text(f"intro\n{begin_marker('eval-table', 'old')}\ntyped by hand\n{end_marker('eval-table')}\ntail\n")
    out = tmp_path / "m"
    assert (
        eval_cli.main(_eval_args(["--merge", str(shard), "--readme", str(md), "--out", str(out), "--plot", "none"]))
        == 0
    )
    text = md.read_text()
    assert text.startswith("intro\n") and text.endswith("\ntail\n") and "typed by hand" not in text
    assert f"--merge {shard} --readme R.md" in text
    assert "| unseen one-shot, UR5 demo (`unseen_one_shot_ur5`) | 0.90 | >= 0.6 | met |" in text
    # hand 0.6 vs panda 0.7 is within 0.1; ur5 0.9 vs panda 0.7 is not: bold and "not met"
    assert "(`cross_embodiment_ur5`) | **0.20** | <= 0.1 | **not met** |" in text
    assert "7/10 = 0.70" in text and "30 checkpoint episodes" in text
    check = ["--merge", str(shard), "--readme", str(md), "--check"]
    assert eval_cli.main(_eval_args(check)) == 0
    cells[0]["successes"] = cells[0]["followed"] = 8
    cells[0]["success_rate"] = cells[0]["followed_demo"] = 0.8
    shard.write_text(json.dumps({"cells": cells}))
    capsys.readouterr()
    assert eval_cli.main(_eval_args(check)) == 1
    assert "stale" in capsys.readouterr().err and md.read_text() == text
    bare = tmp_path / "bare.md"
    bare.write_text("no markers\n")
    assert eval_cli.main(_eval_args(["--merge", str(shard), "--readme", str(bare), "--check"])) == 2
    assert "no eval-table markers" in capsys.readouterr().err
    assert eval_cli.main(_eval_args(["--readme", str(md)])) == 2
    assert "need --merge" in capsys.readouterr().err
