"""Station side: the pedal's velocity map and its collision-aware resistance cue.

The pedal (axes x, y, yaw) commands the base twist through a clamp, a deadband
and a linear map (tab:app_control). The cue of main.tex §3 resists base
motion towards obstacles: the commanded direction d = atan2(v_y, v_x) is looked
up in the robot's clearance profile r(d), turned into a proximity weight w(r),
filtered per render tick, and rendered on the x/y axes only (never yaw):

* ``threshold`` (the appendix form, default): per axis, when the filtered cue
  passes eta the spring centre moves to p± = ±0.1 rad on the side opposite the
  motion, so pushing on towards the obstacle needs K^p * 0.1 = 2 N·m more.
* ``continuous`` (the main-text form): f_rep = k_phi |d phi(r(d))/dr| applied
  opposite to d and projected onto the x/y axes as feed-forward torque.

Operator authority (the guard). A shifted spring centre (or any cue torque)
moves where a released pedal comes to rest: with the centre at -0.1 rad the
released pedal would settle there and, through the velocity map, command motion
*away* from the obstacle, or oscillate about the threshold. So per axis the
velocity map has a zero band [lo, hi] around neutral that always contains the
pedal's effective rest point e = centre + tau_ff / K^p. The band expands at once
to cover e, and shrinks by following the pedal back towards neutral, so a pedal
returning from a released, shifted rest never commands motion. Past the band
edge come the deadband and a short ramp (one deadband width at most) up to the
*plain* map's value, and from there on the command is the plain map's: the
command stays continuous, and a foot pushing past the band (backing away from
the obstacle whose cue shifted the centre) drives at the same speed as with no
cue at all, at once. The guard costs only the band and that ramp, never speed
beyond them. An edge the cue no longer needs while the foot pushes past it
relaxes home at ``band_relax_radps``, so the band itself does not linger. While the command is zero (pedal at rest
in the band) the cue keeps the last commanded direction, so the cue does not
switch off and on as the pedal settles. The cue only ever resists: resistance
appears only when the commanded motion points towards an obstacle closer than
r_far, and stale or missing clearance returns the centre to neutral at once.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np

from ..config import setting
from ..messages import Twist2D

log = logging.getLogger(__name__)

PedalForm = Literal["threshold", "continuous"]
PotentialName = Literal["khatib", "weight"]

_AXES = 3
_TINY_MPS = 1e-9


@dataclass(frozen=True)
class PedalCueConfig:
    """tab:app_control's pedal/obstacle parameters (defaults are the paper's values)."""

    clamp_rad: tuple[float, float, float] = setting(
        (0.315, 0.315, 0.5),
        "Pedal position clamp q^p per axis (x, y, yaw) before the velocity map",
        min=0.01,
        unit="rad",
    )
    deadband_rad: tuple[float, float, float] = setting(
        (0.02, 0.02, 0.075), "Deadband per axis: smaller foot motion commands nothing", min=0.0, unit="rad"
    )
    v_max: tuple[float, float, float] = setting(
        (1.0, 1.0, 1.5708), "Velocity map limits at the clamp (m/s, m/s, rad/s)", min=0.0, unit="m/s, m/s, rad/s"
    )
    r_min_m: float = setting(0.40, "Proximity weight reaches w_max at this clearance", min=0.0, unit="m")
    r_far_m: float = setting(0.50, "Proximity weight is zero beyond this clearance", min=0.01, unit="m")
    w_max: float = setting(1.0, "Proximity weight scale w_max", min=0.0)
    delta_m: float = setting(0.01, "Smoothstep width delta of the weight's two corners", min=0.0, unit="m")
    alpha: float = setting(0.1, "Cue filter: w_f += alpha (w - w_f) per render tick", min=0.0, max=1.0)
    alpha_ref_hz: float = setting(
        20.0,
        "alpha is per tick at this rate (20 = the paper's pedal render rate, tab:app_timing) and is rescaled to the "
        "real tick interval, so the filter keeps the paper's time constant; 0 = apply alpha per tick as is",
        min=0.0,
        unit="Hz",
    )
    eta: tuple[float, float] = setting((0.1, 0.1), "Filtered cue per x/y axis above which the spring centre shifts")
    centre_offset_rad: tuple[float, float] = setting(
        (0.1, 0.1), "|p±| per x/y axis: the shifted spring centre is p± = ±this, opposite to the motion", unit="rad"
    )
    kp: tuple[float, float, float] = setting(
        (20.0, 20.0, 10.0),
        "Pedal MIT stiffness K^p (x, y: paper; yaw: not in the paper, 10 gives 5 N·m at the 0.5 rad clamp)",
        min=0.0,
        max=500.0,
        unit="N·m/rad",
    )
    kd: tuple[float, float, float] = setting(
        (2.0, 2.0, 1.0),
        "Pedal MIT damping K^d (x, y: paper; yaw: 1.0 keeps the paper's kd/kp = 0.1 s)",
        min=0.0,
        max=5.0,
        unit="N·m·s/rad",
    )
    form: PedalForm = setting("threshold", "threshold: spring-centre offset (appendix); continuous: f_rep torque")
    potential: PotentialName = setting(
        "khatib", "Continuous form's phi(r): khatib = 1/2 (1/r - 1/r_far)^2; weight = integral of w(r)"
    )
    k_phi_nm: float = setting(
        2.0,
        "Continuous form: f_rep at r = r_min (phi is scaled so |phi'(r_min)| = 1); 2 = the threshold form's K^p p",
        min=0.0,
        unit="N·m",
    )
    tau_cue_max_nm: float = setting(3.0, "Bound on the continuous cue torque (norm over x/y)", min=0.0, unit="N·m")
    band_relax_radps: float = setting(
        0.25,
        "Guard band edge left behind by a cleared cue relaxes home at this rate while the foot pushes past it",
        min=0.0,
        unit="rad/s",
    )

    def validate(self) -> None:
        if not self.r_min_m < self.r_far_m:
            raise ValueError(f"r_min_m ({self.r_min_m}) must be below r_far_m ({self.r_far_m})")
        for i in range(_AXES):
            if not self.deadband_rad[i] * 3 < self.clamp_rad[i]:
                raise ValueError(f"deadband_rad[{i}] must be well below clamp_rad[{i}]")
        for i in range(2):
            if self.kp[i] <= 0.0:
                raise ValueError(f"kp[{i}] must be > 0: the x/y springs render the cue")
            if not 0.0 <= self.centre_offset_rad[i] < self.clamp_rad[i] - 2 * self.deadband_rad[i]:
                raise ValueError(f"centre_offset_rad[{i}] must leave room for the velocity map before the clamp")


# --------------------------------------------------------------------------- velocity map


def _map_axis(q: float, lo: float, hi: float, clamp: float, db: float, vmax: float) -> float:
    """One axis of the guarded map: zero band [lo, hi], then the plain map after a short ramp.

    Past the band edge there is the deadband, then a ramp of at most one
    deadband width (never wider than the band itself) over which the command
    rises from zero to the *plain* map's value: beyond it the command is exactly
    :func:`pedal_to_twist`'s, so backing away from an obstacle runs at full
    speed at once. With an empty band this is the plain map.
    """
    if q > hi:
        a, edge, sign = q, hi, 1.0
    elif q < lo:
        a, edge, sign = -q, -lo, -1.0
    else:
        return 0.0
    past = a - edge
    if past <= db or a <= db:
        return 0.0
    plain = vmax * min(1.0, (a - db) / (clamp - db))
    ramp = min(db, edge)
    gate = 1.0 if ramp <= 0.0 else min(1.0, (past - db) / ramp)
    return sign * plain * gate


def base_twist_with_cue(
    q_rad: np.ndarray, band_lo_rad: np.ndarray, band_hi_rad: np.ndarray, cfg: PedalCueConfig
) -> Twist2D:
    """The pedal's base twist u_pedal with the cue guard: displacement inside [lo, hi] commands nothing.

    This is the one mapping the station uses; :func:`pedal_to_twist` is its
    special case with an empty band. ``q_rad`` is clamped first.
    """
    v = [0.0, 0.0, 0.0]
    for i in range(_AXES):
        c = cfg.clamp_rad[i]
        q = min(c, max(-c, float(q_rad[i])))
        v[i] = _map_axis(q, float(band_lo_rad[i]), float(band_hi_rad[i]), c, cfg.deadband_rad[i], cfg.v_max[i])
    return Twist2D(vx_mps=v[0], vy_mps=v[1], wz_radps=v[2])


_ZERO3 = np.zeros(_AXES)


def pedal_to_twist(q_rad: np.ndarray, cfg: PedalCueConfig) -> Twist2D:
    """Clamp, deadband, linear map: pedal angles (x, y, yaw) to (v_x, v_y, w_z)."""
    return base_twist_with_cue(q_rad, _ZERO3, _ZERO3, cfg)


def twist_to_pedal(twist: Twist2D, cfg: PedalCueConfig) -> np.ndarray:
    """The pedal angles that command ``twist`` (no cue), for scripted operators; saturates at v_max."""
    out = np.zeros(_AXES)
    for i, v in enumerate((twist.vx_mps, twist.vy_mps, twist.wz_radps)):
        vmax = cfg.v_max[i]
        if v == 0.0 or vmax <= 0.0:
            continue
        frac = min(1.0, abs(v) / vmax)
        db = cfg.deadband_rad[i]
        out[i] = math.copysign(db + frac * (cfg.clamp_rad[i] - db), v)
    return out


def foot_target(twist: Twist2D, cfg: PedalCueConfig, foot_stiffness_nm_per_rad: float) -> np.ndarray:
    """Where a foot of this stiffness aims so that the pedal, against its centring spring, commands ``twist``
    (no cue): scripted and simulated operators."""
    k_f = foot_stiffness_nm_per_rad
    out: np.ndarray = twist_to_pedal(twist, cfg) * (k_f + np.asarray(cfg.kp, dtype=np.float64)) / k_f
    return out


# --------------------------------------------------------------------------- proximity weight and potentials


def _smooth_relu(x: float, width: float) -> float:
    """max(0, x) convolved with a box of ``width``: exact outside ±width/2, quadratic inside."""
    if width <= 0.0:
        return max(0.0, x)
    h = 0.5 * width
    if x <= -h:
        return 0.0
    if x >= h:
        return x
    return (x + h) * (x + h) / (2.0 * width)


def proximity_weight(r_m: float, cfg: PedalCueConfig) -> float:
    """w(r): 0 beyond r_far, rising linearly to w_max at r_min, both corners smoothed over delta.

    The paper gives only r_min, r_far, w_max and a "smoothstep width" delta, so
    the formula is derived: the clipped ramp ``w_max clip((r_far - r) / (r_far -
    r_min), 0, 1)`` convolved with a box of width delta, i.e.

        w(r) = w_max / (r_far - r_min) * [h(r_far - r) - h(r_min - r)],
        h(x) = 0 (x <= -delta/2), (x + delta/2)^2 / (2 delta) (|x| < delta/2), x (x >= delta/2).

    Its slope dw/dr is then the band [r_min, r_far] with its step edges smoothed
    linearly over delta (a "smoothstep" of width delta at each end), so w is C1:
    exactly 0 for r >= r_far + delta/2, exactly w_max for r <= r_min - delta/2,
    w_max/2 at the midpoint, and 1/8 * delta/(r_far - r_min) * w_max short of
    the ramp at each corner (0.0125 at r_far, 0.9875 at r_min with the defaults).
    """
    return cfg.w_max * proximity_ramp(r_m, cfg)


def proximity_ramp(r_m: float, cfg: PedalCueConfig) -> float:
    """w(r) / w_max in [0, 1]: 0 beyond r_far, 1 at r_min (the shape of :func:`proximity_weight`)."""
    span = cfg.r_far_m - cfg.r_min_m
    w = (_smooth_relu(cfg.r_far_m - r_m, cfg.delta_m) - _smooth_relu(cfg.r_min_m - r_m, cfg.delta_m)) / span
    return min(1.0, max(0.0, w))


def _khatib_slope(r_m: float, cfg: PedalCueConfig) -> float:
    """|phi'(r)| of phi = 1/2 (1/r - 1/r_far)^2 (zero beyond r_far), floored at 1 cm."""
    r = max(r_m, 0.01)
    if r >= cfg.r_far_m:
        return 0.0
    return (1.0 / r - 1.0 / cfg.r_far_m) / (r * r)


