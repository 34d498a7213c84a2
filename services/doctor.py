"""Check a rig config against this machine and name what is missing or wrong, with the fix for each.

    tripilot doctor --rig rig.toml                    # everything the file names
    tripilot doctor --rig rig.toml --robot            # only the robot's devices
    tripilot doctor --rig rig.toml --station          # only the operator station's
    tripilot doctor --simulated                       # the same checks against simulated firmware
    tripilot doctor --simulated --inject lidar:health-error --inject left_follower:silent
    tripilot doctor --example-rig > rig.toml          # the example rig shipped in the package, to edit

One line per check: OK, WARN or FAIL, what was found, and for a problem the fix.
The exit code is 0 only if nothing FAILs; ``--json`` prints the checks as JSON.

What is checked, per device in the rig file:

* CAN interfaces (SocketCAN): present, up, at the configured bitrate, not bus-off
  (``ip -details link show <if>``), with the ``ip link`` command that fixes it;
  then frames on the bus within ``--listen`` seconds;
* PiPER arms: the firmware read (0x4AF) answers, the version matches
  ``firmware_override`` if one is set, MIT is supported on it when ``mode = "mit"``,
  joint feedback flows, and the arm is not in the firmware's teach-input mode;
* DM-J4310 pedal motors: each answers a refresh (0x7FF 0xCC) on its feedback id,
  reports no error, its CTRL_MODE register is MIT, its PMAX/VMAX/TMAX registers
  match the config, and its CAN timeout (register 9) against ``can_timeout_s``
  (the driver writes it at connect; a different stored value is a warning);
* the Ranger base: system state (0x211) arrives; vehicle state, control mode,
  battery and error codes;
* the C1 lidar: the serial port exists and is accessible (udev rule hint),
  GET_INFO names a C-series lidar, GET_HEALTH is not an error;
* RealSense: pyrealsense2 is importable and each configured serial is connected;
* the camera calibration (``--calibration FILE``, what the robot's ``calibration_file`` names):
  present, solved for this robot description, not older than 90 days, covering every camera.

``--simulated`` starts the simulated firmware (virtual CAN channels, a pty) and
runs the same checks against it; ``--inject DEVICE:FAULT`` breaks a simulated
device first, to see what the doctor says about it (see :data:`INJECTIONS`).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import itertools
import json
import logging
import os
import re
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import can

from tripilot.shared.config import load
from tripilot.shared.errors import BusError, CalibrationError, ConfigError, DeviceError
from tripilot.shared.hardware import canbus
from tripilot.shared.hardware.damiao import protocol as dmp
from tripilot.shared.hardware.damiao.sim import SimDamiaoBus, SimDamiaoMotor
from tripilot.shared.hardware.piper import SimPiperFirmware, profile_for
from tripilot.shared.hardware.piper import protocol as pp
from tripilot.shared.hardware.ranger import protocol as rp
from tripilot.shared.hardware.ranger.sim import SimRanger, SimRangerConfig
from tripilot.shared.hardware.realsense import connected_serials, import_pyrealsense2, match_cameras
from tripilot.shared.hardware.rig import (
    C1_BAUDRATE,
    EXAMPLE_RIG_RESOURCE,
    CanBusConfig,
    DamiaoMotorConfig,
    PiperArmConfig,
    RigConfig,
    example_rig_text,
    load_example_rig,
)
from tripilot.shared.hardware.rplidar import SimC1, SimC1Config
from tripilot.shared.hardware.rplidar.driver import C1Lidar

log = logging.getLogger(__name__)

Status = Literal["OK", "WARN", "FAIL"]
Runner = Callable[[Sequence[str]], tuple[int, str, str]]


@dataclass(frozen=True)
class Check:
    """One check's verdict: what was looked at, what was found, and how to fix it."""

    name: str
    status: Status
    detail: str
    fix: str = ""

    def line(self) -> str:
        text = f"{self.status:<4}  {self.name}: {self.detail}"
        return f"{text} -> fix: {self.fix}" if self.fix and self.status != "OK" else text


def run_command(argv: Sequence[str]) -> tuple[int, str, str]:
    """Run a command; (return code, stdout, stderr); 127 if it is not installed."""
    try:
        out = subprocess.run(list(argv), capture_output=True, text=True, timeout=5.0, check=False)
    except FileNotFoundError:
        return 127, "", f"{argv[0]}: not found"
    except subprocess.TimeoutExpired:
        return 124, "", f"{argv[0]}: timed out"
    return out.returncode, out.stdout, out.stderr


# --------------------------------------------------------------------------- ip link


@dataclass(frozen=True)
class LinkInfo:
    """What ``ip -details link show <if>`` says about a CAN interface."""

    is_can: bool
    up: bool
    state: str
    can_state: str
    bitrate: int | None


def parse_ip_link(text: str) -> LinkInfo:
    first = text.splitlines()[0] if text else ""
    flags = re.search(r"<([^>]*)>", first)
    up_flag = flags is not None and "UP" in flags.group(1).split(",")
    state = re.search(r"\bstate (\S+)", first)
    can_state = re.search(r"can state (\S+)", text)
    bitrate = re.search(r"\bbitrate (\d+)", text)
    return LinkInfo(
        is_can="link/can" in text,
        up=up_flag,
        state=state.group(1) if state else "",
        can_state=can_state.group(1) if can_state else "",
        bitrate=int(bitrate.group(1)) if bitrate else None,
    )


