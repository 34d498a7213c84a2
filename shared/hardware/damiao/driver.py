"""DamiaoMotor (one DM-J4310) and DamiaoPedal (three of them as the operator's foot pedal).

The motor answers one feedback frame per command frame (the official drivers
``recv()`` after every send); whether it also streams unsolicited is
[UNCONFIRMED] (§2.5). So :class:`DamiaoPedal` commands all three motors at a
steady rate from its own thread (500 Hz by default, configurable) and treats a
motor whose replies stop for ``feedback_timeout_s`` as lost.

The pedal's haptics live in the motors' MIT loops: p_des = spring centre,
kp = K^p, kd = K^d, tau = tau_ff (docs/design.md: the station only moves the
spring centre). On loss of feedback, a bus fault or any motor error the pedal
goes limp (kp = kd = tau = 0), the safe state for a foot; when all motors are
back it re-enables any motor that disabled itself (clearing a
communication-lost 0xD first) and ramps the gains back in over
``recover_ramp_s`` so the spring does not kick the foot. Over-current,
over-voltage and over-temperature errors are latched: they keep the pedal limp
until :meth:`DamiaoPedal.clear_errors`. Every motor that is not enabled is
named in :attr:`DamiaoPedal.faults` (feedback lost, its error code, or "motor
disabled"), so a limp pedal always says why.

Clamp and report: :func:`~.protocol.encode_mit` clamps every MIT field into
the motor's ranges before quantising; each motor keeps the frame it last sent
(:attr:`DamiaoMotor.last_sent`, a :class:`DmMitSent` with the values after
clamping and quantisation and a per-field ``clamped`` mask) and
:attr:`DamiaoPedal.last_sent` gives the three, so the station can publish a
clamp the driver applied (``PedalCue.clamped``).

At connect the pedal checks each motor's registers against the rig
(:meth:`DamiaoMotor.verify_config`): CTRL_MODE (10) must be MIT, PMAX/VMAX/TMAX
(21-23) must equal ``p_max``/``v_max``/``t_max`` (the MIT fields scale with
them), and it writes the motor's own CAN timeout (register 9, 50 µs units,
``can_timeout_s``; factory default [NOT FOUND]) and reads it back. That timeout
is what makes the motors limp while the bus or this process is down: the host
cannot send a limp frame through a bus-off controller or an unplugged adapter,
so the motors hold their last MIT spring until their own timeout disables them
(error 0xD). When the bus comes back the pedal sends a limp frame (kp = kd =
tau = 0) to every motor once they are enabled, waits for the replies to it,
and only then ramps the spring back in, so a motor whose timeout did not fire
never resumes at its old stiffness.

Feedback has no CRC, so implausible frames are rejected (and counted in
:attr:`DamiaoMotor.implausible_frames`): an undocumented status nibble, a
position beyond the configured travel (or at the ±PMAX end), a velocity at
the ±VMAX end, a position jump larger than ``v_max·dt + 0.05 rad`` since the
last accepted frame, or a temperature jump of more than 5 °C. Three
consecutive frames that agree with each other re-anchor the check (a real
move, a set-zero), so one bad first frame cannot lock the motor out. Only
accepted frames are ever published.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass

import can
import numpy as np

# The pedal implements the station's device seam, so it speaks its value types.
from ...devices import PedalCommand, PedalSample
from ...errors import DeviceError, DeviceTimeoutError
from ...loop import RateLoop
from ..canbus import CanEndpoint, Watch
from ..rig import DamiaoMotorConfig
from . import protocol as dp

log = logging.getLogger(__name__)

PEDAL_AXES = ("x", "y", "yaw")
#: Plausibility margins for feedback (the frame has no CRC; see the module docstring).
JUMP_MARGIN_RAD = 0.05
TRAVEL_MARGIN_RAD = 0.05
TEMP_JUMP_C = 5
REANCHOR_FRAMES = 3


@dataclass(frozen=True)
class MotorFeedback:
    """One motor's latest state in the user frame (after sign and offset)."""

    q_rad: float
    dq_radps: float
    tau_nm: float
    t_mos_c: int
    t_rotor_c: int
    err_code: int
    error: str | None
    enabled: bool
    t_mono_ns: int
    age_s: float | None


