"""Pedal velocity map, proximity weight, and the collision-aware cue with its authority guard."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tripilot.shared.config import load
from tripilot.shared.errors import ConfigError
from tripilot.shared.feedback.clearance import ClearanceConfig, bin_angles_rad, clearance_from_points
from tripilot.shared.feedback.pedal import (
    PedalCue,
    PedalCueConfig,
    base_twist_with_cue,
    clearance_along,
    pedal_to_twist,
    proximity_weight,
    repulsive_force_nm,
    twist_to_pedal,
)
from tripilot.shared.messages import Box2D, Twist2D

CFG = PedalCueConfig()
N = 360
ANG = bin_angles_rad(N)
FOOTPRINT = Box2D(x_min_m=-0.4, x_max_m=0.4, y_min_m=-0.3, y_max_m=0.3)


def _profile(near_deg: float | None = 0.0, r_near: float = 0.3, width_deg: float = 40.0) -> np.ndarray:
    """Clearance 3 m everywhere except ``r_near`` within ``width_deg`` of ``near_deg``."""
    prof = np.full(N, 3.0)
    if near_deg is not None:
        diff = np.degrees(np.angle(np.exp(1j * (ANG - math.radians(near_deg)))))
        prof[np.abs(diff) <= width_deg / 2] = r_near
    return prof


def _q(x: float = 0.0, y: float = 0.0, yaw: float = 0.0) -> np.ndarray:
    return np.array([x, y, yaw])


# --------------------------------------------------------------------------- velocity map


def test_defaults_are_the_papers() -> None:
    assert CFG.clamp_rad == (0.315, 0.315, 0.5)
    assert CFG.deadband_rad == (0.02, 0.02, 0.075)
    assert CFG.v_max == (1.0, 1.0, 1.5708)
    assert (CFG.r_min_m, CFG.r_far_m, CFG.w_max, CFG.delta_m, CFG.alpha) == (0.40, 0.50, 1.0, 0.01, 0.1)
    assert CFG.eta == (0.1, 0.1) and CFG.centre_offset_rad == (0.1, 0.1)
    assert CFG.kp[:2] == (20.0, 20.0) and CFG.kd[:2] == (2.0, 2.0)
    assert CFG.form == "threshold"


def test_pedal_to_twist_clamp_deadband_linear() -> None:
    assert pedal_to_twist(_q(0.019, -0.019, 0.074), CFG) == Twist2D()
    # Linear from the deadband edge to full speed at the clamp: 0.1675 rad is half way on x/y.
    t = pedal_to_twist(_q(0.1675, -0.1675, 0.2875), CFG)
    assert t.vx_mps == pytest.approx(0.5)
    assert t.vy_mps == pytest.approx(-0.5)
    assert t.wz_radps == pytest.approx(0.7854)
    t = pedal_to_twist(_q(0.9, -0.9, -2.0), CFG)  # beyond the clamps
    assert (t.vx_mps, t.vy_mps, t.wz_radps) == pytest.approx((1.0, -1.0, -1.5708))
    assert pedal_to_twist(_q(0.315), CFG).vx_mps == pytest.approx(1.0)


def test_twist_to_pedal_inverts_the_map() -> None:
    for tw in (Twist2D(vx_mps=0.3, vy_mps=-0.7, wz_radps=1.0), Twist2D(vx_mps=-1.0), Twist2D()):
        back = pedal_to_twist(twist_to_pedal(tw, CFG), CFG)
        assert back.as_array() == pytest.approx(tw.as_array(), abs=1e-12)
    assert twist_to_pedal(Twist2D(vx_mps=5.0), CFG)[0] == pytest.approx(0.315)


def test_config_loads_and_validates() -> None:
    assert load(PedalCueConfig) == CFG
    with pytest.raises(ConfigError, match="r_min_m"):
        load(PedalCueConfig, overrides={"r_min_m": 0.6})
    with pytest.raises(ConfigError, match="form"):
        load(PedalCueConfig, overrides={"form": "magic"})


# --------------------------------------------------------------------------- proximity weight


@pytest.mark.parametrize(
    ("r_m", "w"),
    [
        (0.30, 1.0),
        (0.395, 1.0),  # r_min - delta/2: exactly w_max
        (0.40, 0.9875),  # corner: ramp (1.0) minus delta/8 / (r_far - r_min)
        (0.45, 0.5),  # midpoint of the ramp
        (0.48, 0.2),
        (0.50, 0.0125),  # corner: ramp (0) plus delta/8 / (r_far - r_min)
        (0.5025, 0.003125),  # (0.0025)^2 / (2 * 0.01) / 0.1
        (0.505, 0.0),  # r_far + delta/2: exactly zero
        (1.0, 0.0),
    ],
)
def test_proximity_weight_hand_values(r_m: float, w: float) -> None:
    assert proximity_weight(r_m, CFG) == pytest.approx(w, abs=1e-12)


def test_proximity_weight_is_c1_and_monotone() -> None:
    r = np.linspace(0.3, 0.6, 30001)
    w = np.array([proximity_weight(v, CFG) for v in r])
    assert np.all(np.diff(w) <= 1e-15)
    slope = np.diff(w) / np.diff(r)
    assert np.max(np.abs(np.diff(slope))) < 0.05  # no kinks: slope changes by at most a tiny step
    assert np.min(slope) == pytest.approx(-10.0, rel=1e-3)  # w_max / (r_far - r_min)
    scaled = PedalCueConfig(w_max=0.5)
    assert proximity_weight(0.45, scaled) == pytest.approx(0.25)


def test_clearance_along_interpolates_and_wraps() -> None:
    prof = np.arange(N, dtype=float)
    assert clearance_along(prof, float(ANG[10])) == pytest.approx(10.0)
    assert clearance_along(prof, float(0.5 * (ANG[10] + ANG[11]))) == pytest.approx(10.5)
    # Between the last bin (179.5 deg) and the first (-179.5 deg): through +-180.
    assert clearance_along(prof, math.pi) == pytest.approx(0.5 * (359 + 0))
    assert clearance_along(prof, -math.pi) == pytest.approx(0.5 * (359 + 0))
    assert clearance_along(prof, math.radians(179.75)) == pytest.approx(0.75 * 359 + 0.25 * 0)


# --------------------------------------------------------------------------- threshold cue


def test_filter_and_threshold_switch_the_spring_centre() -> None:
    cue = PedalCue()
    prof = _profile(0.0, r_near=0.3)  # w = 1 straight ahead
    outs = [cue.step(_q(0.2), prof, 0.05 * k) for k in range(4)]  # the paper's 20 Hz render ticks
    # w_f = 1 - 0.9^k along +x: 0.1 (not past eta), 0.19, 0.271, ...
    assert [o.weight_filtered for o in outs] == pytest.approx([0.1, 0.19, 0.271, 0.3439])
    assert outs[0].spring_centre_rad[0] == 0.0
    assert outs[1].spring_centre_rad == pytest.approx([-0.1, 0.0, 0.0])
    assert outs[1].resistance_nm == pytest.approx([-2.0, 0.0, 0.0])
    assert outs[1].kp == pytest.approx([20.0, 20.0, 10.0]) and outs[1].kd == pytest.approx([2.0, 2.0, 1.0])
    assert outs[1].clearance_m == pytest.approx(0.3)
    assert outs[1].direction_rad == pytest.approx(0.0)


@pytest.mark.parametrize(
    ("q", "resisted_axes"),
    [
        (_q(0.2), {0}),  # towards the obstacle: x resisted
        (_q(-0.2), set()),  # backwards: free
        (_q(0.0, 0.2), set()),  # sideways: free
        (_q(0.0, -0.2), set()),
        (_q(0.15, 0.15), {0, 1}),  # diagonal into the obstacle: opposite to d on both axes
    ],
)
def test_resistance_only_towards_the_obstacle(q: np.ndarray, resisted_axes: set[int]) -> None:
    cue = PedalCue()
    prof = _profile(0.0, r_near=0.3, width_deg=120.0)
    for k in range(30):
        out = cue.step(q, prof, 0.02 * k)
    resisted = {i for i in range(3) if out.resistance_nm[i] != 0.0}
    assert resisted == resisted_axes
    for i in resisted:
        assert np.sign(out.spring_centre_rad[i]) == -np.sign(q[i])  # opposite to the motion
    assert out.twist.vx_mps == pedal_to_twist(q, CFG).vx_mps  # the cue never changes what is pushed


def test_side_obstacle_resists_only_sideways_motion() -> None:
    prof = _profile(90.0, r_near=0.42)
    w = proximity_weight(0.42, CFG)
    cue = PedalCue()
    for k in range(60):
        out = cue.step(_q(0.0, 0.2), prof, 0.02 * k)
    assert out.weight_raw == pytest.approx(w)
    assert out.spring_centre_rad == pytest.approx([0.0, -0.1, 0.0])
    cue = PedalCue()
    for k in range(60):
        out = cue.step(_q(0.2), prof, 0.02 * k)
    assert out.spring_centre_rad == pytest.approx([0.0, 0.0, 0.0])


def test_yaw_never_gets_an_obstacle_cue() -> None:
    for form in ("threshold", "continuous"):
        cue = PedalCue(PedalCueConfig(form=form))
        prof = np.full(N, 0.1)  # boxed in
        for k in range(40):
            out = cue.step(_q(0.2, 0.1, 0.4), prof, 0.02 * k)
        assert out.spring_centre_rad[2] == 0.0 and out.tau_ff_nm[2] == 0.0 and out.resistance_nm[2] == 0.0
        assert out.twist.wz_radps == pedal_to_twist(_q(0.2, 0.1, 0.4), CFG).wz_radps


def test_stale_clearance_returns_the_centre_to_neutral_at_once() -> None:
    cue = PedalCue()
    prof = _profile(0.0)
    for k in range(20):
        out = cue.step(_q(0.2), prof, 0.05 * k)
    assert out.spring_centre_rad[0] == pytest.approx(-0.1)
    out = cue.step(_q(0.2), None, 1.0)
    assert out.stale and out.spring_centre_rad == pytest.approx([0, 0, 0]) and out.weight_filtered == 0.0
    assert out.resistance_nm == pytest.approx([0, 0, 0]) and out.direction_rad is None
    out = cue.step(_q(0.2), prof, 1.04)  # fresh again: the filter starts from zero
    assert out.weight_filtered == pytest.approx(1.0 - 0.9**0.8) and out.spring_centre_rad[0] == 0.0
    off = cue.step(_q(0.2), prof, 1.10, enabled=False)
    assert not off.stale and not off.enabled and off.spring_centre_rad[0] == 0.0


def test_alpha_can_keep_the_papers_time_constant_at_other_rates() -> None:
    cue = PedalCue(PedalCueConfig(alpha_ref_hz=20.0))
    prof = _profile(0.0)
    for k in range(5):  # 50 Hz ticks: 0.1 s = two ticks at the paper's 20 Hz
        out = cue.step(_q(0.2), prof, 0.02 * k)
    assert out.weight_filtered == pytest.approx(1.0 - 0.9 * 0.9 ** (4 * 0.02 * 20), abs=1e-9)


# --------------------------------------------------------------------------- the guard


def test_guard_band_maps_the_shifted_rest_to_zero() -> None:
    lo = np.array([-0.1, 0.0, 0.0])
    hi = np.zeros(3)
    assert base_twist_with_cue(_q(-0.1), lo, hi, CFG).vx_mps == 0.0
    assert base_twist_with_cue(_q(-0.05), lo, hi, CFG).vx_mps == 0.0
    assert base_twist_with_cue(_q(-0.115), lo, hi, CFG).vx_mps == 0.0  # deadband past the edge
    # Past the deadband a ramp of one deadband width rises to the plain map; beyond it, the plain map itself.
    v_ramp = base_twist_with_cue(_q(-0.13), lo, hi, CFG).vx_mps
    assert pedal_to_twist(_q(-0.13), CFG).vx_mps < v_ramp < 0.0
    for q in (-0.14, -0.2, -0.315):
        assert base_twist_with_cue(_q(q), lo, hi, CFG) == pedal_to_twist(_q(q), CFG)
    # Continuous and monotone across the band edge, the deadband and the ramp.
    qs = np.linspace(-0.315, 0.0, 2000)
    vs = np.array([base_twist_with_cue(_q(float(q)), lo, hi, CFG).vx_mps for q in qs])
    assert np.all(np.diff(vs) >= -1e-12) and np.abs(np.diff(vs)).max() < 0.01
    # Towards the obstacle nothing changes.
    assert base_twist_with_cue(_q(0.2), lo, hi, CFG) == pedal_to_twist(_q(0.2), CFG)


class _Pedal:
    """One pedal axis set: plate inertia under the motor's MIT law plus an optional foot (a stiff spring)."""

    def __init__(self, cfg: PedalCueConfig) -> None:
        self.cfg = cfg
        self.q = np.zeros(3)
        self.dq = np.zeros(3)

    def advance(self, centre: np.ndarray, tau_ff: np.ndarray, foot: np.ndarray | None, dt: float) -> None:
        tau = np.asarray(self.cfg.kp) * (centre - self.q) - np.asarray(self.cfg.kd) * self.dq + tau_ff
        if foot is not None:
            tau = tau + 50.0 * (foot - self.q) - 1.0 * self.dq
        self.dq += tau / 0.004 * dt
        self.q += self.dq * dt


