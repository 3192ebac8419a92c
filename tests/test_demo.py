"""`vivla demo` (stage 1) end to end: sim node via bring-up, scripted 1 kHz stream, video + summary."""

from __future__ import annotations

import argparse
import json

import pytest

from vivla_ros import demo


def test_demo_touches_the_cube_without_arm_errors_and_writes_a_video(tmp_path, capsys):
    parser = argparse.ArgumentParser()
    demo.add_arguments(parser)
    args = parser.parse_args(
        [
            "--scripted",
            "--task",
            "touch_red",
            "--seed",
            "1",
            "--out",
            str(tmp_path),
            "--root",
            str(tmp_path),
            "--fps",
            "5",
            "--image-size",
            "48",
            "--json",
        ]
    )
    assert demo.main(args) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert {"task", "success", "duration_s", "run_dir"} <= set(summary)
    assert summary["task"] == "touch_red" and summary["arm_errors"] == []
    assert summary["success"] is True  # the scripted touch really touches the red cube in the sim
    assert summary["commands_sent"] > 1000 and summary["frames"] > 5
    import imageio.v2 as imageio

    frames = [f for f in imageio.get_reader(summary["video"])]  # list() would ask len() = inf
    assert len(frames) == summary["frames"] and frames[0].shape[:2] == (48, 48)
    assert (
        json.loads((tmp_path.joinpath(summary["run_dir"]).resolve() / "summary.json").read_text())["task"]
        == "touch_red"
    )


def test_demo_out_is_confined_to_its_root(tmp_path, capsys):
    """--out that resolves outside --root (traversal, an absolute path elsewhere, a symlink out) is refused with a
    clear error before anything runs or is written."""
    import os

    root = tmp_path / "root"
    root.mkdir()
    os.symlink(tmp_path, root / "escape")
    parser = argparse.ArgumentParser()
    demo.add_arguments(parser)
    for bad in ("../elsewhere", str(tmp_path / "elsewhere"), "escape/x"):
        args = parser.parse_args(["--scripted", "--out", bad, "--root", str(root)])
        assert demo.main(args) == 2
        err = capsys.readouterr().err
        assert "outside the run folder" in err and "--out" in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["root"], "a refused --out wrote something"


def test_vivla_run_directly_defaults_to_headless_rendering(tmp_path):
    """`.venv/bin/vivla ...` without MUJOCO_GL (only ./run sets it): the CLI sets the headless default before any
    subcommand imports MuJoCo, so rendering works."""
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    code = (
        "from vivla_ros import cli; cli.headless_default(); import mujoco, os; "
        "m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><geom size=\"0.1\"/></worldbody></mujoco>'); "
        "r = mujoco.Renderer(m, 16, 16); d = mujoco.MjData(m); r.update_scene(d); "
        "print(os.environ['MUJOCO_GL'], r.render().shape)"
    )
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split()[0] == "egl"
    # and the entry point itself: main() sets it before it dispatches
    code = "import os; from vivla_ros import cli; cli.main([]); print(os.environ.get('MUJOCO_GL'))"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60)
    assert out.stdout.strip().splitlines()[-1] == "egl", out.stdout + out.stderr


def test_demo_config_rejects_bad_values():
    with pytest.raises(ValueError, match="task"):
        demo.DemoConfig(task="nope")
    with pytest.raises(ValueError, match="fps"):
        demo.DemoConfig(fps=0)


def test_demo_runs_a_seed_range_one_after_another_and_tallies_it(tmp_path, capsys):
    """`--seed 1..2`: two runs, each in its own run folder with its own summary.json, and one tally line."""
    parser = argparse.ArgumentParser()
    demo.add_arguments(parser)
    args = parser.parse_args(
        ["--scripted", "--task", "touch_red", "--seed", "1..2", "--out", str(tmp_path), "--root", str(tmp_path)]
        + ["--fps", "5", "--image-size", "48", "--json"]
    )
    assert demo.main(args) == 0
    tally = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert tally["seeds"] == [1, 2] and tally["runs"] == 2 and tally["task"] == "touch_red"
    assert tally["successes"] == sum(r["success"] for r in tally["per_seed"]) == 2
    dirs = [r["run_dir"] for r in tally["per_seed"]]
    assert len(set(dirs)) == 2
    for seed, d in zip((1, 2), dirs):
        assert json.loads((tmp_path.joinpath(d).resolve() / "summary.json").read_text())["seed"] == seed
    kept = json.loads(open(tally["tally_file"]).read())  # the tally on disk, beside the run folders
    assert kept["per_seed"] == tally["per_seed"] and "summaries" not in kept


def test_seed_lists_parse_and_bad_ones_are_refused_before_anything_runs(tmp_path, capsys):
    from vivla_ros.seeds import parse_seeds

    assert parse_seeds("3") == (3,) and parse_seeds("0..4") == parse_seeds("0-4") == (0, 1, 2, 3, 4)
    assert parse_seeds("5, 2,7-8") == (5, 2, 7, 8)
    for bad in ("", "x", "-1", "4..2", "1,1", "0..2,2", "1.5"):
        with pytest.raises(argparse.ArgumentTypeError, match=r"--seed: .*" + repr(bad).replace(".", r"\.")):
            parse_seeds(bad)
    parser = argparse.ArgumentParser()
    demo.add_arguments(parser)
    with pytest.raises(SystemExit) as exc:  # argparse: usage error, exit status 2, nothing run or written
        parser.parse_args(["--scripted", "--seed", "4..2", "--out", str(tmp_path), "--root", str(tmp_path)])
    assert exc.value.code == 2 and "4..2" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())
