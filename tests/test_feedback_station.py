"""The station's loops ticked by hand: device faults, follower faults, stale leader samples, firmware, cue data.

The station runs in this process on a peer Zenoh node; a second node plays the robot (it publishes
RobotState). Devices are the simulated ones, or the real drivers on simulated buses (``sim-can``) where a fault
has to come from the firmware: silence, bus-off.
"""

from __future__ import annotations

import dataclasses
import logging
import time
import uuid
from collections.abc import Callable, Iterator
from typing import Any

import msgspec
import numpy as np
import pytest

from tests.conftest import free_port, wait_for
from tripilot.services.cli import COMMANDS, build_parser, load_service_config
from tripilot.services.station.hardware_devices import SimStationOptions, StationDevices, build_station_devices
from tripilot.services.station.operator import POSES
from tripilot.services.station.service import (
    StationDeviceSet,
    StationRatesConfig,
    StationService,
    StationServiceConfig,
    driver_tau_clamped,
    follower_faults,
    pedal_driver_clamps,
    publish_rates_hz,
)
from tripilot.services.station.sim_devices import SimLeaderArms, SimPedal
from tripilot.shared import description as desc
from tripilot.shared import keys
from tripilot.shared import messages as m
from tripilot.shared.config import load
from tripilot.shared.devices import LeaderCommand, LeaderSample, PedalCommand
from tripilot.shared.hardware.canbus import fault_injector
from tripilot.shared.hardware.damiao import SimDamiaoBus
from tripilot.shared.hardware.piper import MitSent, SimPiperFirmware
from tripilot.shared.hardware.piper.firmware import LEGACY_X4, V183_TO_V187
from tripilot.shared.hardware.rig import StationRigConfig
from tripilot.shared.transport import Node, Received, ZenohConfig

HOME = np.asarray(POSES["home"], dtype=np.float64)
#: How long a test waits for a condition before it gives up: generous, because `run` returns as soon as the
#: condition holds, and on a loaded 2-core host the peer session and the first states can take seconds.
WAIT_S = 30.0


class Harness:
    """A StationService on a peer node, a 'robot' node beside it, and every station output captured."""

    def __init__(self, cfg: StationServiceConfig, devices: StationDeviceSet) -> None:
        port = free_port()
        rid = f"st{uuid.uuid4().hex[:8]}"
        self.node = Node("station", rid, ZenohConfig(mode="peer", connect=(), listen=(f"tcp/127.0.0.1:{port}",)))
        self.robot = Node("robot", rid, ZenohConfig(mode="peer", connect=(f"tcp/127.0.0.1:{port}",)))
        self.state_pub = self.robot.publisher(keys.ROBOT_STATE)
        self.svc = StationService(cfg, devices, self.node)
        self.out: dict[str, list[Any]] = {"command": [], "pedal": [], "arm": [], "guidance": [], "status": []}
        for name, pub in (
            ("command", self.svc._cmd_pub),
            ("pedal", self.svc._pedal_pub),
            ("arm", self.svc._arm_pub),
            ("guidance", self.svc._guide_pub),
            ("status", self.svc._status_pub),
        ):
            self._capture(name, pub)
        self.robot_faults: tuple[str, ...] = ()
        self.publish_state = False

    def _capture(self, name: str, pub: Any) -> None:
        put = pub.put

        def capture(msg: Any) -> None:
            self.out[name].append(msg)
            put(msg)

        pub.put = capture

    def state(self) -> m.RobotState:
        """A robot that follows the leaders exactly and measures 3 N·m on every joint (contact)."""
        leader = self.svc.dev.leaders.read()
        z12 = m.f64(np.zeros(12))
        return m.RobotState(
            header=self.state_pub.header(),
            backend="hardware",
            mode="TELEOP",
            hold_reason="",
            watchdog_tripped=False,
            watchdog_events=0,
            watchdog_trip_age_ms=-1.0,
            command_age_ms=5.0,
            last_command_seq=1,
            arm_joint_names=desc.ARM_JOINT_NAMES,
            arm_q_rad=m.f64(leader.q_rad),
            arm_dq_radps=z12,
            arm_tau_nm=m.f64(np.full(12, 3.0)),
            arm_q_target_rad=m.f64(leader.q_rad),
            gripper_names=desc.GRIPPER_NAMES,
            gripper_m=m.f64([0.05, 0.05]),
            gripper_effort_nm=m.f64([0.0, 0.0]),
            base_pose=m.Pose2D(),
            base_twist=m.Twist2D(),
            base_twist_applied=m.Twist2D(),
            clamps=m.ClampCounters(),
            faults=self.robot_faults,
        )

    def run(self, seconds: float, until: Callable[[], bool] | None = None) -> bool:
        """Tick haptics and command (and the robot's state) at ~100 Hz; stop early once ``until`` holds."""
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            if self.publish_state:
                self.state_pub.put(self.state())
            now = time.monotonic()
            self.svc.haptics_tick(now)
            self.svc.command_tick(now)
            if until is not None and until():
                return True
            time.sleep(0.01)
        return until is None

    def last(self, name: str) -> Any:
        return self.out[name][-1]

    def freshness(self) -> str:
        """What the station's freshness check saw last, for a failure message: each input's age and budget."""
        if not self.out["status"]:
            return f"no CueStatus yet ({len(self.out['arm'])} ArmCues)"
        st = self.out["status"][-1]
        ages = ", ".join(
            f"{n} {a:.0f}/{b:.0f} ms{' STALE' if s else ''}"
            for n, a, b, s in zip(st.inputs, st.age_ms, st.budget_ms, st.stale, strict=False)
        )
        return f"{len(self.out['arm'])} ArmCues; input age/budget: {ages}"

    def close(self) -> None:
        self.robot.close()
        self.node.close()


