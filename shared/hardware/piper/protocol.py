"""PiPER CAN frames (protocol V2): pure encode/decode functions and frozen frame values.

Every frame is CAN 2.0, 11-bit id, DLC 8, multi-byte fields big-endian and
signed unless noted (piper_sdk 0.6.2 ``protocol/piper_protocol_v2.py``; facts
and sources in ``hardware-protocols.md`` §1). Values in the dataclasses are SI
(rad, rad/s, N·m, m, A, V, °C); ``encode_*`` rounds to the wire unit and
raises :class:`FrameError` when a value does not fit its field, so nothing
overflows silently. MIT frames are the exception by design: :func:`encode_mit`
clamps each field into its range *before* quantising (piper_sdk's
``FloatToUint`` does not clamp, so an out-of-range value wraps) and reports
which fields it clamped.

ID offsets (0x470 ``feedback_offset`` / ``ctrl_offset``, 0x00, 0x10 or 0x20)
move the 0x2A1-0x2A8 feedback to 0x2B1-0x2B8 / 0x2C1-0x2C8 and the 0x150-0x159
control frames to 0x160-0x169 / 0x170-0x179 (piper_sdk ``can_id.py`` comments,
which name only "0x2B1~0x2B8" and "0x160~0x169"). The high/low-speed driver
frames 0x251-0x266 and the firmware read 0x4AF are *not* moved, so two arms on
one bus mix those frames. Whether the MIT frames 0x15A-0x15F move with the
control offset (to 0x16A-0x16F, outside the range the SDK names) is
[UNCONFIRMED]: :class:`PiperIds` assumes they do. The rig refuses two PiPERs on
one bus unless ``trust_unconfirmed_shared_bus`` is set for both.
"""

from __future__ import annotations

import math
import re
import struct
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from ...errors import DeviceError
from .firmware import MIT_CODE_EPS, FirmwareProfile

# --------------------------------------------------------------------------- ids

ARM_STATUS = 0x2A1
JOINT_FEEDBACK_12 = 0x2A5
JOINT_FEEDBACK_34 = 0x2A6
JOINT_FEEDBACK_56 = 0x2A7
GRIPPER_FEEDBACK = 0x2A8
HIGH_SPEED_1 = 0x251  # ... 0x256
LOW_SPEED_1 = 0x261  # ... 0x266
MOTION_CTRL_1 = 0x150
MOTION_CTRL_2 = 0x151
JOINT_CTRL_12 = 0x155
JOINT_CTRL_34 = 0x156
JOINT_CTRL_56 = 0x157
GRIPPER_CTRL = 0x159
MIT_CTRL_1 = 0x15A  # ... 0x15F
LINKAGE_CONFIG = 0x470
MOTOR_ENABLE = 0x471
FIRMWARE_READ = 0x4AF

ID_OFFSETS = (0x00, 0x10, 0x20)
N_JOINTS = 6

#: SDK software joint limits, arm frame (hardware-protocols.md §1.16: piper_param_manager.py, pyAgxArm
#: ROBOT_JOINT_LIMIT_PRESET_RAD["piper"]); the angle-limit bits of 0x2A1 (§1.7) are about these joints.
SDK_Q_MIN_RAD = (-2.6179, 0.0, -2.967, -1.745, -1.22, -2.09439)
SDK_Q_MAX_RAD = (2.6179, 3.14, 0.0, 1.745, 1.22, 2.09439)
#: Limits that are the mechanical stops of the folded home pose, where the arm's zero is: J2 rests on its lower
#: stop and J3 on its upper one (both 0, §1.16), so a PiPER parked or powered up at home sits *on* these limits.
HOME_STOP_AT_MIN = (False, True, False, False, False, False)
HOME_STOP_AT_MAX = (False, False, True, False, False, False)


class FrameError(DeviceError, ValueError):
    """A frame that cannot be decoded (wrong length, bad CRC) or a value that does not fit its field."""


