"""`vivla demo` (stage 1) end to end: sim node via bring-up, scripted 1 kHz stream, video + summary."""

from __future__ import annotations

import argparse
import json

import pytest

from vivla_ros import demo


def test_demo_touches_the_cube_without_arm_errors_and_writes_a_video(tmp_path, capsys):
    parser = argparse.ArgumentParser()
    demo.add_arguments(parser)
    args = parser.parse_args(["--scripted", "--task", "touch_red", "--seed", "1", "--out", str(tmp_path), "--fps", "5",
                              "--image-size", "48", "--json"])
    assert demo.main(args) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert {"task", "success", "duration_s", "run_dir"} <= set(summary)
    assert summary["task"] == "touch_red" and summary["arm_errors"] == []
    assert summary["success"] is True  # the scripted touch really touches the red cube in the sim
    assert summary["commands_sent"] > 1000 and summary["frames"] > 5
    import imageio.v2 as imageio

    frames = [f for f in imageio.get_reader(summary["video"])]  # list() would ask len() = inf
    assert len(frames) == summary["frames"] and frames[0].shape[:2] == (48, 48)
    assert json.loads((tmp_path.joinpath(summary["run_dir"]).resolve() / "summary.json").read_text())["task"] == "touch_red"


def test_demo_config_rejects_bad_values():
    with pytest.raises(ValueError, match="task"):
        demo.DemoConfig(task="nope")
    with pytest.raises(ValueError, match="fps"):
        demo.DemoConfig(fps=0)