def _cfg(**overrides: Any) -> StationServiceConfig:
    # Generous robot-state budgets: this host is shared and the hand-ticked loop is no real-time loop;
    # the budgets themselves are tested in test_feedback_freshness.py.
    base = {
        "operator_source": "none",
        "auto_engage": False,
        "freshness.follower_effort_min_budget_ms": 400.0,
        "freshness.joint_state_min_budget_ms": 400.0,
    }
    return load(StationServiceConfig, overrides={**base, **overrides})


@pytest.fixture
def sim_can() -> Iterator[tuple[Harness, StationDevices]]:
    """The station on the CAN drivers and their simulated firmware. Per test, never per module: their threads
    (a 500 Hz pedal loop, three firmwares) would otherwise load the host, and log, under every later test."""
    dev = build_station_devices(StationRigConfig(), simulated=True)
    dev.pedal.connect()
    dev.leaders.connect()
    assert dev.operator is not None
    dev.operator.set_operator_target(None, HOME, None)  # hands on the leaders, or they sag into a joint limit
    h = Harness(_cfg(devices="sim-can"), StationDeviceSet(dev.pedal, dev.leaders, dev.operator, [dev]))
    try:
        yield h, dev
    finally:
        h.close()
        dev.close()


@pytest.fixture
def sim() -> Iterator[Harness]:
    leaders = SimLeaderArms(q0=HOME)
    pedal = SimPedal()
    pedal.connect()
    leaders.connect()
    h = Harness(_cfg(), StationDeviceSet(pedal, leaders))
    yield h
    h.close()


def _pedal_bus(dev: StationDevices) -> SimDamiaoBus:
    return next(f for f in dev.firmware if isinstance(f, SimDamiaoBus))


def _count(caplog: pytest.LogCaptureFixture, text: str) -> int:
    return sum(text in r.getMessage() for r in caplog.records)


# --------------------------------------------------------------------------- device faults


def test_a_faulted_pedal_sends_zero_base_twist_until_it_clears(sim_can, caplog) -> None:
    h, dev = sim_can
    caplog.set_level(logging.INFO, logger="tripilot.services.station.service")
    assert dev.operator is not None
    dev.operator.set_operator_target(np.array([0.2, 0.0, 0.0]), HOME, None)  # the foot pushes forward
    driving = lambda: h.out["command"] and h.last("command").base_twist.vx_mps > 0.1  # noqa: E731
    assert h.run(WAIT_S, driving), "the pedal never commanded forward motion"
    events0 = h.svc.pedal_health.events
    motor = _pedal_bus(dev).motors[0]
    for fault, clear in (
        (motor.go_silent, lambda: motor.go_silent(False)),
        (fault_injector(_pedal_bus(dev).channel).bus_off, fault_injector(_pedal_bus(dev).channel).recover),
    ):
        fault()
        try:
            assert h.run(WAIT_S, lambda: bool(dev.pedal.read().faults)), "the pedal driver never reported the fault"
            n0 = len(h.out["command"])
            h.run(0.5)
            for cmd in h.out["command"][n0:]:
                assert cmd.base_twist == m.Twist2D() and cmd.base_twist_pedal == m.Twist2D(), cmd.base_twist
                assert cmd.teleop  # the arms go on; only the base stops
            cue = h.last("pedal")
            assert cue.base_zeroed and cue.device_faults and np.allclose(cue.spring_centre_rad, 0.0)
        finally:
            clear()
        assert h.run(WAIT_S, driving), "base commands never resumed after the pedal came back"
        assert h.run(WAIT_S, lambda: not h.last("pedal").base_zeroed)
    assert h.svc.pedal_health.events == events0 + 2
    assert _count(caplog, "station: pedal fault:") == 2  # once per event, not per tick
    assert _count(caplog, "station: pedal fault cleared") == 2
    dev.operator.set_operator_target(np.zeros(3), HOME, None)


