"""``vivla bench latched``: the DDS profile bench's traffic runs and counts every latched delivery."""

from __future__ import annotations

import pytest

from vivla_ros.bench.latched import TOPICS, LatchedBenchConfig, run_profile


def test_the_config_refuses_bad_values_and_quotes_them():
    with pytest.raises(ValueError, match="readers >= 1"):
        LatchedBenchConfig(readers=0)
    with pytest.raises(ValueError, match="0.2"):
        LatchedBenchConfig(gap_s=0.2, late_s=0.5)


def test_a_short_run_with_the_stack_profile_delivers_every_latched_message():
    cfg = LatchedBenchConfig(readers=2, bursts=2, gap_s=1.0, late_s=0.5, settle_s=2.0)
    out = run_profile("vivla", cfg)
    assert out["expected"] == 2 * 2 * len(TOPICS)
    assert out["deliveries"] == out["expected"] and out["missing"] == 0, out
    assert 0 <= out["late"] <= out["deliveries"]
    assert 0 < out["delay_ms_p50"] <= out["delay_ms_max"], out