def _up_cmd(ch: str, bitrate: int) -> str:
    return f"sudo ip link set {ch} up type can bitrate {bitrate} restart-ms 100"


def check_can_interface(label: str, bus: CanBusConfig, runner: Runner = run_command) -> Check:
    """Is the interface there, up, at the right bitrate and not bus-off?"""
    name = f"{label} CAN interface"
    ch, rate = bus.channel, bus.bitrate
    if bus.interface == "virtual":
        inj = canbus.fault_injector(ch)
        if inj.is_unplugged:
            return Check(name, "FAIL", f"virtual {ch} (simulated) is unplugged", "replug the simulated adapter")
        if inj.is_bus_off:
            return Check(
                name,
                "FAIL",
                f"virtual {ch} (simulated) is bus-off",
                "check wiring, terminators and bitrate; restart the controller (restart-ms 100)",
            )
        return Check(name, "OK", f"virtual {ch} (simulated; bitrate not applicable)")
    if bus.interface != "socketcan":
        try:
            b = canbus.open_bus(bus.interface, ch, rate)
        except BusError as exc:
            return Check(name, "FAIL", str(exc), f"check the {bus.interface} adapter on {ch}")
        b.shutdown()
        return Check(name, "OK", f"{bus.interface} {ch} opened at {rate} bit/s")
    rc, out, err = runner(["ip", "-details", "link", "show", ch])
    if rc == 127:
        return Check(name, "WARN", "cannot run `ip` to inspect the interface", "install iproute2")
    if rc != 0:
        return Check(
            name,
            "FAIL",
            f"no interface {ch} ({(err or out).strip()})",
            f"plug the USB-CAN adapter in, check `ip -br link` and the udev rule that names it "
            f"(docs/hardware.md), then `{_up_cmd(ch, rate)}`",
        )
    info = parse_ip_link(out)
    if not info.is_can:
        return Check(
            name,
            "FAIL",
            f"{ch} exists but is not a CAN interface",
            "robot/station rig: point bus.channel at the CAN adapter (see `ip -br link`)",
        )
    if not info.up:
        return Check(name, "FAIL", f"{ch} is down (state {info.state or '?'})", _up_cmd(ch, rate))
    if info.bitrate is not None and info.bitrate != rate:
        return Check(
            name,
            "FAIL",
            f"{ch} runs at {info.bitrate} bit/s, the rig needs {rate}",
            f"sudo ip link set {ch} down && {_up_cmd(ch, rate)}",
        )
    if info.can_state == "BUS-OFF":
        return Check(
            name,
            "FAIL",
            f"{ch} is bus-off",
            f"check wiring, the 120 ohm terminators and the bitrate; `sudo ip link set {ch} type can restart` "
            "(or bring it up with restart-ms 100 for automatic recovery)",
        )
    if info.can_state in ("ERROR-PASSIVE", "ERROR-WARNING"):
        return Check(
            name,
            "WARN",
            f"{ch} is {info.can_state}: many bus errors",
            "check the 120 ohm termination at both ends and the cable",
        )
    return Check(name, "OK", f"{ch} up at {info.bitrate or rate} bit/s, {info.can_state or 'state unknown'}")


# --------------------------------------------------------------------------- bus probes


def _open(bus: CanBusConfig) -> can.BusABC:
    opened: can.BusABC = canbus.open_bus(bus.interface, bus.channel, bus.bitrate)
    return opened


def _collect(
    bus: can.BusABC,
    seconds: float,
    stop: Callable[[list[can.Message]], bool] | None = None,
) -> list[can.Message]:
    out: list[can.Message] = []
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        msg = bus.recv(timeout=min(0.02, max(0.0, t_end - time.monotonic())))
        if msg is not None:
            out.append(msg)
            if stop is not None and stop(out):
                break
    return out


def _no_frames_fix(bus: CanBusConfig, what: str) -> str:
    return (
        f"power the {what} on and check its CAN cable to {bus.channel}, that both bus ends have a 120 ohm "
        f"terminator, and that the interface runs at {bus.bitrate} bit/s"
    )


def check_traffic(label: str, bus: can.BusABC, cfg: CanBusConfig, seconds: float, what: str) -> Check:
    frames = _collect(bus, seconds, stop=lambda fs: sum(not f.is_error_frame for f in fs) >= 20)
    errors = [f for f in frames if f.is_error_frame]
    data = [f for f in frames if not f.is_error_frame]
    name = f"{label} bus traffic"
    if any(f.arbitration_id & canbus.CAN_ERR_BUSOFF for f in errors):
        return Check(name, "FAIL", f"bus-off on {cfg.channel}", _no_frames_fix(cfg, what))
    if not data:
        extra = f" ({len(errors)} error frames: {canbus.describe_error_frame(errors[-1])})" if errors else ""
        return Check(
            name, "FAIL", f"no frames on {cfg.channel} within {seconds:.1f} s{extra}", _no_frames_fix(cfg, what)
        )
    if errors:
        return Check(
            name,
            "WARN",
            f"{len(data)} frames but {len(errors)} error frames ({canbus.describe_error_frame(errors[-1])})",
            "check termination and cabling",
        )
    ids = sorted({f.arbitration_id for f in data})
    return Check(
        name,
        "OK",
        f"{len(data)} frames, ids {', '.join(f'0x{i:03x}' for i in ids[:8])}" + (" ..." if len(ids) > 8 else ""),
    )


