"""Synthetic calibration data: board corners projected through known mounts, with pixel noise, then solvePnP.

For tests and benchmarks that need many poses or a controlled noise level without rendering.
The same detection maths (:func:`~.detect.pose_information`, IPPE + LM refinement) turns the
noisy corners into observations, so what is measured is the solver on realistic inputs.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from ..description import inv_T
from .detect import BoardSpec, Intrinsics, import_cv2, pose_information
from .se3 import exp6
from .solver import Observation, camera_side, gripper_pose, nominal_mount


@dataclass
class SyntheticData:
    observations: list[Observation]
    arm_q: dict[int, dict[str, np.ndarray]]
    true_mounts: dict[str, np.ndarray]
    T_base_board: np.ndarray


def random_mount_errors(cameras: Sequence[str], mm: float, deg: float, seed: int = 0) -> dict[str, np.ndarray]:
    """A displacement of ``mm`` and a rotation of ``deg`` in random directions, per camera."""
    rng = np.random.default_rng(seed)
    out = {}
    for c in cameras:
        v = rng.normal(size=3)
        w = rng.normal(size=3)
        xi = np.concatenate([v / np.linalg.norm(v) * mm * 1e-3, w / np.linalg.norm(w) * np.radians(deg)])
        out[c] = exp6(xi)
    return out


def board_corners(board: BoardSpec) -> np.ndarray:
    """The ChArUco inner corners in the board frame (as OpenCV's board object defines them)."""
    pts: np.ndarray = np.asarray(board.cv_board().getChessboardCorners(), dtype=np.float64).reshape(-1, 3)
    return pts


def make(
    poses: Sequence[Mapping[str, np.ndarray]],
    cameras: Sequence[str],
    intrinsics: Mapping[str, Intrinsics],
    T_base_board: np.ndarray,
    *,
    mount_error: Mapping[str, np.ndarray] | None = None,
    noise_px: float = 0.2,
    board: BoardSpec | None = None,
    seed: int = 0,
    min_coverage: float = 0.5,
) -> SyntheticData:
    """Observations of a fixed board from ``cameras`` at each arm pose; views with too little board are left out."""
    cv2 = import_cv2()
    board = board or BoardSpec()
    obj = board_corners(board)
    rng = np.random.default_rng(seed)
    true = {c: nominal_mount(c) @ (mount_error or {}).get(c, np.eye(4)) for c in cameras}
    obs: list[Observation] = []
    arm_q: dict[int, dict[str, np.ndarray]] = {}
    for i, q in enumerate(poses):
        arm_q[i] = {s: np.asarray(v, dtype=np.float64).copy() for s, v in q.items()}
        for c in cameras:
            side = camera_side(c)
            T_base_cam = gripper_pose(side, arm_q[i][side]) @ true[c] if side else true[c]
            Z = inv_T(T_base_cam) @ T_base_board
            intr = intrinsics[c]
            K = intr.matrix()
            pc = obj @ Z[:3, :3].T + Z[:3, 3]
            if np.any(pc[:, 2] <= 0.02):
                continue
            uv = pc[:, :2] / pc[:, 2:3] * [intr.fx_px, intr.fy_px] + [intr.cx_px, intr.cy_px]
            inside = (uv[:, 0] >= 0) & (uv[:, 0] <= intr.width - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= intr.height - 1)
            if inside.mean() < min_coverage:
                continue
            o, img = obj[inside], uv[inside] + rng.normal(0.0, noise_px, (int(inside.sum()), 2))
            ok, rvec, tvec = cv2.solvePnP(o, img, K, None, flags=cv2.SOLVEPNP_IPPE)
            if not ok:
                continue
            rvec, tvec = cv2.solvePnPRefineLM(o, img, K, None, rvec, tvec)
            proj, _ = cv2.projectPoints(o, rvec, tvec, K, None)
            rms = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img) ** 2, axis=1))))
            R, _ = cv2.Rodrigues(rvec)
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R, tvec.reshape(3)
            obs.append(
                Observation(
                    camera=c,
                    pose=i,
                    T_cam_board=T,
                    info=pose_information(T, o, intr, max(rms, 0.1)),
                    reproj_rms_px=rms,
                    coverage=float(inside.mean()),
                    n_corners=int(inside.sum()),
                )
            )
    return SyntheticData(obs, arm_q, true, T_base_board)
