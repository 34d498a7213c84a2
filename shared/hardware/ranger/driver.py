"""AgileX Ranger Mini V3 driver: a planar twist in, motion modes and 0x111 frames out, odometry back.

The Ranger cannot follow an arbitrary (vx, vy, wz): it drives in one of three
motion modes, and changing mode is only safe at standstill. :func:`plan_twist`
maps a twist to a mode and a 0x111 command the way ranger_ros2's
``TwistCmdCallback`` does:

* any lateral component -> **parallel** (crab): steer = atan(vy/vx) clamped to
  +-1.570 rad, speed = sign(vx) * |(vx, vy)| (pure lateral: +-pi/2 at |vy|);
  the yaw rate is dropped;
* yaw only, or a turn tighter than ``min_turn_radius_m`` -> **spin** in place,
  wz clamped to +-4.8 rad/s (the linear part of a too-tight turn is dropped);
* forward speed with yaw -> **dual-Ackermann**: the inner-wheel steering angle
  of the turn radius vx/wz, clamped to +-0.6981 rad;
* forward speed only -> stays in parallel if already there, else dual-Ackermann.

What was dropped is visible: :meth:`RangerBase.set_twist` returns the twist the
plan realises. :class:`RangerBase` sends 0x111 from its own thread at
``command_rate_hz`` (>= 50 Hz, ugv_sdk's minimum). A mode change ramps the sent
speed to zero, waits for 0x221 to report standstill, sends 0x141, waits for
0x291 to confirm, then ramps up. If ``set_twist`` is not called for
``timeout_s`` it sends zero, on top of the base's own receive timeout
(``base_timeout_s``: 500 ms on its V2 siblings, [UNCONFIRMED] for the V3); the
config is refused unless ``timeout_s`` is below it, so the driver's zero always
comes first. Any fault (feedback silent, bus fault, e-stop, error code, not in
CAN mode) sends zero until it clears. While the bus itself is down (bus-off, an
unplugged adapter) nothing reaches the base, so the base's own timeout is what
stops it; the endpoint reopens the bus in the process and the driver resumes.

Odometry integrates 0x221 with the mode reported on 0x291, as ranger_ros2
does; the raw 0x311 wheel counters are exposed too.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import can

from ...errors import DeviceError, DeviceTimeoutError
from ...loop import RateLoop
from ...messages import Pose2D, Twist2D
from ..canbus import CanEndpoint, Watch
from ..rig import RangerConfig
from . import protocol as rp
from .protocol import MotionCommand, MotionMode, RangerId

log = logging.getLogger(__name__)

_MODE_RESEND_S = 0.1
_CAN_MODE_RESEND_S = 0.5
_EVENT_FAULT_S = 1.0
_MAX_ODOM_DT_S = 0.1


@dataclass(frozen=True)
class TwistPlan:
    """A twist mapped to the base: the mode it needs, the 0x111 command, and the twist that realises."""

    mode: int
    command: MotionCommand
    realised: tuple[float, float, float]


def plan_twist(vx_mps: float, vy_mps: float, wz_radps: float, current_mode: int, cfg: RangerConfig) -> TwistPlan:
    """Choose the motion mode and 0x111 command for a twist (see the module docstring)."""
    geo = rp.Geometry(cfg.track_m, cfg.wheelbase_m)
    vx = vx_mps if abs(vx_mps) > cfg.deadband_mps else 0.0
    vy = vy_mps if abs(vy_mps) > cfg.deadband_mps else 0.0
    wz = wz_radps if abs(wz_radps) > cfg.deadband_radps else 0.0
    vmax = cfg.max_linear_mps

    def plan(mode: int, cmd: MotionCommand) -> TwistPlan:
        return TwistPlan(mode, cmd, rp.motion_to_twist(mode, cmd, geo))

    if vx == 0.0 and vy == 0.0 and wz == 0.0:
        mode = current_mode if current_mode in _DRIVING_MODES else MotionMode.DUAL_ACKERMANN
        return plan(mode, MotionCommand())
    if vy != 0.0:
        if vx == 0.0:
            steer, speed = math.copysign(math.pi / 2.0, vy), abs(vy)
        else:
            steer, speed = math.atan(vy / vx), math.copysign(math.hypot(vx, vy), vx)
        steer = _clamp(steer, cfg.max_steer_parallel_rad)
        return plan(MotionMode.PARALLEL, MotionCommand(linear_mps=_clamp(speed, vmax), steering_rad=steer))
    if wz != 0.0:
        radius = abs(vx / wz)
        if vx == 0.0 or radius < cfg.min_turn_radius_m:
            return plan(MotionMode.SPIN, MotionCommand(angular_radps=_clamp(wz, cfg.max_angular_radps)))
        steer = math.copysign(rp.inner_steer_for_radius(radius, geo), wz * vx)
        steer = _clamp(steer, cfg.max_steer_inner_rad)
        return plan(MotionMode.DUAL_ACKERMANN, MotionCommand(linear_mps=_clamp(vx, vmax), steering_rad=steer))
    mode = MotionMode.PARALLEL if current_mode == MotionMode.PARALLEL else MotionMode.DUAL_ACKERMANN
    return plan(mode, MotionCommand(linear_mps=_clamp(vx, vmax)))


_DRIVING_MODES = (MotionMode.DUAL_ACKERMANN, MotionMode.PARALLEL, MotionMode.SPIN)


def _clamp(v: float, limit: float) -> float:
    return max(-limit, min(limit, v))


def _limit(current: float, target: float, step: float, down_too: bool) -> float:
    """Move toward ``target`` by at most ``step``; a move toward zero is immediate unless ``down_too``."""
    if abs(target - current) <= step:
        return target
    slowing = abs(target) < abs(current) and target * current >= 0.0
    if slowing and not down_too:
        return target
    return current + math.copysign(step, target - current)


@dataclass(frozen=True)
class RangerState:
    """One reading of the base: odometry pose (0x221 integrated), measured twist, mode and health."""

    t_mono_ns: int
    pose: Pose2D
    twist: Twist2D
    twist_sent: Twist2D
    mode: int
    mode_changing: bool
    switching_to: int | None
    system: rp.SystemState | None
    odometry: rp.Odometry | None
    steering_rad: tuple[float, float, float, float] | None
    wheel_speeds_mps: tuple[float, float, float, float] | None
    faults: tuple[str, ...] = ()
    warnings: tuple[str, ...] = ()


@dataclass
class _Feedback:
    system: rp.SystemState | None = None
    motion: MotionCommand | None = None
    motion_t: float | None = None
    motion_stamp: float | None = None
    mode: int = -1
    mode_changing: bool = False
    odometry: rp.Odometry | None = None
    steering: tuple[float, float, float, float] | None = None
    wheels: tuple[float, float, float, float] | None = None
    x_m: float = 0.0
    y_m: float = 0.0
    yaw_rad: float = 0.0
    twist: tuple[float, float, float] = (0.0, 0.0, 0.0)
    bad_frames: int = 0
    event_faults: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class _Frame:
    """How one feedback frame is read: its decoder (raises DeviceError on a bad frame), then either the
    :class:`_Feedback` fields it sets (``(field, attribute of the decoded value or None for all of it)``, under
    the lock) or the :class:`RangerBase` method that takes it (``then``: logging, plausibility, odometry)."""

    decode: Callable[[bytes | bytearray], Any]
    store: tuple[tuple[str, str | None], ...] = ()
    then: str | None = None


#: Every feedback frame the driver reads, by id.
FEEDBACK_FRAMES: dict[int, _Frame] = {
    RangerId.SYSTEM_STATE: _Frame(rp.decode_system_state, then="_system"),
    RangerId.MOTION_STATE: _Frame(rp.decode_motion, then="_motion"),
    RangerId.CURRENT_MODE: _Frame(rp.decode_current_mode, store=(("mode", "mode"), ("mode_changing", "changing"))),
    RangerId.ODOMETRY: _Frame(rp.decode_odometry, store=(("odometry", None),)),
    RangerId.STEERING_ANGLES: _Frame(rp.decode_quad, store=(("steering", None),)),
    RangerId.WHEEL_SPEEDS: _Frame(rp.decode_quad, store=(("wheels", None),)),
}


class RangerBase:
    """The Ranger Mini V3 on its CAN bus. ``endpoint``: share an open one, else the driver opens ``cfg.bus``."""

    def __init__(self, cfg: RangerConfig, *, endpoint: CanEndpoint | None = None, name: str = "base") -> None:
        cfg.validate()
        self.cfg = cfg
        self.name = name
        self.geometry = rp.Geometry(cfg.track_m, cfg.wheelbase_m)
        self._endpoint = endpoint
        self._own_endpoint = endpoint is None
        self._lock = threading.Lock()
        self._fb = _Feedback()
        self._watch: Watch | None = None
        self._silent = False
        self._stop_evt = threading.Event()
        self._thread: threading.Thread | None = None
        self._loop: RateLoop | None = None
        # Command state (guarded by _lock).
        self._target = (0.0, 0.0, 0.0)
        self._target_t = -math.inf
        self._sent = MotionCommand()
        self._sent_mode = -1
        self._switch_to: int | None = None
        self._switch_t0 = 0.0
        self._switch_sent_t = -math.inf
        self._can_mode_sent_t = -math.inf
        self._connected = False
        self.mode_switches = 0
        self.frames_sent = 0

    # ------------------------------------------------------------------ lifecycle

    def connect(self) -> None:
        """Open the bus, put the base in CAN command mode, check its state, start the 0x111 thread."""
        if self._endpoint is None:
            b = self.cfg.bus
            self._endpoint = CanEndpoint.open(b.interface, b.channel, b.bitrate, name=self.name)
        ep = self._endpoint
        ep.subscribe(FEEDBACK_FRAMES, self._on_frame)
        self._watch = ep.watch(self.name, (RangerId.SYSTEM_STATE, RangerId.MOTION_STATE), self.cfg.feedback_timeout_s)
        ep.add_supervisor(self._supervise, 0.01)
        ep.start()
        try:
            self._handshake()
        except Exception:
            self._detach()
            raise
        self._connected = True
        self._stop_evt.clear()
        self._loop = RateLoop(f"{self.name}-cmd", self.cfg.command_rate_hz)
        self._thread = threading.Thread(
            target=self._loop.run, args=(self._tick, self._stop_evt), name=f"{self.name}-cmd", daemon=True
        )
        self._thread.start()
        st = self._fb.system
        log.info(
            "%s: connected on %s: CAN command mode, mode %s, battery %.1f V",
            self.name,
            ep.name,
            _mode_name(self._fb.mode),
            st.battery_v if st else float("nan"),
        )

    def _handshake(self) -> None:
        ep = self._endpoint
        assert ep is not None
        ch = self.cfg.bus.channel
        deadline = time.monotonic() + self.cfg.connect_timeout_s
        while self._fb.system is None:
            if time.monotonic() > deadline:
                raise DeviceTimeoutError(
                    f"ranger: no system state (0x211) on {ch} within {self.cfg.connect_timeout_s:.1f} s: is the base "
                    f"powered on, its CAN cable on the CAN port, and {ch} at {self.cfg.bus.bitrate} bit/s "
                    f"(`ip -details link show {ch}`)?" + _bus_hint(ep)
                )
            time.sleep(0.01)
        cleared = False
        while True:
            st = self._fb.system
            assert st is not None
            if st.control_mode == rp.ControlMode.CAN and not st.faulted:
                break
            if st.control_mode == rp.ControlMode.RC:
                raise DeviceError(
                    "ranger: the RC transmitter has control (it has priority over CAN): switch the "
                    "transmitter off, then connect again"
                )
            if st.vehicle_state == rp.VehicleState.ESTOP:
                raise DeviceError("ranger: the base's emergency stop is pressed: release it, then connect again")
            if st.faulted and st.control_mode == rp.ControlMode.CAN and not cleared:
                ep.send(RangerId.CLEAR_FAULTS, rp.encode_clear_faults(0))
                cleared = True
            if st.control_mode != rp.ControlMode.CAN:
                ep.send(RangerId.CONTROL_MODE, rp.encode_control_mode(True))
            if time.monotonic() > deadline:
                if st.faulted:
                    raise DeviceError(
                        f"ranger: base reports {', '.join(st.errors) or 'an exception state'} and "
                        "0x441 did not clear it: check the base (power-cycle it) and its error LEDs"
                    )
                raise DeviceTimeoutError(
                    f"ranger: base stayed in control mode {st.control_mode} after 0x421 (CAN command mode) requests"
                )
            time.sleep(0.05)
        deadline = time.monotonic() + 0.5
        while self._fb.mode < 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        with self._lock:
            self._sent_mode = self._fb.mode

    def close(self) -> None:
        """Zero velocity at once, stop the 0x111 thread, release the bus."""
        if self._connected:
            self.stop()
            ep = self._endpoint
            if ep is not None:
                ep.send(RangerId.MOTION_COMMAND, rp.encode_motion(MotionCommand()))
        self._stop_evt.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self._connected = False
        self._detach()
        log.info("%s: closed (%d frames sent, %d mode switches)", self.name, self.frames_sent, self.mode_switches)

    def _detach(self) -> None:
        ep = self._endpoint
        if ep is None:
            return
        ep.unsubscribe(self._on_frame)
        ep.remove_supervisor(self._supervise)
        if self._own_endpoint:
            ep.close()
            self._endpoint = None

    def __enter__(self) -> RangerBase:
        self.connect()
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ commands

    def set_twist(self, vx_mps: float, vy_mps: float, wz_radps: float) -> Twist2D:
        """Set the target twist (base frame); returns the part the base's motion modes can realise."""
        for v in (vx_mps, vy_mps, wz_radps):
            if not math.isfinite(v):
                raise ValueError("ranger: twist must be finite")
        with self._lock:
            self._target = (float(vx_mps), float(vy_mps), float(wz_radps))
            self._target_t = time.monotonic()
            current = self._sent_mode if self._switch_to is None else self._switch_to
        planned = plan_twist(vx_mps, vy_mps, wz_radps, current, self.cfg)
        return Twist2D.from_array(planned.realised)

    def stop(self) -> None:
        """Zero velocity now (the next frame, and until set_twist asks again)."""
        with self._lock:
            self._target = (0.0, 0.0, 0.0)
            self._target_t = time.monotonic()
            self._sent = MotionCommand()
        ep = self._endpoint
        if ep is not None and self._connected:
            ep.send(RangerId.MOTION_COMMAND, rp.encode_motion(MotionCommand()))

    def clear_faults(self, motor: int = 0) -> None:
        """0x441: ask the base to clear its error codes (all, or motor 1-4)."""
        if self._endpoint is not None:
            self._endpoint.send(RangerId.CLEAR_FAULTS, rp.encode_clear_faults(motor))
        with self._lock:
            self._fb.event_faults.clear()

    # ------------------------------------------------------------------ state

    @property
    def mode(self) -> int:
        return self._fb.mode

    @property
    def faults(self) -> tuple[str, ...]:
        now = time.monotonic()
        out: list[str] = []
        ep = self._endpoint
        if ep is not None:
            out.extend(f"{self.name}: CAN {f}" for f in ep.faults)
        if self._silent:
            out.append(
                f"{self.name}: no feedback (0x211/0x221) for more than {self.cfg.feedback_timeout_s * 1e3:.0f} ms"
            )
        with self._lock:
            st = self._fb.system
            out.extend(k for k, until in self._fb.event_faults.items() if until > now)
            stale = self._target != (0.0, 0.0, 0.0) and now - self._target_t > self.cfg.timeout_s
        if st is not None:
            if st.vehicle_state == rp.VehicleState.ESTOP:
                out.append(f"{self.name}: emergency stop pressed")
            elif st.vehicle_state == rp.VehicleState.EXCEPTION:
                out.append(f"{self.name}: base in exception state")
            if st.control_mode != rp.ControlMode.CAN:
                what = {0: "standby", 2: "UART", 3: "RC"}.get(st.control_mode, str(st.control_mode))
                out.append(f"{self.name}: not in CAN command mode ({what})")
            out.extend(f"{self.name}: {e}" for e in rp.error_messages(st.error_code & ~rp.WARNING_BITS))
        if stale:
            out.append(f"{self.name}: twist commands stale (> {self.cfg.timeout_s * 1e3:.0f} ms): stopped")
        return tuple(out)

    @property
    def warnings(self) -> tuple[str, ...]:
        """Error-code bits that are warnings (battery low, RC signal lost): reported, never a reason to stop."""
        st = self._fb.system
        if st is None:
            return ()
        return tuple(f"{self.name}: {e}" for e in rp.error_messages(st.error_code & rp.WARNING_BITS))

    @property
    def healthy(self) -> bool:
        return self._connected and not self._blocking_faults()

    def _blocking_faults(self) -> bool:
        """Faults that must stop the base (warnings such as a low battery do not)."""
        ep = self._endpoint
        if ep is None or not ep.up or self._silent:
            return True
        st = self._fb.system
        return bool(st is None or st.faulted or st.control_mode != rp.ControlMode.CAN)

    def read(self) -> RangerState:
        faults = self.faults
        with self._lock:
            fb = self._fb
            sent = rp.motion_to_twist(self._sent_mode, self._sent, self.geometry)
            return RangerState(
                t_mono_ns=time.monotonic_ns(),
                pose=Pose2D(x_m=fb.x_m, y_m=fb.y_m, yaw_rad=fb.yaw_rad),
                twist=Twist2D.from_array(fb.twist),
                twist_sent=Twist2D.from_array(sent),
                mode=fb.mode,
                mode_changing=fb.mode_changing,
                switching_to=self._switch_to,
                system=fb.system,
                odometry=fb.odometry,
                steering_rad=fb.steering,
                wheel_speeds_mps=fb.wheels,
                faults=faults,
                warnings=self.warnings,
            )

    def reset_odometry(self) -> None:
        with self._lock:
            self._fb.x_m = self._fb.y_m = self._fb.yaw_rad = 0.0

    # ------------------------------------------------------------------ command thread

    def _tick(self, now: float) -> None:
        ep = self._endpoint
        if ep is None:
            return
        blocked = self._blocking_faults()
        st = self._fb.system
        if (
            st is not None
            and st.control_mode == rp.ControlMode.STANDBY
            and now - self._can_mode_sent_t > _CAN_MODE_RESEND_S
        ):
            # The base fell back to standby (reboot, or a receive timeout on some firmware): ask for CAN mode again.
            self._can_mode_sent_t = now
            ep.send(RangerId.CONTROL_MODE, rp.encode_control_mode(True))
        with self._lock:
            frame = self._next_command(now, blocked)
        if ep.send(RangerId.MOTION_COMMAND, rp.encode_motion(frame)):
            self.frames_sent += 1

    def _next_command(self, now: float, blocked: bool) -> MotionCommand:
        cfg = self.cfg
        dt = 1.0 / cfg.command_rate_hz
        fb = self._fb
        if blocked:
            self._sent = MotionCommand()
            self._switch_to = None
            return self._sent
        stale = now - self._target_t > cfg.timeout_s
        target = (0.0, 0.0, 0.0) if stale else self._target
        current = fb.mode if fb.mode >= 0 else self._sent_mode
        want = plan_twist(*target, current if self._switch_to is None else self._switch_to, cfg)
        if stale:
            self._sent = MotionCommand(steering_rad=self._sent.steering_rad)
        if self._switch_to is not None and want.mode == current and not fb.mode_changing:
            if current == self._switch_to:
                self._confirmed(current)
            else:
                log.info("%s: mode switch to %s abandoned", self.name, _mode_name(self._switch_to))
            self._switch_to = None
        elif self._switch_to is None and want.mode != current and want.command != MotionCommand():
            self._switch_to = int(want.mode)
            self._switch_t0 = now
            self._switch_sent_t = -math.inf
            log.info(
                "%s: switching motion mode %s -> %s (stopping first)",
                self.name,
                _mode_name(current),
                _mode_name(want.mode),
            )
        if self._switch_to is not None:
            return self._switching(now, dt, want)
        self._sent_mode = current
        self._sent = self._ramp(self._sent, want.command, dt)
        return self._sent

    def _switching(self, now: float, dt: float, want: TwistPlan) -> MotionCommand:
        cfg = self.cfg
        fb = self._fb
        target_mode = self._switch_to
        assert target_mode is not None
        if now - self._switch_t0 > cfg.mode_switch_timeout_s:
            text = (
                f"{self.name}: motion-mode switch to {_mode_name(target_mode)} timed out after "
                f"{cfg.mode_switch_timeout_s:.1f} s (base reports {_mode_name(fb.mode)})"
            )
            log.warning("%s", text)
            fb.event_faults[text] = now + _EVENT_FAULT_S * 3
            self._switch_to = None
            self._sent = MotionCommand()
            return self._sent
        if self._sent != MotionCommand():
            self._sent = self._ramp(self._sent, MotionCommand(steering_rad=self._sent.steering_rad), dt, down_too=True)
            if abs(self._sent.linear_mps) < 1e-9 and abs(self._sent.angular_radps) < 1e-9:
                self._sent = MotionCommand()
            return self._sent
        if fb.mode == target_mode and not fb.mode_changing:
            self._switch_to = None
            self._confirmed(target_mode)
            self._sent = self._ramp(MotionCommand(), want.command, dt)
            return self._sent
        stopped = self._base_stopped(now)
        if stopped and not fb.mode_changing and now - self._switch_sent_t > _MODE_RESEND_S:
            self._switch_sent_t = now
            ep = self._endpoint
            if ep is not None:
                ep.send(RangerId.SET_MOTION_MODE, rp.encode_set_motion_mode(target_mode))
        return MotionCommand()

    def _confirmed(self, mode: int) -> None:
        self._sent_mode = mode
        self.mode_switches += 1
        log.info("%s: motion mode %s confirmed by 0x291", self.name, _mode_name(mode))

    def _base_stopped(self, now: float) -> bool:
        m = self._fb.motion
        t = self._fb.motion_t
        if m is None or t is None or now - t > self.cfg.feedback_timeout_s:
            return False
        return abs(m.linear_mps) < self.cfg.stopped_linear_mps and abs(m.angular_radps) < self.cfg.stopped_angular_radps

    def _ramp(self, cur: MotionCommand, target: MotionCommand, dt: float, *, down_too: bool = False) -> MotionCommand:
        """Rate-limit speeding up (and, in a mode switch, slowing down); slowing down is otherwise immediate.

        The steering angle goes straight to the target: the base slews its steering motors itself.
        """
        return MotionCommand(
            linear_mps=_limit(cur.linear_mps, target.linear_mps, self.cfg.accel_mps2 * dt, down_too),
            angular_radps=_limit(cur.angular_radps, target.angular_radps, self.cfg.alpha_radps2 * dt, down_too),
            lateral_mps=0.0,
            steering_rad=target.steering_rad,
        )

    # ------------------------------------------------------------------ receive thread

    def _bad_frame(self, msg: can.Message, why: str) -> None:
        text = f"{self.name}: rejected frame 0x{msg.arbitration_id:03x} ({why})"
        with self._lock:
            self._fb.bad_frames += 1
            if text not in self._fb.event_faults:
                log.warning("%s", text)
            self._fb.event_faults[text] = time.monotonic() + _EVENT_FAULT_S

    def _on_frame(self, msg: can.Message) -> None:
        """Every feedback frame: decode it (a bad one is counted), then store or act on it (:data:`FEEDBACK_FRAMES`)."""
        frame = FEEDBACK_FRAMES[msg.arbitration_id]
        try:
            value = frame.decode(msg.data)
        except DeviceError as exc:
            self._bad_frame(msg, str(exc))
            return
        if frame.then is not None:
            getattr(self, frame.then)(msg, value)
            return
        with self._lock:
            for dest, attr in frame.store:
                setattr(self._fb, dest, value if attr is None else getattr(value, attr))

    def _system(self, _msg: can.Message, st: rp.SystemState) -> None:
        prev = self._fb.system
        with self._lock:
            self._fb.system = st
        if prev is None or prev.error_code != st.error_code or prev.vehicle_state != st.vehicle_state:
            if st.error_code or st.vehicle_state:
                log.warning(
                    "%s: vehicle state %d, errors: %s", self.name, st.vehicle_state, ", ".join(st.errors) or "none"
                )
            elif prev is not None:
                log.info("%s: base state normal again", self.name)

    def _motion(self, msg: can.Message, m: MotionCommand) -> None:
        cfg = self.cfg
        if (
            abs(m.linear_mps) > 2.0 * max(cfg.max_linear_mps, 0.5)
            or abs(m.angular_radps) > 2.0 * max(cfg.max_angular_radps, 1.0)
            or abs(m.steering_rad) > math.pi
        ):
            self._bad_frame(
                msg,
                f"implausible motion state {m.linear_mps:.3f} m/s, {m.angular_radps:.3f} rad/s, "
                f"steer {m.steering_rad:.3f} rad",
            )
            return
        now = time.monotonic()
        with self._lock:
            fb = self._fb
            twist = rp.motion_to_twist(fb.mode, m, self.geometry)
            # Integrate over the frames' own receive stamps (SocketCAN: the kernel's), not over when this thread
            # got to them: a busy host hands frames over in bursts, and arrival-time steps would lose motion.
            stamp = float(msg.timestamp) if msg.timestamp else now
            if fb.motion_t is not None and fb.motion_stamp is not None:
                dt = min(max(stamp - fb.motion_stamp, 0.0), _MAX_ODOM_DT_S)
                yaw_mid = fb.yaw_rad + 0.5 * twist[2] * dt
                c, s = math.cos(yaw_mid), math.sin(yaw_mid)
                fb.x_m += (c * twist[0] - s * twist[1]) * dt
                fb.y_m += (s * twist[0] + c * twist[1]) * dt
                fb.yaw_rad = math.remainder(fb.yaw_rad + twist[2] * dt, 2.0 * math.pi)
            fb.motion = m
            fb.motion_t = now
            fb.motion_stamp = stamp
            fb.twist = twist

    def _supervise(self, now: float) -> None:
        w = self._watch
        if w is None:
            return
        if w.last_rx_s is None and not self._connected:
            return  # connect() reports a base that never answered
        silent = w.silent(now)
        if silent != self._silent:
            self._silent = silent
            if silent:
                log.warning(
                    "%s: feedback silent for more than %.0f ms: sending zero",
                    self.name,
                    self.cfg.feedback_timeout_s * 1e3,
                )
            else:
                log.info("%s: feedback back", self.name)


def _mode_name(mode: int) -> str:
    try:
        return MotionMode(mode).name.lower()
    except ValueError:
        return f"unknown ({mode})"


def _bus_hint(ep: CanEndpoint) -> str:
    faults = ep.faults
    return f" Bus: {'; '.join(faults)}." if faults else ""
