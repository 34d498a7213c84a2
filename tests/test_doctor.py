"""`tripilot doctor`: what it says about a healthy simulated rig, about every injected fault, and about CAN
interfaces as `ip -details link show` reports them."""

from __future__ import annotations

import argparse
import dataclasses
import json
from collections.abc import Sequence

import pytest

from tripilot.services import doctor
from tripilot.services.doctor import Check, check_cameras, check_can_interface, diagnose, parse_ip_link
from tripilot.shared.errors import ConfigError
from tripilot.shared.hardware.rig import CameraConfig, CanBusConfig, RigConfig

FAST = {"listen_s": 0.15, "timeout_s": 0.6}

UP = """3: can0: <NOARP,UP,LOWER_UP,ECHO> mtu 16 qdisc pfifo_fast state UP mode DEFAULT group default qlen 10
    link/can  promiscuity 0 minmtu 0 maxmtu 0
    can state ERROR-ACTIVE (berr-counter tx 0 rx 0) restart-ms 100
          bitrate 1000000 sample-point 0.750
          tq 50 prop-seg 7 phase-seg1 7 phase-seg2 5 sjw 1
          gs_usb: tseg1 1..16 tseg2 1..8 sjw 1..4 brp 1..1024 brp-inc 1
          clock 48000000 numtxqueues 1 numrxqueues 1 gso_max_size 65536 gso_max_segs 65535
"""
DOWN = """3: can0: <NOARP,ECHO> mtu 16 qdisc pfifo_fast state DOWN mode DEFAULT group default qlen 10
    link/can  promiscuity 0 minmtu 0 maxmtu 0
    can state STOPPED restart-ms 0
"""
BUS_OFF = UP.replace("ERROR-ACTIVE", "BUS-OFF")
SLOW = UP.replace("bitrate 1000000", "bitrate 500000")
ETH = "2: eth0: <BROADCAST,MULTICAST,UP,LOWER_UP> mtu 1500 state UP\n    link/ether 00:11:22:33:44:55\n"


def fake_ip(rc: int, out: str = "", err: str = "") -> doctor.Runner:
    def run(argv: Sequence[str]) -> tuple[int, str, str]:
        assert list(argv[:4]) == ["ip", "-details", "link", "show"]
        return rc, out, err

    return run


def by_name(checks: list[Check], part: str) -> list[Check]:
    return [c for c in checks if part in c.name]


def test_parse_ip_link() -> None:
    up = parse_ip_link(UP)
    assert (up.is_can, up.up, up.state, up.can_state, up.bitrate) == (True, True, "UP", "ERROR-ACTIVE", 1_000_000)
    down = parse_ip_link(DOWN)
    assert (down.up, down.state, down.can_state, down.bitrate) == (False, "DOWN", "STOPPED", None)
    assert not parse_ip_link(ETH).is_can


BUS = CanBusConfig(interface="socketcan", channel="can0", bitrate=1_000_000)


def test_interface_missing_names_the_ip_link_fix() -> None:
    c = check_can_interface("robot.left_follower", BUS, fake_ip(1, err='Device "can0" does not exist.'))
    assert c.status == "FAIL" and "no interface can0" in c.detail
    assert "sudo ip link set can0 up type can bitrate 1000000" in c.fix and "udev" in c.fix


def test_interface_down_wrong_bitrate_and_bus_off() -> None:
    down = check_can_interface("x", BUS, fake_ip(0, DOWN))
    assert down.status == "FAIL" and "down" in down.detail
    assert down.fix == "sudo ip link set can0 up type can bitrate 1000000 restart-ms 100"
    slow = check_can_interface("x", BUS, fake_ip(0, SLOW))
    assert slow.status == "FAIL" and "500000" in slow.detail and "1000000" in slow.fix
    assert slow.fix.startswith("sudo ip link set can0 down")
    off = check_can_interface("x", BUS, fake_ip(0, BUS_OFF))
    assert off.status == "FAIL" and "bus-off" in off.detail and "restart" in off.fix
    eth = check_can_interface("x", BUS, fake_ip(0, ETH))
    assert eth.status == "FAIL" and "not a CAN interface" in eth.detail
    assert check_can_interface("x", BUS, fake_ip(0, UP)).status == "OK"
    assert check_can_interface("x", BUS, fake_ip(127)).status == "WARN"


