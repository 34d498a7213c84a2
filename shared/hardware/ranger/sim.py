"""Simulated Ranger Mini V3 firmware on a python-can virtual channel, speaking the real frames.

:class:`SimRanger` behaves the way hardware-protocols.md §3 says the base does,
and where that is not documented the way its V2-family siblings are documented:

* powers up in standby: only 0x421 is obeyed until it selects CAN command mode;
* 0x141 changes the motion mode only at standstill (a request while moving is
  ignored); the change takes ``mode_change_s`` with 0x291's changing flag set;
* 0x111 drives first-order dynamics per mode (speed time constant, acceleration
  and steering-rate limits); the lateral field is ignored, as on V2/V3;
* no 0x111 for ``receive_timeout_s`` (500 ms on its siblings, [UNCONFIRMED] for
  the V3; :meth:`SimRangerConfig.for_rig` takes it from the rig's
  ``base_timeout_s``) stops the base;
* streams 0x211, 0x221, 0x271, 0x281, 0x291 and 0x311 every 20 ms;
* 0x441 clears latched error codes.

Fault injection: :meth:`inject_error` (error-code bits, e.g. motor comm),
:meth:`press_estop`, :meth:`silence` (feedback stops), :meth:`inject_malformed`
(a short 0x221 or an implausible one) and, through B1's CAN seam,
:attr:`bus_faults` (``bus_off()`` / ``recover()`` / ``unplug()`` ... of the host's
view of the channel).

Wheel numbering for 0x271/0x281 is an assumption (1 front-left, 2 front-right,
3 rear-left, 4 rear-right); no source gives it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import Any

import can

from ..canbus import FaultInjector, SimCanDevice, fault_injector
from ..rig import RangerConfig
from . import protocol as rp
from .protocol import MotionCommand, MotionMode, RangerId

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SimRangerConfig:
    receive_timeout_s: float = 0.5
    feedback_period_s: float = 0.02
    physics_dt_s: float = 0.005
    speed_tau_s: float = 0.15
    accel_max_mps2: float = 2.0
    alpha_max_radps2: float = 6.0
    steer_rate_radps: float = 4.0
    mode_change_s: float = 0.3
    stopped_mps: float = 0.01
    battery_v: float = 26.0
    start_mode: int = MotionMode.DUAL_ACKERMANN
    track_m: float = 0.364
    wheelbase_m: float = 0.494

    @classmethod
    def for_rig(cls, rig: RangerConfig, **overrides: Any) -> SimRangerConfig:
        """The simulated base the rig describes: its receive timeout (``base_timeout_s``) and geometry."""
        base = cls(receive_timeout_s=rig.base_timeout_s, track_m=rig.track_m, wheelbase_m=rig.wheelbase_m)
        return dataclasses.replace(base, **overrides)


class SimRanger(SimCanDevice):
    """The base's firmware on a virtual CAN channel, with a world pose for the simulated lidar."""

    thread_prefix = "sim-ranger"

    def __init__(
        self,
        channel: str,
        config: SimRangerConfig | None = None,
        start_pose: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ) -> None:
        super().__init__(channel)
        self.cfg = config or SimRangerConfig()
        self.geometry = rp.Geometry(self.cfg.track_m, self.cfg.wheelbase_m)
        self._lock = threading.Lock()
        self.can_mode = False
        self.mode = int(self.cfg.start_mode)
        self._mode_target = self.mode
        self._mode_done_t = 0.0
        self._cmd = MotionCommand()
        self._cmd_t = -math.inf
        self.timeouts = 0
        self._timed_out = True
        # Actual motion.
        self._v = 0.0
        self._w = 0.0
        self._steer = 0.0
        self._x, self._y, self._yaw = start_pose
        self._odo_left_m = 0.0
        self._odo_right_m = 0.0
        # Faults.
        self._error_latched = 0
        self._error_held = 0
        self._estop = False
        self._silent = False
        self._malformed: list[str] = []
        self._count = 0
        self.received: dict[int, int] = {}
        self.ignored_mode_requests = 0

    @property
    def bus_faults(self) -> FaultInjector:
        """The host-side fault seam of this channel (bus-off, unplug, error frames)."""
        return fault_injector(self.channel)

    # ------------------------------------------------------------------ lifecycle (SimCanDevice)

    def _describe(self) -> str:
        return "simulated Ranger Mini V3"

    # ------------------------------------------------------------------ fault injection

    def inject_error(self, bits: int, *, latched: bool = True) -> None:
        """Set 0x211 error bits: latched ones clear with 0x441, held ones only with :meth:`clear_injected`."""
        with self._lock:
            if latched:
                self._error_latched |= bits
            else:
                self._error_held |= bits

    def clear_injected(self) -> None:
        with self._lock:
            self._error_latched = self._error_held = 0

    def press_estop(self, on: bool = True) -> None:
        with self._lock:
            self._estop = on

    def silence(self, on: bool = True) -> None:
        """Stop (or resume) sending feedback frames; commands are still obeyed."""
        with self._lock:
            self._silent = on

    def inject_malformed(self, kind: str = "short", count: int = 1) -> None:
        """Replace the next 0x221 frames: 'short' (DLC 4) or 'implausible' (30 m/s)."""
        if kind not in ("short", "implausible"):
            raise ValueError("kind must be 'short' or 'implausible'")
        with self._lock:
            self._malformed.extend([kind] * count)

    # ------------------------------------------------------------------ observation

    @property
    def pose(self) -> tuple[float, float, float]:
        """World pose (x, y, yaw) of the base centre."""
        with self._lock:
            return (self._x, self._y, self._yaw)

    @property
    def twist(self) -> tuple[float, float, float]:
        with self._lock:
            return rp.motion_to_twist(self.mode, self._actual(), self.geometry)

    @property
    def error_code(self) -> int:
        return self._error_latched | self._error_held

    # ------------------------------------------------------------------ firmware loop

    def _actual(self) -> MotionCommand:
        if self.mode == MotionMode.SPIN:
            return MotionCommand(angular_radps=self._w)
        ang = rp.motion_to_twist(self.mode, MotionCommand(self._v, 0.0, 0.0, self._steer), self.geometry)[2]
        return MotionCommand(linear_mps=self._v, angular_radps=ang, steering_rad=self._steer)

    def _faulted(self) -> bool:
        err = self._error_latched | self._error_held
        return self._estop or bool(err & ~rp.WARNING_BITS)

    def _run(self) -> None:
        bus = self._bus
        assert bus is not None
        c = self.cfg
        next_phys = time.monotonic()
        next_fb = next_phys
        while not self._stop.is_set():
            now = time.monotonic()
            timeout = max(0.0, min(next_phys, next_fb) - now)
            msg = bus.recv(timeout=timeout)
            if msg is not None and not msg.is_error_frame:
                with self._lock:
                    self._handle(msg, time.monotonic())
            now = time.monotonic()
            if now >= next_phys:
                steps = min(int((now - next_phys) / c.physics_dt_s) + 1, 100)
                with self._lock:
                    for _ in range(steps):
                        self._step(c.physics_dt_s, now)
                next_phys += steps * c.physics_dt_s
                if now - next_phys > 0.5:
                    next_phys = now
            if now >= next_fb:
                next_fb += c.feedback_period_s
                if now - next_fb > 0.5:
                    next_fb = now
                with self._lock:
                    frames = self._feedback_frames()
                for fid, data in frames:
                    with contextlib.suppress(can.CanError):
                        bus.send(can.Message(arbitration_id=fid, data=data, dlc=len(data), is_extended_id=False))

    def _handle(self, msg: can.Message, now: float) -> None:
        aid = msg.arbitration_id
        self.received[aid] = self.received.get(aid, 0) + 1
        data = bytes(msg.data)
        if aid == RangerId.CONTROL_MODE and data:
            self.can_mode = rp.decode_control_mode(data)
            if not self.can_mode:
                self._cmd = MotionCommand()
            return
        if aid == RangerId.CLEAR_FAULTS and data:
            self._error_latched = 0
            return
        if not self.can_mode:
            return  # standby: only the control-mode command is accepted
        if aid == RangerId.MOTION_COMMAND and len(data) == 8:
            self._cmd = rp.decode_motion(data)
            self._cmd_t = now
            if self._timed_out:
                self._timed_out = False
        elif aid == RangerId.SET_MOTION_MODE and data:
            mode = rp.decode_set_motion_mode(data)
            if mode == self._mode_target:
                return
            if not self._stopped() or mode not in tuple(MotionMode):
                self.ignored_mode_requests += 1
                return
            self._mode_target = mode
            self._mode_done_t = now + self.cfg.mode_change_s

    def _stopped(self) -> bool:
        return abs(self._v) < self.cfg.stopped_mps and abs(self._w) < self.cfg.stopped_mps

    def _step(self, dt: float, now: float) -> None:
        c = self.cfg
        if self._mode_target != self.mode and now >= self._mode_done_t:
            self.mode = self._mode_target
            self._steer = 0.0
        changing = self._mode_target != self.mode
        if now - self._cmd_t > c.receive_timeout_s and not self._timed_out:
            self._timed_out = True
            self.timeouts += 1
            log.info("simulated Ranger: no 0x111 for %.0f ms: stopping", c.receive_timeout_s * 1e3)
        cmd = self._cmd
        if self._timed_out or changing or not self.can_mode or self._faulted():
            cmd = MotionCommand(steering_rad=self._steer)
        if self.mode == MotionMode.SPIN:
            v_t, w_t, steer_t = 0.0, cmd.angular_radps, 0.0
        elif self.mode in (MotionMode.DUAL_ACKERMANN, MotionMode.PARALLEL):
            v_t, w_t, steer_t = cmd.linear_mps, 0.0, cmd.steering_rad
        else:
            v_t, w_t, steer_t = 0.0, 0.0, 0.0
        a = (v_t - self._v) / c.speed_tau_s
        self._v += max(-c.accel_max_mps2, min(c.accel_max_mps2, a)) * dt
        al = (w_t - self._w) / c.speed_tau_s
        self._w += max(-c.alpha_max_radps2, min(c.alpha_max_radps2, al)) * dt
        ds = steer_t - self._steer
        self._steer += max(-c.steer_rate_radps * dt, min(c.steer_rate_radps * dt, ds))
        vx, vy, wz = rp.motion_to_twist(self.mode, self._actual(), self.geometry)
        yaw_mid = self._yaw + 0.5 * wz * dt
        cy, sy = math.cos(yaw_mid), math.sin(yaw_mid)
        self._x += (cy * vx - sy * vy) * dt
        self._y += (sy * vx + cy * vy) * dt
        self._yaw = math.remainder(self._yaw + wz * dt, 2.0 * math.pi)
        half_w = c.track_m / 2.0
        speed = math.hypot(vx, vy) * (1.0 if self._v >= 0 else -1.0) if self.mode != MotionMode.SPIN else 0.0
        self._odo_left_m += (speed - wz * half_w) * dt
        self._odo_right_m += (speed + wz * half_w) * dt

    def _wheels(self) -> tuple[tuple[float, float, float, float], tuple[float, float, float, float]]:
        """Steering angle and signed rolling speed of wheels FL, FR, RL, RR."""
        vx, vy, wz = rp.motion_to_twist(self.mode, self._actual(), self.geometry)
        hl, hw = self.cfg.wheelbase_m / 2.0, self.cfg.track_m / 2.0
        steer: list[float] = []
        speed: list[float] = []
        for px, py in ((hl, hw), (hl, -hw), (-hl, hw), (-hl, -hw)):
            wx, wy = vx - wz * py, vy + wz * px
            s = math.hypot(wx, wy)
            if s < 1e-6:
                steer.append(0.0)
                speed.append(0.0)
                continue
            ang = math.atan2(wy, wx)
            if ang > math.pi / 2:
                ang, s = ang - math.pi, -s
            elif ang < -math.pi / 2:
                ang, s = ang + math.pi, -s
            steer.append(ang)
            speed.append(s)
        return (steer[0], steer[1], steer[2], steer[3]), (speed[0], speed[1], speed[2], speed[3])

    def _feedback_frames(self) -> list[tuple[int, bytes]]:
        if self._silent:
            return []
        self._count = (self._count + 1) & 0xFF
        err = self._error_latched | self._error_held
        if self._estop:
            vs = rp.VehicleState.ESTOP
        elif err & ~rp.WARNING_BITS:
            vs = rp.VehicleState.EXCEPTION
        else:
            vs = rp.VehicleState.NORMAL
        cm = rp.ControlMode.CAN if self.can_mode else rp.ControlMode.STANDBY
        frames = [
            (
                RangerId.SYSTEM_STATE.value,
                rp.encode_system_state(rp.SystemState(vs, cm, self.cfg.battery_v, err, self._count)),
            )
        ]
        motion = rp.encode_motion(self._actual())
        if self._malformed:
            kind = self._malformed.pop(0)
            motion = motion[:4] if kind == "short" else rp.encode_motion(MotionCommand(linear_mps=30.0))
        frames.append((RangerId.MOTION_STATE.value, motion))
        steer, speed = self._wheels()
        frames.append((RangerId.STEERING_ANGLES.value, rp.encode_quad(steer)))
        frames.append((RangerId.WHEEL_SPEEDS.value, rp.encode_quad(speed)))
        frames.append(
            (
                RangerId.CURRENT_MODE.value,
                rp.encode_current_mode(rp.CurrentMode(self.mode, self._mode_target != self.mode)),
            )
        )
        frames.append(
            (
                RangerId.ODOMETRY.value,
                rp.encode_odometry(rp.Odometry(round(self._odo_left_m * 1000), round(self._odo_right_m * 1000))),
            )
        )
        return frames
