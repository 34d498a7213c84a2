"""The rig config: which physical device sits on which bus or port, with its ids, signs and offsets.

One file describes the paper's rig for both hosts: the
robot (two PiPER followers, the Ranger Mini V3 base, the SLAMTEC C1 lidar, three
RealSense cameras) and the operator station (three DM-J4310 pedal motors and two
PiPER leaders). Load it with ``tripilot.shared.config.load(RigConfig, path)``;
``tripilot doctor --rig path`` checks it against the machine.

Items the protocol reference marks [UNCONFIRMED] or [NOT FOUND] are settings
here, never constants, so a lab can correct them without code changes:
``RangerConfig.base_timeout_s`` (the base's own 0x111 receive timeout),
``LidarConfig.angle_direction`` (the C1's angular direction),
``LidarConfig.scan_mode`` (whether DenseBoost exists on the C1),
``LidarConfig.motor_control`` (DTR line or SET_MOTOR_PWM),
``PiperArmConfig.enable_all_code`` (0x471's "all motors" code),
``PiperArmConfig.trust_unconfirmed_mit`` (the MIT layout of firmware >= S-V1.8-8),
``PiperArmConfig.trust_unconfirmed_shared_bus`` (two arms on one bus: 0x251-0x266 and
0x4AF are not moved by the 0x470 id offset, and whether the MIT ids move is unconfirmed),
``PiperArmConfig.low_speed_timeout_s`` (the 0x261-0x266 rate) and
``DamiaoMotorConfig.can_timeout_s`` (register 9; its factory default is not known).

A table missing from the file keeps the field's default (e.g. the left follower
on ``can_left``, the base on ``can_base`` at 500 kbit/s). Validation refuses two
devices that would collide on one bus (same interface and CAN ids, the same
interface at two bitrates, or two PiPERs on one bus without the explicit opt-in),
with the fix in the message.

:func:`example_rig_text` is the example rig, ``rig_example.toml`` next to this module:
the only copy, shipped inside the package, so ``tripilot doctor --example-rig > rig.toml``
writes one to edit on any host, and ``tripilot doctor`` without ``--rig`` checks it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from importlib import resources
from typing import Literal

import numpy as np

from ..config import setting
from ..description import ROBOT
from ..errors import ConfigError

PIPER_BITRATE = 1_000_000
DAMIAO_BITRATE = 1_000_000
RANGER_BITRATE = 500_000
C1_BAUDRATE = 460_800

#: PiPER 0x470 feedback/control id offsets (hardware-protocols §1.13).
PIPER_ID_OFFSETS = (0x00, 0x10, 0x20)
#: Where a camera can be rigidly mounted; wrist cameras ride on the gripper (TCP) frame.
CAMERA_PARENTS = ("base", "left_gripper", "right_gripper")
#: 0x471 "all motors" codes in use: 7 (piper_sdk EnablePiper) and 0xFF (pyAgxArm); hardware-protocols §1.8.
PIPER_ENABLE_ALL_CODES = (7, 0xFF)
#: Register 9 (TIMEOUT) counts in 50 us units (hardware-protocols §2.7).
DAMIAO_TIMEOUT_UNIT_S = 50e-6
#: The example rig, shipped in the package (package data; there is no second copy in the repository).
EXAMPLE_RIG_RESOURCE = "rig_example.toml"


def example_rig_text() -> str:
    """The example rig file shipped in the package: ``tripilot doctor --example-rig > rig.toml``."""
    return resources.files(__package__).joinpath(EXAMPLE_RIG_RESOURCE).read_text(encoding="utf-8")


def load_example_rig() -> RigConfig:
    """The example rig file, parsed and validated like any rig file."""
    from ..config import load

    with resources.as_file(resources.files(__package__).joinpath(EXAMPLE_RIG_RESOURCE)) as path:
        return load(RigConfig, path, label=f"example rig ({EXAMPLE_RIG_RESOURCE}, shipped in the package)")


def _check_unit_signs(path: str, signs: tuple[float, ...]) -> None:
    for i, s in enumerate(signs):
        if s not in (1.0, -1.0):
            raise ConfigError(f"{path}[{i}]: {s} must be 1 or -1")


@dataclass(frozen=True)
class CanBusConfig:
    """One CAN interface as python-can opens it."""

    interface: str = setting("socketcan", "python-can interface: socketcan, virtual, slcan, pcan, gs_usb, ...")
    channel: str = setting("can0", "Interface channel, e.g. can0 or a udev-stable name like can_left")
    bitrate: int = setting(
        PIPER_BITRATE,
        "Bus bitrate (PiPER and DM-J4310 1 Mbit/s, Ranger 500 kbit/s)",
        min=10_000,
        max=1_000_000,
        unit="bit/s",
    )


@dataclass(frozen=True)
class PiperArmConfig:
    """One PiPER arm (leader or follower) on its own CAN interface."""

    bus: CanBusConfig = setting(CanBusConfig(), "The arm's CAN interface")
    firmware_override: str = setting(
        "",
        "Firmware version to assume, e.g. S-V1.8-2 ('' = read it from the arm with 0x4AF); decides MIT torque scaling",
    )
    joint_signs: tuple[float, float, float, float, float, float] = setting(
        (1.0, 1.0, 1.0, 1.0, 1.0, 1.0), "Per-joint sign from the arm's wire convention to the model's (1 or -1)"
    )
    joint_offsets_rad: tuple[float, float, float, float, float, float] = setting(
        (0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
        "Per-joint offset added after the sign: q_model = sign*q_wire + offset",
        unit="rad",
    )
    id_offset: int = setting(
        0, "0x470 id offset the arm was configured with: 0, 16 (0x10) or 32 (0x20)", min=0, max=0x20
    )
    mode: Literal["mit", "position"] = setting(
        "mit", "Follower tracking: 'mit' (wire kp/kd from the robot service) or 'position' (firmware MOVE J)"
    )
    position_speed_pct: int = setting(100, "Speed percent for position mode (0x151 byte 2)", min=1, max=100)
    feedback_timeout_s: float = setting(
        0.08,
        "No joint (0x2A5-0x2A7) or driver (0x251-0x256) feedback for this long is a fault; with the 5 ms "
        "supervisor poll a silent arm is reported within 100 ms",
        min=0.01,
        max=2.0,
        unit="s",
    )
    low_speed_timeout_s: float = setting(
        0.5,
        "A joint whose 0x261-0x266 frame (enable bit6, driver status) is older than this reads as disabled "
        "[their rate is NOT FOUND; the simulator sends 50-200 Hz]",
        min=0.02,
        max=5.0,
        unit="s",
    )
    enable_all_code: int = setting(
        7,
        "0x471 'all motors' code: 7 (piper_sdk EnablePiper) or 255 (0xFF, pyAgxArm) [UNCONFIRMED which one the "
        "firmware wants; if enable never confirms, try the other]",
        min=7,
        max=255,
    )
    trust_unconfirmed_mit: bool = setting(
        False,
        "Allow MIT control on firmware >= S-V1.8-8, whose 12-bit torque frame layout is [UNCONFIRMED] "
        "(the documented guess is used)",
    )
    trust_unconfirmed_shared_bus: bool = setting(
        False,
        "Allow this arm on a bus shared with another PiPER (distinct id_offset): 0x251-0x266 and 0x4AF are not "
        "moved by the id offset and whether the MIT ids 0x15A-0x15F move is [UNCONFIRMED]; set it on both arms",
    )
    command_rate_hz: float = setting(
        200.0, "Follower command rate (0x151 + six MIT frames, or 0x151 + 0x155-0x157)", min=20.0, max=1000.0, unit="Hz"
    )
    gripper_effort_nm: float = setting(
        1.0, "Gripper effort limit sent with each gripper command (0x159)", min=0.0, max=5.0, unit="N·m"
    )
    disable_on_close: bool = setting(
        False, "Disable the motors when the service stops (a disabled PiPER is limp and sinks); false: keep holding"
    )
    start_max_deviation_rad: float = setting(
        0.35,
        "Follower refuses to start tracking when a target differs more than this from the measured pose",
        min=0.0,
        max=math.pi,
        unit="rad",
    )
    start_ramp_time_s: float = setting(
        1.0,
        "Follower blends from its measured pose to the first accepted target over this time",
        min=0.0,
        max=10.0,
        unit="s",
    )

    def validate(self) -> None:
        _check_unit_signs("joint_signs", self.joint_signs)
        if self.id_offset not in PIPER_ID_OFFSETS:
            raise ConfigError(f"id_offset: {self.id_offset} must be one of 0, 16 (0x10) or 32 (0x20)")
        if self.enable_all_code not in PIPER_ENABLE_ALL_CODES:
            raise ConfigError(f"enable_all_code: {self.enable_all_code} must be 7 (piper_sdk) or 255 (0xFF, pyAgxArm)")

    @property
    def firmware(self) -> str | None:
        return self.firmware_override or None


@dataclass(frozen=True)
class DamiaoMotorConfig:
    """One DM-J4310-2EC pedal motor. p/v/t_max must equal the motor's PMAX/VMAX/TMAX registers 21-23."""

    motor_id: int = setting(1, "ESC_ID (register 8): the id the motor receives on", min=1, max=0x7FE)
    feedback_id: int = setting(0x11, "MST_ID (register 7): the id the motor replies with", min=0, max=0x7FE)
    sign: float = setting(1.0, "Sign from the motor's angle to the pedal axis (1 or -1)")
    offset_rad: float = setting(0.0, "Pedal axis zero in motor angle: q_axis = sign*(q_motor - offset)", unit="rad")
    p_max: float = setting(12.5, "MIT position range +-p_max (register 21, PMAX) [rad]", min=0.1, max=100.0)
    v_max: float = setting(30.0, "MIT velocity range +-v_max (register 22, VMAX) [rad/s]", min=0.1, max=200.0)
    t_max: float = setting(10.0, "MIT torque range +-t_max (register 23, TMAX) [N·m]", min=0.1, max=200.0)
    can_timeout_s: float = setting(
        0.1,
        "The motor's own CAN timeout, written to register 9 (50 us units) at connect and read back: with no "
        "command for this long the motor disables itself (limp, error 0xD), also while the host or its bus is "
        "down; 0 = off [factory default NOT FOUND]",
        min=0.0,
        max=10.0,
        unit="s",
    )
    travel_rad: float = setting(
        1.0,
        "Pedal axis travel from its zero (+-, after sign and offset): feedback beyond it (plus 0.05 rad) is "
        "rejected as corrupt; 0 = only the +-p_max wire range",
        min=0.0,
        max=100.0,
        unit="rad",
    )

    def validate(self) -> None:
        _check_unit_signs("sign", (self.sign,))
        if 0.0 < self.can_timeout_s < DAMIAO_TIMEOUT_UNIT_S:
            raise ConfigError(f"can_timeout_s: {self.can_timeout_s} s rounds to 0 (off) in 50 us units; use 0 for off")

    @property
    def can_timeout_units(self) -> int:
        """``can_timeout_s`` in register 9's 50 us units."""
        return round(self.can_timeout_s / DAMIAO_TIMEOUT_UNIT_S)


