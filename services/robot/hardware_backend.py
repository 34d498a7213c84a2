"""The robot on real hardware (or on simulated firmware that speaks the same bytes).

:class:`HardwareBackend` implements :class:`~.backend.RobotBackend`,
:class:`~.backend.LidarSource` and :class:`~.backend.CameraSource` by composing
two :class:`~tripilot.shared.hardware.piper.PiperArm` followers, a
:class:`~tripilot.shared.hardware.ranger.RangerBase`, a
:class:`~tripilot.shared.hardware.rplidar.C1Lidar` and
:class:`~tripilot.shared.hardware.realsense.RealSenseCameras`.

* Arms: ``step`` sends each follower its command at ``command_rate_hz``: in
  ``mit`` mode the robot service's targets with its wire gains (kp, kd as the
  PiPER MIT fields carry them), in ``position`` mode the firmware's MOVE J to
  the target pose. The gripper goes out at 50 Hz.
* Start-up safety net (per arm, on top of the robot service's own ramp): after
  connecting, and after any fault, a follower holds its measured pose and
  accepts a first target only if no joint is more than
  ``start_max_deviation_rad`` from where the arm is; otherwise it refuses with
  a :class:`~tripilot.shared.errors.SafetyError` message in the faults and keeps
  holding. An accepted first target is blended in from the measured pose over
  ``start_ramp_time_s``.
* Safe state on every fault (any arm, the base, the lidar, a required camera):
  the base gets zero velocity and both arms hold their measured pose until the
  fault clears; the faults appear in :attr:`RobotSample.faults`.

:func:`build_hardware_backend` with ``simulated=True`` creates python-can
virtual channels and a pseudo-terminal and starts SimPiperFirmware x2,
SimRanger and SimC1 in this process, so ``tripilot robot --hardware sim-can``
runs the full robot service on the real drivers. The rig's unconfirmed-item
settings reach the drivers and the simulators alike (``trust_unconfirmed_mit``,
``enable_all_code``, ``low_speed_timeout_s`` per arm; ``base_timeout_s`` is the
simulated base's receive timeout). The simulated lidar sees a
5 m x 4 m room from wherever the simulated base has driven. Feedback deadlines
are relaxed to :data:`SIM_FEEDBACK_TIMEOUT_S` there (see its comment).
"""

from __future__ import annotations

import dataclasses
import itertools
import logging
import math
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from tripilot.shared.description import (
    ARM_JOINT_NAMES,
    GRIPPER_NAMES,
    PIPER,
    ROBOT,
    T_base_armbase,
    arm_link_poses,
)
from tripilot.shared.errors import DeviceError, SafetyError
from tripilot.shared.hardware.canbus import open_bus
from tripilot.shared.hardware.piper import PiperArm, PiperFeedback, SimPiperFirmware
from tripilot.shared.hardware.ranger import RangerBase, SimRanger, SimRangerConfig
from tripilot.shared.hardware.realsense import RealSenseCameras
from tripilot.shared.hardware.rig import CanBusConfig, PiperArmConfig, RobotRigConfig
from tripilot.shared.hardware.rplidar import C1Lidar, SimC1, SimC1Config, room_world
from tripilot.shared.hardware.rplidar.sim import lidar_pose_in_world
from tripilot.shared.messages import Pose2D, Twist2D

from .backend import ArmTargets, CameraImage, LidarInfo, LidarRevolution, RobotSample, RobotSpec

log = logging.getLogger(__name__)

SIDES = ("left", "right")
#: Holding gains before the robot service sent any (AgileX's MIT reference values, wire units).
HOLD_KP = 10.0
HOLD_KD = 0.8
_GRIPPER_PERIOD_S = 0.02
#: The simulated base starts in the middle of the simulated room.
SIM_START_POSE = (2.5, 2.0, 0.0)
#: Feedback deadlines on simulated buses are at least this: the simulated firmware shares this process (and its
#: GIL) with the robot service, so on a loaded 2-core host its frames can stall for 300 ms without any real fault
#: (seen in CI: "no right_follower driver feedback for 302 ms"). Real buses keep the rig's own deadlines.
SIM_FEEDBACK_TIMEOUT_S = 0.6


