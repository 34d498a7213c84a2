"""Scripted demonstrators for the simulated policy tasks (docs/tasks.md): what a skilled operator does.

A demonstrator turns a task's reset (the cube's pose, which a demonstrator may know: it stands in for a
person who sees the table) into a :class:`Plan`: timed joint-space waypoints for both leader arms and
grippers, solved with the arms' Pinocchio kinematics. ``tripilot collect`` plays a plan into the station's
operator input, so the station moves its leader arms and the followers track them through the real
station -> robot path; the recorded efforts are the followers' own.

CubeTransfer, as ACT's scripted transfer does it: the right gripper comes down on the cube, closes,
lifts and turns the cube towards the left arm at a meeting point over the table; the left gripper comes in
horizontally from its side, closes on the two free faces, the right gripper opens and backs away, and
the left arm lifts the cube away.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from tripilot.shared import description as desc
from tripilot.shared.description.scenes import TASK_TABLE
from tripilot.shared.dynamics import ArmModel
from tripilot.shared.errors import ConfigError

OPEN_M = 0.07  # full stroke: fingers 35 mm from the centre, clear of a 4 cm cube
CLOSED_M = 0.0  # commanded shut: the fingers stop on the cube and squeeze with the servo's force limit
# The TCP this far past the cube's centre along the approach (negative: short of it; the pads end 16 mm past
# the TCP): on the table the fingertips must clear the table top by a tracking error, in the air the grasp
# can be deeper.
_PICK_DEPTH_M = -0.004
_HANDOVER_DEPTH_M = 0.012
_PICK_TILT_RAD = 0.8
_APPROACH_M = np.array([0.0, 0.0, 0.10])  # over the cube before going down, and the lift
_NEAR_RAD = 1.2  # a short straight move changes no joint by more than this (j4 and j6 trade off near j5 = 0)
_MEET_M = np.array([0.50, 0.0, 0.92])  # where the cube changes hands (world frame at the reset pose)
_MEET_TURN_RAD = 0.6
_MEET_PITCH_RAD = 0.8
_LOOK_AFTER = "to the meeting point"  # where the left arm's grasp is solved again for the cube's real position
_LEFT_LIFT_M = np.array([0.0, 0.04, 0.06])


@dataclass(frozen=True)
class Waypoint:
    """Arrive at ``q_rad`` (left joints 1-6, right joints 1-6) with ``gripper_m`` (left, right) after ``move_s``."""

    label: str
    move_s: float
    q_rad: tuple[float, ...]
    gripper_m: tuple[float, float]
    settle: bool = False  # before going on, wait until the followers are there (a person watches the gripper)


@dataclass(frozen=True)
class Plan:
    """Waypoints joined by minimum-jerk moves in joint space; grippers move linearly over each segment."""

    task: str
    waypoints: tuple[Waypoint, ...]
    #: After this waypoint a demonstrator looks where the object really is and calls ``refine`` with its
    #: centre (world frame): the rest of the plan is solved again for it, as a person adjusts the second
    #: hand to where the first one really holds the cube.
    look_after: str = ""
    refine: Callable[[np.ndarray], Plan] | None = field(default=None, compare=False, repr=False)

    @property
    def duration_s(self) -> float:
        return sum(w.move_s for w in self.waypoints)

    def ends_s(self) -> list[float]:
        """Each waypoint's arrival time from the plan's start."""
        out, t = [], 0.0
        for w in self.waypoints:
            t += w.move_s
            out.append(t)
        return out

    def scaled(self, pace: float) -> Plan:
        """The same plan, every move ``pace`` times as long (a refined plan keeps that pace)."""
        if pace == 1.0:
            return self
        refine = self.refine
        return replace(
            self,
            waypoints=tuple(replace(w, move_s=w.move_s * pace) for w in self.waypoints),
            refine=None if refine is None else (lambda centre: refine(centre).scaled(pace)),
        )

    def sample(self, t_s: float, q_start: np.ndarray, gripper_start: np.ndarray) -> tuple[np.ndarray, np.ndarray, str]:
        """The leader targets ``t_s`` after the plan starts from ``q_start``; after the end, the last waypoint."""
        q0, g0 = np.asarray(q_start, dtype=np.float64), np.asarray(gripper_start, dtype=np.float64)
        t = max(0.0, t_s)
        for w in self.waypoints:
            q1, g1 = np.asarray(w.q_rad), np.asarray(w.gripper_m)
            if t < w.move_s:
                s = t / w.move_s
                mj = s**3 * (10.0 - 15.0 * s + 6.0 * s * s)
                return q0 + mj * (q1 - q0), g0 + s * (g1 - g0), w.label
            t -= w.move_s
            q0, g0 = q1, g1
        return q0, g0, self.waypoints[-1].label


def _rot(z: np.ndarray, y: np.ndarray) -> np.ndarray:
    """A TCP rotation with approach axis ``z`` and finger axis ``y`` (both unit, orthogonal)."""
    z = z / np.linalg.norm(z)
    y = y - z * float(y @ z)
    y = y / np.linalg.norm(y)
    return np.column_stack([np.cross(y, z), y, z])


class _Arm:
    def __init__(self, side: str) -> None:
        self.model = ArmModel(OPEN_M)
        self.origin = np.asarray(desc.ROBOT.mount(side).pos_m, dtype=np.float64)
        self.side = side

    def ik(self, p_world: np.ndarray, R: np.ndarray, q0: np.ndarray, what: str, near: bool = False) -> np.ndarray:
        """A joint solution for a TCP pose; ``near`` keeps it on ``q0``'s branch (a short straight move, no
        wrist flip on the way)."""
        q, ok = self.model.ik(np.asarray(p_world) - self.origin, R, q0, iters=200, restarts=0 if near else 6)
        if ok and near and float(np.max(np.abs(q - q0))) > _NEAR_RAD:
            ok = False
        if not ok:
            raise ConfigError(f"cube_transfer demonstrator: no {self.side}-arm solution for {what} at {p_world}")
        return q


def _down(fingers: np.ndarray, tilt_rad: float) -> np.ndarray:
    """A top-down TCP rotation, fingers along ``fingers`` (horizontal), the approach tilted forward by ``tilt_rad``.

    The PiPER's wrist (joint 5 within +-1.22 rad) cannot point straight down over the table, so the
    gripper comes down pitched forward, as a person holding a leader arm does.
    """
    forward = np.cross(fingers, [0.0, 0.0, 1.0])
    if forward[0] < 0.0:
        forward = -forward
    return _rot(-math.cos(tilt_rad) * np.array([0.0, 0.0, 1.0]) + math.sin(tilt_rad) * forward, fingers)


def cube_transfer(cube_x_m: float, cube_y_m: float, cube_yaw_rad: float, *, pace: float = 1.0) -> Plan:
    """The CubeTransfer demonstration for a cube at (x, y, yaw) on the table (world = base frame at reset)."""
    t = TASK_TABLE
    right, left = _Arm("right"), _Arm("left")
    ready = np.asarray(desc.PIPER.q_ready_rad, dtype=np.float64)
    # Grasp across the pair of the cube's faces nearest the world y axis (a cube is 90-degree symmetric).
    yaw = (cube_yaw_rad + math.pi / 4) % (math.pi / 2) - math.pi / 4
    cube = np.array([cube_x_m, cube_y_m, t["table_top_z_m"] + t["cube_half_m"]])
    # The fingers close along +-f alike: take the grasp whose wrist turns least from the ready pose.
    best: tuple[float, np.ndarray, np.ndarray] | None = None
    for sign in (1.0, -1.0):
        R = _down(sign * np.array([-math.sin(yaw), math.cos(yaw), 0.0]), _PICK_TILT_RAD)
        g_pos = cube + R[:, 2] * _PICK_DEPTH_M
        try:  # down from a solution above the cube (away from the wrist singularity), else up from the grasp
            q_above = right.ik(g_pos + _APPROACH_M, R, ready, "the approach")
            q = right.ik(g_pos, R, q_above, "the grasp", near=True)
        except ConfigError:
            try:
                q = right.ik(g_pos, R, ready, "the grasp")
                q_above = right.ik(g_pos + _APPROACH_M, R, q, "the approach", near=True)
            except ConfigError:
                continue
        turn = float(np.max(np.abs(q - ready)[3:]))
        if best is None or turn < best[0]:
            best = (turn, q, q_above)
    if best is None:
        raise ConfigError(f"cube_transfer demonstrator: no right-arm grasp for a cube at ({cube_x_m}, {cube_y_m})")
    _, r_grasp, r_above = best
    r_lift = r_above
    # The meeting point: the right gripper holds the cube with its fingers along f, a horizontal direction
    # turned _MEET_TURN_RAD from +y towards -x; the left gripper comes in along -f, pitched down, and closes on
    # the two faces the right fingers leave free (its fingers straddle the right finger on the near face).
    f = np.array([-math.sin(_MEET_TURN_RAD), math.cos(_MEET_TURN_RAD), 0.0])
    R_r_meet = _down(f, _PICK_TILT_RAD)
    z_left = -math.cos(_MEET_PITCH_RAD) * f - math.sin(_MEET_PITCH_RAD) * np.array([0.0, 0.0, 1.0])
    R_l_meet = _rot(z_left, np.cross(f, [0.0, 0.0, 1.0]))
    r_meet = right.ik(_MEET_M + R_r_meet[:, 2] * _PICK_DEPTH_M, R_r_meet, r_lift, "the meeting point")
    l_approach = left.ik(_MEET_M - z_left * 0.10, R_l_meet, ready, "the handover approach")
    r_back = right.ik(_MEET_M - R_r_meet[:, 2] * 0.10, R_r_meet, r_meet, "backing away", near=True)

    def wp(
        label: str, move_s: float, lq: np.ndarray, rq: np.ndarray, lg: float, rg: float, settle: bool = False
    ) -> Waypoint:
        return Waypoint(label, move_s * pace, tuple(float(v) for v in np.concatenate([lq, rq])), (lg, rg), settle)

    def build(centre: np.ndarray) -> Plan:
        """The plan with the left arm's grasp and lift solved for the cube at ``centre`` (world, m)."""
        l_grasp = left.ik(centre + z_left * _HANDOVER_DEPTH_M, R_l_meet, l_approach, "the handover grasp", near=True)
        l_lift = left.ik(
            centre + z_left * _HANDOVER_DEPTH_M + _LEFT_LIFT_M, R_l_meet, l_grasp, "the final lift", near=True
        )
        o, c = OPEN_M, CLOSED_M
        return Plan(
            "cube_transfer",
            (
                wp("over the cube", 2.5, ready, r_above, o, o, True),
                wp("down to the cube", 1.5, ready, r_grasp, o, o, True),
                wp("close the right gripper", 1.0, ready, r_grasp, o, c),
                wp("lift", 1.5, ready, r_lift, o, c),
                wp("to the meeting point", 2.5, l_approach, r_meet, o, c, True),
                wp("left gripper in", 1.5, l_grasp, r_meet, o, c, True),
                wp("close the left gripper", 1.0, l_grasp, r_meet, c, c),
                wp("open the right gripper", 1.0, l_grasp, r_meet, c, o),
                wp("right gripper away", 1.5, l_grasp, r_back, c, o),
                wp("lift with the left", 2.0, l_lift, r_back, c, o),
            ),
            look_after=_LOOK_AFTER,
            refine=build,
        )

    return build(_MEET_M)


#: Task name -> demonstrator(cube x, cube y, cube yaw) -> Plan.
DEMONSTRATORS: dict[str, Callable[[float, float, float], Plan]] = {"cube_transfer": cube_transfer}


def get_demonstrator(task: str) -> Callable[[float, float, float], Plan]:
    demo = DEMONSTRATORS.get(task)
    if demo is None:
        raise ConfigError(f"no scripted demonstrator for task {task!r}; demonstrators: {', '.join(DEMONSTRATORS)}")
    return demo