def check_piper(label: str, bus: can.BusABC, cfg: PiperArmConfig, timeout_s: float, *, follower: bool) -> list[Check]:
    """Firmware read, override match, MIT support, joint feedback, teach-input mode."""
    ids = pp.PiperIds(cfg.id_offset)
    reply = pp.FirmwareReply()
    joint_ids = set(ids.joint_feedback)
    seen_joint = False
    status: pp.ArmStatus | None = None
    t_end = time.monotonic() + timeout_s
    next_req = 0.0
    last_fw = 0.0
    version: str | None = None
    while time.monotonic() < t_end:
        now = time.monotonic()
        if now >= next_req:
            with contextlib.suppress(can.CanError):
                bus.send(
                    can.Message(
                        arbitration_id=pp.FIRMWARE_READ, data=pp.encode_firmware_request(), is_extended_id=False
                    )
                )
            next_req = now + 0.2
        msg = bus.recv(timeout=0.01)
        if msg is not None and not msg.is_error_frame:
            if msg.arbitration_id == pp.FIRMWARE_READ:
                reply.feed(msg.data)
                last_fw = time.monotonic()
            elif msg.arbitration_id in joint_ids:
                seen_joint = True
            elif msg.arbitration_id == ids.arm_status:
                with contextlib.suppress(DeviceError):
                    status = pp.decode_arm_status(msg.data)
        version = reply.version(final=last_fw > 0 and time.monotonic() - last_fw > 0.03)
        if version is not None and seen_joint and status is not None:
            break
    out: list[Check] = []
    name = f"{label} PiPER"
    if version is None:
        out.append(
            Check(
                f"{name} firmware",
                "FAIL",
                f"no answer to the firmware read (0x4AF) within {timeout_s:.1f} s",
                "power the arm on (its switch and the 24 V supply), check its CAN cable, and that this "
                f"interface reaches that arm (id_offset {cfg.id_offset})",
            )
        )
    elif cfg.firmware_override and cfg.firmware_override != version:
        out.append(
            Check(
                f"{name} firmware",
                "FAIL",
                f"arm reports {version} but firmware_override is {cfg.firmware_override} (MIT torque "
                "scaling would be wrong)",
                f'set {label}.firmware_override = "{version}" (or "")',
            )
        )
    else:
        prof = profile_for(version)
        out.append(Check(f"{name} firmware", "OK", f"{version} ({prof.name})"))
        if (cfg.mode == "mit" or not follower) and not prof.trusted:
            trust = f"{label}.trust_unconfirmed_mit = true"
            if cfg.trust_unconfirmed_mit:
                out.append(
                    Check(
                        f"{name} MIT",
                        "WARN",
                        f"MIT on {version} uses the unconfirmed frame layout ({trust} in the rig file)",
                        "watch the first motions closely; prefer S-V1.8-7 or older firmware",
                    )
                )
            else:
                fix = (
                    f'set {label}.mode = "position" in the rig file, or accept the documented guess with {trust}'
                    if follower
                    else "a leader runs in MIT mode: flash S-V1.8-7 or older, or accept the documented guess with "
                    f"{trust} in the rig file"
                )
                out.append(Check(f"{name} MIT", "FAIL", f"MIT on {version} is not trusted: {prof.reason}", fix))
    if not seen_joint:
        out.append(
            Check(
                f"{name} feedback",
                "FAIL",
                f"no joint feedback (0x2A5-0x2A7{' + offset' if cfg.id_offset else ''})",
                "the arm is off or silent: power-cycle it; check id_offset against its 0x470 setting",
            )
        )
    elif status is not None and status.ctrl_mode == pp.CTRL_MODE_LINKAGE_TEACH:
        out.append(
            Check(
                f"{name} feedback",
                "FAIL",
                "arm is in the firmware's teach-input (leader) mode (0x2A1 0x06) and ignores commands",
                "send 0x470 0xFC (PiperArm.configure_linkage()) and power-cycle the arm",
            )
        )
    else:
        mode = status.ctrl_mode_name if status is not None else "no 0x2A1 yet"
        out.append(
            Check(
                f"{name} feedback",
                "OK",
                f"joint feedback flowing; control mode {mode}" + ("" if follower else " (leader)"),
            )
        )
    return out


