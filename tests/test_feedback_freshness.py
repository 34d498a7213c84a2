"""Freshness budgets: stale detection on the receiver's clock, event counting, and cues zeroed when stale."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from tripilot.shared.feedback.freshness import (
    CLEARANCE,
    FOLLOWER_EFFORT,
    JOINT_STATE,
    LEADER_STATE,
    Freshness,
    FreshnessConfig,
)
from tripilot.shared.feedback.pedal import PedalCue
from tripilot.shared.feedback.reflection import ForceReflection
from tripilot.shared.messages import CueStatus, Header, decode, encode

MS = 1_000_000


def test_budgets_follow_the_input_rates() -> None:
    budgets = FreshnessConfig().budgets_ms()
    assert budgets == {CLEARANCE: 300.0, FOLLOWER_EFFORT: 50.0, JOINT_STATE: 50.0, LEADER_STATE: 100.0}
    tight = FreshnessConfig(follower_effort_min_budget_ms=10.0, follower_effort_slack_periods=2.0)
    assert tight.budgets_ms()[FOLLOWER_EFFORT] == pytest.approx(20.0)


def test_never_received_is_stale_but_not_an_event() -> None:
    f = Freshness.from_config(FreshnessConfig(), start_ns=0)
    states = f.check(10 * MS)
    assert all(s.stale for s in states.values())
    assert states[CLEARANCE].age_ms == pytest.approx(10.0)
    assert f.stale_events == {CLEARANCE: 0, FOLLOWER_EFFORT: 0, JOINT_STATE: 0, LEADER_STATE: 0}


def test_stale_after_budget_and_fresh_again(caplog: pytest.LogCaptureFixture) -> None:
    f = Freshness({"effort": 50.0}, start_ns=0)
    caplog.set_level(logging.INFO, logger="tripilot.shared.feedback.freshness")
    f.update("effort", 100 * MS)
    assert f.check(150 * MS)["effort"] == (False, 50.0)  # exactly at the budget: still fresh
    assert f.check(151 * MS)["effort"].stale
    for t in range(152, 400, 7):  # the warning is logged once per transition, not per check
        assert f.check(t * MS)["effort"].stale
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "effort stale" in warnings[0].getMessage()
    f.update("effort", 400 * MS)
    assert not f.check(401 * MS)["effort"].stale
    assert f.stale_events == {"effort": 1}
    assert sum("fresh" in r.getMessage() for r in caplog.records) == 2  # first sample, and recovery


def test_a_flapping_input_is_counted_not_logged_per_flip(caplog: pytest.LogCaptureFixture) -> None:
    """A 100 Hz stream arriving right at its 50 ms budget flips stale/fresh many times a second (8,050 lines in
    5 minutes on a loaded station): the log says so once, counts it periodically, and says when it is steady."""
    f = Freshness({"effort": 50.0}, start_ns=0)
    caplog.set_level(logging.DEBUG, logger="tripilot.shared.feedback.freshness")
    t = 0
    flips_s = 30.0
    arrival = 0
    while t < int(flips_s * 1000):  # gaps of 40 ms (fresh) and 60 ms (stale) in turn, checked every millisecond
        if t >= arrival:
            f.update("effort", t * MS)
            arrival = t + (40 if (t // 100) % 2 else 60)
        f.check(t * MS)
        t += 1
    events = f.stale_events["effort"]
    assert events >= 100  # every stale event still counts (and the cue is zeroed each time)
    lines = [r for r in caplog.records if "effort" in r.getMessage()]
    # first fresh, first stale, fresh, "flaps", then one count per 10 s: not one line per flip
    assert len(lines) <= 4 + flips_s / 10 + 1, [r.getMessage() for r in lines]
    assert sum("flaps" in r.getMessage() for r in lines) == 1
    counted = [r.getMessage() for r in lines if "still flapping" in r.getMessage()]
    assert len(counted) >= 2
    # Steady again: one line says so, with the count since the last one.
    caplog.clear()
    for now in range(t, t + 3000, 5):
        f.update("effort", now * MS)
        assert not f.check(now * MS)["effort"].stale
    steady = [r.getMessage() for r in caplog.records]
    assert len(steady) <= 2 and "steady and fresh again" in steady[-1], steady  # (a count may fall due first)
    # A real outage later is logged at once, as before.
    caplog.clear()
    assert f.check((t + 3100) * MS)["effort"].stale
    assert [r.levelno for r in caplog.records] == [logging.WARNING]
    assert "effort stale: no sample for" in caplog.records[0].getMessage()


def test_injected_delays_and_drops_on_a_100_hz_stream() -> None:
    f = Freshness({"state": 50.0}, start_ns=0)
    rng = np.random.default_rng(1)
    arrivals = []
    t = 0.0
    for k in range(300):  # 3 s at 100 Hz with 0-3 ms jitter; gaps of 40 ms (fine) and 130 ms (stale)
        t = k * 10.0 + float(rng.uniform(0.0, 3.0))
        if 100 <= k < 103 or 200 <= k < 212:
            continue
        arrivals.append(t)
    stale_ms = 0
    i = 0
    for now in range(0, 3000):
        while i < len(arrivals) and arrivals[i] <= now:
            f.update("state", int(arrivals[i] * MS))
            i += 1
        s = f.check(now * MS)["state"]
        if now > 20:
            stale_ms += s.stale
    assert f.stale_events["state"] == 1
    assert 76 <= stale_ms <= 84  # the 130 ms gap minus the 50 ms budget, +-3 ms of jitter


def test_a_jittery_link_widens_the_budget_by_its_jitter_up_to_a_cap_and_a_stall_still_goes_stale() -> None:
    """At 100 Hz over a link with 0-40 ms of excess delay (+-15 ms of jitter each way, and the hosts' own), the
    sample after a lost one is up to 60 ms old when it lands: fixed budgets call that stale (and the station drops
    its reflected torque to gravity for it); the allowance learned from the excess delays does not. A stall is
    stale after the budget plus at most the cap."""

    def run(cap_ms: float, excess_ms: float) -> tuple[Freshness, list[int]]:
        f = Freshness({"state": 50.0}, start_ns=0, jitter_allowance_max_ms=cap_ms)
        rng = np.random.default_rng(3)
        arrivals = []
        for k in range(1, 400):  # 4 s; every 25th sample lost; excess uniform in [0, excess_ms]
            if k % 25 == 0:
                continue
            e = float(rng.uniform(0.0, excess_ms))
            arrivals.append((k * 10.0, e))  # sent at k*10 ms, arrives e ms late
        stale_at = []
        i = 0
        for now in range(0, 4000):
            while i < len(arrivals) and arrivals[i][0] + arrivals[i][1] <= now:
                sent, e = arrivals[i]
                f.update("state", int(sent * MS), int(e * MS))  # t_sent on our clock, and the excess
                i += 1
            if now > 2000 and f.check(now * MS)["state"].stale:  # after the allowance has been learned
                stale_at.append(now)
        return f, stale_at

    fixed, stale_fixed = run(0.0, 40.0)
    assert stale_fixed and fixed.budget_ms("state") == 50.0  # the control: fixed budgets flap on this link
    widened, stale_widened = run(50.0, 40.0)
    assert not stale_widened
    assert 34.0 <= widened.budget_ms("state") - 50.0 <= 40.0  # about the link's p95 excess delay
    quiet, _ = run(50.0, 0.5)
    assert quiet.budget_ms("state") <= 50.5  # one host: next to nothing
    # A stall: the budget plus at most the cap, whatever the excess delays were.
    capped, _ = run(20.0, 80.0)
    assert capped.budget_ms("state") == pytest.approx(70.0)
    last = 5000 * MS
    capped.update("state", last, 0)
    assert not capped.check(last + 70 * MS)["state"].stale
    assert capped.check(last + 71 * MS)["state"].stale
    assert FreshnessConfig().jitter_allowance_max_ms == 50.0


def test_a_10_hz_clearance_survives_two_lost_scans_not_three() -> None:
    f = Freshness.from_config(FreshnessConfig(), start_ns=0)
    f.update(CLEARANCE, 0)
    assert not f.check(300 * MS)[CLEARANCE].stale  # two scans lost (next would have come at 100, 200, 300)
    assert f.check(301 * MS)[CLEARANCE].stale


def test_only_the_receivers_clock_counts() -> None:
    f = Freshness({"x": 50.0}, start_ns=0)
    f.update("x", 500 * MS)
    f.update("x", 100 * MS)  # a late, reordered arrival stamp never moves time back
    assert f.check(540 * MS)["x"] == (False, 40.0)
    assert f.check(499 * MS)["x"] == (False, 0.0)  # a stamp ahead of "now" reads as age 0, not negative
    with pytest.raises(KeyError, match="unknown cue input"):
        f.update("y", 0)


def test_snapshot_fits_the_cue_status_message() -> None:
    f = Freshness.from_config(FreshnessConfig(), start_ns=0)
    f.update(FOLLOWER_EFFORT, 5 * MS)
    snap = f.snapshot(20 * MS)
    msg = CueStatus(
        header=Header(schema=1, source="t", seq=1, t_mono_ns=0, t_wall_ns=0),
        inputs=snap.inputs,
        stale=snap.stale,
        age_ms=snap.age_ms,
        budget_ms=snap.budget_ms,
        stale_events=snap.stale_events,
        channels_enabled=("pedal", "force", "guidance"),
    )
    back = decode(encode(msg), CueStatus)
    assert back.inputs == (CLEARANCE, FOLLOWER_EFFORT, JOINT_STATE, LEADER_STATE)
    assert back.stale.tolist() == [True, False, True, True]
    assert back.age_ms.tolist() == pytest.approx([20.0, 15.0, 20.0, 20.0])


class _Gravity:
    def gravity(self, q: np.ndarray) -> np.ndarray:
        out: np.ndarray = np.asarray(q, dtype=np.float64) * 2.0
        return out


def test_stale_inputs_render_zero_cue() -> None:
    """The station's pattern: check freshness on its own clock, pass None for a stale input."""
    fresh = Freshness.from_config(FreshnessConfig(), start_ns=0)
    cue = PedalCue()
    refl = ForceReflection(_Gravity())
    profile = np.full(360, 0.3)  # an obstacle all around
    q_lead = np.full(6, 0.1)
    effort = np.full(6, 3.0)
    centre_x, tau_j1 = [], []
    for tick in range(0, 1000, 20):  # 50 Hz station ticks; lidar stops at 200 ms, effort at 500 ms
        now_ns = tick * MS
        if tick <= 200 and tick % 100 == 0:
            fresh.update(CLEARANCE, now_ns)
        if tick <= 500:
            fresh.update(FOLLOWER_EFFORT, now_ns)
        state = fresh.check(now_ns)
        c = cue.step(np.array([0.2, 0.0, 0.0]), None if state[CLEARANCE].stale else profile, tick / 1e3)
        r = refl.step(q_lead, None if state[FOLLOWER_EFFORT].stale else effort, q_lead, tick / 1e3)
        centre_x.append(c.spring_centre_rad[0])
        tau_j1.append(r.tau_requested_nm[0])
    t = np.arange(0, 1000, 20)
    assert np.all(np.array(centre_x)[(t > 40) & (t <= 500)] == pytest.approx(-0.1))  # cue on while fresh
    assert np.all(np.array(centre_x)[t > 500] == 0.0)  # lidar silent > 300 ms: neutral
    reflected = -(3.0 - 0.2) * 0.5 + 0.2
    assert np.array(tau_j1)[t <= 540] == pytest.approx(reflected)
    assert np.array(tau_j1)[t > 560] == pytest.approx(0.2)  # effort silent > 50 ms: gravity only
    assert fresh.stale_events[CLEARANCE] == 1 and fresh.stale_events[FOLLOWER_EFFORT] == 1


def test_every_feedback_config_loads_validates_and_documents() -> None:
    from tripilot.shared.config import load, reference_markdown
    from tripilot.shared.errors import ConfigError
    from tripilot.shared.feedback import ClearanceConfig, GuidanceConfig, PedalCueConfig, ReflectionConfig

    for cls in (ClearanceConfig, PedalCueConfig, ReflectionConfig, GuidanceConfig, FreshnessConfig):
        assert load(cls) == cls()
        table = reference_markdown(cls, cls.__name__)
        assert table.count("\n| `") == len(cls.__dataclass_fields__)
    assert load(FreshnessConfig, overrides={"clearance_rate_hz": 5.0}).budgets_ms()[CLEARANCE] == 600.0
    with pytest.raises(ConfigError, match="clearance_slack_periods"):
        load(FreshnessConfig, overrides={"clearance_slack_periods": 0.5})
    with pytest.raises(ConfigError, match="n_bins"):
        load(ClearanceConfig, overrides={"n_bins": 2})
