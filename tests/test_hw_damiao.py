"""DM-J4310: frames against the worked bytes; the motor driver and the 3-axis pedal vs simulated firmware."""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import can
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from tripilot.services.station.devices import PedalCommand, PedalDevice
from tripilot.shared.errors import DeviceError, DeviceTimeoutError
from tripilot.shared.hardware.canbus import CanEndpoint, fault_injector, open_bus, open_device_side
from tripilot.shared.hardware.damiao import DamiaoMotor, DamiaoPedal, SimDamiaoBus, SimDamiaoMotor, SimDamiaoParams
from tripilot.shared.hardware.damiao import protocol as dp

_ch = itertools.count()


def channel(tag: str) -> str:
    return f"test-dm-{tag}-{next(_ch)}"


def wait_for(cond: Callable[[], bool], timeout_s: float = 10.0) -> float:
    """Seconds until ``cond`` held; generous limits, since it returns as soon as it holds."""
    t0 = time.monotonic()
    while not cond():
        if time.monotonic() - t0 > timeout_s:
            pytest.fail(f"condition not met within {timeout_s} s")
        time.sleep(0.001)
    return time.monotonic() - t0


@dataclass(frozen=True)
class MotorCfg:
    """The fields of the rig's DamiaoMotorConfig the pedal reads."""

    motor_id: int
    feedback_id: int
    sign: float = 1.0
    offset_rad: float = 0.0
    p_max: float = 12.5
    v_max: float = 30.0
    t_max: float = 10.0
    can_timeout_s: float = 0.1
    travel_rad: float = 1.0


# --------------------------------------------------------------------------- protocol


def test_worked_mit_examples() -> None:
    assert dp.encode_mit(dp.DmMitCommand(0.0, 0.0, 10.0, 1.0, 0.0)).data == bytes.fromhex("7fff7ff0513337ff")
    assert dp.encode_mit(dp.DmMitCommand(1.0, 0.0, 20.0, 0.5, 0.5)).data == bytes.fromhex("8a3c7ff0a3199865")


def test_mit_clamps_before_quantising() -> None:
    # DM_CAN.py's LIMIT_MIN_MAX does nothing: (20 + 12.5) / 25 * 65535 = 85195 would wrap to 19659 in 16 bits.
    enc = dp.encode_mit(dp.DmMitCommand(20.0, -31.0, 10.0, 6.0, 11.0))
    assert set(enc.clamped) == {"q", "dq", "kd", "tau"}
    assert enc.data[:2] == b"\xff\xff"
    assert enc.sent.q_rad == pytest.approx(12.5) and enc.sent.tau_nm == pytest.approx(10.0)
    assert enc.sent.dq_radps == pytest.approx(-30.0) and enc.sent.kd == pytest.approx(5.0)
    small = dp.encode_mit(dp.DmMitCommand(0.5, 0.0, 10.0, 1.0, 0.0), dp.MotorLimits(1.0, 5.0, 2.0))
    assert small.sent.q_rad == pytest.approx(0.5, abs=2.0 / 65535)


@given(st.floats(-12.5, 12.5), st.floats(-30, 30), st.floats(0, 500), st.floats(0, 5), st.floats(-10, 10))
def test_mit_round_trip_within_one_step(q: float, dq: float, kp: float, kd: float, tau: float) -> None:
    enc = dp.encode_mit(dp.DmMitCommand(q, dq, kp, kd, tau))
    dec = dp.decode_mit(enc.data)
    assert enc.clamped == ()
    assert abs(dec.q_rad - q) <= 25 / 65535 + 1e-9
    assert abs(dec.dq_radps - dq) <= 60 / 4095 + 1e-9
    assert abs(dec.kp - kp) <= 500 / 4095 + 1e-9
    assert abs(dec.kd - kd) <= 5 / 4095 + 1e-9
    assert abs(dec.tau_nm - tau) <= 20 / 4095 + 1e-9