def test_real_rig_without_hardware_fails_at_the_interface() -> None:
    checks = diagnose(RigConfig(), station=False, runner=fake_ip(1, err="does not exist"), **FAST)
    can_checks = by_name(checks, "CAN interface")
    assert {c.name for c in can_checks} == {
        "robot.left_follower CAN interface",
        "robot.right_follower CAN interface",
        "robot.base CAN interface",
    }
    assert all(c.status == "FAIL" for c in can_checks)
    base = next(c for c in can_checks if c.name.startswith("robot.base"))
    assert "bitrate 500000" in base.fix  # the Ranger's rate, from the rig
    lidar = by_name(checks, "robot.lidar")
    assert lidar[0].status == "FAIL" and "does not exist" in lidar[0].detail and "udev" in lidar[0].fix


def test_cameras_without_pyrealsense2() -> None:
    req = check_cameras("robot.cameras", (CameraConfig(name="head", serial="123"),), simulated=False)
    assert req[0].status == "FAIL" and "pyrealsense2" in req[0].detail and "realsense" in req[0].fix
    opt = check_cameras("robot.cameras", (CameraConfig(name="head", required=False),), simulated=False)
    assert opt[0].status == "WARN"
    assert check_cameras("robot.cameras", (), simulated=False)[0].status == "OK"


def test_healthy_simulated_rig_passes() -> None:
    checks = diagnose(RigConfig(), simulated=True, **FAST)
    bad = [c.line() for c in checks if c.status == "FAIL"]
    assert bad == []
    names = {c.name for c in checks}
    for part in (
        "robot.left_follower PiPER firmware",
        "robot.base Ranger",
        "robot.lidar C1 health",
        "station.pedal motor 0x03 registers",
        "station.pedal motor 0x03 CAN timeout",
        "station.right_leader PiPER feedback",
    ):
        assert part in names
    assert [c.status for c in checks if c.status == "WARN"] == ["WARN"]  # only: cameras are not simulated


def test_injected_faults_are_named() -> None:
    checks = diagnose(
        RigConfig(),
        simulated=True,
        **FAST,
        inject=[
            "lidar:health-error",
            "left_follower:silent",
            "base:base-error",
            "pedal1:motor-error",
            "right_follower:bus-off",
            "right_leader:firmware=S-V1.8-8",
            "left_leader:unplugged",
        ],
    )
    fails = {c.name: c for c in checks if c.status == "FAIL"}
    assert "code 0x8001" in fails["robot.lidar C1 health"].detail
    assert "no frames" in fails["robot.left_follower bus traffic"].detail
    assert "motor 1 communication error" in fails["robot.base Ranger"].detail
    assert "0xB" in fails["station.pedal motor 0x02"].detail
    assert "bus-off" in fails["robot.right_follower CAN interface"].detail
    assert "S-V1.8-8" in fails["station.right_leader PiPER MIT"].detail
    assert (
        "station.right_leader.trust_unconfirmed_mit = true in the rig file"
        in fails["station.right_leader PiPER MIT"].fix
    )
    assert "unplugged" in fails["station.left_leader CAN interface"].detail
    assert len(fails) == 7
    assert by_name(checks, "station.pedal motor 0x01")[0].status == "OK"  # the other motors are fine


def test_trusted_unconfirmed_mit_is_a_warning_not_a_failure() -> None:
    rig = RigConfig()
    leader = dataclasses.replace(rig.station.right_leader, trust_unconfirmed_mit=True)
    rig = dataclasses.replace(rig, station=dataclasses.replace(rig.station, right_leader=leader))
    checks = diagnose(rig, simulated=True, robot=False, inject=["right_leader:firmware=S-V1.8-8"], **FAST)
    mit = next(c for c in checks if c.name == "station.right_leader PiPER MIT")
    assert mit.status == "WARN" and "trust_unconfirmed_mit = true" in mit.detail


def test_firmware_mismatch_and_register_mismatch(monkeypatch: pytest.MonkeyPatch) -> None:
    rig = RigConfig()
    rig = dataclasses.replace(
        rig,
        robot=dataclasses.replace(
            rig.robot, left_follower=dataclasses.replace(rig.robot.left_follower, firmware_override="S-V1.8-2")
        ),
    )
    with doctor.simulated_rig(rig, station=True, firmware={"left_follower": "S-V1.8-5"}) as sim:
        checked = sim.rig
        # The config says TMAX 20 but the motor's register holds 10: the MIT torque field would be scaled wrong.
        motors = list(checked.station.pedal_motors)
        motors[2] = dataclasses.replace(motors[2], t_max=20.0)
        checked = dataclasses.replace(checked, station=dataclasses.replace(checked.station, pedal_motors=tuple(motors)))
        doc = doctor.Doctor(checked, simulated=True, listen_s=0.15, timeout_s=0.6)
        checks = doc.check_robot() + doc.check_station()
    fw = next(c for c in checks if c.name == "robot.left_follower PiPER firmware")
    assert fw.status == "FAIL" and "S-V1.8-5" in fw.detail and "S-V1.8-2" in fw.detail
    assert 'firmware_override = "S-V1.8-5"' in fw.fix
    reg = next(c for c in checks if c.name == "station.pedal motor 0x03 registers")
    assert reg.status == "FAIL" and "t_max 20.0" in reg.detail and "says 10" in reg.detail


