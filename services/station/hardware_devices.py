"""The operator station's real devices: two PiPER leaders and the DM-J4310 pedal, built from the rig config.

:func:`build_station_devices` turns a ``StationRigConfig`` (``tripilot.shared.hardware.rig``)
into a :class:`StationDevices`: a ``PedalDevice`` (:class:`~tripilot.shared.hardware.damiao.DamiaoPedal`)
and a ``LeaderArms`` (:class:`PiperLeaderArms`). With ``simulated=True`` every bus
becomes a python-can virtual channel and the simulated firmware
(:class:`~tripilot.shared.hardware.piper.SimPiperFirmware`,
:class:`~tripilot.shared.hardware.damiao.SimDamiaoMotor`) runs in this process,
so the exact frames of the real rig flow; ``StationDevices.operator`` then
forwards an operator model's targets (the scripted operator, the dashboard) to
the simulated foot and hands.

The leaders run in MIT mode (low gains plus the reflected feed-forward), never
in the firmware's teach mode, so their feedback never stops. Each leader's rig
settings for the unconfirmed items (``trust_unconfirmed_mit``,
``enable_all_code``, ``low_speed_timeout_s``) reach its driver. The pedal
driver writes each motor's ``can_timeout_s`` into register 9 at connect; the
simulated motors power up with it off and obey what the driver wrote.
"""

from __future__ import annotations

import dataclasses
import itertools
import logging
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from tripilot.shared.config import setting
from tripilot.shared.errors import DeviceError
from tripilot.shared.hardware.canbus import CanEndpoint
from tripilot.shared.hardware.damiao import DamiaoPedal, SimDamiaoBus, SimDamiaoMotor, SimDamiaoParams
from tripilot.shared.hardware.damiao.protocol import MotorLimits
from tripilot.shared.hardware.piper import MitSent, PiperArm, SimPiperFirmware, SimPiperParams
from tripilot.shared.hardware.rig import CanBusConfig, DamiaoMotorConfig, PiperArmConfig, StationRigConfig

from .devices import LeaderArms, LeaderCommand, LeaderSample, OperatorDriven, PedalDevice

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------- leaders


class PiperLeaderArms:
    """Two PiPER arms in the leader role behind the station's ``LeaderArms`` seam (12 joints: left, then right)."""

    def __init__(
        self, left: PiperArm, right: PiperArm, *, name: str = "piper-leaders", connect_timeout_s: float = 2.0
    ) -> None:
        if left.role != "leader" or right.role != "leader":
            raise ValueError("PiperLeaderArms needs two PiperArm objects in the leader role")
        self.name = name
        self.left = left
        self.right = right
        self.connect_timeout_s = connect_timeout_s
        self.last_sent: tuple[MitSent | None, MitSent | None] = (None, None)

    def connect(self) -> None:
        """Enable both arms in MIT mode, relaxed (damping only) until the station writes its first command."""
        self.left.connect(self.connect_timeout_s)
        try:
            self.right.connect(self.connect_timeout_s)
        except BaseException:
            self.left.close()
            raise
        log.info("leaders %s connected (firmware %s / %s)", self.name, self.left.firmware, self.right.firmware)

    def close(self) -> None:
        """Relax (damping only), then disable both arms."""
        for arm in (self.left, self.right):
            try:
                arm.close()
            except DeviceError as exc:
                log.warning("leader %s close: %s", arm.name, exc)

    def read(self) -> LeaderSample:
        a, b = self.left.read(), self.right.read()
        faults = tuple(f"{self.left.name}: {f}" for f in a.faults) + tuple(f"{self.right.name}: {f}" for f in b.faults)
        return LeaderSample(
            t_mono_ns=max(a.t_mono_ns, b.t_mono_ns),
            q_rad=np.concatenate([a.q_rad, b.q_rad]),
            dq_radps=np.concatenate([a.dq_radps, b.dq_radps]),
            tau_nm=np.concatenate([a.tau_nm, b.tau_nm]),
            gripper_m=np.array([a.gripper_m, b.gripper_m]),
            faults=faults,
        )

    def write(self, cmd: LeaderCommand) -> None:
        """Six MIT frames (plus 0x151) per arm; what was really sent is kept in :attr:`last_sent`."""
        sent = []
        for k, arm in enumerate((self.left, self.right)):
            sl = slice(6 * k, 6 * k + 6)
            sent.append(arm.send_mit(cmd.q_rad[sl], cmd.dq_radps[sl], cmd.kp[sl], cmd.kd[sl], cmd.tau_ff_nm[sl]))
        self.last_sent = (sent[0], sent[1])


