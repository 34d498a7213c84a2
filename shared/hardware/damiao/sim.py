"""SimDamiaoMotor: simulated DM-J4310 firmware on a virtual CAN channel.

Behaviour modelled on the official drivers (hardware-protocols.md §2):

* One feedback frame (on MST_ID) in reply to every frame addressed to the motor:
  MIT commands, special frames (enable FC, disable FD, save zero FE, clear error
  FB) and the 0x7FF refresh (0xCC). Unsolicited streaming is [UNCONFIRMED] and
  not modelled.
* MIT law ``T = kp (p - q) + kd (v - dq) + tau`` clamped to ±TMAX, only while
  enabled; a disabled motor is limp but still answers. MIT fields scale with
  the motor's own PMAX/VMAX/TMAX registers (21-23), as the real motor does.
* Registers over 0x7FF: read (0x33), write (0x55), save (0xAA), refresh (0xCC).
* CAN-timeout watchdog: register 9 (TIMEOUT, 50 µs units, 0 = off), as the
  driver wrote it (``timeout_units`` is only the power-up value; the real
  factory default is [NOT FOUND]). An enabled motor that gets no command for
  that long disables itself with error 0xD (limp); it stays in 0xD until a
  clear-error frame. Commands count from when they were put on the wire (the
  virtual bus's send stamp), as a real motor sees them, so a simulator thread
  that wakes late does not invent a timeout.
* Dynamics: rotor + pedal linkage inertia, viscous damping, end stops, and an
  operator's foot: :meth:`set_foot_target` pulls the axis toward an intended
  displacement through a compliant spring (the foot pushes; the MIT spring pushes
  back, so the pedal settles between the two).
* Fault injection: :meth:`inject_error` (over-temperature 0xB/0xC, over-current
  0xA, ...: latched, motor disabled), :meth:`go_silent`, :meth:`bad_frames`.

Several motors on one channel share one :class:`SimDamiaoBus` (one device-side
connection and one thread), as three motors share one real bus.
"""

from __future__ import annotations

import contextlib
import logging
import math
import random
import threading
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import can

from ...config import setting
from ..canbus import SimCanDevice
from . import protocol as dp

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SimDamiaoParams:
    """Physical parameters of one simulated axis (assumptions: no J4310 datasheet was found, §2.8)."""

    inertia_kgm2: float = setting(0.004, "Rotor + pedal linkage inertia of one axis", min=1e-6, unit="kg m^2")
    damping_nms: float = setting(0.02, "Viscous friction of one axis", min=0.0, unit="N m s/rad")
    q_min_rad: float = setting(-1.0, "Mechanical stop (motor frame, before the zero offset)", unit="rad")
    q_max_rad: float = setting(1.0, "Mechanical stop (motor frame, before the zero offset)", unit="rad")
    t_mos_c: int = setting(35, "Reported MOSFET temperature", unit="degC")
    t_rotor_c: int = setting(35, "Reported rotor temperature", unit="degC")
    physics_dt_s: float = setting(0.001, "Largest integration step", min=1e-5, max=0.01, unit="s")


