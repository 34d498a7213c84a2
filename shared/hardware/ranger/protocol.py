"""AgileX Ranger Mini V3 CAN frames (AgileX CAN protocol V2): pure encoders and decoders.

Facts from hardware-protocols.md §3 (agilexrobotics/ugv_sdk@fd728d4 and
ranger_ros2@a297495). 500 kbit/s, 11-bit ids, DLC 8, **big-endian** fields.

=====  ==========  ======================================================
id     direction   frame
=====  ==========  ======================================================
0x421  host->base  control mode: byte0 1 = CAN command mode, 0 = standby
0x111  host->base  motion: linear, angular, lateral (int16 0.001 m/s, rad/s), steering (int16 0.001 rad)
0x141  host->base  set motion mode: 0 dual-Ackermann, 1 parallel, 2 spin, 3 park, 4 side-slip
0x441  host->base  clear faults: 0 = all, 1-4 = motor n
0x211  base->host  system state: vehicle state, control mode, battery 0.1 V, error code
0x221  base->host  motion state: same layout and units as 0x111
0x271  base->host  steering angles of motors 5-8 (int16 0.001 rad)
0x281  base->host  speeds of wheels 1-4 (int16 0.001 m/s)
0x291  base->host  current motion mode and a mode-changing flag
0x311  base->host  odometry: int32 left, int32 right (mm; unit from the SCOUT V2 manual)
=====  ==========  ======================================================

Decoders check the DLC and raise :class:`~tripilot.shared.errors.DeviceError`
on a short frame, so a malformed frame can never be read as motion.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from enum import IntEnum

from ...errors import DeviceError


class RangerId(IntEnum):
    MOTION_COMMAND = 0x111
    LIGHT_COMMAND = 0x121
    BRAKE_COMMAND = 0x131
    SET_MOTION_MODE = 0x141
    SYSTEM_STATE = 0x211
    MOTION_STATE = 0x221
    LIGHT_STATE = 0x231
    RC_STATE = 0x241
    STEERING_ANGLES = 0x271
    WHEEL_SPEEDS = 0x281
    CURRENT_MODE = 0x291
    ODOMETRY = 0x311
    CONTROL_MODE = 0x421
    CLEAR_FAULTS = 0x441


class MotionMode(IntEnum):
    """0x141 / 0x291 mode values for Ranger Mini V2/V3 (ugv_sdk ranger_interface.hpp)."""

    DUAL_ACKERMANN = 0
    PARALLEL = 1
    SPIN = 2
    PARK = 3
    SIDE_SLIP = 4


class VehicleState(IntEnum):
    NORMAL = 0
    ESTOP = 1
    EXCEPTION = 2


class ControlMode(IntEnum):
    """0x211 byte1 (agilex_types.h); ranger_ros2's SystemState.msg numbers RC differently (§3.5)."""

    STANDBY = 0
    CAN = 1
    UART = 2
    RC = 3


#: 0x211 error-code bits (agilex_message.h) and what they mean.
ERROR_BITS: dict[int, str] = {
    0x0001: "battery fault",
    0x0002: "battery low warning",
    0x0004: "RC signal lost",
    0x0008: "motor 1 communication error",
    0x0010: "motor 2 communication error",
    0x0020: "motor 3 communication error",
    0x0040: "motor 4 communication error",
    0x0080: "steering encoder error",
    0x0100: "motor driver error",
    0x0200: "high-level (CAN command) communication error",
}
#: Bits that are warnings, not faults that stop the base.
WARNING_BITS = 0x0002 | 0x0004


def error_messages(code: int) -> tuple[str, ...]:
    """Every error bit set in ``code`` as a message; unknown bits are named by value."""
    out = [text for bit, text in ERROR_BITS.items() if code & bit]
    unknown = code & ~sum(ERROR_BITS)
    if unknown:
        out.append(f"unknown error bits 0x{unknown:04x}")
    return tuple(out)


FRAME_DLC = 8
_SCALE = 1000.0
_I16_MIN, _I16_MAX = -32768, 32767