def _weight_slope(r_m: float, cfg: PedalCueConfig) -> float:
    """|phi'(r)| = w(r): phi is the integral of the proximity weight."""
    return proximity_weight(r_m, cfg)


POTENTIALS: dict[str, Callable[[float, PedalCueConfig], float]] = {
    "khatib": _khatib_slope,
    "weight": _weight_slope,
}


def repulsive_force_nm(r_m: float, cfg: PedalCueConfig) -> float:
    """f_rep = k_phi |d phi/dr| at r, with phi scaled so that |phi'(r_min)| = 1."""
    try:
        slope = POTENTIALS[cfg.potential]
    except KeyError:
        raise ValueError(f"unknown potential {cfg.potential!r}; known: {', '.join(POTENTIALS)}") from None
    ref = slope(cfg.r_min_m, cfg)
    if ref <= 0.0:
        return 0.0
    return cfg.k_phi_nm * slope(r_m, cfg) / ref


def clearance_along(profile_m: np.ndarray, direction_rad: float) -> float:
    """r(d) at any direction: linear interpolation between bin centres, wrapping around ±pi."""
    n = int(profile_m.shape[0])
    u = (direction_rad + math.pi) * n / (2.0 * math.pi) - 0.5
    f = math.floor(u)
    frac = u - f
    i0 = int(f) % n
    i1 = (i0 + 1) % n
    return float((1.0 - frac) * profile_m[i0] + frac * profile_m[i1])


