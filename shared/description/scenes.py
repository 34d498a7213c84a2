"""Scene registry: the environments the robot can be built into.

Each scene adds static and loose geometry to the world around a robot that starts at
``start_pose`` (world = odometry frame). Environment geoms are in the lidar's geom
group and collide with the robot. Names of documented positions are in ``landmarks``
(metres, world frame), so tests and experiments use the same numbers the geometry does.

* ``empty``: a floor.
* ``room``: a 5 m x 4 m room with walls, boxes, a bin, and a table (top at 0.75 m)
  with three small objects in front of the start pose, for the demo.
* ``corridor``: a 2 m wide lane along +x with obstacle faces at known x in front of
  the start pose and a 0.70 m passage, for the feedback on/off experiment.
* ``cube_transfer``: a table in reach of both arms with a 4 cm cube in front of the right arm
  (CubeTransfer; the task randomises the cube within the documented box at reset).
* ``cube_pick_place``: the same start table and cube, and a goal table 1.0 m to the robot's left
  with a marked 12 cm goal square (CubePickPlace: base motion and both arms).
* ``reflection_wall``: a stiff wall beside the right gripper, for force reflection under delay.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

from ..errors import ConfigError
from ..messages import Pose2D
from ._xml import env_box, free_body

_WALL_RGBA = (0.82, 0.80, 0.76, 1.0)
_WALL_T = 0.05  # wall half-thickness
_WALL_H = 0.5  # wall half-height (1 m walls)


@dataclass(frozen=True)
class Scene:
    """One registered environment."""

    name: str
    doc: str
    build: Callable[[ET.Element], None]
    start_pose: Pose2D = field(default_factory=Pose2D)
    landmarks: Mapping[str, float] = field(default_factory=lambda: MappingProxyType({}))
    #: The base stays where it starts whatever pushes on the robot (its wheels braked); base commands do nothing.
    base_braked: bool = False


def _build_empty(world: ET.Element) -> None:
    del world  # the floor is part of every scene


# --------------------------------------------------------------------------- room

ROOM = MappingProxyType(
    {
        "wall_x_min_m": -1.5,
        "wall_x_max_m": 3.5,
        "wall_y_min_m": -2.0,
        "wall_y_max_m": 2.0,
        "table_x_min_m": 1.0,
        "table_x_max_m": 1.6,
        "table_y_half_m": 0.5,
        "table_top_z_m": 0.75,
        "cube_x_m": 1.12,
        "cube_y_m": 0.20,
        "can_x_m": 1.12,
        "can_y_m": -0.20,
        "block_x_m": 1.25,
        "block_y_m": 0.0,
        "bin_x_m": 2.6,
        "bin_y_m": -1.4,
    }
)


def _walls(world: ET.Element, prefix: str, x0: float, x1: float, y0: float, y1: float) -> None:
    """Four walls whose inner faces are at x0, x1, y0, y1."""
    t, h = _WALL_T, _WALL_H
    cx, hx = 0.5 * (x0 + x1), 0.5 * (x1 - x0) + 2 * t
    cy, hy = 0.5 * (y0 + y1), 0.5 * (y1 - y0)
    env_box(world, f"{prefix}wall_back", (x0 - t, cy, h), (t, hy, h), _WALL_RGBA)
    env_box(world, f"{prefix}wall_front", (x1 + t, cy, h), (t, hy, h), _WALL_RGBA)
    env_box(world, f"{prefix}wall_right", (cx, y0 - t, h), (hx, t, h), _WALL_RGBA)
    env_box(world, f"{prefix}wall_left", (cx, y1 + t, h), (hx, t, h), _WALL_RGBA)


def _build_room(world: ET.Element) -> None:
    r = ROOM
    _walls(world, "room_", r["wall_x_min_m"], r["wall_x_max_m"], r["wall_y_min_m"], r["wall_y_max_m"])
    # Table: 0.6 x 1.0 m top at 0.75 m on four legs (the lidar, at 0.355 m, sees the legs).
    top_z, top_t = r["table_top_z_m"], 0.015
    x0, x1, yh = r["table_x_min_m"], r["table_x_max_m"], r["table_y_half_m"]
    wood = (0.55, 0.38, 0.22, 1.0)
    env_box(world, "table_top", (0.5 * (x0 + x1), 0.0, top_z - top_t), (0.5 * (x1 - x0), yh, top_t), wood)
    leg_h = 0.5 * (top_z - 2 * top_t)
    for i, (lx, ly) in enumerate(
        ((x0 + 0.04, -yh + 0.04), (x0 + 0.04, yh - 0.04), (x1 - 0.04, -yh + 0.04), (x1 - 0.04, yh - 0.04))
    ):
        env_box(world, f"table_leg{i}", (lx, ly, leg_h), (0.02, 0.02, leg_h), wood)
    # Objects on the table, in reach of the left arm, the right arm, and both.
    free_body(
        world,
        "cube",
        (r["cube_x_m"], r["cube_y_m"], top_z + 0.02),
        {"type": "box", "size": (0.02, 0.02, 0.02), "rgba": (0.85, 0.15, 0.12, 1.0)},
        0.05,
    )
    free_body(
        world,
        "can",
        (r["can_x_m"], r["can_y_m"], top_z + 0.05),
        {"type": "cylinder", "size": (0.03, 0.05), "rgba": (0.15, 0.35, 0.85, 1.0)},
        0.10,
    )
    free_body(
        world,
        "block",
        (r["block_x_m"], r["block_y_m"], top_z + 0.015),
        {"type": "box", "size": (0.025, 0.05, 0.015), "rgba": (0.2, 0.7, 0.25, 1.0)},
        0.06,
    )
    # A bin (open box) on the floor and three boxes of different heights.
    bx, by, bh, bt = r["bin_x_m"], r["bin_y_m"], 0.125, 0.01
    grey = (0.35, 0.35, 0.38, 1.0)
    env_box(world, "bin_floor", (bx, by, bt), (0.2, 0.15, bt), grey)
    env_box(world, "bin_wall0", (bx - 0.2 + bt, by, bh), (bt, 0.15, bh), grey)
    env_box(world, "bin_wall1", (bx + 0.2 - bt, by, bh), (bt, 0.15, bh), grey)
    env_box(world, "bin_wall2", (bx, by - 0.15 + bt, bh), (0.2, bt, bh), grey)
    env_box(world, "bin_wall3", (bx, by + 0.15 - bt, bh), (0.2, bt, bh), grey)
    cardboard = (0.72, 0.56, 0.36, 1.0)
    env_box(world, "box_a", (2.7, 1.35, 0.25), (0.25, 0.2, 0.25), cardboard)
    env_box(world, "box_b", (-0.9, 1.45, 0.3), (0.2, 0.2, 0.3), cardboard)
    env_box(world, "box_c", (0.6, -1.55, 0.2), (0.3, 0.15, 0.2), cardboard)


# --------------------------------------------------------------------------- corridor

CORRIDOR = MappingProxyType(
    {
        "side_wall_y_m": 1.0,
        "back_wall_x_m": -1.0,
        "box_left_face_x_m": 1.5,
        "box_left_depth_m": 0.4,
        "box_left_inner_y_m": 0.45,
        "passage_face_x_m": 2.5,
        "passage_exit_x_m": 2.9,
        "passage_half_gap_m": 0.35,
        "end_wall_x_m": 4.5,
    }
)


def _build_corridor(world: ET.Element) -> None:
    c = CORRIDOR
    y_w, x_back, x_end = c["side_wall_y_m"], c["back_wall_x_m"], c["end_wall_x_m"]
    _walls(world, "corridor_", x_back, x_end, -y_w, y_w)
    # Box on the left: its face toward the robot at x = 1.5, leaving the centre lane free.
    x0, d, yi = c["box_left_face_x_m"], c["box_left_depth_m"], c["box_left_inner_y_m"]
    env_box(
        world, "box_left", (x0 + 0.5 * d, 0.5 * (yi + y_w), 0.3), (0.5 * d, 0.5 * (y_w - yi), 0.3), (0.8, 0.45, 0.2, 1)
    )
    # Narrow passage: two blocks leave a 0.70 m gap (0.10 m each side of the 0.50 m base).
    p0, p1, g = c["passage_face_x_m"], c["passage_exit_x_m"], c["passage_half_gap_m"]
    half = (0.5 * (p1 - p0), 0.5 * (y_w - g), 0.3)
    env_box(world, "passage_left", (0.5 * (p0 + p1), 0.5 * (g + y_w), 0.3), half, (0.3, 0.5, 0.7, 1))
    env_box(world, "passage_right", (0.5 * (p0 + p1), -0.5 * (g + y_w), 0.3), half, (0.3, 0.5, 0.7, 1))


# --------------------------------------------------------------------------- policy tasks (docs/tasks.md)

TASK_TABLE = MappingProxyType(
    {
        "table_x_min_m": 0.45,
        "table_x_max_m": 1.05,
        "table_y_half_m": 0.45,
        "table_top_z_m": 0.75,
        "cube_half_m": 0.02,
        "cube_x_m": 0.62,  # nominal; reset samples x in [0.58, 0.66], y in [-0.26, -0.14]
        "cube_y_m": -0.20,
        "cube_x_range_m": 0.04,
        "cube_y_range_m": 0.06,
        "goal_table_x_m": 0.0,
        "goal_table_y_m": 1.0,
        "goal_table_half_m": 0.2,
        "goal_x_m": 0.0,
        "goal_y_m": 1.0,
        "goal_half_m": 0.06,
    }
)


def _task_table(world: ET.Element, prefix: str, cx: float, cy: float, hx: float, hy: float) -> None:
    top_z, top_t = TASK_TABLE["table_top_z_m"], 0.015
    wood = (0.55, 0.38, 0.22, 1.0)
    env_box(world, f"{prefix}table_top", (cx, cy, top_z - top_t), (hx, hy, top_t), wood)
    leg_h = 0.5 * (top_z - 2 * top_t)
    for i, (sx, sy) in enumerate(((-1, -1), (-1, 1), (1, -1), (1, 1))):
        lx, ly = cx + sx * (hx - 0.04), cy + sy * (hy - 0.04)
        env_box(world, f"{prefix}table_leg{i}", (lx, ly, leg_h), (0.02, 0.02, leg_h), wood)


def _task_cube(world: ET.Element) -> None:
    t = TASK_TABLE
    h = t["cube_half_m"]
    free_body(
        world,
        "cube",
        (t["cube_x_m"], t["cube_y_m"], t["table_top_z_m"] + h),
        {"type": "box", "size": (h, h, h), "rgba": (0.85, 0.15, 0.12, 1.0), "friction": (1.5, 0.01, 0.001)},
        0.05,
    )


def _build_cube_transfer(world: ET.Element) -> None:
    t = TASK_TABLE
    x0, x1 = t["table_x_min_m"], t["table_x_max_m"]
    _task_table(world, "", 0.5 * (x0 + x1), 0.0, 0.5 * (x1 - x0), t["table_y_half_m"])
    _task_cube(world)


def _build_cube_pick_place(world: ET.Element) -> None:
    _build_cube_transfer(world)
    t = TASK_TABLE
    g = t["goal_table_half_m"]
    _task_table(world, "goal_", t["goal_table_x_m"], t["goal_table_y_m"], g, g)
    # The goal square: a visual marker only (no collision), 1 mm above the goal table.
    ET.SubElement(
        world,
        "geom",
        {
            "name": "goal_marker",
            "type": "box",
            "pos": f"{t['goal_x_m']} {t['goal_y_m']} {t['table_top_z_m'] + 0.001}",
            "size": f"{t['goal_half_m']} {t['goal_half_m']} 0.001",
            "rgba": "0.2 0.8 0.3 0.6",
            "contype": "0",
            "conaffinity": "0",
            "group": "2",
        },
    )


# --------------------------------------------------------------------------- reflection wall

REFLECTION_WALL = MappingProxyType(
    {
        # The wall's face, 1.5 cm right of the right gripper at home (its outer side is at y = -0.25, 10 cm ahead
        # of joint 1's axis): turning joint 1 by about -0.12 rad brings the gripper against it.
        "wall_face_y_m": -0.265,
        "wall_x_min_m": 0.33,
        "wall_x_max_m": 0.70,
        "wall_z_min_m": 0.90,
        "wall_z_max_m": 1.15,
        "wall_timeconst_s": 0.002,  # MuJoCo solref time constant: a stiff contact (the default is 0.02)
    }
)


def _build_reflection_wall(world: ET.Element) -> None:
    w = REFLECTION_WALL
    x0, x1, z0, z1 = w["wall_x_min_m"], w["wall_x_max_m"], w["wall_z_min_m"], w["wall_z_max_m"]
    wall = env_box(
        world,
        "wall",
        (0.5 * (x0 + x1), w["wall_face_y_m"] - 0.15, 0.5 * (z0 + z1)),
        (0.5 * (x1 - x0), 0.15, 0.5 * (z1 - z0)),  # 30 cm thick: nothing pushed into it comes out the far side
        (0.70, 0.72, 0.78, 1.0),
    )
    # Its own contact parameters, not a mix with the robot's softer defaults (priority), and a hard impedance.
    wall.set("priority", "1")
    wall.set("solref", f"{w['wall_timeconst_s']} 1")
    wall.set("solimp", "0.99 0.999 0.001")


SCENES: dict[str, Scene] = {
    "empty": Scene("empty", "Floor only.", _build_empty),
    "room": Scene(
        "room",
        "5 m x 4 m room: walls, three boxes, a bin, a table (top 0.75 m, near edge x = 1.0 m) with a cube, "
        "a can and a block in reach once the base drives ~0.5 m forward.",
        _build_room,
        landmarks=ROOM,
    ),
    "corridor": Scene(
        "corridor",
        "2 m lane along +x: box face at x = 1.5 m (left side), 0.70 m passage from x = 2.5 to 2.9 m, "
        "end wall at x = 4.5 m.",
        _build_corridor,
        landmarks=CORRIDOR,
    ),
    "cube_transfer": Scene(
        "cube_transfer",
        "CubeTransfer: table (top 0.75 m, x = 0.45 to 1.05 m) in reach of both arms, 4 cm cube in front of the "
        "right arm.",
        _build_cube_transfer,
        landmarks=TASK_TABLE,
    ),
    "reflection_wall": Scene(
        "reflection_wall",
        "A stiff wall 1.5 cm right of the right gripper at home: turning the right arm's joint 1 by about "
        "-0.12 rad presses the gripper into it (force reflection under delay, docs/feedback.md); the base is "
        "braked.",
        _build_reflection_wall,
        landmarks=REFLECTION_WALL,
        base_braked=True,
    ),
    "cube_pick_place": Scene(
        "cube_pick_place",
        "CubePickPlace: the CubeTransfer table and cube, plus a goal table 1.0 m to the left with a 12 cm goal square.",
        _build_cube_pick_place,
        landmarks=TASK_TABLE,
    ),
}


def get_scene(name: str) -> Scene:
    """The registered scene ``name``; an unknown name lists the valid ones."""
    scene = SCENES.get(name)
    if scene is None:
        raise ConfigError(f"unknown scene {name!r}; valid scenes: {', '.join(sorted(SCENES))}")
    return scene