def _check(data: bytes | bytearray, need: int, what: str) -> bytes:
    if len(data) < need:
        raise DeviceError(f"ranger: {what} frame has {len(data)} bytes, expected {need}")
    return bytes(data)


def _q(value: float, what: str) -> int:
    """value * 1000 as int16, refusing values that would overflow instead of wrapping."""
    raw = round(value * _SCALE)
    if not _I16_MIN <= raw <= _I16_MAX:
        raise ValueError(f"ranger: {what} {value} does not fit the int16 x0.001 field")
    return raw


# --------------------------------------------------------------------------- host -> base


def encode_control_mode(can_mode: bool) -> bytes:
    """0x421: 1 enables CAN command mode, 0 returns to standby (ugv_sdk sends DLC 8 with zeros)."""
    return bytes((1 if can_mode else 0, 0, 0, 0, 0, 0, 0, 0))


@dataclass(frozen=True)
class MotionCommand:
    """0x111 (and the 0x221 motion state, same layout)."""

    linear_mps: float = 0.0
    angular_radps: float = 0.0
    lateral_mps: float = 0.0
    steering_rad: float = 0.0


def encode_motion(cmd: MotionCommand) -> bytes:
    return struct.pack(
        ">hhhh",
        _q(cmd.linear_mps, "linear velocity"),
        _q(cmd.angular_radps, "angular velocity"),
        _q(cmd.lateral_mps, "lateral velocity"),
        _q(cmd.steering_rad, "steering angle"),
    )


def decode_motion(data: bytes | bytearray) -> MotionCommand:
    lin, ang, lat, steer = struct.unpack(">hhhh", _check(data, 8, "motion")[:8])
    return MotionCommand(lin / _SCALE, ang / _SCALE, lat / _SCALE, steer / _SCALE)


def encode_set_motion_mode(mode: int) -> bytes:
    if not 0 <= mode <= 0xFF:
        raise ValueError(f"motion mode {mode} out of range")
    return bytes((mode, 0, 0, 0, 0, 0, 0, 0))


def encode_clear_faults(motor: int = 0) -> bytes:
    """0x441: 0 clears all faults, 1-4 the faults of motor n."""
    if not 0 <= motor <= 4:
        raise ValueError(f"clear-faults target {motor} must be 0 (all) or 1-4")
    return bytes((motor, 0, 0, 0, 0, 0, 0, 0))


# --------------------------------------------------------------------------- base -> host


@dataclass(frozen=True)
class SystemState:
    """0x211."""

    vehicle_state: int
    control_mode: int
    battery_v: float
    error_code: int
    count: int = 0

    @property
    def errors(self) -> tuple[str, ...]:
        return error_messages(self.error_code)

    @property
    def faulted(self) -> bool:
        """The base cannot move: e-stop, exception state, or a fault bit (warnings excluded)."""
        return self.vehicle_state != VehicleState.NORMAL or bool(self.error_code & ~WARNING_BITS)


def encode_system_state(s: SystemState) -> bytes:
    return struct.pack(
        ">BBHHBB", s.vehicle_state, s.control_mode, round(s.battery_v * 10), s.error_code, 0, s.count & 0xFF
    )


def decode_system_state(data: bytes | bytearray) -> SystemState:
    vs, cm, batt, err, _res, count = struct.unpack(">BBHHBB", _check(data, 8, "system state")[:8])
    return SystemState(vs, cm, batt / 10.0, err, count)


def decode_control_mode(data: bytes | bytearray) -> bool:
    """0x421 as the base reads it: True for CAN command mode (the Hunter sheet lists DLC 1)."""
    return _check(data, 1, "control mode")[0] == 1


def decode_set_motion_mode(data: bytes | bytearray) -> int:
    return _check(data, 1, "set motion mode")[0]


def decode_clear_faults(data: bytes | bytearray) -> int:
    return _check(data, 1, "clear faults")[0]


@dataclass(frozen=True)
class CurrentMode:
    """0x291: the mode the base is in, and whether it is still changing."""

    mode: int
    changing: bool