@given(
    st.integers(0, 15),
    st.sampled_from([0, 1, 8, 9, 10, 11, 12, 13, 14]),
    st.floats(-12.5, 12.5),
    st.floats(-30, 30),
    st.floats(-10, 10),
    st.integers(0, 255),
    st.integers(0, 255),
)
def test_feedback_round_trip(idn: int, err: int, q: float, dq: float, tau: float, tm: int, tr: int) -> None:
    fb = dp.decode_feedback(dp.encode_feedback(dp.DmFeedback(idn, err, q, dq, tau, tm, tr)))
    assert (fb.id_nibble, fb.err_code, fb.t_mos_c, fb.t_rotor_c) == (idn, err, tm, tr)
    assert abs(fb.q_rad - q) <= 25 / 65535 + 1e-9
    assert abs(fb.dq_radps - dq) <= 60 / 4095 + 1e-9
    assert abs(fb.tau_nm - tau) <= 20 / 4095 + 1e-9


def test_feedback_layout() -> None:
    data = bytes([0x13, 0x80, 0x00, 0x80, 0x08, 0x00, 40, 45])
    fb = dp.decode_feedback(data)
    assert fb.id_nibble == 3 and fb.err_code == 1 and fb.enabled
    assert fb.q_rad == pytest.approx(0.0, abs=1e-3) and fb.t_mos_c == 40 and fb.t_rotor_c == 45
    with pytest.raises(dp.DmFrameError, match="DLC 6"):
        dp.decode_feedback(data[:6])


def test_special_frames_and_registers() -> None:
    assert dp.special_frame("enable").hex() == "fffffffffffffffc"
    assert dp.special_frame("disable").hex() == "fffffffffffffffd"
    assert dp.special_frame("save_zero").hex() == "fffffffffffffffe"
    assert dp.special_frame("clear_error").hex() == "fffffffffffffffb"
    assert dp.parse_special(bytes.fromhex("fffffffffffffffb")) == "clear_error"
    assert dp.parse_special(bytes.fromhex("7fff7ff0513337ff")) is None
    assert dp.command_id(0x01, "pos_vel") == 0x101
    assert dp.read_register_request(0x02, dp.REG_TIMEOUT).hex() == "0200330900000000"
    assert dp.write_register_request(0x02, dp.REG_TIMEOUT, 400).hex() == "0200550990010000"
    assert dp.write_register_request(0x02, dp.REG_PMAX, 12.5).hex() == "0200551500004841"
    assert dp.refresh_request(0x02).hex() == "0200cc0000000000"
    assert dp.decode_register(bytes.fromhex("0200551500004841")).value == pytest.approx(12.5)
    with pytest.raises(dp.DmFrameError):
        dp.write_register_request(0x02, dp.REG_TIMEOUT, 1.5)


def test_error_codes_have_clear_messages() -> None:
    for code in (0x8, 0x9, 0xA, 0xB, 0xC, 0xD, 0xE):
        assert dp.is_fault(code) and len(dp.error_message(code)) > 15
    assert "register 9" in dp.error_message(0xD)
    assert not dp.is_fault(dp.ERR_ENABLED) and not dp.is_fault(dp.ERR_DISABLED)
    assert "unknown" in dp.error_message(0x5)


# --------------------------------------------------------------------------- one motor


@pytest.fixture
def motor_rig() -> Iterator[Callable[..., tuple[SimDamiaoMotor, DamiaoMotor]]]:
    made: list[tuple[SimDamiaoMotor, CanEndpoint]] = []

    def make(**sim_kw: object) -> tuple[SimDamiaoMotor, DamiaoMotor]:
        ch = channel("motor")
        sim = SimDamiaoMotor(ch, motor_id=0x02, feedback_id=0x12, start=True, **sim_kw)  # type: ignore[arg-type]
        ep = CanEndpoint.open("virtual", ch, 1_000_000).start()
        made.append((sim, ep))
        return sim, DamiaoMotor(ep, name="m2", motor_id=0x02, feedback_id=0x12, sign=-1, offset_rad=0.2)

    yield make
    for sim, ep in made:
        ep.close()
        sim.close()