@dataclass(frozen=True)
class PiperIds:
    """The arbitration ids of one arm, after its 0x470 id offset."""

    offset: int = 0

    def __post_init__(self) -> None:
        if self.offset not in ID_OFFSETS:
            raise FrameError(f"PiPER id offset must be one of 0x00, 0x10, 0x20; got 0x{self.offset:x}")

    @property
    def arm_status(self) -> int:
        return ARM_STATUS + self.offset

    @property
    def joint_feedback(self) -> tuple[int, int, int]:
        return (JOINT_FEEDBACK_12 + self.offset, JOINT_FEEDBACK_34 + self.offset, JOINT_FEEDBACK_56 + self.offset)

    @property
    def gripper_feedback(self) -> int:
        return GRIPPER_FEEDBACK + self.offset

    @property
    def high_speed(self) -> tuple[int, ...]:
        """0x251-0x256: not moved by the id offset (arms sharing a bus mix them)."""
        return tuple(HIGH_SPEED_1 + j for j in range(N_JOINTS))

    @property
    def low_speed(self) -> tuple[int, ...]:
        """0x261-0x266: not moved by the id offset (arms sharing a bus mix them)."""
        return tuple(LOW_SPEED_1 + j for j in range(N_JOINTS))

    @property
    def motion_ctrl_1(self) -> int:
        return MOTION_CTRL_1 + self.offset

    @property
    def motion_ctrl_2(self) -> int:
        return MOTION_CTRL_2 + self.offset

    @property
    def joint_ctrl(self) -> tuple[int, int, int]:
        return (JOINT_CTRL_12 + self.offset, JOINT_CTRL_34 + self.offset, JOINT_CTRL_56 + self.offset)

    @property
    def gripper_ctrl(self) -> int:
        return GRIPPER_CTRL + self.offset

    @property
    def mit_ctrl(self) -> tuple[int, ...]:
        """0x15A-0x15F plus the offset. [UNCONFIRMED]: the SDK names only 0x160~0x169 as moved control ids."""
        return tuple(MIT_CTRL_1 + self.offset + j for j in range(N_JOINTS))

    @property
    def feedback(self) -> tuple[int, ...]:
        """Every periodic feedback id the arm streams."""
        return (self.arm_status, *self.joint_feedback, self.gripper_feedback, *self.high_speed, *self.low_speed)


# --------------------------------------------------------------------------- helpers

_S_II = struct.Struct(">ii")
_S_HS = struct.Struct(">hhi")
_S_LS_U = struct.Struct(">HhbBH")
_S_GRIP_FB = struct.Struct(">ihBB")
_S_GRIP_CMD = struct.Struct(">iHBB")
_S_STATUS = struct.Struct(">BBBBBBH")

MDEG_PER_RAD = 180_000.0 / math.pi
_INT32 = (-(1 << 31), (1 << 31) - 1)
_INT16 = (-(1 << 15), (1 << 15) - 1)
_UINT16 = (0, (1 << 16) - 1)
_UINT8 = (0, 255)


def _need8(data: bytes | bytearray, name: str) -> None:
    if len(data) != 8:
        raise FrameError(f"{name}: DLC {len(data)}, expected 8")


def _fit(value: float, lim: tuple[int, int], name: str) -> int:
    if not math.isfinite(value):
        raise FrameError(f"{name} is not finite")
    r = round(value)
    if not lim[0] <= r <= lim[1]:
        raise FrameError(f"{name}={value} does not fit its field [{lim[0]}, {lim[1]}]")
    return int(r)


def _u8(value: int, name: str) -> int:
    if not 0 <= int(value) <= 255:
        raise FrameError(f"{name}=0x{int(value):x} does not fit a byte")
    return int(value)


# --------------------------------------------------------------------------- joint angles (0x2A5-0x2A7, 0x155-0x157)


@dataclass(frozen=True)
class JointPair:
    """Two joint angles (rad), as carried by 0x2A5-0x2A7 feedback and 0x155-0x157 commands (int32, 0.001°)."""

    first_rad: float
    second_rad: float


def encode_joint_pair(pair: JointPair) -> bytes:
    a = _fit(pair.first_rad * MDEG_PER_RAD, _INT32, "joint angle (0.001 deg)")
    b = _fit(pair.second_rad * MDEG_PER_RAD, _INT32, "joint angle (0.001 deg)")
    return _S_II.pack(a, b)


def decode_joint_pair(data: bytes | bytearray) -> JointPair:
    _need8(data, "joint pair")
    a, b = _S_II.unpack(data)
    return JointPair(a / MDEG_PER_RAD, b / MDEG_PER_RAD)


# --------------------------------------------------------------------------- high-speed driver feedback (0x251-0x256)

#: 0.001 N·m of effort per 0.001 A of current (piper_sdk arm_feedback_high_spd.py ``cal_effort``).
EFFORT_COEFF_J1_3 = 1.18125
EFFORT_COEFF_J4_6 = 0.95844
EFFORT_COEFF = (EFFORT_COEFF_J1_3,) * 3 + (EFFORT_COEFF_J4_6,) * 3


@dataclass(frozen=True)
class HighSpeedFeedback:
    """One joint driver's fast feedback.

    Speed int16 0.001 rad/s, current int16 0.001 A (signed, as the SDK decodes it), position int32 0.001 rad.
    """

    speed_radps: float
    current_a: float
    pos_rad: float

    def effort_wire_nm(self, joint: int) -> float:
        """The SDK's effort (current x coefficient) in N·m, before any firmware scale."""
        return self.current_a * EFFORT_COEFF[joint]

    def effort_nm(self, joint: int, profile: FirmwareProfile) -> float:
        """Joint torque: the SDK's effort times the firmware's ``effort_scale`` (x4 on J1-3 for <= S-V1.8-2)."""
        return self.current_a * EFFORT_COEFF[joint] * profile.effort_scale[joint]