_NO_CLAMP = np.zeros(len(dp.MIT_FIELDS), dtype=bool)
_NO_CLAMP.setflags(write=False)


@dataclass(frozen=True)
class DmMitSent:
    """What one MIT frame really carried, in the user frame, after clamping and quantisation.

    ``clamped`` is (5,) bool in ``protocol.MIT_FIELDS`` order (q, dq, kp, kd, tau): where the motor's ranges
    (±PMAX, ±VMAX, kp 0-500, kd 0-5, ±TMAX) cut the value asked for. ``sent`` is False when the frame did not
    go out (a bus fault); the values are then what it would have carried.
    """

    sent: bool
    q_rad: float
    dq_radps: float
    kp: float
    kd: float
    tau_nm: float
    clamped: np.ndarray

    @classmethod
    def from_encoded(cls, enc: dp.DmMitEncoded, sent: bool, sign: int = 1, offset_rad: float = 0.0) -> DmMitSent:
        """The frame ``encode_mit`` built, back in the user frame (``q_axis = sign * (q_motor - offset)``)."""
        w = enc.sent
        clamped = _NO_CLAMP
        if enc.clamped:
            clamped = np.array([f in enc.clamped for f in dp.MIT_FIELDS], dtype=bool)
            clamped.setflags(write=False)
        return cls(sent, sign * (w.q_rad - offset_rad), sign * w.dq_radps, w.kp, w.kd, sign * w.tau_nm, clamped)

    @property
    def clamped_fields(self) -> tuple[str, ...]:
        """E.g. ``("q", "tau")``."""
        return tuple(f for f, c in zip(dp.MIT_FIELDS, self.clamped, strict=True) if c)

    def value(self, field: str) -> float:
        """The value one MIT field carried (``field`` as in ``protocol.MIT_FIELDS``)."""
        return float(getattr(self, _SENT_ATTR[field]))


_SENT_ATTR: dict[str, str] = dict(zip(dp.MIT_FIELDS, ("q_rad", "dq_radps", "kp", "kd", "tau_nm"), strict=True))


