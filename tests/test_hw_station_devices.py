"""The station's hardware devices end to end over virtual CAN buses with the simulated firmware in this process."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from tripilot.services.station.devices import (
    LeaderArms,
    LeaderCommand,
    OperatorDriven,
    PedalCommand,
    PedalDevice,
)
from tripilot.services.station.hardware_devices import StationDevices, build_station_devices
from tripilot.shared.errors import BusError, DeviceTimeoutError
from tripilot.shared.hardware.canbus import CanEndpoint
from tripilot.shared.hardware.damiao import SimDamiaoBus, SimDamiaoMotor
from tripilot.shared.hardware.piper import SimPiperFirmware
from tripilot.shared.hardware.rig import CanBusConfig, DamiaoMotorConfig, PiperArmConfig, StationRigConfig

LEADER_KP = np.tile([0.05, 0.1, 0.1, 0.05, 0.1, 0.1], 2)
LEADER_KD = np.tile([0.1, 0.1, 0.01, 0.1, 0.1, 0.1], 2)


def wait_for(cond: Callable[[], bool], timeout_s: float = 2.0) -> float:
    t0 = time.monotonic()
    while not cond():
        if time.monotonic() - t0 > timeout_s:
            pytest.fail(f"condition not met within {timeout_s} s")
        time.sleep(0.002)
    return time.monotonic() - t0


def custom_rig() -> StationRigConfig:
    """A rig with a flipped pedal axis, an offset and a sign-flipped leader joint, to exercise the conventions."""
    base = StationRigConfig()
    motors = (
        DamiaoMotorConfig(motor_id=0x01, feedback_id=0x11),
        DamiaoMotorConfig(motor_id=0x02, feedback_id=0x12, sign=-1.0),
        DamiaoMotorConfig(motor_id=0x03, feedback_id=0x13, offset_rad=0.25),
    )
    left = PiperArmConfig(bus=CanBusConfig(channel="can_left_leader"), joint_signs=(-1.0, 1.0, 1.0, 1.0, 1.0, 1.0))
    return dataclasses.replace(base, pedal_motors=motors, left_leader=left)


@pytest.fixture
def station() -> Iterator[StationDevices]:
    dev = build_station_devices(custom_rig(), simulated=True)
    dev.pedal.connect()
    dev.leaders.connect()
    yield dev
    dev.close()


def _pedal_sims(dev: StationDevices) -> list[SimDamiaoMotor]:
    bus = next(f for f in dev.firmware if isinstance(f, SimDamiaoBus))
    return bus.motors


def _leader_step(dev: StationDevices, model_gravity: Callable[[np.ndarray], np.ndarray]) -> None:
    s = dev.leaders.read()
    g = np.concatenate([model_gravity(s.q_rad[:6]), model_gravity(s.q_rad[6:])])
    dev.leaders.write(LeaderCommand(s.q_rad, np.zeros(12), LEADER_KP, LEADER_KD, g))


def test_devices_implement_the_station_seams(station: StationDevices) -> None:
    assert isinstance(station.pedal, PedalDevice)
    assert isinstance(station.leaders, LeaderArms)
    assert isinstance(station.operator, OperatorDriven)
    assert sum(isinstance(f, SimPiperFirmware) for f in station.firmware) == 2
    assert station.leaders.read().q_rad.shape == (12,) and station.pedal.read().q_rad.shape == (3,)


def test_leader_feedback_streams_and_the_operator_moves_the_leaders(station: StationDevices) -> None:
    from tripilot.shared.dynamics import ArmModel

    model = ArmModel()
    target = np.tile([0.2, 0.9, -0.8, 0.1, 0.3, 0.0], 2)
    assert station.operator is not None
    station.operator.set_operator_target(None, target, np.array([0.02, 0.05]))
    stamps = set()
    cycles = 0
    t_end = time.monotonic() + 6.0
    while time.monotonic() < t_end:
        _leader_step(station, model.gravity)
        stamps.add(station.leaders.read().t_mono_ns)
        cycles += 1
        time.sleep(0.005)
        if cycles > 200 and np.max(np.abs(station.leaders.read().q_rad - target)) < 0.03:
            break
    s = station.leaders.read()
    assert len(stamps) > 0.5 * cycles  # a new joint sample nearly every cycle (200 Hz feedback, 200 Hz loop)
    assert np.max(np.abs(s.q_rad - target)) < 0.05, s.q_rad - target
    np.testing.assert_allclose(s.gripper_m, [0.02, 0.05], atol=1e-3)
    # The sign-flipped J1 of the left leader: the simulated arm holds -q in its own wire frame.
    left_sim = next(f for f in station.firmware if isinstance(f, SimPiperFirmware))
    assert left_sim.snapshot().q_rad[0] == pytest.approx(-s.q_rad[0], abs=1e-3)
    # Gravity compensation by the station: the measured effort is close to the model's gravity torque.
    np.testing.assert_allclose(s.tau_nm[:3], model.gravity(s.q_rad[:6])[:3], atol=0.6)


def test_spring_centre_moves_the_pedal_equilibrium_under_a_foot(station: StationDevices) -> None:
    assert station.operator is not None
    station.operator.set_operator_target(np.array([0.2, 0.2, 0.2]), None, None)
    station.pedal.write(PedalCommand(np.zeros(3), np.full(3, 20.0), np.full(3, 2.0), np.zeros(3)))
    # Foot (20 N·m/rad toward 0.2) against the spring (20 N·m/rad toward 0): halfway.
    wait_for(lambda: np.max(np.abs(station.pedal.read().q_rad - 0.1)) < 0.01, 3.0)
    station.pedal.write(PedalCommand(np.array([0.1, 0.1, 0.1]), np.full(3, 20.0), np.full(3, 2.0), np.zeros(3)))
    wait_for(lambda: np.max(np.abs(station.pedal.read().q_rad - 0.15)) < 0.01, 3.0)
    sims = _pedal_sims(station)
    wait_for(lambda: abs(sims[1].position_rad + 0.15) < 0.01)  # y motor mounted with sign -1
    wait_for(lambda: abs(sims[2].position_rad - (0.25 + 0.15)) < 0.01)  # yaw motor zero at 0.25 rad


def test_feedback_loss_makes_the_pedal_limp(station: StationDevices) -> None:
    station.pedal.write(PedalCommand(np.array([0.1, 0.0, 0.0]), np.full(3, 20.0), np.full(3, 2.0), np.zeros(3)))
    sims = _pedal_sims(station)
    wait_for(lambda: sims[0].last_command.kp > 19.0, 2.0)
    sims[0].go_silent()
    wait_for(lambda: bool(station.pedal.read().faults), 1.0)
    wait_for(lambda: all(s.last_command.kp == 0.0 and s.last_command.kd == 0.0 for s in sims), 1.0)
    assert any("feedback lost" in f for f in station.pedal.read().faults)
    sims[0].go_silent(False)
    wait_for(lambda: sims[0].last_command.kp > 19.0, 3.0)  # back, after the gain ramp


def test_close_is_safe_and_idempotent() -> None:
    dev = build_station_devices(StationRigConfig(), simulated=True)
    dev.pedal.connect()
    dev.leaders.connect()
    sims = _pedal_sims(dev)
    arms = [f for f in dev.firmware if isinstance(f, SimPiperFirmware)]
    dev.close()
    assert not any(s.enabled for s in sims)
    assert not any(any(a.snapshot().enabled) for a in arms)
    dev.close()


def test_hardware_path_opens_the_configured_buses_and_fails_clearly() -> None:
    virt = CanBusConfig(interface="virtual", channel="test-station-empty")
    rig = StationRigConfig(
        pedal_bus=virt,
        left_leader=PiperArmConfig(bus=CanBusConfig(interface="virtual", channel="test-station-l")),
        right_leader=PiperArmConfig(bus=CanBusConfig(interface="virtual", channel="test-station-r")),
    )
    with pytest.raises(BusError, match="known: gs_usb, pcan, slcan, socketcan, virtual"):
        build_station_devices(
            dataclasses.replace(rig, pedal_bus=CanBusConfig(interface="no-such-can")), simulated=False
        )
    if not Path("/sys/class/net/can_left_leader").exists():  # absent on a machine without the rig
        with pytest.raises(BusError, match="Fix: "):
            build_station_devices(StationRigConfig(), simulated=False)
    dev = build_station_devices(rig, simulated=False)
    try:
        assert all(isinstance(ep, CanEndpoint) for ep in dev.endpoints) and len(dev.endpoints) == 3
        with pytest.raises(DeviceTimeoutError, match="0x4AF"):
            dev.leaders.left.connect(0.2)  # type: ignore[attr-defined]
    finally:
        dev.close()


def test_rig_settings_reach_the_leader_drivers_and_the_pedal_motors() -> None:
    from tripilot.shared.errors import SafetyError

    base = StationRigConfig()
    trusting = dataclasses.replace(
        base.left_leader, firmware_override="S-V1.8-8", trust_unconfirmed_mit=True, enable_all_code=255
    )
    dev = build_station_devices(dataclasses.replace(base, left_leader=trusting), simulated=True)
    try:
        dev.pedal.connect()
        dev.leaders.connect()  # a leader runs MIT: refused on S-V1.8-8 unless the rig trusts it
        arms = [f for f in dev.firmware if isinstance(f, SimPiperFirmware)]
        assert [a.snapshot().last_enable_motor_num for a in arms] == [255, 7]
        # The driver wrote the rig's CAN timeout (relaxed to the simulated deadline) into register 9 at connect.
        assert [m.timeout_s for m in _pedal_sims(dev)] == [pytest.approx(0.3)] * 3
    finally:
        dev.close()
    refusing = dataclasses.replace(base.left_leader, firmware_override="S-V1.8-8")
    dev = build_station_devices(dataclasses.replace(base, left_leader=refusing), simulated=True)
    try:
        with pytest.raises(SafetyError, match=r"station\.left_leader\.trust_unconfirmed_mit = true"):
            dev.leaders.connect()
    finally:
        dev.close()


def test_leaders_resting_at_home_on_their_stops_report_no_faults() -> None:
    """The example rig's leaders, pulled to the folded home pose (J2 and J3 on their stops) and then let go, under
    the station's own leader law with no robot (gravity compensation only): no fault at any time. A fault here
    makes the station send teleop = False and the robot hold."""
    from importlib import resources

    from tripilot.shared.config import load
    from tripilot.shared.dynamics import ArmModel
    from tripilot.shared.feedback.reflection import ForceReflection
    from tripilot.shared.hardware.rig import EXAMPLE_RIG_RESOURCE, RigConfig

    example = resources.files("tripilot.shared.hardware").joinpath(EXAMPLE_RIG_RESOURCE)
    with resources.as_file(example) as path:
        rig = load(RigConfig, str(path))
    dev = build_station_devices(rig.station, simulated=True)
    try:
        dev.pedal.connect()
        dev.leaders.connect()
        assert dev.operator is not None
        arms = (dev.leaders.left, dev.leaders.right)  # type: ignore[attr-defined]
        reflection = [ForceReflection(ArmModel(), firmware=a.firmware) for a in arms]
        sims = [f for f in dev.firmware if isinstance(f, SimPiperFirmware)]
        home = np.zeros(12)
        seen: dict[str, str] = {}

        def run(duration_s: float, hand: np.ndarray | None, phase: str | None) -> None:
            t_end = time.monotonic() + duration_s
            dev.operator.set_operator_target(np.zeros(3), hand, None)  # type: ignore[union-attr]
            while time.monotonic() < t_end:
                s = dev.leaders.read()
                for f in s.faults:
                    # What this test is about; a loaded host may add a transient "silent".
                    if phase is not None and "limit" in f:
                        seen.setdefault(f, phase)
                now = time.monotonic()
                outs = [r.step(s.q_rad[6 * i : 6 * i + 6], None, None, now) for i, r in enumerate(reflection)]
                cat = np.concatenate
                dev.leaders.write(
                    LeaderCommand(
                        cat([o.q_target_rad for o in outs]),
                        np.zeros(12),
                        cat([o.kp for o in outs]),
                        cat([o.kd for o in outs]),
                        cat([o.tau_ff_nm for o in outs]),
                    )
                )
                time.sleep(0.005)

        # Limp from their start pose until the hand takes them, the leaders sag (J5 may pass its soft limit
        # on the way, a true report); what this test is about starts once they are home.
        run(1.5, home, None)
        run(0.5, home, "held at home")
        # The hand really put both leaders on their home stops (J2 at its lower, J3 at its upper limit).
        for sim in sims:
            q = sim.snapshot().q_rad
            assert abs(q[1]) < 0.02 and abs(q[2]) < 0.02, q
        run(1.5, None, "let go at home")
        assert seen == {}, seen
    finally:
        dev.close()