def encode_high_speed(fb: HighSpeedFeedback) -> bytes:
    return _S_HS.pack(
        _fit(fb.speed_radps * 1000.0, _INT16, "motor speed (0.001 rad/s)"),
        _fit(fb.current_a * 1000.0, _INT16, "current (0.001 A)"),
        _fit(fb.pos_rad * 1000.0, _INT32, "position (0.001 rad)"),
    )


def decode_high_speed(data: bytes | bytearray) -> HighSpeedFeedback:
    _need8(data, "high-speed feedback")
    spd, cur, pos = _S_HS.unpack(data)
    return HighSpeedFeedback(spd * 1e-3, cur * 1e-3, pos * 1e-3)


def current_for_effort(effort_wire_nm: float, joint: int) -> float:
    """The current (A) a driver reports for a given wire effort (inverse of ``effort_wire_nm``)."""
    return effort_wire_nm / EFFORT_COEFF[joint]


# --------------------------------------------------------------------------- low-speed driver feedback (0x261-0x266)

#: foc_status bits (arm_feedback_low_spd.py; bit4/bit7 meanings changed 2024-07-25).
FOC_STATUS_BITS: dict[int, str] = {
    0: "voltage too low",
    1: "motor over-temperature",
    2: "driver over-current",
    3: "driver over-temperature",
    4: "collision protection triggered",
    5: "driver error",
    6: "enabled",
    7: "stall protection triggered",
}
FOC_ENABLED_BIT = 6
FOC_FAULT_MASK = 0xFF & ~(1 << FOC_ENABLED_BIT)


@dataclass(frozen=True)
class LowSpeedFeedback:
    """One joint driver's slow feedback: bus voltage, temperatures, status bits, bus current."""

    voltage_v: float
    driver_temp_c: int
    motor_temp_c: int
    foc_status: int
    bus_current_a: float

    @property
    def enabled(self) -> bool:
        """bit6: the driver is enabled (the SDK's GetArmEnableStatus reads this)."""
        return bool(self.foc_status & (1 << FOC_ENABLED_BIT))

    @property
    def faults(self) -> tuple[str, ...]:
        return tuple(
            name for bit, name in FOC_STATUS_BITS.items() if bit != FOC_ENABLED_BIT and self.foc_status >> bit & 1
        )


def encode_low_speed(fb: LowSpeedFeedback) -> bytes:
    return _S_LS_U.pack(
        _fit(fb.voltage_v * 10.0, _UINT16, "voltage (0.1 V)"),
        _fit(fb.driver_temp_c, _INT16, "driver temperature"),
        _fit(fb.motor_temp_c, (-128, 127), "motor temperature"),
        _u8(fb.foc_status, "foc_status"),
        _fit(fb.bus_current_a * 1000.0, _UINT16, "bus current (0.001 A)"),
    )


def decode_low_speed(data: bytes | bytearray) -> LowSpeedFeedback:
    _need8(data, "low-speed feedback")
    vol, foc_t, mot_t, status, bus = _S_LS_U.unpack(data)
    return LowSpeedFeedback(vol * 0.1, foc_t, mot_t, status, bus * 1e-3)


# --------------------------------------------------------------------------- gripper feedback (0x2A8)

GRIPPER_STATUS_BITS: dict[int, str] = {
    0: "voltage too low",
    1: "motor over-temperature",
    2: "over-current",
    3: "driver over-temperature",
    4: "sensor fault",
    5: "driver error",
    6: "enabled",
    7: "zeroed",
}
GRIPPER_OK_BITS = (1 << 6) | (1 << 7)


@dataclass(frozen=True)
class GripperFeedback:
    """Stroke (int32 0.001 mm), effort (int16 0.001 N·m), status bits; byte 7 reserved."""

    stroke_m: float
    effort_nm: float
    status: int

    @property
    def enabled(self) -> bool:
        return bool(self.status & (1 << 6))

    @property
    def faults(self) -> tuple[str, ...]:
        return tuple(
            name
            for bit, name in GRIPPER_STATUS_BITS.items()
            if not (1 << bit) & GRIPPER_OK_BITS and self.status >> bit & 1
        )


def encode_gripper_feedback(fb: GripperFeedback) -> bytes:
    return _S_GRIP_FB.pack(
        _fit(fb.stroke_m * 1e6, _INT32, "gripper stroke (0.001 mm)"),
        _fit(fb.effort_nm * 1000.0, _INT16, "gripper effort (0.001 N·m)"),
        _u8(fb.status, "gripper status"),
        0,
    )


def decode_gripper_feedback(data: bytes | bytearray) -> GripperFeedback:
    _need8(data, "gripper feedback")
    stroke, effort, status, _ = _S_GRIP_FB.unpack(data)
    return GripperFeedback(stroke * 1e-6, effort * 1e-3, status)


# --------------------------------------------------------------------------- arm status (0x2A1)

