"""The station service: pedal and leader arms in, whole-body commands and feedback cues out.

Three paths run here (see the README's data-flow section):

* pedal -> base: ``command_tick`` (100 Hz) reads the pedal, maps it through the
  cue-guarded velocity map (:func:`tripilot.shared.feedback.pedal.base_twist_with_cue`),
  adds the reachability base intent, and publishes ``station/command``.
* follower effort -> leader torque: ``haptics_tick`` (250 Hz) evaluates eq. (1)
  with Pinocchio gravity on the newest fresh robot state and writes the
  leaders' MIT feed-forward.
* lidar -> pedal: the robot's clearance profile arrives here; ``command_tick``
  looks up r(d) along the pedal's own direction locally and moves the pedal
  motors' spring centre, so the cue follows the foot without a network round trip.

Every cue input is judged fresh or stale on this host's clock; a stale input
renders a zero cue (neutral spring centre, gravity compensation only, no
guidance), flags it in ``station/cue/status`` and logs the transition. A
follower arm that the robot reports faulted (``RobotState.faults``, e.g. silent)
counts as stale effort for that arm even while RobotState keeps flowing.

Device faults are never ignored: while the pedal reports faults (limp, silent,
bus-off, motor errors) the base twist is zero (``PedalCue.base_zeroed``); while a
leader arm reports faults the command says ``teleop = False`` and the robot
holds (``ArmCue.hold``), and once the fault clears the station asks for TELEOP
again if it was teleoperating when the fault began. Each event is logged once
and counted in the service stats.

Clamp and report, never silent: where a device driver clamped an MIT field it
sent (it keeps ``last_sent``), the cue says so: ``ArmCue.clamped`` per leader
joint, ``PedalCue.clamped`` per pedal axis (spring centre to ±PMAX, torque to
±TMAX, gains to their ranges); a pedal clamp is logged once when it begins and
counted (``pedal_clamp_events``).
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from tripilot.shared import description as desc
from tripilot.shared import keys
from tripilot.shared import messages as m
from tripilot.shared.config import section, setting
from tripilot.shared.errors import TransportError
from tripilot.shared.feedback import freshness as fresh_mod
from tripilot.shared.feedback.freshness import Freshness, FreshnessConfig
from tripilot.shared.feedback.guidance import Guidance, GuidanceConfig, fuse_base_intent, gate_intent_by_clearance
from tripilot.shared.feedback.passivity import PassivityConfig, RoundTrip
from tripilot.shared.feedback.pedal import PedalCue, PedalCueConfig
from tripilot.shared.feedback.reflection import ForceReflection, ReflectionConfig, lost_gains
from tripilot.shared.hardware.damiao import DmMitSent
from tripilot.shared.hardware.piper import MitSent
from tripilot.shared.hardware.piper.firmware import profile_for
from tripilot.shared.loop import RateLoop, raise_process_priority
from tripilot.shared.runtime import ServiceBase
from tripilot.shared.transport import Node, Received

from ..options import Option, wire
from .devices import (
    PEDAL_AXES,
    LeaderArms,
    LeaderCommand,
    LeaderSample,
    OperatorDriven,
    PedalCommand,
    PedalDevice,
    PedalSample,
)
from .operator import POSES, FollowerView, OperatorConfig, ScriptedOperator, load_script
from .sim_devices import SimLeaderArms, SimLeaderConfig, SimPedal, SimPedalConfig

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ChannelsConfig:
    """The paper's ablations: w/o pedal, w/o force, w/o guidance, w/o any."""

    pedal: bool = setting(True, "Collision-aware pedal resistance (lidar clearance -> pedal spring centre)")
    force: bool = setting(True, "Leader-follower force reflection (eq. 1); off = gravity compensation only")
    guidance: bool = setting(True, "Reachability guidance (eq. 2): pedal guidance torque and base intent")


@dataclass(frozen=True)
class StationRatesConfig:
    command_hz: float = setting(
        100.0, "Pedal sensing, pedal cue and the whole-body command", min=20.0, max=500.0, unit="Hz"
    )
    haptics_hz: float = setting(250.0, "Leader force-reflection loop", min=50.0, max=1000.0, unit="Hz")
    cue_publish_hz: float = setting(50.0, "Pedal, arm and guidance cue messages", min=1.0, max=250.0, unit="Hz")
    status_hz: float = setting(10.0, "Cue staleness status", min=0.5, max=100.0, unit="Hz")
    loop_nice: int = setting(
        -10,
        "Nice value of the haptics and command threads: lower runs first on a busy host (needs CAP_SYS_NICE)",
        min=-20,
        max=19,
    )
    process_nice: int = setting(
        -5,
        "Nice value of every other thread of the station process (Zenoh, device threads): its loops wait for "
        "whichever thread holds the GIL, so that one must not queue behind other work (needs CAP_SYS_NICE)",
        min=-20,
        max=19,
    )
    loop_rt_priority: int = setting(
        0,
        "SCHED_FIFO priority of the haptics and command threads (1-99; 0: off, loop_nice only). Needs "
        "CAP_SYS_NICE or `ulimit -r`; each loop logs what it got",
        min=0,
        max=99,
    )


