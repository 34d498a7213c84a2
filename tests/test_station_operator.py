"""The scripted operator as a person would be: it brings the leaders to the followers before it engages."""

from __future__ import annotations

import numpy as np
import pytest

from tripilot.services.station.operator import (
    POSES,
    SCRIPTS,
    FollowerView,
    OperatorConfig,
    Script,
    ScriptedOperator,
    Step,
)
from tripilot.shared.feedback.pedal import PedalCueConfig

DT = 0.01
START_LIMIT_RAD = 0.8  # the robot's safety.start_max_deviation_rad


def _run(op: ScriptedOperator, t0: float, seconds: float, follower: FollowerView | None) -> tuple[float, list]:
    outs = []
    t = t0
    for _ in range(round(seconds / DT)):
        outs.append(op.step(t, None, follower))
        t += DT
    return t, outs


def test_a_robot_that_is_not_following_gets_the_leaders_brought_to_its_pose_first() -> None:
    """A slow host: the script had moved the leaders to 'ready' before the robot was seen, far from its rest pose."""
    op = ScriptedOperator(SCRIPTS["cruise"], OperatorConfig(), PedalCueConfig(), q_start=POSES["home"])
    t, outs = _run(op, 0.0, 3.0, None)  # nobody seen yet: the script runs
    ready = np.asarray(POSES["ready"])
    assert np.abs(outs[-1].arm_q_rad - ready).max() < 1e-6
    rest = np.zeros(12)
    assert np.abs(outs[-1].arm_q_rad - rest).max() > START_LIMIT_RAD  # TELEOP would be refused for good
    # The robot shows up in HOLD at its rest pose: foot off, hands to its pose, script paused.
    hold = FollowerView(following=False, arm_q_rad=rest, mode="HOLD")
    t, outs = _run(op, t, 3.0, hold)
    assert all(o.aligning for o in outs) and all(np.all(o.pedal_target_rad == 0.0) for o in outs)
    speeds = np.abs(np.diff([o.arm_q_rad for o in outs], axis=0)).max(axis=1) / DT
    assert speeds.max() <= OperatorConfig().align_speed_radps + 1e-9  # at a hand's pace, no jump
    assert np.abs(outs[-1].arm_q_rad - rest).max() < 1e-9
    assert op.align_events == 1 and outs[-1].step == "cruise forward"
    # The robot's state goes missing for a while (a starved host): still waiting, not back to the script.
    t, outs = _run(op, t, 1.0, None)
    assert all(o.aligning for o in outs) and np.abs(outs[-1].arm_q_rad - rest).max() < 1e-9
    # Engaged: the script resumes where it paused, moving from the followers' pose on, without a jump.
    teleop = FollowerView(following=True, arm_q_rad=rest, mode="TELEOP")
    t, outs = _run(op, t, 3.0, teleop)
    assert not any(o.aligning for o in outs)
    assert np.abs(outs[0].arm_q_rad - rest).max() < 0.01
    assert np.abs(outs[-1].arm_q_rad - ready).max() < 1e-6  # and on to the step's pose
    assert outs[-1].pedal_target_rad[0] > 0.0  # driving again


def test_a_watchdog_hold_in_the_middle_of_a_move_pauses_the_script_there() -> None:
    script = Script(
        "t",
        (
            Step("settle", 0.5, arms=POSES["home"]),
            Step("big move", 2.0, arms=POSES["wide"]),
            Step("drive", 10.0, twist=(0.2, 0.0, 0.0)),
        ),
    )
    op = ScriptedOperator(script, OperatorConfig(), PedalCueConfig(), q_start=POSES["home"])
    t, outs = _run(op, 0.0, 1.5, FollowerView(True, np.zeros(12), "TELEOP"))  # half way through the big move
    mid = outs[-1].arm_q_rad.copy()
    held = mid - 0.05  # where the followers stopped when the watchdog held them (they lag a little)
    t, outs = _run(op, t, 5.0, FollowerView(False, held, "HOLD"))
    assert np.abs(outs[-1].arm_q_rad - held).max() < 1e-9 and outs[-1].step == "big move"
    t, outs = _run(op, t, 0.5, FollowerView(True, held, "TELEOP"))
    assert outs[-1].step == "big move"  # the pause did not eat the step
    t, outs = _run(op, t, 4.0, FollowerView(True, held, "TELEOP"))
    assert np.abs(outs[-1].arm_q_rad - np.asarray(POSES["wide"])).max() < 1e-6


def test_alignment_can_be_switched_off() -> None:
    op = ScriptedOperator(SCRIPTS["cruise"], OperatorConfig(align_before_engage=False), PedalCueConfig())
    _, outs = _run(op, 0.0, 3.0, FollowerView(False, np.full(12, 0.3), "HOLD"))
    assert not any(o.aligning for o in outs)
    assert np.abs(outs[-1].arm_q_rad - np.asarray(POSES["ready"])).max() == pytest.approx(0.0, abs=1e-6)
