"""The scripted demonstrators, played straight into the simulated robot (no network).

The plan drives the followers with the robot service's own MIT gains at 50 Hz, as the station's commands
would, and the base through the demonstrator's pose servo; the staged reward read from MuJoCo says whether
the cube changed hands (CubeTransfer) or reached the goal square (CubePickPlace). A plan that never closes
the right gripper must fail, and so must a pick-place whose base never moves: the reward is not a formality.
"""

from __future__ import annotations

import contextlib
from dataclasses import replace

import numpy as np
import pytest

from tripilot.services.policy.demonstrators import (
    CLOSED_M,
    OPEN_M,
    Plan,
    base_twist,
    cube_pick_place,
    cube_transfer,
    get_demonstrator,
)
from tripilot.services.robot.backend import ArmTargets
from tripilot.services.robot.mujoco_backend import MujocoBackend, MujocoBackendConfig
from tripilot.services.robot.service import FollowerGains
from tripilot.services.robot.sim_tasks import get_task
from tripilot.shared import messages as m
from tripilot.shared.errors import ConfigError

pytestmark = pytest.mark.slow


def _play(plan: Plan | None, seed: int, task: str = "cube_transfer", base: bool = True) -> list[int]:
    """Reset the cube from ``seed``, play the plan (made for that pose unless given), return r_t at 50 Hz.
    ``base=False``: the foot stays off the pedal."""
    gains = FollowerGains()
    with MujocoBackend(MujocoBackendConfig(scene=task, cameras_enabled=False)) as b:
        b.task_reset(seed)
        x, y, _, yaw = b.cube_pose()
        plan = plan or get_demonstrator(task)(x, y, yaw)
        q0 = b.read().arm_q_rad
        g0 = np.full(2, OPEN_M)
        rewards, prev = [], None
        look_s = plan.ends_s()[[w.label for w in plan.waypoints].index(plan.look_after)] if plan.look_after else -1.0
        for k in range(round((plan.duration_s + 1.0) * 50)):
            if plan.refine is not None and abs(k / 50 - look_s) < 1e-9:  # where the cube really is, as collect does
                cx, cy, cz, _ = b.cube_pose()
                with contextlib.suppress(ConfigError):  # out of reach: collect keeps the plan, and so does this
                    plan = plan.refine(np.array([cx, cy, cz]))
            q, g, _ = plan.sample(k / 50, q0, g0)
            dq = np.zeros(12) if prev is None else (q - prev) * 50
            prev = q
            b.write_arms(
                ArmTargets(
                    q_rad=q,
                    dq_radps=dq,
                    kp=np.full(12, gains.kp),
                    kd=np.full(12, gains.kd),
                    tau_ff_nm=np.zeros(12),
                    gripper_m=g,
                )
            )
            if base and plan.moves_base:
                pose = b.read().base_pose
                twist = base_twist(*plan.base_sample(k / 50), (pose.x_m, pose.y_m, pose.yaw_rad))
                b.write_base(m.Twist2D.from_array(twist))
            b.step_n(20)
            rewards.append(b.read().task_reward)
    return rewards


@pytest.mark.parametrize("seed", [0, 5, 11])
def test_the_scripted_transfer_hands_the_cube_over(seed: int) -> None:
    r = _play(None, seed)
    assert max(r) == 4, f"stages reached: {sorted(set(r))}"
    first = {stage: r.index(stage) for stage in range(1, 5)}
    assert first[1] < first[2] < first[3] < first[4], f"stages out of order: {first}"
    assert r[-1] == 4, "the left arm still holds the cube up at the end"


@pytest.mark.parametrize("seed", [0, 7])
def test_the_scripted_pick_place_carries_the_cube_to_the_goal_square(seed: int) -> None:
    r = _play(None, seed, "cube_pick_place")
    assert max(r) == 4, f"stages reached: {sorted(set(r))}"
    first = {stage: r.index(stage) for stage in range(1, 5)}
    assert first[1] < first[2] < first[3] < first[4], f"stages out of order: {first}"
    assert r[-1] == 4, "the cube did not stay in the goal square"


def test_a_pick_place_whose_base_never_moves_never_reaches_the_goal() -> None:
    assert max(_play(None, 0, "cube_pick_place", base=False)) <= 2


def test_the_base_goes_back_to_its_start_pose_on_a_task_reset() -> None:
    with MujocoBackend(MujocoBackendConfig(scene="cube_pick_place", cameras_enabled=False)) as b:
        for _ in range(100):
            b.write_base(m.Twist2D(vx_mps=-0.3, vy_mps=0.2))
            b.step_n(20)
        moved = b.read().base_pose
        assert moved.x_m < -0.2 and moved.y_m > 0.1
        b.task_reset(1)
        b.step_n(20)
        pose, twist = b.read().base_pose, b.read().base_twist
        assert abs(pose.x_m) < 1e-3 and abs(pose.y_m) < 1e-3 and abs(pose.yaw_rad) < 1e-3
        assert abs(twist.vx_mps) < 1e-3 and abs(twist.vy_mps) < 1e-3


def test_a_plan_that_never_grips_reaches_no_stage_past_touching() -> None:
    with MujocoBackend(MujocoBackendConfig(scene="cube_transfer", cameras_enabled=False)) as b:
        b.task_reset(0)
        x, y, _, yaw = b.cube_pose()
    plan = cube_transfer(x, y, yaw)
    open_right = Plan(plan.task, tuple(replace(w, gripper_m=(w.gripper_m[0], OPEN_M)) for w in plan.waypoints))
    assert any(w.gripper_m[1] == CLOSED_M for w in plan.waypoints)
    assert max(_play(open_right, 0)) <= 1


def test_plans_cover_the_whole_reset_box_and_unknown_tasks_are_named() -> None:
    rng = np.random.default_rng(3)
    for _ in range(8):
        pose = (0.62 + rng.uniform(-0.04, 0.04), -0.20 + rng.uniform(-0.06, 0.06), rng.uniform(-0.4, 0.4))
        for task, demo in (("cube_transfer", cube_transfer), ("cube_pick_place", cube_pick_place)):
            plan = demo(*pose)
            assert plan.duration_s < get_task(task).horizon_s
            assert all(abs(v) < 3.2 for w in plan.waypoints for v in w.q_rad)
    with pytest.raises(ConfigError, match=r"no scripted demonstrator for task .stack.*cube_transfer"):
        get_demonstrator("stack")
