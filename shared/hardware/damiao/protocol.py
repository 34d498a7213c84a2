"""Damiao DM-J4310-2EC CAN frames: MIT command, feedback, special frames, registers, error codes.

Standard 11-bit ids, DLC 8, 1 Mbit/s by default (hardware-protocols.md §2). The
motor listens on ``motor_id`` (ESC_ID, register 8) plus a mode offset (MIT
0x000, POS_VEL 0x100, VEL 0x200, POS_FORCE 0x300) and answers on
``feedback_id`` (MST_ID, register 7). MIT fields scale over the motor's
configured ranges (registers 21-23 PMAX/VMAX/TMAX; J4310 defaults 12.5 rad,
30 rad/s, 10 N·m); kp is over [0, 500] and kd over [0, 5]. :func:`encode_mit`
clamps every field *before* quantising: DM_CAN.py's ``LIMIT_MIN_MAX`` is a
no-op (it rebinds a local), so the official code wraps out-of-range values.

A register reply and a feedback frame share MST_ID. A reply is recognised by
its layout ``[id_L, id_H, op, rid, ...]`` with op 0x33/0x55/0xAA and a known
register, as DM_CAN.py does; a feedback frame can in principle look like one
(disabled motor, q near -P_MAX), so drivers only interpret replies while they
wait for one.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field

from ...errors import DeviceError

MODE_OFFSETS: dict[str, int] = {"mit": 0x000, "pos_vel": 0x100, "vel": 0x200, "pos_force": 0x300}
REGISTER_ID = 0x7FF
KP_RANGE = (0.0, 500.0)
KD_RANGE = (0.0, 5.0)
MIT_FIELDS = ("q", "dq", "kp", "kd", "tau")


class DmFrameError(DeviceError, ValueError):
    """A Damiao frame that cannot be decoded, or a value that does not fit its field."""


@dataclass(frozen=True)
class MotorLimits:
    """The motor's MIT scaling ranges (must equal its PMAX/VMAX/TMAX registers 21-23)."""

    p_max: float = 12.5
    v_max: float = 30.0
    t_max: float = 10.0

    def __post_init__(self) -> None:
        if not (self.p_max > 0 and self.v_max > 0 and self.t_max > 0):
            raise DmFrameError("MotorLimits need positive p_max, v_max and t_max")


_DEFAULT_LIMITS = MotorLimits()


def command_id(motor_id: int, mode: str = "mit") -> int:
    """Arbitration id of a command to ``motor_id`` in control ``mode``."""
    try:
        return motor_id + MODE_OFFSETS[mode]
    except KeyError:
        raise DmFrameError(f"unknown Damiao control mode {mode!r}; known: {', '.join(MODE_OFFSETS)}") from None


# --------------------------------------------------------------------------- MIT


def _quant(x: float, lo: float, hi: float, bits: int) -> tuple[int, bool]:
    """Clamp into [lo, hi], then quantise with truncation (the official float_to_uint)."""
    if x < lo:
        return 0, True
    if x > hi:
        return (1 << bits) - 1, True
    if x != x:
        raise DmFrameError("MIT field is not finite")
    return int((x - lo) / (hi - lo) * float((1 << bits) - 1)), False


def _dequant(u: int, lo: float, hi: float, bits: int) -> float:
    return u * (hi - lo) / float((1 << bits) - 1) + lo


@dataclass(frozen=True)
class DmMitCommand:
    """T = kp (q - q_meas) + kd (dq - dq_meas) + tau, in the motor's frame."""

    q_rad: float
    dq_radps: float
    kp: float
    kd: float
    tau_nm: float


@dataclass(frozen=True)
class DmMitEncoded:
    data: bytes
    sent: DmMitCommand
    clamped: tuple[str, ...] = field(default=())