def _drive_at_wall(form: str) -> dict[str, np.ndarray]:
    """Push towards a wall, release the foot when the cue is on, wait, then push backwards."""
    cfg = PedalCueConfig(form=form)
    cue = PedalCue(cfg)
    pedal = _Pedal(cfg)
    ys = np.linspace(-2.0, 2.0, 200)
    base_x, wall_x = 0.0, 1.5
    centre, tau_ff = np.zeros(3), np.zeros(3)
    phase, t_phase = "push", 0.0
    rows = []
    vx = vy = 0.0
    for k in range(11000):
        t = k * 1e-3
        if k % 20 == 0:  # 50 Hz render ticks, 1 kHz pedal physics
            pts = np.stack([np.full_like(ys, wall_x - base_x), ys], axis=1)
            out = cue.step(pedal.q, clearance_from_points(pts, FOOTPRINT, None, ClearanceConfig()), t)
            centre, tau_ff = out.spring_centre_rad, out.tau_ff_nm
            vx, vy = out.twist.vx_mps, out.twist.vy_mps
            rows.append((t, {"push": 0, "release": 1, "back": 2}[phase], pedal.q[0], vx, vy, out.resistance_nm[0]))
            if (
                phase == "push"
                and out.resistance_nm[0] != 0.0
                and out.clearance_m is not None
                and out.clearance_m < 0.4
            ):
                phase, t_phase = "release", t
            elif phase == "release" and t > t_phase + 3.0:
                phase = "back"
        foot = {"push": _q(0.2), "release": None, "back": _q(-0.25)}[phase]
        pedal.advance(centre, tau_ff, foot, 1e-3)
        base_x += vx * 1e-3
    arr = np.array(rows)
    return {"t": arr[:, 0], "phase": arr[:, 1], "q": arr[:, 2], "vx": arr[:, 3], "vy": arr[:, 4], "res": arr[:, 5]}