def test_motor_enable_mit_zero_and_registers(motor_rig: Callable[..., tuple[SimDamiaoMotor, DamiaoMotor]]) -> None:
    sim, m = motor_rig(q0_rad=0.5)
    assert m.enable()
    wait_for(lambda: m.read().enabled)
    fb = m.read()
    assert fb.q_rad == pytest.approx(-(0.5 - 0.2), abs=1e-3)  # q_axis = sign * (q_motor - offset)
    wait_for(lambda: m.send_mit(0.1, 0.0, 20.0, 1.0, 0.0).sent and abs(m.read().q_rad - 0.1) < 0.01, 10.0)
    wait_for(lambda: m.send_mit(0.1, 0.0, 20.0, 1.0, 0.0).sent and abs(sim.position_rad - (-0.1 + 0.2)) < 0.01)
    assert m.read_register(dp.REG_PMAX) == pytest.approx(12.5)
    assert m.set_can_timeout(0.02) == 400 and sim.timeout_s == pytest.approx(0.02)
    m.disable()
    m.set_zero()
    wait_for(lambda: abs(sim.position_rad) < 1e-3)
    sent = m.send_mit(20.0, 0.0, 1.0, 0.1, 0.0)
    assert sent.clamped_fields == ("q",) and m.last_sent is sent


def test_motor_watchdog_loss_of_feedback_and_errors(
    motor_rig: Callable[..., tuple[SimDamiaoMotor, DamiaoMotor]],
) -> None:
    sim, m = motor_rig(timeout_units=400)  # 20 ms CAN timeout
    m.enable()
    wait_for(lambda: m.read().enabled)
    time.sleep(0.08)  # no commands: the motor's own watchdog disables it
    wait_for(lambda: m.refresh() and m.read().err_code == dp.ERR_COMM_LOST)
    assert "communication lost" in (m.read().error or "")
    m.enable()
    time.sleep(0.02)
    assert m.read().err_code == dp.ERR_COMM_LOST  # latched until cleared
    m.clear_error()
    wait_for(lambda: m.enable() and m.read().enabled)
    sim.go_silent()
    wait_for(lambda: m.feedback_lost, 10.0)
    assert any("feedback lost" in f for f in m.faults)
    sim.go_silent(False)
    sim.inject_error(dp.ERR_MOS_OVER_TEMP)
    wait_for(lambda: m.refresh() and m.read().err_code == dp.ERR_MOS_OVER_TEMP)
    assert any("MOSFET over-temperature" in f for f in m.faults) and m.read().t_mos_c > 100


# --------------------------------------------------------------------------- the pedal


@pytest.fixture
def pedal_rig() -> Iterator[Callable[..., tuple[list[SimDamiaoMotor], DamiaoPedal]]]:
    made: list[tuple[SimDamiaoBus, DamiaoPedal]] = []

    def make(
        can_timeout_s: float = 0.1, sim_limits: dp.MotorLimits | None = None, **pedal_kw: object
    ) -> tuple[list[SimDamiaoMotor], DamiaoPedal]:
        ch = channel("pedal")
        cfgs = [
            MotorCfg(1, 0x11, can_timeout_s=can_timeout_s),
            MotorCfg(2, 0x12, sign=-1.0, can_timeout_s=can_timeout_s),
            MotorCfg(3, 0x13, offset_rad=0.1, can_timeout_s=can_timeout_s),
        ]
        sims = [
            SimDamiaoMotor(ch, motor_id=c.motor_id, feedback_id=c.feedback_id, q0_rad=c.offset_rad, limits=sim_limits)
            for c in cfgs
        ]
        bus = SimDamiaoBus(ch, sims)
        pedal = DamiaoPedal(open_bus("virtual", ch, 1_000_000), cfgs, **pedal_kw)  # type: ignore[arg-type]
        made.append((bus, pedal))
        return sims, pedal

    yield make
    for bus, pedal in made:
        pedal.close()
        bus.close()


def _spring(centre: list[float], kp: float = 20.0, kd: float = 2.0) -> PedalCommand:
    return PedalCommand(np.array(centre), np.full(3, kp), np.full(3, kd), np.zeros(3))