def test_a_faulted_leader_makes_the_robot_hold_until_it_clears(sim_can, caplog) -> None:
    h, dev = sim_can
    caplog.set_level(logging.INFO, logger="tripilot.services.station.service")
    assert h.run(WAIT_S, lambda: not h.svc.leader_health.faults and h.out["command"] and h.last("command").teleop)
    arm = next(f for f in dev.firmware if isinstance(f, SimPiperFirmware))
    arm.go_silent()
    try:
        assert h.run(WAIT_S, lambda: bool(h.svc.leader_health.faults)), "the leader driver never reported silence"
        n0 = len(h.out["command"])
        h.run(0.3)
        assert all(not c.teleop for c in h.out["command"][n0:])
        cue = h.last("arm")
        assert cue.hold and any("silent" in f for f in cue.leader_faults)
        assert cue.stale and cue.stale_arms.tolist() == [True, True]
        np.testing.assert_allclose(cue.tau_ff_nm, cue.gravity_leader_nm, atol=0.1)  # gravity compensation only
    finally:
        arm.resume_feedback()
    assert h.run(WAIT_S, lambda: h.last("command").teleop), "teleop never came back after the leader recovered"
    assert h.run(WAIT_S, lambda: not h.last("arm").hold)
    assert _count(caplog, "station: leader arms fault: left_leader: silent") == 1  # once per event


def test_the_station_asks_for_teleop_again_after_its_own_fault_hold(sim) -> None:
    svc = sim.svc
    state = sim.state()
    svc._state = type("Fixed", (), {"get": lambda self: Received(state, time.monotonic_ns())})()  # robot in TELEOP
    svc._engaged_source = (state.header.source, state.header.session)  # engaged before the fault
    faulty = dataclasses.replace(svc.dev.leaders.read(), faults=("left_leader: silent",))
    assert svc._update_leader_health(faulty)
    assert svc._engaged_source == (state.header.source, state.header.session)  # no new request while faulted
    assert not svc._update_leader_health(dataclasses.replace(faulty, faults=()))
    assert svc._engaged_source is None  # _maybe_engage will ask for TELEOP again


# --------------------------------------------------------------------------- guidance intent and obstacles

#: Both leaders laid out straight forward at shoulder height: guidance draws the base forwards.
STRETCHED = np.tile([0.0, 3.0, -2.828, 0.0, -0.081, 0.0], 2)


def test_the_base_intent_never_drives_the_base_into_an_obstacle_ahead() -> None:
    leaders = SimLeaderArms(q0=STRETCHED)
    pedal = SimPedal()
    pedal.connect()
    leaders.connect()
    h = Harness(_cfg(), StationDeviceSet(pedal, leaders))
    clear_pub = h.robot.publisher(keys.CLEARANCE)
    n = 360
    ang = -np.pi + (np.arange(n) + 0.5) * 2 * np.pi / n
    fp = desc.ROBOT.base.footprint

    def profile(r_ahead_m: float) -> m.ClearanceProfile:
        r = np.where(np.abs(ang) < np.radians(40.0), r_ahead_m, 3.0)
        return m.ClearanceProfile(
            header=clear_pub.header(),
            scan_seq=1,
            scan_t_mono_ns=time.monotonic_ns(),
            clearance_m=m.f64(r),
            max_range_m=12.0,
            footprint=fp,
        )

    def run_with(r_ahead_m: float | None, seconds: float, until: Callable[[], bool]) -> bool:
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            if r_ahead_m is not None:
                clear_pub.put(profile(r_ahead_m))
            if h.run(0.1, until):
                return True
        return False

    def guided() -> bool:
        return bool(h.out["guidance"]) and bool(h.last("guidance").active.any())

    try:
        h.publish_state = True
        # Open space: guidance is active and its intent reaches the command (forwards, bounded).
        assert run_with(3.0, 30.0, lambda: guided() and h.last("command").base_twist_intent.vx_mps > 0.03)
        assert h.last("guidance").base_twist_intent.vx_mps > 0.03
        # A table 0.3 m ahead: guidance still asks, and from the first command that shows the station has the
        # table's profile (no intent) on, no command carries intent towards the table. Marked by the commands
        # themselves, not by a guess at delivery time, so a loaded host only makes it slower.
        i_table = len(h.out["command"])

        def after(i0: int) -> list[m.WholeBodyCommand]:
            cmds = h.out["command"][i0:]
            first = next((k for k, c in enumerate(cmds) if c.base_twist_intent.vx_mps == 0.0), None)
            return [] if first is None else cmds[first:]

        assert run_with(0.3, 30.0, lambda: guided() and len(after(i_table)) > 30)
        ahead = after(i_table)
        assert all(c.base_twist_intent.vx_mps == 0.0 and c.base_twist.vx_mps == 0.0 for c in ahead)
        assert h.last("guidance").base_twist_intent.vx_mps > 0.03  # eq. (2) itself is unchanged
        # Open space again, and then the clearance goes stale (300 ms budget): no obstacle data, no creep either.
        i_open = len(h.out["command"])
        assert run_with(3.0, 30.0, lambda: h.out["command"][-1].base_twist_intent.vx_mps > 0.03)
        i_stale = len(h.out["command"])
        assert h.run(30.0, lambda: len(after(i_stale)) > 30)
        assert any(c.base_twist_intent.vx_mps > 0.03 for c in h.out["command"][i_open:i_stale])
        late = after(i_stale)
        assert all(c.base_twist_intent == m.Twist2D() for c in late)
    finally:
        h.close()


