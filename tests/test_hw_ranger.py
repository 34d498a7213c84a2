"""Ranger Mini V3: frames against §3 of the protocol notes, the twist-to-motion-mode mapping, and the driver
against the simulated firmware on a python-can virtual channel, with every injected fault."""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Callable, Iterator

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tripilot.shared.errors import DeviceError, DeviceTimeoutError
from tripilot.shared.hardware.canbus import open_device_side
from tripilot.shared.hardware.ranger import protocol as rp
from tripilot.shared.hardware.ranger.driver import RangerBase, plan_twist
from tripilot.shared.hardware.ranger.protocol import MotionCommand, MotionMode, RangerId
from tripilot.shared.hardware.ranger.sim import SimRanger, SimRangerConfig
from tripilot.shared.hardware.rig import CanBusConfig, RangerConfig

# --------------------------------------------------------------------------- frames


def test_worked_motion_example() -> None:
    cmd = MotionCommand(linear_mps=0.5, steering_rad=0.2)
    assert rp.encode_motion(cmd) == bytes.fromhex("01f40000000000c8")
    assert rp.decode_motion(bytes.fromhex("01f40000000000c8")) == cmd


def test_negative_values_are_big_endian_twos_complement() -> None:
    data = rp.encode_motion(MotionCommand(linear_mps=-0.5, angular_radps=-1.0))
    assert data[:4] == bytes.fromhex("fe0cfc18")


def test_control_mode_mode_and_clear_frames() -> None:
    assert rp.encode_control_mode(True) == bytes.fromhex("0100000000000000")
    assert rp.encode_control_mode(False) == bytes(8)
    assert rp.encode_set_motion_mode(MotionMode.SPIN) == bytes.fromhex("0200000000000000")
    assert rp.encode_clear_faults(0) == bytes(8)
    with pytest.raises(ValueError):
        rp.encode_clear_faults(5)


def test_out_of_range_values_refuse_to_wrap() -> None:
    with pytest.raises(ValueError, match="does not fit"):
        rp.encode_motion(MotionCommand(linear_mps=40.0))


def test_short_frames_are_rejected() -> None:
    for decode in (rp.decode_motion, rp.decode_system_state, rp.decode_odometry, rp.decode_quad):
        with pytest.raises(DeviceError, match="expected 8"):
            decode(bytes(4))
    with pytest.raises(DeviceError):
        rp.decode_current_mode(b"\x01")


def test_error_codes_become_messages() -> None:
    st_ = rp.decode_system_state(rp.encode_system_state(rp.SystemState(2, 1, 25.9, 0x0008 | 0x0100, 7)))
    assert st_.errors == ("motor 1 communication error", "motor driver error")
    assert st_.faulted and st_.battery_v == pytest.approx(25.9) and st_.count == 7
    warn = rp.SystemState(0, 1, 22.0, 0x0002, 0)
    assert warn.errors == ("battery low warning",) and not warn.faulted
    assert rp.error_messages(0x8000) == ("unknown error bits 0x8000",)


q16 = st.integers(-32768, 32767)


@settings(max_examples=150, deadline=None)
@given(a=q16, b=q16, c=q16, d=q16)
def test_motion_and_quad_round_trip(a: int, b: int, c: int, d: int) -> None:
    cmd = MotionCommand(a / 1000, b / 1000, c / 1000, d / 1000)
    assert rp.decode_motion(rp.encode_motion(cmd)) == cmd
    quad = (a / 1000, b / 1000, c / 1000, d / 1000)
    assert rp.decode_quad(rp.encode_quad(quad)) == quad


@settings(max_examples=150, deadline=None)
@given(
    vs=st.integers(0, 2),
    cm=st.integers(0, 3),
    batt=st.integers(0, 0xFFFF),
    err=st.integers(0, 0xFFFF),
    left=st.integers(-(2**31), 2**31 - 1),
    right=st.integers(-(2**31), 2**31 - 1),
    mode=st.integers(0, 4),
    changing=st.booleans(),
)
def test_feedback_round_trip(
    vs: int, cm: int, batt: int, err: int, left: int, right: int, mode: int, changing: bool
) -> None:
    s = rp.SystemState(vs, cm, batt / 10, err, 0)
    assert rp.decode_system_state(rp.encode_system_state(s)) == s
    o = rp.Odometry(left, right)
    assert rp.decode_odometry(rp.encode_odometry(o)) == o
    m = rp.CurrentMode(mode, changing)
    assert rp.decode_current_mode(rp.encode_current_mode(m)) == m


