"""PiperArm: one AgileX PiPER arm (leader or follower) over CAN, in true joint units.

Lifecycle (one log line each)::

    connect()  read firmware (0x4AF) -> wait for feedback -> 0x151 CAN mode + a hold/relax command
               -> 0x471 enable all -> confirm bit6 of 0x261-0x266 on all six drivers -> READY
    READY      send_mit / send_joint_position / send_gripper go out
    FAULTED    a bus fault (bus-off, interface down, error frames), a silent arm (no joint or driver
               feedback for feedback_timeout_s), a disabled driver or an arm-side e-stop: motion stops
               (a follower holds its last target in firmware; a leader is relaxed to damping only)
    RECOVERING the bus is back and feedback is fresh: re-send the mode, a hold command at the measured
               pose and 0x471 enable until bit6 confirms -> READY, with no process restart
    ESTOPPED   estop() latched it; only resume() leaves it (0x150 0x02: piper_sdk says the arm
               loses power at once, so a follower drops; see :meth:`PiperArm.resume`)

Detection runs in the CAN endpoint's receive thread (a supervisor every poll, 5 ms
by default), so every fault shows in :attr:`faults` within about
``feedback_timeout_s`` + 5 ms of its cause (80 ms + 5 ms by default: inside
100 ms); bus-off and error frames within 5 ms. A joint's enable state comes from
bit6 of its 0x261-0x266 frame and counts only while that frame is younger than
``low_speed_timeout_s`` (their rate is [NOT FOUND]): a stale frame reads as
disabled, never as enabled.

Units: the driver converts everything to true joint units with the arm's
:class:`~.firmware.FirmwareProfile` (MIT torque divided by ``mit_torque_scale``
before encoding; reported effort multiplied by ``effort_scale``) and the
configured ``joint_signs`` / ``joint_offsets_rad`` (``q = sign * q_arm +
offset``). The leader runs in MIT mode (low gain plus tau_ff), never the
firmware's teach mode, so its feedback never goes silent.

Assumptions marked [UNCONFIRMED] in the protocol notes and made configurable here
(and in the rig file, ``PiperArmConfig``): the "all motors" code of 0x471
(``enable_all_code``: 7 as piper_sdk's EnablePiper, or 0xFF as pyAgxArm), the MIT
layout of firmware >= S-V1.8-8 (``trust_unconfirmed_mit``) and the 0x261-0x266
rate (``low_speed_timeout_s``). ``rig_table`` (e.g. ``"robot.left_follower"``)
lets error messages name the rig-file key that fixes them.

Angle-limit bits (0x2A1 err_code byte 6, hardware-protocols.md §1.7) count as
faults, except on a joint resting on a limit that is a mechanical stop of the
folded home pose (J2's lower, J3's upper limit, both 0: the arm's zero is set
there, §1.16) within ``home_stop_tolerance_rad`` of it. When the firmware sets
that bit is [NOT FOUND] (the SDK names the bit, nothing says at what margin), and
a PiPER parked at home sits on those limits by construction, so a bit there says
nothing the measured angle does not: it is logged once, never a fault that stops
the station or holds the robot. Past the tolerance, or on any other limit, the
bit is a fault as before.
"""

from __future__ import annotations

import contextlib
import enum
import logging
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal

import can
import numpy as np

from ...errors import BusError, DeviceError, DeviceTimeoutError, SafetyError
from ..canbus import CanEndpoint, Watch
from . import protocol as pp
from .firmware import FirmwareProfile, mit_supported, parse_version, profile_for

log = logging.getLogger(__name__)

N = pp.N_JOINTS
_MIT_MODE_FRAME = pp.encode_motion_ctrl_2(pp.mit_mode_ctrl())  # sent before every MIT batch
Role = Literal["leader", "follower"]
MIT_ROWS = ("q_rad", "dq_radps", "kp", "kd", "tau_ff_nm")

#: Feedback outside these bounds is rejected as corrupt (PiPER joint limits are within ±3.2 rad).
_Q_PLAUSIBLE_RAD = 2.0 * np.pi
_DQ_PLAUSIBLE_RADPS = 60.0
_CURRENT_PLAUSIBLE_A = 30.0
_GRIPPER_PLAUSIBLE_M = (-0.01, 0.2)


class ArmState(enum.Enum):
    DISCONNECTED = "disconnected"
    CONNECTING = "connecting"
    READY = "ready"
    FAULTED = "faulted"
    RECOVERING = "recovering"
    ESTOPPED = "estopped"
    CLOSED = "closed"


