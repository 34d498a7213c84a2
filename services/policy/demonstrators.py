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

CubePickPlace: the same right-arm grasp and lift; then the base (the operator's foot on the pedal) backs
away from the start table and slides left along the goal table's near edge, and the right arm sets the cube
down in the goal square, opens and lifts clear. Base targets are poses the foot servos the base to
(:func:`base_twist`), as a person watching the robot steers it.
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


#: Where the base servo counts a base waypoint as reached (position m, heading rad).
BASE_TOL_M, BASE_TOL_RAD = 0.015, 0.02
_BASE_GAIN_PER_S = 2.0  # pose error -> corrective velocity
_BASE_V_MPS, _BASE_W_RADPS = 0.3, 0.5  # the foot's top speeds while carrying a cube


@dataclass(frozen=True)
class Waypoint:
    """Arrive at ``q_rad`` (left joints 1-6, right joints 1-6) with ``gripper_m`` (left, right) after ``move_s``;
    with ``base``, the base at that pose (x m, y m, yaw rad; world frame at the reset pose) too."""

    label: str
    move_s: float
    q_rad: tuple[float, ...]
    gripper_m: tuple[float, float]
    settle: bool = False  # before going on, wait until the followers (and the base) are there
    base: tuple[float, float, float] | None = None  # None: where the previous waypoint left it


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

    @property
    def moves_base(self) -> bool:
        return any(w.base is not None for w in self.waypoints)

    def base_sample(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """The base's reference pose and velocity (world frame) ``t_s`` after the start: minimum-jerk moves
        from the start pose (0, 0, 0) to each waypoint's ``base``."""
        b0 = np.zeros(3)
        t = max(0.0, t_s)
        for w in self.waypoints:
            b1 = b0 if w.base is None else np.asarray(w.base, dtype=np.float64)
            if t < w.move_s:
                s = t / w.move_s
                mj = s**3 * (10.0 - 15.0 * s + 6.0 * s * s)
                dmj = 30.0 * s * s * (1.0 - s) ** 2 / w.move_s
                return b0 + mj * (b1 - b0), dmj * (b1 - b0)
            t -= w.move_s
            b0 = b1
        return b0, np.zeros(3)


def base_twist(ref: np.ndarray, ref_vel: np.ndarray, pose: tuple[float, float, float]) -> tuple[float, float, float]:
    """The base twist (base frame) that follows a reference pose and velocity (world frame) from ``pose``."""
    x, y, yaw = pose
    err = np.asarray(ref, dtype=np.float64) - (x, y, yaw)
    err[2] = (err[2] + math.pi) % (2.0 * math.pi) - math.pi
    v = np.asarray(ref_vel, dtype=np.float64) + _BASE_GAIN_PER_S * err
    c, s = math.cos(yaw), math.sin(yaw)
    vx, vy = c * v[0] + s * v[1], -s * v[0] + c * v[1]
    speed = math.hypot(vx, vy)
    if speed > _BASE_V_MPS:
        vx, vy = vx * _BASE_V_MPS / speed, vy * _BASE_V_MPS / speed
    return vx, vy, max(-_BASE_W_RADPS, min(_BASE_W_RADPS, float(v[2])))


def base_reached(target: tuple[float, float, float], pose: tuple[float, float, float]) -> bool:
    dyaw = (target[2] - pose[2] + math.pi) % (2.0 * math.pi) - math.pi
    return math.hypot(target[0] - pose[0], target[1] - pose[1]) <= BASE_TOL_M and abs(dyaw) <= BASE_TOL_RAD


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

    def ik(
        self,
        p_world: np.ndarray,
        R: np.ndarray,
        q0: np.ndarray,
        what: str,
        near: bool = False,
        base_xy: np.ndarray | None = None,
    ) -> np.ndarray:
        """A joint solution for a TCP pose; ``near`` keeps it on ``q0``'s branch (a short straight move, no
        wrist flip on the way). ``base_xy``: the base has moved there from the reset pose (heading unchanged)."""
        p_base = np.asarray(p_world, dtype=np.float64) - self.origin
        if base_xy is not None:
            p_base[:2] -= base_xy
        q, ok = self.model.ik(p_base, R, q0, iters=200, restarts=0 if near else 6)
        if ok and near and float(np.max(np.abs(q - q0))) > _NEAR_RAD:
            ok = False
        if not ok:
            raise ConfigError(f"demonstrator: no {self.side}-arm solution for {what} at {p_world}")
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


def _right_grasp(right: _Arm, cube_x_m: float, cube_y_m: float, cube_yaw_rad: float) -> tuple[np.ndarray, ...]:
    """The right arm's top-down grasp of the cube on the start table: (grasp, above it, TCP rotation)."""
    t = TASK_TABLE
    ready = np.asarray(desc.PIPER.q_ready_rad, dtype=np.float64)
    # Grasp across the pair of the cube's faces nearest the world y axis (a cube is 90-degree symmetric).
    yaw = (cube_yaw_rad + math.pi / 4) % (math.pi / 2) - math.pi / 4
    cube = np.array([cube_x_m, cube_y_m, t["table_top_z_m"] + t["cube_half_m"]])
    # The fingers close along +-f alike: take the grasp whose wrist turns least from the ready pose.
    best: tuple[float, np.ndarray, np.ndarray, np.ndarray] | None = None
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
            best = (turn, q, q_above, R)
    if best is None:
        raise ConfigError(f"demonstrator: no right-arm grasp for a cube at ({cube_x_m}, {cube_y_m})")
    return best[1], best[2], best[3]


def _waypoint(pace: float):  # type: ignore[no-untyped-def]
    def wp(
        label: str,
        move_s: float,
        lq: np.ndarray,
        rq: np.ndarray,
        lg: float,
        rg: float,
        settle: bool = False,
        base: tuple[float, float, float] | None = None,
    ) -> Waypoint:
        q = tuple(float(v) for v in np.concatenate([lq, rq]))
        return Waypoint(label, move_s * pace, q, (lg, rg), settle, base)

    return wp


def _pick(wp, ready: np.ndarray, r_grasp: np.ndarray, r_above: np.ndarray) -> tuple[Waypoint, ...]:  # type: ignore[no-untyped-def]
    """The right arm over the cube, down, closed on it and back up (the left arm at ``ready``)."""
    o, c = OPEN_M, CLOSED_M
    return (
        wp("over the cube", 2.5, ready, r_above, o, o, True),
        wp("down to the cube", 1.5, ready, r_grasp, o, o, True),
        wp("close the right gripper", 1.0, ready, r_grasp, o, c),
        wp("lift", 1.5, ready, r_above, o, c),
    )


def cube_transfer(cube_x_m: float, cube_y_m: float, cube_yaw_rad: float, *, pace: float = 1.0) -> Plan:
    """The CubeTransfer demonstration for a cube at (x, y, yaw) on the table (world = base frame at reset)."""
    right, left = _Arm("right"), _Arm("left")
    ready = np.asarray(desc.PIPER.q_ready_rad, dtype=np.float64)
    r_grasp, r_above, _ = _right_grasp(right, cube_x_m, cube_y_m, cube_yaw_rad)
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

    wp = _waypoint(pace)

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
                *_pick(wp, ready, r_grasp, r_lift),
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


#: Where CubePickPlace's base stops in front of the goal table (world frame at reset): backed away from the
#: start table until its front (0.369 m ahead of its centre) is 4 cm short of the goal table's near edge, then
#: slid left until the right arm's mount is 0.2 m left of the goal centre, as the cube started right of it.
_PP_BACK_X_M = TASK_TABLE["goal_table_x_m"] - TASK_TABLE["goal_table_half_m"] - desc.ROBOT.base.footprint.x_max_m - 0.04
_PP_BASE_Y_M = TASK_TABLE["goal_y_m"] - desc.ROBOT.mount("right").pos_m[1]
_PP_SET_DOWN_M = 0.006  # released this far above the goal table top


def cube_pick_place(cube_x_m: float, cube_y_m: float, cube_yaw_rad: float, *, pace: float = 1.0) -> Plan:
    """The CubePickPlace demonstration: right-arm pick, base to the goal table, place in the goal square."""
    t = TASK_TABLE
    right = _Arm("right")
    ready = np.asarray(desc.PIPER.q_ready_rad, dtype=np.float64)
    r_grasp, r_lift, R = _right_grasp(right, cube_x_m, cube_y_m, cube_yaw_rad)
    back = (_PP_BACK_X_M, 0.0, 0.0)
    there = (_PP_BACK_X_M, _PP_BASE_Y_M, 0.0)
    base_xy = np.array(there[:2])
    place_centre = np.array([t["goal_x_m"], t["goal_y_m"], t["table_top_z_m"] + t["cube_half_m"] + _PP_SET_DOWN_M])
    place = place_centre + R[:, 2] * _PICK_DEPTH_M  # the TCP, with the cube where the grasp put it
    r_over = right.ik(place + _APPROACH_M, R, r_lift, "over the goal", base_xy=base_xy)
    over_centre = place_centre + _APPROACH_M
    wp = _waypoint(pace)
    o, c = OPEN_M, CLOSED_M

    def build(centre: np.ndarray) -> Plan:
        """The plan with the set-down solved again for the cube seen at ``centre`` (world, m) over the goal:
        the grasp slips and the arm sags under the cube, so the gripper goes down by what puts the cube, not
        the plan's TCP, on the goal table."""
        shift = over_centre - np.asarray(centre, dtype=np.float64)
        r_place = right.ik(place + shift, R, r_over, "the place", near=True, base_xy=base_xy)
        # Out along the approach axis: the open fingers slide off the cube's faces instead of dragging it.
        r_out = right.ik(place + shift - R[:, 2] * 0.08, R, r_place, "backing out", near=True, base_xy=base_xy)
        return Plan(
            "cube_pick_place",
            (
                *_pick(wp, ready, r_grasp, r_lift),
                wp("back away from the table", 3.5, ready, r_lift, o, c, True, back),
                wp("slide to the goal table", 5.0, ready, r_lift, o, c, True, there),
                wp("over the goal", 2.0, ready, r_over, o, c, True),
                wp("set the cube down", 1.5, ready, r_place, o, c, True),
                wp("open the right gripper", 1.0, ready, r_place, o, o),
                wp("back out", 1.5, ready, r_out, o, o),
            ),
            look_after="over the goal",
            refine=build,
        )

    return build(over_centre)


#: Task name -> demonstrator(cube x, cube y, cube yaw) -> Plan.
DEMONSTRATORS: dict[str, Callable[[float, float, float], Plan]] = {
    "cube_transfer": cube_transfer,
    "cube_pick_place": cube_pick_place,
}


def get_demonstrator(task: str) -> Callable[[float, float, float], Plan]:
    demo = DEMONSTRATORS.get(task)
    if demo is None:
        raise ConfigError(f"no scripted demonstrator for task {task!r}; demonstrators: {', '.join(DEMONSTRATORS)}")
    return demo