# --------------------------------------------------------------------------- stale and faulted inputs


def test_a_faulted_follower_arm_counts_as_stale_effort_for_that_arm(sim, caplog) -> None:
    caplog.set_level(logging.INFO, logger="tripilot.services.station.service")
    sim.publish_state = True
    assert sim.run(WAIT_S, lambda: bool(sim.out["arm"]) and not sim.last("arm").stale), (
        f"the station never reflected a fresh follower effort (no fresh ArmCue): {sim.freshness()}"
    )
    cue = sim.last("arm")
    assert cue.tau_requested_nm is not None and cue.tau_filtered_nm is not None
    np.testing.assert_allclose(cue.tau_filtered_nm, 3.0)  # the filtered follower effort tau^r
    assert not np.allclose(cue.tau_ff_nm, cue.gravity_leader_nm, atol=0.1)  # contact is reflected
    assert follower_faults(("left follower: silent: no joint feedback", "lidar: stalled"), "left") == (
        "left follower: silent: no joint feedback",
    )
    sim.robot_faults = ("left follower: silent: no left joint feedback for 150 ms",)
    assert sim.run(WAIT_S, lambda: sim.last("arm").stale_arms.tolist() == [True, False]), (
        f"the left arm's effort never counted as stale after its follower faulted: {sim.freshness()}"
    )

    def left_gravity_only_right_reflecting() -> bool:
        cue, g = sim.last("arm"), sim.last("guidance")
        return bool(
            cue.stale
            and cue.stale_arms.tolist() == [True, False]
            and np.allclose(cue.tau_ff_nm[:6], cue.gravity_leader_nm[:6], atol=0.1)  # left: gravity only
            and np.allclose(cue.tau_filtered_nm[:6], 0.0)
            and np.allclose(cue.tau_residual_nm[:6], 0.0)
            and not np.allclose(cue.tau_ff_nm[6:], cue.gravity_leader_nm[6:], atol=0.1)  # right: still reflecting
            and g.stale_arms.tolist() == [True, False]
            and not g.active[0]
        )

    assert sim.run(WAIT_S, left_gravity_only_right_reflecting), f"last cue {sim.last('arm')}"
    sim.robot_faults = ()
    assert sim.run(WAIT_S, lambda: not sim.last("arm").stale), f"the left arm never reflected again: {sim.freshness()}"
    assert _count(caplog, "station: left follower fault:") == 1


class _FreezableLeaders(SimLeaderArms):
    """Simulated leaders whose sample can stop updating (a driver thread that hangs), with no fault raised."""

    frozen: LeaderSample | None = None

    def read(self) -> LeaderSample:
        return self.frozen if self.frozen is not None else super().read()


def test_a_stale_leader_sample_gates_reflection_and_guidance() -> None:
    leaders = _FreezableLeaders(q0=HOME)
    pedal = SimPedal()
    pedal.connect()
    leaders.connect()
    h = Harness(_cfg(), StationDeviceSet(pedal, leaders))
    try:
        h.publish_state = True
        assert h.run(WAIT_S, lambda: bool(h.out["arm"]) and not h.last("arm").stale)
        assert not h.last("guidance").stale
        leaders.frozen = leaders.read()
        assert h.run(WAIT_S, lambda: h.last("arm").stale), "a frozen leader sample was never judged stale"
        cue = h.last("arm")
        assert cue.stale_arms.tolist() == [True, True] and not cue.hold
        np.testing.assert_allclose(cue.tau_ff_nm, cue.gravity_leader_nm, atol=0.1)
        assert h.run(WAIT_S, lambda: bool(h.last("guidance").stale_arms.all()))
        leader_stale = lambda: bool(h.last("status").stale[h.last("status").inputs.index("leader_state")])  # noqa: E731
        assert h.run(WAIT_S, leader_stale), "cue/status never flagged the leader sample"
        leaders.frozen = None
        assert h.run(WAIT_S, lambda: not h.last("arm").stale and not h.last("guidance").stale)
    finally:
        h.close()


# --------------------------------------------------------------------------- firmware and clamps