def check_damiao(label: str, bus: can.BusABC, m: DamiaoMotorConfig, timeout_s: float) -> list[Check]:
    """Refresh, error code, CTRL_MODE (10), PMAX/VMAX/TMAX (21-23) and the CAN timeout (9) against the config."""
    name = f"{label} motor 0x{m.motor_id:02x}"
    limits = dmp.MotorLimits(m.p_max, m.v_max, m.t_max)

    def ask(data: bytes, want: Callable[[can.Message], bool]) -> can.Message | None:
        for _ in range(3):
            with contextlib.suppress(can.CanError):
                bus.send(can.Message(arbitration_id=dmp.REGISTER_ID, data=data, is_extended_id=False))
            got = _collect(bus, timeout_s / 3, stop=lambda fs: any(want(f) for f in fs))
            for f in got:
                if want(f):
                    return f
        return None

    fb_msg = ask(
        dmp.refresh_request(m.motor_id),
        lambda f: f.arbitration_id == m.feedback_id and not dmp.looks_like_register_reply(f.data, m.motor_id),
    )
    if fb_msg is None:
        return [
            Check(
                name,
                "FAIL",
                f"no reply to a refresh (0x7FF 0xCC) on feedback id 0x{m.feedback_id:02x}",
                "power the pedal (24 V), check its CAN cable; check motor_id/feedback_id against the motor's "
                "ESC_ID/MST_ID registers (Damiao's debugging tool)",
            )
        ]
    try:
        fb = dmp.decode_feedback(fb_msg.data, limits)
    except DeviceError as exc:
        return [Check(name, "FAIL", f"malformed feedback ({exc})", "check the bus wiring")]
    out: list[Check] = []
    if dmp.is_fault(fb.err_code):
        out.append(
            Check(
                name,
                "FAIL",
                f"reports error 0x{fb.err_code:X}: {fb.message}",
                "clear it (0xFB frame, DamiaoMotor.clear_error()) once the cause is gone",
            )
        )
    else:
        out.append(Check(name, "OK", f"answers ({fb.message}), {fb.t_mos_c} C MOS, {fb.t_rotor_c} C rotor"))

    def read(rid: int) -> float | int | None:
        msg = ask(dmp.read_register_request(m.motor_id, rid), functools.partial(_is_register_reply, m, rid))
        return None if msg is None else dmp.decode_register(msg.data).value

    wrong: list[str] = []
    mode = read(dmp.REG_CTRL_MODE)
    if mode is None:
        out.append(Check(f"{name} registers", "WARN", "register 10 did not answer", "retry; check the motor"))
        return out
    if int(mode) != dmp.CTRL_MODE_MIT:
        wrong.append(f"CTRL_MODE (register 10) is {mode} ({dmp.CTRL_MODES.get(int(mode), 'unknown')}), not 1 (MIT)")
    for rid, want_v, what in (
        (dmp.REG_PMAX, m.p_max, "p_max"),
        (dmp.REG_VMAX, m.v_max, "v_max"),
        (dmp.REG_TMAX, m.t_max, "t_max"),
    ):
        value = read(rid)
        if value is None:
            out.append(Check(f"{name} registers", "WARN", f"register {rid} did not answer", "retry; check the motor"))
            return out
        if abs(float(value) - want_v) > 1e-3 * max(1.0, abs(want_v)):
            wrong.append(f"{what} {want_v} but the motor's register {rid} says {float(value):g}")
    if wrong:
        out.append(
            Check(
                f"{name} registers",
                "FAIL",
                "; ".join(wrong),
                "make the config match the motor (the MIT fields scale with PMAX/VMAX/TMAX) and set CTRL_MODE to "
                "MIT with Damiao's debugging tool",
            )
        )
    else:
        out.append(Check(f"{name} registers", "OK", f"MIT; PMAX/VMAX/TMAX = {m.p_max:g}/{m.v_max:g}/{m.t_max:g}"))
    out.append(_check_can_timeout(name, m, read(dmp.REG_TIMEOUT)))
    return out


def _check_can_timeout(name: str, m: DamiaoMotorConfig, units: float | int | None) -> Check:
    """Register 9 against ``can_timeout_s``: the driver writes it at connect, so a mismatch only warns."""
    check = f"{name} CAN timeout"
    want = m.can_timeout_units
    if units is None:
        return Check(check, "WARN", "register 9 (TIMEOUT) did not answer", "retry; check the motor firmware")
    got = int(units)
    stored = "off" if got == 0 else f"{got * dmp.TIMEOUT_UNIT_S * 1e3:g} ms"
    if got == want:
        return Check(check, "OK", f"register 9 = {got} x 50 us ({stored}), as can_timeout_s")
    return Check(
        check,
        "WARN",
        f"register 9 holds {got} ({stored}); the driver sets {want} ({m.can_timeout_s * 1e3:g} ms, can_timeout_s) "
        "at every connect, but until then the motor " + ("never times out" if got == 0 else "uses the stored value"),
        "nothing is needed for the driver; to have it from power-up, write register 9 and save it to flash with "
        "Damiao's debugging tool (motor disabled)",
    )


def _is_register_reply(m: DamiaoMotorConfig, rid: int, f: can.Message) -> bool:
    return f.arbitration_id == m.feedback_id and len(f.data) == 8 and f.data[2] == dmp.OP_READ and f.data[3] == rid


def check_ranger(label: str, bus: can.BusABC, timeout_s: float) -> Check:
    name = f"{label} Ranger"
    frames = _collect(bus, timeout_s, stop=lambda fs: any(f.arbitration_id == rp.RangerId.SYSTEM_STATE for f in fs))
    sys_frames = [f for f in frames if f.arbitration_id == rp.RangerId.SYSTEM_STATE and not f.is_error_frame]
    if not sys_frames:
        return Check(
            name,
            "FAIL",
            f"no system state (0x211) within {timeout_s:.1f} s",
            "power the base on, check the CAN cable on its CAN port and the 500 kbit/s bitrate",
        )
    try:
        st = rp.decode_system_state(sys_frames[-1].data)
    except DeviceError as exc:
        return Check(name, "FAIL", f"malformed 0x211 ({exc})", "check the bus wiring")
    mode = {0: "standby", 1: "CAN", 2: "UART", 3: "RC"}.get(st.control_mode, str(st.control_mode))
    summary = f"vehicle state {st.vehicle_state}, control {mode}, battery {st.battery_v:.1f} V"
    if st.vehicle_state == rp.VehicleState.ESTOP:
        return Check(name, "FAIL", f"{summary}: emergency stop pressed", "release the base's e-stop")
    if st.faulted:
        return Check(
            name,
            "FAIL",
            f"{summary}; errors: {', '.join(st.errors) or 'exception state'}",
            "fix the cause, then clear with 0x441 (RangerBase.clear_faults()) or power-cycle the base",
        )
    if st.control_mode == rp.ControlMode.RC:
        return Check(name, "WARN", f"{summary}: the RC transmitter has control", "switch the RC transmitter off")
    if st.errors:
        return Check(name, "WARN", f"{summary}; {', '.join(st.errors)}", "charge the battery / check the RC link")
    return Check(name, "OK", summary + ("" if mode == "CAN" else " (the driver enables CAN command mode)"))


