"""`vivla bench soak`: the pieces that decide its figures (the cycle watch itself runs in the slow soak run)."""

from __future__ import annotations

import argparse

import pytest

from vivla_ros.bench import soak


def test_memory_growth_is_measured_over_the_final_window():
    samples = [(t, 100.0 + (5.0 if t >= 10 else 0.0) + 0.1 * t) for t in range(31)]
    assert soak.growth(samples, window_min=20.0, minutes=30.0) == pytest.approx(2.0)  # 10 .. 30 min: +0.1 MB/min
    assert soak.growth(samples[:10], window_min=20.0, minutes=9.0) == pytest.approx(0.6)  # a short run: last 2/3
    assert soak.growth(samples[:1], window_min=20.0, minutes=30.0) is None


def test_soak_refuses_bad_arguments():
    parser = argparse.ArgumentParser()
    soak.add_arguments(parser)
    with pytest.raises(ValueError, match="minutes"):
        soak.run(parser.parse_args(["--minutes", "0"]))
    with pytest.raises(ValueError, match="no_such_task"):
        soak.run(parser.parse_args(["--minutes", "1", "--tasks", "no_such_task"]))
