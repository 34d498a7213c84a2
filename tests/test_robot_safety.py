"""Robot-side safety logic: mode machine, clamps, jump guard, start-up ramp, base slew."""

from __future__ import annotations

import numpy as np
import pytest

from tripilot.services.robot.backend import RobotSpec
from tripilot.services.robot.modes import ModeMachine
from tripilot.services.robot.safety import CommandFilter, SafetyConfig
from tripilot.shared.errors import SafetyError
from tripilot.shared.messages import Box2D, Twist2D

NAMES = tuple(f"{s}_joint{i}" for s in ("left", "right") for i in range(1, 7))


def spec() -> RobotSpec:
    lo = np.full(12, -2.0)
    lo[1] = 0.0  # like PiPER joint 2
    return RobotSpec(
        arm_joint_names=NAMES,
        gripper_names=("l", "r"),
        arm_q_min_rad=lo,
        arm_q_max_rad=np.full(12, 2.0),
        arm_dq_max_radps=np.full(12, 3.0),
        arm_tau_max_nm=np.full(12, 8.0),
        gripper_min_m=0.0,
        gripper_max_m=0.07,
        base_v_max_mps=1.5,
        base_w_max_radps=4.8,
        base_a_max_mps2=2.0,
        base_alpha_max_radps2=6.0,
        footprint=Box2D(x_min_m=-0.37, x_max_m=0.37, y_min_m=-0.25, y_max_m=0.25),
    )


def test_modes_follow_the_documented_transitions():
    mm = ModeMachine()
    assert mm.snapshot() == ("DISABLED", "startup")
    assert not mm.request("TELEOP").ok, "cannot teleop before enabling"
    mm.enable()
    assert mm.request("TELEOP").ok and mm.mode == "TELEOP"
    assert mm.watchdog_trip() and mm.snapshot() == ("HOLD", "watchdog")
    assert mm.fresh_command(teleop_requested=False) is False, "operator no longer asks to move"
    assert mm.fresh_command(teleop_requested=True) and mm.mode == "TELEOP"
    mm.watchdog_trip()
    assert mm.resume_pending()
    assert mm.defer_resume("start deviation") and mm.snapshot() == ("HOLD", "start deviation")
    assert mm.resume_pending(), "still resumes once the leader is back within the deviation"
    assert mm.fresh_command(True) and mm.mode == "TELEOP"
    mm.request("HOLD")
    mm.watchdog_trip()
    assert mm.fresh_command(True) is False, "an explicit HOLD is not undone by fresh commands"
    assert mm.request("POLICY").ok and mm.mode == "POLICY"
    assert mm.watchdog_trip() and mm.mode == "HOLD"
    assert not mm.resume_pending(), "a stale policy never resumes by itself"


def test_estop_latches_until_reset():
    mm = ModeMachine()
    mm.enable()
    mm.request("TELEOP")
    assert mm.request("ESTOP", "button").mode == "ESTOP"
    d = mm.request("TELEOP")
    assert not d.ok and "RESET" in d.detail and mm.mode == "ESTOP"
    assert mm.fresh_command(True) is False and mm.watchdog_trip() is False
    assert mm.request("RESET").mode == "HOLD"
    assert mm.request("TELEOP").ok


def test_joint_limits_are_clamped_and_reported():
    f = CommandFilter(spec(), SafetyConfig(joint_margin_rad=0.01))
    q = np.full(12, 0.5)
    q[1] = -1.0  # below joint2's lower limit of 0
    out = f.arm(q, 0.0)
    assert out[1] == pytest.approx(0.01)
    assert f.clamped_now == ("left_joint2",) and f.tally.joint_position == 1


def test_a_leader_resting_on_its_stop_is_held_at_the_margin_without_a_clamp_event():
    f = CommandFilter(spec(), SafetyConfig(joint_margin_rad=0.01))
    home = np.full(12, 0.5)
    home[1] = -0.004  # the PiPER's home has J2 on its lower limit (0); the leader reads a few mrad past it
    out = f.arm(home, 0.0)
    assert out[1] == pytest.approx(0.01)  # still held inside the margin
    assert f.clamped_now == () and f.tally.joint_position == 0


