"""Simulated policy tasks on the shared robot model: randomised resets and staged rewards (docs/tasks.md).

A task names its scene, its horizon, how a reset randomises the cube, and its staged reward
r_t in {0, 1, 2, 3, 4}: the *instantaneous* stage of the current MuJoCo state, read from contacts and the
cube's pose (as ACT's simulated tasks do). An episode succeeds when r_t reaches 4 within the horizon; the
cumulative reward is the sum of r_t over the episode's 50 Hz steps (tab:simulation's r).

The stage logic is a pure function of a few contact and pose facts (:class:`Facts`), so its rules are tested
directly; :func:`facts` reads those facts from a real MuJoCo model and state.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import mujoco
import numpy as np

from tripilot.shared.description.scenes import TASK_TABLE
from tripilot.shared.errors import ConfigError

LIFT_M = 0.05  # the cube's bottom this far above the table top counts as lifted


@dataclass(frozen=True)
class Facts:
    """What the staged rewards look at, from one simulation state."""

    right_touch: bool  # a right-gripper geom (gripper base or fingers) touches the cube
    left_touch: bool
    table_touch: bool  # the cube touches the start table
    goal_table_touch: bool  # the cube touches the goal table (CubePickPlace only)
    lift_m: float  # the cube's bottom above the table top
    goal_dist_m: float  # horizontal distance from the cube's centre to the goal square's centre


def transfer_stage(f: Facts) -> int:
    """CubeTransfer: right arm picks, hands to the left arm.

    1 right gripper touches the cube; 2 it is lifted (off the table, >= 5 cm) in the right gripper;
    3 the left gripper touches it too while it is off the table; 4 only the left gripper holds it, off the
    table and lifted.
    """
    off = not f.table_touch
    lifted = off and f.lift_m >= LIFT_M
    if f.left_touch and not f.right_touch and lifted:
        return 4
    if f.left_touch and f.right_touch and off:
        return 3
    if f.right_touch and lifted:
        return 2
    if f.right_touch:
        return 1
    return 0


def pick_place_stage(f: Facts) -> int:
    """CubePickPlace: pick from the start table, carry (base motion), place inside the goal square.

    1 either gripper touches the cube; 2 it is lifted (off both tables, >= 5 cm) in a gripper;
    3 it is carried within 0.15 m (horizontally) of the goal centre while held off the tables;
    4 it rests on the goal table inside the goal square, released by both grippers.
    """
    held = f.right_touch or f.left_touch
    inside = f.goal_dist_m <= TASK_TABLE["goal_half_m"]
    if f.goal_table_touch and inside and not held:
        return 4
    off = not f.table_touch and not f.goal_table_touch
    if held and off and f.goal_dist_m <= 0.15:
        return 3
    if held and off and f.lift_m >= LIFT_M:
        return 2
    if held:
        return 1
    return 0


class _Ids:
    """Geom sets of one model: cube, each gripper (gripper base and fingers), each table top."""

    def __init__(self, m: mujoco.MjModel) -> None:
        self.cube = m.geom("cube").id
        self.cube_body = m.body("cube").id
        self.table = m.geom("table_top").id
        try:
            self.goal_table: int | None = m.geom("goal_table_top").id
        except KeyError:
            self.goal_table = None
        self.gripper: dict[str, set[int]] = {}
        for side in ("left", "right"):
            roots = {m.body(f"{side}_{name}").id for name in ("gripper_base", "finger1", "finger2")}
            self.gripper[side] = {g for g in range(m.ngeom) if int(m.geom_bodyid[g]) in roots}


_IDS: dict[int, _Ids] = {}


def facts(m: mujoco.MjModel, d: mujoco.MjData) -> Facts:
    ids = _IDS.get(id(m))
    if ids is None:
        ids = _IDS[id(m)] = _Ids(m)
    touching: set[int] = set()
    for i in range(d.ncon):
        c = d.contact[i]
        g1, g2 = int(c.geom1), int(c.geom2)
        if g1 == ids.cube:
            touching.add(g2)
        elif g2 == ids.cube:
            touching.add(g1)
    pos = d.xpos[ids.cube_body]
    t = TASK_TABLE
    return Facts(
        right_touch=bool(touching & ids.gripper["right"]),
        left_touch=bool(touching & ids.gripper["left"]),
        table_touch=ids.table in touching,
        goal_table_touch=ids.goal_table is not None and ids.goal_table in touching,
        lift_m=float(pos[2] - t["cube_half_m"] - t["table_top_z_m"]),
        goal_dist_m=float(np.hypot(pos[0] - t["goal_x_m"], pos[1] - t["goal_y_m"])),
    )


def randomise_cube(m: mujoco.MjModel, d: mujoco.MjData, rng: np.random.Generator) -> tuple[float, float]:
    """Put the cube at a random spot of the documented box on the start table, at rest; returns (x, y)."""
    t = TASK_TABLE
    x = t["cube_x_m"] + rng.uniform(-1, 1) * t["cube_x_range_m"]
    y = t["cube_y_m"] + rng.uniform(-1, 1) * t["cube_y_range_m"]
    yaw = rng.uniform(-0.4, 0.4)
    adr = int(m.jnt_qposadr[m.joint("cube").id])
    vadr = int(m.jnt_dofadr[m.joint("cube").id])
    d.qpos[adr : adr + 7] = (x, y, t["table_top_z_m"] + t["cube_half_m"], np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2))
    d.qvel[vadr : vadr + 6] = 0.0
    mujoco.mj_forward(m, d)
    return float(x), float(y)


@dataclass(frozen=True)
class Task:
    name: str
    scene: str
    horizon_s: float
    stage: Callable[[Facts], int]
    doc: str

    def reward(self, m: mujoco.MjModel, d: mujoco.MjData) -> int:
        return self.stage(facts(m, d))


TASKS: dict[str, Task] = {
    "cube_transfer": Task("cube_transfer", "cube_transfer", 20.0, transfer_stage, transfer_stage.__doc__ or ""),
    "cube_pick_place": Task(
        "cube_pick_place", "cube_pick_place", 40.0, pick_place_stage, pick_place_stage.__doc__ or ""
    ),
}


def get_task(name: str) -> Task:
    task = TASKS.get(name)
    if task is None:
        raise ConfigError(f"unknown task {name!r}; valid tasks: {', '.join(sorted(TASKS))}")
    return task
