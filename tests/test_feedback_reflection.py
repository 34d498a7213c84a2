"""Force reflection, eq. (1): hand-computed values, the effort filter, stale inputs, every torque limit."""

from __future__ import annotations

import numpy as np
import pytest

from tripilot.shared.config import load
from tripilot.shared.dynamics import ArmModel
from tripilot.shared.errors import ConfigError
from tripilot.shared.feedback.reflection import ForceReflection, ReflectionConfig, leader_wire_gains, lost_gains
from tripilot.shared.hardware.piper.firmware import LEGACY_X4, V183_TO_V187, profile_for, quantize_mit_torque

S = np.array([0.5, 0.15, 0.6, 0.5, 0.15, 0.6])
STEP_8BIT_NM = 16.0 / 255.0  # one code of the +-8 N·m, 8-bit MIT torque field


class _LinearGravity:
    """A gravity model with known values, so eq. (1) can be checked by hand: g(q) = G * q."""

    G = np.array([1.0, 2.0, 3.0, 0.5, 0.25, 0.125])

    def gravity(self, q: np.ndarray) -> np.ndarray:
        out: np.ndarray = self.G * np.asarray(q, dtype=np.float64)
        return out


@pytest.fixture(scope="module")
def arm() -> ArmModel:
    return ArmModel()


def test_defaults_are_the_papers() -> None:
    cfg = ReflectionConfig()
    assert not hasattr(cfg, "follower_kp")  # the follower's gains are the robot's (gains.kp / gains.kd)
    assert cfg.leader_kp == (0.05, 0.1, 0.1, 0.05, 0.1, 0.1)
    assert cfg.leader_kd == (0.1, 0.1, 0.01, 0.1, 0.1, 0.1)
    assert cfg.alpha_tau == 0.5 and cfg.tau_max_nm == 18.0
    assert np.allclose(cfg.scale, S)
    assert profile_for(cfg.firmware) is V183_TO_V187
    with pytest.raises(ConfigError, match="firmware"):
        load(ReflectionConfig, overrides={"firmware": "banana"})


def test_equation_one_by_hand() -> None:
    refl = ForceReflection(_LinearGravity())
    q_lead = np.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.6])
    q_fol = np.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.6]) * 2.0
    tau_fol = np.array([1.0, 2.0, 3.0, 1.0, 1.0, 1.0])
    out = refl.step(q_lead, tau_fol, q_fol, 0.0)
    g_fol = _LinearGravity.G * q_fol  # 0.2, 0.8, 1.8, 0.4, 0.25, 0.15
    g_lead = _LinearGravity.G * q_lead  # 0.1, 0.4, 0.9, 0.2, 0.125, 0.075
    expected = -(tau_fol - g_fol) * S + g_lead
    # -0.4+0.1, -0.18+0.4, -0.72+0.9, -0.3+0.2, -0.1125+0.125, -0.51+0.075
    assert expected == pytest.approx([-0.3, 0.22, 0.18, -0.1, 0.0125, -0.435])
    assert out.tau_requested_nm == pytest.approx(expected)
    assert out.tau_residual_nm == pytest.approx(tau_fol - g_fol)
    assert out.gravity_leader_nm == pytest.approx(g_lead) and out.gravity_follower_nm == pytest.approx(g_fol)
    # What is sent is what the 8-bit field can carry: within one code, never more.
    assert out.tau_ff_nm == pytest.approx(quantize_mit_torque(expected, V183_TO_V187)[0])
    assert np.all(np.abs(out.tau_ff_nm - expected) <= STEP_8BIT_NM)
    assert not out.clipped.any() and not out.clamped.any() and not out.stale
    assert out.kp == pytest.approx([0.05, 0.1, 0.1, 0.05, 0.1, 0.1]) and out.q_target_rad == pytest.approx(q_lead)


def test_effort_filter_runs_once_per_sample() -> None:
    refl = ForceReflection(_LinearGravity())
    q = np.zeros(6)
    a = np.full(6, 2.0)
    b = np.full(6, 4.0)
    assert refl.step(q, a, q, 0.0, sample_id=1).tau_filtered_nm == pytest.approx(a)  # first sample starts it
    out = refl.step(q, b, q, 0.005, sample_id=2)
    assert out.tau_filtered_nm == pytest.approx(0.5 * b + 0.5 * a)  # alpha_tau = 0.5
    out = refl.step(q, b, q, 0.010, sample_id=2)  # a second leader tick on the same sample
    assert out.tau_filtered_nm == pytest.approx(np.full(6, 3.0))
    out = refl.step(q, b, q, 0.015, sample_id=3)
    assert out.tau_filtered_nm == pytest.approx(np.full(6, 3.5))
    # Without ids a changed value marks a new sample.
    refl2 = ForceReflection(_LinearGravity())
    refl2.step(q, a, q, 0.0)
    refl2.step(q, b, q, 0.005)
    assert refl2.step(q, b, q, 0.010).tau_filtered_nm == pytest.approx(np.full(6, 3.0))