# --------------------------------------------------------------------------- kinematics and mode mapping

CFG = RangerConfig()
GEO = rp.Geometry(CFG.track_m, CFG.wheelbase_m)


def test_geometry_reproduces_ranger_ros2_limits() -> None:
    # min_turn_radius 0.47644 m <-> inner angle 0.6981 rad and central angle 0.4782 rad (RangerMiniV3Params).
    assert rp.inner_steer_for_radius(CFG.min_turn_radius_m, GEO) == pytest.approx(0.6981, abs=2e-4)
    assert math.atan(CFG.wheelbase_m / 2 / CFG.min_turn_radius_m) == pytest.approx(0.4782, abs=2e-4)
    for r in (0.6, 1.0, 3.0):
        assert rp.radius_for_inner_steer(rp.inner_steer_for_radius(r, GEO), GEO) == pytest.approx(r)


def test_parallel_mode_like_ranger_ros2() -> None:
    p = plan_twist(0.3, 0.3, 0.0, MotionMode.DUAL_ACKERMANN, CFG)
    assert p.mode == MotionMode.PARALLEL
    assert p.command.steering_rad == pytest.approx(math.pi / 4)
    assert p.command.linear_mps == pytest.approx(math.hypot(0.3, 0.3))
    back = plan_twist(-0.3, 0.3, 0.0, MotionMode.PARALLEL, CFG)  # backwards-left: negative speed, negative steer
    assert back.command.linear_mps < 0 and back.command.steering_rad == pytest.approx(-math.pi / 4)
    assert back.realised == pytest.approx((-0.3, 0.3, 0.0))
    lateral = plan_twist(0.0, -0.4, 0.0, MotionMode.PARALLEL, CFG)
    assert lateral.command.steering_rad == pytest.approx(-1.570) and lateral.command.linear_mps == pytest.approx(0.4)
    dropped = plan_twist(0.2, 0.2, 0.5, MotionMode.PARALLEL, CFG)
    assert dropped.mode == MotionMode.PARALLEL and dropped.realised[2] == 0.0  # yaw cannot be had while crabbing


def test_spin_and_ackermann_modes() -> None:
    spin = plan_twist(0.0, 0.0, 9.0, MotionMode.DUAL_ACKERMANN, CFG)
    assert spin.mode == MotionMode.SPIN and spin.command.angular_radps == pytest.approx(4.8)
    ack = plan_twist(0.5, 0.0, 0.5, MotionMode.DUAL_ACKERMANN, CFG)  # radius 1 m
    assert ack.mode == MotionMode.DUAL_ACKERMANN
    assert ack.command.steering_rad == pytest.approx(rp.inner_steer_for_radius(1.0, GEO))
    assert ack.realised == pytest.approx((0.5, 0.0, 0.5))
    rev = plan_twist(-0.5, 0.0, 0.5, MotionMode.DUAL_ACKERMANN, CFG)
    assert rev.command.steering_rad < 0 and rev.realised == pytest.approx((-0.5, 0.0, 0.5))
    tight = plan_twist(0.2, 0.0, 1.0, MotionMode.DUAL_ACKERMANN, CFG)  # radius 0.2 m < 0.476 m
    assert tight.mode == MotionMode.SPIN and tight.realised == pytest.approx((0.0, 0.0, 1.0))
    capped = plan_twist(0.6, 0.0, 1.2, MotionMode.DUAL_ACKERMANN, CFG)  # radius 0.5 m: steer just inside the clamp
    assert abs(capped.command.steering_rad) <= 0.6981 + 1e-9


def test_straight_and_zero_stay_in_the_current_mode() -> None:
    assert plan_twist(0.4, 0.0, 0.0, MotionMode.PARALLEL, CFG).mode == MotionMode.PARALLEL
    assert plan_twist(0.4, 0.0, 0.0, MotionMode.SPIN, CFG).mode == MotionMode.DUAL_ACKERMANN
    assert plan_twist(0.0, 0.0, 0.0, MotionMode.SPIN, CFG).mode == MotionMode.SPIN
    assert plan_twist(0.001, 0.0, 0.0, MotionMode.SPIN, CFG).command == MotionCommand()  # inside the deadband