def test_reflection_uses_the_firmware_the_leaders_report(caplog) -> None:
    caplog.set_level(logging.WARNING, logger="tripilot.services.station.service")
    dev = build_station_devices(StationRigConfig(), simulated=True, sim=SimStationOptions(leader_firmware="S-V1.8-2"))
    h: Harness | None = None
    try:
        dev.pedal.connect()
        dev.leaders.connect()
        h = Harness(_cfg(devices="sim-can"), StationDeviceSet(dev.pedal, dev.leaders, dev.operator, [dev]))
        assert h.svc.leader_firmware == ("S-V1.8-2", "S-V1.8-2")
        assert all(r.profile is LEGACY_X4 for r in h.svc.reflection)  # not the configured S-V1.8-7
        assert _count(caplog, "FIRMWARE MISMATCH") == 2
    finally:
        if h is not None:
            h.close()
        dev.close()


def test_simulated_leaders_keep_the_configured_firmware(sim, caplog) -> None:
    assert sim.svc.leader_firmware == (None, None)
    assert all(r.profile is V183_TO_V187 for r in sim.svc.reflection)


def test_the_drivers_own_torque_clamp_shows_in_the_arm_cue(sim) -> None:
    def sent(clamped_joint: int | None) -> MitSent:
        c = np.zeros((5, 6), dtype=bool)
        if clamped_joint is not None:
            c[4, clamped_joint] = True
        z = np.zeros(6)
        return MitSent(sent=True, q_rad=z, dq_radps=z, kp=z, kd=z, tau_ff_nm=z, clamped=c)

    leaders = sim.svc.dev.leaders
    leaders.last_sent = (sent(None), sent(2))  # type: ignore[attr-defined]  # as PiperLeaderArms keeps it
    assert driver_tau_clamped(leaders).tolist() == [False] * 8 + [True] + [False] * 3
    n0 = len(sim.out["arm"])
    assert sim.run(WAIT_S, lambda: len(sim.out["arm"]) > n0)
    cue = sim.last("arm")
    assert cue.clamped[8] and not cue.clamped[:8].any()


def _cue_asks(monkeypatch: pytest.MonkeyPatch, svc: StationService, **fields: list[float]) -> None:
    """The pedal cue asks for more than the pedal motors carry (e.g. ``tau_ff_nm=[15, 0, 0]``, over T_MAX)."""
    step = svc.pedal_cue.step

    def asks(*args: Any, **kw: Any) -> Any:
        return dataclasses.replace(step(*args, **kw), **{k: np.asarray(v, dtype=np.float64) for k, v in fields.items()})

    monkeypatch.setattr(svc.pedal_cue, "step", asks)


def test_the_simulated_pedal_renders_and_reports_the_clamped_mit_fields() -> None:
    pedal = SimPedal()
    pedal.connect()
    z = np.zeros(3)
    # x: a soft spring centred beyond PMAX (12.5 rad); y: a torque beyond T_MAX; the foot holds the pedal near 0.
    pedal.write(
        PedalCommand(
            centre_rad=np.array([20.0, 0.0, 0.0]), kp=np.array([0.5, 0, 0]), kd=z, tau_ff_nm=np.array([0.0, -15.0, 0.0])
        )
    )
    x, y, yaw = pedal.last_sent
    assert x is not None and y is not None and yaw is not None
    assert (x.clamped_fields, y.clamped_fields, yaw.clamped_fields) == (("q",), ("tau",), ())
    assert x.q_rad == pytest.approx(12.5) and y.tau_nm == pytest.approx(-10.0)
    assert x.kp == pytest.approx(4 * 500 / 4095)  # 0.5 quantised (12 bits over 0-500, truncating)
    time.sleep(0.3)
    s = pedal.read()
    # The motor renders the clamped centre: kp (12.5 - q) ~ 6 N·m, not kp (20 - q) ~ 10 N·m.
    assert s.tau_nm[0] == pytest.approx(x.kp * (12.5 - s.q_rad[0]), abs=0.05) and s.tau_nm[0] < 8.0
    assert s.tau_nm[1] == pytest.approx(-10.0, abs=0.01)
    pedal.limp()
    assert not any(p is not None and p.clamped.any() for p in pedal.last_sent)


def test_a_cue_beyond_the_pedal_motors_ranges_shows_in_the_pedal_cue(sim, caplog, monkeypatch) -> None:
    caplog.set_level(logging.INFO, logger="tripilot.services.station.service")
    assert sim.run(WAIT_S, lambda: len(sim.out["pedal"]) > 2)
    assert sim.last("pedal").clamped.tolist() == [False, False, False]
    _cue_asks(monkeypatch, sim.svc, tau_ff_nm=[15.0, 0.0, 0.0], spring_centre_rad=[0.0, 20.0, 0.0])
    assert sim.run(WAIT_S, lambda: sim.last("pedal").clamped.tolist() == [True, True, False])
    sim.run(0.3)
    assert sim.last("pedal").clamped.tolist() == [True, True, False]  # held while the cue asks too much
    mask, clamps = pedal_driver_clamps(sim.svc.dev.pedal)
    assert mask.tolist() == [True, True, False] and clamps == (("x.tau", 10.0), ("y.q", 12.5))
    counters = sim.svc.node.counters
    assert counters["pedal_clamp_events"] == 1 and counters["pedal_clamped"] == 1
    assert _count(caplog, "station: pedal clamp: x.tau sent +10.000, y.q sent +12.500") == 1  # once, not per tick
    monkeypatch.undo()
    assert sim.run(WAIT_S, lambda: not sim.last("pedal").clamped.any() and counters["pedal_clamped"] == 0)
    assert counters["pedal_clamp_events"] == 1
    assert _count(caplog, "station: pedal clamp cleared") == 1


