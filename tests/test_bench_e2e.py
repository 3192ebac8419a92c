"""`vivla bench e2e` with the shipped policy, both layouts (slow: it brings up the whole stack twice)."""

from __future__ import annotations

import argparse

import pytest

from vivla_ros.bench import e2e


@pytest.mark.slow
def test_bench_e2e_reports_both_layouts_with_no_arm_error():
    parser = argparse.ArgumentParser()
    e2e.add_arguments(parser)
    res = e2e.run(parser.parse_args(["--duration", "5", "--repeats", "3"]))
    for key in (
        "e2e_ms_p50",
        "e2e_ms_p95",
        "chunk_hz",
        "obs_age_ms_p95",
        "inference_ms_p50",
        "e2e_over_inference",
        "layouts",
        "process_over_container",
    ):
        assert key in res
    assert res["layout"] == "container" and set(res["layouts"]) == {"container", "process"}
    for layout, r in res["layouts"].items():
        assert r["chunks"] > 0 and r["chunks_accepted"] > 0 and r["e2e_ms_p50"] > 0, (layout, r)
        assert r["arm_errors"] == [], (layout, r)
        assert r["sim_real_time_factor"] > 0.5, (layout, r)
        cs = r["command_stream"]  # from the sim's /diagnostics
        assert cs["commands_received"] > 1000 and cs["queue_overflows"] == 0, (layout, cs)


def test_bench_e2e_refuses_an_unknown_layout():
    parser = argparse.ArgumentParser()
    e2e.add_arguments(parser)
    with pytest.raises(ValueError, match="layouts"):
        e2e.run(parser.parse_args(["--layouts", "teleport"]))
