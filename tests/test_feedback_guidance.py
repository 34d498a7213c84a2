"""Reachability guidance, eq. (2): the direction, the activation gate, frames, bounds and base-intent fusion."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tripilot.shared.description import PIPER, T_base_armbase
from tripilot.shared.dynamics import ArmModel
from tripilot.shared.feedback.field import ManipulabilityField
from tripilot.shared.feedback.guidance import (
    Guidance,
    GuidanceConfig,
    fuse_base_intent,
    gate_intent_by_clearance,
    guide_direction,
)
from tripilot.shared.feedback.pedal import PedalCueConfig, proximity_weight
from tripilot.shared.messages import Twist2D

#: The arm laid out straight forward at shoulder height (elbow and wrist straight): the edge of reach.
STRETCHED = np.array([0.0, 3.0, -2.828, 0.0, -0.081, 0.0])
#: Far out (|x| = 0.65 m) but with the elbow well bent: stretched, yet dexterous.
REACHING = np.array([0.0, 3.0, -2.3, 0.0, 0.3, 0.0])
ALPHA = 1.0 / 1.2


@pytest.fixture(scope="module")
def guidance() -> Guidance:
    return Guidance(ArmModel(), ManipulabilityField.load())


def test_defaults_are_the_papers() -> None:
    cfg = GuidanceConfig()
    assert (cfg.m_min, cfg.r_stretch_m, cfg.v_max_mps, cfg.w_e, cfg.w_g) == (0.175, 0.6, 0.05, 1.0, 0.2)
    assert cfg.alpha == pytest.approx(ALPHA)  # w_e / (w_e + w_g)


def test_guide_direction_by_hand() -> None:
    x = np.array([0.7, 0.0, 0.0])
    # m falls off outwards (gradient points in): as a base move both terms pull towards the hand.
    inward = np.array([-2.0, 0.0, 0.0])
    assert guide_direction(x, inward, ALPHA, "base_displacement") == pytest.approx([1.0, 0.0, 0.0])
    assert guide_direction(x, inward, ALPHA, "literal") == pytest.approx([ALPHA - (1 - ALPHA), 0.0, 0.0])
    up = np.array([0.0, 0.0, 3.0])
    assert guide_direction(x, up, ALPHA, "base_displacement") == pytest.approx([ALPHA, 0.0, -(1 - ALPHA)])
    assert guide_direction(x, np.zeros(3), ALPHA, "literal") == pytest.approx([ALPHA, 0.0, 0.0])


def test_fully_stretched_arm_draws_the_base_towards_the_hand(guidance: Guidance) -> None:
    out = guidance.step(STRETCHED, None, 0.0)
    x, _ = ArmModel().fk(STRETCHED)
    assert np.linalg.norm(x) > 0.6 and out.stretched[0]
    assert out.m_hat[0] < 0.175 and out.active.tolist() == [True, False]
    assert out.stale.tolist() == [False, True]
    assert out.manipulability_normalised[0] < 0.01  # the straight arm itself is singular
    # Frames: the TCP and v_guide in the robot base frame.
    T = T_base_armbase("left")
    assert out.ee_pos_arm_m[0] == pytest.approx(x)
    assert out.ee_pos_m[0] == pytest.approx(T[:3, :3] @ x + T[:3, 3])
    _, grad = guidance.field.value_and_grad(x)
    assert out.v_guide[0] == pytest.approx(T[:3, :3] @ guide_direction(x, grad, ALPHA, "base_displacement"))
    # Rendered: forwards, bounded.
    h = out.v_guide[0, :2]
    assert h[0] > 0.9 and abs(h[1]) < 0.1
    v = np.array([out.base_twist_intent.vx_mps, out.base_twist_intent.vy_mps])
    assert v == pytest.approx(0.05 * h) and np.linalg.norm(v) <= 0.05 + 1e-12
    assert out.base_twist_intent.wz_radps == 0.0
    assert out.pedal_guidance_nm == pytest.approx([h[0], h[1], 0.0])  # gain 1 N·m, within the 1 N·m bound


def test_direction_follows_the_arm(guidance: Guidance) -> None:
    turned = STRETCHED.copy()
    turned[0] = math.pi / 2  # joint 1 turns the straight arm to the left
    out = guidance.step(None, turned, 0.0)
    assert out.active.tolist() == [False, True]
    assert out.base_twist_intent.vy_mps > 0.045 and abs(out.base_twist_intent.vx_mps) < 0.005
    assert out.pedal_guidance_nm[1] > 0.9


def test_inactive_unless_stretched_and_low(guidance: Guidance) -> None:
    out = guidance.step(REACHING, PIPER.q_ready_rad, 0.0)
    assert out.stretched.tolist() == [True, False]
    assert out.m_hat[0] > 0.175  # far out, but the arm is still dexterous there
    assert not out.active.any()
    assert out.base_twist_intent == Twist2D() and out.pedal_guidance_nm == pytest.approx(np.zeros(3))
    off = guidance.step(STRETCHED, STRETCHED, 0.0, enabled=False)
    assert not off.active.any() and off.base_twist_intent == Twist2D()


def test_both_arms_together_stay_within_v_max(guidance: Guidance) -> None:
    out = guidance.step(STRETCHED, STRETCHED, 0.0)
    assert out.active.all()
    speed = math.hypot(out.base_twist_intent.vx_mps, out.base_twist_intent.vy_mps)
    assert speed == pytest.approx(0.05)  # two unit pulls, normalised, then bounded by v_max
    assert np.hypot(*out.pedal_guidance_nm[:2]) == pytest.approx(1.0)
    gentle = Guidance(guidance.model, guidance.field, GuidanceConfig(pedal_tau_max_nm=0.3, v_max_mps=0.02))
    out = gentle.step(STRETCHED, STRETCHED, 0.0)
    assert np.hypot(*out.pedal_guidance_nm[:2]) == pytest.approx(0.3)
    assert math.hypot(out.base_twist_intent.vx_mps, out.base_twist_intent.vy_mps) == pytest.approx(0.02)


def test_fuse_base_intent_adds() -> None:
    u = fuse_base_intent(Twist2D(vx_mps=0.3, vy_mps=-0.1, wz_radps=0.2), Twist2D(vx_mps=0.05, vy_mps=0.01))
    assert u.as_array() == pytest.approx([0.35, -0.09, 0.2])


def _wall(direction_deg: float, r_m: float, n: int = 360) -> np.ndarray:
    """Clearance 3 m everywhere except r_m within 30 degrees of ``direction_deg``."""
    ang = -math.pi + (np.arange(n) + 0.5) * 2 * math.pi / n
    diff = np.degrees(np.abs(np.angle(np.exp(1j * (ang - math.radians(direction_deg))))))
    return np.where(diff <= 30.0, r_m, 3.0)


def test_the_intent_is_gated_by_the_clearance_along_its_own_direction() -> None:
    pedal = PedalCueConfig()
    ahead = Twist2D(vx_mps=0.05)
    # Far from everything: the intent is untouched.
    assert gate_intent_by_clearance(ahead, _wall(0.0, 3.0), pedal) == (ahead, 1.0)
    # A table 0.3 m ahead (inside r_min): no creep towards it at all.
    gated, k = gate_intent_by_clearance(ahead, _wall(0.0, 0.3), pedal)
    assert k == 0.0 and gated == Twist2D()
    # Half way through the pedal's ramp: the intent is scaled by 1 - w(r)/w_max, the pedal cue's own shape.
    gated, k = gate_intent_by_clearance(ahead, _wall(0.0, 0.45), pedal)
    assert k == pytest.approx(1.0 - proximity_weight(0.45, pedal) / pedal.w_max) and 0.3 < k < 0.7
    assert gated.vx_mps == pytest.approx(0.05 * k)
    # Only the intent's own direction counts: a wall behind or to the side does not stop it.
    assert gate_intent_by_clearance(ahead, _wall(180.0, 0.2), pedal) == (ahead, 1.0)
    sideways = Twist2D(vy_mps=-0.04)
    assert gate_intent_by_clearance(sideways, _wall(0.0, 0.2), pedal)[1] == 1.0
    assert gate_intent_by_clearance(sideways, _wall(-90.0, 0.2), pedal)[0] == Twist2D()
    # No fresh clearance: no obstacle data, no creep.
    assert gate_intent_by_clearance(ahead, None, pedal) == (Twist2D(), 0.0)
    assert gate_intent_by_clearance(Twist2D(), None, pedal) == (Twist2D(), 1.0)