# --------------------------------------------------------------------------- simulated operator


class SimulatedOperator:
    """Forwards operator targets (axis and joint frames) to the simulated foot and hands (``OperatorDriven``)."""

    def __init__(
        self,
        pedal_motors: Sequence[SimDamiaoMotor],
        pedal_configs: Sequence[DamiaoMotorConfig],
        arms: Sequence[SimPiperFirmware],
        arm_configs: Sequence[PiperArmConfig],
        *,
        foot_stiffness_nm_per_rad: float = 20.0,
        foot_damping_nms: float = 0.6,
        hand_stiffness_nm_per_rad: float = 25.0,
        hand_damping_nms: float = 2.0,
    ) -> None:
        self.pedal_motors = tuple(pedal_motors)
        self.pedal_configs = tuple(pedal_configs)
        self.arms = tuple(arms)
        self.arm_configs = tuple(arm_configs)
        self.foot_k = foot_stiffness_nm_per_rad
        self.foot_d = foot_damping_nms
        self.hand_k = hand_stiffness_nm_per_rad
        self.hand_d = hand_damping_nms

    def set_operator_target(
        self, pedal_rad: np.ndarray | None, arm_q_rad: np.ndarray | None, gripper_m: np.ndarray | None
    ) -> None:
        """Push the pedal axes toward ``pedal_rad`` (x, y, yaw) and pull the 12 leader joints toward ``arm_q_rad``.

        None for the pedal or the arms lets go of them; None for the grippers releases the handles.
        """
        for i, (motor, cfg) in enumerate(zip(self.pedal_motors, self.pedal_configs, strict=True)):
            if pedal_rad is None:
                motor.set_foot_target(None)
            else:
                q_motor = float(cfg.sign) * float(pedal_rad[i]) + float(cfg.offset_rad)
                motor.set_foot_target(q_motor, self.foot_k, self.foot_d)
        for k, (arm, acfg) in enumerate(zip(self.arms, self.arm_configs, strict=True)):
            if arm_q_rad is None:
                arm.set_external_target(None)
            else:
                q = np.asarray(arm_q_rad[6 * k : 6 * k + 6], dtype=np.float64)
                signs = np.asarray(acfg.joint_signs, dtype=np.float64)
                q_arm = signs * (q - np.asarray(acfg.joint_offsets_rad, dtype=np.float64))
                arm.set_external_target(q_arm, self.hand_k, self.hand_d)
            arm.set_external_gripper(None if gripper_m is None else float(gripper_m[k]))


# --------------------------------------------------------------------------- building


@dataclass(frozen=True)
class SimStationOptions:
    """How the simulated station firmware is set up (only with ``simulated=True``)."""

    leader_firmware: str = setting("S-V1.8-3", "Firmware the simulated leaders report (rig firmware_override wins)")
    leader_params: SimPiperParams = setting(
        SimPiperParams(low_speed_rate_hz=50.0),
        "Simulated leader arms; 0x261-0x266 at 50 Hz keeps the station's CPU use down",
    )
    pedal_params: SimDamiaoParams = setting(SimDamiaoParams(), "Simulated pedal motors")
    pedal_travel_rad: tuple[float, float, float] = setting(
        (0.40, 0.40, 0.60), "Pedal stops per axis (x, y, yaw)", unit="rad"
    )
    leader_q0_rad: tuple[float, ...] = setting((0.0, 0.6, -0.6, 0.0, 0.4, 0.0), "Leaders' start pose", unit="rad")
    leader_gravity: bool = setting(True, "Simulated leaders feel the Pinocchio gravity of tripilot.shared.dynamics")