def test_pedal_spring_centre_and_foot(pedal_rig: Callable[..., tuple[list[SimDamiaoMotor], DamiaoPedal]]) -> None:
    sims, pedal = pedal_rig(recover_ramp_s=0.0, feedback_timeout_s=0.5)  # not a timing test: tolerate a loaded host
    assert isinstance(pedal, PedalDevice)
    pedal.connect()
    pedal.write(_spring([0.1, -0.1, 0.2]))
    wait_for(lambda: np.max(np.abs(pedal.read().q_rad - [0.1, -0.1, 0.2])) < 0.01, 10.0)
    wait_for(lambda: abs(sims[1].position_rad - 0.1) < 0.01)  # sign -1 on the y motor
    # The MIT fields carry the spring: p_des = centre (motor frame), kp = K^p, kd = K^d.
    cmd = sims[2].last_command
    assert cmd.q_rad == pytest.approx(0.2 + 0.1, abs=1e-3) and cmd.kp == pytest.approx(20.0, abs=0.2)
    # A foot pushing x toward 0.3 with stiffness 20 settles halfway against a spring of 20 centred at 0.1.
    sims[0].set_foot_target(0.3, stiffness=20.0, damping=0.5)
    wait_for(lambda: abs(pedal.read().q_rad[0] - 0.2) < 0.01 and abs(pedal.read().tau_nm[0] + 2.0) < 0.2, 10.0)


def test_pedal_goes_limp_on_feedback_loss_and_ramps_back(
    pedal_rig: Callable[..., tuple[list[SimDamiaoMotor], DamiaoPedal]],
) -> None:
    sims, pedal = pedal_rig(feedback_timeout_s=0.05, recover_ramp_s=0.3)
    pedal.connect()
    pedal.write(_spring([0.1, 0.0, 0.0]))
    best = float("inf")
    for _ in range(3):  # best of three: a loaded 2-core host can stall any single try
        wait_for(lambda: sims[0].last_command.kp > 19.0, 10.0)
        sims[1].go_silent()
        best = min(best, wait_for(lambda: pedal.is_limp, 10.0))
        sims[1].go_silent(False)
        if best < 0.1:
            break
    assert best < 0.1  # 50 ms deadline + one command tick
    wait_for(lambda: sims[0].last_command.kp > 19.0, 10.0)
    sims[1].go_silent()
    wait_for(lambda: pedal.is_limp, 10.0)

    def limp_everywhere() -> bool:
        return all(
            s.last_command.kp == 0 and s.last_command.kd == 0 and abs(s.last_command.tau_nm) < 0.01 for s in sims
        )

    wait_for(limp_everywhere, 10.0)
    assert any("pedal.y: feedback lost" in f for f in pedal.faults)
    sims[1].go_silent(False)
    seen: list[float] = []
    t_end = time.monotonic() + 2.0
    while time.monotonic() < t_end and not (seen and seen[-1] > 19.0):
        seen.append(sims[0].last_command.kp)
        time.sleep(0.001)
    assert seen[-1] > 19.0 and any(0.5 < kp < 19.0 for kp in seen)  # the spring ramps back in, no step
    assert pedal.recoveries >= 1


def test_pedal_latches_motor_errors_until_cleared(
    pedal_rig: Callable[..., tuple[list[SimDamiaoMotor], DamiaoPedal]],
) -> None:
    sims, pedal = pedal_rig(recover_ramp_s=0.0)
    pedal.connect()
    pedal.write(_spring([0.05, 0.0, 0.0]))
    sims[2].inject_error(dp.ERR_ROTOR_OVER_TEMP)
    wait_for(lambda: pedal.is_limp)
    wait_for(lambda: any("rotor) over-temperature" in f for f in pedal.faults))
    time.sleep(0.1)
    assert pedal.is_limp and sims[0].last_command.kp == 0  # stays limp: not auto-cleared
    sims[2].cool_down()
    pedal.clear_errors()
    wait_for(lambda: not pedal.is_limp, 10.0)
    assert all(s.enabled for s in sims)


def test_pedal_recovers_from_the_motor_watchdog(
    pedal_rig: Callable[..., tuple[list[SimDamiaoMotor], DamiaoPedal]],
) -> None:
    sims, pedal = pedal_rig(can_timeout_s=0.02, recover_ramp_s=0.0)  # 20 ms
    pedal.connect()
    sims[0].inject_error(dp.ERR_COMM_LOST)  # as if commands had stopped for longer than the timeout
    wait_for(lambda: pedal.is_limp)
    wait_for(lambda: not pedal.is_limp, 10.0)  # 0xD is cleared and the motor re-enabled automatically
    assert all(s.enabled for s in sims)