@settings(max_examples=200, deadline=None)
@given(vx=st.floats(-1.5, 1.5), vy=st.floats(-1.5, 1.5), wz=st.floats(-4.8, 4.8))
def test_plans_stay_inside_the_base_limits(vx: float, vy: float, wz: float) -> None:
    p = plan_twist(vx, vy, wz, MotionMode.DUAL_ACKERMANN, CFG)
    c = p.command
    assert abs(c.linear_mps) <= CFG.max_linear_mps + 1e-9 and abs(c.angular_radps) <= CFG.max_angular_radps + 1e-9
    limit = CFG.max_steer_parallel_rad if p.mode == MotionMode.PARALLEL else CFG.max_steer_inner_rad
    assert abs(c.steering_rad) <= limit + 1e-9
    rp.encode_motion(c)  # always fits the wire


# --------------------------------------------------------------------------- driver on the simulated base

_ids = itertools.count()


def _wait(cond: Callable[[], object], timeout_s: float, what: str) -> None:
    t_end = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > t_end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.005)


def _drive(base: RangerBase, twist: tuple[float, float, float], seconds: float) -> None:
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        base.set_twist(*twist)
        time.sleep(0.01)


@pytest.fixture
def rig() -> Iterator[tuple[SimRanger, RangerBase]]:
    ch = f"test-ranger-{next(_ids)}"
    sim = SimRanger(ch, SimRangerConfig(speed_tau_s=0.08, mode_change_s=0.15)).start()  # a brisk base: fast tests
    base = RangerBase(RangerConfig(bus=CanBusConfig(interface="virtual", channel=ch, bitrate=500_000)))
    try:
        base.connect()
        yield sim, base
    finally:
        base.close()
        sim.close()


def test_connect_enables_can_mode_and_streams_0x111_at_50_hz_or_more(rig: tuple[SimRanger, RangerBase]) -> None:
    sim, base = rig
    assert sim.can_mode and sim.received[RangerId.CONTROL_MODE] >= 1
    assert base.cfg.command_rate_hz == 100.0  # the default: twice the minimum, so late ticks never drop below it
    n0 = sim.received.get(RangerId.MOTION_COMMAND, 0)
    t0 = time.monotonic()
    time.sleep(1.0)
    n = sim.received[RangerId.MOTION_COMMAND] - n0
    rate_hz = n / (time.monotonic() - t0)
    assert rate_hz >= 50.0  # what the base needs (ugv_sdk: "must be called at a frequency >= 50Hz")
    assert base.read().system is not None and base.healthy


def test_standby_base_ignores_motion_until_can_mode() -> None:
    ch = f"test-ranger-{next(_ids)}"
    with SimRanger(ch) as sim:
        host = open_device_side(ch)
        try:
            for _ in range(20):
                host.send(
                    can.Message(
                        arbitration_id=RangerId.MOTION_COMMAND,
                        is_extended_id=False,
                        data=rp.encode_motion(MotionCommand(linear_mps=0.5)),
                    )
                )
                time.sleep(0.01)
            assert sim.pose == (0.0, 0.0, 0.0)
            host.send(
                can.Message(
                    arbitration_id=RangerId.CONTROL_MODE, is_extended_id=False, data=rp.encode_control_mode(True)
                )
            )
            for _ in range(20):
                host.send(
                    can.Message(
                        arbitration_id=RangerId.MOTION_COMMAND,
                        is_extended_id=False,
                        data=rp.encode_motion(MotionCommand(linear_mps=0.5)),
                    )
                )
                time.sleep(0.01)
            assert sim.pose[0] > 0.01
            # The base's own receive timeout (500 ms assumed, [UNCONFIRMED] for V3) stops it.
            _wait(lambda: sim.timeouts == 1, 1.0, "the base's own receive timeout")
            _wait(lambda: abs(sim.twist[0]) < 0.01, 1.0, "the base to stop")
        finally:
            host.shutdown()


def test_forward_twist_moves_the_base_and_odometry_follows(rig: tuple[SimRanger, RangerBase]) -> None:
    sim, base = rig
    realised = base.set_twist(0.4, 0.0, 0.0)
    assert realised.vx_mps == pytest.approx(0.4)
    _drive(base, (0.4, 0.0, 0.0), 1.0)
    x, y, _ = sim.pose
    assert x > 0.2 and abs(y) < 1e-6
    state = base.read()
    assert state.pose.x_m == pytest.approx(x, abs=0.05)
    assert state.twist.vx_mps == pytest.approx(0.4, abs=0.05)
    assert state.odometry is not None and state.odometry.left_mm > 100
    assert state.mode == MotionMode.DUAL_ACKERMANN