@dataclass(frozen=True)
class StationServiceConfig(ServiceBase):
    devices: Literal["sim", "sim-can", "hardware"] = setting(
        "sim", "sim: simulated pedal and leaders; sim-can: real drivers on simulated buses; hardware: the rig"
    )
    rig_file: str = setting("", "Rig config (TOML) for devices sim-can or hardware; empty = built-in example rig")
    operator_source: Literal["script", "dashboard", "none"] = setting(
        "script", "Who moves the simulated devices: the task script, the dashboard's virtual operator, or nobody"
    )
    operator: OperatorConfig = section(OperatorConfig, "Scripted operator")
    sim_pedal: SimPedalConfig = section(SimPedalConfig, "Simulated pedal")
    sim_leader: SimLeaderConfig = section(SimLeaderConfig, "Simulated leader arms")
    channels: ChannelsConfig = section(ChannelsConfig, "Feedback channels on/off")
    rates: StationRatesConfig = section(StationRatesConfig, "Loop and publish rates")
    pedal: PedalCueConfig = section(PedalCueConfig, "Pedal mapping and obstacle cue (tab:app_control)")
    reflection: ReflectionConfig = section(ReflectionConfig, "Arm force reflection (tab:app_control)")
    passivity: PassivityConfig = section(
        PassivityConfig, "Force reflection over a delayed link: passivity, delay scheduling"
    )
    guidance: GuidanceConfig = section(GuidanceConfig, "Reachability guidance (tab:app_control)")
    freshness: FreshnessConfig = section(FreshnessConfig, "Stale-input budgets (tab:app_timing)")
    auto_engage: bool = setting(True, "Ask the robot for TELEOP once commands flow (and again after a robot restart)")


OPTIONS = (
    Option(
        "--hardware",
        "devices: sim (default), sim-can (real drivers, simulated firmware), hardware (the rig)",
        "devices",
        choices=("sim", "sim-can", "hardware"),
    ),
    Option("--script", "operator script name or .toml path", "operator.script"),
    Option("--no-pedal-feedback", "ablation: w/o pedal feedback", {"channels.pedal": False}),
    Option("--no-force-feedback", "ablation: w/o force feedback", {"channels.force": False}),
    Option("--no-guidance", "ablation: w/o guidance", {"channels.guidance": False}),
    Option(
        "--no-feedback",
        "ablation: w/o any feedback",
        {"channels.pedal": False, "channels.force": False, "channels.guidance": False},
    ),
)
add_arguments, overrides_from_args = wire(OPTIONS)


# --------------------------------------------------------------------------- devices


@dataclass
class StationDeviceSet:
    pedal: PedalDevice
    leaders: LeaderArms
    operator: OperatorDriven | None = None
    extras: list[Any] = field(default_factory=list)


class _SimOperatorBridge:
    """Lets an operator model push the simulated pedal and leaders."""

    def __init__(self, pedal: SimPedal, leaders: SimLeaderArms) -> None:
        self.pedal, self.leaders = pedal, leaders

    def set_operator_target(
        self, pedal_rad: np.ndarray | None, arm_q_rad: np.ndarray | None, gripper_m: np.ndarray | None
    ) -> None:
        if pedal_rad is not None:
            self.pedal.set_foot_target(pedal_rad)
        if arm_q_rad is not None or gripper_m is not None:
            self.leaders.set_hand_target(arm_q_rad, gripper_m)


def _sim_devices(cfg: StationServiceConfig) -> StationDeviceSet:
    pedal = SimPedal(cfg.sim_pedal)
    leaders = SimLeaderArms(cfg.sim_leader, q0=np.asarray(POSES["home"]))
    return StationDeviceSet(pedal, leaders, _SimOperatorBridge(pedal, leaders))


def _rig_devices(cfg: StationServiceConfig, simulated: bool) -> StationDeviceSet:
    from tripilot.shared.config import load
    from tripilot.shared.hardware.rig import RigConfig

    from .hardware_devices import build_station_devices

    rig = load(RigConfig, cfg.rig_file or None, label=cfg.rig_file or "built-in example rig")
    devs = build_station_devices(rig.station, simulated=simulated)
    return StationDeviceSet(devs.pedal, devs.leaders, getattr(devs, "operator", None), [devs])


DEVICES: dict[str, Any] = {
    "sim": _sim_devices,
    "sim-can": lambda cfg: _rig_devices(cfg, simulated=True),
    "hardware": lambda cfg: _rig_devices(cfg, simulated=False),
}


# --------------------------------------------------------------------------- publish rates


def publish_dividers(rates: StationRatesConfig) -> dict[str, int]:
    """Each station key is published every N ticks of the loop that computes it (command or haptics)."""
    cue = max(1, round(rates.command_hz / rates.cue_publish_hz))
    return {
        "command": 1,
        "pedal_cue": cue,
        "guidance_cue": cue,
        "arm_cue": max(1, round(rates.haptics_hz / rates.cue_publish_hz)),
        "cue_status": max(1, round(rates.command_hz / rates.status_hz)),
    }


