"""The policy node's chunk timing core (``vivla_ros.core.chunking``), against the controller's own executor."""

from __future__ import annotations

import numpy as np
import pytest

from vivla_ros import constants as C
from vivla_ros.core.chunking import ChunkingConfig, ChunkScheduler
from vivla_ros.core.smoothing import Chunk, ChunkExecutor, ExecutorConfig


@pytest.mark.parametrize("age", [0.0, 0.05, 0.35, 0.79, 0.81, 1.2, 1.718])
def test_an_expired_chunk_is_exactly_one_the_executor_refuses_as_stale(age):
    cfg = ChunkingConfig(action_rate_hz=10.0, chunk_size=8)
    times = cfg.point_times()  # [8]: 0.1 .. 0.8 s
    ex = ChunkExecutor(ExecutorConfig(watchdog_timeout_s=0.0))
    ex.reset(C.Q_HOME, 0.0)
    now = 10.0
    pos = np.tile(np.asarray(C.Q_HOME, float), (len(times), 1))  # [8, 7]
    ok, reason = ex.set_chunk(Chunk(now - age, times, pos), now)
    assert cfg.expired(now - age, now) == (not ok)
    assert ok or "stale" in reason
    assert cfg.expired(now - age, now, 2) == (age > 0.2)  # a shorter chunk expires sooner


def test_a_late_chunk_leaves_the_next_inference_due():
    cfg = ChunkingConfig(action_rate_hz=10.0, chunk_size=8, replan_fraction=0.5)
    s = ChunkScheduler(cfg)
    assert s.due(0.0)
    s.mark_late()  # computed too late: not published
    assert s.late == 1 and s.published == 0 and s.due(0.05)
    s.mark_published(0.1)
    assert not s.due(0.3) and s.due(0.5) and s.late == 1
    s.reset()
    assert s.due(0.31) and s.late == 1  # the count is the node's, over episodes