@dataclass(frozen=True)
class PiperFeedback:
    """One reading of the arm in joint units (after signs, offsets and the firmware's effort scale)."""

    q_rad: np.ndarray
    dq_radps: np.ndarray
    tau_nm: np.ndarray
    gripper_m: float
    gripper_effort_nm: float
    enabled: bool
    arm_status: str
    ctrl_mode: str
    faults: tuple[str, ...]
    t_mono_ns: int
    firmware: str
    joint_enabled: tuple[bool, ...] = (False,) * N
    mode_feed: str = ""
    motor_temp_c: tuple[int, ...] = (0,) * N
    driver_temp_c: tuple[int, ...] = (0,) * N
    voltage_v: float = 0.0


@dataclass(frozen=True)
class MitSent:
    """What one ``send_mit`` really put on the wire, in joint units, after clamping and quantisation.

    ``clamped`` is (5, 6) bool, rows ``q_rad, dq_radps, kp, kd, tau_ff_nm``.
    ``sent`` is False when the arm was not ready (then nothing went out and
    ``reason`` says why).
    """

    sent: bool
    q_rad: np.ndarray
    dq_radps: np.ndarray
    kp: np.ndarray
    kd: np.ndarray
    tau_ff_nm: np.ndarray
    clamped: np.ndarray
    reason: str = ""

    @property
    def clamped_fields(self) -> tuple[str, ...]:
        """E.g. ``("tau_ff_nm[J2]", "kp[J5]")``."""
        return tuple(f"{MIT_ROWS[r]}[J{j + 1}]" for r, j in zip(*np.nonzero(self.clamped), strict=True))