@dataclass(frozen=True)
class RangerConfig:
    """The AgileX Ranger Mini V3 base (AgileX CAN protocol V2, hardware-protocols §3)."""

    enabled: bool = setting(True, "Drive the base (false: arms-only bring-up)")
    bus: CanBusConfig = setting(
        CanBusConfig(channel="can_base", bitrate=RANGER_BITRATE), "The base's CAN interface (500 kbit/s)"
    )
    command_rate_hz: float = setting(
        100.0,
        "0x111 send rate; ugv_sdk: must be >= 50 Hz, so 100 Hz leaves room for a late tick (60 Hz at least)",
        min=60.0,
        max=200.0,
        unit="Hz",
    )
    timeout_s: float = setting(
        0.2,
        "Upstream deadline: set_twist not called for this long sends zero velocity; must be below base_timeout_s",
        min=0.02,
        max=2.0,
        unit="s",
    )
    base_timeout_s: float = setting(
        0.5,
        "The base's own 0x111 receive timeout [UNCONFIRMED for V3: 500 ms on its V2 siblings]; the simulated "
        "base uses it, and timeout_s must be below it so the driver's zero always comes first",
        min=0.05,
        max=5.0,
        unit="s",
    )
    feedback_timeout_s: float = setting(
        0.15, "No 0x211/0x221 for this long is a fault (the base streams them every 20 ms)", min=0.04, max=2.0, unit="s"
    )
    connect_timeout_s: float = setting(
        2.0, "How long connect() waits for CAN command mode", min=0.1, max=30.0, unit="s"
    )
    max_linear_mps: float = setting(1.5, "Speed limit (ranger_ros2 RangerMiniV3Params)", min=0.0, max=3.0, unit="m/s")
    max_angular_radps: float = setting(4.8, "Spin-mode yaw-rate clamp (ranger_ros2)", min=0.0, max=6.0, unit="rad/s")
    max_steer_parallel_rad: float = setting(
        1.570, "Parallel-mode steer clamp (ranger_ros2)", min=0.0, max=1.5708, unit="rad"
    )
    max_steer_inner_rad: float = setting(
        0.6981, "Dual-Ackermann inner-wheel steer clamp (ranger_ros2)", min=0.0, max=1.2, unit="rad"
    )
    track_m: float = setting(0.364, "Wheel track (ranger_ros2 RangerMiniV3Params)", min=0.1, max=1.0, unit="m")
    wheelbase_m: float = setting(0.494, "Wheelbase (ranger_ros2 RangerMiniV3Params)", min=0.1, max=1.0, unit="m")
    min_turn_radius_m: float = setting(
        0.47644,
        "Below this turn radius v/w the base spins in place instead of dual-Ackermann",
        min=0.0,
        max=5.0,
        unit="m",
    )
    accel_mps2: float = setting(
        1.0, "Ramp rate of the sent speed (mode switches, staleness stops)", min=0.05, max=10.0, unit="m/s²"
    )
    alpha_radps2: float = setting(3.0, "Ramp rate of the sent spin rate", min=0.05, max=20.0, unit="rad/s²")
    stopped_linear_mps: float = setting(
        0.005, "0x221 |linear| below this counts as stopped", min=0.0, max=0.5, unit="m/s"
    )
    stopped_angular_radps: float = setting(
        0.008, "0x221 |angular| below this counts as stopped", min=0.0, max=1.0, unit="rad/s"
    )
    deadband_mps: float = setting(
        0.005, "Twist components below this are treated as zero", min=0.0, max=0.2, unit="m/s"
    )
    deadband_radps: float = setting(0.01, "Yaw rates below this are treated as zero", min=0.0, max=0.5, unit="rad/s")
    mode_switch_timeout_s: float = setting(
        3.0, "Stop, 0x141 and 0x291 confirmation must finish within this time", min=0.2, max=30.0, unit="s"
    )

    def validate(self) -> None:
        if self.timeout_s >= self.base_timeout_s:
            raise ConfigError(
                f"timeout_s {self.timeout_s:g} s must be below base_timeout_s {self.base_timeout_s:g} s (the base's "
                "own 0x111 receive timeout): the driver's staleness stop has to come first; lower timeout_s"
            )
        if 2.0 / self.command_rate_hz >= self.base_timeout_s:
            raise ConfigError(
                f"command_rate_hz {self.command_rate_hz:g} Hz is too slow for base_timeout_s {self.base_timeout_s:g} s"
            )


