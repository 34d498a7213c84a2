"""Stale-input budgets for the cues: "stale inputs render zero cue" (tab:app_timing).

Each cue input has a freshness budget derived from its nominal rate: a few
periods of slack (one lost sample, scheduling jitter) but never less than a
floor, because at 100 Hz three periods is only 30 ms and a garbage-collection
pause or a busy core must not flicker the force channel off:

=====================  =======  =========  ==========  ===========
input                  rate     slack      floor       budget
=====================  =======  =========  ==========  ===========
clearance (lidar)      10 Hz    3 periods  50 ms       300 ms
follower_effort        100 Hz   3 periods  50 ms       50 ms
joint_state            100 Hz   3 periods  50 ms       50 ms
leader_state           200 Hz   3 periods  100 ms      100 ms
=====================  =======  =========  ==========  ===========

``leader_state`` is the age of the leader arms' newest joint sample (the
PiPER's 0x2A5-0x2A7 feedback, about 200 Hz as the simulated firmware sends it;
the vendor does not document the real rate; the station's own device, stamped
on its own clock): reflection renders g(q_lead) and guidance evaluates q_lead, so a
frozen leader sample gates both off as well (gravity compensation only, no
guidance), at the latest when the driver's own silence deadline (100 ms on the
rig) flags it as a fault; its 100 ms floor keeps a busy host's scheduling gaps
(the simulated firmware of ``--hardware sim-can`` shares the station's cores)
from flickering the force channel.

Ages are judged only on the receiver's own monotonic clock: :meth:`Freshness.update`
takes the *arrival* time stamped locally (``time.monotonic_ns()`` in the
subscriber callback), never the sender's header time, so no two hosts' clocks
are ever compared. An input that was never received is stale (its age counts
from when the tracker started), but that initial state is not a stale *event*;
events are fresh-to-stale edges, every one of them is counted, and each
transition is logged once.

**A link's own jitter.** An input's age counts from its send time (arrival less its excess delay over the
quickest delivery seen from its sender, ``transport.SenderClock``), so on a jittery link the newest sample can
already be 30 ms old when it arrives: at 150 ms RTT with +-15 ms jitter each way, one lost state plus one late
one crossed the 50 ms budget every few seconds, and each time the leaders' reflected torque dropped to gravity
for 40 ms (a 3 N m step in the operator's hand, tests/test_system.py's wall test). So each budget is widened by
the input's recent excess delay (its 95th percentile over the last ``JITTER_WINDOW`` samples), at most
``jitter_allowance_max_ms`` (50 ms): a steady jitter is the link, not staleness. A stall still ends every cue:
the longest a stalled input stays "fresh" is its budget plus that cap. On one host the allowance is about 0.

The log has hysteresis: an input that flaps (a second stale event within
``FLAP_WINDOW_S`` of the previous one: a stream arriving right at its budget on
a loaded host) gets one line saying so, then one count every ``FLAP_SUMMARY_S``,
and one line once it has held steady for ``FLAP_WINDOW_S`` again, instead of a
line per flip (the cue itself is still zeroed on every stale tick).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from ..config import setting

log = logging.getLogger(__name__)

CLEARANCE = "clearance"
FOLLOWER_EFFORT = "follower_effort"
JOINT_STATE = "joint_state"
LEADER_STATE = "leader_state"
INPUTS = (CLEARANCE, FOLLOWER_EFFORT, JOINT_STATE, LEADER_STATE)

#: A stale event this soon after the previous one means the input flaps; steady this long, it is steady again.
FLAP_WINDOW_S = 2.0
#: While an input flaps, its stale events are logged as one count this often.
FLAP_SUMMARY_S = 10.0
#: The jitter allowance is the 95th percentile of an input's excess delay over this many recent samples ...
JITTER_WINDOW = 200
#: ... recomputed every this many samples (a sort of 200 integers), once at least this many have arrived.
_JITTER_EVERY = 20


@dataclass(frozen=True)
class FreshnessConfig:
    """Rates (tab:app_timing), slack in periods and minimum budgets per cue input."""

    clearance_rate_hz: float = setting(10.0, "Lidar clearance profile rate", min=0.1, unit="Hz")
    clearance_slack_periods: float = setting(3.0, "Clearance is stale after this many periods", min=1.0)
    clearance_min_budget_ms: float = setting(50.0, "Never judge clearance stale sooner than this", min=1.0, unit="ms")
    follower_effort_rate_hz: float = setting(100.0, "Follower effort (robot state) rate", min=0.1, unit="Hz")
    follower_effort_slack_periods: float = setting(3.0, "Follower effort is stale after this many periods", min=1.0)
    follower_effort_min_budget_ms: float = setting(
        50.0, "Never judge follower effort stale sooner than this", min=1.0, unit="ms"
    )
    joint_state_rate_hz: float = setting(100.0, "Joint state rate (manipulability input)", min=0.1, unit="Hz")
    joint_state_slack_periods: float = setting(3.0, "Joint state is stale after this many periods", min=1.0)
    joint_state_min_budget_ms: float = setting(
        50.0, "Never judge joint state stale sooner than this", min=1.0, unit="ms"
    )
    leader_state_rate_hz: float = setting(
        200.0, "Leader arms' joint feedback rate (PiPER 0x2A5-0x2A7)", min=0.1, unit="Hz"
    )
    leader_state_slack_periods: float = setting(3.0, "The leader sample is stale after this many periods", min=1.0)
    leader_state_min_budget_ms: float = setting(
        100.0, "Never judge the leader sample stale sooner than this", min=1.0, unit="ms"
    )
    jitter_allowance_max_ms: float = setting(
        50.0,
        "Each budget is widened by its input's recent excess delay (a link's own jitter: the 95th percentile over "
        "the last 200 samples), at most this; 0 = fixed budgets",
        min=0.0,
        unit="ms",
    )

    def budgets_ms(self) -> dict[str, float]:
        """Budget per input: max(slack x period, floor)."""
        out: dict[str, float] = {}
        for name in INPUTS:
            rate = float(getattr(self, f"{name}_rate_hz"))
            slack = float(getattr(self, f"{name}_slack_periods"))
            floor = float(getattr(self, f"{name}_min_budget_ms"))
            out[name] = max(slack * 1e3 / rate, floor)
        return out


class InputState(NamedTuple):
    """One input's freshness: stale or not, and its age on the receiver's clock."""

    stale: bool
    age_ms: float


@dataclass(frozen=True)
class FreshnessSnapshot:
    """Every input at once, in a fixed order, as the CueStatus message carries it."""

    inputs: tuple[str, ...]
    stale: np.ndarray
    age_ms: np.ndarray
    budget_ms: np.ndarray
    stale_events: np.ndarray


class _TransitionLog:
    """What the log says about one input: every transition while it is steady, counts while it flaps."""

    def __init__(self, name: str, budget_ms: float) -> None:
        self.name, self.budget_ms = name, budget_ms
        self.flapping = False
        self.last_stale_ns: int | None = None  # the previous stale event
        self.last_edge_ns = 0
        self.window_ns = 0  # start of the current count while flapping
        self.pending = 0  # stale events not yet in a line

    def edge(self, stale: bool, now_ns: int, age_ns: int, events: int) -> None:
        """A transition (``stale``: fresh to stale)."""
        self.last_edge_ns = now_ns
        if stale:
            flap = self.last_stale_ns is not None and now_ns - self.last_stale_ns < FLAP_WINDOW_S * 1e9
            self.last_stale_ns = now_ns
            if self.flapping:
                self.pending += 1
                return
            if flap:
                self.flapping, self.window_ns, self.pending = True, now_ns, 1
                log.warning(
                    "cue input %s flaps between stale and fresh (budget %.1f ms): counting its stale events "
                    "instead of logging each; %d stale events so far",
                    self.name,
                    self.budget_ms,
                    events,
                )
                return
            log.warning(
                "cue input %s stale: no sample for %.1f ms (budget %.1f ms), cue zeroed; %d stale events",
                self.name,
                age_ns / 1e6,
                self.budget_ms,
                events,
            )
        elif not self.flapping:
            log.info("cue input %s fresh (budget %.1f ms)", self.name, self.budget_ms)

    def tick(self, stale: bool, now_ns: int, age_ns: int) -> None:
        """While flapping: one count per summary period, one line once the input holds steady."""
        if not self.flapping:
            return
        if now_ns - self.last_edge_ns >= FLAP_WINDOW_S * 1e9:
            self.flapping = False
            span_s = (now_ns - self.window_ns) * 1e-9
            if stale:
                log.warning(
                    "cue input %s stopped flapping and is stale: no sample for %.1f ms (budget %.1f ms), cue "
                    "zeroed; %d stale events in the last %.1f s",
                    self.name,
                    age_ns / 1e6,
                    self.budget_ms,
                    self.pending,
                    span_s,
                )
            else:
                log.info(
                    "cue input %s steady and fresh again; %d stale events in the last %.1f s",
                    self.name,
                    self.pending,
                    span_s,
                )
            self.pending = 0
        elif now_ns - self.window_ns >= FLAP_SUMMARY_S * 1e9:
            log.warning(
                "cue input %s still flapping: %d stale events in the last %.1f s (budget %.1f ms)",
                self.name,
                self.pending,
                (now_ns - self.window_ns) * 1e-9,
                self.budget_ms,
            )
            self.window_ns, self.pending = now_ns, 0


class Freshness:
    """Tracks when each input last arrived and judges staleness against its budget. Thread-safe.

    ``update`` may be called from subscriber callbacks, ``check`` from a loop.
    """

    def __init__(
        self, budgets_ms: Mapping[str, float], *, start_ns: int | None = None, jitter_allowance_max_ms: float = 0.0
    ) -> None:
        if not budgets_ms:
            raise ValueError("Freshness needs at least one input")
        for name, budget in budgets_ms.items():
            if not budget > 0.0:
                raise ValueError(f"input {name!r}: budget must be > 0 ms, got {budget}")
        self._names = tuple(budgets_ms)
        self._budget_ns = {name: round(float(b) * 1e6) for name, b in budgets_ms.items()}
        t0 = time.monotonic_ns() if start_ns is None else int(start_ns)
        self._last_ns: dict[str, int | None] = dict.fromkeys(self._names)
        self._start_ns = t0
        self._stale = dict.fromkeys(self._names, True)
        self._events = dict.fromkeys(self._names, 0)
        self._log = {name: _TransitionLog(name, self._budget_ns[name] / 1e6) for name in self._names}
        self._jitter_cap_ns = round(max(0.0, jitter_allowance_max_ms) * 1e6)
        self._excess: dict[str, deque[int]] = {name: deque(maxlen=JITTER_WINDOW) for name in self._names}
        self._allow_ns = dict.fromkeys(self._names, 0)
        self._seen = dict.fromkeys(self._names, 0)
        self._lock = threading.Lock()

    @classmethod
    def from_config(cls, cfg: FreshnessConfig, *, start_ns: int | None = None) -> Freshness:
        return cls(cfg.budgets_ms(), start_ns=start_ns, jitter_allowance_max_ms=cfg.jitter_allowance_max_ms)

    @property
    def inputs(self) -> tuple[str, ...]:
        return self._names

    def budget_ms(self, name: str) -> float:
        """The budget in force: the configured one plus the input's jitter allowance."""
        name = self._known(name)
        with self._lock:
            return (self._budget_ns[name] + self._allow_ns[name]) / 1e6

    def _known(self, name: str) -> str:
        if name not in self._budget_ns:
            raise KeyError(f"unknown cue input {name!r}; known: {', '.join(self._names)}")
        return name

    def update(self, name: str, t_recv_ns: int, excess_ns: int = 0) -> None:
        """Record an arrival, stamped on this host's monotonic clock (``Received.t_sent_ns``: less its excess
        delay ``excess_ns``, which feeds the jitter allowance). Older stamps never move time back."""
        self._known(name)
        with self._lock:
            last = self._last_ns[name]
            if last is None or t_recv_ns > last:
                self._last_ns[name] = int(t_recv_ns)
            if self._jitter_cap_ns:
                window = self._excess[name]
                window.append(max(0, int(excess_ns)))
                self._seen[name] += 1
                if self._seen[name] % _JITTER_EVERY == 0:
                    ranked = sorted(window)
                    self._allow_ns[name] = min(self._jitter_cap_ns, ranked[(95 * (len(ranked) - 1)) // 100])

    def check(self, now_ns: int) -> dict[str, InputState]:
        """(stale, age_ms) per input at ``now_ns``; counts and logs transitions."""
        out: dict[str, InputState] = {}
        with self._lock:
            for name in self._names:
                last = self._last_ns[name]
                ref = self._start_ns if last is None else last
                age_ns = max(0, now_ns - ref)
                budget_ns = self._budget_ns[name] + self._allow_ns[name]
                stale = last is None or age_ns > budget_ns
                self._log[name].budget_ms = budget_ns / 1e6  # what the log lines say is the budget in force
                if stale != self._stale[name]:
                    self._stale[name] = stale
                    if stale:
                        self._events[name] += 1
                    self._log[name].edge(stale, now_ns, age_ns, self._events[name])
                else:
                    self._log[name].tick(stale, now_ns, age_ns)
                out[name] = InputState(stale, age_ns / 1e6)
        return out

    def is_fresh(self, name: str, now_ns: int) -> bool:
        """Shorthand for ``not check(now_ns)[name].stale``."""
        return not self.check(now_ns)[self._known(name)].stale

    @property
    def stale_events(self) -> dict[str, int]:
        """Fresh-to-stale transitions per input so far."""
        with self._lock:
            return dict(self._events)

    def snapshot(self, now_ns: int) -> FreshnessSnapshot:
        """All inputs in order, for the CueStatus message (ages are finite: never-received counts from start)."""
        states = self.check(now_ns)
        events = self.stale_events
        return FreshnessSnapshot(
            inputs=self._names,
            stale=np.array([states[n].stale for n in self._names], dtype=bool),
            age_ms=np.array([states[n].age_ms for n in self._names], dtype=np.float64),
            budget_ms=np.array([self.budget_ms(n) for n in self._names], dtype=np.float64),
            stale_events=np.array([events[n] for n in self._names], dtype=np.int64),
        )