@dataclass
class StationDevices:
    """What the station drives; with ``simulated``, also the firmware it talks to and the operator hook."""

    pedal: PedalDevice
    leaders: LeaderArms
    simulated: bool
    endpoints: tuple[CanEndpoint, ...] = ()
    firmware: tuple[Any, ...] = ()
    operator: OperatorDriven | None = None
    closed: bool = field(default=False, repr=False)

    def close(self) -> None:
        """Close the devices (limp pedal, relaxed and disabled leaders), then buses, then simulated firmware."""
        if self.closed:
            return
        self.closed = True
        for dev in (self.pedal, self.leaders):
            try:
                dev.close()
            except DeviceError as exc:
                log.warning("closing %s: %s", dev.name, exc)
        for ep in self.endpoints:
            ep.close()
        for fw in self.firmware:
            fw.close()


_sim_counter = itertools.count(1)
_sim_lock = threading.Lock()


def _sim_channel(channel: str) -> str:
    with _sim_lock:
        n = next(_sim_counter)
    return f"sim{n}-{channel}"


def _wire_gravity(signs: np.ndarray, offsets: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
    """The model's gravity torque in the arm's wire frame (q_model = sign * q_wire + offset)."""
    from tripilot.shared.dynamics import ArmModel

    model = ArmModel()

    def g(q_wire: np.ndarray) -> np.ndarray:
        out: np.ndarray = signs * model.gravity(signs * q_wire + offsets)
        return out

    return g


# Simulated firmware shares the station's process (and its 2 cores): a starved process really can go 100 ms
# without frames, which on real hardware would be a fault. Simulated runs use a relaxed deadline, as the robot's.
SIM_FEEDBACK_TIMEOUT_S = 0.3


def _leader(cfg: PiperArmConfig, ep: CanEndpoint, name: str, simulated: bool = False) -> PiperArm:
    timeout = cfg.feedback_timeout_s
    if simulated:
        timeout = max(timeout, SIM_FEEDBACK_TIMEOUT_S)
    return PiperArm(
        ep,
        name=name,
        role="leader",
        firmware_override=cfg.firmware_override or None,
        joint_signs=tuple(int(s) for s in cfg.joint_signs),
        joint_offsets_rad=tuple(cfg.joint_offsets_rad),
        feedback_timeout_s=timeout,
        low_speed_timeout_s=cfg.low_speed_timeout_s,
        id_offset=cfg.id_offset,
        trust_unconfirmed_mit=cfg.trust_unconfirmed_mit,
        enable_all_code=cfg.enable_all_code,
        rig_table=f"station.{name}",
    )


def _sim_pedal_motors(motors: Sequence[DamiaoMotorConfig]) -> tuple[DamiaoMotorConfig, ...]:
    """The rig's pedal motors with the CAN timeout relaxed like the feedback deadline (see SIM_FEEDBACK_TIMEOUT_S):
    the simulated motors share this process, so a starved process would otherwise trip their timeout."""
    return tuple(
        dataclasses.replace(m, can_timeout_s=max(m.can_timeout_s, SIM_FEEDBACK_TIMEOUT_S)) if m.can_timeout_s else m
        for m in motors
    )


def build_station_devices(
    rig: StationRigConfig, *, simulated: bool, sim: SimStationOptions | None = None, pedal_rate_hz: float = 500.0
) -> StationDevices:
    """Open the station's buses (or virtual ones with simulated firmware) and build the pedal and leaders.

    Nothing is enabled yet: call ``pedal.connect()`` and ``leaders.connect()``.
    """
    if len(rig.pedal_motors) != 3:
        raise DeviceError(f"station rig needs three pedal motors (x, y, yaw), has {len(rig.pedal_motors)}")
    firmware: list[Any] = []
    endpoints: list[CanEndpoint] = []
    try:
        if simulated:
            opts = sim or SimStationOptions()
            ch_left = _sim_channel(rig.left_leader.bus.channel)
            ch_right = _sim_channel(rig.right_leader.bus.channel)
            ch_pedal = _sim_channel(rig.pedal_bus.channel)
            arms = []
            for ch, cfg in ((ch_left, rig.left_leader), (ch_right, rig.right_leader)):
                signs = np.asarray(cfg.joint_signs, dtype=np.float64)
                offsets = np.asarray(cfg.joint_offsets_rad, dtype=np.float64)
                q0 = signs * (np.asarray(opts.leader_q0_rad) - offsets)
                arms.append(
                    SimPiperFirmware(
                        ch,
                        version=cfg.firmware_override or opts.leader_firmware,
                        params=opts.leader_params,
                        id_offset=cfg.id_offset,
                        q0_rad=[float(v) for v in q0],
                        gravity_model=_wire_gravity(signs, offsets) if opts.leader_gravity else None,
                    )
                )
            firmware += arms
            motors = []
            for i, m in enumerate(rig.pedal_motors):
                travel = opts.pedal_travel_rad[i]
                lo = float(m.offset_rad) - travel
                hi = float(m.offset_rad) + travel
                params = dataclasses.replace(opts.pedal_params, q_min_rad=lo, q_max_rad=hi)
                motors.append(
                    SimDamiaoMotor(
                        ch_pedal,
                        motor_id=m.motor_id,
                        feedback_id=m.feedback_id,
                        limits=MotorLimits(m.p_max, m.v_max, m.t_max),
                        params=params,
                        q0_rad=float(m.offset_rad),
                    )
                )
            firmware.append(SimDamiaoBus(ch_pedal, motors))
            ep_left = CanEndpoint.open("virtual", ch_left, rig.left_leader.bus.bitrate, name="left_leader")
            endpoints.append(ep_left)
            ep_right = CanEndpoint.open("virtual", ch_right, rig.right_leader.bus.bitrate, name="right_leader")
            endpoints.append(ep_right)
            ep_pedal = CanEndpoint.open("virtual", ch_pedal, rig.pedal_bus.bitrate, name="pedal")
            endpoints.append(ep_pedal)
            operator: OperatorDriven | None = SimulatedOperator(
                motors, rig.pedal_motors, arms, (rig.left_leader, rig.right_leader)
            )
        else:
            opened: dict[tuple[str, str], CanEndpoint] = {}

            def endpoint(bus: CanBusConfig, name: str) -> CanEndpoint:
                key = (bus.interface, bus.channel)
                if key not in opened:
                    opened[key] = CanEndpoint.open(bus.interface, bus.channel, bus.bitrate, name=name)
                    endpoints.append(opened[key])
                else:
                    log.warning(
                        "%s shares %s:%s (trust_unconfirmed_shared_bus): PiPER driver frames 0x251-0x266 and 0x4AF "
                        "are not moved by the id offset, so two arms on one bus may mix their driver feedback",
                        name,
                        *key,
                    )
                return opened[key]

            ep_left = endpoint(rig.left_leader.bus, "left_leader")
            ep_right = endpoint(rig.right_leader.bus, "right_leader")
            ep_pedal = endpoint(rig.pedal_bus, "pedal")
            operator = None
        for ep in endpoints:
            ep.start()
        pedal_kw: dict[str, Any] = {"feedback_timeout_s": SIM_FEEDBACK_TIMEOUT_S} if simulated else {}
        leaders = PiperLeaderArms(
            _leader(rig.left_leader, ep_left, "left_leader", simulated),
            _leader(rig.right_leader, ep_right, "right_leader", simulated),
        )
        pedal = DamiaoPedal(
            ep_pedal,
            _sim_pedal_motors(rig.pedal_motors) if simulated else rig.pedal_motors,
            name="pedal",
            rate_hz=pedal_rate_hz,
            config_label="station.pedal_motors",
            **pedal_kw,
        )
    except BaseException:
        for ep in endpoints:
            ep.close()
        for fw in firmware:
            fw.close()
        raise
    log.info("station devices built (%s)", "simulated firmware on virtual CAN" if simulated else "hardware")
    return StationDevices(
        pedal=pedal,
        leaders=leaders,
        simulated=simulated,
        endpoints=tuple(endpoints),
        firmware=tuple(firmware),
        operator=operator,
    )