def test_pedal_limp_now_and_bad_frames(pedal_rig: Callable[..., tuple[list[SimDamiaoMotor], DamiaoPedal]]) -> None:
    sims, pedal = pedal_rig(recover_ramp_s=0.0)
    pedal.connect()
    pedal.write(_spring([0.1, 0.1, 0.1]))
    wait_for(lambda: sims[0].last_command.kp > 19.0)
    pedal.limp()
    wait_for(lambda: all(s.last_command.kp == 0 for s in sims), 10.0)  # sent at once, seen when the firmware runs
    time.sleep(0.05)
    assert all(s.last_command.kp == 0 for s in sims)  # held until the next write
    sims[0].bad_frames(20)
    time.sleep(0.1)
    assert pedal.motors[0].bad_frames > 0
    pedal.write(_spring([0.0, 0.0, 0.0]))
    wait_for(lambda: sims[0].last_command.kp > 19.0)


def test_pedal_keeps_what_it_really_sent_and_what_was_clamped(
    pedal_rig: Callable[..., tuple[list[SimDamiaoMotor], DamiaoPedal]],
) -> None:
    """Clamp and report: the firmware receives the clamped fields, and ``last_sent`` says so in the user frame."""
    sims, pedal = pedal_rig(recover_ramp_s=0.0)
    assert pedal.last_sent == (None, None, None)
    pedal.connect()
    # x: a spring centre beyond PMAX (kp 0, so nothing moves); y (sign -1): a torque beyond TMAX against a spring;
    # yaw (offset 0.1): a damping gain beyond the kd field.
    pedal.write(
        PedalCommand(
            np.array([20.0, 0.0, 0.0]),
            np.array([0.0, 20.0, 20.0]),
            np.array([2.0, 2.0, 6.0]),
            np.array([0.0, 15.0, 0.0]),
        )
    )
    wait_for(lambda: sims[2].last_command.kd > 4.9 and sims[1].last_command.tau_nm < -9.9, 10.0)
    wait_for(lambda: all(s is not None and s.clamped.any() for s in pedal.last_sent), 10.0)
    x, y, yaw = pedal.last_sent
    assert x is not None and y is not None and yaw is not None
    assert (x.clamped_fields, y.clamped_fields, yaw.clamped_fields) == (("q",), ("tau",), ("kd",))
    assert x.clamped.tolist() == [True, False, False, False, False] and x.sent
    # The values are what the motor decoded, back in the user frame (q = sign * (q_motor - offset)).
    assert sims[0].last_command.q_rad == pytest.approx(12.5) and x.q_rad == pytest.approx(12.5)
    assert sims[1].last_command.tau_nm == pytest.approx(-10.0) and y.tau_nm == pytest.approx(10.0)
    assert sims[2].last_command.kd == pytest.approx(5.0) and yaw.kd == pytest.approx(5.0)
    assert y.kp == pytest.approx(sims[1].last_command.kp) and y.kp != 20.0  # quantised: 12 bits over 0-500
    assert yaw.q_rad == pytest.approx(sims[2].last_command.q_rad - 0.1)
    assert all(m.clamped_frames > 0 for m in pedal.motors)
    pedal.limp()  # while limp, the limp frame is what was sent: nothing clamped
    wait_for(lambda: all(s is not None and s.kp == 0.0 and not s.clamped.any() for s in pedal.last_sent), 10.0)


def test_a_disabled_motor_is_named_in_the_faults_not_only_limp(
    pedal_rig: Callable[..., tuple[list[SimDamiaoMotor], DamiaoPedal]],
) -> None:
    sims, pedal = pedal_rig(recover_ramp_s=0.0)
    pedal.connect()
    pedal.write(_spring([0.0, 0.0, 0.0]))
    wait_for(lambda: sims[0].last_command.kp > 19.0)
    on_special = sims[0]._on_special
    # The x motor drops out (status 0x0, no error code) and, for now, does not take an enable.
    sims[0]._on_special = lambda kind: None if kind == "enable" else on_special(kind)  # type: ignore[method-assign]
    sims[0].enabled = False
    try:
        wait_for(lambda: pedal.is_limp and "pedal.x: motor disabled (status 0x0)" in pedal.faults, 10.0)
        assert pedal.read().faults == pedal.faults
    finally:
        sims[0]._on_special = on_special  # type: ignore[method-assign]
    wait_for(lambda: not pedal.is_limp and not pedal.faults, 10.0)  # re-enabled, and the fault is gone