# --------------------------------------------------------------------------- the cue


@dataclass(frozen=True)
class PedalCueOutput:
    """One render tick of the pedal cue; arrays are per axis (x, y, yaw).

    ``twist`` is u_pedal (the guarded map); ``spring_centre_rad``, ``kp``, ``kd``
    and ``tau_ff_nm`` are the pedal motors' MIT fields. ``resistance_nm`` is the
    torque the obstacle cue adds at the current pedal position relative to the
    neutral spring (K^p * centre + cue feed-forward); ``spring_torque_nm`` the
    whole expected MIT torque there without damping. ``direction_rad`` and
    ``clearance_m`` are None when there is no direction to judge (never
    commanded, or the cue is stale/off).
    """

    twist: Twist2D
    enabled: bool
    stale: bool
    form: str
    direction_rad: float | None
    direction_held: bool
    clearance_m: float | None
    weight_raw: float
    weight_filtered: float
    pedal_q_rad: np.ndarray
    spring_centre_rad: np.ndarray
    kp: np.ndarray
    kd: np.ndarray
    tau_ff_nm: np.ndarray
    resistance_nm: np.ndarray
    guidance_nm: np.ndarray
    spring_torque_nm: np.ndarray
    band_lo_rad: np.ndarray
    band_hi_rad: np.ndarray