@dataclass(frozen=True)
class LidarConfig:
    """The SLAMTEC RPLIDAR C1 on a USB serial adapter (hardware-protocols §4)."""

    enabled: bool = setting(True, "Use the lidar")
    port: str = setting("/dev/rplidar", "Serial device (a udev symlink by USB serial is stable across replugs)")
    baudrate: int = setting(C1_BAUDRATE, "UART rate; the C1's native rate is 460800", min=9600, max=3_000_000)
    scan_mode: Literal["standard", "dense"] = setting(
        "standard",
        "'standard' (SCAN 0x20, 5-byte nodes; the official default) or 'dense' (EXPRESS_SCAN, 0x85 "
        "capsules) [UNCONFIRMED whether the C1 offers DenseBoost]",
    )
    angle_direction: Literal["cw", "ccw"] = setting(
        "cw", "Direction the reported angle grows, seen from above [NOT FOUND for the C1; RPLIDARs are clockwise]"
    )
    motor_control: Literal["auto", "dtr", "pwm"] = setting(
        "auto", "Motor start: 'auto' asks GET_ACC_BOARD_FLAG like the SDK, else the DTR line or SET_MOTOR_PWM"
    )
    motor_pwm: int = setting(660, "SET_MOTOR_PWM value (the SDK's DEFAULT_MOTOR_PWM)", min=0, max=1023)
    mount_x_m: float = setting(ROBOT.lidar.mount.x_m, "Lidar origin in the base frame, x", unit="m")
    mount_y_m: float = setting(ROBOT.lidar.mount.y_m, "Lidar origin in the base frame, y", unit="m")
    mount_yaw_rad: float = setting(
        ROBOT.lidar.mount.yaw_rad, "Yaw of the lidar's 0-degree mark in the base frame", unit="rad"
    )
    range_min_m: float = setting(0.05, "Closer returns are invalid (C1 spec)", min=0.0, max=1.0, unit="m")
    range_max_m: float = setting(
        12.0, "Farther returns are invalid (C1 spec, 70 % reflectivity)", min=1.0, max=40.0, unit="m"
    )
    stall_timeout_s: float = setting(
        0.5, "No scan nodes for this long is a stall: restart the scan", min=0.1, max=10.0, unit="s"
    )
    connect_timeout_s: float = setting(1.0, "Per-request answer timeout at connect", min=0.05, max=10.0, unit="s")
    min_points_per_revolution: int = setting(
        50, "A revolution with fewer valid-or-invalid nodes is dropped as partial", min=1, max=10000
    )