class SimDamiaoMotor:
    """One simulated DM-J4310 (see the module docstring). ``start=True`` runs it on its own SimDamiaoBus."""

    def __init__(
        self,
        channel: str,
        *,
        motor_id: int,
        feedback_id: int,
        limits: dp.MotorLimits | None = None,
        params: SimDamiaoParams | None = None,
        q0_rad: float = 0.0,
        timeout_units: int = 0,
        start: bool = False,
        seed: int = 0,
    ) -> None:
        self.channel = channel
        self.motor_id = motor_id
        self.feedback_id = feedback_id
        self.p = params or SimDamiaoParams()
        lim = limits or dp.MotorLimits()
        self.registers: dict[int, float | int] = {
            0: 10.0,
            1: 0.1,
            2: 80.0,
            3: 0.98,
            4: 30.0,
            5: -30.0,
            6: 30.0,
            dp.REG_MST_ID: feedback_id,
            dp.REG_ESC_ID: motor_id,
            dp.REG_TIMEOUT: timeout_units,
            dp.REG_CTRL_MODE: 1,
            dp.REG_PMAX: lim.p_max,
            dp.REG_VMAX: lim.v_max,
            dp.REG_TMAX: lim.t_max,
            29: 56.0,
            35: 4,
        }
        self._rng = random.Random(seed)
        self._limits: dp.MotorLimits | None = None
        self._lock = threading.RLock()
        self.q_rad = float(q0_rad)  # raw rotor angle; the motor reports q_rad - zero_rad
        self.zero_rad = 0.0
        self.dq_radps = 0.0
        self.tau_nm = 0.0
        self.enabled = False
        self.fault_code: int | None = None
        self._cmd = dp.DmMitCommand(0.0, 0.0, 0.0, 0.0, 0.0)
        self._foot_q: float | None = None
        self._foot_k = 0.0
        self._foot_d = 0.0
        self._ext_tau = 0.0
        self._t = time.monotonic()
        self._last_cmd_s = self._t
        self.silent = False
        self._bad_left = 0
        self.t_mos_c = self.p.t_mos_c
        self.t_rotor_c = self.p.t_rotor_c
        # Counters.
        self.frames_rx = 0
        self.mit_frames = 0
        self.replies = 0
        self.ignored = 0
        self.timeouts = 0
        #: Every MIT frame received, decoded, with its arrival time and whether the motor was enabled.
        self.mit_log: deque[tuple[float, bool, dp.DmMitCommand]] = deque(maxlen=4096)
        self._own_bus: SimDamiaoBus | None = None
        if start:
            self.start()

    # ------------------------------------------------------------------ lifecycle (stand-alone)

    def start(self) -> SimDamiaoMotor:
        if self._own_bus is None:
            self._own_bus = SimDamiaoBus(self.channel, [self])
        return self

    def close(self) -> None:
        if self._own_bus is not None:
            self._own_bus.close()
            self._own_bus = None

    # ------------------------------------------------------------------ configuration

    @property
    def limits(self) -> dp.MotorLimits:
        """The MIT ranges from registers PMAX/VMAX/TMAX (cached; rebuilt when one is written)."""
        if self._limits is None:
            r = self.registers
            self._limits = dp.MotorLimits(float(r[dp.REG_PMAX]), float(r[dp.REG_VMAX]), float(r[dp.REG_TMAX]))
        return self._limits

    @property
    def timeout_s(self) -> float:
        return int(self.registers[dp.REG_TIMEOUT]) * dp.TIMEOUT_UNIT_S

    @property
    def status_code(self) -> int:
        if self.fault_code is not None:
            return self.fault_code
        return dp.ERR_ENABLED if self.enabled else dp.ERR_DISABLED

    @property
    def last_command(self) -> dp.DmMitCommand:
        """The MIT command the motor is executing (reported frame)."""
        return self._cmd

    @property
    def position_rad(self) -> float:
        """What the motor reports as its position (after its zero)."""
        return self.q_rad - self.zero_rad

    # ------------------------------------------------------------------ operator / faults

    def set_foot_target(self, q_rad: float | None, stiffness: float = 40.0, damping: float = 0.5) -> None:
        """The operator's foot pushes this axis toward ``q_rad`` (reported frame) through a compliant spring."""
        with self._lock:
            if q_rad is None:
                self._foot_q = None
                self._foot_k = 0.0
                self._foot_d = 0.0
            else:
                self._foot_q = float(q_rad) + self.zero_rad
                self._foot_k = float(stiffness)
                self._foot_d = float(damping)

    def set_external_torque(self, tau_nm: float) -> None:
        with self._lock:
            self._ext_tau = float(tau_nm)

    def inject_error(self, code: int) -> None:
        """Latch a fault (0x8-0xE): the motor disables and reports it until a clear-error frame."""
        if not dp.is_fault(code):
            raise ValueError(f"0x{code:x} is not a fault code")
        with self._lock:
            self.fault_code = code
            self.enabled = False
            if code == dp.ERR_MOS_OVER_TEMP:
                self.t_mos_c = 120
            elif code == dp.ERR_ROTOR_OVER_TEMP:
                self.t_rotor_c = 130
        log.info("sim DM motor 0x%02x: injected error 0x%X", self.motor_id, code)

    def cool_down(self) -> None:
        with self._lock:
            self.t_mos_c = self.p.t_mos_c
            self.t_rotor_c = self.p.t_rotor_c

    def go_silent(self, on: bool = True) -> None:
        """Stop (or resume) answering; commands are still obeyed."""
        self.silent = on

    def bad_frames(self, n: int) -> None:
        """The next ``n`` replies go out truncated or as garbage."""
        self._bad_left = n

    # ------------------------------------------------------------------ physics

    def advance(self, now: float) -> None:
        with self._lock:
            span = now - self._t
            if span <= 0:
                return
            n = min(400, max(1, math.ceil(span / self.p.physics_dt_s)))
            h = span / n
            for _ in range(n):
                self._step(h)
            self._t = now
            to = self.timeout_s
            if to > 0 and self.enabled and now - self._last_cmd_s > to:
                self.enabled = False
                self.fault_code = dp.ERR_COMM_LOST
                self.timeouts += 1
                log.info("sim DM motor 0x%02x: CAN timeout (%.1f ms): disabled, error 0xD", self.motor_id, to * 1e3)

    def _step(self, h: float) -> None:
        p = self.p
        lim = self.limits
        q, dq = self.q_rad, self.dq_radps
        if self.enabled:
            c = self._cmd
            qr = c.q_rad + self.zero_rad
            K, Dm, vr, ff = c.kp, c.kd, c.dq_radps, c.tau_nm
        else:
            qr, K, Dm, vr, ff = q, 0.0, 0.0, 0.0, 0.0
        tau_exp = K * (qr - q) + Dm * (vr - dq) + ff
        if abs(tau_exp) > lim.t_max:
            K, Dm, ff = 0.0, 0.0, max(-lim.t_max, min(lim.t_max, tau_exp))
        qf = self._foot_q if self._foot_q is not None else q
        Kt = K + self._foot_k
        Dt = Dm + self._foot_d + p.damping_nms
        c0 = K * qr + Dm * vr + ff + self._foot_k * qf + self._ext_tau
        M = p.inertia_kgm2
        dq_new = (M * dq + h * (c0 - Kt * q)) / (M + h * Dt + h * h * Kt)
        q_new = q + h * dq_new
        lo, hi = p.q_min_rad + self.zero_rad, p.q_max_rad + self.zero_rad
        if q_new < lo:
            q_new, dq_new = lo, max(dq_new, 0.0)
        elif q_new > hi:
            q_new, dq_new = hi, min(dq_new, 0.0)
        self.tau_nm = K * (qr - q_new) + Dm * (vr - dq_new) + ff
        self.q_rad, self.dq_radps = q_new, dq_new

    # ------------------------------------------------------------------ frames

    def feedback_frame(self) -> bytes:
        lim = self.limits
        fb = dp.DmFeedback(
            id_nibble=self.motor_id & 0x0F,
            err_code=self.status_code,
            q_rad=max(-lim.p_max, min(lim.p_max, self.position_rad)),
            dq_radps=max(-lim.v_max, min(lim.v_max, self.dq_radps)),
            tau_nm=max(-lim.t_max, min(lim.t_max, self.tau_nm)),
            t_mos_c=self.t_mos_c,
            t_rotor_c=self.t_rotor_c,
        )
        return dp.encode_feedback(fb, lim)

    def _reply(self, data: bytes) -> list[tuple[int, bytes]]:
        if self.silent:
            return []
        if self._bad_left > 0:
            self._bad_left -= 1
            data = data[:6] if self._rng.random() < 0.5 else bytes(self._rng.getrandbits(8) for _ in range(8))
        self.replies += 1
        return [(self.feedback_id, data)]

    def handle(self, aid: int, data: bytes, now: float) -> list[tuple[int, bytes]]:
        """Process one received frame; return the frames to send back."""
        with self._lock:
            if aid == dp.REGISTER_ID:
                return self._on_register(data)
            mode = int(self.registers[dp.REG_CTRL_MODE])
            offset = {1: 0x000, 2: 0x100, 3: 0x200, 4: 0x300}.get(mode, 0)
            if aid not in (self.motor_id + o for o in (0x000, 0x100, 0x200, 0x300)):
                return []
            self.frames_rx += 1
            self._last_cmd_s = now
            kind = dp.parse_special(data)
            if kind is not None:
                if aid != self.motor_id + offset:
                    self.ignored += 1
                    return self._reply(self.feedback_frame())
                self._on_special(kind)
                return self._reply(self.feedback_frame())
            if aid == self.motor_id and mode == 1 and len(data) == 8:
                self.mit_frames += 1
                cmd = dp.decode_mit(data, self.limits)
                self.mit_log.append((now, self.enabled, cmd))
                if self.enabled:
                    self._cmd = cmd
            else:
                self.ignored += 1  # other control modes are not simulated
            return self._reply(self.feedback_frame())

    def _on_special(self, kind: str) -> None:
        if kind == "enable":
            if self.fault_code is None:
                if not self.enabled:
                    self._cmd = dp.DmMitCommand(self.position_rad, 0.0, 0.0, 0.0, 0.0)
                self.enabled = True
        elif kind == "disable":
            self.enabled = False
        elif kind == "save_zero":
            self.zero_rad = self.q_rad
        elif kind == "clear_error":
            if self.fault_code is not None:
                log.info("sim DM motor 0x%02x: error 0x%X cleared", self.motor_id, self.fault_code)
            self.fault_code = None
            self.enabled = False

    def _on_register(self, data: bytes) -> list[tuple[int, bytes]]:
        if len(data) != 8 or (data[0] | (data[1] << 8)) != self.motor_id:
            return []
        op, rid = data[2], data[3]
        if op == dp.OP_REFRESH:
            return self._reply(self.feedback_frame())
        if self.silent:
            return []
        if op == dp.OP_SAVE:
            return [(self.feedback_id, bytes(data[:4]) + b"\x01\x00\x00\x00")]
        if rid not in self.registers:
            return []
        if op == dp.OP_WRITE:
            frame = dp.decode_register(data)
            self.registers[rid] = frame.value
            self._limits = None
        elif op != dp.OP_READ:
            return []
        head = bytes((self.motor_id & 0xFF, (self.motor_id >> 8) & 0xFF, op, rid))
        return [(self.feedback_id, head + dp.pack_register_value(rid, self.registers[rid]))]