def test_the_pedal_drivers_own_clamp_reaches_the_firmware_and_the_pedal_cue(sim_can, monkeypatch) -> None:
    h, dev = sim_can
    assert dev.operator is not None
    dev.operator.set_operator_target(np.zeros(3), HOME, None)  # the foot holds the pedal against the torque
    assert h.run(WAIT_S, lambda: bool(h.out["pedal"]) and not h.last("pedal").device_faults)
    _cue_asks(monkeypatch, h.svc, tau_ff_nm=[15.0, 0.0, 0.0])
    try:
        assert h.run(WAIT_S, lambda: h.last("pedal").clamped.tolist() == [True, False, False])
        motor = _pedal_bus(dev).motors[0]
        sign = StationRigConfig().pedal_motors[0].sign
        # the firmware got T_MAX, not 15 (its frame crosses the virtual bus after the station said "clamped")
        assert h.run(WAIT_S, lambda: motor.last_command.tau_nm == pytest.approx(10.0 * sign))
        assert not h.last("pedal").device_faults
    finally:
        monkeypatch.undo()
    assert h.run(WAIT_S, lambda: not h.last("pedal").clamped.any())


def test_a_leader_gain_below_the_wire_resolution_is_warned_once_at_start(sim, caplog) -> None:
    """Said once at start; with the paper's own gains (nothing to act on) at debug level, not as a warning."""
    caplog.set_level(logging.DEBUG, logger="tripilot.services.station.service")
    h = Harness(_cfg(), sim.svc.dev)
    try:
        assert _count(caplog, "reach the joint as 0") == 1
        assert _count(caplog, "kp[J1] 0.05 -> 0") == 1
        assert not [r for r in caplog.records if r.levelno >= logging.WARNING and "resolution" in r.getMessage()]
    finally:
        h.close()
    caplog.clear()
    h = Harness(_cfg(**{"reflection.leader_kp": (0.25,) * 6}), sim.svc.dev)
    try:
        assert _count(caplog, "reach the joint as 0") == 0
    finally:
        h.close()
    caplog.clear()
    h = Harness(_cfg(**{"reflection.leader_kp": (0.06,) * 6}), sim.svc.dev)  # configured, and lost: a warning
    try:
        lost = [r for r in caplog.records if "reach the joint as 0" in r.getMessage()]
        assert [r.levelno for r in lost] == [logging.WARNING]
    finally:
        h.close()


def test_the_scripted_operator_pauses_its_script_and_resumes_where_it_was(caplog) -> None:
    """Paused (the robot unreachable), the script's clock stops, the foot comes off the pedal and the hands hold;
    it resumes where it was, instead of stepping on blind through the outage. One line per pause and resume."""
    from tripilot.services.station.operator import OperatorConfig, ScriptedOperator, load_script
    from tripilot.shared.feedback.pedal import PedalCueConfig

    caplog.set_level(logging.INFO, logger="tripilot.services.station.operator")
    op = ScriptedOperator(load_script("cruise"), OperatorConfig(haptic_reaction=False), PedalCueConfig())
    t = 100.0
    assert op.step(t, paused=True).paused and op.elapsed_s(t) == 0.0  # no robot yet: it waits for it
    for k in range(300):  # 3 s of no robot
        out = op.step(t + k * 0.01, paused=True)
    assert out.step == "" and not out.pedal_target_rad.any()
    t += 3.0
    for k in range(200):  # 2 s with the robot: settle (0.5 s), then arms to ready (2 s)
        out = op.step(t + k * 0.01)
    assert out.step == "arms to ready" and op.elapsed_s(t + 1.99) == pytest.approx(1.99)
    arms = out.arm_q_rad
    t += 2.0
    for k in range(1000):  # a 10 s outage in the middle of the arm move: nothing moves, the clock stands
        out = op.step(t + k * 0.01, paused=True)
        assert out.paused and not out.pedal_target_rad.any()
    assert out.step == "arms to ready" and np.allclose(out.arm_q_rad, arms, atol=0.02)
    assert op.elapsed_s(t + 9.99) == pytest.approx(2.0, abs=0.02)
    t += 10.0
    out = op.step(t)  # back: the same step, from where it stopped
    assert not out.paused and out.step == "arms to ready" and op.elapsed_s(t) == pytest.approx(2.0, abs=0.02)
    out = op.step(t + 0.6)
    assert out.step == "cruise forward" and out.pedal_target_rad[0] > 0.0
    assert _count(caplog, "script paused (before its first step)") == 1
    assert _count(caplog, "script paused (arms to ready)") == 1
    assert _count(caplog, "script resumes after") == 2