def encode_current_mode(m: CurrentMode) -> bytes:
    return bytes((m.mode, 1 if m.changing else 0, 0, 0, 0, 0, 0, 0))


def decode_current_mode(data: bytes | bytearray) -> CurrentMode:
    d = _check(data, 2, "current mode")
    return CurrentMode(d[0], bool(d[1]))


@dataclass(frozen=True)
class Odometry:
    """0x311: cumulative left and right wheel travel in mm (ranger_ros2 does not use it; exposed raw)."""

    left_mm: int
    right_mm: int


def encode_odometry(o: Odometry) -> bytes:
    return struct.pack(">ii", _wrap_i32(o.left_mm), _wrap_i32(o.right_mm))


def decode_odometry(data: bytes | bytearray) -> Odometry:
    left, right = struct.unpack(">ii", _check(data, 8, "odometry")[:8])
    return Odometry(left, right)


def _wrap_i32(v: int) -> int:
    return ((int(v) + (1 << 31)) % (1 << 32)) - (1 << 31)


def encode_quad(values: tuple[float, float, float, float]) -> bytes:
    """0x271 steering angles (rad) or 0x281 wheel speeds (m/s): four int16 x0.001."""
    return struct.pack(">hhhh", *(_q(v, "actuator value") for v in values))


def decode_quad(data: bytes | bytearray) -> tuple[float, float, float, float]:
    a, b, c, d = struct.unpack(">hhhh", _check(data, 8, "actuator")[:8])
    return (a / _SCALE, b / _SCALE, c / _SCALE, d / _SCALE)


# --------------------------------------------------------------------------- motion-mode kinematics


@dataclass(frozen=True)
class Geometry:
    """Wheel track and wheelbase (ranger_ros2 RangerMiniV3Params: 0.364 m, 0.494 m)."""

    track_m: float = 0.364
    wheelbase_m: float = 0.494


def inner_steer_for_radius(radius_m: float, geo: Geometry) -> float:
    """Inner-wheel steering angle of dual-Ackermann for a turn radius (centre of the base to the ICR).

    Front and rear axles steer oppositely, so the ICR lies on the lateral line
    through the centre and the inner wheels sit at (wheelbase/2, radius - track/2)
    from it. With the V3 numbers the minimum radius 0.47644 m gives exactly the
    0.6981 rad inner-angle limit and the 0.4782 rad central-angle limit of
    ranger_ros2's parameters, which is how this geometry was checked.
    """
    half_l = geo.wheelbase_m / 2.0
    lateral = radius_m - geo.track_m / 2.0
    if lateral <= 0.0:
        return math.pi / 2.0
    return math.atan(half_l / lateral)


def radius_for_inner_steer(steer_rad: float, geo: Geometry) -> float:
    """Inverse of :func:`inner_steer_for_radius` (inf for a straight line)."""
    t = math.tan(abs(steer_rad))
    if t < 1e-9:
        return math.inf
    return geo.wheelbase_m / 2.0 / t + geo.track_m / 2.0


def motion_to_twist(mode: int, m: MotionCommand, geo: Geometry) -> tuple[float, float, float]:
    """Base-frame twist (vx, vy, wz) of a motion command or motion state in a given motion mode.

    The same rules as ranger_ros2's odometry: dual-Ackermann from speed and inner
    steering angle, parallel from speed and the common steering angle, spin from
    the angular field; park and side-slip do not move (side-slip is unused on V3).
    """
    if mode == MotionMode.DUAL_ACKERMANN:
        r = radius_for_inner_steer(m.steering_rad, geo)
        wz = 0.0 if math.isinf(r) else math.copysign(1.0, m.steering_rad) * m.linear_mps / r
        return (m.linear_mps, 0.0, wz)
    if mode == MotionMode.PARALLEL:
        return (m.linear_mps * math.cos(m.steering_rad), m.linear_mps * math.sin(m.steering_rad), 0.0)
    if mode == MotionMode.SPIN:
        return (0.0, 0.0, m.angular_radps)
    return (0.0, 0.0, 0.0)