class SimDamiaoBus(SimCanDevice):
    """The device side of one virtual channel carrying one or more simulated Damiao motors (one thread)."""

    thread_prefix = "sim-dm"

    def __init__(
        self, channel: str, motors: Sequence[SimDamiaoMotor] = (), *, start: bool = True, tick_s: float = 0.001
    ) -> None:
        super().__init__(channel)
        self.motors: list[SimDamiaoMotor] = list(motors)
        self.tick_s = tick_s
        if start:
            self.start()

    def add(self, motor: SimDamiaoMotor) -> None:
        self.motors.append(motor)

    def _on_start(self, now_s: float) -> None:
        for m in self.motors:
            m._t = now_s
            m._last_cmd_s = now_s

    def _describe(self) -> str:
        return f"simulated DM-J4310 x{len(self.motors)}"

    def _run(self) -> None:
        bus = self._bus
        assert bus is not None
        while not self._stop.is_set():
            try:
                msg = bus.recv(timeout=self.tick_s)
            except can.CanError:
                msg = None
            now = time.monotonic()
            t_rx = now
            if msg is not None and msg.timestamp:
                # When the frame went on the wire (the virtual bus stamps time.time() at send).
                t_rx = now - min(max(time.time() - float(msg.timestamp), 0.0), 1.0)
            out: list[tuple[int, bytes]] = []
            for m in self.motors:
                m.advance(t_rx)
                if msg is not None and not msg.is_error_frame:
                    out += m.handle(msg.arbitration_id, bytes(msg.data), t_rx)
                m.advance(now)
            for aid, data in out:
                with contextlib.suppress(can.CanError):
                    bus.send(can.Message(arbitration_id=aid, data=data, dlc=len(data), is_extended_id=False))
