"""Clamps, rate limits and the start-up ramp between a received command and the backend.

Pure logic with explicit time, so tests drive it directly. Nothing is clamped
silently: every clamp is counted by reason and the joints clamped by the
latest command are reported in the robot state.

* Joint positions are clamped to the description's limits minus a margin.
* Joint targets move no faster than the joint velocity limits (a jump guard:
  a glitching leader cannot fling the follower). The step is the robot's own
  elapsed time since the previous target times the limit, with no floor: a
  burst of N commands inside one millisecond moves the target by one
  millisecond's worth, not N, whatever the command rate.
* On engaging TELEOP the follower ramps from its measured pose to the
  leader's at ``start_ramp_speed_radps``; it refuses to engage at all when
  the two differ by more than ``start_max_deviation_rad`` (as GELLO does).
* The base twist is clamped to speed limits and slewed to acceleration limits, both
  on the planar norm of (v_x, v_y) (a diagonal command is no faster than a
  straight one), and on the yaw rate separately.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from tripilot.shared.config import setting
from tripilot.shared.errors import SafetyError
from tripilot.shared.messages import Twist2D

from .backend import RobotSpec


@dataclass(frozen=True)
class SafetyConfig:
    """Limits the robot service enforces on every command."""

    joint_margin_rad: float = setting(0.01, "Keep joint targets this far inside the joint limits", min=0.0, unit="rad")
    clamp_report_tolerance_rad: float = setting(
        0.02,
        "Count a joint-position clamp only when it moves the target by more than this: a leader resting on its "
        "mechanical stop (the PiPER's home pose has J2 and J3 on their limits) reads a few mrad past it, and is "
        "still held at the margin, but is not an event",
        min=0.0,
        unit="rad",
    )
    joint_velocity_scale: float = setting(
        1.0, "Fraction of each joint's velocity limit a target may move at", min=0.05, max=1.0
    )
    base_v_max_mps: float = setting(
        1.0, "Base planar speed limit, on the norm of (v_x, v_y) (<= the base's own)", min=0.0, unit="m/s"
    )
    base_w_max_radps: float = setting(1.5708, "Base yaw-rate limit (<= the base's own)", min=0.0, unit="rad/s")
    base_a_max_mps2: float = setting(
        1.5, "Base planar acceleration limit, on the norm of (a_x, a_y)", min=0.05, unit="m/s^2"
    )
    base_alpha_max_radps2: float = setting(4.0, "Base yaw acceleration limit", min=0.05, unit="rad/s^2")
    start_max_deviation_rad: float = setting(
        0.8, "Refuse to engage when leader and follower differ by more than this on any joint", min=0.01, unit="rad"
    )
    start_ramp_speed_radps: float = setting(
        0.6, "Joint speed of the start-up ramp to the leader's pose", min=0.05, unit="rad/s"
    )
    start_converged_rad: float = setting(
        0.02, "The ramp ends when every joint is this close to its target", min=0.001, unit="rad"
    )


@dataclass
class ClampTally:
    joint_position: int = 0
    joint_velocity: int = 0
    gripper: int = 0
    base_velocity: int = 0
    base_acceleration: int = 0
    start_ramp: int = 0


@dataclass
class CommandFilter:
    """State between commands: the last safe targets and whether a start ramp is running."""

    spec: RobotSpec
    cfg: SafetyConfig
    tally: ClampTally = field(default_factory=ClampTally)
    q_prev: np.ndarray | None = None
    t_prev_s: float | None = None
    ramping: bool = False
    base_prev: np.ndarray = field(default_factory=lambda: np.zeros(3))
    t_base_prev_s: float | None = None
    clamped_now: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        m = self.cfg.joint_margin_rad
        self._q_lo = self.spec.arm_q_min_rad + m
        self._q_hi = self.spec.arm_q_max_rad - m
        self._dq_max = self.spec.arm_dq_max_radps * self.cfg.joint_velocity_scale
        self._names = np.array(self.spec.arm_joint_names)
        s = self.spec
        # (planar norm limit, yaw limit): the first applies to |(v_x, v_y)|, the second to |omega|.
        self._v_max = (
            min(self.cfg.base_v_max_mps, s.base_v_max_mps),
            min(self.cfg.base_w_max_radps, s.base_w_max_radps),
        )
        self._a_max = (
            min(self.cfg.base_a_max_mps2, s.base_a_max_mps2),
            min(self.cfg.base_alpha_max_radps2, s.base_alpha_max_radps2),
        )
        self._v_max_f = tuple(float(x) for x in self._v_max)
        self._a_max_f = tuple(float(x) for x in self._a_max)

    # -- arms --------------------------------------------------------------------

    def hold(self, q_meas: np.ndarray, now_s: float) -> np.ndarray:
        """Hold the measured pose: it becomes the reference for the next command."""
        self.q_prev = np.clip(np.asarray(q_meas, dtype=np.float64), self._q_lo, self._q_hi)
        self.t_prev_s = now_s
        self.ramping = False
        return self.q_prev.copy()

    def check_engage(self, q_cmd: np.ndarray, q_meas: np.ndarray) -> None:
        """Raise SafetyError naming the worst joint if leader and follower are too far apart."""
        dev = np.abs(np.asarray(q_cmd) - np.asarray(q_meas))
        worst = int(np.argmax(dev))
        if dev[worst] > self.cfg.start_max_deviation_rad:
            raise SafetyError(
                f"leader and follower differ by {dev[worst]:.2f} rad on {self._names[worst]} "
                f"(limit {self.cfg.start_max_deviation_rad:.2f} rad): move the leader arm close to the follower's pose "
                "and engage again"
            )

    def begin_ramp(self, q_meas: np.ndarray, now_s: float) -> None:
        self.hold(q_meas, now_s)
        self.ramping = True

    def arm(self, q_cmd: np.ndarray, now_s: float) -> np.ndarray:
        """Clamp one arm command (12 joints) against limits, velocity and the start ramp."""
        q = np.asarray(q_cmd, dtype=np.float64)
        clamped = np.zeros(q.shape, dtype=bool)
        q_lim = _clip(q, self._q_lo, self._q_hi)
        pos_clamped = np.abs(q_lim - q) > self.cfg.clamp_report_tolerance_rad
        if pos_clamped.any():
            self.tally.joint_position += 1
            clamped |= pos_clamped
        if self.q_prev is None or self.t_prev_s is None:
            self.q_prev, self.t_prev_s = q_lim.copy(), now_s
            self.clamped_now = tuple(str(n) for n in self._names[clamped])
            return q_lim
        # The robot's own elapsed time, no floor: commands arriving together share one time budget.
        dt = min(max(now_s - self.t_prev_s, 0.0), 0.05)
        if self.ramping:
            step = np.full(q.shape, self.cfg.start_ramp_speed_radps * dt)
        else:
            step = self._dq_max * dt
        delta = _clip(q_lim - self.q_prev, -step, step)
        out = self.q_prev + delta
        vel_clamped = np.abs(out - q_lim) > 1e-12
        if self.ramping:
            if vel_clamped.any():
                self.tally.start_ramp += 1
            if np.max(np.abs(out - q_lim)) <= self.cfg.start_converged_rad:
                self.ramping = False
        elif vel_clamped.any():
            self.tally.joint_velocity += 1
            clamped |= vel_clamped
        self.q_prev, self.t_prev_s = out, now_s
        self.clamped_now = tuple(str(n) for n in self._names[clamped])
        result: np.ndarray = out
        return result

    def gripper(self, g_cmd: np.ndarray) -> np.ndarray:
        g = np.asarray(g_cmd, dtype=np.float64)
        out = np.clip(g, self.spec.gripper_min_m, self.spec.gripper_max_m)
        if (out != g).any():
            self.tally.gripper += 1
        return out

    # -- base --------------------------------------------------------------------

    def base(self, target: Twist2D | None, now_s: float) -> Twist2D:
        """Slew the applied twist toward ``target`` (None = stop at once, no slew)."""
        if target is None:
            self.base_prev = np.zeros(3)
            self.t_base_prev_s = now_s
            return Twist2D()
        # Three numbers: plain floats, not numpy (each np.clip costs microseconds on the command path).
        v = (target.vx_mps, target.vy_mps, target.wz_radps)
        v_lim = _limit_planar(v, *self._v_max_f)
        if v_lim != v:
            self.tally.base_velocity += 1
        dt = 0.0 if self.t_base_prev_s is None else min(max(now_s - self.t_base_prev_s, 0.0), 0.05)
        prev = (float(self.base_prev[0]), float(self.base_prev[1]), float(self.base_prev[2]))
        change = (v_lim[0] - prev[0], v_lim[1] - prev[1], v_lim[2] - prev[2])
        step = _limit_planar(change, self._a_max_f[0] * dt, self._a_max_f[1] * dt)
        out = (prev[0] + step[0], prev[1] + step[1], prev[2] + step[2])
        if max(abs(o - t) for o, t in zip(out, v_lim, strict=True)) > 1e-9:
            self.tally.base_acceleration += 1
        self.base_prev, self.t_base_prev_s = np.array(out), now_s
        return Twist2D(vx_mps=out[0], vy_mps=out[1], wz_radps=out[2])


def _limit_planar(v: tuple[float, float, float], planar_max: float, yaw_max: float) -> tuple[float, float, float]:
    """Scale (v_x, v_y) down to ``planar_max`` in norm (direction kept), clip the yaw part to ``yaw_max``."""
    vx, vy, wz = v
    norm = math.hypot(vx, vy)
    if norm > planar_max:
        vx, vy = vx * planar_max / norm, vy * planar_max / norm
    return (vx, vy, min(max(wz, -yaw_max), yaw_max))


def _clip(x: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """np.clip for finite arrays, without its Python-level dispatch (a few microseconds a call)."""
    out: np.ndarray = np.minimum(np.maximum(x, lo), hi)
    return out
