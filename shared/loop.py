"""The one fixed-rate loop helper, and latency sample statistics.

:class:`RateLoop` ticks on the monotonic clock at absolute deadlines
(``t0 + k * period``), so small delays do not accumulate into drift. A tick that
starts more than one period late counts as an overrun and the schedule skips
ahead instead of bursting to catch up (a burst of stale control outputs is
worse than a skipped one). It keeps jitter statistics over a rolling window;
:meth:`RateLoop.stats` reports them (services log them on exit and answer them
on the ``stats`` queryable).
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from typing import TypeVar

import numpy as np

from .messages import LoopStats

T = TypeVar("T")

log = logging.getLogger(__name__)

_WINDOW = 4096


class Samples:
    """A rolling window of float samples (milliseconds) with percentiles. Thread-safe."""

    def __init__(self, window: int = _WINDOW) -> None:
        self._buf: deque[float] = deque(maxlen=window)
        self._lock = threading.Lock()
        self.count = 0

    def add(self, value: float) -> None:
        with self._lock:
            self._buf.append(value)
            self.count += 1

    def percentiles(self, *qs: float) -> list[float]:
        with self._lock:
            if not self._buf:
                return [0.0 for _ in qs]
            arr = np.fromiter(self._buf, dtype=np.float64)
        return [float(np.percentile(arr, q)) for q in qs]

    def summary(self) -> tuple[float, float, float, int]:
        """(p50, p99, max, count)."""
        with self._lock:
            if not self._buf:
                return (0.0, 0.0, 0.0, 0)
            arr = np.fromiter(self._buf, dtype=np.float64)
            count = self.count
        return (float(np.percentile(arr, 50)), float(np.percentile(arr, 99)), float(arr.max()), count)

    def clear(self) -> None:
        with self._lock:
            self._buf.clear()
            self.count = 0


def raise_process_priority(nice: int, who: str) -> bool:
    """Give every thread of this process (and every thread it starts later) the nice value ``nice``.

    Why the whole process: a Python control loop is only as fast as whichever thread holds the GIL.
    Raising the loop's thread alone leaves a Zenoh callback or a publisher thread that holds the GIL at
    normal priority; on a busy host it is preempted mid-bytecode and the raised loop waits behind it
    (priority inversion). Threads inherit the nice value of the thread that starts them, so call this
    before starting any. Returns whether it was allowed; says so in one line either way.
    """
    if not hasattr(os, "setpriority"):
        return False
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        tids = [threading.get_native_id()]
    try:
        for tid in tids:
            os.setpriority(os.PRIO_PROCESS, tid, nice)
    except OSError as exc:
        log.warning(
            "%s: runs at normal priority: nice %d for its threads not permitted (%s; needs CAP_SYS_NICE)",
            who,
            nice,
            exc.strerror or exc,
        )
        return False
    log.info("%s: all threads at nice %d", who, nice)
    return True


class RateLoop:
    """Run ``body(now_s)`` at ``rate_hz`` until ``stop`` is set.

    ``body`` receives the tick's monotonic time in seconds. Exceptions propagate
    (the service decides what is safe); the loop itself never swallows errors.
    """

    def __init__(
        self,
        name: str,
        rate_hz: float,
        *,
        warn_overruns: bool = True,
        nice: int | None = None,
        rt_priority: int = 0,
    ) -> None:
        if rate_hz <= 0:
            raise ValueError(f"loop {name}: rate_hz must be > 0, got {rate_hz}")
        self.name = name
        self.rate_hz = float(rate_hz)
        self.period_s = 1.0 / self.rate_hz
        self.ticks = 0
        self.overruns = 0
        self._period_ms = Samples()
        self._jitter_ms = Samples()
        self._busy_ms = Samples()
        self._t_first: float | None = None
        self._t_last: float | None = None
        self._warn = warn_overruns
        self._last_warn = 0.0
        self.nice = nice
        self.rt_priority = rt_priority
        self.priority = "normal"  # what the loop's thread actually got, for logs and stats

    def _raise_priority(self) -> None:
        """Raise this loop's thread: real-time (SCHED_FIFO) if asked and allowed, else a lower nice value.

        A safety loop (watchdog, haptics) that a busy host starves is late exactly when it matters. On
        Linux both are set per thread, through its thread id. SCHED_FIFO needs CAP_SYS_NICE or an
        ``rtprio`` limit (``ulimit -r``), a negative nice CAP_SYS_NICE; without them the loop runs at the
        best it may and says so in one line. The kernel's real-time throttling (95 % of each second by
        default) keeps a real-time loop from ever freezing the host.
        """
        tid = threading.get_native_id()
        denied: list[str] = []
        if self.rt_priority > 0 and hasattr(os, "sched_setscheduler"):
            try:
                os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(self.rt_priority))
                self.priority = f"SCHED_FIFO {self.rt_priority}"
                log.info("loop %s: real-time priority (SCHED_FIFO %d)", self.name, self.rt_priority)
                return
            except OSError as exc:
                denied.append(f"SCHED_FIFO {self.rt_priority}: {exc.strerror or exc}")
        if self.nice is not None and hasattr(os, "setpriority"):
            try:
                os.setpriority(os.PRIO_PROCESS, tid, self.nice)
                self.priority = f"nice {self.nice}"
            except OSError as exc:
                denied.append(f"nice {self.nice}: {exc.strerror or exc}")
        if denied:
            log.warning(
                "loop %s: runs at %s priority; not permitted: %s (needs CAP_SYS_NICE, or `ulimit -r` for SCHED_FIFO)",
                self.name,
                self.priority,
                "; ".join(denied),
            )
        elif self.nice is not None:
            log.info("loop %s: priority nice %d", self.name, self.nice)

    def run(self, body: Callable[[float], None], stop: threading.Event) -> None:
        self._raise_priority()
        period = self.period_s
        next_t = time.monotonic()
        prev_start: float | None = None
        while not stop.is_set():
            now = time.monotonic()
            delay = next_t - now
            if delay > 0:
                # No busy-wait: on a 2-core host a spinning loop starves its neighbours.
                if stop.wait(delay):
                    break
                now = time.monotonic()
            lateness = now - next_t
            # Jitter is how late the tick started against its schedule, stalls included (measured before
            # the skip-ahead below, which would otherwise hide every stall longer than a period).
            self._jitter_ms.add(max(0.0, lateness) * 1e3)
            if lateness > period:
                self.overruns += 1
                skipped = int(lateness // period)
                next_t += skipped * period
                if self._warn and now - self._last_warn > 5.0:
                    self._last_warn = now
                    log.warning(
                        "loop %s overran: %.1f ms late (period %.1f ms); %d overruns so far",
                        self.name,
                        lateness * 1e3,
                        period * 1e3,
                        self.overruns,
                    )
            if prev_start is not None:
                self._period_ms.add((now - prev_start) * 1e3)
            prev_start = now
            if self._t_first is None:
                self._t_first = now
            self._t_last = now
            body(now)
            self.ticks += 1
            self._busy_ms.add((time.monotonic() - now) * 1e3)
            next_t += period

    def stats(self) -> LoopStats:
        period_p50, period_p99 = self._period_ms.percentiles(50, 99)
        j50, j99, jmax, _ = self._jitter_ms.summary()
        (busy_p99,) = self._busy_ms.percentiles(99)
        achieved = 0.0
        if self._t_first is not None and self._t_last is not None and self.ticks > 1:
            span = self._t_last - self._t_first
            achieved = (self.ticks - 1) / span if span > 0 else 0.0
        return LoopStats(
            name=self.name,
            rate_hz=self.rate_hz,
            ticks=self.ticks,
            overruns=self.overruns,
            achieved_hz=achieved,
            period_p50_ms=period_p50,
            period_p99_ms=period_p99,
            jitter_p50_ms=j50,
            jitter_p99_ms=j99,
            jitter_max_ms=jmax,
            busy_p99_ms=busy_p99,
        )

    def summary_line(self) -> str:
        s = self.stats()
        return (
            f"loop {s.name}: {s.ticks} ticks at {s.achieved_hz:.1f}/{s.rate_hz:.0f} Hz, "
            f"{s.overruns} overruns, jitter p50 {s.jitter_p50_ms:.3f} ms p99 {s.jitter_p99_ms:.3f} ms "
            f"max {s.jitter_max_ms:.3f} ms, busy p99 {s.busy_p99_ms:.3f} ms"
        )


class Every:
    """A sub-rate inside a faster loop: ``due(now)`` is true at ``rate_hz`` on average, never bunched.

    Unlike "every n-th tick" it keeps the exact rate when the loop rate is not a
    multiple of it (200 Hz state inside a 500 Hz control loop). ``slack_s`` lets a
    tick up to that much early count (at most half a period), so a job whose
    period is a whole number of loop ticks fires on those ticks despite jitter
    (a 10 Hz job in a 30 Hz loop: every third tick, not every fourth). This is the
    one sub-rate helper: the robot's state and lidar ticks and the dashboard's
    scene, plot and status updates all use it.
    """

    def __init__(self, rate_hz: float, slack_s: float = 0.0) -> None:
        if rate_hz <= 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        if slack_s < 0:
            raise ValueError(f"slack_s must be >= 0, got {slack_s}")
        self.period_s = 1.0 / rate_hz
        self.slack_s = min(slack_s, 0.5 * self.period_s)
        self._next: float | None = None

    def due(self, now_s: float) -> bool:
        if self._next is None:
            self._next = now_s + self.period_s
            return True
        if now_s < self._next - self.slack_s:
            return False
        self._next += self.period_s
        if now_s - self._next > self.period_s:  # fell far behind: resynchronise instead of bursting
            self._next = now_s + self.period_s
        return True


def paced(items: Sequence[T], spread_s: float, stop: threading.Event | None = None) -> Iterator[T]:
    """Yield ``items`` spread evenly over ``spread_s`` (the first at once), so a burst goes out as a trickle.

    For one camera frame set: six frames of up to 0.3 MB put back to back are about 21 Zenoh batches, more
    than the 16 a link's bulk transmit queue holds (``zenoh.bulk_queue_batches``), so the last camera of a
    burst was the one a receiver lost whenever the link's sender thread was a moment late. ``stop`` cuts the
    waits short (the rest is yielded at once)."""
    n = len(items)
    gap = spread_s / n if n > 1 and spread_s > 0 else 0.0
    t0 = time.monotonic()
    for k, item in enumerate(items):
        wait = t0 + k * gap - time.monotonic()
        if wait > 0 and not (stop is not None and stop.is_set()):
            if stop is not None:
                stop.wait(wait)
            else:
                time.sleep(wait)
        yield item
