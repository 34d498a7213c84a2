"""Station side: reachability guidance, eq. (2) of the paper, for both arms.

    v_guide = alpha x/|x| + (1 - alpha) grad m-hat / |grad m-hat|

x is the TCP position of a leader arm (the follower's target, local at the
station) in that arm's base frame, m-hat the manipulability field
(:mod:`.field`). Guidance is active for an arm only when it is stretched
(|x| > r_stretch = 0.6 m) and m-hat < m_min = 0.175. The horizontal part of
v_guide, in the robot base frame, is rendered two ways: as a pedal guidance
torque on the x/y axes (bounded), and as an additive base-intent velocity
v_intent (bounded by v_max = 0.05 m/s) that :func:`fuse_base_intent` adds to the
pedal's command, u_b = u_pedal + v_intent.

Our addition: before it is fused, v_intent is scaled by the free space along
its own direction, with the pedal cue's r(d) and proximity ramp
(:func:`gate_intent_by_clearance`), so the intent never drives the base into
an obstacle the pedal would resist.

Weights. tab:app_control gives "w_e, w_g = 1.0, 0.2: radial and gradient terms
in d_i": d = w_e x/|x| + w_g g/|g|, which is eq. (2) scaled by w_e + w_g, so
alpha = w_e / (w_e + w_g) = 0.833.

Sign of the gradient term. v_guide drives the *base*. Moving the base by b
(robot frame, arms upright) moves the TCP relative to the arm base by -b while
the hand holds its target, so the gradient of m-hat with respect to a base
displacement is -grad_x m-hat. With that reading (``gradient_term =
"base_displacement"``, the default) both terms agree where guidance acts: at a
stretched, low-dexterity pose x/|x| points out towards the hand and -grad_x m-hat
points the same way (m falls off towards the edge of reach), so the base is
drawn towards the target. ``"literal"`` uses +grad_x m-hat as printed, which at
such poses opposes the radial term (the base would be told to move towards
better TCP positions, not towards the hand).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np

from ..config import setting
from ..description.robot import T_base_armbase
from ..messages import Twist2D
from .field import ManipulabilityField
from .pedal import PedalCueConfig, clearance_along, proximity_ramp

log = logging.getLogger(__name__)

GradientTerm = Literal["base_displacement", "literal"]
SIDES = ("left", "right")


class KinematicModel(Protocol):
    """What guidance needs of :class:`tripilot.shared.dynamics.ArmModel`."""

    def fk(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...

    def manipulability(self, q: np.ndarray, kind: str = "translational") -> float: ...


@dataclass(frozen=True)
class GuidanceConfig:
    """tab:app_control's reachability parameters (defaults are the paper's values) and the rendering."""

    m_min: float = setting(0.175, "Guidance acts when m-hat is below this", min=0.0, max=1.0)
    r_stretch_m: float = setting(0.6, "...and the TCP is farther than this from its arm base", min=0.0, unit="m")
    v_max_mps: float = setting(0.05, "Bound on the additive base-intent velocity v_intent", min=0.0, unit="m/s")
    w_e: float = setting(1.0, "Weight of the radial term x/|x| (alpha = w_e / (w_e + w_g))", min=0.0)
    w_g: float = setting(0.2, "Weight of the gradient term", min=0.0)
    gradient_term: GradientTerm = setting(
        "base_displacement", "base_displacement: gradient w.r.t. a base move (-grad_x m); literal: +grad_x m"
    )
    pedal_gain_nm: float = setting(
        1.0, "Pedal guidance torque per unit of horizontal v_guide (x/y axes)", min=0.0, unit="N·m"
    )
    pedal_tau_max_nm: float = setting(1.0, "Bound on the pedal guidance torque (norm over x/y)", min=0.0, unit="N·m")
    field_path: str = setting("", "Manipulability field artifact (.npz); empty: the one shipped with TriPilot-FF")

    def validate(self) -> None:
        if self.w_e + self.w_g <= 0.0:
            raise ValueError("w_e + w_g must be > 0")

    @property
    def alpha(self) -> float:
        return self.w_e / (self.w_e + self.w_g)


def guide_direction(x_m: np.ndarray, grad: np.ndarray, alpha: float, gradient_term: GradientTerm) -> np.ndarray:
    """Eq. (2) in the arm base frame: alpha x/|x| + (1 - alpha) (+-grad)/|grad| (a unit term is 0 if undefined)."""
    nx = float(np.linalg.norm(x_m))
    ng = float(np.linalg.norm(grad))
    radial = x_m / nx if nx > 1e-9 else np.zeros(3)
    sign = -1.0 if gradient_term == "base_displacement" else 1.0
    grad_term = sign * grad / ng if ng > 1e-12 else np.zeros(3)
    out: np.ndarray = alpha * radial + (1.0 - alpha) * grad_term
    return out


def gate_intent_by_clearance(
    v_intent: Twist2D, clearance_m: np.ndarray | None, pedal_cfg: PedalCueConfig
) -> tuple[Twist2D, float]:
    """Scale the base intent by the free space along its own direction; (gated intent, scale in [0, 1]).

    Our addition (the paper adds v_intent to u_pedal unchecked): an arm stretched over a table would otherwise
    creep the base into the table. The scale is 1 - w(r(d)) / w_max with d the intent's own direction and the
    pedal cue's r(d) lookup and proximity ramp (:mod:`.pedal`): full intent beyond r_far, none at r_min or closer.
    Without a fresh clearance profile (``None``) the intent is withheld altogether: no obstacle data, no creep.
    """
    vx, vy = v_intent.vx_mps, v_intent.vy_mps
    if vx == 0.0 and vy == 0.0:
        return v_intent, 1.0
    if clearance_m is None:
        return Twist2D(wz_radps=v_intent.wz_radps), 0.0
    r = clearance_along(np.asarray(clearance_m), math.atan2(vy, vx))
    k = 1.0 - proximity_ramp(r, pedal_cfg)
    return Twist2D(vx_mps=k * vx, vy_mps=k * vy, wz_radps=v_intent.wz_radps), k


def fuse_base_intent(u_pedal: Twist2D, v_intent: Twist2D) -> Twist2D:
    """u_b = u_pedal + v_intent (tab:channels, "additive base-intent velocity"); gate v_intent first.

    The station passes the intent through :func:`gate_intent_by_clearance` before fusing it.
    """
    return Twist2D(
        vx_mps=u_pedal.vx_mps + v_intent.vx_mps,
        vy_mps=u_pedal.vy_mps + v_intent.vy_mps,
        wz_radps=u_pedal.wz_radps + v_intent.wz_radps,
    )


@dataclass(frozen=True)
class GuidanceOutput:
    """One guidance tick; rows are (left, right). Vectors in the robot base frame unless named _arm_.

    ``v_guide`` is eq. (2) per arm whether or not it is active; only active arms
    contribute to ``base_twist_intent`` and ``pedal_guidance_nm``.
    ``manipulability`` is each configuration's own w(q), ``manipulability_normalised``
    the same on the field's scale (comparable with ``m_hat`` and m_min).
    """

    arms: tuple[str, ...]
    manipulability: np.ndarray
    manipulability_normalised: np.ndarray
    m_hat: np.ndarray
    m_hat_grad_arm: np.ndarray
    ee_pos_arm_m: np.ndarray
    ee_pos_m: np.ndarray
    stretched: np.ndarray
    active: np.ndarray
    stale: np.ndarray
    v_guide: np.ndarray
    base_twist_intent: Twist2D
    pedal_guidance_nm: np.ndarray
    enabled: bool


class Guidance:
    """Eq. (2) for both leader arms. Not thread-safe (it owns an ArmModel): one instance, one thread."""

    def __init__(
        self,
        model: KinematicModel,
        field: ManipulabilityField | None = None,
        cfg: GuidanceConfig | None = None,
        sides: tuple[str, ...] = SIDES,
    ) -> None:
        self.cfg = cfg or GuidanceConfig()
        self.cfg.validate()
        self.model = model
        self.field = field or ManipulabilityField.load(self.cfg.field_path or None)
        self.sides = tuple(sides)
        self._T = [T_base_armbase(s) for s in self.sides]
        self._active = [False] * len(self.sides)

    def step(
        self, q_lead_left: np.ndarray | None, q_lead_right: np.ndarray | None, now_s: float, *, enabled: bool = True
    ) -> GuidanceOutput:
        """Evaluate both arms; an arm whose joint state is None (stale) contributes nothing."""
        cfg = self.cfg
        n = len(self.sides)
        qs = (q_lead_left, q_lead_right)
        w = np.zeros(n)
        m_hat = np.zeros(n)
        grads = np.zeros((n, 3))
        x_arm = np.zeros((n, 3))
        x_base = np.zeros((n, 3))
        stretched = np.zeros(n, dtype=bool)
        active = np.zeros(n, dtype=bool)
        stale = np.zeros(n, dtype=bool)
        v_guide = np.zeros((n, 3))
        horizontal = np.zeros(2)
        for i in range(n):
            q = qs[i]
            if q is None:
                stale[i] = True
                self._log_active(i, False)
                continue
            x, _ = self.model.fk(np.asarray(q, dtype=np.float64))
            w[i] = self.model.manipulability(np.asarray(q, dtype=np.float64), "translational")
            m_hat[i], grads[i] = self.field.value_and_grad(x)
            T = self._T[i]
            x_arm[i] = x
            x_base[i] = T[:3, :3] @ x + T[:3, 3]
            stretched[i] = float(np.linalg.norm(x)) > cfg.r_stretch_m
            active[i] = bool(enabled and stretched[i] and m_hat[i] < cfg.m_min)
            v_guide[i] = T[:3, :3] @ guide_direction(x, grads[i], cfg.alpha, cfg.gradient_term)
            if active[i]:
                horizontal += v_guide[i, :2]
            self._log_active(i, bool(active[i]))
        norm = math.hypot(horizontal[0], horizontal[1])
        if norm > 1.0:
            horizontal /= norm
        v_intent = cfg.v_max_mps * horizontal
        tau = cfg.pedal_gain_nm * horizontal
        tau_norm = math.hypot(tau[0], tau[1])
        if tau_norm > cfg.pedal_tau_max_nm:
            tau *= cfg.pedal_tau_max_nm / tau_norm
        return GuidanceOutput(
            arms=self.sides,
            manipulability=w,
            manipulability_normalised=np.array([self.field.normalise_w(float(v)) for v in w]),
            m_hat=m_hat,
            m_hat_grad_arm=grads,
            ee_pos_arm_m=x_arm,
            ee_pos_m=x_base,
            stretched=stretched,
            active=active,
            stale=stale,
            v_guide=v_guide,
            base_twist_intent=Twist2D(vx_mps=float(v_intent[0]), vy_mps=float(v_intent[1])),
            pedal_guidance_nm=np.array([tau[0], tau[1], 0.0]),
            enabled=enabled,
        )

    def _log_active(self, i: int, on: bool) -> None:
        if on != self._active[i]:
            self._active[i] = on
            log.debug("reachability guidance %s for the %s arm", "on" if on else "off", self.sides[i])