def test_a_flapping_robot_link_does_not_log_a_pause_per_flap(caplog) -> None:
    """State that comes and goes twice a second (a starved host) pauses the script each time, in one line."""
    from tripilot.services.station.operator import OperatorConfig, ScriptedOperator, load_script
    from tripilot.shared.feedback.pedal import PedalCueConfig

    caplog.set_level(logging.DEBUG, logger="tripilot.services.station.operator")
    op = ScriptedOperator(load_script("cruise"), OperatorConfig(haptic_reaction=False), PedalCueConfig())
    for k in range(2000):  # 20 s: 0.3 s reachable, 0.2 s not, in turn
        op.step(k * 0.01, paused=(k % 50) >= 30)
    loud = [r.getMessage() for r in caplog.records if r.levelno >= logging.INFO and "script" in r.getMessage()]
    assert op.pauses == 40
    assert len(loud) <= 2, loud  # the first pause and its resume; the rest are counted
    caplog.clear()
    for k in range(2000, 3000):  # then a 10 s outage 1 s after a resume: said, with the count before it
        op.step(k * 0.01, paused=k >= 2100)
    warned = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warned) == 1 and "39 short pauses before this one" in warned[0], warned


def test_the_station_pauses_the_script_while_no_robot_state_arrives(caplog) -> None:
    """The station asks its scripted operator to pause while the robot's state is not recent (or the router is
    lost), and lets it go on once the state arrives."""
    from tripilot.services.station.service import DEVICES

    caplog.set_level(logging.INFO, logger="tripilot.services.station.operator")
    cfg = _cfg(operator_source="script", **{"operator.script": "cruise", "operator.pause_after_s": 2.0})
    devices = DEVICES["sim"](cfg)
    devices.pedal.connect()
    devices.leaders.connect()
    h = Harness(cfg, devices)
    op = h.svc.script_operator
    assert op is not None
    try:
        assert h.run(30.0, lambda: _count(caplog, "script paused (before its first step)") == 1)
        assert not h.svc._robot_reachable() and op.elapsed_s(time.monotonic()) == 0.0
        h.publish_state = True
        assert h.run(90.0, lambda: op.elapsed_s(time.monotonic()) > 0.2), "the script starts once the robot is there"
        h.publish_state = False
        assert h.run(30.0, lambda: not h.svc._robot_reachable())
        assert h.run(30.0, lambda: op._paused_at is not None), "the script pauses once the robot is unreachable"
        frozen = op.elapsed_s(time.monotonic())
        h.run(1.0)
        assert op.elapsed_s(time.monotonic()) == frozen
    finally:
        h.close()
        devices.pedal.close()
        devices.leaders.close()


# --------------------------------------------------------------------------- cue data and CLI


def test_publish_rates_are_what_the_dividers_give(sim) -> None:
    assert publish_rates_hz(StationRatesConfig()) == {
        "command": 100.0,
        "pedal_cue": 50.0,
        "guidance_cue": 50.0,
        "arm_cue": 50.0,
        "cue_status": 10.0,
    }
    odd = publish_rates_hz(StationRatesConfig(cue_publish_hz=40.0, haptics_hz=300.0))
    assert odd["pedal_cue"] == 50.0 and odd["arm_cue"] == 300.0 / 8
    n = 50
    now = time.monotonic()
    for k in range(n):
        sim.svc.haptics_tick(now + k * 0.004)
    assert len(sim.out["arm"]) == n // 5  # 250 Hz loop, one ArmCue per 5 ticks
    for k in range(n):
        sim.svc.command_tick(now + k * 0.01)
    assert len(sim.out["command"]) == n and len(sim.out["pedal"]) == n // 2 and len(sim.out["guidance"]) == n // 2
    assert len(sim.out["status"]) == n // 10


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        ([], (True, True, True)),
        (["--no-feedback"], (False, False, False)),
        (["--no-pedal-feedback"], (False, True, True)),
        (["--no-force-feedback"], (True, False, True)),
        (["--no-guidance"], (True, True, False)),
        (["--set", "channels.pedal=true", "--no-pedal-feedback"], (False, True, True)),  # the flag wins
        (["--no-pedal-feedback", "--set", "channels.pedal=true"], (False, True, True)),  # whatever the order
        (["--set", "channels.guidance=false"], (True, True, False)),  # no flag leaves --set alone
        (["--set", "channels.force=true", "--no-feedback"], (False, False, False)),
    ],
)
def test_station_ablation_flags_through_the_real_cli_parser(argv: list[str], expected: tuple[bool, ...]) -> None:
    full = ["station", *argv]
    args = build_parser(full).parse_args(full)
    cfg = load_service_config(COMMANDS["station"], args)
    assert (cfg.channels.pedal, cfg.channels.force, cfg.channels.guidance) == expected