def test_lidar_unplugged_and_health_warning() -> None:
    checks = diagnose(RigConfig(), simulated=True, station=False, inject=["lidar:lidar-unplugged"], **FAST)
    port = next(c for c in checks if c.name == "robot.lidar C1 port")
    assert port.status == "FAIL" and "does not exist" in port.detail and "udev" in port.fix
    checks = diagnose(RigConfig(), simulated=True, station=False, inject=["lidar:health-warning"], **FAST)
    health = next(c for c in checks if c.name == "robot.lidar C1 health")
    assert health.status == "WARN"


def test_bad_injections_are_config_errors() -> None:
    with pytest.raises(ConfigError, match="unknown fault"):
        diagnose(RigConfig(), simulated=True, inject=["lidar:melted"], **FAST)
    with pytest.raises(ConfigError, match="needs --simulated"):
        diagnose(RigConfig(), inject=["lidar:health-error"], **FAST)


def _args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    doctor.add_arguments(parser)
    return parser.parse_args(list(argv))


def test_cli_exit_codes_and_json(tmp_path, capsys: pytest.CaptureFixture[str]) -> None:
    missing = str(tmp_path / "none.toml")
    assert doctor.run(_args("--rig", missing, "--simulated", "--robot", "--listen", "0.15", "--timeout", "0.6")) == 0
    text = capsys.readouterr().out
    assert "OK    robot.base Ranger" in text and "0 FAIL" in text
    code = doctor.run(
        _args("--rig", missing, "--simulated", "--robot", "--json", "--listen", "0.15", "--inject", "base:silent")
    )
    report = json.loads(capsys.readouterr().out)
    assert code == 1 and report["ok"] is False and report["fail"] >= 1
    failing = [c for c in report["checks"] if c["status"] == "FAIL"]
    assert failing[0]["name"] == "robot.base bus traffic" and failing[0]["fix"]
    with pytest.raises(ConfigError, match=r"does not exist: write the example with `tripilot doctor --example-rig"):
        doctor.run(_args("--rig", missing))


def test_example_rig_is_printed_from_the_package(tmp_path, capsys: pytest.CaptureFixture[str]) -> None:
    from tripilot.shared.config import load

    assert doctor.run(_args("--example-rig")) == 0
    out = capsys.readouterr().out
    f = tmp_path / "rig.toml"
    f.write_text(out)
    rig = load(RigConfig, f)  # what a user outside the repository gets is a valid rig
    assert rig.robot.base.bus.bitrate == 500_000 and "tripilot doctor --example-rig" in out


def test_pedal_registers_ctrl_mode_and_can_timeout() -> None:
    rig = RigConfig()
    with doctor.simulated_rig(rig, robot=False) as sim:
        sim.pedal_motors[0].registers[10] = 2  # POS_VEL
        sim.pedal_motors[1].registers[9] = 0  # timeout off in flash: the driver sets it at connect
        checks = doctor.Doctor(sim.rig, simulated=True, listen_s=0.15, timeout_s=0.6).check_station()
    by = {c.name: c for c in checks}
    reg = by["station.pedal motor 0x01 registers"]
    assert reg.status == "FAIL" and "CTRL_MODE (register 10) is 2 (POS_VEL), not 1 (MIT)" in reg.detail
    tmo = by["station.pedal motor 0x02 CAN timeout"]
    assert tmo.status == "WARN" and "holds 0 (off)" in tmo.detail and "never times out" in tmo.detail
    assert "save it to flash" in tmo.fix
    ok = by["station.pedal motor 0x03 CAN timeout"]
    assert ok.status == "OK" and "2000 x 50 us (100 ms)" in ok.detail


def test_cli_reads_the_example_rig_file(tmp_path, capsys) -> None:
    from tripilot.shared.hardware.rig import example_rig_text

    rig = tmp_path / "rig.toml"  # the copy a user writes with --example-rig
    rig.write_text(example_rig_text())
    assert doctor.run(_args("--rig", str(rig), "--simulated", "--station", "--listen", "0.15", "--timeout", "0.6")) == 0
    assert capsys.readouterr().out.startswith(f"tripilot doctor: {rig} (simulated firmware)")
    # No --rig: the example shipped in the package.
    assert doctor.run(_args("--simulated", "--station", "--listen", "0.15", "--timeout", "0.6")) == 0
    assert "example rig (rig_example.toml, shipped in the package)" in capsys.readouterr().out
