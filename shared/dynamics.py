"""Pinocchio model of one PiPER arm: gravity, forward kinematics, Jacobian, manipulability, IK.

The model is built from :func:`tripilot.shared.description.arm_mjcf`, the same MJCF the
simulation uses, so the station's gravity estimate ĝ(q) is the simulated arm's gravity
(and, up to the URDF's masses, the real arm's). The two finger joints are locked at a
given gripper opening (:class:`ArmModel` ``gripper_m``), leaving the six arm joints.

Everything is in the arm's own base frame (z up: the arms stand upright on the robot,
so no gravity rotation is needed; see :func:`tripilot.shared.description.T_base_armbase`).

Speed: every call reuses one ``pinocchio.Data``; gravity and manipulability cost a few
microseconds of C++ plus Python call overhead (see ``benchmarks/bench_sim.py``'s
dynamics section). **Not thread-safe**: an instance's Data is shared by its methods,
so make one instance per thread.
"""

from __future__ import annotations

import logging
import math

import numpy as np
import pinocchio as pin

from .description import ARM_JOINTS, FINGER_JOINTS, PIPER, model_file
from .errors import ConfigError

log = logging.getLogger(__name__)

_MANIP_KINDS = ("translational", "full")


class ArmModel:
    """One PiPER arm (six joints, gripper mass included) in its own base frame.

    ``gripper_m`` is the stroke (0-0.07 m) the finger joints are locked at; it moves
    the fingers' 50 g by at most 35 mm, so it matters little for gravity.
    Not thread-safe (one reused ``pinocchio.Data``): one instance per thread.
    """

    joint_names: tuple[str, ...] = ARM_JOINTS

    def __init__(self, gripper_m: float = 0.0) -> None:
        if not PIPER.gripper_min_m <= gripper_m <= PIPER.gripper_max_m:
            raise ConfigError(
                f"gripper_m {gripper_m} is outside the stroke [{PIPER.gripper_min_m}, {PIPER.gripper_max_m}] m"
            )
        full = pin.buildModelFromMJCF(str(model_file("arm")))
        q_full = pin.neutral(full)
        lock: list[int] = []
        for name in FINGER_JOINTS:
            jid = full.getJointId(name)
            lock.append(jid)
            q_full[full.joints[jid].idx_q] = 0.5 * gripper_m
        self.model: pin.Model = pin.buildReducedModel(full, lock, q_full)
        names = tuple(self.model.names[1:])
        if names != self.joint_names:
            raise RuntimeError(f"arm model joints {names} do not match {self.joint_names}")
        self.data: pin.Data = self.model.createData()
        self.gripper_m = float(gripper_m)
        self.q_min_rad = np.array(self.model.lowerPositionLimit, dtype=np.float64)
        self.q_max_rad = np.array(self.model.upperPositionLimit, dtype=np.float64)
        self._tcp = self.model.getFrameId("tcp")
        self._flange = self.model.getFrameId("flange")
        self._lwa = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        log.debug("arm model built: %d joints, gripper locked at %.3f m", self.model.nq, gripper_m)

    # -- queries -------------------------------------------------------------------

    @staticmethod
    def _q(q: np.ndarray) -> np.ndarray:
        arr = np.asarray(q, dtype=np.float64)
        if arr.shape != (6,):
            raise ValueError(f"q must have shape (6,), got {arr.shape}")
        return arr

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """Generalized gravity g(q) on the six joints (N·m): the torque that holds the arm still."""
        out: np.ndarray = pin.computeGeneralizedGravity(self.model, self.data, self._q(q)).copy()
        return out

    def frame_pose(self, q: np.ndarray, frame: str) -> tuple[np.ndarray, np.ndarray]:
        """Position (3,) and rotation (3, 3) of a named frame (a site or body of the arm MJCF)."""
        fid = self.model.getFrameId(frame)
        if fid >= self.model.nframes:
            raise KeyError(f"no frame {frame!r} in the arm model")
        pin.forwardKinematics(self.model, self.data, self._q(q))
        oMf = pin.updateFramePlacement(self.model, self.data, fid)
        return oMf.translation.copy(), oMf.rotation.copy()

    def fk(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """TCP position (3,) in m and rotation (3, 3) in the arm base frame."""
        pin.forwardKinematics(self.model, self.data, self._q(q))
        oMf = pin.updateFramePlacement(self.model, self.data, self._tcp)
        return oMf.translation.copy(), oMf.rotation.copy()

    def fk_flange(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """J6 flange pose (the frame PiPER's own FK and end-pose feedback report)."""
        pin.forwardKinematics(self.model, self.data, self._q(q))
        oMf = pin.updateFramePlacement(self.model, self.data, self._flange)
        return oMf.translation.copy(), oMf.rotation.copy()

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """TCP Jacobian (6, 6), LOCAL_WORLD_ALIGNED: rows [linear velocity; angular velocity]."""
        out: np.ndarray = pin.computeFrameJacobian(self.model, self.data, self._q(q), self._tcp, self._lwa).copy()
        return out

    def manipulability(self, q: np.ndarray, kind: str = "translational") -> float:
        """Yoshikawa manipulability sqrt(det(J J^T)) at the TCP.

        ``translational`` uses the 3x6 linear block (m³-like units), ``full`` the 6x6 Jacobian.
        """
        J = pin.computeFrameJacobian(self.model, self.data, self._q(q), self._tcp, self._lwa)
        if kind == "translational":
            Jv = J[:3]
            a = Jv @ Jv.T
            det = (
                a[0, 0] * (a[1, 1] * a[2, 2] - a[1, 2] * a[2, 1])
                - a[0, 1] * (a[1, 0] * a[2, 2] - a[1, 2] * a[2, 0])
                + a[0, 2] * (a[1, 0] * a[2, 1] - a[1, 1] * a[2, 0])
            )
            return math.sqrt(max(float(det), 0.0))
        if kind == "full":
            return abs(float(np.linalg.det(J)))
        raise ConfigError(f"unknown manipulability kind {kind!r}; valid kinds: {', '.join(_MANIP_KINDS)}")

    # -- inverse kinematics ----------------------------------------------------------

    def ik(
        self,
        pos: np.ndarray,
        R: np.ndarray | None,
        q0: np.ndarray,
        *,
        iters: int = 100,
        tol_m: float = 1e-4,
        tol_rad: float = 1e-3,
        damping: float = 1e-3,
        max_step_rad: float = 0.3,
        restarts: int = 0,
    ) -> tuple[np.ndarray, bool]:
        """Damped least squares from ``q0`` to a TCP position (and rotation, unless ``R`` is None).

        Every iterate stays inside the joint limits. Returns the solution and whether it met
        ``tol_m`` (and ``tol_rad``); a failed solve returns the closest iterate. ``restarts``
        retries a failed solve from that many more seeds (deterministic: ``q0`` with the
        wrist re-posed, then pseudo-random configurations), for callers that prefer an answer
        to speed.
        """
        target_p = np.asarray(pos, dtype=np.float64).reshape(3)
        target_R = None if R is None else np.asarray(R, dtype=np.float64).reshape(3, 3)
        q0 = np.clip(self._q(q0), self.q_min_rad, self.q_max_rad)
        best_q, best_score = q0, math.inf
        rng = np.random.default_rng(0)
        for attempt in range(1 + max(0, restarts)):
            if attempt == 0:
                seed = q0
            elif attempt <= 2:
                seed = q0.copy()
                seed[3:] = (0.0, 0.8 if attempt == 1 else -0.8, 0.0)
            else:
                seed = rng.uniform(self.q_min_rad, self.q_max_rad)
            q, ok, score = self._dls(target_p, target_R, seed, iters, tol_m, tol_rad, damping, max_step_rad)
            if ok:
                return q, True
            if score < best_score:
                best_q, best_score = q, score
        return best_q, False

    def _dls(
        self,
        target_p: np.ndarray,
        target_R: np.ndarray | None,
        q0: np.ndarray,
        iters: int,
        tol_m: float,
        tol_rad: float,
        damping: float,
        max_step_rad: float,
    ) -> tuple[np.ndarray, bool, float]:
        q = np.clip(q0, self.q_min_rad, self.q_max_rad)
        best_q, best_err = q.copy(), math.inf
        lam2 = damping * damping
        for _ in range(max(1, iters)):
            pin.forwardKinematics(self.model, self.data, q)
            oMf = pin.updateFramePlacement(self.model, self.data, self._tcp)
            e_p = target_p - oMf.translation
            e_r = pin.log3(target_R @ oMf.rotation.T) if target_R is not None else np.zeros(3)
            err_p, err_r = float(np.linalg.norm(e_p)), float(np.linalg.norm(e_r))
            score = err_p + 0.1 * err_r
            if score < best_err:
                best_q, best_err = q.copy(), score
            if err_p < tol_m and err_r < tol_rad:
                return q, True, score
            J = pin.computeFrameJacobian(self.model, self.data, q, self._tcp, self._lwa)
            if target_R is None:
                J, e = J[:3], e_p
            else:
                e = np.concatenate([e_p, e_r])
            # Damping grows near singularities (small singular values) so steps stay bounded.
            JJt = J @ J.T
            dq = J.T @ np.linalg.solve(JJt + (lam2 + 1e-2 * min(err_p, 0.1) ** 2) * np.eye(JJt.shape[0]), e)
            step = float(np.max(np.abs(dq)))
            if step > max_step_rad:
                dq *= max_step_rad / step
            q = np.clip(q + dq, self.q_min_rad, self.q_max_rad)
        return best_q, False, best_err