@pytest.mark.parametrize("form", ["threshold", "continuous"])
def test_releasing_the_foot_under_an_active_cue_never_commands_motion(form: str) -> None:
    log = _drive_at_wall(form)
    push, rel, back = (log["phase"] == p for p in (0, 1, 2))
    assert rel.sum() > 100 and back.sum() > 50
    assert np.all(log["res"][rel] < 0.0)  # the cue stays on while the robot waits at the wall
    # Released: the command only runs down to zero, never away from the wall, never sideways.
    vx_rel = log["vx"][rel]
    assert np.all(vx_rel >= 0.0) and np.all(np.diff(vx_rel) <= 1e-12)
    assert np.all(log["vy"] == 0.0)
    assert np.all(vx_rel[-100:] == 0.0)
    # The released pedal rests off neutral (the shifted centre / the cue torque), yet commands nothing.
    assert log["q"][rel][-1] < -0.05
    # Authority: the operator backs away at will, and backwards motion meets no resistance once moving.
    assert np.min(log["vx"][back]) < -0.4
    assert np.all(np.abs(log["res"][back][-50:]) < 1e-3)
    # It reached the wall zone only because the operator kept pushing.
    assert np.all(log["vx"][push][10:] > 0.0)


def test_the_band_follows_the_pedal_home_after_the_cue_clears() -> None:
    cue = PedalCue()
    prof = _profile(0.0)
    for k in range(10):
        cue.step(_q(0.2), prof, 0.02 * k)
    out = cue.step(_q(-0.1), prof, 0.2)  # released: resting on the shifted centre
    assert out.twist.vx_mps == 0.0 and out.band_lo_rad[0] == pytest.approx(-0.1)
    t = 0.22
    for q in np.linspace(-0.1, 0.0, 12):  # the cue clears (stale) and the spring brings the pedal home
        out = cue.step(_q(float(q)), None, t)
        t += 0.02
        assert out.twist.vx_mps == 0.0
        assert out.band_lo_rad[0] == pytest.approx(min(0.0, float(q)))
    assert out.band_lo_rad[0] == 0.0
    assert cue.step(_q(-0.2), None, t).twist == pedal_to_twist(_q(-0.2), CFG)