@dataclass(frozen=True)
class CameraConfig:
    """One RealSense camera (D435 head, D405 wrists), opened by serial number."""

    name: str = setting("head", "Camera name in CameraFrame messages (head, left_wrist, right_wrist)")
    serial: str = setting("", "Serial number printed on the camera (rs-enumerate-devices); '' = the only one")
    model: Literal["d435", "d405"] = setting("d435", "Camera model, for the doctor's checks")
    width: int = setting(640, "Colour and depth width (depth is aligned to colour)", min=16, max=4096, unit="px")
    height: int = setting(480, "Colour and depth height", min=16, max=4096, unit="px")
    fps: int = setting(30, "Frame rate of both streams", min=1, max=90, unit="Hz")
    depth: bool = setting(True, "Also stream depth aligned to colour")
    required: bool = setting(True, "false: a missing camera is logged once and left out instead of failing")
    frame_timeout_ms: int = setting(
        200, "wait_for_frames timeout; a late frame is a fault, never a hang", min=10, max=5000, unit="ms"
    )
    reopen_after_s: float = setting(
        1.0,
        "No frames for this long (an unplug): stop the pipeline and reopen the camera, with backoff, until it is back",
        min=0.05,
        max=60.0,
        unit="s",
    )
    parent: str = setting("base", "Frame the extrinsics are given in: base, left_gripper or right_gripper")
    xyz_m: tuple[float, float, float] = setting((0.0, 0.0, 0.0), "Camera origin in the parent frame", unit="m")
    rpy_rad: tuple[float, float, float] = setting(
        (0.0, 0.0, 0.0), "Camera orientation in the parent frame (OpenCV optical axes; R = Rz*Ry*Rx)", unit="rad"
    )

    def validate(self) -> None:
        if self.parent not in CAMERA_PARENTS:
            raise ConfigError(f"parent: {self.parent!r} is not one of {', '.join(CAMERA_PARENTS)}")
        if not self.name:
            raise ConfigError("name: must not be empty")


