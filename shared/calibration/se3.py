"""SE(3) on 4x4 matrices through Pinocchio's exp6/log6: the Lie-algebra maths the solver needs.

Twists are 6-vectors ``[v; w]`` (linear first, Pinocchio's order). Perturbations are on the
right: ``T exp(d)``, so ``d`` is expressed in ``T``'s own (child) frame.
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin


def se3(T: np.ndarray) -> pin.SE3:
    """A Pinocchio SE3 from a 4x4 matrix."""
    return pin.SE3(np.asarray(T[:3, :3], dtype=np.float64), np.asarray(T[:3, 3], dtype=np.float64))


def mat(M: pin.SE3) -> np.ndarray:
    """The 4x4 matrix of a Pinocchio SE3."""
    out: np.ndarray = np.asarray(M.homogeneous, dtype=np.float64).copy()
    return out


def exp6(xi: np.ndarray) -> np.ndarray:
    """exp of a twist ``[v; w]`` as a 4x4 matrix."""
    return mat(pin.exp6(np.asarray(xi, dtype=np.float64)))


def log6(T: np.ndarray) -> np.ndarray:
    """log of a 4x4 rigid transform as a twist ``[v; w]``."""
    out: np.ndarray = np.asarray(pin.log6(se3(T)).vector, dtype=np.float64).copy()
    return out


def perturb(T: np.ndarray, xi: np.ndarray) -> np.ndarray:
    """``T exp(xi)``: the right perturbation the solver steps with."""
    out: np.ndarray = T @ exp6(xi)
    return out


def pose_error(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """(translation error in mm, rotation error in degrees) between two poses."""
    D = np.linalg.solve(T_true, T_est)
    dt = float(np.linalg.norm(T_est[:3, 3] - T_true[:3, 3])) * 1e3
    c = max(-1.0, min(1.0, 0.5 * (float(np.trace(D[:3, :3])) - 1.0)))
    return dt, math.degrees(math.acos(c))


def rpy_deg_matrix(rpy_deg: tuple[float, float, float] | np.ndarray) -> np.ndarray:
    """R = Rz Ry Rx from roll, pitch, yaw in degrees (a convenience for tests and the sim rig)."""
    r, p, y = (math.radians(float(a)) for a in rpy_deg)
    out: np.ndarray = pin.rpy.rpyToMatrix(r, p, y)
    return np.asarray(out, dtype=np.float64)