CTRL_MODES: dict[int, str] = {
    0x00: "standby",
    0x01: "CAN control",
    0x02: "teaching",
    0x03: "Ethernet",
    0x04: "Wi-Fi",
    0x05: "remote",
    0x06: "linkage teach input",
    0x07: "offline trajectory",
}
ARM_STATUSES: dict[int, str] = {
    0x00: "normal",
    0x01: "e-stop",
    0x02: "no IK solution",
    0x03: "singularity",
    0x04: "target over limit",
    0x05: "joint communication error",
    0x06: "brake not released",
    0x07: "collision",
    0x08: "over-speed while drag teaching",
    0x09: "joint status error",
    0x0A: "other error",
    0x0B: "teach record",
    0x0C: "teach execute",
    0x0D: "teach pause",
    0x0E: "main controller NTC over-temperature",
    0x0F: "release resistor NTC over-temperature",
}
#: arm_status values that are operating states, not faults.
ARM_STATUS_OK = frozenset({0x00, 0x0B, 0x0C, 0x0D})
MOVE_MODES: dict[int, str] = {
    0x00: "MOVE P",
    0x01: "MOVE J",
    0x02: "MOVE L",
    0x03: "MOVE C",
    0x04: "MOVE M (MIT)",
    0x05: "MOVE CPV",
}
CTRL_MODE_STANDBY = 0x00
CTRL_MODE_CAN = 0x01
CTRL_MODE_LINKAGE_TEACH = 0x06
MOVE_P, MOVE_J, MOVE_L, MOVE_C, MOVE_M, MOVE_CPV = range(6)


def _name(table: dict[int, str], code: int) -> str:
    return table.get(code, f"unknown 0x{code:02x}")


@dataclass(frozen=True)
class ArmStatus:
    """0x2A1: control mode, arm status, move mode, teach/motion status, trajectory number, error bits."""

    ctrl_mode: int
    arm_status: int
    mode_feed: int
    teach_status: int
    motion_status: int
    trajectory_num: int
    err_code: int

    @property
    def ctrl_mode_name(self) -> str:
        return _name(CTRL_MODES, self.ctrl_mode)

    @property
    def arm_status_name(self) -> str:
        return _name(ARM_STATUSES, self.arm_status)

    @property
    def mode_feed_name(self) -> str:
        return _name(MOVE_MODES, self.mode_feed)

    @property
    def angle_limit_joints(self) -> tuple[int, ...]:
        """Joints (1-6) over their angle limit: bits 8-13 of err_code (byte 6)."""
        return tuple(j + 1 for j in range(N_JOINTS) if self.err_code >> (8 + j) & 1)

    @property
    def comm_error_joints(self) -> tuple[int, ...]:
        """Joints (1-6) with a communication error: bits 0-5 of err_code (byte 7)."""
        return tuple(j + 1 for j in range(N_JOINTS) if self.err_code >> j & 1)

    @property
    def faults(self) -> tuple[str, ...]:
        return self.faults_except(())

    def faults_except(self, benign_angle_limit_joints: Sequence[int]) -> tuple[str, ...]:
        """:attr:`faults` without the angle-limit bits of these joints (1-6), which the caller judged benign."""
        out: list[str] = []
        if self.arm_status not in ARM_STATUS_OK:
            out.append(f"arm status: {self.arm_status_name}")
        out += [f"J{j} angle limit exceeded" for j in self.angle_limit_joints if j not in benign_angle_limit_joints]
        out += [f"J{j} communication error" for j in self.comm_error_joints]
        return tuple(out)


def encode_arm_status(st: ArmStatus) -> bytes:
    return _S_STATUS.pack(
        _u8(st.ctrl_mode, "ctrl_mode"),
        _u8(st.arm_status, "arm_status"),
        _u8(st.mode_feed, "mode_feed"),
        _u8(st.teach_status, "teach_status"),
        _u8(st.motion_status, "motion_status"),
        _u8(st.trajectory_num, "trajectory_num"),
        _fit(st.err_code, _UINT16, "err_code"),
    )


def decode_arm_status(data: bytes | bytearray) -> ArmStatus:
    _need8(data, "arm status")
    return ArmStatus(*_S_STATUS.unpack(data))


# --------------------------------------------------------------------------- firmware read (0x4AF)

FIRMWARE_REQUEST = bytes([0x01, 0, 0, 0, 0, 0, 0, 0])
_FW_RE = re.compile(rb"S-V\d{1,3}\.\d{1,3}-\d{1,3}")


def encode_firmware_request() -> bytes:
    """The 0x4AF query piper_sdk's SearchPiperFirmwareVersion sends."""
    return FIRMWARE_REQUEST


class FirmwareReply:
    """Reassembles the 0x4AF reply: the arm answers with text split over several frames.

    piper_sdk concatenates every 0x4AF payload and looks for ``S-V`` (taking 8
    bytes). The frame count and any text around the version are undocumented,
    so this searches the concatenation for ``S-V<a>.<b>-<c>``; a match that ends
    at the end of the data is only accepted once ``final`` is set (a later frame
    might continue the last number, as in ``S-V1.8-10``).
    """

    def __init__(self, max_bytes: int = 256) -> None:
        self.data = bytearray()
        self.max_bytes = max_bytes

    def feed(self, payload: bytes | bytearray) -> None:
        if len(self.data) < self.max_bytes:
            self.data += payload

    def version(self, *, final: bool = False) -> str | None:
        m = _FW_RE.search(bytes(self.data))
        if m is None:
            return None
        if m.end() == len(self.data) and not final:
            return None
        return m.group(0).decode("ascii")