@dataclass
class _Follower:
    """One follower's start-up guard and command state (guarded by the backend's lock)."""

    side: str
    cfg: PiperArmConfig
    arm: PiperArm
    state: str = "idle"  # idle (holding) | refused | ramping | tracking
    hold_q: np.ndarray = field(default_factory=lambda: np.zeros(6))
    ramp_q0: np.ndarray = field(default_factory=lambda: np.zeros(6))
    ramp_t0: float = 0.0
    q: np.ndarray = field(default_factory=lambda: np.zeros(6))
    dq: np.ndarray = field(default_factory=lambda: np.zeros(6))
    kp: np.ndarray = field(default_factory=lambda: np.full(6, HOLD_KP))
    kd: np.ndarray = field(default_factory=lambda: np.full(6, HOLD_KD))
    tau: np.ndarray = field(default_factory=lambda: np.zeros(6))
    gripper_m: float | None = None
    refusal: SafetyError | None = None
    last_send_s: float = -math.inf
    last_gripper_s: float = -math.inf
    refusals: int = 0

    @property
    def label(self) -> str:
        return f"{self.side} follower"

    def hold(self, measured_q: np.ndarray) -> None:
        """Back to holding the measured pose; the next target must pass the start check again."""
        self.state = "idle"
        self.refusal = None
        self.hold_q = np.array(measured_q, dtype=np.float64)

    def set_target(
        self,
        q: np.ndarray,
        dq: np.ndarray,
        kp: np.ndarray,
        kd: np.ndarray,
        tau: np.ndarray,
        gripper_m: float,
        measured_q: np.ndarray,
        now: float,
    ) -> None:
        self.q, self.dq, self.kp, self.kd, self.tau = q, dq, kp, kd, tau
        self.gripper_m = gripper_m
        if self.state not in ("idle", "refused"):
            return
        dev = np.abs(q - measured_q)
        j = int(np.argmax(dev))
        limit = self.cfg.start_max_deviation_rad
        if dev[j] > limit:
            text = (
                f"{self.label}: refused to start tracking: the target for J{j + 1} is {dev[j]:.2f} rad from the "
                f"measured pose (limit {limit:.2f} rad, robot.{self.side}_follower.start_max_deviation_rad); "
                "bring the leader to the follower's pose"
            )
            if self.state != "refused":
                log.warning("%s", text)
                self.refusals += 1
            self.state = "refused"
            self.refusal = SafetyError(text)
            return
        if self.state == "refused":
            log.info("%s: target within %.2f rad of the measured pose again: tracking", self.label, limit)
        self.refusal = None
        self.state = "ramping"
        self.ramp_q0 = np.array(measured_q, dtype=np.float64)
        self.ramp_t0 = now

    def command(self, now: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        zeros = np.zeros(6)
        if self.state in ("idle", "refused"):
            return self.hold_q, zeros, self.kp, self.kd, zeros
        if self.state == "ramping":
            T = self.cfg.start_ramp_time_s
            s = 1.0 if T <= 0 else min(1.0, (now - self.ramp_t0) / T)
            if s >= 1.0:
                self.state = "tracking"
                log.info("%s: start ramp done: tracking", self.label)
            else:
                w = 0.5 - 0.5 * math.cos(math.pi * s)
                return self.ramp_q0 + w * (self.q - self.ramp_q0), w * self.dq, self.kp, self.kd, w * self.tau
        return self.q, self.dq, self.kp, self.kd, self.tau


@dataclass
class SimulatedRig:
    """The simulated firmware a ``simulated=True`` backend runs in this process (for tests and fault drills)."""

    left: SimPiperFirmware
    right: SimPiperFirmware
    base: SimRanger | None
    lidar: SimC1 | None
    channels: dict[str, str]

    def close(self) -> None:
        for dev in (self.lidar, self.base, self.left, self.right):
            if dev is not None:
                try:
                    dev.close()
                except Exception:  # a closing simulator must not mask the real shutdown
                    log.exception("closing simulated device failed")


def robot_spec(rig: RobotRigConfig) -> RobotSpec:
    """What the hardware backend drives: the description's arms, limited by the rig's base settings."""
    base = ROBOT.base
    return RobotSpec(
        arm_joint_names=ARM_JOINT_NAMES,
        gripper_names=GRIPPER_NAMES,
        arm_q_min_rad=np.tile(PIPER.q_min_rad, 2),
        arm_q_max_rad=np.tile(PIPER.q_max_rad, 2),
        arm_dq_max_radps=np.tile(PIPER.dq_max_radps, 2),
        arm_tau_max_nm=np.tile(PIPER.tau_max_nm, 2),
        gripper_min_m=PIPER.gripper_min_m,
        gripper_max_m=PIPER.gripper_max_m,
        base_v_max_mps=min(base.v_max_mps, rig.base.max_linear_mps),
        base_w_max_radps=min(base.w_max_radps, rig.base.max_angular_radps),
        base_a_max_mps2=min(base.a_max_mps2, rig.base.accel_mps2),
        base_alpha_max_radps2=min(base.alpha_max_radps2, rig.base.alpha_radps2),
        footprint=base.footprint,
    )


class HardwareBackend:
    """Two PiPER followers, the Ranger base, the C1 lidar and RealSense cameras behind the backend seam."""

    def __init__(self, rig: RobotRigConfig, *, name: str = "hardware", sim: SimulatedRig | None = None) -> None:
        self.rig = rig
        self.name = name
        self.sim = sim
        self.spec = robot_spec(rig)
        lc = rig.lidar
        self.lidar_info = LidarInfo(
            mount=Pose2D(x_m=lc.mount_x_m, y_m=lc.mount_y_m, yaw_rad=lc.mount_yaw_rad),
            range_min_m=lc.range_min_m,
            range_max_m=lc.range_max_m,
            rate_hz=10.0,
        )
        self._lock = threading.Lock()
        self._followers: dict[str, _Follower] = {}
        self.base: RangerBase | None = RangerBase(rig.base) if rig.base.enabled else None
        self.lidar: C1Lidar | None = C1Lidar(rig.lidar) if rig.lidar.enabled else None
        self.cameras = RealSenseCameras(rig.cameras, parent_pose=self._parent_pose)
        self._camera_required = {c.name: c.required for c in rig.cameras}
        self._safe = False
        self._safe_reason = ""
        self.safe_events = 0
        self._connected = False
        self._last_fb: dict[str, PiperFeedback] = {}
        self._last_warnings: tuple[str, ...] = ()

    # ------------------------------------------------------------------ lifecycle

    @property
    def camera_names(self) -> tuple[str, ...]:
        names: tuple[str, ...] = self.cameras.camera_names
        return names

    def connect(self) -> None:
        """Connect every device (arms hold their measured pose), or close what opened and raise."""
        try:
            for side in SIDES:
                cfg: PiperArmConfig = getattr(self.rig, f"{side}_follower")
                bus = open_bus(cfg.bus.interface, cfg.bus.channel, cfg.bus.bitrate)
                arm = PiperArm(
                    bus,
                    name=f"{side}_follower",
                    role="follower",
                    firmware_override=cfg.firmware,
                    joint_signs=[int(v) for v in cfg.joint_signs],
                    joint_offsets_rad=cfg.joint_offsets_rad,
                    feedback_timeout_s=cfg.feedback_timeout_s,
                    low_speed_timeout_s=cfg.low_speed_timeout_s,
                    id_offset=cfg.id_offset,
                    trust_unconfirmed_mit=cfg.trust_unconfirmed_mit,
                    enable_all_code=cfg.enable_all_code,
                    rig_table=f"robot.{side}_follower",
                )
                f = _Follower(side, cfg, arm)
                self._followers[side] = f
                arm.connect()
                fb = arm.read()
                f.hold(fb.q_rad)
                self._last_fb[side] = fb
                if cfg.mode == "mit":
                    try:
                        arm.send_mit(fb.q_rad, np.zeros(6), HOLD_KP, HOLD_KD, np.zeros(6))
                    except SafetyError as exc:
                        raise SafetyError(f"{exc} Or set robot.{side}_follower.mode = 'position'.") from None
                else:
                    arm.send_joint_position(fb.q_rad, cfg.position_speed_pct)
            if self.base is not None:
                self.base.connect()
            if self.lidar is not None:
                self.lidar.connect()
            self.cameras.open()
        except BaseException:
            self.close()
            raise
        self._connected = True
        log.info(
            "%s backend connected: arms %s, base %s, lidar %s, cameras %s",
            self.name,
            ", ".join(f"{s} {f.arm.firmware}" for s, f in self._followers.items()),
            "on" if self.base else "off",
            "on" if self.lidar else "off",
            ", ".join(self.cameras.camera_names) or "none",
        )

    def close(self) -> None:
        """Base to zero, arms hold (or disable, per config), release the buses; stop simulated firmware."""
        if self.base is not None:
            try:
                self.base.close()
            except Exception:
                log.exception("closing the base failed")
        for f in self._followers.values():
            try:
                f.arm.close(disable=f.cfg.disable_on_close)
            except Exception:
                log.exception("closing %s failed", f.label)
        self._followers.clear()
        if self.lidar is not None:
            try:
                self.lidar.close()
            except Exception:
                log.exception("closing the lidar failed")
        self.cameras.close()
        if self.sim is not None:
            self.sim.close()
            self.sim = None
        if self._connected:
            log.info("%s backend closed", self.name)
        self._connected = False

    def __enter__(self) -> HardwareBackend:
        self.connect()
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ commands

    def write_arms(self, targets: ArmTargets) -> None:
        now = time.monotonic()
        with self._lock:
            if self._safe:
                return  # holding the measured pose until the fault clears
            for i, side in enumerate(SIDES):
                f = self._followers.get(side)
                fb = self._last_fb.get(side)
                if f is None or fb is None:
                    continue
                sl = slice(6 * i, 6 * i + 6)
                f.set_target(
                    np.array(targets.q_rad[sl], dtype=np.float64),
                    np.array(targets.dq_radps[sl], dtype=np.float64),
                    np.array(targets.kp[sl], dtype=np.float64),
                    np.array(targets.kd[sl], dtype=np.float64),
                    np.array(targets.tau_ff_nm[sl], dtype=np.float64),
                    float(targets.gripper_m[i]),
                    fb.q_rad,
                    now,
                )

    def write_base(self, twist: Twist2D) -> None:
        with self._lock:
            safe = self._safe
        if self.base is not None and not safe:
            self.base.set_twist(twist.vx_mps, twist.vy_mps, twist.wz_radps)

    def safe_stop(self) -> None:
        """Base zero now; both arms hold their measured pose (and re-check the next target)."""
        if self.base is not None:
            self.base.stop()
        with self._lock:
            for side, f in self._followers.items():
                fb = self._last_fb.get(side)
                if fb is not None:
                    f.hold(fb.q_rad)

    def step(self, now_s: float) -> None:
        """Send the followers' commands when due; enter or leave the safe state on faults."""
        for side, f in self._followers.items():
            self._last_fb[side] = f.arm.read()
        faults = self._motion_faults(refusals=False)
        if self.base is not None:
            warnings = self.base.warnings
            if warnings != self._last_warnings:
                self._last_warnings = warnings
                if warnings:
                    log.warning("%s backend: %s", self.name, "; ".join(warnings))
        entered = False
        with self._lock:
            if faults and not self._safe:
                entered = True
                self._safe = True
                self._safe_reason = faults[0]
                self.safe_events += 1
                log.warning("%s backend: going safe (base zero, arms hold): %s", self.name, "; ".join(faults))
                for side, f in self._followers.items():
                    f.hold(self._last_fb[side].q_rad)
            elif not faults and self._safe:
                self._safe = False
                log.info("%s backend: faults cleared (was: %s)", self.name, self._safe_reason)
            sends: list[tuple[_Follower, tuple[np.ndarray, ...], float | None]] = []
            for side, f in self._followers.items():
                if not f.arm.healthy:
                    f.hold(self._last_fb[side].q_rad)
                    continue
                if now_s - f.last_send_s < 1.0 / f.cfg.command_rate_hz:
                    continue
                f.last_send_s = now_s
                grip = None
                if f.gripper_m is not None and now_s - f.last_gripper_s >= _GRIPPER_PERIOD_S:
                    f.last_gripper_s = now_s
                    grip = f.gripper_m
                sends.append((f, f.command(now_s), grip))
        if entered and self.base is not None:
            self.base.stop()
        for f, (q, dq, kp, kd, tau), grip in sends:
            if f.cfg.mode == "mit":
                f.arm.send_mit(q, dq, kp, kd, tau)
            else:
                f.arm.send_joint_position(q, f.cfg.position_speed_pct)
            if grip is not None:
                f.arm.send_gripper(grip, f.cfg.gripper_effort_nm)

    # ------------------------------------------------------------------ reading

    def _motion_faults(self, *, refusals: bool = True) -> list[str]:
        """Every active fault. A start refusal is listed but does not trigger the safe state: the arm holds
        already, and the robot service's hold targets (the measured pose) must still be accepted."""
        out: list[str] = []
        for f in self._followers.values():
            out.extend(f"{f.label}: {x}" for x in f.arm.faults)
            if refusals and f.refusal is not None:
                out.append(str(f.refusal))
        if self.base is not None:
            out.extend(self.base.faults)
        if self.lidar is not None:
            out.extend(self.lidar.faults)
        for text in self.cameras.faults:
            name = text.split(":", 1)[0].removeprefix("camera ").strip()
            if self._camera_required.get(name, False):
                out.append(text)
        return out

    def read(self) -> RobotSample:
        fbs = [self._followers[s].arm.read() for s in SIDES if s in self._followers]
        if len(fbs) != 2:
            raise DeviceError("hardware backend: read() before connect()")
        q = np.concatenate([fb.q_rad for fb in fbs])
        dq = np.concatenate([fb.dq_radps for fb in fbs])
        tau = np.concatenate([fb.tau_nm for fb in fbs])
        if self.base is not None:
            b = self.base.read()
            pose, twist = b.pose, b.twist
        else:
            pose, twist = Pose2D(), Twist2D()
        return RobotSample(
            t_mono_ns=time.monotonic_ns(),
            arm_q_rad=q,
            arm_dq_radps=dq,
            arm_tau_nm=tau,
            gripper_m=np.array([fb.gripper_m for fb in fbs]),
            gripper_effort_nm=np.array([fb.gripper_effort_nm for fb in fbs]),
            base_pose=pose,
            base_twist=twist,
            faults=tuple(self._motion_faults()),
        )

    @property
    def safe(self) -> bool:
        """True while the backend holds the safe state (base zero, arms holding) because of a fault."""
        return self._safe

    def follower_state(self, side: str) -> str:
        """idle, refused, ramping or tracking (see the module docstring)."""
        return self._followers[side].state

    def start_refusal(self, side: str) -> SafetyError | None:
        """Why a follower refuses to start tracking (None when it does not)."""
        return self._followers[side].refusal

    def poll_scan(self) -> LidarRevolution | None:
        return self.lidar.poll_scan() if self.lidar is not None else None

    def poll_images(self) -> list[CameraImage]:
        images: list[CameraImage] = self.cameras.poll_images()
        return images

    def _parent_pose(self, parent: str) -> np.ndarray:
        """Pose of ``left_gripper``/``right_gripper`` (the gripper base link) in the base frame, from measured q."""
        side = parent.removesuffix("_gripper")
        fb = self._last_fb.get(side)
        q = fb.q_rad if fb is not None else np.zeros(6)
        grip = fb.gripper_m if fb is not None else 0.0
        out: np.ndarray = T_base_armbase(side) @ arm_link_poses(q, grip)["gripper_base"]
        return out


# --------------------------------------------------------------------------- building

_SIM_IDS = itertools.count(1)


def _virtual(bus: CanBusConfig, tag: str, uid: int) -> CanBusConfig:
    return CanBusConfig(interface="virtual", channel=f"sim-{tag}-{os.getpid()}-{uid}", bitrate=bus.bitrate)


def build_hardware_backend(rig: RobotRigConfig, *, simulated: bool) -> HardwareBackend:
    """The robot's hardware backend; ``simulated=True`` runs it on simulated firmware in this process."""
    if not simulated:
        return HardwareBackend(rig, name="hardware")
    uid = next(_SIM_IDS)
    left_bus = _virtual(rig.left_follower.bus, "left", uid)
    right_bus = _virtual(rig.right_follower.bus, "right", uid)
    base_bus = _virtual(rig.base.bus, "base", uid)
    started: list[Any] = []
    try:
        left = SimPiperFirmware(
            left_bus.channel,
            version=rig.left_follower.firmware_override or "S-V1.8-3",
            id_offset=rig.left_follower.id_offset,
        )
        started.append(left)
        right = SimPiperFirmware(
            right_bus.channel,
            version=rig.right_follower.firmware_override or "S-V1.8-3",
            id_offset=rig.right_follower.id_offset,
        )
        started.append(right)
        base: SimRanger | None = None
        if rig.base.enabled:
            base = SimRanger(base_bus.channel, SimRangerConfig.for_rig(rig.base), start_pose=SIM_START_POSE).start()
            started.append(base)
        lidar: SimC1 | None = None
        lidar_cfg = rig.lidar
        if rig.lidar.enabled:
            lc = rig.lidar
            mount = (lc.mount_x_m, lc.mount_y_m, lc.mount_yaw_rad)
            sim_base = base
            base_pose: Callable[[], tuple[float, float, float]] = (
                (lambda: sim_base.pose) if sim_base is not None else (lambda: SIM_START_POSE)
            )
            lidar = SimC1(
                room_world(),
                lidar_pose_in_world(base_pose, mount),
                SimC1Config(angle_direction=lc.angle_direction, range_min_m=lc.range_min_m, range_max_m=lc.range_max_m),
            ).start()
            started.append(lidar)
            lidar_cfg = dataclasses.replace(lc, port=lidar.port, baudrate=460_800)
    except BaseException:
        for dev in reversed(started):
            dev.close()
        raise
    slack = SIM_FEEDBACK_TIMEOUT_S
    sim_rig = dataclasses.replace(
        rig,
        left_follower=dataclasses.replace(
            rig.left_follower, bus=left_bus, feedback_timeout_s=max(rig.left_follower.feedback_timeout_s, slack)
        ),
        right_follower=dataclasses.replace(
            rig.right_follower, bus=right_bus, feedback_timeout_s=max(rig.right_follower.feedback_timeout_s, slack)
        ),
        base=dataclasses.replace(rig.base, bus=base_bus, feedback_timeout_s=max(rig.base.feedback_timeout_s, slack)),
        lidar=lidar_cfg,
        cameras=(),
    )
    if rig.cameras:
        log.info("simulated rig: no RealSense cameras (configured: %s)", ", ".join(c.name for c in rig.cameras))
    sim = SimulatedRig(
        left, right, base, lidar, {"left": left_bus.channel, "right": right_bus.channel, "base": base_bus.channel}
    )
    return HardwareBackend(sim_rig, name="sim-can", sim=sim)
