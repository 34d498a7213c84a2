"""SimPiperFirmware: a simulated PiPER arm that speaks the real frames on a virtual CAN channel.

What it models (and what is an assumption, marked as such):

* Frames: answers 0x4AF with a configurable version string (in 8-byte frames;
  the real reply's framing is undocumented), obeys 0x471 enable/disable (a
  disabled joint is limp; 0x261-0x266 bit6 reflects it), 0x151 control/move
  modes, 0x155-0x157 joint targets, 0x159 gripper, 0x15A-0x15F MIT (CRC checked
  on the <= S-V1.8-7 layout; frames with a bad CRC are dropped and counted),
  0x150 e-stop/resume and 0x470 linkage config. Which 0x471 "all motors" code the
  firmware accepts is [UNCONFIRMED] (7 for piper_sdk, 0xFF for pyAgxArm); the sim
  accepts both by default, or only those in ``enable_all_codes``.
* Firmware torque scaling, from the version's :class:`FirmwareProfile`: the
  MIT feed-forward executes as ``t x mit_torque_scale`` (x4 on J1-3 for <=
  S-V1.8-2) and the reported effort is ``tau / effort_scale``. Whether the
  firmware also scales the kp/kd terms is [UNCONFIRMED]; the sim scales only the
  feed-forward (Q&A.MD §3.1 speaks of "the target torque"). What the wire kp/kd
  mean at the joint is [UNCONFIRMED] too (docs/design.md: AgileX's own reference
  gains kp 10, kd 0.8 hold the arm tightly, so they cannot be joint-side
  N·m/rad); the sim maps them with ``kp_scale`` (description.PIPER.mit_kp_scale)
  N·m/rad and ``kd_scale`` (``mit_kd_scale``) N·m·s/rad per wire unit, the
  same mapping the project's other simulations use.
* Dynamics per joint: inertia, viscous damping, an optional gravity load
  (``gravity_model(q)``, e.g. the Pinocchio model, or a per-joint ``g sin(q + phase)``),
  hard stops and the err_code angle-limit bits (set more than
  ``limit_flag_tolerance_rad`` beyond a soft limit; the real firmware's threshold
  is [NOT FOUND]). The stops lie a little beyond the SDK limits, except the two
  the folded home pose rests on (J2's lower and J3's upper limit, both 0, where
  the arm's zero is): those limits *are* the mechanical stops, so an arm resting
  at home reads 0, not past its limit, and raises no bit. Integrated implicitly
  in the stiffness and damping, so high gains stay stable at the 1 ms step.
* Position mode (MOVE J, 0x00 flag): a setpoint slews to the target at
  ``max_speed_radps x speed%``; a stiff firmware loop tracks it and compensates
  the arm's own gravity (the real arm tracks tightly in this mode). With the
  0xAD flag ("fast response" MOVE J) the setpoint jumps, with lower stiffness.
* E-stop (0x150 0x01): commands are ignored and the joints are only damped;
  resume (0x02) clears it, disables the motors and drops to standby, following
  piper_sdk's ResetPiper docstring ("loses power immediately and clears errors").
  The real arm's exact e-stop behaviour is [UNCONFIRMED].
* Feedback rates: 0x2A1, 0x2A5-0x2A7, 0x2A8 and 0x251-0x256 at
  ``feedback_rate_hz`` and 0x261-0x266 at ``low_speed_rate_hz``, 200 Hz each by
  default. Real rates are [NOT FOUND] (§1.14); 200 Hz follows piper_ros and
  AgileX's 200 Hz gravity loop.
* Operator input: :meth:`set_external_target` (a hand pulling the joints toward a
  pose through a spring) and :meth:`set_external_torque`.

Fault injection: :meth:`go_silent`/:meth:`resume_feedback`, :meth:`silence_low_speed`
(only 0x261-0x266 stop), :meth:`bus_off`/
:meth:`recover_bus` (through :class:`~..canbus.FaultInjector`),
:meth:`unplug`/:meth:`replug` (cable: silence + ACK error frames; adapter: the
host's bus raises; optionally with a power loss), :meth:`corrupt_feedback`
(wrong DLC / garbage), :meth:`send_out_of_range`, :meth:`flip_command_bits`
(bad CRC), :meth:`set_driver_fault` (foc_status bits).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import random
import struct
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import can
import numpy as np

from ...config import setting
from ...description.piper import PIPER
from ..canbus import CAN_ERR_ACK, CAN_ERR_CRTL, SimCanDevice, fault_injector
from . import protocol as pp
from .firmware import FirmwareProfile, parse_version, profile_for

log = logging.getLogger(__name__)

N = pp.N_JOINTS
_S_STATUS = struct.Struct(">BBBBBBH")
_S_II = struct.Struct(">ii")
_S_HS = struct.Struct(">hhi")
_S_GRIP = struct.Struct(">ihBB")
_S_LS = struct.Struct(">HhbBH")
#: SDK software joint limits (piper_param_manager.py), rad.
SDK_Q_MIN_RAD = pp.SDK_Q_MIN_RAD
SDK_Q_MAX_RAD = pp.SDK_Q_MAX_RAD
#: Mechanical stops this far beyond the SDK limits: 0 where the limit is a stop of the home pose (J2 min, J3 max).
STOP_MARGIN_MIN_RAD = tuple(0.0 if at_stop else 0.05 for at_stop in pp.HOME_STOP_AT_MIN)
STOP_MARGIN_MAX_RAD = tuple(0.0 if at_stop else 0.05 for at_stop in pp.HOME_STOP_AT_MAX)


@dataclass(frozen=True)
class SimPiperParams:
    """Physical and firmware parameters of the simulated arm (joint side, SI)."""

    inertia_kgm2: tuple[float, ...] = setting(
        (0.05, 0.08, 0.04, 0.01, 0.01, 0.005), "Effective joint inertia (links + reflected rotor)", unit="kg m^2"
    )
    damping_nms: tuple[float, ...] = setting(
        (0.3, 0.3, 0.2, 0.05, 0.05, 0.03), "Viscous joint friction", unit="N m s/rad"
    )
    gravity_nm: tuple[float, ...] = setting(
        (0.0,) * N, "Gravity-like load amplitude g in -g sin(q + phase)", unit="N m"
    )
    gravity_phase_rad: tuple[float, ...] = setting((0.0,) * N, "Phase of the gravity-like load", unit="rad")
    q_min_rad: tuple[float, ...] = setting(SDK_Q_MIN_RAD, "Soft joint limits (err_code bits beyond)", unit="rad")
    q_max_rad: tuple[float, ...] = setting(SDK_Q_MAX_RAD, "Soft joint limits (err_code bits beyond)", unit="rad")
    stop_margin_min_rad: tuple[float, ...] = setting(
        STOP_MARGIN_MIN_RAD,
        "Mechanical stops this far below the lower soft limits (0: the limit is the stop, as J2's at home)",
        unit="rad",
    )
    stop_margin_max_rad: tuple[float, ...] = setting(
        STOP_MARGIN_MAX_RAD,
        "Mechanical stops this far above the upper soft limits (0: the limit is the stop, as J3's at home)",
        unit="rad",
    )
    limit_flag_tolerance_rad: float = setting(
        0.01,
        "err_code angle-limit bit when a joint is more than this beyond a soft limit (real threshold [NOT FOUND])",
        min=0.0,
        unit="rad",
    )
    tau_max_nm: tuple[float, ...] = setting((32.0, 32.0, 32.0, 10.0, 10.0, 10.0), "Motor torque saturation", unit="N m")
    kp_scale: tuple[float, ...] = setting(
        PIPER.mit_kp_scale, "Joint stiffness per unit of MIT wire kp (the one simulated mapping) [UNCONFIRMED]"
    )
    kd_scale: tuple[float, ...] = setting(
        PIPER.mit_kd_scale, "Joint damping per unit of MIT wire kd (the one simulated mapping) [UNCONFIRMED]"
    )
    position_kp: tuple[float, ...] = setting(
        (400.0, 600.0, 400.0, 100.0, 100.0, 50.0), "Firmware position loop stiffness (MOVE J, hold)", unit="N m/rad"
    )
    fast_position_kp: tuple[float, ...] = setting(
        (100.0, 150.0, 100.0, 25.0, 25.0, 12.0), "Stiffness of the 'fast response' MOVE J + 0xAD mode", unit="N m/rad"
    )
    max_speed_radps: tuple[float, ...] = setting((3.0,) * N, "MOVE J joint speed at 100 %", unit="rad/s")
    estop_damping_nms: float = setting(
        2.0, "Joint damping while e-stopped [UNCONFIRMED behaviour]", min=0.0, unit="N m s/rad"
    )
    feedback_rate_hz: float = setting(
        200.0, "0x2A1, 0x2A5-0x2A8, 0x251-0x256 rate (real rate [NOT FOUND])", min=1.0, unit="Hz"
    )
    low_speed_rate_hz: float = setting(200.0, "0x261-0x266 rate (real rate [NOT FOUND])", min=1.0, unit="Hz")
    physics_dt_s: float = setting(
        0.002, "Largest integration step (implicit in stiffness and damping)", min=1e-5, max=0.01, unit="s"
    )
    voltage_v: float = setting(48.0, "Reported bus voltage", unit="V")
    temp_c: int = setting(25, "Reported driver and motor temperature", unit="degC")
    gripper_speed_mps: float = setting(0.1, "Gripper stroke speed", min=0.0, unit="m/s")
    gripper_max_m: float = setting(0.07, "Gripper stroke range", min=0.0, unit="m")
    comm_timeout_s: float | None = setting(
        None,
        "Disable the motors after this long without commands ([NOT FOUND] on the real arm; unset: keep the last)",
        unit="s",
    )


@dataclass(frozen=True)
class SimPiperState:
    """A snapshot of the simulated arm (arm frame, joint units)."""

    q_rad: np.ndarray
    dq_radps: np.ndarray
    tau_motor_nm: np.ndarray
    enabled: tuple[bool, ...]
    ctrl_mode: int
    move_mode: int
    mit_flag: int
    estopped: bool
    gripper_m: float
    mit_last: tuple[pp.MitCommand | None, ...]
    frames_rx: int
    mit_frames: int
    crc_errors: int
    ignored_frames: int
    enable_frames: int
    last_enable_motor_num: int | None = None


@dataclass(frozen=True)
class _Law:
    K: np.ndarray
    D: np.ndarray
    qr: np.ndarray
    vr: np.ndarray
    ff: np.ndarray
    sp: np.ndarray
    gc: np.ndarray
    targets: np.ndarray = field(default_factory=lambda: np.full(N, np.nan))
    any_sp: bool = False


@dataclass
class _Joint:
    mit: pp.MitCommand | None = None
    pos_target: float | None = None
    fresh: bool = False  # a command for the current mode arrived since enable


@dataclass
class _Faults:
    silent: bool = False
    low_speed_silent: bool = False
    deaf: bool = False
    cable_unplugged: bool = False
    corrupt_left: int = 0
    out_of_range_left: int = 0
    flip_left: int = 0
    foc_bits: list[int] = field(default_factory=lambda: [0] * N)


class SimPiperFirmware(SimCanDevice):
    """The simulated arm on virtual channel ``channel`` (see the module docstring)."""

    thread_prefix = "sim-piper"

    def __init__(
        self,
        channel: str,
        *,
        version: str = "S-V1.8-3",
        params: SimPiperParams | None = None,
        id_offset: int = 0,
        q0_rad: Sequence[float] | None = None,
        firmware_text: str | None = None,
        start: bool = True,
        seed: int = 0,
        gravity_model: Callable[[np.ndarray], np.ndarray] | None = None,
        enable_all_codes: Sequence[int] = (pp.ENABLE_ALL_SDK, pp.ENABLE_ALL_ALT),
    ) -> None:
        parse_version(version)
        self.enable_all_codes = tuple(enable_all_codes)
        self.last_enable_motor_num: int | None = None
        self._gravity_model = gravity_model
        super().__init__(channel)
        self.version = version
        self.profile: FirmwareProfile = profile_for(version)
        self.p = params or SimPiperParams()
        self.ids = pp.PiperIds(id_offset)
        self.firmware_text = firmware_text if firmware_text is not None else version
        self._rng = random.Random(seed)
        p = self.p
        self._M = np.asarray(p.inertia_kgm2, dtype=np.float64)
        self._b = np.asarray(p.damping_nms, dtype=np.float64)
        self._g = np.asarray(p.gravity_nm, dtype=np.float64)
        self._gphase = np.asarray(p.gravity_phase_rad, dtype=np.float64)
        self._qlo = np.asarray(p.q_min_rad, dtype=np.float64)
        self._qhi = np.asarray(p.q_max_rad, dtype=np.float64)
        self._taumax = np.asarray(p.tau_max_nm, dtype=np.float64)
        self._tscale = np.asarray(self.profile.mit_torque_scale, dtype=np.float64)
        self._escale = np.asarray(self.profile.effort_scale, dtype=np.float64)
        self._coef = np.asarray(pp.EFFORT_COEFF, dtype=np.float64)
        self._kps = np.asarray(p.kp_scale, dtype=np.float64)
        self._kds = np.asarray(p.kd_scale, dtype=np.float64)
        self._pkp = np.asarray(p.position_kp, dtype=np.float64)
        self._fkp = np.asarray(p.fast_position_kp, dtype=np.float64)
        self._vmax = np.asarray(p.max_speed_radps, dtype=np.float64)

        q0 = np.zeros(N) if q0_rad is None else np.asarray(q0_rad, dtype=np.float64)
        self._q = q0.copy()
        self._dq = np.zeros(N)
        self._tau_m = np.zeros(N)
        self._q_sp = q0.copy()  # position-mode setpoint
        self._v_sp = np.zeros(N)
        self._q_hold = q0.copy()
        self._enabled = np.zeros(N, dtype=bool)
        self._joints = [_Joint() for _ in range(N)]
        self._law: _Law | None = None
        self._stop_lo = self._qlo - np.abs(np.asarray(p.stop_margin_min_rad, dtype=np.float64))
        self._stop_hi = self._qhi + np.abs(np.asarray(p.stop_margin_max_rad, dtype=np.float64))
        self.ctrl_mode = pp.CTRL_MODE_STANDBY
        self.move_mode = pp.MOVE_P
        self.mit_flag = pp.MIT_FLAG_POS_VEL
        self.speed_pct = 0
        self.estopped = False
        self.arm_status = 0x00
        self.linkage = pp.LINKAGE_NONE
        self._ext_q: np.ndarray | None = None
        self._ext_k = np.zeros(N)
        self._ext_d = np.zeros(N)
        self._ext_tau = np.zeros(N)
        self._grip = 0.0
        self._grip_target = 0.0
        self._grip_effort_limit = 1.0
        self._grip_enabled = False
        self._grip_zeroed = True
        self._grip_object_m: float | None = None
        self._grip_effort = 0.0
        self._grip_external: float | None = None
        self._faults = _Faults()
        self._last_cmd_s = time.monotonic()
        # Counters.
        self.frames_rx = 0
        self.mit_frames = 0
        self.crc_errors = 0
        self.ignored_frames = 0
        self.enable_frames = 0
        self.feedback_frames = 0

        self._lock = threading.RLock()
        self._t = time.monotonic()
        if start:
            self.start()

    # ------------------------------------------------------------------ lifecycle (SimCanDevice)

    def _on_start(self, now_s: float) -> None:
        self._t = now_s

    def _describe(self) -> str:
        return f"simulated PiPER ({self.version})"

    # ------------------------------------------------------------------ operator input

    def set_external_target(
        self, q_rad: Sequence[float] | np.ndarray | None, stiffness: float = 5.0, damping: float = 0.2
    ) -> None:
        """A hand pulling the joints toward ``q_rad`` through a spring (None lets go)."""
        with self._lock:
            if q_rad is None:
                self._ext_q = None
                self._ext_k = np.zeros(N)
                self._ext_d = np.zeros(N)
            else:
                self._ext_q = np.asarray(q_rad, dtype=np.float64).copy()
                self._ext_k = np.full(N, float(stiffness))
                self._ext_d = np.full(N, float(damping))

    def set_external_torque(self, tau_nm: Sequence[float] | np.ndarray) -> None:
        """An external joint torque (contact, a push)."""
        with self._lock:
            self._ext_tau = np.asarray(tau_nm, dtype=np.float64).copy()

    def set_external_gripper(self, stroke_m: float | None) -> None:
        """An operator's hand holds the gripper (a leader's handle) at this stroke (None lets go)."""
        with self._lock:
            self._grip_external = stroke_m

    def set_gripper_object(self, width_m: float | None) -> None:
        """An object of this width between the fingers stops the gripper closing (None: nothing)."""
        with self._lock:
            self._grip_object_m = width_m

    def set_state(
        self, q_rad: Sequence[float] | np.ndarray, dq_radps: Sequence[float] | np.ndarray | None = None
    ) -> None:
        """Teleport the joints (tests)."""
        with self._lock:
            self._q = np.asarray(q_rad, dtype=np.float64).copy()
            self._dq = np.zeros(N) if dq_radps is None else np.asarray(dq_radps, dtype=np.float64).copy()
            self._q_sp = self._q.copy()
            self._q_hold = self._q.copy()
            self._law = None

    # ------------------------------------------------------------------ fault injection

    def go_silent(self) -> None:
        """Stop sending any feedback (commands are still obeyed)."""
        self._faults.silent = True
        log.info("sim PiPER %s: silent", self.channel)

    def resume_feedback(self) -> None:
        self._faults.silent = False
        log.info("sim PiPER %s: feedback resumed", self.channel)

    def silence_low_speed(self, on: bool = True) -> None:
        """Stop (or resume) only the 0x261-0x266 driver frames (the enable bits); the rest keeps streaming."""
        self._faults.low_speed_silent = on

    def bus_off(self) -> None:
        """The host's controller goes bus-off (see FaultInjector.bus_off)."""
        fault_injector(self.channel).bus_off()

    def recover_bus(self) -> None:
        fault_injector(self.channel).recover()

    def unplug(self, *, kind: str = "cable", power_loss: bool = False) -> None:
        """Unplug mid-stream. ``cable``: the arm goes silent and deaf and the host sees ACK error frames;
        ``adapter``: the host's USB adapter disappears (its bus raises). ``power_loss``: the arm loses power
        (motors disabled, standby) as when the cable carries its supply."""
        with self._lock:
            self._faults.silent = True
            self._faults.deaf = True
            self._faults.cable_unplugged = kind == "cable"
            if power_loss:
                self._power_loss()
                self._law = None
        if kind == "adapter":
            fault_injector(self.channel).unplug()
        elif kind == "cable":
            fault_injector(self.channel).inject_error_frames(3, CAN_ERR_ACK | CAN_ERR_CRTL)
        else:
            raise ValueError("kind must be 'cable' or 'adapter'")
        log.info("sim PiPER %s: unplugged (%s%s)", self.channel, kind, ", power lost" if power_loss else "")

    def replug(self) -> None:
        with self._lock:
            self._faults.silent = False
            self._faults.deaf = False
            self._faults.cable_unplugged = False
        inj = fault_injector(self.channel)
        if inj.is_unplugged:
            inj.replug()
        log.info("sim PiPER %s: replugged", self.channel)

    def corrupt_feedback(self, n_frames: int) -> None:
        """The next ``n_frames`` feedback frames go out truncated or as garbage."""
        self._faults.corrupt_left = n_frames

    def send_out_of_range(self, n_frames: int) -> None:
        """The next ``n_frames`` joint-feedback frames carry absurd angles (±1000 rad)."""
        self._faults.out_of_range_left = n_frames

    def flip_command_bits(self, n_frames: int) -> None:
        """Flip bit 0 of byte 0 in each of the next ``n_frames`` MIT frames received.

        The 4-bit XOR CRC catches flips in the low nibbles of bytes 0-6 (this one); a flip in a high nibble
        passes it undetected, as it would on the real arm.
        """
        self._faults.flip_left = n_frames

    def set_driver_fault(self, joint: int, bits: int, *, disable: bool = False) -> None:
        """Set foc_status fault bits on joint ``joint`` (0-5); e.g. 1 << 2 driver over-current."""
        with self._lock:
            self._faults.foc_bits[joint] = bits & pp.FOC_FAULT_MASK
            if disable:
                self._enabled[joint] = False
                self._law = None

    def set_feedback_rate(self, hz: float) -> None:
        self.p = dataclasses.replace(self.p, feedback_rate_hz=hz)

    # ------------------------------------------------------------------ state

    def snapshot(self) -> SimPiperState:
        with self._lock:
            return SimPiperState(
                q_rad=self._q.copy(),
                dq_radps=self._dq.copy(),
                tau_motor_nm=self._tau_m.copy(),
                enabled=tuple(bool(e) for e in self._enabled),
                ctrl_mode=self.ctrl_mode,
                move_mode=self.move_mode,
                mit_flag=self.mit_flag,
                estopped=self.estopped,
                gripper_m=self._grip,
                mit_last=tuple(j.mit for j in self._joints),
                frames_rx=self.frames_rx,
                mit_frames=self.mit_frames,
                crc_errors=self.crc_errors,
                ignored_frames=self.ignored_frames,
                enable_frames=self.enable_frames,
                last_enable_motor_num=self.last_enable_motor_num,
            )

    def gravity_nm(self, q_rad: np.ndarray | None = None) -> np.ndarray:
        """The load torque gravity applies at ``q`` (arm frame): ``-gravity_model(q)`` or ``-g sin(q + phase)``."""
        with self._lock:
            q = self._q if q_rad is None else q_rad
            if self._gravity_model is not None:
                out: np.ndarray = -np.asarray(self._gravity_model(q), dtype=np.float64)
            else:
                out = -self._g * np.sin(q + self._gphase)
            return out

    # ------------------------------------------------------------------ thread

    def _run(self) -> None:
        next_fb = time.monotonic()
        next_ls = next_fb
        next_err = next_fb
        bus = self._bus
        assert bus is not None
        while not self._stop.is_set():
            now = time.monotonic()
            wait = max(0.0, min(next_fb, next_ls) - now)
            try:
                msg = bus.recv(timeout=min(wait, 0.01))
            except can.CanError:
                msg = None
            now = time.monotonic()
            with self._lock:
                if msg is not None and now - self._t >= 0.001:  # apply commands at their arrival (a burst once)
                    self._advance(now)
                while msg is not None:  # drain the burst (0x151 + six MIT frames) in one wake-up
                    if not msg.is_error_frame:
                        self._handle(msg, now)
                        self._law = None
                    try:
                        msg = bus.recv(timeout=0.0)
                    except can.CanError:
                        msg = None
                if self._faults.cable_unplugged and now >= next_err:
                    next_err = now + 0.02
                    fault_injector(self.channel).inject_error_frames(1, CAN_ERR_ACK | CAN_ERR_CRTL)
                out: list[tuple[int, bytes]] = []
                if now >= min(next_fb, next_ls):
                    self._advance(now)
                if now >= next_fb:
                    out += self._fast_feedback()
                    next_fb = _next_tick(next_fb, now, 1.0 / self.p.feedback_rate_hz)
                if now >= next_ls:
                    if not self._faults.low_speed_silent:
                        out += self._low_speed_feedback()
                    next_ls = _next_tick(next_ls, now, 1.0 / self.p.low_speed_rate_hz)
            if out and not self._faults.silent:
                self._send_all(bus, out)

    def _send_all(self, bus: can.BusABC, frames: list[tuple[int, bytes]]) -> None:
        for aid, data in frames:
            f = self._faults
            if f.corrupt_left > 0:
                f.corrupt_left -= 1
                data = data[:5] if self._rng.random() < 0.5 else bytes(self._rng.getrandbits(8) for _ in range(8))
            try:
                bus.send(can.Message(arbitration_id=aid, data=data, dlc=len(data), is_extended_id=False))
                self.feedback_frames += 1
            except can.CanError:
                pass

    # ------------------------------------------------------------------ physics

    def _advance(self, now: float) -> None:
        span = now - self._t
        if span <= 0:
            return
        n = max(1, math.ceil(span / self.p.physics_dt_s))
        if n > 200:  # starved for a long time: do not spend ages catching up
            n = 200
        h = span / n
        law = self._law if self._law is not None else self._build_law()
        g_load = self.gravity_nm()  # once per advance: it changes little within a few ms
        for _ in range(n):
            self._step(h, law, g_load)
        self._t = now

    def _build_law(self) -> _Law:
        """The motor law per joint for the current commands: K (q_ref - q) + D (v_ref - dq) + ff.

        Cached until a command or state change (``self._law = None``); ``sp`` marks joints that follow the
        position-mode setpoint, ``gc`` joints whose firmware loop compensates gravity.
        """
        K = np.zeros(N)
        D = np.zeros(N)
        qr = np.zeros(N)
        vr = np.zeros(N)
        ff = np.zeros(N)
        sp = np.zeros(N, dtype=bool)
        gc = np.zeros(N, dtype=bool)
        if self.estopped:
            D[:] = np.where(self._enabled, self.p.estop_damping_nms, 0.0)
            self._law = _Law(K, D, qr, vr, ff, sp, gc)
            return self._law
        mit_mode = (
            self.ctrl_mode == pp.CTRL_MODE_CAN and self.move_mode == pp.MOVE_M and self.mit_flag == pp.MIT_FLAG_MIT
        )
        for j in range(N):
            if not self._enabled[j]:
                continue
            jt = self._joints[j]
            if mit_mode and jt.fresh and jt.mit is not None:
                c = jt.mit
                K[j] = c.kp * self._kps[j]
                D[j] = c.kd * self._kds[j]
                qr[j] = c.p_rad
                vr[j] = c.v_radps
                ff[j] = c.t_nm * self._tscale[j]
            elif self.ctrl_mode == pp.CTRL_MODE_CAN and jt.fresh and jt.pos_target is not None:
                kp = self._fkp[j] if self.mit_flag == pp.MIT_FLAG_MIT else self._pkp[j]
                K[j] = kp
                D[j] = 2.0 * math.sqrt(kp * self._M[j])
                sp[j] = True
                gc[j] = True
            else:  # enabled, no command for the current mode yet: hold where it was enabled
                K[j] = self._pkp[j]
                D[j] = 2.0 * math.sqrt(self._pkp[j] * self._M[j])
                qr[j] = self._q_hold[j]
                gc[j] = True
        targets = np.array([np.nan if jt.pos_target is None else jt.pos_target for jt in self._joints])
        self._law = _Law(K, D, qr, vr, ff, sp, gc, targets, bool(sp.any()))
        return self._law

    def _step(self, h: float, law: _Law, g_load: np.ndarray) -> None:
        qr, vr = law.qr, law.vr
        if law.any_sp:  # position-mode setpoint slews toward its target
            tgt = law.targets
            if self.mit_flag == pp.MIT_FLAG_MIT:
                self._q_sp = np.where(law.sp, tgt, self._q_sp)
                self._v_sp = np.zeros(N)
            else:
                vmax = self._vmax * (max(self.speed_pct, 1) / 100.0) * h
                stepv = np.clip(np.where(law.sp, tgt - self._q_sp, 0.0), -vmax, vmax)
                self._q_sp = self._q_sp + stepv
                self._v_sp = stepv / h
            qr = np.where(law.sp, self._q_sp, qr)
            vr = np.where(law.sp, self._v_sp, vr)
        ff = np.where(law.gc, -g_load, law.ff)
        K, D = law.K, law.D
        q, dq = self._q, self._dq
        tau_explicit = K * (qr - q) + D * (vr - dq) + ff
        sat = np.abs(tau_explicit) > self._taumax
        if sat.any():
            K = np.where(sat, 0.0, K)
            D = np.where(sat, 0.0, D)
            ff = np.where(sat, np.clip(tau_explicit, -self._taumax, self._taumax), ff)
        Ke = self._ext_k
        qe = self._ext_q if self._ext_q is not None else q
        Ktot = K + Ke
        Dtot = D + self._ext_d + self._b
        c = K * qr + D * vr + ff + Ke * qe + g_load + self._ext_tau
        M = self._M
        dq_new = (M * dq + h * (c - Ktot * q)) / (M + h * Dtot + (h * h) * Ktot)
        q_new = q + h * dq_new
        if ((q_new < self._stop_lo) | (q_new > self._stop_hi)).any():
            below = q_new < self._stop_lo
            above = q_new > self._stop_hi
            q_new = np.clip(q_new, self._stop_lo, self._stop_hi)
            dq_new = np.where(below, np.maximum(dq_new, 0.0), np.where(above, np.minimum(dq_new, 0.0), dq_new))
        self._tau_m = K * (qr - q_new) + D * (vr - dq_new) + ff
        self._q = q_new
        self._dq = dq_new
        # Gripper.
        if self._grip_external is not None:
            self._grip = min(max(self._grip_external, 0.0), self.p.gripper_max_m)
            self._grip_effort = 0.0
            return
        target = self._grip_target if self._grip_enabled else self._grip
        if self._grip_object_m is not None:
            target = max(target, self._grip_object_m)
        d = target - self._grip
        if d != 0.0:
            stepg = max(-self.p.gripper_speed_mps * h, min(self.p.gripper_speed_mps * h, d))
            self._grip += stepg
        blocked = (
            self._grip_object_m is not None
            and self._grip_enabled
            and self._grip_target < self._grip_object_m
            and abs(self._grip - self._grip_object_m) < 1e-4
        )
        self._grip_effort = self._grip_effort_limit if blocked else 0.0

    # ------------------------------------------------------------------ frames in

    def _handle(self, msg: can.Message, now: float) -> None:
        if self._faults.deaf:
            return
        self.frames_rx += 1
        aid = msg.arbitration_id
        data = bytes(msg.data)
        ids = self.ids
        try:
            if aid in ids.mit_ctrl:
                self._on_mit(aid - ids.mit_ctrl[0], data)
            elif aid == ids.motion_ctrl_2:
                self._on_ctrl2(pp.decode_motion_ctrl_2(data))
            elif aid in ids.joint_ctrl:
                self._on_joint_ctrl(aid - ids.joint_ctrl[0], pp.decode_joint_pair(data))
            elif aid == pp.MOTOR_ENABLE:
                self._on_enable(pp.decode_motor_enable(data))
            elif aid == ids.motion_ctrl_1:
                self._on_ctrl1(pp.decode_motion_ctrl_1(data))
            elif aid == ids.gripper_ctrl:
                self._on_gripper(pp.decode_gripper_ctrl(data))
            elif aid == pp.FIRMWARE_READ and data[:1] == b"\x01":
                self._reply_firmware()
            elif aid == pp.LINKAGE_CONFIG:
                self._on_linkage(pp.decode_linkage_config(data))
            else:
                self.ignored_frames += 1
                return
        except pp.FrameError:
            self.ignored_frames += 1
            return
        self._last_cmd_s = now

    def _commands_ignored(self) -> bool:
        return self.estopped or self.linkage == pp.LINKAGE_TEACH_INPUT

    def _on_mit(self, j: int, data: bytes) -> None:
        if self._faults.flip_left > 0:
            self._faults.flip_left -= 1
            data = bytes([data[0] ^ 0x01]) + data[1:]
        raw, ok = pp.unpack_mit_raw(data, self.profile)
        if not ok:
            self.crc_errors += 1
            return
        self.mit_frames += 1
        if self._commands_ignored() or parse_version(self.version) < (1, 5, 2):
            self.ignored_frames += 1
            return
        jt = self._joints[j]
        jt.mit = pp.mit_from_raw(raw, self.profile)
        jt.pos_target = None
        jt.fresh = True

    def _on_ctrl2(self, c: pp.MotionCtrl2) -> None:
        if self._commands_ignored():
            self.ignored_frames += 1
            return
        mode_changed = (c.move_mode, c.mit_mode) != (self.move_mode, self.mit_flag)
        self.ctrl_mode = c.ctrl_mode
        self.move_mode = c.move_mode
        self.mit_flag = c.mit_mode
        self.speed_pct = c.speed_pct
        if mode_changed:
            for jt in self._joints:
                jt.fresh = False
            self._q_hold = self._q.copy()
            self._q_sp = self._q.copy()

    def _on_joint_ctrl(self, k: int, pair: pp.JointPair) -> None:
        if self._commands_ignored() or self.move_mode != pp.MOVE_J:
            self.ignored_frames += 1
            return
        for j, v in ((2 * k, pair.first_rad), (2 * k + 1, pair.second_rad)):
            jt = self._joints[j]
            if not jt.fresh or jt.pos_target is None:
                self._q_sp[j] = self._q[j]
            jt.pos_target = float(np.clip(v, self._qlo[j], self._qhi[j]))
            jt.mit = None
            jt.fresh = True

    def _on_enable(self, c: pp.MotorEnable) -> None:
        self.enable_frames += 1
        self.last_enable_motor_num = c.motor_num
        all_codes = (pp.ENABLE_ALL_SDK, pp.ENABLE_ALL_ALT)
        if self.estopped or (c.motor_num in all_codes and c.motor_num not in self.enable_all_codes):
            self.ignored_frames += 1
            return
        joints = range(N) if c.motor_num in all_codes else [c.motor_num - 1]
        for j in joints:
            if j >= N:
                continue
            if c.enable and not self._enabled[j]:
                self._q_hold[j] = self._q[j]
                self._q_sp[j] = self._q[j]
                self._joints[j].fresh = False
            self._enabled[j] = c.enable
        if c.motor_num in all_codes:
            self._grip_enabled = c.enable

    def _on_ctrl1(self, c: pp.MotionCtrl1) -> None:
        if c.emergency_stop == pp.ESTOP_QUICK:
            self.estopped = True
            self.arm_status = 0x01
        elif c.emergency_stop == pp.ESTOP_RESUME:
            self.estopped = False
            self.arm_status = 0x00
            self._enabled[:] = False
            self.ctrl_mode = pp.CTRL_MODE_STANDBY
            for jt in self._joints:
                jt.fresh = False
            self._faults.foc_bits = [0] * N

    def _on_gripper(self, c: pp.GripperCtrl) -> None:
        if self._commands_ignored():
            self.ignored_frames += 1
            return
        if c.set_zero == pp.GRIPPER_SET_ZERO:
            self._grip = 0.0
            self._grip_zeroed = True
        self._grip_enabled = c.status_code in (pp.GRIPPER_ENABLE, pp.GRIPPER_ENABLE_CLEAR)
        self._grip_target = float(np.clip(c.stroke_m, 0.0, self.p.gripper_max_m))
        self._grip_effort_limit = c.effort_nm

    def _on_linkage(self, c: pp.LinkageConfig) -> None:
        if c.linkage_config == pp.LINKAGE_TEACH_INPUT:
            self.linkage = c.linkage_config
            self.ctrl_mode = pp.CTRL_MODE_LINKAGE_TEACH
        elif c.linkage_config == pp.LINKAGE_MOTION_OUTPUT:
            self.linkage = c.linkage_config
            self.ctrl_mode = pp.CTRL_MODE_STANDBY

    def _reply_firmware(self) -> None:
        bus = self._bus
        if bus is None or self._faults.silent:
            return
        for chunk in pp.encode_firmware_reply(self.firmware_text):
            try:
                bus.send(can.Message(arbitration_id=pp.FIRMWARE_READ, data=chunk, dlc=8, is_extended_id=False))
            except can.CanError:
                return

    def _power_loss(self) -> None:
        self._enabled[:] = False
        self.ctrl_mode = pp.CTRL_MODE_STANDBY
        self.move_mode = pp.MOVE_P
        self.mit_flag = pp.MIT_FLAG_POS_VEL
        for jt in self._joints:
            jt.fresh = False
            jt.mit = None
            jt.pos_target = None

    # ------------------------------------------------------------------ frames out

    def _fast_feedback(self) -> list[tuple[int, bytes]]:
        """0x2A1, 0x2A5-0x2A7, 0x251-0x256, 0x2A8 (raw values vectorised; same layouts as protocol.encode_*)."""
        p = self.p
        if p.comm_timeout_s is not None and time.monotonic() - self._last_cmd_s > p.comm_timeout_s:
            self._enabled[:] = False
            self._law = None
        ids = self.ids
        q, dq = self._q, self._dq
        out: list[tuple[int, bytes]] = []
        tol = p.limit_flag_tolerance_rad
        over = (q < self._qlo - tol) | (q > self._qhi + tol)
        err = sum(1 << (8 + j) for j in range(N) if over[j])
        mode_feed = self.move_mode if self.ctrl_mode == pp.CTRL_MODE_CAN else pp.MOVE_P
        law = self._law
        reached = True
        if law is not None and law.any_sp:
            reached = bool(np.all(~law.sp | (np.abs(law.targets - q) < 0.005)))
        out.append(
            (ids.arm_status, _S_STATUS.pack(self.ctrl_mode, self.arm_status, mode_feed, 0, 0 if reached else 1, 0, err))
        )
        mdeg = np.rint(q * pp.MDEG_PER_RAD).astype(np.int64).tolist()
        if self._faults.out_of_range_left > 0:
            self._faults.out_of_range_left -= 1
            mdeg = [int(1000.0 * pp.MDEG_PER_RAD), int(-1000.0 * pp.MDEG_PER_RAD)] * 3
        for k in range(3):
            out.append((ids.joint_feedback[k], _S_II.pack(mdeg[2 * k], mdeg[2 * k + 1])))
        cur = (
            np.clip(np.rint(self._tau_m / self._escale / self._coef * 1000.0), -32000, 32000).astype(np.int64).tolist()
        )
        spd = np.clip(np.rint(dq * 1000.0), -32000, 32000).astype(np.int64).tolist()
        pos = np.rint(q * 1000.0).astype(np.int64).tolist()
        for j in range(N):
            out.append((ids.high_speed[j], _S_HS.pack(spd[j], cur[j], pos[j])))
        gstatus = (1 << 6 if self._grip_enabled else 0) | (1 << 7 if self._grip_zeroed else 0)
        out.append(
            (ids.gripper_feedback, _S_GRIP.pack(round(self._grip * 1e6), round(self._grip_effort * 1000.0), gstatus, 0))
        )
        return out

    def _low_speed_feedback(self) -> list[tuple[int, bytes]]:
        out: list[tuple[int, bytes]] = []
        vol = round(self.p.voltage_v * 10.0)
        t = self.p.temp_c
        for j in range(N):
            status = self._faults.foc_bits[j] | ((1 << pp.FOC_ENABLED_BIT) if self._enabled[j] else 0)
            out.append((self.ids.low_speed[j], _S_LS.pack(vol, t, t, status, 0)))
        return out


def _next_tick(prev: float, now: float, period: float) -> float:
    nxt = prev + period
    if nxt <= now:  # fell behind: skip ahead instead of bursting
        nxt = now + period
    return nxt