def publish_rates_hz(rates: StationRatesConfig) -> dict[str, float]:
    """The rate each station key is really published at: its loop's rate over its divider (docs/feedback.md §5)."""
    loop_hz = {"arm_cue": rates.haptics_hz}
    return {k: loop_hz.get(k, rates.command_hz) / n for k, n in publish_dividers(rates).items()}


# --------------------------------------------------------------------------- device health


def follower_faults(faults: tuple[str, ...], side: str) -> tuple[str, ...]:
    """The faults of one follower arm in ``RobotState.faults`` (the hardware backend prefixes "<side> follower")."""
    prefix = f"{side} follower"
    return tuple(f for f in faults if f.startswith(prefix))


def leader_firmware(leaders: LeaderArms) -> tuple[str | None, ...]:
    """The firmware each leader arm reported (PiPER 0x4AF, or its rig override), per side; None when unknown.

    :class:`~.hardware_devices.PiperLeaderArms` exposes its two :class:`~tripilot.shared.hardware.piper.PiperArm`
    as ``left``/``right``, each with the ``firmware`` its driver works with; simulated leaders report none.
    """
    out: list[str | None] = []
    for side in desc.SIDES:
        arm = getattr(leaders, side, None)
        fw = getattr(arm, "firmware", "") if arm is not None else ""
        out.append(fw if isinstance(fw, str) and fw else None)
    return tuple(out)


def driver_tau_clamped(leaders: LeaderArms) -> np.ndarray:
    """(12,) where the leader driver clamped the MIT torque it last sent (``PiperLeaderArms.last_sent``)."""
    out = np.zeros(6 * len(desc.SIDES), dtype=bool)
    sent = getattr(leaders, "last_sent", None)
    if isinstance(sent, tuple):
        for k, s in enumerate(sent[: len(desc.SIDES)]):
            if isinstance(s, MitSent) and s.clamped.shape == (5, 6):
                out[6 * k : 6 * k + 6] = s.clamped[4]
    return out


def pedal_driver_clamps(pedal: PedalDevice) -> tuple[np.ndarray, tuple[tuple[str, float], ...]]:
    """Where the pedal driver clamped the MIT frames it last sent (``DamiaoPedal.last_sent``, ``SimPedal.last_sent``).

    Returns the (3,) per-axis mask (x, y, yaw) and each clamped field with the value it carried, e.g.
    ``("x.tau", 10.0)`` (user frame).
    """
    mask = np.zeros(len(PEDAL_AXES), dtype=bool)
    fields: list[tuple[str, float]] = []
    sent = getattr(pedal, "last_sent", None)
    if isinstance(sent, tuple):
        for i, (axis, s) in enumerate(zip(PEDAL_AXES, sent, strict=False)):
            if isinstance(s, DmMitSent) and s.clamped.any():
                mask[i] = True
                fields += [(f"{axis}.{f}", s.value(f)) for f in s.clamped_fields]
    return mask, tuple(fields)


class _ClampLatch:
    """Edge detector for a driver's clamps: logs each newly clamped field once and counts the events."""

    def __init__(self, what: str) -> None:
        self.what = what
        self.fields: frozenset[str] = frozenset()
        self.events = 0

    def update(self, clamps: tuple[tuple[str, float], ...]) -> bool:
        """Record this tick's clamped fields; True when a field starts being clamped."""
        now = frozenset(name for name, _ in clamps)
        new = now - self.fields
        was = bool(self.fields)
        self.fields = now
        if new:
            self.events += 1
            log.warning(
                "station: %s clamp: %s (the motors' ranges); the pedal renders less than the cue asks",
                self.what,
                ", ".join(f"{name} sent {v:+.3f}" for name, v in clamps if name in new),
            )
            return True
        if was and not now:
            log.info("station: %s clamp cleared", self.what)
        return False


class _FaultLatch:
    """Edge detector for a device's fault list: logs each fault event once and counts it."""

    def __init__(self, what: str, consequence: str) -> None:
        self.what, self.consequence = what, consequence
        self.faults: tuple[str, ...] = ()
        self.events = 0

    def update(self, faults: tuple[str, ...]) -> bool:
        """Record this tick's faults; True on a clean-to-faulted edge."""
        was = bool(self.faults)
        self.faults = faults
        if faults and not was:
            self.events += 1
            log.warning("station: %s fault: %s; %s", self.what, "; ".join(faults), self.consequence)
            return True
        if was and not faults:
            log.info("station: %s fault cleared", self.what)
        return False


# --------------------------------------------------------------------------- service