def test_simulated_leaders_see_the_gains_the_wire_carries() -> None:
    """As on the PiPER: kp 0.1 is below one code of the 12-bit field, so no spring pulls toward q*; 0.25 does."""
    leaders = SimLeaderArms(q0=HOME)
    leaders.connect()
    z = np.zeros(12)
    for kp, spring in ((0.1, False), (0.25, True)):
        leaders.write(LeaderCommand(q_rad=HOME + 0.5, dq_radps=z, kp=np.full(12, kp), kd=z, tau_ff_nm=z))
        time.sleep(0.01)
        tau = leaders.read().tau_nm
        if spring:
            assert (np.abs(tau) > 1.0).all(), tau  # >= 0.244 x mit_kp_scale (15-200 N·m/rad) x 0.5 rad
        else:
            assert np.allclose(tau, 0.0, atol=0.1), tau  # kp -> 0 (only kd 0 -> -0.0012 is left)


# --------------------------------------------------------------------------- losing TELEOP, implausible efforts


def test_the_station_notices_losing_teleop_and_asks_again_only_after_the_robots_own_hold(sim, caplog) -> None:
    caplog.set_level(logging.INFO, logger="tripilot.services.station.service")
    svc = sim.svc
    asked: list[str] = []
    stamp = sim.robot.header_stamper(m.ModeReply)

    def on_mode(req: m.ModeRequest) -> m.ModeReply:
        asked.append(req.mode)
        return m.ModeReply(header=stamp(), ok=False, mode="HOLD", detail="test robot says no")

    sim.robot.queryable(keys.MODE.key(sim.node.robot_id), m.ModeRequest, on_mode)
    time.sleep(0.3)
    svc._commands_sent = 100
    state = {"now": sim.state()}
    svc._state = type("Fixed", (), {"get": lambda self: Received(state["now"], time.monotonic_ns())})()

    def robot(mode: str, reason: str) -> None:
        state["now"] = msgspec.structs.replace(sim.state(), mode=mode, hold_reason=reason)
        svc._last_engage_try = -1e9  # skip the 2 s back-off
        svc._maybe_engage(time.monotonic())

    robot("TELEOP", "")  # engaged (by us, earlier)
    assert svc._engaged_source is not None and asked == []
    robot("HOLD", "watchdog")  # the robot's own safety took it: the operator still asks to move
    wait_for(lambda: asked == ["TELEOP"], 5.0, "a new TELEOP request after the watchdog hold")
    assert _count(caplog, "robot left TELEOP (HOLD: watchdog)") == 1
    wait_for(lambda: _count(caplog, "robot refused TELEOP: test robot says no") == 1, 5.0, "the refusal logged")
    robot("HOLD", "watchdog")  # still refused: asks again, but says the same refusal only once
    wait_for(lambda: len(asked) == 2, 5.0, "a second request")
    time.sleep(0.3)
    assert _count(caplog, "robot refused TELEOP") == 1 and _count(caplog, "robot left TELEOP") == 1
    robot("HOLD", "dashboard")  # a person chose HOLD: noticed, logged, not overridden
    time.sleep(0.5)
    assert len(asked) == 2 and _count(caplog, "robot left TELEOP (HOLD: dashboard); not asking again") == 1


def test_implausible_follower_efforts_never_reach_the_leaders(sim) -> None:
    """A RobotState with 1e6 N·m efforts: rejected and counted; the leaders get gravity compensation only."""
    svc = sim.svc
    leader = svc.dev.leaders.read()
    svc._leader = leader
    good = sim.state()
    bad = msgspec.structs.replace(sim.state(), arm_tau_nm=m.f64(np.full(12, 1e6)))
    now = leader.t_mono_ns * 1e-9  # as the loop would, right after reading the leaders
    svc._reflect(leader, Received(good, leader.t_mono_ns), now, periodic=True)
    svc._reflect(leader, Received(bad, leader.t_mono_ns), now + 0.001, periodic=True)
    for i, out in enumerate(svc._arm_outs):
        assert out.stale, "an implausible effort renders like a stale one"
        g = svc.reflection[i].model.gravity(leader.q_rad[6 * i : 6 * i + 6])
        assert np.allclose(out.tau_requested_nm, g), "gravity compensation only"
    assert sum(r.implausible_samples for r in svc.reflection) == 2
    svc._publish_status(time.monotonic_ns(), svc.channels)
    assert svc.node.counters["implausible_efforts"] == 2.0, "counted where `stats` and the dashboard see it"