def encode_firmware_reply(text: str) -> list[bytes]:
    """What a simulated arm answers: the text in 8-byte frames, the last padded with NULs."""
    raw = text.encode("ascii")
    raw += b"\x00" * (-len(raw) % 8 or 0)
    if not raw:
        raw = b"\x00" * 8
    return [raw[i : i + 8] for i in range(0, len(raw), 8)]


# --------------------------------------------------------------------------- 0x150 / 0x151

ESTOP_NONE = 0x00
ESTOP_QUICK = 0x01
ESTOP_RESUME = 0x02
MIT_FLAG_POS_VEL = 0x00
MIT_FLAG_MIT = 0xAD
MIT_FLAG_INVALID = 0xFF
INSTALL_INVALID, INSTALL_HORIZONTAL, INSTALL_SIDE_LEFT, INSTALL_SIDE_RIGHT = range(4)


@dataclass(frozen=True)
class MotionCtrl1:
    """0x150: emergency stop (0 none, 1 quick e-stop, 2 resume), trajectory control, drag-teach control."""

    emergency_stop: int = ESTOP_NONE
    track_ctrl: int = 0
    drag_teach_ctrl: int = 0


def encode_motion_ctrl_1(c: MotionCtrl1) -> bytes:
    if c.emergency_stop not in (ESTOP_NONE, ESTOP_QUICK, ESTOP_RESUME):
        raise FrameError(f"0x150 emergency_stop must be 0, 1 or 2; got {c.emergency_stop}")
    return bytes(
        [c.emergency_stop, _u8(c.track_ctrl, "track_ctrl"), _u8(c.drag_teach_ctrl, "drag_teach_ctrl"), 0, 0, 0, 0, 0]
    )


def decode_motion_ctrl_1(data: bytes | bytearray) -> MotionCtrl1:
    _need8(data, "motion ctrl 1")
    return MotionCtrl1(data[0], data[1], data[2])


@dataclass(frozen=True)
class MotionCtrl2:
    """0x151: control mode, move mode, speed %, MIT flag (0x00 pos-vel, 0xAD MIT), residence time, installation."""

    ctrl_mode: int = CTRL_MODE_CAN
    move_mode: int = MOVE_J
    speed_pct: int = 0
    mit_mode: int = MIT_FLAG_POS_VEL
    residence_time: int = 0
    installation_pos: int = INSTALL_INVALID


def encode_motion_ctrl_2(c: MotionCtrl2) -> bytes:
    if not 0 <= c.speed_pct <= 100:
        raise FrameError(f"0x151 speed_pct must be 0..100; got {c.speed_pct}")
    if c.mit_mode not in (MIT_FLAG_POS_VEL, MIT_FLAG_MIT, MIT_FLAG_INVALID):
        raise FrameError(f"0x151 mit_mode must be 0x00, 0xAD or 0xFF; got 0x{c.mit_mode:x}")
    if not 0 <= c.installation_pos <= 3:
        raise FrameError(f"0x151 installation_pos must be 0..3; got {c.installation_pos}")
    return bytes(
        [
            _u8(c.ctrl_mode, "ctrl_mode"),
            _u8(c.move_mode, "move_mode"),
            c.speed_pct,
            c.mit_mode,
            _u8(c.residence_time, "residence_time"),
            c.installation_pos,
            0,
            0,
        ]
    )


def decode_motion_ctrl_2(data: bytes | bytearray) -> MotionCtrl2:
    _need8(data, "motion ctrl 2")
    return MotionCtrl2(data[0], data[1], data[2], data[3], data[4], data[5])


def mit_mode_ctrl() -> MotionCtrl2:
    """``MotionCtrl_2(0x01, 0x04, 0, 0xAD)``: CAN control, MOVE M, MIT (the SDK's MIT demos)."""
    return MotionCtrl2(CTRL_MODE_CAN, MOVE_M, 0, MIT_FLAG_MIT)


def joint_mode_ctrl(speed_pct: int = 100) -> MotionCtrl2:
    """``MotionCtrl_2(0x01, 0x01, speed, 0x00)``: CAN control, MOVE J, position-velocity."""
    return MotionCtrl2(CTRL_MODE_CAN, MOVE_J, speed_pct, MIT_FLAG_POS_VEL)


# --------------------------------------------------------------------------- gripper command (0x159)

GRIPPER_DISABLE = 0x00
GRIPPER_ENABLE = 0x01
GRIPPER_DISABLE_CLEAR = 0x02
GRIPPER_ENABLE_CLEAR = 0x03
GRIPPER_SET_ZERO = 0xAE
GRIPPER_EFFORT_MAX_NM = 5.0