def _vec(x: float | Sequence[float] | np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim == 0:
        return np.full(N, float(a))
    if a.shape != (N,):
        raise ValueError(f"{name} must be a scalar or have 6 values, got shape {a.shape}")
    return a


class PiperArm:
    """One PiPER arm. See the module docstring for the lifecycle and fault handling.

    ``endpoint_or_bus`` is a :class:`CanEndpoint` (possibly shared) or a python-can
    bus (then the arm makes and owns an endpoint on it). ``leader_relax_kd`` is
    the MIT damping a leader gets when it is relaxed (fault, close);
    ``hold_kp``/``hold_kd`` are the MIT gains used to hold a follower at its
    measured pose while (re-)enabling in MIT mode.
    """

    def __init__(
        self,
        endpoint_or_bus: CanEndpoint | can.BusABC,
        *,
        name: str,
        role: Role,
        firmware_override: str | None = None,
        joint_signs: Sequence[int] = (1,) * N,
        joint_offsets_rad: Sequence[float] = (0.0,) * N,
        feedback_timeout_s: float = 0.08,
        low_speed_timeout_s: float = 0.5,
        id_offset: int = 0,
        trust_unconfirmed_mit: bool = False,
        enable_all_code: int = pp.ENABLE_ALL_SDK,
        rig_table: str = "",
        leader_relax_kd: float = 0.1,
        hold_kp: float = 10.0,
        hold_kd: float = 0.8,
        gripper_range_m: tuple[float, float] = (0.0, 0.07),
        enable_retry_s: float = 0.05,
        home_stop_tolerance_rad: float = 0.02,
    ) -> None:
        if role not in ("leader", "follower"):
            raise ValueError(f"role must be 'leader' or 'follower', got {role!r}")
        signs = np.asarray(joint_signs, dtype=np.float64)
        if signs.shape != (N,) or not np.all(np.abs(signs) == 1.0):
            raise ValueError(f"joint_signs must be six values of +1 or -1, got {tuple(joint_signs)}")
        offsets = np.asarray(joint_offsets_rad, dtype=np.float64)
        if offsets.shape != (N,) or not np.isfinite(offsets).all():
            raise ValueError("joint_offsets_rad must be six finite values")
        if enable_all_code not in (pp.ENABLE_ALL_SDK, pp.ENABLE_ALL_ALT):
            raise ValueError("enable_all_code must be 7 (piper_sdk) or 0xFF (pyAgxArm)")
        if feedback_timeout_s <= 0 or low_speed_timeout_s <= 0:
            raise ValueError("feedback_timeout_s and low_speed_timeout_s must be > 0")
        if firmware_override is not None:
            parse_version(firmware_override)
        self.name = name
        self.role: Role = role
        self.firmware_override = firmware_override
        self.signs = signs
        self.offsets_rad = offsets
        self.feedback_timeout_s = float(feedback_timeout_s)
        self.low_speed_timeout_s = float(low_speed_timeout_s)
        self.rig_table = rig_table
        self.ids = pp.PiperIds(id_offset)
        self.trust_unconfirmed_mit = trust_unconfirmed_mit
        self.enable_all_code = enable_all_code
        self.leader_relax_kd = leader_relax_kd
        self.hold_kp = hold_kp
        self.hold_kd = hold_kd
        self.gripper_range_m = gripper_range_m
        self.enable_retry_s = enable_retry_s
        if not home_stop_tolerance_rad >= 0.0:
            raise ValueError("home_stop_tolerance_rad must be >= 0")
        self.home_stop_tolerance_rad = float(home_stop_tolerance_rad)
        self._benign_limit: tuple[int, ...] = ()

        if isinstance(endpoint_or_bus, CanEndpoint):
            self._ep = endpoint_or_bus
            self._owns_ep = False
        else:
            self._ep = CanEndpoint(endpoint_or_bus, name=name)
            self._owns_ep = True

        self._lock = threading.Lock()
        self.state = ArmState.DISCONNECTED
        self.firmware = ""
        self.profile: FirmwareProfile = profile_for(firmware_override or "S-V1.8-3")
        self._mit_scale = np.asarray(self.profile.mit_torque_scale)
        self._effort = np.asarray(self.profile.effort_scale) * np.asarray(pp.EFFORT_COEFF)
        # Latest raw feedback (arm frame, wire units), written by the receive thread.
        self._q_arm = [0.0] * N
        self._dq_arm = [0.0] * N
        self._cur_a = [0.0] * N
        self._ls: list[pp.LowSpeedFeedback | None] = [None] * N
        self._ls_t = [0.0] * N
        self._gripper: pp.GripperFeedback | None = None
        self._status: pp.ArmStatus | None = None
        self._status_raw: pp.ArmStatus | None = None
        self._t_joint_ns = 0
        self._joint_seen = [False] * 3
        self._fw = pp.FirmwareReply()
        self._fw_last_s = 0.0
        self.bad_frames = 0
        self.out_of_range_frames = 0
        self._last_bad_s = -1e9
        self._last_bad_text = ""
        # Supervision state.
        self._faults: tuple[str, ...] = ()
        self._fault_reason = ""
        self._last_enable_s = 0.0
        self._enable_grace_until_s = 0.0
        self.recoveries = 0
        self._last_cmd_mode: str = ""
        self._state_lock = threading.RLock()
        self._estop_latched = False

        ids = self.ids
        self._ep.subscribe(ids.joint_feedback, self._on_joint)
        self._ep.subscribe(ids.high_speed, self._on_high_speed)
        self._ep.subscribe(ids.low_speed, self._on_low_speed)
        self._ep.subscribe(ids.gripper_feedback, self._on_gripper)
        self._ep.subscribe(ids.arm_status, self._on_status)
        self._ep.subscribe(pp.FIRMWARE_READ, self._on_firmware)
        self._w_joint: Watch = self._ep.watch(f"{name} joint feedback", ids.joint_feedback, feedback_timeout_s)
        self._w_driver: Watch = self._ep.watch(f"{name} driver feedback", ids.high_speed, feedback_timeout_s)
        self._ep.add_supervisor(self._supervise, min(0.005, feedback_timeout_s / 4))

    # ------------------------------------------------------------------ receive handlers (receive thread)

    def _bad(self, text: str, out_of_range: bool = False) -> None:
        if out_of_range:
            self.out_of_range_frames += 1
        else:
            self.bad_frames += 1
        self._last_bad_s = time.monotonic()
        self._last_bad_text = text

    def _on_joint(self, msg: can.Message) -> None:
        try:
            pair = pp.decode_joint_pair(msg.data)
        except pp.FrameError as exc:
            self._bad(f"0x{msg.arbitration_id:x}: {exc}")
            return
        if abs(pair.first_rad) > _Q_PLAUSIBLE_RAD or abs(pair.second_rad) > _Q_PLAUSIBLE_RAD:
            self._bad(f"0x{msg.arbitration_id:x}: joint angle out of range", out_of_range=True)
            return
        k = msg.arbitration_id - self.ids.joint_feedback[0]
        with self._lock:
            self._q_arm[2 * k] = pair.first_rad
            self._q_arm[2 * k + 1] = pair.second_rad
            self._joint_seen[k] = True
            self._t_joint_ns = time.monotonic_ns()

    def _on_high_speed(self, msg: can.Message) -> None:
        try:
            fb = pp.decode_high_speed(msg.data)
        except pp.FrameError as exc:
            self._bad(f"0x{msg.arbitration_id:x}: {exc}")
            return
        if abs(fb.speed_radps) > _DQ_PLAUSIBLE_RADPS or abs(fb.current_a) > _CURRENT_PLAUSIBLE_A:
            self._bad(f"0x{msg.arbitration_id:x}: speed or current out of range", out_of_range=True)
            return
        j = msg.arbitration_id - pp.HIGH_SPEED_1
        with self._lock:
            self._dq_arm[j] = fb.speed_radps
            self._cur_a[j] = fb.current_a

    def _on_low_speed(self, msg: can.Message) -> None:
        try:
            fb = pp.decode_low_speed(msg.data)
        except pp.FrameError as exc:
            self._bad(f"0x{msg.arbitration_id:x}: {exc}")
            return
        j = msg.arbitration_id - pp.LOW_SPEED_1
        with self._lock:
            self._ls[j] = fb
            self._ls_t[j] = time.monotonic()

    def _on_gripper(self, msg: can.Message) -> None:
        try:
            fb = pp.decode_gripper_feedback(msg.data)
        except pp.FrameError as exc:
            self._bad(f"0x{msg.arbitration_id:x}: {exc}")
            return
        if not _GRIPPER_PLAUSIBLE_M[0] <= fb.stroke_m <= _GRIPPER_PLAUSIBLE_M[1]:
            self._bad("0x2a8: gripper stroke out of range", out_of_range=True)
            return
        with self._lock:
            self._gripper = fb

    def _on_status(self, msg: can.Message) -> None:
        try:
            st = pp.decode_arm_status(msg.data)
        except pp.FrameError as exc:
            self._bad(f"0x{msg.arbitration_id:x}: {exc}")
            return
        with self._lock:
            self._status_raw = st
            if self.profile.trusted:
                self._status = st  # on S-V1.8-8+ the 0x2A1 layout is [UNCONFIRMED]: report it, decide nothing on it

    def _on_firmware(self, msg: can.Message) -> None:
        self._fw.feed(msg.data)
        self._fw_last_s = time.monotonic()

    # ------------------------------------------------------------------ faults

    def _joint_enabled(self, now: float | None = None) -> tuple[bool, ...]:
        """bit6 of each joint's 0x261-0x266 frame, counted only while the frame is fresh (stale = disabled)."""
        t = time.monotonic() if now is None else now
        with self._lock:
            pairs = list(zip(self._ls, self._ls_t, strict=True))
        return tuple(ls is not None and ls.enabled and t - ts <= self.low_speed_timeout_s for ls, ts in pairs)

    def _key(self, field: str) -> str:
        """The rig-file key of one of this arm's settings, for fix texts."""
        return f"{self.rig_table}.{field}" if self.rig_table else field

    def _device_faults(self, now: float) -> list[str]:
        out: list[str] = []
        with self._lock:
            ls = list(self._ls)
            st = self._status
            grip = self._gripper
            q_arm = list(self._q_arm)
        for j, fb in enumerate(ls):
            if fb is not None:
                out += [f"J{j + 1} {f}" for f in fb.faults]
        if st is not None:
            benign = self._benign_angle_limits(st.angle_limit_joints, q_arm)
            out += list(st.faults_except(benign))
        if grip is not None:
            out += [f"gripper {f}" for f in grip.faults]
        if now - self._last_bad_s <= 0.5:
            out.append(f"corrupt feedback: {self._last_bad_text}")
        return out

    def _benign_angle_limits(self, flagged: tuple[int, ...], q_arm: Sequence[float]) -> tuple[int, ...]:
        """The flagged joints (1-6) that rest on a home-pose stop (see the module docstring); logged on change."""
        tol = self.home_stop_tolerance_rad
        benign = tuple(
            j
            for j in flagged
            if (pp.HOME_STOP_AT_MIN[j - 1] and abs(q_arm[j - 1] - pp.SDK_Q_MIN_RAD[j - 1]) <= tol)
            or (pp.HOME_STOP_AT_MAX[j - 1] and abs(q_arm[j - 1] - pp.SDK_Q_MAX_RAD[j - 1]) <= tol)
        )
        if benign != self._benign_limit:
            self._benign_limit = benign
            if benign:
                log.info(
                    "PiPER %s: angle-limit bit on %s resting on the home stop (within %.0f mrad): not a fault",
                    self.name,
                    ", ".join(f"J{j} ({q_arm[j - 1]:+.4f} rad)" for j in benign),
                    tol * 1e3,
                )
        return benign

    def _compute_faults(self, now: float) -> tuple[list[str], list[str]]:
        """(blocking faults that stop motion, advisory device faults)."""
        blocking: list[str] = [f"{self._ep.name}: {f}" for f in self._ep.faults]
        for w in (self._w_joint, self._w_driver):
            if w.silent(now):
                age = w.age_s(now)
                blocking.append(
                    f"silent: no {w.name} for {'ever' if age is None else f'{age * 1e3:.0f} ms'}"
                    f" (deadline {w.deadline_s * 1e3:.0f} ms)"
                )
        if self.state in (ArmState.READY,) and now >= self._enable_grace_until_s:
            en = self._joint_enabled(now)
            if not all(en):
                with self._lock:
                    stale = [j for j, t in enumerate(self._ls_t) if now - t > self.low_speed_timeout_s]
                text = "disabled: " + ", ".join(f"J{j + 1}" for j, e in enumerate(en) if not e)
                if stale:
                    text += (
                        f" (no 0x261-0x266 for {', '.join(f'J{j + 1}' for j in stale)} within "
                        f"{self.low_speed_timeout_s * 1e3:.0f} ms: enable state unknown)"
                    )
                blocking.append(text)
        st = self._status
        if st is not None and st.arm_status == 0x01 and self.state is not ArmState.ESTOPPED:
            blocking.append("arm reports e-stop (press resume)")
        if self.state is ArmState.ESTOPPED:
            blocking.append("e-stop latched: call resume()")
        return blocking, self._device_faults(now)

    @property
    def faults(self) -> tuple[str, ...]:
        with self._state_lock:  # the supervisor sets state, then faults, under this lock: read them together
            if self.state in (ArmState.DISCONNECTED, ArmState.CLOSED):
                return (f"{self.state.value}",)
            return self._faults

    @property
    def healthy(self) -> bool:
        with self._state_lock:
            return self.state is ArmState.READY and not self._faults

    def _ready(self) -> bool:
        """READY, read under the supervisor's lock: it sets the state and then the faults in one hold, so once
        this is True the faults are those of the READY state too."""
        with self._state_lock:
            return self.state is ArmState.READY

    # ------------------------------------------------------------------ supervisor (receive thread)

    def _supervise(self, now: float) -> None:
        with self._state_lock:
            state = self.state
            if state in (ArmState.DISCONNECTED, ArmState.CLOSED, ArmState.CONNECTING):
                return
            blocking, advisory = self._compute_faults(now)
            if state is ArmState.READY:
                if blocking:
                    self._enter_fault(blocking[0])
            elif state is ArmState.FAULTED:
                if not blocking and not self._estop_latched:
                    self.state = ArmState.RECOVERING
                    self._last_enable_s = 0.0
                    log.info("PiPER %s: bus and feedback back; re-enabling", self.name)
            elif state is ArmState.RECOVERING:
                if blocking:
                    self.state = ArmState.FAULTED
                else:
                    self._drive_enable(now)
                    if self._enabled_confirmed():
                        self.state = ArmState.READY
                        self._enable_grace_until_s = now + self.feedback_timeout_s
                        self.recoveries += 1
                        log.info("PiPER %s: recovered (enable re-confirmed, recovery %d)", self.name, self.recoveries)
                    else:
                        en = self._joint_enabled()
                        waiting = ", ".join(f"J{j + 1}" for j, e in enumerate(en) if not e) or "ctrl mode"
                        advisory.insert(0, f"recovering: waiting for enable confirmation ({waiting})")
            self._faults = tuple(blocking + advisory)

    def _enter_fault(self, reason: str) -> None:
        self.state = ArmState.FAULTED
        self._fault_reason = reason
        log.warning("PiPER %s: going safe: %s", self.name, reason)
        if self.role == "leader" and self._ep.up:
            self._send_relax()

    def _enabled_confirmed(self) -> bool:
        fresh = all(self._joint_enabled())
        st = self._status
        ctrl_ok = st is None or st.ctrl_mode == pp.CTRL_MODE_CAN
        return fresh and ctrl_ok

    def _drive_enable(self, now: float) -> None:
        """Mode + a command that keeps the arm where it is + enable-all, every ``enable_retry_s``."""
        if now - self._last_enable_s < self.enable_retry_s:
            return
        self._last_enable_s = now
        self._send_hold()
        self._ep.send(pp.MOTOR_ENABLE, pp.encode_motor_enable(pp.MotorEnable(self.enable_all_code, True)))

    # ------------------------------------------------------------------ helpers

    def _q_arm_now(self) -> np.ndarray:
        with self._lock:
            return np.array(self._q_arm)

    def _send_hold(self) -> None:
        """Follower: hold the measured pose (in MIT mode if it was last driven by MIT); leader: relax."""
        if self.role == "leader":
            self._send_relax()
            return
        q = self._q_arm_now()
        if self._last_cmd_mode == "mit" and (self.profile.trusted or self.trust_unconfirmed_mit):
            self._send_mit_raw(q, np.zeros(N), np.full(N, self.hold_kp), np.full(N, self.hold_kd), np.zeros(N))
        else:
            self._send_joint_raw(q, 20)

    def _send_relax(self) -> None:
        q = self._q_arm_now()
        if self.profile.trusted or self.trust_unconfirmed_mit:
            self._send_mit_raw(q, np.zeros(N), np.zeros(N), np.full(N, self.leader_relax_kd), np.zeros(N))

    def _send_mit_raw(self, p: np.ndarray, v: np.ndarray, kp: np.ndarray, kd: np.ndarray, t: np.ndarray) -> pp.MitBatch:
        batch = pp.encode_mit_batch(p, v, kp, kd, t, self.profile)
        self._ep.send(self.ids.motion_ctrl_2, _MIT_MODE_FRAME)
        for cid, frame in zip(self.ids.mit_ctrl, batch.frames, strict=True):
            self._ep.send(cid, frame)
        return batch

    def _send_joint_raw(self, q_arm: np.ndarray, speed_pct: int) -> bool:
        ok = self._ep.send(self.ids.motion_ctrl_2, pp.encode_motion_ctrl_2(pp.joint_mode_ctrl(speed_pct)))
        for k, cid in enumerate(self.ids.joint_ctrl):
            ok &= self._ep.send(cid, pp.encode_joint_pair(pp.JointPair(float(q_arm[2 * k]), float(q_arm[2 * k + 1]))))
        return ok

    def _check_mit_allowed(self) -> None:
        if self.firmware and not mit_supported(self.firmware):
            raise SafetyError(f"PiPER {self.name}: firmware {self.firmware} has no MIT control (needs S-V1.5-2+)")
        if not self.profile.trusted and not self.trust_unconfirmed_mit:
            raise SafetyError(
                f"PiPER {self.name}: MIT refused on firmware {self.firmware or self.firmware_override} "
                f"({self.profile.name}): {self.profile.reason} "
                f"Set {self._key('trust_unconfirmed_mit')} = true in the rig file to use the documented guess."
            )

    # ------------------------------------------------------------------ lifecycle

    def _read_firmware(self, deadline: float) -> str | None:
        self._fw = pp.FirmwareReply()
        next_req = 0.0
        while time.monotonic() < deadline:
            now = time.monotonic()
            if now >= next_req:
                self._ep.send(pp.FIRMWARE_READ, pp.encode_firmware_request())
                next_req = now + 0.2
            quiet = self._fw_last_s > 0 and now - self._fw_last_s > 0.03
            v = self._fw.version(final=quiet)
            if v is not None:
                return v
            time.sleep(0.005)
        return self._fw.version(final=True)

    def _wait(self, what: str, cond: Callable[[], bool], deadline: float) -> None:
        while not cond():
            if time.monotonic() > deadline:
                raise DeviceTimeoutError(f"PiPER {self.name}: {what}")
            time.sleep(0.005)

    def connect(self, timeout_s: float = 2.0) -> None:
        """Read the firmware, set CAN control mode, enable all motors and confirm the enable from 0x261 bit6."""
        if self.state not in (ArmState.DISCONNECTED, ArmState.CLOSED):
            return
        self.state = ArmState.CONNECTING
        deadline = time.monotonic() + timeout_s
        try:
            if self._owns_ep or not self._ep.running:
                self._ep.start()
            self._connect(deadline, timeout_s)
        except BaseException:
            self.state = ArmState.DISCONNECTED
            raise

    def _connect(self, deadline: float, timeout_s: float) -> None:
        version = self._read_firmware(deadline if self.firmware_override is None else time.monotonic() + 0.3)
        if version is None and self.firmware_override is None:
            raise DeviceTimeoutError(
                f"PiPER {self.name}: no answer to the firmware read (0x4AF) within {timeout_s:.1f} s on "
                f"{self._ep.name}: is the arm powered, on this bus, at 1 Mbit/s? (or set firmware_override)"
            )
        if self.firmware_override is not None:
            if version is not None and version != self.firmware_override:
                log.warning(
                    "PiPER %s reports %s but firmware_override=%s is used", self.name, version, self.firmware_override
                )
            version = self.firmware_override
        assert version is not None
        self.firmware = version
        self.profile = profile_for(version)
        if not self.profile.trusted:
            with self._lock:
                self._status = None  # decided on only where the 0x2A1 layout is confirmed
        self._mit_scale = np.asarray(self.profile.mit_torque_scale)
        self._effort = np.asarray(self.profile.effort_scale) * np.asarray(pp.EFFORT_COEFF)
        log.info("PiPER %s: firmware %s (%s)", self.name, version, self.profile.name)
        if self.role == "leader":
            self._check_mit_allowed()
        self._wait(
            f"no joint/driver feedback (0x2A5-0x2A7, 0x251-0x266) within {timeout_s:.1f} s",
            lambda: all(self._joint_seen) and not self._w_driver.silent() and all(x is not None for x in self._ls),
            deadline,
        )
        st = self._status
        if st is not None and st.ctrl_mode == pp.CTRL_MODE_LINKAGE_TEACH:
            raise DeviceError(
                f"PiPER {self.name} is configured as the firmware's teach-input (leader) arm (0x2A1 ctrl_mode 0x06) "
                "and ignores commands: call configure_linkage() (0x470 0xFC) and power-cycle the arm"
            )
        self._last_cmd_mode = "mit" if self.role == "leader" else "joint"
        t_end = deadline
        while not self._enabled_confirmed():
            now = time.monotonic()
            if now > t_end:
                en = self._joint_enabled()
                missing = ", ".join(f"J{j + 1}" for j, e in enumerate(en) if not e) or "none"
                st = self._status
                other = pp.ENABLE_ALL_ALT if self.enable_all_code == pp.ENABLE_ALL_SDK else pp.ENABLE_ALL_SDK
                raise DeviceTimeoutError(
                    f"PiPER {self.name}: motors did not confirm enable (0x261-0x266 bit6) within {timeout_s:.1f} s; "
                    f"still disabled: {missing}; ctrl mode {st.ctrl_mode_name if st else 'unknown'}. The 0x471 "
                    f"'all motors' code {self.enable_all_code} is [UNCONFIRMED]: if the arm is not e-stopped, try "
                    f"{self._key('enable_all_code')} = {other}"
                )
            self._drive_enable(now)
            time.sleep(0.005)
        self._enable_grace_until_s = time.monotonic() + self.feedback_timeout_s
        self.state = ArmState.READY
        log.info("PiPER %s (%s) connected and enabled on %s", self.name, self.role, self._ep.name)

    def configure_linkage(self, *, motion_output: bool = True) -> bool:
        """Send 0x470: 0xFC (normal, commandable arm) or 0xFA (firmware teach-input arm). Power-cycle afterwards."""
        cfg = pp.LinkageConfig(pp.LINKAGE_MOTION_OUTPUT if motion_output else pp.LINKAGE_TEACH_INPUT)
        log.info("PiPER %s: 0x470 linkage config 0x%02x sent", self.name, cfg.linkage_config)
        return self._ep.send(pp.LINKAGE_CONFIG, pp.encode_linkage_config(cfg))

    def close(self, *, disable: bool = True, settle_s: float = 0.05) -> None:
        """Safe stop: hold (follower) or relax (leader), then disable the motors, then release the bus.

        A disabled PiPER is limp: a follower held in the air sinks. Pass
        ``disable=False`` to leave it holding its pose.
        """
        if self.state in (ArmState.DISCONNECTED, ArmState.CLOSED):
            if self._owns_ep:
                self._ep.close()
            self.state = ArmState.CLOSED
            return
        with contextlib.suppress(Exception):
            if self._ep.up:
                self._send_hold()
                time.sleep(settle_s)
                if disable:
                    self._ep.send(pp.MOTOR_ENABLE, pp.encode_motor_enable(pp.MotorEnable(self.enable_all_code, False)))
        with self._state_lock:
            self.state = ArmState.CLOSED
        self._ep.remove_supervisor(self._supervise)
        self._ep.unwatch(self._w_joint)
        self._ep.unwatch(self._w_driver)
        for h in (
            self._on_joint,
            self._on_high_speed,
            self._on_low_speed,
            self._on_gripper,
            self._on_status,
            self._on_firmware,
        ):
            self._ep.unsubscribe(h)
        if self._owns_ep:
            time.sleep(0.005)
            self._ep.close()
        log.info("PiPER %s closed (%s)", self.name, "disabled" if disable else "holding")

    def __enter__(self) -> PiperArm:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ reading

    def read(self) -> PiperFeedback:
        with self._lock:
            q = np.array(self._q_arm)
            dq = np.array(self._dq_arm)
            cur = np.array(self._cur_a)
            grip = self._gripper
            st = self._status_raw
            ls = list(self._ls)
            t_ns = self._t_joint_ns
        tau_arm = cur * self._effort
        tag = "" if self.profile.trusted else " (unverified 0x2A1 layout)"
        en = self._joint_enabled()
        return PiperFeedback(
            q_rad=self.signs * q + self.offsets_rad,
            dq_radps=self.signs * dq,
            tau_nm=self.signs * tau_arm,
            gripper_m=grip.stroke_m if grip else 0.0,
            gripper_effort_nm=grip.effort_nm if grip else 0.0,
            enabled=all(en),
            arm_status=st.arm_status_name + tag if st else "unknown",
            ctrl_mode=st.ctrl_mode_name + tag if st else "unknown",
            faults=self.faults,
            t_mono_ns=t_ns,
            firmware=self.firmware,
            joint_enabled=en,
            mode_feed=st.mode_feed_name + tag if st else "unknown",
            motor_temp_c=tuple(x.motor_temp_c if x else 0 for x in ls),
            driver_temp_c=tuple(x.driver_temp_c if x else 0 for x in ls),
            voltage_v=max((x.voltage_v for x in ls if x), default=0.0),
        )

    # ------------------------------------------------------------------ commands

    def _not_ready_reason(self) -> str:
        if self.state is ArmState.READY:
            return ""
        detail = self._faults[0] if self._faults else self._fault_reason
        return f"{self.state.value}" + (f": {detail}" if detail else "")

    def send_mit(
        self,
        q_rad: Sequence[float] | np.ndarray,
        dq_radps: Sequence[float] | np.ndarray,
        kp: float | Sequence[float] | np.ndarray,
        kd: float | Sequence[float] | np.ndarray,
        tau_ff_nm: Sequence[float] | np.ndarray,
    ) -> MitSent:
        """0x151 MIT mode + six MIT frames. Returns what really went out (joint units) and what was clamped."""
        self._check_mit_allowed()
        q = _vec(q_rad, "q_rad")
        dq = _vec(dq_radps, "dq_radps")
        kpv = _vec(kp, "kp")
        kdv = _vec(kd, "kd")
        tau = _vec(tau_ff_nm, "tau_ff_nm")
        s = self.signs
        p_arm = s * (q - self.offsets_rad)
        v_arm = s * dq
        t_wire = s * tau / self._mit_scale
        reason = self._not_ready_reason()
        if reason:
            batch = pp.encode_mit_batch(p_arm, v_arm, kpv, kdv, t_wire, self.profile)
            sent_ok = False
        else:
            batch = self._send_mit_raw(p_arm, v_arm, kpv, kdv, t_wire)
            self._last_cmd_mode = "mit"
            sent_ok = True
        w = batch.sent
        return MitSent(
            sent=sent_ok,
            q_rad=s * w[0] + self.offsets_rad,
            dq_radps=s * w[1],
            kp=w[2].copy(),
            kd=w[3].copy(),
            tau_ff_nm=s * w[4] * self._mit_scale,
            clamped=batch.clamped,
            reason=reason,
        )

    def send_joint_position(self, q_rad: Sequence[float] | np.ndarray, speed_pct: int = 100) -> bool:
        """Position-velocity mode: 0x151 MOVE J at ``speed_pct`` + 0x155-0x157. False if not sent."""
        if self._not_ready_reason():
            return False
        q = _vec(q_rad, "q_rad")
        if not np.isfinite(q).all():
            raise ValueError("q_rad must be finite")
        self._last_cmd_mode = "joint"
        return self._send_joint_raw(self.signs * (q - self.offsets_rad), int(np.clip(speed_pct, 0, 100)))

    def send_gripper(self, stroke_m: float, effort_nm: float) -> bool:
        """0x159: stroke clamped to the gripper range, effort to 0..5 N·m. False if not sent."""
        if self._not_ready_reason():
            return False
        lo, hi = self.gripper_range_m
        cmd = pp.GripperCtrl(float(np.clip(stroke_m, lo, hi)), float(np.clip(effort_nm, 0.0, pp.GRIPPER_EFFORT_MAX_NM)))
        return self._ep.send(self.ids.gripper_ctrl, pp.encode_gripper_ctrl(cmd))

    def estop(self) -> None:
        """0x150 quick e-stop (sent three times); latched until :meth:`resume`."""
        with self._state_lock:
            self._estop_latched = True
            self.state = ArmState.ESTOPPED
        frame = pp.encode_motion_ctrl_1(pp.MotionCtrl1(pp.ESTOP_QUICK))
        sent = sum(self._ep.send(self.ids.motion_ctrl_1, frame) for _ in range(3))
        log.warning("PiPER %s: e-stop (%d/3 frames sent)", self.name, sent)

    def resume(self, timeout_s: float = 2.0) -> None:
        """0x150 resume (0x02), then re-enable and confirm; raises if the arm does not come back.

        WARNING: piper_sdk's ``ResetPiper()`` sends this same frame and documents that the arm *loses power
        immediately* (and clears its errors): every joint goes limp until it is re-enabled, so a follower held
        in the air falls. Support the arm (or put it in its rest pose) before calling this on a follower;
        a warning is logged when it is.
        """
        if self.role == "follower":
            log.warning(
                "PiPER %s: resume (0x150 0x02) cuts the arm's motor power at once (piper_sdk ResetPiper): the "
                "follower goes limp and drops until re-enabled; support it first",
                self.name,
            )
        if not self._ep.send(self.ids.motion_ctrl_1, pp.encode_motion_ctrl_1(pp.MotionCtrl1(pp.ESTOP_RESUME))):
            raise BusError(f"PiPER {self.name}: could not send resume (0x150): {', '.join(self._ep.faults)}")
        log.info("PiPER %s: resume sent; re-enabling", self.name)
        with self._state_lock:
            self._estop_latched = False
            self.state = ArmState.FAULTED
        deadline = time.monotonic() + timeout_s
        while not self._ready():
            if time.monotonic() > deadline:
                raise DeviceTimeoutError(
                    f"PiPER {self.name}: not ready {timeout_s:.1f} s after resume: "
                    f"{', '.join(self._faults) or self.state.value}"
                )
            time.sleep(0.005)
