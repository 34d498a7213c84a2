"""DamiaoMotor (one DM-J4310) and DamiaoPedal (three of them as the operator's foot pedal).

The motor answers one feedback frame per command frame (the official drivers
``recv()`` after every send); whether it also streams unsolicited is
[UNCONFIRMED] (§2.5). So :class:`DamiaoPedal` commands all three motors at a
steady rate from its own thread (500 Hz by default, configurable) and treats a
motor whose replies stop for ``feedback_timeout_s`` as lost.

The pedal's haptics live in the motors' MIT loops: p_des = spring centre,
kp = K^p, kd = K^d, tau = tau_ff (design-notes: the station only moves the
spring centre). On loss of feedback, a bus fault or any motor error the pedal
goes limp (kp = kd = tau = 0), the safe state for a foot; when all motors are
back it re-enables any motor that disabled itself (clearing a
communication-lost 0xD first) and ramps the gains back in over
``recover_ramp_s`` so the spring does not kick the foot. Over-current,
over-voltage and over-temperature errors are latched: they keep the pedal limp
until :meth:`DamiaoPedal.clear_errors`.

Set each motor's CAN timeout (register 9, 50 µs units; :meth:`DamiaoMotor.set_can_timeout`)
so a motor goes limp by itself if this process or the bus dies; its factory
default is [NOT FOUND].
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


@dataclass(frozen=True)
class DmMitSent:
    """What one MIT frame really carried, in the user frame, and which fields were clamped."""

    sent: bool
    q_rad: float
    dq_radps: float
    kp: float
    kd: float
    tau_nm: float
    clamped: tuple[str, ...]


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
        self._ep = endpoint
        self._lock = threading.Lock()
        self._fb: dp.DmFeedback | None = None
        self._t_ns = 0
        self._pending_err = -1
        self._reg_wait: tuple[int, threading.Event] | None = None
        self._reg_reply: dp.RegisterFrame | None = None
        self.bad_frames = 0
        self.feedback_frames = 0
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
            self._unanswered_since_s = None
        self.feedback_frames += 1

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
        """Make the current position the motor's zero (send while disabled)."""
        return self._special("save_zero")

    def clear_error(self) -> bool:
        return self._special("clear_error")

    def refresh(self) -> bool:
        """Ask for one feedback frame without commanding."""
        return self._sent(self._ep.send(dp.REGISTER_ID, dp.refresh_request(self.motor_id)))

    def send_mit(self, q_rad: float, dq_radps: float, kp: float, kd: float, tau_nm: float) -> DmMitSent:
        """One MIT frame in the user frame; clamps into the motor's ranges first and reports what it clamped."""
        s = self.sign
        cmd = dp.DmMitCommand(s * q_rad + self.offset_rad, s * dq_radps, kp, kd, s * tau_nm)
        enc = dp.encode_mit(cmd, self.limits)
        ok = self._sent(self._ep.send(dp.command_id(self.motor_id, "mit"), enc.data))
        w = enc.sent
        return DmMitSent(ok, s * (w.q_rad - self.offset_rad), s * w.dq_radps, w.kp, w.kd, s * w.tau_nm, enc.clamped)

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
    ) -> None:
        if len(motors) != 3:
            raise ValueError(f"pedal {name}: needs exactly three motors (x, y, yaw), got {len(motors)}")
        if not 50.0 <= rate_hz <= 2000.0:
            raise ValueError("rate_hz must be within 50..2000 (one feedback per command: this is the sensing rate)")
        self.name = name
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
            )
            for axis, m in zip(PEDAL_AXES, motors, strict=True)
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
        """Enable the three motors (confirmed from their feedback) and start commanding a neutral spring."""
        if self.connected:
            return
        if self._owns_ep or not self._ep.running:
            self._ep.start()
        deadline = time.monotonic() + timeout_s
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
                no_fb = "no feedback (check motor_id/feedback_id and the 1 Mbit/s bitrate)"
                detail = "; ".join(
                    f"{m.name}: {no_fb if s.t_mono_ns < t_start_ns else s.error or 'disabled'}"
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

    def clear_errors(self) -> None:
        """Clear latched motor errors (over-current, over-temperature, ...) so the pedal may re-enable."""
        self._latched.clear()
        self._clear_grace_until_s = time.monotonic() + 0.1  # frames in flight still carry the old code
        for m in self.motors:
            m.clear_error()
        log.info("pedal %s: motor errors cleared on request", self.name)

    # ------------------------------------------------------------------ command thread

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
        lost = any(m.feedback_lost for m in self.motors)
        fault_now = bool(faults) or bool(not_enabled)
        if fault_now and not self._fault_limp:
            self._fault_limp = True
            self.limp_events += 1
            log.warning(
                "pedal %s: going limp: %s",
                self.name,
                "; ".join(faults) or f"motor(s) {', '.join(self.motors[i].name for i in not_enabled)} disabled",
            )
        if self._fault_limp and not lost and not self._latched and not self._ep.faults:
            if not_enabled:
                if now - self._last_enable_s >= self.enable_retry_s:
                    self._last_enable_s = now
                    for i in not_enabled:
                        if states[i].err_code == dp.ERR_COMM_LOST:
                            self.motors[i].clear_error()
                        self.motors[i].enable()
            elif not faults:
                self._fault_limp = False
                self._ramp_start_s = now
                self.recoveries += 1
                log.info("pedal %s: motors back; ramping the spring in over %.2f s", self.name, self.recover_ramp_s)
        self._faults = tuple(faults)
        with self._cmd_lock:
            cmd = self._cmd
            limp = self._user_limp or self._fault_limp
        if limp:
            for m, s in zip(self.motors, states, strict=True):
                m.send_mit(s.q_rad, 0.0, 0.0, 0.0, 0.0)
            return
        r = 1.0 if self.recover_ramp_s <= 0 else min(1.0, (now - self._ramp_start_s) / self.recover_ramp_s)
        for i, m in enumerate(self.motors):
            m.send_mit(
                float(cmd.centre_rad[i]), 0.0, float(cmd.kp[i]) * r, float(cmd.kd[i]) * r, float(cmd.tau_ff_nm[i]) * r
            )