def test_jump_guard_limits_target_speed():
    f = CommandFilter(spec(), SafetyConfig())
    f.arm(np.full(12, 0.5), 0.0)
    out = f.arm(np.full(12, 2.0), 0.01)  # a 1.5 rad jump in 10 ms
    assert np.allclose(out, 0.5 + 3.0 * 0.01)
    assert f.tally.joint_velocity == 1 and len(f.clamped_now) == 12


def test_start_ramp_moves_slowly_then_tracks():
    cfg = SafetyConfig(start_ramp_speed_radps=0.5)
    f = CommandFilter(spec(), cfg)
    f.begin_ramp(np.full(12, 0.5), 0.0)
    out = f.arm(np.full(12, 0.8), 0.02)
    assert np.allclose(out, 0.51), "ramp speed, not the joint velocity limit"
    t = 0.02
    while f.ramping:
        t += 0.02
        out = f.arm(np.full(12, 0.8), t)
        assert t < 2.0
    assert np.allclose(f.arm(np.full(12, 0.8), t + 0.01), 0.8)


def test_engaging_far_from_the_leader_is_refused_with_the_joint_named():
    f = CommandFilter(spec(), SafetyConfig(start_max_deviation_rad=0.8))
    q_meas = np.full(12, 0.5)
    q_cmd = q_meas.copy()
    q_cmd[8] += 1.0
    with pytest.raises(SafetyError, match="right_joint3"):
        f.check_engage(q_cmd, q_meas)
    f.check_engage(q_meas + 0.1, q_meas)


def test_base_twist_is_clamped_and_slewed():
    f = CommandFilter(spec(), SafetyConfig(base_v_max_mps=1.0, base_a_max_mps2=1.0))
    f.base(Twist2D(), 0.0)
    out = f.base(Twist2D(vx_mps=5.0), 0.01)
    assert out.vx_mps == pytest.approx(0.01)
    assert f.tally.base_velocity == 1 and f.tally.base_acceleration == 1
    t = 0.01
    for _ in range(200):
        t += 0.01
        out = f.base(Twist2D(vx_mps=5.0), t)
    assert out.vx_mps == pytest.approx(1.0)
    assert f.base(None, t + 0.01) == Twist2D()


def test_a_burst_of_commands_within_one_millisecond_moves_the_target_one_millisecond_worth():
    # An outside client sending thousands of commands a second: each must not earn its own time budget.
    f = CommandFilter(spec(), SafetyConfig())
    start = f.arm(np.full(12, 0.0), 0.0)
    t = 0.010
    out = f.arm(np.full(12, 1.5), t)
    for _ in range(100):  # 100 commands in the next 1 ms
        t += 10e-6
        out = f.arm(np.full(12, 1.5), t)
    moved = out - start
    assert np.all(moved <= 3.0 * t + 1e-9), f"target ran ahead of the 3 rad/s limit: {moved[0]:.4f} rad in {t:.4f} s"
    assert moved[0] == pytest.approx(3.0 * t)


def test_the_base_speed_limit_is_on_the_planar_norm():
    f = CommandFilter(spec(), SafetyConfig(base_v_max_mps=1.0, base_a_max_mps2=1.0))
    f.base(Twist2D(), 0.0)
    t = 0.0
    for _ in range(400):
        t += 0.01
        out = f.base(Twist2D(vx_mps=1000.0, vy_mps=1000.0), t)
    assert np.hypot(out.vx_mps, out.vy_mps) == pytest.approx(1.0)
    assert out.vx_mps == pytest.approx(out.vy_mps), "direction kept"
    # The slew is on the norm too: a diagonal start accelerates no faster than a straight one.
    g = CommandFilter(spec(), SafetyConfig(base_v_max_mps=1.0, base_a_max_mps2=1.0))
    g.base(Twist2D(), 0.0)
    step = g.base(Twist2D(vx_mps=1.0, vy_mps=1.0), 0.01)
    assert np.hypot(step.vx_mps, step.vy_mps) == pytest.approx(0.01)