def test_stale_effort_renders_gravity_compensation_only() -> None:
    refl = ForceReflection(_LinearGravity())
    q_lead = np.full(6, 0.5)
    refl.step(q_lead, np.full(6, 5.0), np.zeros(6), 0.0)
    out = refl.step(q_lead, None, None, 0.01)
    assert out.stale and out.tau_requested_nm == pytest.approx(_LinearGravity.G * q_lead)
    assert out.tau_residual_nm == pytest.approx(np.zeros(6))
    # Fresh again: the filter restarts from the new sample instead of blending in the old one.
    out = refl.step(q_lead, np.full(6, 1.0), np.zeros(6), 0.02)
    assert out.tau_filtered_nm == pytest.approx(np.full(6, 1.0)) and not out.stale
    off = refl.step(q_lead, np.full(6, 1.0), np.zeros(6), 0.03, enabled=False)
    assert not off.stale and off.tau_requested_nm == pytest.approx(_LinearGravity.G * q_lead)


def test_clip_at_18_nm_on_legacy_firmware() -> None:
    # S-V1.8-2: J1-3 execute 4x the field, so the field reaches +-32 N·m there and the 18 N·m clip acts first.
    refl = ForceReflection(_LinearGravity(), ReflectionConfig(firmware="S-V1.8-2"))
    assert refl.profile is LEGACY_X4
    assert refl.field_limit_nm == pytest.approx([32, 32, 32, 8, 8, 8])
    q_lead = np.array([25.0, -12.5, 5.0, 0.0, 0.0, 0.0])  # g_lead = 25, -25, 15 N·m on J1-3
    out = refl.step(q_lead, None, None, 0.0)
    assert out.clipped.tolist() == [True, True, False, False, False, False]
    assert out.tau_requested_nm[:3] == pytest.approx([18.0, -18.0, 15.0])
    assert not out.clamped.any()
    # 18 N·m is 4.5 N·m on the wire: code floor(12.5 * 255 / 16) = 199 -> 199 * 16 / 255 - 8 = 4.486 -> x4.
    assert out.tau_ff_nm[0] == pytest.approx(4.0 * (199 * 16 / 255 - 8.0))
    # -18 N·m truncates to code 55 (-18.196 N·m, past the clip): the next code towards zero is sent.
    assert out.tau_ff_nm[1] == pytest.approx(4.0 * (56 * 16 / 255 - 8.0))
    assert np.all(np.abs(out.tau_ff_nm) <= 18.0)
    assert out.limited.tolist() == [True, True, False, False, False, False]


def test_mit_field_range_clamps_and_never_overflows() -> None:
    refl = ForceReflection(_LinearGravity())  # S-V1.8-7: +-8 N·m on every joint
    q_lead = np.array([0.0, 6.0, 0.0, 0.0, -40.0, 0.0])  # g = 12 on J2, -10 on J5
    out = refl.step(q_lead, None, None, 0.0)
    assert out.clamped.tolist() == [False, True, False, False, True, False]
    assert not out.clipped.any()
    assert out.tau_ff_nm[1] == pytest.approx(8.0) and out.tau_ff_nm[4] == pytest.approx(-8.0)
    rng = np.random.default_rng(3)
    for fw in ("S-V1.8-2", "S-V1.8-7"):
        r = ForceReflection(_LinearGravity(), ReflectionConfig(firmware=fw))
        for _ in range(50):
            o = r.step(rng.uniform(-100, 100, 6), rng.uniform(-100, 100, 6), rng.uniform(-100, 100, 6), 0.0)
            assert np.all(np.abs(o.tau_ff_nm) <= np.minimum(r.field_limit_nm, 18.0) + 1e-12)


def test_real_model_free_space_reflects_nothing_and_contact_reflects_scaled(arm: ArmModel) -> None:
    refl = ForceReflection(arm)
    q = np.array([0.2, 1.2, -1.0, 0.1, 0.5, 0.0])
    g = arm.gravity(q)
    # Tracking in free space: the follower's effort is its gravity, so only the leader's gravity remains.
    out = refl.step(q, g, q, 0.0)
    assert out.tau_residual_nm == pytest.approx(np.zeros(6), abs=1e-12)
    assert np.all(np.abs(out.tau_ff_nm - g) <= STEP_8BIT_NM)
    # A contact pushing on joint 2 with 2 N·m shows up on the leader as -0.15 x 2 N·m on top of gravity.
    contact = np.array([0.0, 2.0, 0.0, 0.0, 0.0, 0.0])
    refl.reset()
    out = refl.step(q, g + contact, q, 0.01)
    assert out.tau_requested_nm - g == pytest.approx(-S * contact, abs=1e-12)