def encode_mit(cmd: DmMitCommand, limits: MotorLimits = _DEFAULT_LIMITS) -> DmMitEncoded:
    """Clamp, quantise (truncating, as the official drivers do) and pack one MIT frame."""
    pm, vm, tm = limits.p_max, limits.v_max, limits.t_max
    q, cq = _quant(cmd.q_rad, -pm, pm, 16)
    dq, cdq = _quant(cmd.dq_radps, -vm, vm, 12)
    kp, ckp = _quant(cmd.kp, 0.0, 500.0, 12)
    kd, ckd = _quant(cmd.kd, 0.0, 5.0, 12)
    t, ct = _quant(cmd.tau_nm, -tm, tm, 12)
    data = bytes(
        (
            q >> 8,
            q & 0xFF,
            dq >> 4,
            ((dq & 0xF) << 4) | (kp >> 8),
            kp & 0xFF,
            kd >> 4,
            ((kd & 0xF) << 4) | (t >> 8),
            t & 0xFF,
        )
    )
    sent = DmMitCommand(
        q * (2 * pm) / 65535.0 - pm,
        dq * (2 * vm) / 4095.0 - vm,
        kp * 500.0 / 4095.0,
        kd * 5.0 / 4095.0,
        t * (2 * tm) / 4095.0 - tm,
    )
    if cq or cdq or ckp or ckd or ct:
        clamped = tuple(n for n, c in zip(MIT_FIELDS, (cq, cdq, ckp, ckd, ct), strict=True) if c)
        return DmMitEncoded(data, sent, clamped)
    return DmMitEncoded(data, sent)


def decode_mit(data: bytes | bytearray, limits: MotorLimits = _DEFAULT_LIMITS) -> DmMitCommand:
    """What the motor decodes from an MIT frame."""
    if len(data) != 8:
        raise DmFrameError(f"MIT frame: DLC {len(data)}, expected 8")
    q = (data[0] << 8) | data[1]
    dq = (data[2] << 4) | (data[3] >> 4)
    kp = ((data[3] & 0xF) << 8) | data[4]
    kd = (data[5] << 4) | (data[6] >> 4)
    t = ((data[6] & 0xF) << 8) | data[7]
    return DmMitCommand(
        _dequant(q, -limits.p_max, limits.p_max, 16),
        _dequant(dq, -limits.v_max, limits.v_max, 12),
        _dequant(kp, *KP_RANGE, 12),
        _dequant(kd, *KD_RANGE, 12),
        _dequant(t, -limits.t_max, limits.t_max, 12),
    )


# --------------------------------------------------------------------------- feedback

ERR_DISABLED = 0x0
ERR_ENABLED = 0x1
ERR_OVER_VOLTAGE = 0x8
ERR_UNDER_VOLTAGE = 0x9
ERR_OVER_CURRENT = 0xA
ERR_MOS_OVER_TEMP = 0xB
ERR_ROTOR_OVER_TEMP = 0xC
ERR_COMM_LOST = 0xD
ERR_OVERLOAD = 0xE

#: Status / error codes (high nibble of feedback D0), as clear messages (damiao.h comment; jia-xie docs).
ERROR_MESSAGES: dict[int, str] = {
    ERR_DISABLED: "disabled",
    ERR_ENABLED: "enabled",
    ERR_OVER_VOLTAGE: "over-voltage: supply above the OV threshold (register 29); check the PSU and braking energy",
    ERR_UNDER_VOLTAGE: "under-voltage: supply below the UV threshold (register 0); check the PSU and wiring",
    ERR_OVER_CURRENT: "over-current: phase current above the OC threshold (register 3); reduce gains or load",
    ERR_MOS_OVER_TEMP: "driver MOSFET over-temperature: let it cool, reduce the duty",
    ERR_ROTOR_OVER_TEMP: "motor coil (rotor) over-temperature: let it cool, reduce the holding torque",
    ERR_COMM_LOST: "communication lost: no command within the CAN timeout (register 9); the motor disabled itself",
    ERR_OVERLOAD: "overload: sustained torque above rating",
}


#: CTRL_MODE (register 10) values (DM_CAN.py Control_Type; jia-xie registers.md). The pedal needs MIT.
CTRL_MODES: dict[int, str] = {1: "MIT", 2: "POS_VEL", 3: "VEL", 4: "POS_FORCE"}
CTRL_MODE_MIT = 1