class PedalCue:
    """State of the pedal cue: filtered cue, spring centre, guard band, held direction.

    Call :meth:`step` once per pedal render tick from one thread.
    """

    def __init__(self, cfg: PedalCueConfig | None = None) -> None:
        self.cfg = cfg or PedalCueConfig()
        self.cfg.validate()
        self._kp = np.asarray(self.cfg.kp, dtype=np.float64)
        self._kd = np.asarray(self.cfg.kd, dtype=np.float64)
        lim = [self.cfg.clamp_rad[i] - 2.0 * self.cfg.deadband_rad[i] for i in range(_AXES)]
        self._band_limit = np.asarray(lim)
        self.reset()

    def reset(self) -> None:
        """Neutral: no cue, no held direction, empty guard band."""
        self._w_f = np.zeros(2)  # filtered proximity weight along the motion, per x/y axis (signed)
        self._tau_f = np.zeros(2)  # continuous form: filtered f_rep along the motion (signed)
        self._centre = np.zeros(_AXES)
        self._tau_cue = np.zeros(_AXES)
        self._rest = np.zeros(_AXES)  # effective rest point e = centre + tau_ff / kp
        self._lo = np.zeros(_AXES)
        self._hi = np.zeros(_AXES)
        self._dir: float | None = None
        self._last_now_s: float | None = None
        self._shifted = [False, False]

    def _alpha(self, now_s: float) -> float:
        a = self.cfg.alpha
        last, self._last_now_s = self._last_now_s, now_s
        if self.cfg.alpha_ref_hz <= 0.0 or last is None:
            return a
        dt = max(0.0, now_s - last)
        return float(1.0 - (1.0 - a) ** (dt * self.cfg.alpha_ref_hz))

    def step(
        self,
        pedal_q_rad: np.ndarray,
        clearance: np.ndarray | None,
        now_s: float,
        *,
        guidance_nm: np.ndarray | None = None,
        enabled: bool = True,
    ) -> PedalCueOutput:
        """Advance one render tick.

        ``clearance`` is the latest fresh clearance profile (bins as in
        ClearanceProfile), or None when it is stale or the channel is off: the
        centre then returns to neutral at once. ``guidance_nm`` (x, y, yaw) is
        the reachability guidance torque to add to the feed-forward; it moves
        the rest point too, so the guard covers it as well.
        """
        cfg = self.cfg
        q = np.clip(np.asarray(pedal_q_rad, dtype=np.float64), -np.asarray(cfg.clamp_rad), np.asarray(cfg.clamp_rad))
        # Guard band: keep covering the rest point, shrink only by following the pedal home.
        rest_lo = np.minimum(self._rest, 0.0)
        rest_hi = np.maximum(self._rest, 0.0)
        lo = np.minimum(rest_lo, np.maximum(self._lo, np.minimum(q, 0.0)))
        hi = np.maximum(rest_hi, np.minimum(self._hi, np.maximum(q, 0.0)))
        dt = 0.0 if self._last_now_s is None else max(0.0, now_s - self._last_now_s)
        step = cfg.band_relax_radps * dt
        # The foot pushes past an edge that is no longer needed: let the map relax back, continuously.
        lo = np.where((q < lo) & (lo < rest_lo), np.minimum(rest_lo, lo + step), lo)
        hi = np.where((q > hi) & (hi > rest_hi), np.maximum(rest_hi, hi - step), hi)
        self._lo, self._hi = lo, hi
        twist = base_twist_with_cue(q, lo, hi, cfg)
        alpha = self._alpha(now_s)

        active = enabled and clearance is not None
        held = False
        r: float | None = None
        w_raw = 0.0
        if not active:
            self._w_f[:] = 0.0
            self._tau_f[:] = 0.0
            self._dir = None
        else:
            assert clearance is not None
            vx, vy = twist.vx_mps, twist.vy_mps
            if vx * vx + vy * vy > _TINY_MPS * _TINY_MPS:
                self._dir = math.atan2(vy, vx)
            else:
                held = self._dir is not None
            ux = uy = 0.0
            f_rep = 0.0
            if self._dir is not None:
                r = clearance_along(clearance, self._dir)
                w_raw = proximity_weight(r, cfg)
                ux, uy = math.cos(self._dir), math.sin(self._dir)
                if cfg.form == "continuous":
                    f_rep = min(repulsive_force_nm(r, cfg), cfg.tau_cue_max_nm)
            self._w_f[0] += alpha * (w_raw * ux - self._w_f[0])
            self._w_f[1] += alpha * (w_raw * uy - self._w_f[1])
            self._tau_f[0] += alpha * (f_rep * ux - self._tau_f[0])
            self._tau_f[1] += alpha * (f_rep * uy - self._tau_f[1])

        self._centre[:] = 0.0
        self._tau_cue[:] = 0.0
        if cfg.form == "threshold":
            for i in range(2):
                on = abs(self._w_f[i]) > cfg.eta[i]
                if on:
                    self._centre[i] = -math.copysign(cfg.centre_offset_rad[i], self._w_f[i])
                if on != self._shifted[i]:
                    self._shifted[i] = on
                    log.debug("pedal axis %s spring centre %.3f rad", "xy"[i], self._centre[i])
        else:
            tau = -self._tau_f
            norm = math.hypot(tau[0], tau[1])
            if norm > cfg.tau_cue_max_nm:
                tau = tau * (cfg.tau_cue_max_nm / norm)
            self._tau_cue[:2] = tau

        guide = np.zeros(_AXES)
        if guidance_nm is not None:
            guide[:2] = np.asarray(guidance_nm, dtype=np.float64)[:2]
        tau_ff = self._tau_cue + guide
        # Where a released pedal comes to rest; the band covers it from the next tick on.
        rest = self._centre.copy()
        rest[:2] += tau_ff[:2] / self._kp[:2]
        np.clip(rest, -self._band_limit, self._band_limit, out=rest)
        self._rest = rest
        self._lo = np.minimum(self._lo, np.minimum(rest, 0.0))
        self._hi = np.maximum(self._hi, np.maximum(rest, 0.0))

        resistance = self._kp * self._centre + self._tau_cue
        return PedalCueOutput(
            twist=twist,
            enabled=enabled,
            stale=enabled and clearance is None,
            form=cfg.form,
            direction_rad=self._dir,
            direction_held=held,
            clearance_m=r,
            weight_raw=w_raw,
            weight_filtered=math.hypot(self._w_f[0], self._w_f[1]),
            pedal_q_rad=q,
            spring_centre_rad=self._centre.copy(),
            kp=self._kp.copy(),
            kd=self._kd.copy(),
            tau_ff_nm=tau_ff,
            resistance_nm=resistance,
            guidance_nm=guide,
            spring_torque_nm=self._kp * (self._centre - q) + tau_ff,
            band_lo_rad=self._lo.copy(),
            band_hi_rad=self._hi.copy(),
        )