def test_backing_away_right_after_a_cue_runs_at_full_speed_at_once() -> None:
    """The cue resists only motion towards the obstacle: the retreat is as fast as with no cue, from its first tick."""
    cue = PedalCue()
    prof = _profile(0.0, r_near=0.3)  # a wall ahead, free behind
    t = 0.0
    for _ in range(60):  # push towards the wall until the spring centre shifts
        out = cue.step(_q(0.2), prof, t)
        t += 0.01
    assert out.spring_centre_rad[0] == pytest.approx(-0.1) and out.band_lo_rad[0] == pytest.approx(-0.1)
    # The foot swings back through neutral and pushes backwards; every tick past the guard's band and ramp
    # commands exactly what the plain map does (without the cue or its guard).
    for q in np.linspace(0.2, -0.3, 26):
        out = cue.step(_q(float(q)), prof, t)
        t += 0.01
        if q <= -0.1 - 2 * CFG.deadband_rad[0]:
            assert out.twist == pedal_to_twist(_q(float(q)), CFG), float(q)
    for _ in range(150):  # and it stays there while the cue decays (1.5 s)
        out = cue.step(_q(-0.3), prof, t)
        t += 0.01
        assert out.twist == pedal_to_twist(_q(-0.3), CFG)
    assert out.twist.vx_mps < -0.9