@dataclass(frozen=True)
class GripperCtrl:
    """0x159: stroke (int32 0.001 mm), effort (uint16 0.001 N·m, 0-5 N·m), status code, set-zero (0xAE)."""

    stroke_m: float
    effort_nm: float
    status_code: int = GRIPPER_ENABLE
    set_zero: int = 0x00


def encode_gripper_ctrl(c: GripperCtrl) -> bytes:
    if not 0.0 <= c.effort_nm <= GRIPPER_EFFORT_MAX_NM:
        raise FrameError(f"0x159 gripper effort {c.effort_nm} N·m outside 0..5")
    if c.status_code not in (0, 1, 2, 3):
        raise FrameError(f"0x159 status_code must be 0..3; got {c.status_code}")
    if c.set_zero not in (0x00, GRIPPER_SET_ZERO):
        raise FrameError(f"0x159 set_zero must be 0x00 or 0xAE; got 0x{c.set_zero:x}")
    return _S_GRIP_CMD.pack(
        _fit(c.stroke_m * 1e6, _INT32, "gripper stroke (0.001 mm)"),
        _fit(c.effort_nm * 1000.0, _UINT16, "gripper effort (0.001 N·m)"),
        c.status_code,
        c.set_zero,
    )


def decode_gripper_ctrl(data: bytes | bytearray) -> GripperCtrl:
    _need8(data, "gripper ctrl")
    stroke, effort, status, zero = _S_GRIP_CMD.unpack(data)
    return GripperCtrl(stroke * 1e-6, effort * 1e-3, status, zero)


# --------------------------------------------------------------------------- 0x470 / 0x471

LINKAGE_NONE = 0x00
LINKAGE_TEACH_INPUT = 0xFA  # the firmware's "leader" (teach) arm: ignores control commands
LINKAGE_MOTION_OUTPUT = 0xFC  # the normal, commandable arm
ENABLE_ALL_SDK = 0x07  # piper_sdk EnablePiper() -> EnableArm(7)
ENABLE_ALL_ALT = 0xFF  # pyAgxArm; the transmit docstring says "0xFF = all incl. gripper"
ENABLE_FLAG_DISABLE = 0x01
ENABLE_FLAG_ENABLE = 0x02


@dataclass(frozen=True)
class LinkageConfig:
    """0x470: linkage config (0xFA teach-input arm, 0xFC motion-output arm) and id offsets (0x00/0x10/0x20)."""

    linkage_config: int = LINKAGE_NONE
    feedback_offset: int = 0
    ctrl_offset: int = 0
    linkage_offset: int = 0


def encode_linkage_config(c: LinkageConfig) -> bytes:
    if c.linkage_config not in (LINKAGE_NONE, LINKAGE_TEACH_INPUT, LINKAGE_MOTION_OUTPUT):
        raise FrameError(f"0x470 linkage_config must be 0x00, 0xFA or 0xFC; got 0x{c.linkage_config:x}")
    for name in ("feedback_offset", "ctrl_offset", "linkage_offset"):
        if getattr(c, name) not in ID_OFFSETS:
            raise FrameError(f"0x470 {name} must be 0x00, 0x10 or 0x20")
    return bytes([c.linkage_config, c.feedback_offset, c.ctrl_offset, c.linkage_offset, 0, 0, 0, 0])


def decode_linkage_config(data: bytes | bytearray) -> LinkageConfig:
    _need8(data, "linkage config")
    return LinkageConfig(data[0], data[1], data[2], data[3])


@dataclass(frozen=True)
class MotorEnable:
    """0x471: motor 1-6 (7 or 0xFF: all), enable (flag 0x02) or disable (flag 0x01)."""

    motor_num: int
    enable: bool


def encode_motor_enable(c: MotorEnable) -> bytes:
    if not (1 <= c.motor_num <= 7 or c.motor_num == ENABLE_ALL_ALT):
        raise FrameError(f"0x471 motor_num must be 1..7 or 0xFF; got {c.motor_num}")
    return bytes([c.motor_num, ENABLE_FLAG_ENABLE if c.enable else ENABLE_FLAG_DISABLE, 0, 0, 0, 0, 0, 0])


def decode_motor_enable(data: bytes | bytearray) -> MotorEnable:
    _need8(data, "motor enable")
    if data[1] not in (ENABLE_FLAG_DISABLE, ENABLE_FLAG_ENABLE):
        raise FrameError(f"0x471 enable flag must be 0x01 or 0x02; got 0x{data[1]:x}")
    return MotorEnable(data[0], data[1] == ENABLE_FLAG_ENABLE)


# --------------------------------------------------------------------------- MIT (0x15A-0x15F)

MIT_P_RANGE = (-12.5, 12.5)
MIT_V_RANGE = (-45.0, 45.0)
MIT_KP_RANGE = (0.0, 500.0)
MIT_KD_RANGE = (-5.0, 5.0)
MIT_FIELDS = ("p", "v", "kp", "kd", "t")