class StationService:
    def __init__(self, cfg: StationServiceConfig, devices: StationDeviceSet, node: Node) -> None:
        self.cfg = cfg
        self.dev = devices
        self.node = node
        self._lock = threading.Lock()
        self._reflect_lock = threading.Lock()
        self.channels = cfg.channels
        self.freshness = Freshness.from_config(cfg.freshness)
        self.pedal_cue = PedalCue(cfg.pedal)
        from tripilot.shared.dynamics import ArmModel

        self.leader_firmware = leader_firmware(devices.leaders)
        self._check_leader_firmware(cfg.reflection)
        self.reflection = [
            ForceReflection(ArmModel(), cfg.reflection, firmware=self.leader_firmware[i], passivity=cfg.passivity)
            for i in range(len(desc.SIDES))
        ]
        self.round_trip = RoundTrip()
        lost = lost_gains(cfg.reflection)
        if lost:
            # The paper's own leader gains always lose kp (docs/feedback.md §2): nothing to act on, so debug; a
            # gain someone configured and the wire then loses is theirs to fix, so a warning.
            rdef = ReflectionConfig()
            papers = (cfg.reflection.leader_kp, cfg.reflection.leader_kd) == (rdef.leader_kp, rdef.leader_kd)
            log.log(
                logging.DEBUG if papers else logging.WARNING,
                "station: leader MIT gains below the PiPER field's resolution reach the joint as 0 or flip sign: %s "
                "(kp: 12 bits over 0-500, one code = 0.122; kd: 12 bits over -5..5; see docs/feedback.md §2)",
                ", ".join(lost),
            )
        self.guidance = Guidance(ArmModel(), cfg=cfg.guidance)
        self.script_operator: ScriptedOperator | None = None
        if cfg.operator_source == "script":
            self.script_operator = ScriptedOperator(
                load_script(cfg.operator.script), cfg.operator, cfg.pedal, q_start=POSES["home"]
            )
        self._leader: LeaderSample | None = None
        self._newest_state: Received[m.RobotState] | None = None
        self._guide_out: Any = None
        self._pedal_out: Any = None
        self._arm_outs: list[Any] = [None, None]
        self._ticks = 0
        self._haptic_ticks = 0
        self._engaged_source: tuple[str, int] | None = None  # the robot process (source, session) we engaged
        self._lost_teleop: str | None = None  # why that robot left TELEOP, once we noticed
        self._last_engage_try = 0.0
        self._last_refusal = ""
        self._commands_sent = 0
        self.pedal_health = _FaultLatch("pedal", "base twist zeroed until it clears")
        self.leader_health = _FaultLatch("leader arms", "asking the robot to hold (teleop off) until it clears")
        self.pedal_clamp = _ClampLatch("pedal")
        self._pedal_clamped = np.zeros(len(PEDAL_AXES), dtype=bool)
        self._follower_health = [
            _FaultLatch(f"{side} follower", f"{side} leader gets gravity compensation only") for side in desc.SIDES
        ]
        self._resume_after_leader_fault = False
        # Network endpoints.
        self._cmd_pub = node.publisher(keys.COMMAND)
        self._pedal_pub = node.publisher(keys.PEDAL_CUE)
        self._arm_pub = node.publisher(keys.ARM_CUE)
        self._guide_pub = node.publisher(keys.GUIDANCE_CUE)
        self._status_pub = node.publisher(keys.CUE_STATUS)
        self._channels_stamp = node.header_stamper(m.ChannelsReply)
        self._mode_stamp = node.header_stamper(m.ModeRequest)
        self._reflect_latency = node.latency("effort_to_leader_ms")
        div = publish_dividers(cfg.rates)
        self._cue_every, self._arm_cue_every, self._status_every = div["pedal_cue"], div["arm_cue"], div["cue_status"]
        self.publish_rates_hz = publish_rates_hz(cfg.rates)
        log.info(
            "station: publish rates %s",
            ", ".join(f"{k} {v:.4g} Hz" for k, v in self.publish_rates_hz.items()),
        )
        # Subscriptions last: their callbacks may fire at once and use everything above.
        self._state = node.latest(keys.ROBOT_STATE, m.RobotState, on_message=self._on_state)
        self._clearance = node.latest(keys.CLEARANCE, m.ClearanceProfile, on_message=self._on_clearance)
        self._operator_input = node.latest(keys.OPERATOR_INPUT, m.OperatorInput)
        node.queryable(keys.CHANNELS.key(node.robot_id), m.ChannelsRequest, self._on_channels)

    def _check_leader_firmware(self, rcfg: ReflectionConfig) -> None:
        """Eq. (1) is rendered with each leader's reported firmware; warn loudly where the config says otherwise."""
        configured = profile_for(rcfg.firmware)
        for side, fw in zip(desc.SIDES, self.leader_firmware, strict=True):
            if fw is None or fw == rcfg.firmware:
                continue
            reported = profile_for(fw)
            if reported is configured:
                log.warning(
                    "station: %s leader reports firmware %s but reflection.firmware is %s; same MIT torque profile "
                    "(%s), rendering with the reported one",
                    side,
                    fw,
                    rcfg.firmware,
                    reported.name,
                )
            else:
                log.warning(
                    "station: FIRMWARE MISMATCH: %s leader reports %s (%s, MIT torque scale %s) but "
                    "reflection.firmware is %s (%s, scale %s); rendering eq. (1) with the reported firmware. "
                    "Fix reflection.firmware or the rig's firmware_override",
                    side,
                    fw,
                    reported.name,
                    reported.mit_torque_scale,
                    rcfg.firmware,
                    configured.name,
                    configured.mit_torque_scale,
                )

    # -- inputs --------------------------------------------------------------------

    def _on_state(self, rec: Received[m.RobotState]) -> None:
        # Fresh by the robot's clock (arrival less the excess delay), so states buffered through a stall are old.
        self.freshness.update(fresh_mod.FOLLOWER_EFFORT, rec.t_sent_ns, rec.excess_ns)
        self.freshness.update(fresh_mod.JOINT_STATE, rec.t_sent_ns, rec.excess_ns)
        self.round_trip.echo(rec.msg.last_command_seq, rec.t_recv_ns)
        self._on_state_reflect(rec)

    def _on_clearance(self, rec: Received[m.ClearanceProfile]) -> None:
        self.freshness.update(fresh_mod.CLEARANCE, rec.t_sent_ns, rec.excess_ns)

    def _on_channels(self, req: m.ChannelsRequest) -> m.ChannelsReply:
        with self._lock:
            c = self.channels
            self.channels = ChannelsConfig(
                pedal=c.pedal if req.pedal is None else req.pedal,
                force=c.force if req.force is None else req.force,
                guidance=c.guidance if req.guidance is None else req.guidance,
            )
            c = self.channels
        log.info(
            "feedback channels: pedal %s, force %s, guidance %s",
            *("on" if x else "off" for x in (c.pedal, c.force, c.guidance)),
        )
        return m.ChannelsReply(header=self._channels_stamp(), pedal=c.pedal, force=c.force, guidance=c.guidance)

    def _fresh_state(self) -> Received[m.RobotState] | None:
        return self._state.fresh(self.freshness.budget_ms(fresh_mod.FOLLOWER_EFFORT) * 1e-3)

    def _leader_usable(self, sample: LeaderSample, now_ns: int) -> bool:
        """The leader sample may feed the cues: no device fault and not older than its budget."""
        self.freshness.update(fresh_mod.LEADER_STATE, sample.t_mono_ns)
        return not sample.faults and self.freshness.is_fresh(fresh_mod.LEADER_STATE, now_ns)

    def _pedal_faults(self, sample: PedalSample) -> tuple[str, ...]:
        """The pedal's faults; a driver that is still limp once its faults cleared (recovering) counts too."""
        if sample.faults:
            return tuple(sample.faults)
        if bool(getattr(self.dev.pedal, "is_limp", False)):
            return (f"{self.dev.pedal.name}: limp (the driver holds zero stiffness; recovering from a fault)",)
        return ()

    # -- haptics: follower effort -> leader torque -----------------------------------

    def haptics_tick(self, now_s: float) -> None:
        """The periodic leader loop: follows the leader's own motion (ĝ(q_lead) changes as it moves)."""
        sample = self.dev.leaders.read()
        with self._lock:
            self._leader = sample
        self._reflect(sample, self._fresh_state(), now_s, periodic=True)

    def _on_state_reflect(self, rec: Received[m.RobotState]) -> None:
        """A new follower effort sample is reflected at once, not on the next loop tick."""
        with self._lock:
            sample = self._leader
        if sample is not None:
            self._reflect(sample, rec, rec.t_recv_ns * 1e-9, periodic=False)

    def _reflect(self, sample: LeaderSample, rec: Received[m.RobotState] | None, now_s: float, periodic: bool) -> None:
        """Eq. (1) for both arms and the leader MIT write; serialised (Zenoh thread and loop share it)."""
        with self._reflect_lock:
            if rec is not None:
                # The loop may hold an older state than the subscriber just reflected: never step back in time.
                newest = self._newest_state
                if newest is not None and rec.t_recv_ns < newest.t_recv_ns:
                    rec = newest
                self._newest_state = rec
            force_on = self.channels.force
            leader_ok = self._leader_usable(sample, int(now_s * 1e9))
            cmds = []
            for i, side in enumerate(desc.SIDES):
                sl = slice(6 * i, 6 * i + 6)
                tau_fol = q_fol = e_in = None
                seq = None
                if rec is not None:
                    self._follower_health[i].update(follower_faults(rec.msg.faults, side))
                    if leader_ok and not self._follower_health[i].faults:
                        tau_fol, q_fol, seq = rec.msg.arm_tau_nm[sl], rec.msg.arm_q_rad[sl], rec.msg.header.seq
                        if rec.msg.arm_energy_in_j is not None:
                            e_in = rec.msg.arm_energy_in_j[sl]
                out = self.reflection[i].step(
                    sample.q_rad[sl],
                    tau_fol,
                    q_fol,
                    now_s,
                    sample_id=seq,
                    enabled=force_on,
                    dq_lead=sample.dq_radps[sl],
                    follower_energy_in_j=e_in,
                    rtt_s=self.round_trip.rtt_s,
                )
                self._arm_outs[i] = out
                cmds.append(out)
            self.dev.leaders.write(
                LeaderCommand(
                    q_rad=np.concatenate([c.q_target_rad for c in cmds]),
                    dq_radps=np.zeros(12),
                    kp=np.concatenate([c.kp for c in cmds]),
                    kd=np.concatenate([c.kd for c in cmds]),
                    tau_ff_nm=np.concatenate([c.tau_ff_nm for c in cmds]),
                )
            )
            if not periodic and rec is not None and not cmds[0].stale and m.same_host(rec.msg.header.source):
                self._reflect_latency.add((time.monotonic_ns() - rec.msg.header.t_mono_ns) * 1e-6)
            if not periodic:
                return
            self._haptic_ticks += 1
            if self._haptic_ticks % self._arm_cue_every != 0:
                return
            clamped = np.concatenate([c.limited for c in cmds]).astype(bool) | driver_tau_clamped(self.dev.leaders)
        stale_arms = np.array([c.stale for c in cmds], dtype=bool)
        self._arm_pub.put(
            m.ArmCue(
                header=self._arm_pub.header(),
                enabled=force_on,
                stale=bool(stale_arms.any()),
                arm_joint_names=desc.ARM_JOINT_NAMES,
                tau_ff_nm=m.f64(np.concatenate([c.tau_ff_nm for c in cmds])),
                tau_residual_nm=m.f64(np.concatenate([c.tau_residual_nm for c in cmds])),
                gravity_leader_nm=m.f64(np.concatenate([c.gravity_leader_nm for c in cmds])),
                clamped=clamped,
                tau_requested_nm=m.f64(np.concatenate([c.tau_eq1_nm for c in cmds])),
                tau_filtered_nm=m.f64(np.concatenate([c.tau_filtered_nm for c in cmds])),
                stale_arms=stale_arms,
                leader_faults=tuple(sample.faults),
                hold=bool(sample.faults),
                passivity_w_j=m.f64(np.concatenate([c.passivity_w_j for c in cmds])),
                passivity_damping_nms=m.f64(np.concatenate([c.passivity_damping_nms for c in cmds])),
                rtt_ms=-1.0 if self.round_trip.rtt_s is None else self.round_trip.rtt_s * 1e3,
            )
        )

    # -- command: pedal -> base, leaders -> arm targets, clearance -> pedal ------------

    def _drive_operator(self, now_s: float, pedal_q: np.ndarray) -> None:
        bridge = self.dev.operator
        if bridge is None:
            return
        if self.script_operator is not None:
            st = self._state.fresh(0.5)
            follower = (
                FollowerView(st.msg.mode == "TELEOP", np.asarray(st.msg.arm_q_rad), st.msg.mode)
                if st is not None and st.msg.arm_joint_names == desc.ARM_JOINT_NAMES
                else None
            )
            out = self.script_operator.step(now_s, pedal_q, follower, paused=not self._robot_reachable())
            bridge.set_operator_target(out.pedal_target_rad, out.arm_q_rad, out.gripper_m)
        elif self.cfg.operator_source == "dashboard":
            rec = self._operator_input.fresh(0.5)
            if rec is None:
                bridge.set_operator_target(np.zeros(3), None, None)  # the foot comes off a silent dashboard
                return
            op = rec.msg
            if op.arm_joint_names == desc.ARM_JOINT_NAMES:
                bridge.set_operator_target(
                    np.asarray(op.pedal_target_rad), np.asarray(op.arm_q_target_rad), np.asarray(op.gripper_m)
                )

    def _robot_reachable(self) -> bool:
        """The robot's state is recent (``operator.pause_after_s``) and the router link is up."""
        limit = self.cfg.operator.pause_after_s
        return limit <= 0 or (self.node.presence.router_up and self._state.fresh(limit) is not None)

    def _update_leader_health(self, leader: LeaderSample) -> bool:
        """Track leader faults; True while the robot must hold. Arranges the re-engage once they clear."""
        was = bool(self.leader_health.faults)
        if self.leader_health.update(tuple(leader.faults)):
            rec = self._state.get()
            self._resume_after_leader_fault = rec is not None and rec.msg.mode == "TELEOP"
        elif was and not leader.faults and self._resume_after_leader_fault:
            self._resume_after_leader_fault = False
            self._engaged_source = None  # our own hold: ask for TELEOP again (the robot checks the start deviation)
        return bool(leader.faults)

    def command_tick(self, now_s: float) -> None:
        pedal = self.dev.pedal.read()
        self._drive_operator(now_s, pedal.q_rad)
        with self._lock:
            leader = self._leader
            ch = self.channels
        if leader is None:
            leader = self.dev.leaders.read()
        now_ns = int(now_s * 1e9)
        pedal_faults = self._pedal_faults(pedal)
        self.pedal_health.update(pedal_faults)
        hold = self._update_leader_health(leader)
        leader_ok = self._leader_usable(leader, now_ns)
        # Guidance runs on the leader's joints (local, no round trip), but only while the follower's joint
        # state is fresh and that follower arm is not faulted: the robot must be following for a
        # reachability cue to mean anything. A stale or faulted leader sample switches it off too.
        joint_fresh = self.freshness.is_fresh(fresh_mod.JOINT_STATE, now_ns) and leader_ok
        state = self._state.get() if joint_fresh else None
        qs: list[np.ndarray | None] = []
        for i, side in enumerate(desc.SIDES):
            ok = state is not None and not follower_faults(state.msg.faults, side)
            qs.append(leader.q_rad[6 * i : 6 * i + 6] if ok else None)
        guide = self.guidance.step(qs[0], qs[1], now_s, enabled=ch.guidance)
        self._guide_out = guide
        clear_rec = self._clearance.fresh(self.freshness.budget_ms(fresh_mod.CLEARANCE) * 1e-3)
        fresh_clearance = np.asarray(clear_rec.msg.clearance_m) if clear_rec is not None else None
        clearance = fresh_clearance if ch.pedal else None
        if pedal_faults:
            # The pedal's reading cannot be trusted (and the driver holds it limp): no cue, no base motion.
            cue = self.pedal_cue.step(pedal.q_rad, None, now_s, enabled=ch.pedal)
            u_pedal = u_b = intent = m.Twist2D()
        else:
            cue = self.pedal_cue.step(
                pedal.q_rad, clearance, now_s, guidance_nm=guide.pedal_guidance_nm, enabled=ch.pedal
            )
            # The intent is gated by the clearance along its own direction whether or not the pedal cue is on.
            u_pedal = cue.twist
            intent, _ = gate_intent_by_clearance(guide.base_twist_intent, fresh_clearance, self.cfg.pedal)
            u_b = fuse_base_intent(u_pedal, intent)
        self._pedal_out = cue
        self.dev.pedal.write(
            PedalCommand(centre_rad=cue.spring_centre_rad, kp=cue.kp, kd=cue.kd, tau_ff_nm=cue.tau_ff_nm)
        )
        # What the driver really sent (a threaded driver's frames trail the write by up to one of its ticks).
        self._pedal_clamped, clamps = pedal_driver_clamps(self.dev.pedal)
        self.pedal_clamp.update(clamps)
        header = self._cmd_pub.header()
        self.round_trip.sent(header.seq, time.monotonic_ns())  # the clock the echo arrives on
        ledgers = [r.passivity.ledger for r in self.reflection]
        self._cmd_pub.put(
            m.WholeBodyCommand(
                header=header,
                base_twist=u_b,
                base_twist_pedal=u_pedal,
                base_twist_intent=intent,
                arm_joint_names=desc.ARM_JOINT_NAMES,
                arm_q_rad=m.f64(leader.q_rad),
                arm_dq_radps=m.f64(leader.dq_radps),
                gripper_names=desc.GRIPPER_NAMES,
                gripper_m=m.f64(leader.gripper_m),
                teleop=not hold,
                arm_energy_in_j=m.f64(np.concatenate([g.e_in_j for g in ledgers])),
                arm_energy_out_j=m.f64(np.concatenate([g.e_out_j for g in ledgers])),
            )
        )
        self._commands_sent += 1
        self._ticks += 1
        if self._ticks % self._cue_every == 0:
            self._publish_cues(cue, guide, ch, pedal_faults)
        if self._ticks % self._status_every == 0:
            self._publish_status(now_ns, ch)
        if self.cfg.auto_engage and not hold:
            self._maybe_engage(now_s)

    def _publish_cues(self, cue: Any, guide: Any, ch: ChannelsConfig, pedal_faults: tuple[str, ...]) -> None:
        self._pedal_pub.put(
            m.PedalCue(
                header=self._pedal_pub.header(),
                enabled=ch.pedal,
                stale=cue.stale,
                form=cue.form,
                direction_rad=cue.direction_rad if cue.direction_rad is not None else 0.0,
                clearance_m=cue.clearance_m if cue.clearance_m is not None else -1.0,
                weight_raw=cue.weight_raw,
                weight_filtered=cue.weight_filtered,
                spring_centre_rad=m.f64(cue.spring_centre_rad),
                resistance_nm=m.f64(cue.resistance_nm),
                guidance_nm=m.f64(cue.guidance_nm),
                pedal_q_rad=m.f64(cue.pedal_q_rad),
                device_faults=pedal_faults,
                base_zeroed=bool(pedal_faults),
                clamped=self._pedal_clamped.copy(),
            )
        )
        self._guide_pub.put(
            m.GuidanceCue(
                header=self._guide_pub.header(),
                enabled=ch.guidance,
                stale=bool(np.any(guide.stale)),
                arms=desc.SIDES,
                manipulability=m.f64(guide.manipulability_normalised),
                m_hat=m.f64(guide.m_hat),
                ee_pos_m=m.f64(guide.ee_pos_m),
                stretched=np.asarray(guide.stretched, dtype=bool),
                active=np.asarray(guide.active, dtype=bool),
                v_guide=m.f64(guide.v_guide),
                base_twist_intent=guide.base_twist_intent,
                stale_arms=np.asarray(guide.stale, dtype=bool),
            )
        )

    def _operator_progress(self) -> dict[str, Any]:
        op = self.script_operator
        if op is None:
            return {}
        index, steps, label, lap = op.progress
        return {
            "operator_step": label,
            "operator_step_index": index,
            "operator_steps": steps,
            "operator_lap": lap,
            "operator_done": op.done,
        }

    def _publish_status(self, now_ns: int, ch: ChannelsConfig) -> None:
        snap = self.freshness.snapshot(now_ns)
        on = tuple(name for name, flag in (("pedal", ch.pedal), ("force", ch.force), ("guidance", ch.guidance)) if flag)
        self._status_pub.put(
            m.CueStatus(
                header=self._status_pub.header(),
                inputs=snap.inputs,
                stale=snap.stale,
                age_ms=snap.age_ms,
                budget_ms=snap.budget_ms,
                stale_events=snap.stale_events,
                channels_enabled=on,
                **self._operator_progress(),
            )
        )
        c = self.node.counters
        c["commands_sent"] = self._commands_sent
        for name, events in zip(snap.inputs, snap.stale_events, strict=False):
            c[f"stale_events_{name}"] = float(events)
        c["pedal_fault_events"] = float(self.pedal_health.events)
        c["pedal_faulted"] = float(bool(self.pedal_health.faults))
        c["pedal_clamp_events"] = float(self.pedal_clamp.events)
        c["pedal_clamped"] = float(bool(self.pedal_clamp.fields))
        c["leader_fault_events"] = float(self.leader_health.events)
        c["leader_faulted"] = float(bool(self.leader_health.faults))
        c["follower_fault_events"] = float(sum(h.events for h in self._follower_health))
        c["implausible_efforts"] = float(sum(r.implausible_samples for r in self.reflection))

    #: Hold reasons the robot's own safety chose (not a person): while the operator still asks to move, the
    #: station asks for TELEOP again. Any other HOLD (the dashboard, a RESET, a fault) is someone's decision.
    REENGAGE_AFTER = frozenset({"watchdog", "start deviation"})

    def _maybe_engage(self, now_s: float) -> None:
        """Request TELEOP once per robot process, and again when the robot's own safety took it away.

        Called only while the operator asks to move. A restarted robot (a new session) starts in HOLD and
        is engaged again; a robot that drops out of TELEOP is noticed and logged once.
        """
        rec = self._state.get()
        if rec is None or self._commands_sent < 20:
            return
        st = rec.msg
        robot = (st.header.source, st.header.session)
        if st.mode == "TELEOP":
            if self._engaged_source == robot and self._lost_teleop is not None:
                log.info("station: robot back in TELEOP")
            self._engaged_source, self._lost_teleop = robot, None
            return
        if st.mode == "ESTOP":
            return
        if self._engaged_source == robot:
            why = f"{st.mode}: {st.hold_reason or 'no reason given'}"
            if self._lost_teleop != why:
                self._lost_teleop = why
                again = st.hold_reason in self.REENGAGE_AFTER
                log.warning(
                    "station: robot left TELEOP (%s); %s",
                    why,
                    "asking for TELEOP again while the operator requests it" if again else "not asking again",
                )
            if st.hold_reason not in self.REENGAGE_AFTER:
                return  # a HOLD someone chose
        if now_s - self._last_engage_try < 2.0:
            return
        self._last_engage_try = now_s
        threading.Thread(target=self._request_teleop, args=(robot,), daemon=True).start()

    def _request_teleop(self, source: tuple[str, int]) -> None:
        try:
            reply = self.node.request(
                keys.MODE.key(self.node.robot_id),
                m.ModeRequest(header=self._mode_stamp(), mode="TELEOP", reason="station engage"),
                m.ModeReply,
                timeout_s=2.0,
            )
        except TransportError as exc:
            log.warning("station: TELEOP request failed: %s", exc)
            return
        if reply.ok and reply.mode == "TELEOP":
            self._engaged_source, self._lost_teleop, self._last_refusal = source, None, ""
            log.info("station: robot engaged in TELEOP")
        elif reply.detail != self._last_refusal:  # the same refusal every 2 s is logged once
            self._last_refusal = reply.detail
            log.warning("station: robot refused TELEOP: %s", reply.detail)
        else:
            log.debug("station: robot refused TELEOP again: %s", reply.detail)


