"""`vivla bench e2e` prints its keys (a short run; slow: it brings up the whole stack as child processes)."""

from __future__ import annotations

import argparse

import pytest

from tests.test_oneshot_demo import safe_policy  # noqa: F401  (module fixture)
from vivla_ros.bench import e2e


@pytest.mark.slow
def test_bench_e2e_reports_latency_keys(safe_policy):  # noqa: F811
    parser = argparse.ArgumentParser()
    e2e.add_arguments(parser)
    res = e2e.run(parser.parse_args(["--duration", "4", "--checkpoint", str(safe_policy), "--repeats", "3"]))
    for key in ("e2e_ms_p50", "e2e_ms_p95", "chunk_hz", "obs_age_ms_p95", "inference_ms_p50", "e2e_over_inference"):
        assert key in res
    assert res["chunks"] > 0 and res["e2e_ms_p50"] > 0