class DamiaoMotor:
    """One DM-J4310 on a shared :class:`CanEndpoint` (see the module docstring).

    Angles follow the rig's convention ``q_axis = sign * (q_motor - offset_rad)``;
    velocities and torques carry the sign only.
    """

    def __init__(
        self,
        endpoint: CanEndpoint,
        *,
        name: str,
        motor_id: int,
        feedback_id: int,
        limits: dp.MotorLimits | None = None,
        sign: float = 1,
        offset_rad: float = 0.0,
        feedback_timeout_s: float = 0.05,
        travel_rad: float = 0.0,
        config_label: str = "",
    ) -> None:
        if sign not in (1, -1):
            raise ValueError(f"motor {name}: sign must be +1 or -1, got {sign}")
        if not 0 < motor_id <= 0x7FE:
            raise ValueError(f"motor {name}: motor_id must be 1..0x7FE, got {motor_id}")
        self.name = name
        self.motor_id = motor_id
        self.feedback_id = feedback_id
        self.limits = limits or dp.MotorLimits()
        self.sign = int(sign)
        self.offset_rad = float(offset_rad)
        self.feedback_timeout_s = feedback_timeout_s
        self.travel_rad = float(travel_rad)
        self.config_label = config_label or name
        self._ep = endpoint
        self._lock = threading.Lock()
        self._fb: dp.DmFeedback | None = None
        self._t_ns = 0
        self._pending_err = -1
        self._reg_wait: tuple[int, threading.Event] | None = None
        self._reg_reply: dp.RegisterFrame | None = None
        self.bad_frames = 0
        self.implausible_frames = 0
        self.last_rejected = ""
        self.feedback_frames = 0
        #: The last MIT frame sent (None before the first), and how many frames had a field clamped.
        self.last_sent: DmMitSent | None = None
        self.clamped_frames = 0
        self._stamp = 0.0  # receive stamp (seconds) of the last accepted frame
        self._reanchor = True  # accept the next in-range frame without the jump check
        self._cand: dp.DmFeedback | None = None  # frames rejected as jumps that agree with each other
        self._cand_stamp = 0.0
        self._cand_n = 0
        self._unanswered_since_s: float | None = None  # first command sent after the last reply
        self._watch: Watch = endpoint.watch(f"{name} feedback", [feedback_id], feedback_timeout_s)
        endpoint.subscribe(feedback_id, self._on_frame)

    # ------------------------------------------------------------------ receive (endpoint thread)

    def _on_frame(self, msg: can.Message) -> None:
        data = bytes(msg.data)
        wait = self._reg_wait
        if wait is not None and dp.looks_like_register_reply(data, self.motor_id) and data[3] == wait[0]:
            self._reg_reply = dp.decode_register(data)
            wait[1].set()
            return
        try:
            fb = dp.decode_feedback(data, self.limits)
        except dp.DmFrameError:
            self.bad_frames += 1
            return
        if fb.id_nibble != (self.motor_id & 0x0F):
            # D0's low nibble is the motor's id: anything else is another motor (MST_ID 0) or a corrupt frame.
            if self.feedback_id != 0:
                self.bad_frames += 1
            return
        now = time.monotonic()
        stamp = float(msg.timestamp) if msg.timestamp else now
        why = self._out_of_range(fb)
        if why is None and not self._reanchor and self._fb is not None:
            why = self._jump(self._fb, self._stamp, fb, stamp)
            if why is not None and self._agrees_with_candidate(fb, stamp):
                why = None  # a consistent run of frames: the motor really is there (a fast move, a set-zero)
        if why is not None:
            self.implausible_frames += 1
            if why != self.last_rejected:
                log.debug("motor %s: rejected feedback: %s", self.name, why)
            self.last_rejected = why
            return
        with self._lock:
            prev = self._fb
            if prev is not None and fb.err_code != prev.err_code and fb.err_code != self._pending_err:
                # A status change counts once two frames in a row agree (one corrupt frame cannot latch an error).
                self._pending_err = fb.err_code
                fb = dp.DmFeedback(
                    fb.id_nibble, prev.err_code, fb.q_rad, fb.dq_radps, fb.tau_nm, fb.t_mos_c, fb.t_rotor_c
                )
            else:
                self._pending_err = -1
            self._fb = fb
            self._t_ns = time.monotonic_ns()
            self._stamp = stamp
            self._reanchor = False
            self._cand = None
            self._unanswered_since_s = None
        self.feedback_frames += 1

    def _out_of_range(self, fb: dp.DmFeedback) -> str | None:
        """Why a frame cannot be real on its own (status nibble, travel, the wire range's saturated ends)."""
        if not dp.is_known_status(fb.err_code):
            return f"undocumented status nibble 0x{fb.err_code:X}"
        lim = self.limits
        if abs(fb.q_rad) >= lim.p_max * (1.0 - 1e-4):
            return f"position at the ±PMAX end ({fb.q_rad:+.3f} rad)"
        q_axis = self.sign * (fb.q_rad - self.offset_rad)
        if self.travel_rad > 0 and abs(q_axis) > self.travel_rad + TRAVEL_MARGIN_RAD:
            return (
                f"position {q_axis:+.3f} rad outside the travel ±{self.travel_rad:g} rad "
                f"(zero the pedal, or fix {self.config_label}.offset_rad / travel_rad)"
            )
        if abs(fb.dq_radps) >= lim.v_max * (1.0 - 1e-3):
            return f"velocity at the ±VMAX end ({fb.dq_radps:+.2f} rad/s)"
        return None

    def _jump(self, ref: dp.DmFeedback, ref_stamp: float, fb: dp.DmFeedback, stamp: float) -> str | None:
        """Why ``fb`` cannot follow ``ref`` (a position or temperature jump no motor makes), or None."""
        dt = max(0.0, stamp - ref_stamp)
        allowed = self.limits.v_max * dt + JUMP_MARGIN_RAD
        dq = abs(fb.q_rad - ref.q_rad)
        if dq > allowed:
            return f"position jumped {dq:.3f} rad in {dt * 1e3:.1f} ms (more than VMAX·dt + {JUMP_MARGIN_RAD} rad)"
        if abs(fb.t_mos_c - ref.t_mos_c) > TEMP_JUMP_C or abs(fb.t_rotor_c - ref.t_rotor_c) > TEMP_JUMP_C:
            return f"temperature jumped ({ref.t_mos_c}->{fb.t_mos_c} C MOS, {ref.t_rotor_c}->{fb.t_rotor_c} C rotor)"
        return None

    def _agrees_with_candidate(self, fb: dp.DmFeedback, stamp: float) -> bool:
        """Track frames rejected as jumps; True once REANCHOR_FRAMES in a row agree with each other."""
        cand = self._cand
        if cand is not None and self._jump(cand, self._cand_stamp, fb, stamp) is None:
            self._cand_n += 1
        else:
            self._cand_n = 1
        self._cand, self._cand_stamp = fb, stamp
        if self._cand_n >= REANCHOR_FRAMES:
            log.info("motor %s: feedback re-anchored after %d consistent frames", self.name, self._cand_n)
            return True
        return False

    # ------------------------------------------------------------------ commands

    def _sent(self, ok: bool) -> bool:
        if ok and self._unanswered_since_s is None:
            self._unanswered_since_s = time.monotonic()
        return ok

    def _special(self, kind: str) -> bool:
        return self._sent(self._ep.send(dp.command_id(self.motor_id, "mit"), dp.special_frame(kind)))

    def enable(self) -> bool:
        return self._special("enable")

    def disable(self) -> bool:
        return self._special("disable")

    def set_zero(self) -> bool:
        """Make the current position the motor's zero (send while disabled); the position then jumps to 0."""
        self._reanchor = True
        return self._special("save_zero")

    def clear_error(self) -> bool:
        return self._special("clear_error")

    def refresh(self) -> bool:
        """Ask for one feedback frame without commanding."""
        return self._sent(self._ep.send(dp.REGISTER_ID, dp.refresh_request(self.motor_id)))

    def send_mit(self, q_rad: float, dq_radps: float, kp: float, kd: float, tau_nm: float) -> DmMitSent:
        """One MIT frame in the user frame; clamps into the motor's ranges first and reports what it clamped.

        What went out is also kept in :attr:`last_sent` (and frames with a clamp are counted in
        :attr:`clamped_frames`), so a caller that only sets targets can still report the clamp.
        """
        s = self.sign
        cmd = dp.DmMitCommand(s * q_rad + self.offset_rad, s * dq_radps, kp, kd, s * tau_nm)
        enc = dp.encode_mit(cmd, self.limits)
        ok = self._sent(self._ep.send(dp.command_id(self.motor_id, "mit"), enc.data))
        out = DmMitSent.from_encoded(enc, ok, s, self.offset_rad)
        if enc.clamped:
            self.clamped_frames += 1
        self.last_sent = out
        return out

    def to_motor_rad(self, q_axis_rad: float) -> float:
        """Axis angle -> motor angle (the rig's convention: q_axis = sign * (q_motor - offset))."""
        return self.sign * q_axis_rad + self.offset_rad

    def _register(self, request: bytes, rid: int, timeout_s: float) -> dp.RegisterFrame:
        """One register request/reply; replies are only looked for while one is awaited (see protocol docs)."""
        ev = threading.Event()
        self._reg_reply = None
        self._reg_wait = (rid, ev)
        try:
            if not self._ep.send(dp.REGISTER_ID, request):
                raise DeviceError(f"motor {self.name}: register request not sent: {', '.join(self._ep.faults)}")
            if not ev.wait(timeout_s):
                raise DeviceTimeoutError(f"motor {self.name}: no reply to register {rid} within {timeout_s} s")
            assert self._reg_reply is not None
            return self._reg_reply
        finally:
            self._reg_wait = None

    def read_register(self, rid: int, timeout_s: float = 0.5) -> float | int:
        return self._register(dp.read_register_request(self.motor_id, rid), rid, timeout_s).value

    def write_register(self, rid: int, value: float | int, timeout_s: float = 0.5) -> float | int:
        """Write a register (RAM; not saved to flash) and return the value the motor echoes."""
        return self._register(dp.write_register_request(self.motor_id, rid, value), rid, timeout_s).value

    def set_can_timeout(self, timeout_s: float) -> int:
        """The motor disables itself (error 0xD) after this long without a command; 0 turns it off."""
        units = round(timeout_s / dp.TIMEOUT_UNIT_S)
        return int(self.write_register(dp.REG_TIMEOUT, units))

    def verify_config(self, can_timeout_s: float, timeout_s: float = 0.5) -> None:
        """Check CTRL_MODE is MIT and PMAX/VMAX/TMAX match the config; write and read back the CAN timeout.

        Raises a DeviceError that names the register, what it holds, and the fix (RAM only: the timeout is
        written at every connect, so a power cycle never leaves the motor without it).
        """
        where = f"motor {self.name} (id 0x{self.motor_id:02x})"
        mode = int(self.read_register(dp.REG_CTRL_MODE, timeout_s))
        if mode != dp.CTRL_MODE_MIT:
            raise DeviceError(
                f"{where}: register 10 CTRL_MODE is {mode} ({dp.CTRL_MODES.get(mode, 'unknown')}), the pedal "
                "needs 1 (MIT): set CTRL_MODE to MIT with Damiao's debugging tool (or write_register(10, 1) and "
                "save to flash while disabled)"
            )
        lim = self.limits
        for rid, want, key in (
            (dp.REG_PMAX, lim.p_max, "p_max"),
            (dp.REG_VMAX, lim.v_max, "v_max"),
            (dp.REG_TMAX, lim.t_max, "t_max"),
        ):
            got = float(self.read_register(rid, timeout_s))
            if abs(got - want) > 1e-3 * max(1.0, abs(want)):
                raise DeviceError(
                    f"{where}: register {rid} {dp.REGISTERS[rid]} is {got:g} but {self.config_label}.{key} is "
                    f"{want:g}, so every MIT field would be scaled wrong: set {key} = {got:g} in the rig file "
                    "(or change the register with Damiao's tool)"
                )
        units = round(can_timeout_s / dp.TIMEOUT_UNIT_S)
        echo = int(self.write_register(dp.REG_TIMEOUT, units, timeout_s))
        back = int(self.read_register(dp.REG_TIMEOUT, timeout_s))
        if echo != units or back != units:
            raise DeviceError(
                f"{where}: wrote register 9 TIMEOUT = {units} (x 50 us = {can_timeout_s:g} s from "
                f"{self.config_label}.can_timeout_s) but the motor echoed {echo} and reads back {back}: check the "
                "motor firmware (register writes over 0x7FF) or power-cycle it"
            )

    # ------------------------------------------------------------------ state

    def read(self) -> MotorFeedback:
        with self._lock:
            fb = self._fb
            t_ns = self._t_ns
        age = self._watch.age_s()
        if fb is None:
            return MotorFeedback(0.0, 0.0, 0.0, 0, 0, dp.ERR_DISABLED, "no feedback yet", False, 0, None)
        s = self.sign
        return MotorFeedback(
            q_rad=s * (fb.q_rad - self.offset_rad),
            dq_radps=s * fb.dq_radps,
            tau_nm=s * fb.tau_nm,
            t_mos_c=fb.t_mos_c,
            t_rotor_c=fb.t_rotor_c,
            err_code=fb.err_code,
            error=fb.message if dp.is_fault(fb.err_code) else None,
            enabled=fb.enabled,
            t_mono_ns=t_ns,
            age_s=age,
        )

    @property
    def feedback_lost(self) -> bool:
        """No reply for ``feedback_timeout_s`` to a command that was sent (one reply per command, §2.5).

        Judged from the first unanswered command, not from the last reply, so a pause in *our* sending
        (a starved host thread) is not blamed on the motor; before any reply it is lost.
        """
        if self._fb is None:
            return True
        since = self._unanswered_since_s
        return since is not None and time.monotonic() - since > self.feedback_timeout_s

    @property
    def faults(self) -> tuple[str, ...]:
        out: list[str] = []
        if self.feedback_lost:
            age = self._watch.age_s()
            out.append(f"{self.name}: feedback lost ({'never received' if age is None else f'{age * 1e3:.0f} ms'})")
        fb = self._fb
        if fb is not None and dp.is_fault(fb.err_code):
            out.append(f"{self.name}: error 0x{fb.err_code:X} {fb.message}")
        return tuple(out)

    @property
    def healthy(self) -> bool:
        fb = self._fb
        return not self.feedback_lost and fb is not None and fb.enabled

    @property
    def status_settled(self) -> bool:
        """No status change is waiting for its confirming second frame."""
        return self._pending_err == -1


