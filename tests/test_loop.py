"""The fixed-rate loop helper: schedule, overrun accounting, statistics."""

from __future__ import annotations

import itertools
import threading
import time

import pytest

from tripilot.shared.loop import RateLoop, Samples, paced


def run_for(loop: RateLoop, body, seconds: float) -> None:
    stop = threading.Event()
    timer = threading.Timer(seconds, stop.set)
    timer.start()
    loop.run(body, stop)
    timer.cancel()


def test_ticks_follow_absolute_deadlines_without_drift():
    loop = RateLoop("t", 100.0)
    stamps: list[float] = []
    run_for(loop, stamps.append, 0.5)
    assert 40 <= loop.ticks <= 51
    # Deadlines are t0 + k*period: the k-th tick is never early.
    t0 = stamps[0]
    assert all(t >= t0 + k * 0.01 - 1e-4 for k, t in enumerate(stamps))


def test_a_slow_body_counts_overruns_and_skips_instead_of_bursting():
    loop = RateLoop("slow", 200.0, warn_overruns=False)
    stamps: list[float] = []

    def body(now: float) -> None:
        stamps.append(now)
        if len(stamps) == 5:
            time.sleep(0.05)  # ten periods late

    run_for(loop, body, 0.3)
    assert loop.overruns >= 1
    gaps = [b - a for a, b in itertools.pairwise(stamps)]
    # After the stall the loop must not fire a burst of back-to-back catch-up ticks.
    assert sum(1 for g in gaps[5:10] if g < 0.001) <= 1


def test_stats_report_rate_and_jitter():
    loop = RateLoop("s", 50.0)
    run_for(loop, lambda now: None, 0.4)
    s = loop.stats()
    assert s.name == "s" and s.rate_hz == 50.0 and s.ticks == loop.ticks
    assert 20 < s.achieved_hz < 60
    assert 0.0 <= s.jitter_p50_ms <= s.jitter_p99_ms <= s.jitter_max_ms
    assert "overruns" in loop.summary_line()


def test_a_stall_shows_in_the_jitter_and_the_overruns():
    loop = RateLoop("stall", 100.0, warn_overruns=False)
    stalled = []

    def body(now: float) -> None:
        if loop.ticks == 5 and not stalled:
            stalled.append(now)
            time.sleep(0.055)  # one 55 ms stall in a 10 ms loop

    run_for(loop, body, 0.3)
    s = loop.stats()
    assert s.overruns >= 1
    assert s.jitter_max_ms >= 40.0, s  # the stall, not one period's worth


def test_bad_rate_is_rejected():
    with pytest.raises(ValueError, match="rate_hz"):
        RateLoop("x", 0.0)


def test_samples_percentiles():
    s = Samples(window=100)
    for v in range(1, 101):
        s.add(float(v))
    p50, p99, mx, n = s.summary()
    assert (round(p50), round(p99), mx, n) == (50, 99, 100.0, 100)


def _run_briefly(loop: RateLoop) -> None:
    stop = threading.Event()
    t = threading.Thread(target=loop.run, args=(lambda now: stop.set() if loop.ticks >= 2 else None, stop))
    t.start()
    t.join(timeout=30.0)
    assert not t.is_alive()


def test_a_refused_real_time_priority_falls_back_to_nice_and_says_why(monkeypatch, caplog):
    import logging
    import os

    def refuse(*_args):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse, raising=False)
    monkeypatch.setattr(os, "setpriority", lambda *_a: None)
    caplog.set_level(logging.INFO, logger="tripilot.shared.loop")
    loop = RateLoop("test.rt", 200.0, nice=-3, rt_priority=20)
    _run_briefly(loop)
    assert loop.priority == "nice -3"
    line = next(r.getMessage() for r in caplog.records if "test.rt" in r.getMessage())
    assert "runs at nice -3 priority" in line and "SCHED_FIFO 20" in line and "not permitted" in line


def test_no_priority_at_all_is_named_in_one_line(monkeypatch, caplog):
    import logging
    import os

    def refuse(*_args):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse, raising=False)
    monkeypatch.setattr(os, "setpriority", refuse)
    caplog.set_level(logging.INFO, logger="tripilot.shared.loop")
    loop = RateLoop("test.none", 200.0, nice=-10, rt_priority=5)
    _run_briefly(loop)
    assert loop.priority == "normal"
    lines = [r.getMessage() for r in caplog.records if "test.none" in r.getMessage()]
    assert len(lines) == 1 and "runs at normal priority" in lines[0] and "nice -10" in lines[0]


def test_every_keeps_its_rate_and_never_bursts_after_a_stall() -> None:
    from tripilot.shared.loop import Every

    every = Every(200.0)  # state inside a 500 Hz control loop
    fired = sum(every.due(k / 500.0) for k in range(5000))  # 10 s
    assert fired == 2000
    every = Every(10.0, slack_s=1.0)  # slack is at most half a period
    assert every.slack_s == 0.05
    assert every.due(0.0) and not every.due(0.04) and every.due(0.051)
    assert every.due(5.0) and not every.due(5.01)  # a stall: one tick, not a burst of the missed ones


def test_paced_spreads_a_burst_over_its_span_and_a_stop_releases_the_rest() -> None:
    """A camera frame set goes out as a trickle: the first item at once, the k-th no sooner than k/n of the span."""
    t0 = time.monotonic()
    times = [time.monotonic() - t0 for _ in paced(list(range(6)), 0.06)]
    for k, t in enumerate(times):
        assert t >= k * 0.01 - 1e-4, times  # never early (a busy host may make it late)
    assert list(paced([1, 2, 3], 0.0)) == [1, 2, 3] and list(paced([], 1.0)) == []
    stop = threading.Event()
    stop.set()
    t0 = time.monotonic()
    assert list(paced(list(range(6)), 10.0, stop)) == list(range(6))
    assert time.monotonic() - t0 < 5.0  # stopping: no 10 s wait