def test_pedal_connect_fails_clearly_without_motors() -> None:
    pedal = DamiaoPedal(
        open_bus("virtual", channel("none"), 1_000_000), [MotorCfg(1, 0x11), MotorCfg(2, 0x12), MotorCfg(3, 0x13)]
    )
    with pytest.raises(DeviceTimeoutError, match="no feedback"):
        pedal.connect(timeout_s=0.2)
    pedal.close()


# --------------------------------------------------------------------------- registers at connect (gaps 1, 10)


def test_connect_writes_the_can_timeout_and_the_firmware_uses_it(
    pedal_rig: Callable[..., tuple[list[SimDamiaoMotor], DamiaoPedal]],
) -> None:
    sims, pedal = pedal_rig(can_timeout_s=0.05)
    assert all(s.timeout_s == 0.0 for s in sims)  # power-up value: off (the real default is not known)
    pedal.connect()
    assert [s.registers[dp.REG_TIMEOUT] for s in sims] == [1000, 1000, 1000]  # 0.05 s / 50 us
    assert all(s.timeout_s == pytest.approx(0.05) for s in sims)


class _StubbornMotor(SimDamiaoMotor):
    """Firmware that echoes a register-9 write but keeps its old value (what a read-back must catch)."""

    def _on_register(self, data: bytes) -> list[tuple[int, bytes]]:
        if len(data) == 8 and data[2] == dp.OP_WRITE and data[3] == dp.REG_TIMEOUT:
            return [(self.feedback_id, bytes(data))]
        return super()._on_register(data)


def test_connect_refuses_a_timeout_that_does_not_read_back() -> None:
    ch = channel("stubborn")
    cfgs = [MotorCfg(1, 0x11), MotorCfg(2, 0x12), MotorCfg(3, 0x13)]
    sims: list[SimDamiaoMotor] = [
        SimDamiaoMotor(ch, motor_id=1, feedback_id=0x11),
        _StubbornMotor(ch, motor_id=2, feedback_id=0x12),
    ]
    sims.append(SimDamiaoMotor(ch, motor_id=3, feedback_id=0x13))
    with SimDamiaoBus(ch, sims):
        pedal = DamiaoPedal(open_bus("virtual", ch, 1_000_000), cfgs)  # type: ignore[arg-type]
        try:
            with pytest.raises(DeviceError, match=r"pedal\.y .*register 9 TIMEOUT = 2000.*reads back 0"):
                pedal.connect()
            assert not sims[1].enabled  # nothing was enabled
        finally:
            pedal.close()


def test_connect_checks_ctrl_mode_and_the_mit_ranges(
    pedal_rig: Callable[..., tuple[list[SimDamiaoMotor], DamiaoPedal]],
) -> None:
    sims, pedal = pedal_rig()
    sims[1].registers[dp.REG_CTRL_MODE] = 2
    with pytest.raises(DeviceError, match=r"register 10 CTRL_MODE is 2 \(POS_VEL\), the pedal needs 1 \(MIT\)"):
        pedal.connect(timeout_s=1.0)
    assert not any(s.enabled for s in sims)
    sims, pedal = pedal_rig(sim_limits=dp.MotorLimits(12.5, 30.0, 20.0))  # the motors' TMAX is 20, the rig says 10
    with pytest.raises(
        DeviceError, match=r"register 23 TMAX is 20 but station\.pedal_motors\[0\]\.t_max is 10.*set t_max = 20"
    ):
        pedal.connect(timeout_s=1.0)


# --------------------------------------------------------------------------- bus faults (gaps 1, 9)


def _first_after(sim: SimDamiaoMotor, t0: float, *, enabled_only: bool = False) -> dp.DmMitCommand:
    for t, enabled, cmd in list(sim.mit_log):
        if t > t0 and (enabled or not enabled_only):
            return cmd
    pytest.fail(f"motor 0x{sim.motor_id:02x} got no MIT frame after the bus came back")


def _is_limp(cmd: dp.DmMitCommand) -> bool:
    return cmd.kp == 0.0 and cmd.kd == 0.0 and abs(cmd.tau_nm) < 0.01