def check_lidar(label: str, cfg: Any, *, simulated: bool) -> list[Check]:
    name = f"{label} C1"
    out: list[Check] = []
    port = cfg.port
    udev = f"install the udev rule that names it by USB serial (docs/hardware.md, 'udev rules'), or set {label}.port"
    if not os.path.exists(port):
        return [Check(f"{name} port", "FAIL", f"{port} does not exist", f"plug the lidar's USB adapter in; {udev}")]
    if not os.access(port, os.R_OK | os.W_OK):
        return [
            Check(
                f"{name} port",
                "FAIL",
                f"no read/write permission on {port}",
                'sudo usermod -aG dialout $USER (log in again), or MODE="0666" in the udev rule',
            )
        ]
    out.append(Check(f"{name} port", "OK", f"{port}" + (" (simulated pty)" if simulated else "")))
    if cfg.baudrate != C1_BAUDRATE:
        out.append(
            Check(
                f"{name} baud",
                "WARN",
                f"baudrate {cfg.baudrate}; the C1 talks at {C1_BAUDRATE}",
                f"set {label}.baudrate = {C1_BAUDRATE}",
            )
        )
    try:
        info, health = C1Lidar(cfg).probe()
    except DeviceError as exc:
        return [*out, Check(name, "FAIL", str(exc), "power-cycle the lidar; check the adapter's cable")]
    if not info.is_c_series:
        out.append(
            Check(
                f"{name} model",
                "WARN",
                f"{info.model_name} is not a C-series lidar",
                "this driver is written for the C1 (model 0x41)",
            )
        )
    else:
        out.append(
            Check(
                f"{name} model",
                "OK",
                f"{info.model_name}, firmware {info.firmware}, hardware {info.hardware}, serial {info.serial_hex}",
            )
        )
    if health.status == 2:
        out.append(
            Check(
                f"{name} health",
                "FAIL",
                f"error (code 0x{health.error_code:04x})",
                "power-cycle it (or RESET); if it persists the unit needs service",
            )
        )
    elif health.status == 1:
        out.append(
            Check(
                f"{name} health",
                "WARN",
                f"warning (code 0x{health.error_code:04x})",
                "watch it; power-cycle if scans look wrong",
            )
        )
    else:
        out.append(Check(f"{name} health", "OK", "OK"))
    return out


def check_cameras(label: str, cameras: Sequence[Any], *, simulated: bool) -> list[Check]:
    if not cameras:
        return [Check(f"{label} RealSense", "OK", "no cameras configured")]
    if simulated:
        return [
            Check(
                f"{label} RealSense",
                "WARN",
                "not simulated: pyrealsense2 and the serials are not checked",
                "run without --simulated on the robot",
            )
        ]
    required = [c.name for c in cameras if c.required]
    try:
        rs = import_pyrealsense2()
    except DeviceError:
        status: Status = "FAIL" if required else "WARN"
        need = f"cameras {', '.join(required)} need it" if required else "all cameras are optional"
        return [
            Check(
                f"{label} RealSense",
                status,
                f"pyrealsense2 is not installed; {need}",
                "pip install 'tripilot-ff[realsense]'",
            )
        ]
    try:
        serials = connected_serials(rs)
    except RuntimeError as exc:
        return [
            Check(
                f"{label} RealSense",
                "FAIL",
                f"librealsense cannot list devices ({exc})",
                "install the librealsense udev rules (99-realsense-libusb.rules) and replug",
            )
        ]
    out = [Check(f"{label} RealSense", "OK", f"pyrealsense2 found; connected: {', '.join(serials) or 'none'}")]
    match = match_cameras(cameras, serials)
    for cam in cameras:
        if cam.name in match.serials:
            out.append(Check(f"{label} camera {cam.name}", "OK", f"{cam.model.upper()} {match.serials[cam.name]}"))
        else:
            text = next((p for p in match.problems if p.startswith(f"camera {cam.name}:")), "not found")
            out.append(
                Check(
                    f"{label} camera {cam.name}",
                    "FAIL" if cam.required else "WARN",
                    text.split(": ", 1)[-1],
                    "plug it into a USB 3 port; check its serial in the rig file",
                )
            )
    return out


#: A calibration older than this is reported as stale (mounts shift: a bumped camera, a re-seated gripper).
CALIBRATION_MAX_AGE_DAYS = 90.0
RECALIBRATE_FIX = "recalibrate: stop the robot service, then `tripilot calibrate --hardware --rig RIG --out FILE`"


