"""Simulated policy tasks: staged-reward rules, and the facts they read from a real MuJoCo state."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from tripilot.services.robot.sim_tasks import LIFT_M, TASKS, Facts, facts, get_task, pick_place_stage, randomise_cube
from tripilot.services.robot.sim_tasks import transfer_stage as stage
from tripilot.shared import description as desc
from tripilot.shared.description.scenes import TASK_TABLE
from tripilot.shared.errors import ConfigError

REST = Facts(False, False, True, False, 0.0, 1.3)


def _f(**kw) -> Facts:
    return Facts(**{**REST.__dict__, **kw})


def test_transfer_stages() -> None:
    assert stage(REST) == 0
    assert stage(_f(right_touch=True)) == 1, "touched, still on the table"
    assert stage(_f(right_touch=True, table_touch=False, lift_m=0.03)) == 1, "off the table but not 5 cm up"
    assert stage(_f(right_touch=True, table_touch=False, lift_m=0.08)) == 2
    assert stage(_f(right_touch=True, left_touch=True, table_touch=False, lift_m=0.08)) == 3
    assert stage(_f(left_touch=True, table_touch=False, lift_m=0.08)) == 4, "transferred and lifted"
    assert stage(_f(left_touch=True, table_touch=False, lift_m=0.01)) == 0, "left holds it low: not yet"
    assert stage(_f(left_touch=True)) == 0, "the left arm touching it on the table is no progress"


def test_pick_place_stages() -> None:
    s = pick_place_stage
    assert s(REST) == 0
    assert s(_f(left_touch=True)) == 1
    assert s(_f(right_touch=True, table_touch=False, lift_m=0.1)) == 2
    assert s(_f(right_touch=True, table_touch=False, lift_m=0.1, goal_dist_m=0.1)) == 3
    placed = _f(table_touch=False, goal_table_touch=True, goal_dist_m=0.03)
    assert s(placed) == 4
    assert s(_f(table_touch=False, goal_table_touch=True, goal_dist_m=0.09)) == 0, "outside the goal square"
    assert s(_f(right_touch=True, table_touch=False, goal_table_touch=True, goal_dist_m=0.03)) == 1, "not released"


@pytest.mark.parametrize("name", sorted(TASKS))
def test_task_scene_rewards_from_mujoco(name: str) -> None:
    task = get_task(name)
    m = mujoco.MjModel.from_xml_string(desc.robot_mjcf(task.scene))
    d = mujoco.MjData(m)
    rng = np.random.default_rng(0)
    t = TASK_TABLE
    for _ in range(5):
        x, y = randomise_cube(m, d, rng)
        assert abs(x - t["cube_x_m"]) <= t["cube_x_range_m"] and abs(y - t["cube_y_m"]) <= t["cube_y_range_m"]
    mujoco.mj_step(m, d, 200)  # the cube settles on the table
    f = facts(m, d)
    assert f.table_touch and not f.right_touch and abs(f.lift_m) < 0.005
    assert task.reward(m, d) == 0
    # Put the cube into the right gripper's finger, well above the table: touched and lifted.
    adr = int(m.jnt_qposadr[m.joint("cube").id])
    d.qpos[adr : adr + 3] = d.xpos[m.body("right_finger1").id]
    mujoco.mj_forward(m, d)
    f = facts(m, d)
    assert f.right_touch and not f.left_touch and not f.table_touch and f.lift_m > LIFT_M
    assert task.reward(m, d) == 2
    with pytest.raises(ConfigError, match="valid tasks"):
        get_task("cube_juggle")