def error_message(code: int) -> str:
    return ERROR_MESSAGES.get(code, f"unknown status code 0x{code:x}")


def is_fault(code: int) -> bool:
    return code not in (ERR_DISABLED, ERR_ENABLED)


def is_known_status(code: int) -> bool:
    """A status nibble the firmware documents (0x0, 0x1, 0x8-0xE); anything else is a corrupt frame."""
    return code in ERROR_MESSAGES


@dataclass(frozen=True)
class DmFeedback:
    """One feedback frame: id nibble, status code, position, velocity, torque, MOS and rotor temperature."""

    id_nibble: int
    err_code: int
    q_rad: float
    dq_radps: float
    tau_nm: float
    t_mos_c: int
    t_rotor_c: int

    @property
    def enabled(self) -> bool:
        return self.err_code == ERR_ENABLED

    @property
    def message(self) -> str:
        return error_message(self.err_code)


def encode_feedback(fb: DmFeedback, limits: MotorLimits = _DEFAULT_LIMITS) -> bytes:
    if not (0 <= fb.id_nibble <= 0xF and 0 <= fb.err_code <= 0xF):
        raise DmFrameError("feedback id nibble and err code must be 0..15")
    q, _ = _quant(fb.q_rad, -limits.p_max, limits.p_max, 16)
    dq, _ = _quant(fb.dq_radps, -limits.v_max, limits.v_max, 12)
    t, _ = _quant(fb.tau_nm, -limits.t_max, limits.t_max, 12)
    return bytes(
        (
            (fb.err_code << 4) | fb.id_nibble,
            (q >> 8) & 0xFF,
            q & 0xFF,
            (dq >> 4) & 0xFF,
            ((dq & 0xF) << 4) | ((t >> 8) & 0xF),
            t & 0xFF,
            min(max(int(fb.t_mos_c), 0), 255),
            min(max(int(fb.t_rotor_c), 0), 255),
        )
    )


def decode_feedback(data: bytes | bytearray, limits: MotorLimits = _DEFAULT_LIMITS) -> DmFeedback:
    if len(data) != 8:
        raise DmFrameError(f"feedback frame: DLC {len(data)}, expected 8")
    q = (data[1] << 8) | data[2]
    dq = (data[3] << 4) | (data[4] >> 4)
    t = ((data[4] & 0xF) << 8) | data[5]
    return DmFeedback(
        id_nibble=data[0] & 0x0F,
        err_code=(data[0] >> 4) & 0x0F,
        q_rad=_dequant(q, -limits.p_max, limits.p_max, 16),
        dq_radps=_dequant(dq, -limits.v_max, limits.v_max, 12),
        tau_nm=_dequant(t, -limits.t_max, limits.t_max, 12),
        t_mos_c=data[6],
        t_rotor_c=data[7],
    )


# --------------------------------------------------------------------------- special frames

SPECIAL: dict[str, int] = {"enable": 0xFC, "disable": 0xFD, "save_zero": 0xFE, "clear_error": 0xFB}
_SPECIAL_BY_CODE = {v: k for k, v in SPECIAL.items()}


def special_frame(kind: str) -> bytes:
    """``FF x7`` + the code: enable FC, disable FD, save zero FE, clear error FB."""
    try:
        return b"\xff" * 7 + bytes((SPECIAL[kind],))
    except KeyError:
        raise DmFrameError(f"unknown special frame {kind!r}; known: {', '.join(SPECIAL)}") from None


def parse_special(data: bytes | bytearray) -> str | None:
    """The special frame's kind, or None if ``data`` is not one."""
    if len(data) == 8 and data[:7] == b"\xff" * 7:
        return _SPECIAL_BY_CODE.get(data[7])
    return None


# --------------------------------------------------------------------------- registers (0x7FF)

OP_READ = 0x33
OP_WRITE = 0x55
OP_SAVE = 0xAA
OP_REFRESH = 0xCC
_UINT_REGISTERS = frozenset({7, 8, 9, 10, 13, 14, 15, 16, 35, 36})