def check_calibration(
    path: str, camera_names: Sequence[str] = (), *, max_age_days: float = CALIBRATION_MAX_AGE_DAYS
) -> Check:
    """The camera calibration the robot would load: present, for this description, recent, covering the cameras."""
    from tripilot.shared.calibration.file import load as load_calibration

    name = "robot.calibration"
    if not path:
        return Check(
            name,
            "WARN",
            "no calibration file given (--calibration FILE): cameras publish the design mounts, overlays are guesses",
            RECALIBRATE_FIX + ", and start the robot with --set calibration_file=FILE",
        )
    try:
        cal = load_calibration(path)
    except ConfigError:
        return Check(name, "FAIL", f"calibration file {path} is missing", RECALIBRATE_FIX)
    except CalibrationError as exc:
        return Check(name, "FAIL", str(exc), RECALIBRATE_FIX)
    age = cal.age_days()
    missing = [c for c in camera_names if c not in cal.cameras]
    detail = (
        f"{path}: {', '.join(cal.cameras)}, {age:.0f} days old, rms {cal.quality.rms_mm:.2f} mm / "
        f"{cal.quality.rms_deg:.3f} deg ({cal.source})"
    )
    if age > max_age_days:
        return Check(name, "WARN", f"stale: {detail} (older than {max_age_days:g} days)", RECALIBRATE_FIX)
    if missing:
        return Check(name, "WARN", f"{detail}; not calibrated: {', '.join(missing)}", RECALIBRATE_FIX)
    if cal.source == "sim":
        return Check(name, "WARN", f"{detail}: solved in simulation, not on this rig", RECALIBRATE_FIX)
    return Check(name, "OK", detail)


# --------------------------------------------------------------------------- the doctor


def _piper_probe(label: str, cfg: PiperArmConfig, timeout_s: float, follower: bool, bus: can.BusABC) -> list[Check]:
    return check_piper(label, bus, cfg, timeout_s, follower=follower)


@dataclass
class Doctor:
    """Runs the checks for one rig config. ``runner`` runs ``ip`` (tests pass a fake)."""

    rig: RigConfig
    simulated: bool = False
    runner: Runner = run_command
    listen_s: float = 0.3
    timeout_s: float = 1.0

    def _can_device(
        self,
        label: str,
        bus_cfg: CanBusConfig,
        what: str,
        probe: Callable[[can.BusABC], list[Check]],
        *,
        passive: bool = True,
    ) -> list[Check]:
        out = [check_can_interface(label, bus_cfg, self.runner)]
        if out[0].status == "FAIL":
            return out
        try:
            bus = _open(bus_cfg)
        except BusError as exc:
            return [*out, Check(f"{label} bus", "FAIL", str(exc), "see the message")]
        try:
            if passive:
                traffic = check_traffic(label, bus, bus_cfg, self.listen_s, what)
                out.append(traffic)
                if traffic.status == "FAIL":
                    return out
            out.extend(probe(bus))
        finally:
            bus.shutdown()
        return out

    def check_robot(self) -> list[Check]:
        r = self.rig.robot
        out: list[Check] = []
        for side in ("left", "right"):
            cfg: PiperArmConfig = getattr(r, f"{side}_follower")
            label = f"robot.{side}_follower"
            probe = functools.partial(_piper_probe, label, cfg, self.timeout_s, True)
            out += self._can_device(label, cfg.bus, "arm", probe)
        if r.base.enabled:
            out += self._can_device(
                "robot.base", r.base.bus, "base", lambda b: [check_ranger("robot.base", b, self.timeout_s)]
            )
        if r.lidar.enabled:
            out += check_lidar("robot.lidar", r.lidar, simulated=self.simulated)
        out += check_cameras("robot.cameras", r.cameras, simulated=self.simulated)
        return out

    def check_station(self) -> list[Check]:
        s = self.rig.station
        out: list[Check] = []
        out += self._can_device(
            "station.pedal",
            s.pedal_bus,
            "pedal",
            lambda b: [c for m in s.pedal_motors for c in check_damiao("station.pedal", b, m, self.timeout_s)],
            passive=False,
        )  # DM-J4310s answer requests; unsolicited streaming is unconfirmed
        for side in ("left", "right"):
            cfg: PiperArmConfig = getattr(s, f"{side}_leader")
            label = f"station.{side}_leader"
            probe = functools.partial(_piper_probe, label, cfg, self.timeout_s, False)
            out += self._can_device(label, cfg.bus, "arm", probe)
        return out


# --------------------------------------------------------------------------- simulated rig

_sim_ids = itertools.count(1)


@dataclass
class SimRig:
    """Simulated firmware for every device of a rig, and the rig config rewritten to reach it."""

    rig: RigConfig
    arms: dict[str, SimPiperFirmware] = field(default_factory=dict)
    base: SimRanger | None = None
    lidar: SimC1 | None = None
    pedal: SimDamiaoBus | None = None
    pedal_motors: list[SimDamiaoMotor] = field(default_factory=list)
    channels: dict[str, str] = field(default_factory=dict)

    def close(self) -> None:
        for dev in (self.lidar, self.base, self.pedal, *self.arms.values()):
            if dev is not None:
                dev.close()


