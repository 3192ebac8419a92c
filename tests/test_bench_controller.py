"""The controller benchmark runs end to end on a small stream set and tells the executors apart."""

from __future__ import annotations

import argparse
import json

import pytest

from vivla_ros.bench import controller as bench


def test_bench_small_run_has_required_keys_and_separates_the_methods(capsys):
    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    args = parser.parse_args(["--json", "--streams", "1", "--duration", "1.5"])
    assert bench.main(args) == 0
    res = json.loads(capsys.readouterr().out)
    for m in ("ruckig", "naive", "lerobot_merge"):
        for k in ("violations", "max_jerk", "tracking_rms"):
            assert k in res[m]
    assert res["ruckig"]["cycle_us_p50"] > 0 and res["ruckig"]["cycle_us_p99"] >= res["ruckig"]["cycle_us_p50"]
    assert res["ruckig"]["violations"] == 0
    assert res["naive"]["violations"] > 0 and res["lerobot_merge"]["violations"] > 0
    assert res["max_jerk_ratio_naive_over_ruckig"] > 1 and res["max_jerk_ratio_lerobot_merge_over_ruckig"] > 1
    # ruckig stays within its scaled jerk budget
    assert res["ruckig"]["max_jerk_over_limit"] <= res["config"]["safety_factor"] * (1 + 1e-6)


def test_bench_config_validation_quotes_value():
    with pytest.raises(ValueError, match="1.7"):
        bench.BenchConfig(safety_factor=1.7)
