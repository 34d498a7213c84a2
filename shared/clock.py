"""Service clocks and the NTP-style offset estimate that puts several hosts on one timeline.

Every service stamps its messages with its own :class:`Clock` (monotonic and wall-clock
nanoseconds). Hosts' clocks may differ by seconds (monotonic clocks count from each host's
boot), so anything that aligns streams across hosts (the recorder) asks each service's
``clock`` queryable a few times and keeps the exchange with the smallest round trip::

    t1 = our send, t2 = their receive, t3 = their reply, t4 = our receive
    offset = ((t2 - t1) + (t3 - t4)) / 2      their clock minus ours
    rtt    = (t4 - t1) - (t3 - t2)

The error of one exchange is at most ``rtt / 2`` (the path's asymmetry), so the minimum-RTT
sample bounds the error best. Safety code never uses these offsets: watchdogs judge freshness
on their own host's clock only.

:class:`Clock` is injectable so tests (and rehearsals) can run one service with a clock that
is deliberately seconds off.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass


@dataclass(frozen=True)
class Clock:
    """A service's clocks: this host's monotonic and wall clocks, plus a fixed offset (0 in production)."""

    offset_ns: int = 0

    def mono_ns(self) -> int:
        return time.monotonic_ns() + self.offset_ns

    def wall_ns(self) -> int:
        return time.time_ns() + self.offset_ns


SYSTEM_CLOCK = Clock()


@dataclass(frozen=True)
class ClockSample:
    """One request/reply exchange: our send/receive and their receive/reply times (monotonic ns)."""

    t1_ns: int
    t2_ns: int
    t3_ns: int
    t4_ns: int
    wall_t2_ns: int = 0
    wall_t1_ns: int = 0

    @property
    def offset_ns(self) -> int:
        return ((self.t2_ns - self.t1_ns) + (self.t3_ns - self.t4_ns)) // 2

    @property
    def rtt_ns(self) -> int:
        return max(0, (self.t4_ns - self.t1_ns) - (self.t3_ns - self.t2_ns))


@dataclass(frozen=True)
class ClockEstimate:
    """Their monotonic clock minus ours, with the bound ``rtt / 2`` on its error."""

    offset_ns: int
    rtt_ns: int
    samples: int
    wall_offset_ns: int = 0

    @property
    def error_bound_ns(self) -> int:
        return self.rtt_ns // 2

    def to_local_ns(self, their_ns: int) -> int:
        """A time stamped on their monotonic clock, on ours."""
        return their_ns - self.offset_ns

    def as_dict(self) -> dict[str, float]:
        return {
            "offset_mono_s": self.offset_ns * 1e-9,
            "offset_wall_s": self.wall_offset_ns * 1e-9,
            "rtt_ms": self.rtt_ns * 1e-6,
            "error_bound_ms": self.error_bound_ns * 1e-6,
            "samples": float(self.samples),
        }


def estimate(samples: Sequence[ClockSample]) -> ClockEstimate:
    """The minimum-RTT exchange of ``samples`` (at least one)."""
    if not samples:
        raise ValueError("estimate needs at least one clock sample")
    best = min(samples, key=lambda s: s.rtt_ns)
    wall = 0
    if best.wall_t1_ns:
        # Wall-clock offset from the same exchange: their wall time at t2 against ours at the midpoint.
        wall = best.wall_t2_ns - (best.wall_t1_ns + (best.t2_ns - best.t1_ns - best.offset_ns))
    return ClockEstimate(offset_ns=best.offset_ns, rtt_ns=best.rtt_ns, samples=len(samples), wall_offset_ns=wall)