@dataclass(frozen=True)
class MitCommand:
    """One joint's MIT command in wire units: T = kp (p - q) + kd (v - dq) + t (t before the firmware's scale)."""

    p_rad: float
    v_radps: float
    kp: float
    kd: float
    t_nm: float


@dataclass(frozen=True)
class MitRaw:
    """The unsigned field codes of one MIT frame (pos 16 bit, vel/kp/kd 12 bit, t 8 or 12 bit)."""

    pos: int
    vel: int
    kp: int
    kd: int
    t: int


@dataclass(frozen=True)
class MitEncoded:
    """An encoded MIT frame, the values it really carries (wire units) and which fields were clamped."""

    data: bytes
    sent: MitCommand
    raw: MitRaw
    clamped: tuple[str, ...] = field(default=())


def _dequant(u: int, lo: float, hi: float, bits: int) -> float:
    return u * (hi - lo) / float((1 << bits) - 1) + lo


def _quant1(x: float, lo: float, hi: float, bits: int) -> tuple[int, bool]:
    if not math.isfinite(x):
        raise FrameError("MIT field is not finite")
    clamped = x < lo or x > hi
    xc = min(max(x, lo), hi)
    u = int((xc - lo) * float((1 << bits) - 1) / (hi - lo) + MIT_CODE_EPS)  # as firmware._quantize_wire: idempotent
    return min(max(u, 0), (1 << bits) - 1), clamped


def mit_crc(b: bytes | bytearray) -> int:
    """The 4-bit CRC of the <= S-V1.8-7 layout: XOR of bytes 0-6, low nibble."""
    return (b[0] ^ b[1] ^ b[2] ^ b[3] ^ b[4] ^ b[5] ^ b[6]) & 0x0F


def pack_mit_raw(raw: MitRaw, profile: FirmwareProfile) -> bytes:
    """Bit-pack MIT codes in the profile's layout (8-bit t + CRC, or the 12-bit guess without CRC)."""
    b0 = (raw.pos >> 8) & 0xFF
    b1 = raw.pos & 0xFF
    b2 = (raw.vel >> 4) & 0xFF
    b3 = ((raw.vel & 0xF) << 4) | ((raw.kp >> 8) & 0x0F)
    b4 = raw.kp & 0xFF
    b5 = (raw.kd >> 4) & 0xFF
    if profile.mit_t_bits == 8:
        b6 = ((raw.kd & 0xF) << 4) | ((raw.t >> 4) & 0x0F)
        head = bytes((b0, b1, b2, b3, b4, b5, b6))
        b7 = ((raw.t & 0xF) << 4) | (mit_crc(head) if profile.mit_crc else 0)
        return head + bytes((b7,))
    # >= S-V1.8-8 [UNCONFIRMED guess]: 12-bit t in byte 6 low nibble + byte 7, as in the DM-J4310 MIT frame.
    b6 = ((raw.kd & 0xF) << 4) | ((raw.t >> 8) & 0x0F)
    b7 = raw.t & 0xFF
    return bytes((b0, b1, b2, b3, b4, b5, b6, b7))


def unpack_mit_raw(data: bytes | bytearray, profile: FirmwareProfile) -> tuple[MitRaw, bool]:
    """(codes, crc_ok); crc_ok is always True on a profile without CRC."""
    _need8(data, "MIT ctrl")
    pos = (data[0] << 8) | data[1]
    vel = (data[2] << 4) | (data[3] >> 4)
    kp = ((data[3] & 0x0F) << 8) | data[4]
    kd = (data[5] << 4) | (data[6] >> 4)
    if profile.mit_t_bits == 8:
        t = ((data[6] & 0x0F) << 4) | (data[7] >> 4)
        ok = (not profile.mit_crc) or (data[7] & 0x0F) == mit_crc(data)
    else:
        t = ((data[6] & 0x0F) << 8) | data[7]
        ok = True
    return MitRaw(pos, vel, kp, kd, t), ok


def _t_range(profile: FirmwareProfile) -> tuple[float, float]:
    return (-profile.mit_t_range_nm, profile.mit_t_range_nm)


def encode_mit(cmd: MitCommand, profile: FirmwareProfile) -> MitEncoded:
    """Clamp every field into its range, quantise (truncating, as the SDK does), pack; report what was clamped."""
    tr = _t_range(profile)
    pos, c_p = _quant1(cmd.p_rad, *MIT_P_RANGE, 16)
    vel, c_v = _quant1(cmd.v_radps, *MIT_V_RANGE, 12)
    kp, c_kp = _quant1(cmd.kp, *MIT_KP_RANGE, 12)
    kd, c_kd = _quant1(cmd.kd, *MIT_KD_RANGE, 12)
    t, c_t = _quant1(cmd.t_nm, *tr, profile.mit_t_bits)
    raw = MitRaw(pos, vel, kp, kd, t)
    clamped = tuple(name for name, c in zip(MIT_FIELDS, (c_p, c_v, c_kp, c_kd, c_t), strict=True) if c)
    return MitEncoded(pack_mit_raw(raw, profile), mit_from_raw(raw, profile), raw, clamped)