def test_mode_switch_stops_first_then_confirms(rig: tuple[SimRanger, RangerBase]) -> None:
    sim, base = rig
    _drive(base, (0.5, 0.0, 0.0), 0.6)
    assert sim.mode == MotionMode.DUAL_ACKERMANN
    # Now ask for a crab: the driver must ramp down, wait for standstill, send 0x141, wait for 0x291.
    speeds: list[float] = []
    t_end = time.monotonic() + 3.0
    while time.monotonic() < t_end and not (sim.mode == MotionMode.PARALLEL and abs(sim.twist[1]) > 0.2):
        base.set_twist(0.0, 0.3, 0.0)
        if sim.mode == MotionMode.DUAL_ACKERMANN:
            speeds.append(abs(sim.twist[0]))
        time.sleep(0.01)
    assert sim.mode == MotionMode.PARALLEL
    assert sim.ignored_mode_requests == 0  # 0x141 was only sent at standstill
    assert speeds[-1] < 0.02
    assert base.mode_switches == 1
    _drive(base, (0.0, 0.3, 0.0), 0.5)
    assert sim.twist[1] == pytest.approx(0.3, abs=0.05)
    _drive(base, (0.0, 0.0, 1.0), 1.6)
    assert sim.mode == MotionMode.SPIN and sim.twist[2] == pytest.approx(1.0, abs=0.1)
    assert base.read().twist.wz_radps == pytest.approx(1.0, abs=0.1)


def test_simulated_base_refuses_mode_change_while_moving() -> None:
    ch = f"test-ranger-{next(_ids)}"
    with SimRanger(ch) as sim:
        host = open_device_side(ch)
        try:
            host.send(
                can.Message(
                    arbitration_id=RangerId.CONTROL_MODE, is_extended_id=False, data=rp.encode_control_mode(True)
                )
            )
            for _ in range(30):
                host.send(
                    can.Message(
                        arbitration_id=RangerId.MOTION_COMMAND,
                        is_extended_id=False,
                        data=rp.encode_motion(MotionCommand(linear_mps=0.5)),
                    )
                )
                time.sleep(0.01)
            host.send(
                can.Message(
                    arbitration_id=RangerId.SET_MOTION_MODE,
                    is_extended_id=False,
                    data=rp.encode_set_motion_mode(MotionMode.SPIN),
                )
            )
            time.sleep(0.5)
            assert sim.mode == MotionMode.DUAL_ACKERMANN and sim.ignored_mode_requests == 1
        finally:
            host.shutdown()


def test_stale_twist_stops_before_the_base_timeout(rig: tuple[SimRanger, RangerBase]) -> None:
    sim, base = rig
    _drive(base, (0.5, 0.0, 0.0), 0.6)
    t_stop = time.monotonic()
    _wait(lambda: abs(sim.twist[0]) < 0.02, 1.5, "the base to stop")
    assert time.monotonic() - t_stop < 1.2
    assert sim.timeouts == 0  # the driver kept sending (zeros): the base's own timeout never fired
    assert any("stale" in f for f in base.faults)


def test_stop_is_immediate(rig: tuple[SimRanger, RangerBase]) -> None:
    sim, base = rig
    _drive(base, (0.5, 0.0, 0.0), 0.5)
    got: list[MotionCommand] = []
    bus = open_device_side(sim.channel)
    try:
        base.stop()
        t_end = time.monotonic() + 0.05
        while time.monotonic() < t_end:
            msg = bus.recv(0.01)
            if msg is not None and msg.arbitration_id == RangerId.MOTION_COMMAND:
                got.append(rp.decode_motion(msg.data))
    finally:
        bus.shutdown()
    assert got and all(c.linear_mps == 0.0 for c in got)


def test_bus_off_goes_safe_and_recovers(rig: tuple[SimRanger, RangerBase]) -> None:
    sim, base = rig
    _drive(base, (0.4, 0.0, 0.0), 0.4)
    sim.bus_faults.bus_off()
    _wait(lambda: any("bus_off" in f or "bus_down" in f for f in base.faults), 0.5, "bus-off fault")
    assert not base.healthy
    _wait(lambda: abs(sim.twist[0]) < 0.02, 2.0, "the base to stop (its own timeout)")
    sim.bus_faults.recover()
    _wait(lambda: base.healthy, 2.0, "recovery")
    _drive(base, (0.3, 0.0, 0.0), 0.8)
    assert sim.twist[0] > 0.2


