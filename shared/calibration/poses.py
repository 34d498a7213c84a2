"""The default calibration poses: both wrist cameras look at the board from varied viewpoints.

Each pose puts every wrist camera on a sphere around the board centre (distance, elevation,
azimuth on its own arm's side) looking at the centre, rolled about its optical axis, and
solves inverse kinematics for the gripper (Pinocchio, :class:`~tripilot.shared.dynamics.ArmModel`).
Azimuth, elevation and roll all vary, so the gripper turns about several axes between poses
(what makes the wrist mounts observable, see :mod:`.solver`). Viewpoints the arm cannot
reach within tolerance are skipped; the plan is deterministic.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from ..description import PIPER, T_base_armbase, inv_T, make_T
from ..description.transforms import rot_x
from ..errors import CalibrationError
from .solver import nominal_mount

#: (distance m, elevation deg, azimuth offset deg, roll deg) per candidate viewpoint, tried in order.
_VIEWS: tuple[tuple[float, float, float, float], ...] = (
    (0.32, 70.0, 0.0, 0.0),
    (0.30, 60.0, 25.0, 20.0),
    (0.34, 75.0, -25.0, -20.0),
    (0.30, 55.0, -10.0, 30.0),
    (0.36, 65.0, 35.0, -30.0),
    (0.28, 72.0, 10.0, 40.0),
    (0.33, 58.0, -30.0, -40.0),
    (0.35, 80.0, 45.0, 15.0),
    (0.31, 62.0, -40.0, -10.0),
    (0.29, 68.0, 20.0, -45.0),
    (0.34, 52.0, 5.0, 45.0),
    (0.30, 77.0, -45.0, 25.0),
)


#: The lower part of a wrist image shows the gripper's own fingers: aim so the board sits this far above the centre.
AIM_ABOVE_CENTRE_DEG = 12.0
#: Added to every viewpoint's distance, so more of the board fits in the upper part of the view.
EXTRA_DISTANCE_M = 0.04


def look_at(eye: np.ndarray, target: np.ndarray, roll_rad: float) -> np.ndarray:
    """OpenCV-axes camera pose at ``eye`` looking at ``target``; roll 0 keeps image-down toward world -z-ish."""
    z = target - eye
    z = z / np.linalg.norm(z)
    ref = np.array([0.0, 0.0, -1.0]) if abs(z[2]) < 0.95 else np.array([1.0, 0.0, 0.0])
    y = ref - (ref @ z) * z
    y = y / np.linalg.norm(y)
    x = np.cross(y, z)
    c, s = math.cos(roll_rad), math.sin(roll_rad)
    x, y = c * x + s * y, -s * x + c * y
    return make_T(np.column_stack([x, y, z]), eye)


def plan(
    n_poses: int,
    board_centre_m: Sequence[float],
    sides: Sequence[str] = ("left", "right"),
    q_seed: np.ndarray | None = None,
) -> list[dict[str, np.ndarray]]:
    """``n_poses`` joint configurations (per side) that show the board to each wrist camera."""
    from ..dynamics import ArmModel

    arm = ArmModel()
    centre = np.asarray(board_centre_m, dtype=np.float64)
    T_G_tcp = make_T(None, PIPER.tcp_offset_m)
    seed = np.asarray(PIPER.q_ready_rad if q_seed is None else q_seed, dtype=np.float64)
    per_side: dict[str, list[np.ndarray]] = {s: [] for s in sides}
    for side in sides:
        sign = 1.0 if side == "left" else -1.0
        X = nominal_mount(f"{side}_wrist")
        base = T_base_armbase(side)
        q_prev = seed.copy()
        for dist, el, az_off, roll in _VIEWS * 3:
            if len(per_side[side]) >= n_poses:
                break
            k = len(per_side[side])
            jitter = 0.02 * (k // len(_VIEWS))  # later rounds: a little closer, other roll
            az = math.radians(180.0 - sign * (45.0 + az_off))
            e = math.radians(el)
            u = np.array([math.cos(e) * math.cos(az), math.cos(e) * math.sin(az), math.sin(e)])
            eye = centre + (dist + EXTRA_DISTANCE_M - jitter) * u
            T_cam = look_at(eye, centre, math.radians(roll + 15.0 * (k // len(_VIEWS))))
            T_cam = T_cam @ make_T(rot_x(-math.radians(AIM_ABOVE_CENTRE_DEG)))
            T_tcp = inv_T(base) @ T_cam @ inv_T(X) @ T_G_tcp
            q, ok = arm.ik(T_tcp[:3, 3], T_tcp[:3, :3], q_prev, iters=200, restarts=3)
            if ok:
                per_side[side].append(q)
                q_prev = q
    short = {s: len(v) for s, v in per_side.items() if len(v) < n_poses}
    if short:
        raise CalibrationError(
            f"the pose plan reached only {short} of {n_poses} viewpoints; move the board closer to the arms "
            "or place the arm by hand (--manual)"
        )
    return [{s: per_side[s][i] for s in sides} for i in range(n_poses)]