_RECOVERABLE = frozenset({dp.ERR_DISABLED, dp.ERR_COMM_LOST})


class DamiaoPedal:
    """The 3-axis foot pedal (x, y, yaw) on three DM-J4310 motors; implements ``PedalDevice``."""

    def __init__(
        self,
        endpoint_or_bus: CanEndpoint | can.BusABC,
        motors: Sequence[DamiaoMotorConfig],
        *,
        name: str = "pedal",
        rate_hz: float = 500.0,
        feedback_timeout_s: float = 0.05,
        neutral_kp: float = 20.0,
        neutral_kd: float = 2.0,
        recover_ramp_s: float = 0.5,
        enable_retry_s: float = 0.02,
        config_label: str = "station.pedal_motors",
    ) -> None:
        if len(motors) != 3:
            raise ValueError(f"pedal {name}: needs exactly three motors (x, y, yaw), got {len(motors)}")
        if not 50.0 <= rate_hz <= 2000.0:
            raise ValueError("rate_hz must be within 50..2000 (one feedback per command: this is the sensing rate)")
        for i, m in enumerate(motors):
            if 0.0 < m.can_timeout_s < 3.0 / rate_hz:
                raise ValueError(
                    f"{config_label}[{i}].can_timeout_s {m.can_timeout_s:g} s is under three command periods at "
                    f"{rate_hz:g} Hz: the motor would time out between commands"
                )
        self.name = name
        self.can_timeouts_s = tuple(float(m.can_timeout_s) for m in motors)
        if isinstance(endpoint_or_bus, CanEndpoint):
            self._ep = endpoint_or_bus
            self._owns_ep = False
        else:
            self._ep = CanEndpoint(endpoint_or_bus, name=name)
            self._owns_ep = True
        self.motors = tuple(
            DamiaoMotor(
                self._ep,
                name=f"{name}.{axis}",
                motor_id=m.motor_id,
                feedback_id=m.feedback_id,
                limits=dp.MotorLimits(m.p_max, m.v_max, m.t_max),
                sign=m.sign,
                offset_rad=m.offset_rad,
                feedback_timeout_s=feedback_timeout_s,
                travel_rad=m.travel_rad,
                config_label=f"{config_label}[{i}]",
            )
            for i, (axis, m) in enumerate(zip(PEDAL_AXES, motors, strict=True))
        )
        self.rate_hz = rate_hz
        self.feedback_timeout_s = feedback_timeout_s
        self.recover_ramp_s = recover_ramp_s
        self.enable_retry_s = enable_retry_s
        self._cmd_lock = threading.Lock()
        self._cmd = PedalCommand(
            centre_rad=np.zeros(3), kp=np.full(3, neutral_kp), kd=np.full(3, neutral_kd), tau_ff_nm=np.zeros(3)
        )
        self._user_limp = False
        self._fault_limp = True
        self._ramp_start_s = 0.0
        self._last_enable_s = 0.0
        self._faults: tuple[str, ...] = ()
        self._limp_ok_ns: int | None = None  # when limp frames went to three enabled motors after a fault
        self._latched: dict[int, int] = {}
        self._clear_grace_until_s = 0.0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.loop = RateLoop(f"{name}-mit", rate_hz)
        self.limp_events = 0
        self.recoveries = 0
        self.connected = False

    # ------------------------------------------------------------------ lifecycle

    def connect(self, timeout_s: float = 2.0) -> None:
        """Check the motors' registers, set their CAN timeout, enable them (confirmed) and start a neutral spring.

        Raises DeviceTimeoutError when a motor gives no feedback, DeviceError when a register disagrees with
        the rig (CTRL_MODE not MIT, PMAX/VMAX/TMAX, the timeout read-back); both name the fix.
        """
        if self.connected:
            return
        if self._owns_ep or not self._ep.running:
            self._ep.start()
        deadline = time.monotonic() + timeout_s
        t_start_ns = time.monotonic_ns()
        self._await_feedback(t_start_ns, deadline, timeout_s)
        for m, can_timeout_s in zip(self.motors, self.can_timeouts_s, strict=True):
            m.verify_config(can_timeout_s, timeout_s=max(0.05, min(0.5, deadline - time.monotonic())))
        log.info(
            "pedal %s: registers match the rig (MIT, PMAX/VMAX/TMAX); CAN timeouts set to %s ms",
            self.name,
            "/".join(f"{t * 1e3:g}" for t in self.can_timeouts_s),
        )
        t_start_ns = time.monotonic_ns()
        while True:
            for m in self.motors:
                fb = m.read()
                if dp.is_fault(fb.err_code):
                    m.clear_error()
                m.enable()
                m.send_mit(fb.q_rad, 0.0, 0.0, 0.0, 0.0)  # limp, and asks for feedback
            time.sleep(0.01)
            states = [m.read() for m in self.motors]
            if all(s.enabled and s.t_mono_ns >= t_start_ns for s in states):  # confirmed by a fresh reply
                break
            if time.monotonic() > deadline:
                detail = "; ".join(
                    f"{m.name}: {self._silence(m) if s.t_mono_ns < t_start_ns else s.error or 'disabled'}"
                    for m, s in zip(self.motors, states, strict=True)
                    if not (s.enabled and s.t_mono_ns >= t_start_ns)
                )
                raise DeviceTimeoutError(f"pedal {self.name}: motors not enabled within {timeout_s:.1f} s: {detail}")
        self._fault_limp = False
        self._ramp_start_s = time.monotonic()
        self._stop.clear()
        self._thread = threading.Thread(
            target=self.loop.run, args=(self._tick, self._stop), name=f"{self.name}-mit", daemon=True
        )
        self._thread.start()
        self.connected = True
        log.info("pedal %s connected: 3 motors enabled, commanding at %.0f Hz", self.name, self.rate_hz)

    @staticmethod
    def _silence(m: DamiaoMotor) -> str:
        if m.last_rejected:
            return f"feedback rejected ({m.last_rejected})"
        return "no feedback (check motor_id/feedback_id and the 1 Mbit/s bitrate)"

    def _await_feedback(self, t_start_ns: int, deadline: float, timeout_s: float) -> None:
        """Refresh (0x7FF 0xCC) every motor until each has answered, without commanding it."""
        while True:
            waiting = [m for m in self.motors if m.read().t_mono_ns < t_start_ns]
            if not waiting:
                return
            if time.monotonic() > deadline:
                detail = "; ".join(f"{m.name} (id 0x{m.motor_id:02x}): {self._silence(m)}" for m in waiting)
                raise DeviceTimeoutError(f"pedal {self.name}: motors not enabled within {timeout_s:.1f} s: {detail}")
            for m in waiting:
                m.refresh()
            time.sleep(0.01)

    def close(self) -> None:
        """Go limp, then disable the motors and release the bus."""
        self._user_limp = True
        if self._thread is not None:
            time.sleep(2.0 / self.rate_hz)
            self._stop.set()
            self._thread.join(timeout=2.0)
            self._thread = None
        for m in self.motors:
            fb = m.read()
            m.send_mit(fb.q_rad, 0.0, 0.0, 0.0, 0.0)
            m.disable()
        self.connected = False
        if self._owns_ep:
            self._ep.close()
        log.info("pedal %s closed (limp, disabled); %s", self.name, self.loop.summary_line())

    # ------------------------------------------------------------------ PedalDevice

    def write(self, cmd: PedalCommand) -> None:
        """Latest-value: the command thread sends it on its next tick."""
        with self._cmd_lock:
            self._cmd = cmd
            self._user_limp = False

    def limp(self) -> None:
        """Zero stiffness and torque on all three motors now (held until the next ``write``)."""
        with self._cmd_lock:
            self._user_limp = True
        for m in self.motors:
            m.send_mit(m.read().q_rad, 0.0, 0.0, 0.0, 0.0)

    def read(self) -> PedalSample:
        states = [m.read() for m in self.motors]
        return PedalSample(
            t_mono_ns=max(s.t_mono_ns for s in states),
            q_rad=np.array([s.q_rad for s in states]),
            dq_radps=np.array([s.dq_radps for s in states]),
            tau_nm=np.array([s.tau_nm for s in states]),
            faults=self.faults,
        )

    @property
    def faults(self) -> tuple[str, ...]:
        return self._faults

    @property
    def is_limp(self) -> bool:
        return self._fault_limp or self._user_limp

    @property
    def last_sent(self) -> tuple[DmMitSent | None, ...]:
        """Per axis (x, y, yaw), the MIT frame last sent, after clamping and quantisation (None before the first).

        The command thread sends the latest :meth:`write` on its next tick, so this trails a write by up to
        one tick; while limp it is the limp frame (kp = kd = tau = 0).
        """
        return tuple(m.last_sent for m in self.motors)

    def clear_errors(self) -> None:
        """Clear latched motor errors (over-current, over-temperature, ...) so the pedal may re-enable."""
        self._latched.clear()
        self._clear_grace_until_s = time.monotonic() + 0.1  # frames in flight still carry the old code
        for m in self.motors:
            m.clear_error()
        log.info("pedal %s: motor errors cleared on request", self.name)

    # ------------------------------------------------------------------ command thread

    def _limp_confirmed(self, states: Sequence[MotorFeedback]) -> bool:
        """Every motor answered a frame sent after the post-fault limp frames, with a settled status."""
        stamp = self._limp_ok_ns
        return (
            stamp is not None
            and all(s.t_mono_ns > stamp for s in states)
            and all(m.status_settled for m in self.motors)
        )

    def _tick(self, now: float) -> None:
        faults: list[str] = [f"{self._ep.name}: {f}" for f in self._ep.faults]
        states = [m.read() for m in self.motors]
        for i, (m, s) in enumerate(zip(self.motors, states, strict=True)):
            faults += m.faults
            if dp.is_fault(s.err_code) and s.err_code not in _RECOVERABLE and now >= self._clear_grace_until_s:
                self._latched[i] = s.err_code
            if i in self._latched and s.err_code != self._latched[i]:
                faults.append(
                    f"{m.name}: latched error 0x{self._latched[i]:X} {dp.error_message(self._latched[i])} "
                    "(clear_errors())"
                )
        not_enabled = [i for i, s in enumerate(states) if not s.enabled]
        for i in not_enabled:
            # Every motor that is not enabled is named: lost feedback and error codes are above, a plain
            # "disabled" status (the motor dropped out, or a cleared error left it off) is named here.
            name = self.motors[i].name
            if not any(f.startswith(f"{name}: ") for f in faults):
                faults.append(f"{name}: motor disabled (status 0x{states[i].err_code:X})")
        lost = any(m.feedback_lost for m in self.motors)
        fault_now = bool(faults) or bool(not_enabled)
        if fault_now and not self._fault_limp:
            self._fault_limp = True
            self.limp_events += 1
            log.warning("pedal %s: going limp: %s", self.name, "; ".join(faults))
        bus_ok = not self._ep.faults
        if fault_now:
            self._limp_ok_ns = None
        if self._fault_limp and not lost and not self._latched and bus_ok:
            if not_enabled:
                if now - self._last_enable_s >= self.enable_retry_s:
                    self._last_enable_s = now
                    for i in not_enabled:
                        if states[i].err_code == dp.ERR_COMM_LOST:
                            self.motors[i].clear_error()
                        self.motors[i].enable()
            elif not faults and self._limp_confirmed(states):
                self._fault_limp = False
                self._limp_ok_ns = None
                self._ramp_start_s = now
                self.recoveries += 1
                log.info("pedal %s: motors back; ramping the spring in over %.2f s", self.name, self.recover_ramp_s)
        self._faults = tuple(faults)
        with self._cmd_lock:
            cmd = self._cmd
            limp = self._user_limp or self._fault_limp
        if limp:
            # After a fault, the first limp frames that reach three enabled motors over a healthy bus are the
            # ones the recovery waits for (a motor whose own timeout did not fire still holds its old spring).
            stamp = time.monotonic_ns() if self._fault_limp and not fault_now and bus_ok else None
            sent = [m.send_mit(s.q_rad, 0.0, 0.0, 0.0, 0.0).sent for m, s in zip(self.motors, states, strict=True)]
            if stamp is not None and all(sent) and self._limp_ok_ns is None:
                self._limp_ok_ns = stamp
            elif not all(sent):
                self._limp_ok_ns = None
            return
        r = 1.0 if self.recover_ramp_s <= 0 else min(1.0, (now - self._ramp_start_s) / self.recover_ramp_s)
        for i, m in enumerate(self.motors):
            m.send_mit(
                float(cmd.centre_rad[i]), 0.0, float(cmd.kp[i]) * r, float(cmd.kd[i]) * r, float(cmd.tau_ff_nm[i]) * r
            )
