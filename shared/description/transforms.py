"""Small rigid-transform helpers (4x4 homogeneous matrices, MuJoCo quaternions, camera conventions).

Camera conventions differ between MuJoCo and everything downstream:

* MuJoCo (and OpenGL): the camera looks along its **-z**, **+y** is image up, +x right.
* OpenCV / RealSense (what :class:`~tripilot.shared.messages.CameraFrame` carries): **+z** forward,
  **+y** down, +x right.

They differ by a rotation of pi about x, :data:`R_MJ_FROM_CV`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

#: Rotation taking OpenCV camera axes to MuJoCo camera axes (and back: it is its own inverse).
R_MJ_FROM_CV: np.ndarray = np.diag([1.0, -1.0, -1.0])
R_MJ_FROM_CV.setflags(write=False)


def rot_x(a_rad: float) -> np.ndarray:
    c, s = math.cos(a_rad), math.sin(a_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a_rad: float) -> np.ndarray:
    c, s = math.cos(a_rad), math.sin(a_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a_rad: float) -> np.ndarray:
    c, s = math.cos(a_rad), math.sin(a_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rpy_matrix(rpy_rad: Sequence[float]) -> np.ndarray:
    """URDF ``rpy``: fixed-axis roll about x, then pitch about y, then yaw about z (R = Rz Ry Rx)."""
    r, p, y = (float(v) for v in rpy_rad)
    out: np.ndarray = rot_z(y) @ rot_y(p) @ rot_x(r)
    return out


def make_T(  # noqa: N802 (frame notation)
    R: np.ndarray | None = None, p: Sequence[float] | np.ndarray | None = None
) -> np.ndarray:
    """A 4x4 homogeneous transform from a rotation and a translation."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    if p is not None:
        T[:3, 3] = np.asarray(p, dtype=np.float64)
    return T


def inv_T(T: np.ndarray) -> np.ndarray:  # noqa: N802 (frame notation)
    """Inverse of a rigid transform without a general matrix inverse."""
    out = np.eye(4)
    R = T[:3, :3]
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def quat_wxyz(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z), MuJoCo's order, of a rotation matrix (w >= 0)."""
    m = np.asarray(R, dtype=np.float64)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0.0:
        s = math.sqrt(tr + 1.0) * 2.0
        q = np.array([0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s])
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2.0
        q = np.array([(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s])
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2.0
        q = np.array([(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s])
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2.0
        q = np.array([(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s])
    if q[0] < 0.0:
        q = -q
    out: np.ndarray = q / np.linalg.norm(q)
    return out


def frame_from_axes(forward: Sequence[float], down: Sequence[float]) -> np.ndarray:
    """OpenCV camera rotation (columns x right, y down, z forward) from a forward and a rough down vector.

    ``down`` is orthogonalised against ``forward``, so "roughly down" is enough.
    """
    z = np.asarray(forward, dtype=np.float64)
    z = z / np.linalg.norm(z)
    y = np.asarray(down, dtype=np.float64)
    y = y - z * float(y @ z)
    n = float(np.linalg.norm(y))
    if n < 1e-9:
        raise ValueError("camera down vector is parallel to its forward vector")
    y = y / n
    x = np.cross(y, z)
    return np.column_stack([x, y, z])


def T_cv_from_mujoco_camera(  # noqa: N802 (frame notation)
    cam_xpos: np.ndarray, cam_xmat: np.ndarray
) -> np.ndarray:
    """OpenCV-convention camera pose from MuJoCo's ``data.cam_xpos[i]`` and ``data.cam_xmat[i]``.

    The result is expressed in whatever frame the inputs are (world, for MjData).
    """
    R_mj = np.asarray(cam_xmat, dtype=np.float64).reshape(3, 3)
    return make_T(R_mj @ R_MJ_FROM_CV, cam_xpos)


def intrinsics_from_fovy(fovy_deg: float, width: int, height: int) -> tuple[float, float, float, float]:
    """Pinhole intrinsics (fx, fy, cx, cy) of a MuJoCo camera: square pixels, centred principal point.

    MuJoCo renders a symmetric frustum whose vertical extent is ``fovy``; pixel centres
    sit at integer coordinates (OpenCV), so the principal point is ((W-1)/2, (H-1)/2).
    """
    f = 0.5 * height / math.tan(math.radians(fovy_deg) / 2.0)
    return f, f, (width - 1) / 2.0, (height - 1) / 2.0