def run(cfg: StationServiceConfig, stop: threading.Event) -> int:
    raise_process_priority(cfg.rates.process_nice, "station")  # before any thread starts: they inherit it
    devices = DEVICES[cfg.devices](cfg)
    devices.pedal.connect()
    devices.leaders.connect()
    node: Node | None = None
    threads: list[threading.Thread] = []
    try:
        node = Node("station", cfg.robot_id, cfg.zenoh, stop=stop)
        svc = StationService(cfg, devices, node)
        nice, rt = cfg.rates.loop_nice, cfg.rates.loop_rt_priority
        haptics = RateLoop("station.haptics", cfg.rates.haptics_hz, nice=nice, rt_priority=rt)
        command = RateLoop("station.command", cfg.rates.command_hz, nice=nice, rt_priority=rt)
        node.loops += [haptics, command]
        t = threading.Thread(target=haptics.run, args=(svc.haptics_tick, stop), name="haptics", daemon=True)
        t.start()
        threads.append(t)
        c = cfg.channels
        log.info(
            "station: running (%s devices, operator %s, channels pedal %s force %s guidance %s)",
            cfg.devices,
            cfg.operator_source,
            c.pedal,
            c.force,
            c.guidance,
        )
        command.run(svc.command_tick, stop)
    finally:
        stop.set()
        for t in threads:
            t.join(timeout=2.0)
        devices.pedal.close()
        devices.leaders.close()
        for extra in devices.extras:
            close = getattr(extra, "close", None)
            if callable(close):
                close()
        if node is not None:
            node.close()
    return 0
