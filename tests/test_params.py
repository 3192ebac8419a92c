"""One parameter mechanism (``vivla_ros.params``): a node's typed table declares its parameters, generates its CLI
flags and its ``config/<node>.yaml``, which rcl reads with ``--ros-args --params-file``."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from vivla_ros.params import Param, ParamTable

ROOT = Path(__file__).resolve().parents[1]


def test_a_param_refuses_a_bad_definition_and_names_a_bad_value():
    with pytest.raises(ValueError, match="'x'"):
        Param("rate", "x", "Hz", lo=0.0, hi=10.0)  # a range on a string
    with pytest.raises(ValueError, match="20.0"):
        Param("rate", 20.0, "Hz", lo=0.0, hi=10.0)  # the default outside its own range
    with pytest.raises(ValueError, match="None"):
        Param("rate", None, "Hz")
    p = Param("rate", 5.0, "Hz", lo=0.0, hi=10.0)
    assert p.check(3) is None and p.check(7.5) is None  # an int is a fine double
    assert "11.0" in p.check(11.0) and "nan" in p.check(float("nan")) and "'fast'" in p.check("fast")
    e = Param("embodiment", "panda", "robot", choices=("panda", "ur5"))
    assert e.check("ur5") is None and "'hand'" in e.check("hand")


def test_flags_become_overrides_only_when_given():
    table = ParamTable(
        "n",
        [
            Param("seed", 0, "seed"),
            Param("rate", 5.0, "Hz", lo=0.0, hi=10.0),
            Param("lockstep", False, "step per command"),
            Param("hidden", 1, "x", cli=False),
        ],
    )
    parser = argparse.ArgumentParser()
    table.add_arguments(parser)
    assert table.overrides(parser.parse_args([])) == []
    got = table.overrides(parser.parse_args(["--seed", "3", "--lockstep", "--rate", "2.5"]))
    assert {p.name: p.value for p in got} == {"seed": 3, "rate": 2.5, "lockstep": True}
    with pytest.raises(ValueError, match="rate=50.0"):
        table.overrides(parser.parse_args(["--rate", "50"]))
    with pytest.raises(SystemExit):
        parser.parse_args(["--hidden", "2"])
    assert table.check("hidden", 2) is None and "not a parameter" in table.check("nope", 1)


def test_a_double_array_param_round_trips():
    table = ParamTable("n", [Param("box_min", (0.1, -0.5, 0.0), "m, corner")])
    assert table["box_min"].check([0.0, 0.0, 0.0]) is None
    assert "3 finite numbers" in table["box_min"].check([0.0, 0.0]) and table["box_min"].check([0, "a", 0])
    parser = argparse.ArgumentParser()
    table.add_arguments(parser)
    (p,) = table.overrides(parser.parse_args(["--box-min", "0.2", "-0.4", "0.01"]))
    assert p.name == "box_min" and p.value == [0.2, -0.4, 0.01]
    assert "box_min: [0.1, -0.5, 0.0]" in table.params_yaml()
    with pytest.raises(ValueError, match="tuple of floats"):
        Param("bad", (1, 2), "ints")


def test_the_params_files_in_config_are_what_the_tables_give():
    from vivla_ros import params_cli

    ns = argparse.Namespace(write=None, check=str(ROOT / "config"))
    assert params_cli.main(ns) == 0, "run `vivla node params --write config`"


def test_rcl_reads_a_params_file_into_the_sim_node(tmp_path):
    import rclpy

    from sim_bridge.node import SIM_PARAMS, SimNode

    text = (
        SIM_PARAMS.params_yaml()
        .replace("    seed: 0\n", "    seed: 7\n")
        .replace("    camera_rate: 30.0\n", "    camera_rate: 5.0\n")
    )
    assert "seed: 7" in text and "camera_rate: 5.0" in text
    path = tmp_path / "vivla_sim.yaml"
    path.write_text(text)
    ctx = rclpy.Context()
    rclpy.init(context=ctx, args=["vivla", "--ros-args", "--params-file", str(path)])
    try:
        node = SimNode(context=ctx)
        try:
            assert node.get_parameter("seed").value == 7 and node.get_parameter("camera_rate").value == 5.0
            assert node.get_parameter("image_width").value == 128  # not in the change: the default
            d = node.describe_parameter("camera_rate")
            assert d.floating_point_range[0].to_value == 200.0 and "camera images" in d.description
        finally:
            node.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)