def test_bus_off_limps_the_motors_by_their_own_timeout_then_resumes_limp_first(
    pedal_rig: Callable[..., tuple[list[SimDamiaoMotor], DamiaoPedal]],
) -> None:
    sims, pedal = pedal_rig(can_timeout_s=0.05, recover_ramp_s=0.0)
    pedal.connect()
    pedal.write(_spring([0.1, 0.0, 0.0]))
    wait_for(lambda: all(s.last_command.kp > 19.0 for s in sims))
    inj = fault_injector(sims[0].channel)
    inj.bus_off()
    wait_for(lambda: pedal.is_limp)  # at once in practice; how fast is the feedback-loss test's business
    # Reported as bus-off, or, once the endpoint has tried to reopen it meanwhile (a loaded host), as down.
    wait_for(lambda: any("bus_off" in f or "bus_down" in f for f in pedal.faults))
    # The host cannot reach the motors; their own 50 ms timeout (written at connect) makes them limp.
    wait_for(lambda: all(not s.enabled and s.fault_code == dp.ERR_COMM_LOST for s in sims), 10.0)
    assert all(s.timeouts == 1 for s in sims)
    t_back = time.monotonic()
    inj.recover()
    wait_for(lambda: not pedal.is_limp, 10.0)
    wait_for(lambda: all(s.last_command.kp > 19.0 and s.enabled for s in sims), 10.0)
    for s in sims:  # re-enabled with 0xD cleared, and the first frame an enabled motor saw was limp
        assert _is_limp(_first_after(s, t_back, enabled_only=True))
    assert pedal.recoveries >= 1


def test_short_outage_resumes_with_a_limp_frame_before_the_spring(
    pedal_rig: Callable[..., tuple[list[SimDamiaoMotor], DamiaoPedal]],
) -> None:
    sims, pedal = pedal_rig(can_timeout_s=2.0, recover_ramp_s=0.0)  # the motors' timeout outlasts the outage
    pedal.connect()
    pedal.write(_spring([0.1, 0.0, 0.0]))
    wait_for(lambda: all(s.last_command.kp > 19.0 for s in sims))
    inj = fault_injector(sims[0].channel)
    inj.bus_off()
    wait_for(lambda: pedal.is_limp, 10.0)
    time.sleep(0.1)
    assert all(s.enabled and s.last_command.kp > 19.0 for s in sims)  # still holding the spring: no way to reach them
    t_back = time.monotonic()
    inj.recover()
    wait_for(lambda: not pedal.is_limp, 10.0)
    wait_for(lambda: all(s.last_command.kp > 19.0 for s in sims), 10.0)
    for s in sims:
        assert _is_limp(_first_after(s, t_back))  # a limp frame went out (and was answered) before the spring


def test_adapter_unplug_goes_limp_and_recovers_on_replug(
    pedal_rig: Callable[..., tuple[list[SimDamiaoMotor], DamiaoPedal]],
) -> None:
    sims, pedal = pedal_rig(can_timeout_s=0.05, recover_ramp_s=0.2)
    pedal.connect()
    pedal.write(_spring([0.05, 0.05, 0.05]))
    wait_for(lambda: all(s.last_command.kp > 19.0 for s in sims))
    inj = fault_injector(sims[0].channel)
    inj.unplug()
    wait_for(lambda: pedal.is_limp)  # at once in practice; how fast is the feedback-loss test's business
    wait_for(lambda: any("bus_down" in f for f in pedal.faults), 10.0)
    wait_for(lambda: all(not s.enabled for s in sims), 10.0)  # their own timeout
    time.sleep(0.1)
    assert pedal.read().faults  # still reported while the adapter is gone
    t_back = time.monotonic()
    inj.replug()
    wait_for(lambda: not pedal.is_limp, 10.0)
    wait_for(lambda: all(s.last_command.kp > 19.0 for s in sims), 10.0)
    for s in sims:
        assert _is_limp(_first_after(s, t_back, enabled_only=True))
    assert pedal._ep.reconnects >= 1


# --------------------------------------------------------------------------- implausible feedback (gap 2)