@contextlib.contextmanager
def simulated_rig(
    rig: RigConfig, *, robot: bool = True, station: bool = True, firmware: Mapping[str, str] | None = None
) -> Iterator[SimRig]:
    """Start simulated firmware for the rig's devices (``firmware``: arm label -> version the sim reports)."""
    uid = f"{os.getpid()}-{next(_sim_ids)}"
    firmware = dict(firmware or {})
    sim = SimRig(rig)

    def vbus(bus: CanBusConfig, tag: str) -> CanBusConfig:
        ch = f"doctor-{tag}-{uid}"
        sim.channels[tag] = ch
        return CanBusConfig(interface="virtual", channel=ch, bitrate=bus.bitrate)

    def arm(tag: str, cfg: PiperArmConfig) -> PiperArmConfig:
        bus = vbus(cfg.bus, tag)
        version = firmware.get(tag) or cfg.firmware_override or "S-V1.8-3"
        sim.arms[tag] = SimPiperFirmware(bus.channel, version=version, id_offset=cfg.id_offset)
        return dataclasses.replace(cfg, bus=bus)

    try:
        r, s = rig.robot, rig.station
        if robot:
            left, right = arm("left_follower", r.left_follower), arm("right_follower", r.right_follower)
            base_bus = vbus(r.base.bus, "base")
            if r.base.enabled:
                sim.base = SimRanger(base_bus.channel, SimRangerConfig.for_rig(r.base)).start()
            lidar_cfg = r.lidar
            if r.lidar.enabled:
                sim.lidar = SimC1(config=SimC1Config(angle_direction=r.lidar.angle_direction)).start()
                lidar_cfg = dataclasses.replace(r.lidar, port=sim.lidar.port, baudrate=C1_BAUDRATE)
            r = dataclasses.replace(
                r,
                left_follower=left,
                right_follower=right,
                base=dataclasses.replace(r.base, bus=base_bus),
                lidar=lidar_cfg,
            )
        if station:
            ll, rl = arm("left_leader", s.left_leader), arm("right_leader", s.right_leader)
            pedal_bus = vbus(s.pedal_bus, "pedal")
            sim.pedal_motors = [
                SimDamiaoMotor(
                    pedal_bus.channel,
                    motor_id=m.motor_id,
                    feedback_id=m.feedback_id,
                    limits=dmp.MotorLimits(m.p_max, m.v_max, m.t_max),
                    timeout_units=m.can_timeout_units,  # as if saved to flash
                )
                for m in s.pedal_motors
            ]
            sim.pedal = SimDamiaoBus(pedal_bus.channel, sim.pedal_motors)
            s = dataclasses.replace(s, left_leader=ll, right_leader=rl, pedal_bus=pedal_bus)
        sim.rig = RigConfig(robot=r, station=s)
        yield sim
    finally:
        sim.close()


def _arm_or_motor(sim: SimRig, target: str) -> Any:
    if target in sim.arms:
        return sim.arms[target]
    m = re.fullmatch(r"pedal(\d)", target)
    if m and int(m.group(1)) < len(sim.pedal_motors):
        return sim.pedal_motors[int(m.group(1))]
    if target == "base" and sim.base is not None:
        return sim.base
    raise ConfigError(f"--inject: no simulated device {target!r}")


def _inject_silent(sim: SimRig, target: str) -> None:
    dev = _arm_or_motor(sim, target)
    if isinstance(dev, SimRanger):
        dev.silence(True)
    else:
        dev.go_silent()


def _inject_bus(kind: str) -> Callable[[SimRig, str], None]:
    def inject(sim: SimRig, target: str) -> None:
        ch = sim.channels.get(re.sub(r"^pedal\d$", "pedal", target))
        if ch is None:
            raise ConfigError(f"--inject: {target!r} has no simulated CAN channel (is it on the side being checked?)")
        inj = canbus.fault_injector(ch)
        inj.bus_off() if kind == "bus-off" else inj.unplug()

    return inject


def _inject_lidar(kind: str) -> Callable[[SimRig, str], None]:
    def inject(sim: SimRig, target: str) -> None:
        if target != "lidar" or sim.lidar is None:
            raise ConfigError(f"--inject: {kind} applies to the lidar, not {target!r}")
        if kind == "health-error":
            sim.lidar.set_health(2, 0x8001)
        elif kind == "health-warning":
            sim.lidar.set_health(1, 0x0001)
        else:
            sim.lidar.unplug()

    return inject


def _inject_base_error(sim: SimRig, target: str) -> None:
    if sim.base is None:
        raise ConfigError("--inject: the rig has no simulated base")
    sim.base.inject_error(0x0008)


def _inject_motor_error(sim: SimRig, target: str) -> None:
    dev = _arm_or_motor(sim, target)
    if not isinstance(dev, SimDamiaoMotor):
        raise ConfigError(f"--inject: motor-error applies to pedal0..pedal2, not {target!r}")
    dev.inject_error(dmp.ERR_MOS_OVER_TEMP)


#: Faults ``--inject DEVICE:FAULT`` can break a simulated device with (DEVICE: left_follower, right_follower,
#: left_leader, right_leader, base, pedal, pedal0-2, lidar). ``firmware=VERSION`` makes an arm report VERSION.
INJECTIONS: dict[str, Callable[[SimRig, str], None]] = {
    "silent": _inject_silent,
    "bus-off": _inject_bus("bus-off"),
    "unplugged": _inject_bus("unplugged"),
    "health-error": _inject_lidar("health-error"),
    "health-warning": _inject_lidar("health-warning"),
    "lidar-unplugged": _inject_lidar("unplugged"),
    "base-error": _inject_base_error,
    "motor-error": _inject_motor_error,
}