def _rpy_of(R: np.ndarray) -> tuple[float, float, float]:
    """Inverse of R = Rz(yaw) Ry(pitch) Rx(roll)."""
    pitch = math.asin(max(-1.0, min(1.0, -float(R[2, 0]))))
    return (math.atan2(float(R[2, 1]), float(R[2, 2])), pitch, math.atan2(float(R[1, 0]), float(R[0, 0])))


def _camera_default(name: str, serial_hint: str) -> CameraConfig:
    """Extrinsics as the robot description places the camera (until a calibration replaces them)."""
    spec = ROBOT.camera(name)
    parent = "base" if spec.parent == "mast" else f"{spec.side}_gripper"
    xyz = tuple(float(v) for v in spec.pos_m)
    return CameraConfig(
        name=name,
        serial=serial_hint,
        model="d435" if spec.model.lower() == "d435" else "d405",
        parent=parent,
        xyz_m=(xyz[0], xyz[1], xyz[2]),
        rpy_rad=_rpy_of(spec.R_parent_cv),
    )


def _default_cameras() -> tuple[CameraConfig, ...]:
    return tuple(_camera_default(n, "") for n in ("head", "left_wrist", "right_wrist"))


def _check_can_sharing(devices: dict[str, tuple[CanBusConfig, int, PiperArmConfig | None]], table: str) -> None:
    """Two devices on one interface must agree on the bitrate and must not share CAN ids.

    Two PiPERs with distinct id offsets also need ``trust_unconfirmed_shared_bus`` on both: the 0x470 offset
    does not move the driver frames 0x251-0x266 or the firmware read 0x4AF, so their frames would mix.
    """
    seen: dict[tuple[str, str], tuple[str, CanBusConfig, int, PiperArmConfig | None]] = {}
    for name, (bus, id_space, arm) in devices.items():
        key = (bus.interface, bus.channel)
        if key not in seen:
            seen[key] = (name, bus, id_space, arm)
            continue
        other, other_bus, other_space, other_arm = seen[key]
        where = f"{name}.bus and {other}.bus are both {bus.interface}:{bus.channel}"
        if other_bus.bitrate != bus.bitrate:
            raise ConfigError(f"{where} but at {bus.bitrate} vs {other_bus.bitrate} bit/s: give each its own interface")
        if other_space == id_space:
            raise ConfigError(
                f"{where} with the same CAN ids: give each its own interface (or a distinct PiPER id_offset)"
            )
        if arm is not None and other_arm is not None:
            missing = [n for n, a in ((other, other_arm), (name, arm)) if not a.trust_unconfirmed_shared_bus]
            if missing:
                raise ConfigError(
                    f"{where}: two PiPERs on one bus are refused because the 0x470 id offset does not move the "
                    "driver feedback 0x251-0x266 or the firmware read 0x4AF (and whether it moves the MIT ids "
                    "0x15A-0x15F is [UNCONFIRMED]), so their frames would mix; give each arm its own interface, "
                    "or accept that with trust_unconfirmed_shared_bus = true in "
                    + " and ".join(f"[{table}.{n}]" for n in missing)
                )