def test_published_feedback_stays_sane_under_bad_frames(
    pedal_rig: Callable[..., tuple[list[SimDamiaoMotor], DamiaoPedal]],
) -> None:
    sims, pedal = pedal_rig(recover_ramp_s=0.0, feedback_timeout_s=0.5)
    pedal.connect()
    centre = np.array([0.1, -0.1, 0.05])
    pedal.write(_spring(list(centre)))
    wait_for(lambda: np.max(np.abs(pedal.read().q_rad - centre)) < 0.005, 10.0)
    for s in sims:
        s.bad_frames(400)
    seen = []
    t_end = time.monotonic() + 0.6
    while time.monotonic() < t_end:
        seen.append(pedal.read())
        time.sleep(0.0005)
    q = np.array([p.q_rad for p in seen])
    dq = np.array([p.dq_radps for p in seen])
    tau = np.array([p.tau_nm for p in seen])
    assert np.max(np.abs(q - centre)) < 0.01  # every published sample is the pedal at rest
    assert np.max(np.abs(dq)) < 0.5 and np.max(np.abs(tau)) < 0.5
    assert all(m.implausible_frames > 0 and m.bad_frames > 0 for m in pedal.motors)


def test_implausible_frames_are_rejected_and_a_consistent_run_re_anchors() -> None:
    ch = channel("plaus")
    ep = CanEndpoint.open("virtual", ch, 1_000_000).start()
    dev = open_device_side(ch)
    m = DamiaoMotor(ep, name="m1", motor_id=0x01, feedback_id=0x11, travel_rad=1.0)

    def feed(q: float, dq: float = 0.0, err: int = dp.ERR_ENABLED, t_mos: int = 30) -> None:
        data = dp.encode_feedback(dp.DmFeedback(1, err, q, dq, 0.0, t_mos, 30))
        dev.send(can.Message(arbitration_id=0x11, data=data, is_extended_id=False))
        time.sleep(0.003)

    try:
        feed(0.2)
        wait_for(lambda: m.feedback_frames == 1)
        rejected = [
            (0.9, 0.0, 1, 30, "position jumped"),
            (1.2, 0.0, 1, 30, "outside the travel"),
            (0.2, 30.0, 1, 30, "VMAX end"),
            (0.2, 0.0, 0x3, 30, "undocumented status"),
            (0.2, 0.0, 1, 90, "temperature jumped"),
            (12.5, 0.0, 1, 30, "PMAX end"),
        ]
        for k, (q, dq, err, tm, why) in enumerate(rejected):
            feed(q, dq, err, tm)
            wait_for(lambda k=k: m.implausible_frames == k + 1)  # type: ignore[misc]
            assert why in m.last_rejected
            assert m.read().q_rad == pytest.approx(0.2, abs=1e-3)  # nothing rejected is ever published
        for _ in range(3):  # the pedal really moved (a fast foot): three frames agree, the check follows
            feed(0.7)
        wait_for(lambda: m.read().q_rad == pytest.approx(0.7, abs=1e-3))
        m.set_zero()
        feed(0.0)
        wait_for(lambda: abs(m.read().q_rad) < 1e-3)  # after a set-zero the jump to 0 is expected
    finally:
        dev.shutdown()
        ep.close()


def test_an_unzeroed_pedal_fails_to_connect_naming_the_calibration() -> None:
    ch = channel("unzeroed")
    far = SimDamiaoParams(q_min_rad=-3.0, q_max_rad=3.0)
    sims = [
        SimDamiaoMotor(ch, motor_id=1, feedback_id=0x11),
        SimDamiaoMotor(ch, motor_id=2, feedback_id=0x12, params=far, q0_rad=1.6),  # 1.6 rad from its zero
        SimDamiaoMotor(ch, motor_id=3, feedback_id=0x13),
    ]
    with SimDamiaoBus(ch, sims):
        pedal = DamiaoPedal(
            open_bus("virtual", ch, 1_000_000), [MotorCfg(1, 0x11), MotorCfg(2, 0x12), MotorCfg(3, 0x13)]
        )  # type: ignore[list-item]
        try:
            with pytest.raises(
                DeviceTimeoutError,
                match=r"pedal\.y \(id 0x02\): feedback rejected \(position \+1\.600 rad outside the travel ±1 rad "
                r"\(zero the pedal, or fix station\.pedal_motors\[1\]\.offset_rad / travel_rad\)",
            ):
                pedal.connect(timeout_s=0.3)
        finally:
            pedal.close()