def _parse_injection(text: str) -> tuple[str, str, str]:
    target, sep, kind = text.partition(":")
    if not sep:
        raise ConfigError(f"--inject {text!r}: expected DEVICE:FAULT, e.g. lidar:health-error")
    kind, _, value = kind.partition("=")
    if kind != "firmware" and kind not in INJECTIONS:
        raise ConfigError(
            f"--inject {text!r}: unknown fault {kind!r}; known: firmware=VERSION, {', '.join(INJECTIONS)}"
        )
    return target, kind, value


# --------------------------------------------------------------------------- CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--rig",
        metavar="FILE",
        default="",
        help="rig config (TOML); default: the example rig shipped in the package (see --example-rig)",
    )
    side = parser.add_mutually_exclusive_group()
    side.add_argument("--robot", action="store_true", help="check only the robot's devices")
    side.add_argument("--station", action="store_true", help="check only the operator station's devices")
    parser.add_argument(
        "--simulated",
        action="store_true",
        help="run the checks against simulated firmware (virtual CAN, a pty) instead of hardware",
    )
    parser.add_argument(
        "--inject",
        metavar="DEVICE:FAULT",
        action="append",
        default=[],
        help="with --simulated: break a simulated device first, e.g. lidar:health-error, "
        "left_follower:silent, base:base-error, pedal0:motor-error, right_leader:firmware=S-V1.8-2",
    )
    parser.add_argument(
        "--calibration",
        metavar="FILE",
        default="",
        help="camera calibration the robot loads (calibration_file); checked for presence, robot description, age",
    )
    parser.add_argument("--json", action="store_true", help="print the checks as JSON")
    parser.add_argument(
        "--example-rig",
        action="store_true",
        help="print the example rig file shipped in the package (e.g. > rig.toml), then exit",
    )
    parser.add_argument("--listen", type=float, default=0.3, metavar="S", help="seconds to listen for bus traffic")
    parser.add_argument("--timeout", type=float, default=1.0, metavar="S", help="seconds to wait for a device answer")


def diagnose(
    rig: RigConfig,
    *,
    robot: bool = True,
    station: bool = True,
    simulated: bool = False,
    inject: Sequence[str] = (),
    runner: Runner = run_command,
    listen_s: float = 0.3,
    timeout_s: float = 1.0,
) -> list[Check]:
    """All checks for a rig; with ``simulated`` against freshly started simulated firmware."""
    if not simulated:
        if inject:
            raise ConfigError("--inject needs --simulated")
        doc = Doctor(rig, simulated=False, runner=runner, listen_s=listen_s, timeout_s=timeout_s)
        return (doc.check_robot() if robot else []) + (doc.check_station() if station else [])
    plans = [_parse_injection(t) for t in inject]
    firmware = {t: v for t, k, v in plans if k == "firmware"}
    with simulated_rig(rig, robot=robot, station=station, firmware=firmware) as sim:
        for target, kind, _ in plans:
            if kind != "firmware":
                INJECTIONS[kind](sim, target)
        time.sleep(0.05)  # let the injected fault take effect on the simulated wire
        doc = Doctor(sim.rig, simulated=True, runner=runner, listen_s=listen_s, timeout_s=timeout_s)
        return (doc.check_robot() if robot else []) + (doc.check_station() if station else [])


MISSING_RIG_FIX = (
    "write the example with `tripilot doctor --example-rig > rig.toml`, edit it for your rig "
    "(docs/hardware.md), and pass `--rig rig.toml`; or try the checks on simulated firmware with --simulated"
)


def run(args: argparse.Namespace) -> int:
    """Exit 0 only if nothing FAILs."""
    if getattr(args, "example_rig", False):
        sys.stdout.write(example_rig_text())
        return 0
    path = Path(args.rig)
    if not args.rig:
        rig = load_example_rig()
        source = f"example rig ({EXAMPLE_RIG_RESOURCE}, shipped in the package)"
    elif path.is_file():
        rig = load(RigConfig, path)
        source = str(path)
    elif args.simulated:
        rig = RigConfig()
        source = "built-in example rig (no file)"
    else:
        raise ConfigError(f"rig file {path} does not exist: {MISSING_RIG_FIX}")
    # The checks provoke faults on purpose; their drivers' own log lines would only repeat the report.
    quiet = [logging.getLogger("tripilot.shared.hardware"), logging.getLogger("can")]
    levels = [lg.level for lg in quiet]
    for lg in quiet:
        lg.setLevel(logging.ERROR)
    try:
        checks = diagnose(
            rig,
            robot=not args.station,
            station=not args.robot,
            simulated=args.simulated,
            inject=args.inject,
            listen_s=args.listen,
            timeout_s=args.timeout,
        )
    finally:
        for lg, level in zip(quiet, levels, strict=True):
            lg.setLevel(level)
    if not args.station:
        checks.append(check_calibration(args.calibration, [c.name for c in rig.robot.cameras]))
    failed = sum(c.status == "FAIL" for c in checks)
    warned = sum(c.status == "WARN" for c in checks)
    if args.json:
        json.dump(
            {
                "rig": source,
                "simulated": bool(args.simulated),
                "ok": failed == 0,
                "fail": failed,
                "warn": warned,
                "checks": [dataclasses.asdict(c) for c in checks],
            },
            sys.stdout,
            indent=2,
        )
        sys.stdout.write("\n")
    else:
        print(f"tripilot doctor: {source}{' (simulated firmware)' if args.simulated else ''}")
        for c in checks:
            print(c.line())
        print(f"{len(checks)} checks: {len(checks) - failed - warned} OK, {warned} WARN, {failed} FAIL")
    return 0 if failed == 0 else 1