def test_requested_torque_is_eq1_before_every_limit() -> None:
    refl = ForceReflection(_LinearGravity(), ReflectionConfig(firmware="S-V1.8-2"))
    q_lead = np.array([25.0, 0.0, 0.0, 0.0, 0.0, 0.0])  # g_lead = 25 N·m on J1: past the 18 N·m clip
    out = refl.step(q_lead, None, None, 0.0)
    assert out.tau_eq1_nm[0] == pytest.approx(25.0) and out.tau_requested_nm[0] == pytest.approx(18.0)


def test_firmware_argument_beats_the_config() -> None:
    """The station passes what the leader reported over 0x4AF; the config is only the fallback."""
    refl = ForceReflection(_LinearGravity(), ReflectionConfig(firmware="S-V1.8-7"), firmware="S-V1.8-2")
    assert refl.profile is LEGACY_X4 and refl.firmware == "S-V1.8-2"
    assert ForceReflection(_LinearGravity(), ReflectionConfig()).profile is V183_TO_V187


def test_the_papers_leader_kp_is_below_the_wire_resolution() -> None:
    cfg = ReflectionConfig()
    kp, kd = leader_wire_gains(cfg)
    assert kp == pytest.approx(np.zeros(6))  # one kp code is 500 / 4095 = 0.122 > 0.1
    assert kd == pytest.approx(cfg.leader_kd, abs=10.0 / 4095)  # kd keeps its value within one code
    assert lost_gains(cfg) == [f"kp[J{j + 1}] {v:g} -> 0" for j, v in enumerate(cfg.leader_kp)]
    assert lost_gains(ReflectionConfig(leader_kp=(0.13,) * 6)) == []
    # A tiny positive kd lands on the code just below zero: the sign flips, which is reported too.
    assert lost_gains(ReflectionConfig(leader_kp=(0.0,) * 6, leader_kd=(0.001,) * 6))[0].startswith("kd[J1] 0.001")


def test_an_effort_beyond_the_pipers_range_is_rejected_counted_and_rendered_as_stale() -> None:
    refl = ForceReflection(_LinearGravity())
    q = np.full(6, 0.2)
    assert ReflectionConfig().effort_plausible_nm == (48.0, 48.0, 48.0, 12.0, 12.0, 12.0)
    ok = refl.step(q, np.full(6, 1.0), q, 0.0)
    assert not ok.stale
    for tau in (np.full(6, 1e6), np.array([0.0, 0.0, 0.0, 0.0, 13.0, 0.0]), np.array([-49.0, 0, 0, 0, 0, 0])):
        out = refl.step(q, tau, q, 0.01)
        assert out.stale and out.tau_requested_nm == pytest.approx(_LinearGravity.G * q)
    assert refl.implausible_samples == 3
    # The rated maximum itself (32 N·m on J1) is a real effort and is reflected.
    assert not refl.step(q, np.array([32.0, 0, 0, 0, 0, 0]), q, 0.02).stale


def test_the_reflected_torque_changes_no_faster_than_its_rate_limit() -> None:
    cfg = ReflectionConfig(tau_rate_max_nmps=100.0)
    refl = ForceReflection(_LinearGravity(), cfg)
    q = np.zeros(6)  # no gravity: what is requested is the reflected term alone
    refl.step(q, np.zeros(6), q, 0.0)
    contact = np.full(6, 10.0)  # a sudden 10 N·m contact on every joint (x s = 1.5 to 6 N·m reflected)
    t, prev = 0.0, np.zeros(6)
    for _ in range(40):  # 250 Hz leader ticks, one new sample each
        t += 0.004
        out = refl.step(q, contact, q, t)
        assert np.all(np.abs(out.tau_requested_nm - prev) <= 100.0 * 0.004 + 1e-9)
        prev = out.tau_requested_nm
    filtered = refl.step(q, contact, q, t + 0.004).tau_filtered_nm
    assert out.tau_requested_nm == pytest.approx(-(filtered - 0.0) * S, abs=1e-6), "then it reaches eq. (1)"
    # Stale drops the cue at once (less force is the safe side), and the next contact ramps from zero.
    assert refl.step(q, None, None, t + 0.008).tau_requested_nm == pytest.approx(np.zeros(6))
    again = refl.step(q, contact, q, t + 0.012)
    assert np.all(np.abs(again.tau_requested_nm) <= 100.0 * 0.004 + 1e-9)
