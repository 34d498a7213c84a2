"""Robot-side chunk executor: aggregation maths, timestamp alignment, late chunks, freshness."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tripilot.services.robot.policy_executor import ChunkExecutor, PolicyExecConfig, split_action

DT = 0.02


def _chunk(value_fn, n: int = 50) -> np.ndarray:
    return np.stack([np.full(17, value_fn(i), dtype=np.float64) for i in range(n)])


def test_rows_are_picked_by_time_not_by_arrival() -> None:
    ex = ChunkExecutor(PolicyExecConfig(aggregation_k=0.0))
    # Observation at t=10.0 s; the chunk arrives 120 ms later (inference + network): row 6 applies now.
    assert ex.add(_chunk(float), t_obs_s=10.0, dt_s=DT, now_s=10.12)
    assert ex.action(10.12)[0] == pytest.approx(6.0)
    assert ex.action(10.2)[0] == pytest.approx(10.0)
    assert ex.action(10.209)[0] == pytest.approx(10.0), "nearest row"


def test_exponential_weights_oldest_first() -> None:
    k = 0.5
    ex = ChunkExecutor(PolicyExecConfig(aggregation_k=k))
    ex.add(_chunk(lambda i: 1.0), t_obs_s=0.0, dt_s=DT, now_s=0.01)  # oldest
    ex.add(_chunk(lambda i: 2.0), t_obs_s=0.1, dt_s=DT, now_s=0.11)
    ex.add(_chunk(lambda i: 4.0), t_obs_s=0.2, dt_s=DT, now_s=0.21)  # newest
    w = np.exp(-k * np.arange(3))
    expected = (w * np.array([1.0, 2.0, 4.0])).sum() / w.sum()
    got = ex.action(0.22)
    assert got is not None and np.allclose(got, expected)
    # k = 0: a plain mean of every chunk that covers now.
    ex0 = ChunkExecutor(PolicyExecConfig(aggregation_k=0.0))
    for v, t in ((1.0, 0.0), (2.0, 0.1), (4.0, 0.2)):
        ex0.add(_chunk(lambda i, v=v: v), t_obs_s=t, dt_s=DT, now_s=t + 0.01)
    assert np.allclose(ex0.action(0.22), 7.0 / 3.0)


def test_chunks_that_no_longer_cover_now_drop_out_of_the_mean() -> None:
    ex = ChunkExecutor(PolicyExecConfig(aggregation_k=0.0, freshness_ms=5000))
    ex.add(_chunk(lambda i: 1.0, n=10), t_obs_s=0.0, dt_s=DT, now_s=0.0)  # covers 0 .. 0.19 s
    ex.add(_chunk(lambda i: 3.0, n=50), t_obs_s=0.1, dt_s=DT, now_s=0.1)
    assert np.allclose(ex.action(0.15), 2.0)
    assert np.allclose(ex.action(0.5), 3.0)


def test_late_chunks_are_dropped_and_counted() -> None:
    ex = ChunkExecutor(PolicyExecConfig(max_latency_ms=200.0))
    assert not ex.add(_chunk(float), t_obs_s=1.0, dt_s=DT, now_s=1.25)  # 250 ms after its observation
    assert not ex.add(_chunk(float, n=5), t_obs_s=1.0, dt_s=DT, now_s=1.15)  # all 5 rows in the past
    assert ex.dropped_late == 2 and ex.accepted == 0
    assert ex.action(1.25) is None, "nothing accepted: hold"
    bad = np.full((5, 17), math.nan)
    assert not ex.add(bad, t_obs_s=1.0, dt_s=DT, now_s=1.0) and ex.dropped_invalid == 1
    assert ex.counters()["policy_chunks_dropped_late"] == 2


def test_silent_policy_goes_stale_and_holds() -> None:
    ex = ChunkExecutor(PolicyExecConfig(freshness_ms=300.0))
    ex.add(_chunk(float, n=100), t_obs_s=0.0, dt_s=DT, now_s=0.05)  # covers 2 s
    assert ex.action(0.3) is not None
    assert ex.action(0.36) is None, "chunk still covers now, but the policy is past its freshness budget"
    assert ex.stale_ticks == 1
    ex.clear()
    assert ex.action(0.37) is None


def test_split_action_layout() -> None:
    a = np.arange(17.0)
    base, q, g = split_action(a)
    assert base.tolist() == [0, 1, 2]
    assert q.tolist() == [3, 4, 5, 6, 7, 8, 10, 11, 12, 13, 14, 15]
    assert g.tolist() == [9, 16]