def test_operator_keeps_authority_towards_the_obstacle() -> None:
    cue = PedalCue()
    prof = _profile(0.0, r_near=0.2)
    for k in range(50):
        out = cue.step(_q(0.3), prof, 0.02 * k)
    assert out.resistance_nm[0] < 0.0
    assert out.twist.vx_mps == pytest.approx(pedal_to_twist(_q(0.3), CFG).vx_mps) and out.twist.vx_mps > 0.9


# --------------------------------------------------------------------------- continuous form


def test_repulsive_force_hand_values() -> None:
    cfg = PedalCueConfig(form="continuous")
    assert repulsive_force_nm(0.40, cfg) == pytest.approx(2.0)  # k_phi at r_min by construction
    # khatib: |phi'| = (1/r - 1/r_far) / r^2; at 0.45: 1.0974 against 3.125 at r_min.
    assert repulsive_force_nm(0.45, cfg) == pytest.approx(2.0 * (1 / 0.45 - 2.0) / 0.45**2 / 3.125)
    assert repulsive_force_nm(0.50, cfg) == 0.0 and repulsive_force_nm(0.8, cfg) == 0.0
    weight = PedalCueConfig(form="continuous", potential="weight")
    assert repulsive_force_nm(0.45, weight) == pytest.approx(2.0 * 0.5 / 0.9875)


def test_continuous_cue_is_opposite_to_d_projected_and_bounded() -> None:
    cfg = PedalCueConfig(form="continuous")
    cue = PedalCue(cfg)
    prof = np.full(N, 0.45)
    for k in range(400):  # 8 s: the filter (time constant ~0.47 s) has settled
        out = cue.step(_q(0.15, 0.15), prof, 0.02 * k)
    f = repulsive_force_nm(0.45, cfg)
    assert out.direction_rad == pytest.approx(math.pi / 4)
    assert out.tau_ff_nm == pytest.approx([-f / math.sqrt(2), -f / math.sqrt(2), 0.0], abs=1e-6)
    assert out.spring_centre_rad == pytest.approx([0, 0, 0])
    assert out.resistance_nm == pytest.approx(out.tau_ff_nm)
    cue = PedalCue(cfg)
    for k in range(400):
        out = cue.step(_q(0.2), np.full(N, 0.05), 0.02 * k)
    assert np.hypot(*out.tau_ff_nm[:2]) == pytest.approx(cfg.tau_cue_max_nm)


def test_guidance_torque_is_added_and_guarded() -> None:
    cue = PedalCue()
    g = np.array([0.8, -0.4, 0.0])
    for k in range(10):
        out = cue.step(_q(), np.full(N, 3.0), 0.02 * k, guidance_nm=g)
    assert out.tau_ff_nm == pytest.approx(g) and out.guidance_nm == pytest.approx(g)
    assert out.resistance_nm == pytest.approx([0, 0, 0])
    # The released pedal settles at tau / kp = (0.04, -0.02) and that commands nothing.
    rest = _q(0.04, -0.02)
    assert out.band_hi_rad[0] == pytest.approx(0.04) and out.band_lo_rad[1] == pytest.approx(-0.02)
    assert cue.step(rest, np.full(N, 3.0), 0.3, guidance_nm=g).twist == Twist2D()
