"""`vivla bench soak`: the pieces that decide its figures (the cycle watch itself runs in the slow soak run)."""

from __future__ import annotations

import argparse

import pytest

from vivla_ros.bench import soak


def test_memory_growth_is_a_trend_over_the_final_window_not_the_phase_of_two_samples():
    # 0.1 MB/min of growth, a 5 MB step at 10 min (outside a 20-min window ending at 30), and +-8 MB swings
    samples = [
        (t / 6, 100.0 + (5.0 if t >= 60 else 0.0) + 0.1 * t / 6 + (8.0 if t % 7 == 0 else 0.0)) for t in range(0, 181)
    ]
    g = soak.growth(samples, window_min=20.0, minutes=30.0)
    assert g == pytest.approx(1.7, abs=0.2)  # (30 - 1.5) - (10 + 1.5) min of 0.1 MB/min
    assert abs(soak.endpoint_growth(samples, 20.0, 30.0) - 2.0) < 9.0
    assert soak.growth(samples[:55], window_min=20.0, minutes=9.0) == pytest.approx(0.4, abs=0.2)  # a short run
    assert soak.growth(samples[:1], window_min=20.0, minutes=30.0) is None
    # the trend: 0.1 MB/min over the 20-min window, the swings averaged out
    assert soak.trend_growth(samples, 20.0, 30.0) == pytest.approx(2.0, abs=0.3)
    flat = [(t / 6, 100.0 + (8.0 if t % 7 == 0 else 0.0)) for t in range(0, 181)]
    assert abs(soak.trend_growth(flat, 20.0, 30.0)) < 0.5
    assert soak.trend_growth(samples[:2], 20.0, 30.0) is None


def test_soak_refuses_bad_arguments():
    parser = argparse.ArgumentParser()
    soak.add_arguments(parser)
    with pytest.raises(ValueError, match="minutes"):
        soak.run(parser.parse_args(["--minutes", "0"]))
    with pytest.raises(ValueError, match="no_such_task"):
        soak.run(parser.parse_args(["--minutes", "1", "--tasks", "no_such_task"]))


def test_rss_parts_split_this_process_by_kind_of_mapping():
    import os

    import numpy as np
    import psutil

    parts = soak.rss_parts_mb(os.getpid())
    assert set(parts) == {"heap", "anon", "file", "shm", "other"}
    assert parts["file"] > 5  # the interpreter and numpy are mapped files
    assert abs(sum(parts.values()) - psutil.Process().memory_info().rss / 2**20) < 8  # the same RSS, split
    block = np.ones(64 * 2**20 // 8)  # 64 MB, mmapped by glibc: anonymous
    assert soak.rss_parts_mb(os.getpid())["anon"] > parts["anon"] + 60
    del block
    assert soak.rss_parts_mb(2**31) is None  # no such process


def test_parts_range_covers_the_final_window():
    samples = [(float(t), {"heap": 20.0 + (12.0 if t % 2 else 0.0), "anon": 80.0}) for t in range(31)]
    assert soak.parts_range(samples, 20.0, 30.0) == {"heap": [20.0, 32.0], "anon": [80.0, 80.0]}
    assert soak.parts_range([], 20.0, 30.0) == {}