def test_adapter_unplug_mid_stream_stops_safely_and_recovers(rig: tuple[SimRanger, RangerBase]) -> None:
    sim, base = rig
    _drive(base, (0.4, 0.0, 0.0), 0.5)
    assert sim.twist[0] > 0.3
    timeouts = sim.timeouts
    sim.bus_faults.unplug()
    _wait(lambda: any("bus_down" in f for f in base.faults), 0.5, "the unplug to be reported")
    assert not base.healthy
    t_unplug = time.monotonic()
    _drive(base, (0.4, 0.0, 0.0), 0.3)  # the service keeps asking: nothing may reach the base
    _wait(lambda: abs(sim.twist[0]) < 0.02, 2.0, "the base to stop by its own receive timeout")
    assert sim.timeouts == timeouts + 1 and time.monotonic() - t_unplug >= sim.cfg.receive_timeout_s - 0.05
    sim.bus_faults.replug()
    _wait(lambda: base.healthy, 3.0, "the bus to be reopened")
    assert base._endpoint is not None and base._endpoint.reconnects >= 1
    _drive(base, (0.3, 0.0, 0.0), 0.8)
    assert sim.twist[0] > 0.2


def test_silent_base_is_a_fault_and_resumes(rig: tuple[SimRanger, RangerBase]) -> None:
    sim, base = rig
    sim.silence(True)
    _wait(lambda: any("no feedback" in f for f in base.faults), 0.5, "silence fault")
    sim.silence(False)
    _wait(lambda: base.healthy, 0.5, "feedback back")


def test_error_codes_stop_the_base_and_clear_with_0x441(rig: tuple[SimRanger, RangerBase]) -> None:
    sim, base = rig
    sim.inject_error(0x0010)  # motor 2 communication error, latched
    _wait(lambda: "base: motor 2 communication error" in base.faults, 0.5, "error-code fault")
    assert "base: base in exception state" in base.faults and not base.healthy
    _drive(base, (0.4, 0.0, 0.0), 0.4)
    assert abs(sim.twist[0]) < 0.01  # refused: faulted base, zero sent
    base.clear_faults()
    _wait(lambda: base.healthy, 0.5, "0x441 clearing the error")
    sim.inject_error(0x0002)  # battery warning only: not a blocking fault
    time.sleep(0.1)
    assert base.healthy and base.warnings == ("base: battery low warning",)
    assert not any("battery" in f for f in base.faults)


def test_estop_on_the_base_is_a_fault(rig: tuple[SimRanger, RangerBase]) -> None:
    sim, base = rig
    sim.press_estop(True)
    _wait(lambda: "base: emergency stop pressed" in base.faults, 0.5, "e-stop fault")
    sim.press_estop(False)
    _wait(lambda: base.healthy, 0.5, "e-stop released")


def test_malformed_and_implausible_frames_are_rejected(rig: tuple[SimRanger, RangerBase]) -> None:
    sim, base = rig
    sim.inject_malformed("short")
    sim.inject_malformed("implausible", count=5)
    _wait(lambda: any("implausible" in f for f in base.faults), 0.5, "rejection")
    assert any("4 bytes" in f for f in base.faults)
    time.sleep(0.05)
    st_ = base.read()
    assert abs(st_.pose.x_m) < 0.01  # a 30 m/s frame never reached the odometry
    assert st_.twist.vx_mps < 1.0


def test_connect_without_a_base_names_the_fix() -> None:
    cfg = RangerConfig(
        bus=CanBusConfig(interface="virtual", channel=f"nobody-{next(_ids)}", bitrate=500_000), connect_timeout_s=0.2
    )
    base = RangerBase(cfg)
    with pytest.raises(DeviceTimeoutError, match="no system state"):
        base.connect()


def test_connect_with_estop_pressed_is_refused() -> None:
    ch = f"test-ranger-{next(_ids)}"
    with SimRanger(ch) as sim:
        sim.press_estop(True)
        base = RangerBase(
            RangerConfig(bus=CanBusConfig(interface="virtual", channel=ch, bitrate=500_000), connect_timeout_s=0.5)
        )
        with pytest.raises(DeviceError, match="emergency stop"):
            base.connect()


def test_wheel_feedback_is_consistent_with_the_motion(rig: tuple[SimRanger, RangerBase]) -> None:
    sim, base = rig
    _drive(base, (0.0, 0.0, 1.0), 1.3)
    st_ = base.read()
    assert st_.wheel_speeds_mps is not None and st_.steering_rad is not None
    r = math.hypot(CFG.track_m / 2, CFG.wheelbase_m / 2)
    np.testing.assert_allclose(np.abs(st_.wheel_speeds_mps), r * abs(sim.twist[2]), atol=0.05)