@dataclass(frozen=True)
class RobotRigConfig:
    """Everything on the robot: two followers, the base, the lidar and the cameras."""

    left_follower: PiperArmConfig = setting(PiperArmConfig(bus=CanBusConfig(channel="can_left")), "Left follower PiPER")
    right_follower: PiperArmConfig = setting(
        PiperArmConfig(bus=CanBusConfig(channel="can_right")), "Right follower PiPER"
    )
    base: RangerConfig = setting(RangerConfig(), "Ranger Mini V3 base")
    lidar: LidarConfig = setting(LidarConfig(), "SLAMTEC C1 lidar")
    cameras: tuple[CameraConfig, ...] = setting(_default_cameras(), "RealSense cameras ([[robot.cameras]] tables)")

    def validate(self) -> None:
        devices: dict[str, tuple[CanBusConfig, int, PiperArmConfig | None]] = {
            "left_follower": (self.left_follower.bus, self.left_follower.id_offset, self.left_follower),
            "right_follower": (self.right_follower.bus, self.right_follower.id_offset, self.right_follower),
        }
        if self.base.enabled:
            devices["base"] = (self.base.bus, -1, None)
        _check_can_sharing(devices, "robot")
        names = [c.name for c in self.cameras]
        dupes = sorted({n for n in names if names.count(n) > 1})
        if dupes:
            raise ConfigError(f"cameras: name {dupes[0]!r} is used twice")
        serials = [c.serial for c in self.cameras if c.serial]
        dup_serials = sorted({s for s in serials if serials.count(s) > 1})
        if dup_serials:
            raise ConfigError(f"cameras: serial {dup_serials[0]!r} is used twice")