def mit_from_raw(raw: MitRaw, profile: FirmwareProfile) -> MitCommand:
    """What the firmware decodes from the codes (wire units)."""
    return MitCommand(
        _dequant(raw.pos, *MIT_P_RANGE, 16),
        _dequant(raw.vel, *MIT_V_RANGE, 12),
        _dequant(raw.kp, *MIT_KP_RANGE, 12),
        _dequant(raw.kd, *MIT_KD_RANGE, 12),
        _dequant(raw.t, *_t_range(profile), profile.mit_t_bits),
    )


def decode_mit(data: bytes | bytearray, profile: FirmwareProfile) -> MitCommand:
    """Decode an MIT frame the way the firmware would; :class:`FrameError` on a CRC mismatch."""
    raw, ok = unpack_mit_raw(data, profile)
    if not ok:
        raise FrameError(f"MIT frame CRC mismatch: {bytes(data).hex(' ')}")
    return mit_from_raw(raw, profile)


@dataclass(frozen=True)
class MitBatch:
    """Six joints' MIT codes from vectorised quantisation, with per-field clamp masks (rows p, v, kp, kd, t)."""

    frames: tuple[bytes, ...]
    sent: np.ndarray  # (5, 6) wire-unit values the firmware decodes
    clamped: np.ndarray  # (5, 6) bool


def encode_mit_batch(
    p_rad: np.ndarray, v_radps: np.ndarray, kp: np.ndarray, kd: np.ndarray, t_nm: np.ndarray, profile: FirmwareProfile
) -> MitBatch:
    """:func:`encode_mit` for all six joints at once (clamp, quantise, pack), returning numpy views of the result.

    The arithmetic is element for element :func:`encode_mit`'s: the SDK's ``FloatToUint``
    (``(x - min) * levels / span``) after clamping, plus ``MIT_CODE_EPS`` before truncating, as
    ``firmware.quantize_mit_torque`` does, so the codes equal :func:`encode_mit`'s and quantising a
    decoded value again gives the same code. Plain Python floats beat numpy on 30 values, and this runs
    for every arm on every control cycle.
    """
    t = profile.mit_t_range_nm
    ranges = (
        (MIT_P_RANGE[0], MIT_P_RANGE[1], 65535.0),
        (MIT_V_RANGE[0], MIT_V_RANGE[1], 4095.0),
        (MIT_KP_RANGE[0], MIT_KP_RANGE[1], 4095.0),
        (MIT_KD_RANGE[0], MIT_KD_RANGE[1], 4095.0),
        (-t, t, float((1 << profile.mit_t_bits) - 1)),
    )
    codes: list[list[int]] = []
    sent: list[list[float]] = []
    clamped: list[list[bool]] = []
    for row, ((lo, hi, levels), x) in enumerate(zip(ranges, (p_rad, v_radps, kp, kd, t_nm), strict=True)):
        values = np.asarray(x, dtype=np.float64).tolist()
        if len(values) != N_JOINTS:
            raise FrameError(f"MIT field {MIT_FIELDS[row]} needs {N_JOINTS} values, got {len(values)}")
        span = hi - lo
        cr: list[int] = []
        sr: list[float] = []
        kr: list[bool] = []
        for v in values:
            if v < lo:
                v, c = lo, True
            elif v > hi:
                v, c = hi, True
            elif v == v:  # not NaN
                c = False
            else:
                raise FrameError(f"MIT field {MIT_FIELDS[row]} is not finite")
            u = int((v - lo) * levels / span + MIT_CODE_EPS)
            if u > levels:
                u = int(levels)
            cr.append(u)
            sr.append(u * span / levels + lo)
            kr.append(c)
        codes.append(cr)
        sent.append(sr)
        clamped.append(kr)
    pos, vel, kpc, kdc, tc = codes
    t8 = profile.mit_t_bits == 8
    crc_on = profile.mit_crc
    frames = []
    for j in range(N_JOINTS):
        pj, vj, kj, dj, tj = pos[j], vel[j], kpc[j], kdc[j], tc[j]
        b0, b1, b2 = pj >> 8, pj & 0xFF, vj >> 4
        b3 = ((vj & 0xF) << 4) | (kj >> 8)
        b4, b5 = kj & 0xFF, dj >> 4
        if t8:
            b6 = ((dj & 0xF) << 4) | (tj >> 4)
            b7 = ((tj & 0xF) << 4) | (((b0 ^ b1 ^ b2 ^ b3 ^ b4 ^ b5 ^ b6) & 0x0F) if crc_on else 0)
        else:
            b6 = ((dj & 0xF) << 4) | (tj >> 8)
            b7 = tj & 0xFF
        frames.append(bytes((b0, b1, b2, b3, b4, b5, b6, b7)))
    return MitBatch(tuple(frames), np.array(sent), np.array(clamped))