#: Register id -> name (jia-xie registers.md; DM_CAN.py enum). Unlisted ids are floats unless in _UINT_REGISTERS.
REGISTERS: dict[int, str] = {
    0: "UV_Value",
    1: "KT_Value",
    2: "OT_Value",
    3: "OC_Value",
    4: "ACC",
    5: "DEC",
    6: "MAX_SPD",
    7: "MST_ID",
    8: "ESC_ID",
    9: "TIMEOUT",
    10: "CTRL_MODE",
    21: "PMAX",
    22: "VMAX",
    23: "TMAX",
    29: "OV_Value",
    35: "can_br",
    80: "p_m",
    81: "xout",
}
REG_MST_ID, REG_ESC_ID, REG_TIMEOUT, REG_CTRL_MODE = 7, 8, 9, 10
REG_PMAX, REG_VMAX, REG_TMAX = 21, 22, 23
TIMEOUT_UNIT_S = 50e-6


def register_is_uint(rid: int) -> bool:
    return rid in _UINT_REGISTERS


@dataclass(frozen=True)
class RegisterFrame:
    """``[CANID_L, CANID_H, op, rid, d0..d3]`` (value LE float32 or uint32 by register)."""

    motor_id: int
    op: int
    rid: int
    value: float | int = 0


def pack_register_value(rid: int, value: float | int) -> bytes:
    if register_is_uint(rid):
        if isinstance(value, float) and not value.is_integer():
            raise DmFrameError(f"register {rid} ({REGISTERS.get(rid, '?')}) is an integer register")
        v = int(value)
        if not 0 <= v < 1 << 32:
            raise DmFrameError(f"register {rid} value {v} does not fit uint32")
        return struct.pack("<I", v)
    if not math.isfinite(float(value)):
        raise DmFrameError(f"register {rid} value must be finite")
    return struct.pack("<f", float(value))


def encode_register(frame: RegisterFrame) -> bytes:
    if frame.op not in (OP_READ, OP_WRITE, OP_SAVE, OP_REFRESH):
        raise DmFrameError(f"unknown register op 0x{frame.op:x}")
    head = bytes((frame.motor_id & 0xFF, (frame.motor_id >> 8) & 0xFF, frame.op, frame.rid & 0xFF))
    if frame.op == OP_WRITE:
        return head + pack_register_value(frame.rid, frame.value)
    return head + b"\x00" * 4


def decode_register(data: bytes | bytearray) -> RegisterFrame:
    if len(data) != 8:
        raise DmFrameError(f"register frame: DLC {len(data)}, expected 8")
    motor_id = data[0] | (data[1] << 8)
    op, rid = data[2], data[3]
    raw = bytes(data[4:8])
    value: float | int = struct.unpack("<I", raw)[0] if register_is_uint(rid) else struct.unpack("<f", raw)[0]
    return RegisterFrame(motor_id, op, rid, value)


def looks_like_register_reply(data: bytes | bytearray, motor_id: int) -> bool:
    return (
        len(data) == 8
        and data[0] == (motor_id & 0xFF)
        and data[1] == ((motor_id >> 8) & 0xFF)
        and data[2] in (OP_READ, OP_WRITE, OP_SAVE)
        and data[3] in REGISTERS
    )


def read_register_request(motor_id: int, rid: int) -> bytes:
    return encode_register(RegisterFrame(motor_id, OP_READ, rid))


def write_register_request(motor_id: int, rid: int, value: float | int) -> bytes:
    return encode_register(RegisterFrame(motor_id, OP_WRITE, rid, value))


def save_params_request(motor_id: int) -> bytes:
    """Save all registers to flash (the official code uses rid 0x01; disable the motor first)."""
    return encode_register(RegisterFrame(motor_id, OP_SAVE, 0x01))


def refresh_request(motor_id: int) -> bytes:
    """Ask for one feedback frame without commanding (DM_CAN.py refresh_motor_status)."""
    return encode_register(RegisterFrame(motor_id, OP_REFRESH, 0x00))