def _default_pedal_motors() -> tuple[DamiaoMotorConfig, DamiaoMotorConfig, DamiaoMotorConfig]:
    return (
        DamiaoMotorConfig(motor_id=0x01, feedback_id=0x11),
        DamiaoMotorConfig(motor_id=0x02, feedback_id=0x12),
        DamiaoMotorConfig(motor_id=0x03, feedback_id=0x13),
    )


@dataclass(frozen=True)
class StationRigConfig:
    """Everything at the operator station: the pedal's three motors and the two leaders."""

    pedal_bus: CanBusConfig = setting(CanBusConfig(channel="can_pedal"), "The pedal motors' CAN interface")
    pedal_motors: tuple[DamiaoMotorConfig, DamiaoMotorConfig, DamiaoMotorConfig] = setting(
        _default_pedal_motors(), "Pedal motors for the axes x, y, yaw, in that order"
    )
    left_leader: PiperArmConfig = setting(PiperArmConfig(bus=CanBusConfig(channel="can_left_leader")), "Left leader")
    right_leader: PiperArmConfig = setting(PiperArmConfig(bus=CanBusConfig(channel="can_right_leader")), "Right leader")

    def validate(self) -> None:
        ids = [m.motor_id for m in self.pedal_motors]
        fb = [m.feedback_id for m in self.pedal_motors]
        if len(set(ids)) != 3:
            raise ConfigError(f"pedal_motors: motor_id values {ids} must be distinct")
        if len(set(fb)) != 3:
            raise ConfigError(f"pedal_motors: feedback_id values {fb} must be distinct")
        clash = sorted(set(ids) & set(fb))
        if clash:
            raise ConfigError(f"pedal_motors: id {clash[0]:#x} is both a motor_id and a feedback_id")
        _check_can_sharing(
            {
                "left_leader": (self.left_leader.bus, self.left_leader.id_offset, self.left_leader),
                "right_leader": (self.right_leader.bus, self.right_leader.id_offset, self.right_leader),
                "pedal": (self.pedal_bus, -1, None),
            },
            "station",
        )


@dataclass(frozen=True)
class RigConfig:
    """The whole rig: the ``[robot...]`` and ``[station...]`` tables of a rig file (see rig_example.toml)."""

    robot: RobotRigConfig = setting(RobotRigConfig(), "The robot's devices")
    station: StationRigConfig = setting(StationRigConfig(), "The operator station's devices")
