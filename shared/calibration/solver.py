"""Camera extrinsics on SE(3): wrist and head cameras in one base-centred frame (the paper's calibration).

For calibration pose ``i`` the paper asks for the fixed wrist-camera mount ``G_T_Cw`` and the
head-camera pose ``B_T_Ch`` such that ::

    B_T_G,i  G_T_Cw  Cw_T_tag,i  ~=  B_T_Ch  Ch_T_tag,i

``B_T_G,i`` is forward kinematics on the shared description (:func:`gripper_pose`). Both
sides of the equation are the board's pose in the base frame, so we make that pose an
unknown of its own, ``B_T_tag`` (the board is fixed while the arm moves), and write one
edge per detection (a pose graph)::

    wrist camera c, pose i:   Z_ci  ~=  (B_T_G,i  X_c)^-1  B_T_tag
    head camera,    pose i:   Z_hi  ~=  X_h^-1  B_T_tag

with ``Z`` the board pose the camera measured (solvePnP). Eliminating ``B_T_tag`` gives back
the paper's equation; keeping it lets each camera's noise stay its own (a noisy head view
does not bend the wrist mounts). The residual of an edge is ``log(Z^-1 Z_pred)``, whitened
by that detection's information matrix (from the reprojection Jacobian, so a board seen
far away or edge-on counts for less), and the sum over edges is minimised by
Levenberg-Marquardt with right perturbations ``X exp(d)`` of every unknown (Lie-algebra
parameterisation) and a robust (Huber or Cauchy) loss by iterative reweighting.

Observability. The base frame is fixed by forward kinematics. A wrist mount is observable
once the gripper has turned about at least two non-parallel axes between poses (the
hand-eye condition): with rotations about one axis only, the mount's translation along
that axis trades against the board's position and cannot be recovered
(:func:`rotation_spread`). The head camera sees the board from one place, so alone it
fixes only ``X_h B_T_tag^-1``: its pose comes from the board pose the wrists pin down, and
it needs at least one observable wrist camera in the same session. A joint-6 zero offset
is a rotation about the axis the wrist mount already rotates about, so it is absorbed by
the mount and never estimated; a joint-1 offset of one arm is observable only through
the other arm or the head (it otherwise moves the board).

Before optimising, detections with low confidence (too few board corners) or a large
reprojection error are rejected. After it, every edge's residual is reported (mm, deg,
robust weight), and the covariance of the unknowns is ``(J^T W J)^-1`` at the solution,
scaled by the reduced chi-square.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import pinocchio as pin

from ..description import ROBOT, T_base_armbase, arm_link_poses
from ..errors import CalibrationError
from .se3 import exp6, log6, se3

log = logging.getLogger(__name__)

ARM_SIDES = ("left", "right")
#: Joints whose zero offset can be estimated (joint 6 is absorbed by the wrist mount).
OFFSET_JOINTS = (0, 1, 2, 3, 4)


@dataclass(frozen=True)
class Observation:
    """One board detection: which camera, at which calibration pose, and what it measured."""

    camera: str
    pose: int
    T_cam_board: np.ndarray
    #: 6x6 information of the measured pose (right perturbation, [v; w]); identity if unknown.
    info: np.ndarray
    reproj_rms_px: float = 0.0
    #: Detection confidence: the fraction of the board's corners found (0-1).
    coverage: float = 1.0
    n_corners: int = 0


@dataclass(frozen=True)
class SolverConfig:
    """Limits and loss of the solver. Defaults suit a ChArUco board seen by RealSense colour streams."""

    min_poses: int = 4
    min_coverage: float = 0.25
    max_reproj_px: float = 1.5
    loss: Literal["huber", "cauchy", "none"] = "huber"
    #: Threshold of the robust loss on the whitened residual norm (a 6-dof edge's norm is ~2.4 at 1 sigma).
    loss_scale: float = 5.0
    max_iters: int = 50
    #: Smallest share of the largest rotation-spread eigenvalue the second one must reach (see rotation_spread).
    min_rotation_spread: float = 0.02
    min_rotation_deg: float = 10.0
    estimate_joint_offsets: bool = False
    #: Prior (sigma) on each joint zero offset: keeps weakly observed offsets near zero.
    joint_offset_prior_deg: float = 2.0


@dataclass(frozen=True)
class EdgeResidual:
    camera: str
    pose: int
    translation_mm: float
    rotation_deg: float
    whitened: float
    weight: float


@dataclass
class CameraResult:
    name: str
    parent: str  # "base", or "<side>_gripper_base" for wrist cameras
    T_parent_camera: np.ndarray
    std_mm: float
    std_deg: float
    n_used: int
    n_rejected: int
    rms_mm: float
    rms_deg: float


@dataclass
class Solution:
    cameras: dict[str, CameraResult]
    T_base_board: np.ndarray
    residuals: list[EdgeResidual]
    covariance: np.ndarray
    #: Parameter order of ``covariance``: (unknown name, 6 or 1 entries).
    layout: list[tuple[str, int]]
    iterations: int
    cost: float
    reduced_chi2: float
    rejected: list[str] = field(default_factory=list)
    joint_offsets_rad: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def rms_mm(self) -> float:
        return _rms([r.translation_mm for r in self.residuals])

    @property
    def rms_deg(self) -> float:
        return _rms([r.rotation_deg for r in self.residuals])


def _rms(v: Sequence[float]) -> float:
    return math.sqrt(sum(x * x for x in v) / len(v)) if v else 0.0


def camera_side(camera: str) -> str:
    """The arm a camera rides on, or '' for a camera fixed to the base."""
    spec = ROBOT.camera(camera)
    return spec.side if spec.parent != "mast" else ""


def camera_parent(camera: str) -> str:
    side = camera_side(camera)
    return f"{side}_gripper_base" if side else "base"


def gripper_pose(side: str, arm_q_rad: np.ndarray) -> np.ndarray:
    """``B_T_G``: the gripper base link (the wrist camera's parent) in the base frame, by forward kinematics."""
    out: np.ndarray = T_base_armbase(side) @ arm_link_poses(np.asarray(arm_q_rad, dtype=np.float64))["gripper_base"]
    return out


def nominal_mount(camera: str) -> np.ndarray:
    """The description's design mount: a head camera in the base frame, a wrist camera in its gripper frame."""
    spec = ROBOT.camera(camera)
    return spec.T_parent_cv.copy()


def rotation_spread(rotations: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Eigenvalues (descending, rad^2) and axes of sum(theta^2 a a^T) over all pairwise relative rotations.

    One large eigenvalue and two near zero mean every motion turned about the same axis.
    """
    M = np.zeros((3, 3))
    for i in range(min(len(rotations), 8)):  # pairs with the first few poses: O(n), and every axis still shows
        for j in range(i + 1, len(rotations)):
            w = pin.log3(rotations[i].T @ rotations[j])
            w = rotations[i] @ w  # axis in the base frame
            M += np.outer(w, w)
    vals, vecs = np.linalg.eigh(M)
    order = np.argsort(vals)[::-1]
    return vals[order], vecs[:, order]


def _fk(
    cache: dict[tuple[int, str], np.ndarray], pose: int, side: str, arm_q: Mapping[int, Mapping[str, np.ndarray]]
) -> np.ndarray:
    """``B_T_G`` at a calibration pose, computed once per pose and side."""
    F = cache.get((pose, side))
    if F is None:
        F = cache[(pose, side)] = gripper_pose(side, arm_q[pose][side])
    return F


# --------------------------------------------------------------------------- pre-checks


def select(
    observations: Sequence[Observation], cfg: SolverConfig
) -> tuple[list[Observation], list[str], dict[str, int]]:
    """Reject low-confidence and high-reprojection-error detections; say why for each."""
    kept: list[Observation] = []
    why: list[str] = []
    rejected: dict[str, int] = {}
    for ob in observations:
        reason = ""
        if ob.coverage < cfg.min_coverage:
            reason = f"saw {ob.coverage:.0%} of the board (< {cfg.min_coverage:.0%})"
        elif ob.reproj_rms_px > cfg.max_reproj_px:
            reason = f"reprojection error {ob.reproj_rms_px:.2f} px (> {cfg.max_reproj_px:g} px)"
        if reason:
            why.append(f"{ob.camera} pose {ob.pose}: {reason}")
            rejected[ob.camera] = rejected.get(ob.camera, 0) + 1
        else:
            kept.append(ob)
    return kept, why, rejected


def check_input(
    observations: Sequence[Observation],
    arm_q: Mapping[int, Mapping[str, np.ndarray]],
    cameras: Sequence[str],
    cfg: SolverConfig,
    rejected_why: Sequence[str] = (),
    fk: dict[tuple[int, str], np.ndarray] | None = None,
) -> None:
    """Refuse input that cannot determine the cameras asked for, naming what to change."""
    fk = {} if fk is None else fk
    by_cam: dict[str, list[Observation]] = {c: [] for c in cameras}
    for ob in observations:
        if ob.camera in by_cam:
            by_cam[ob.camera].append(ob)
    if len(arm_q) < cfg.min_poses:
        raise CalibrationError(
            f"too few poses: {len(arm_q)} calibration poses, at least {cfg.min_poses} are needed "
            "(the paper uses 10); add poses that tilt the gripper about different axes"
        )
    hint = f" ({'; '.join(rejected_why[:3])})" if rejected_why else ""
    wrists = [c for c in cameras if camera_side(c)]
    for cam in cameras:
        obs = by_cam[cam]
        if not obs:
            raise CalibrationError(
                f"board not visible: camera {cam} saw the board in none of the {len(arm_q)} poses{hint}; "
                "check that the board is in its view, lit, in focus and not covered"
            )
        if camera_side(cam):
            poses = sorted({ob.pose for ob in obs})
            if len(poses) < cfg.min_poses:
                raise CalibrationError(
                    f"too few poses: camera {cam} saw the board in {len(poses)} of {len(arm_q)} poses, "
                    f"at least {cfg.min_poses} are needed{hint}"
                )
            side = camera_side(cam)
            Rs = [_fk(fk, p, side, arm_q)[:3, :3] for p in poses]
            vals, vecs = rotation_spread(Rs)
            total = math.degrees(math.sqrt(max(vals[0], 0.0) / max(1, len(Rs) - 1)))
            if total < cfg.min_rotation_deg:
                raise CalibrationError(
                    f"degenerate poses: the {side} gripper barely turns between poses (rotation spread "
                    f"{total:.1f} deg < {cfg.min_rotation_deg:g} deg); the {cam} mount cannot be separated from "
                    "the board's position: tilt and turn the gripper between poses"
                )
            if vals[1] < cfg.min_rotation_spread * vals[0]:
                axis = vecs[:, 0]
                raise CalibrationError(
                    f"degenerate poses: every {side}-gripper pose differs from the others by a rotation about one "
                    f"axis (~[{axis[0]:+.2f}, {axis[1]:+.2f}, {axis[2]:+.2f}] in the base frame), so the {cam} "
                    "mount's offset along that axis is unobservable; add poses that rotate the gripper about a "
                    "second, different axis"
                )
    if any(not camera_side(c) for c in cameras) and not wrists:
        raise CalibrationError(
            "the head camera alone cannot be calibrated: it sees the board from one place, so the board's pose "
            "in the base frame must come from a wrist camera in the same session"
        )


# --------------------------------------------------------------------------- the solver


@dataclass
class _State:
    X: dict[str, np.ndarray]  # camera -> mount (head: base_T_cam; wrist: G_T_cam)
    Y: np.ndarray  # base_T_board
    offsets: dict[str, np.ndarray]  # side -> (6,) joint zero offsets (joint 6 stays 0)


class _Problem:
    def __init__(
        self,
        obs: Sequence[Observation],
        arm_q: Mapping[int, Mapping[str, np.ndarray]],
        cameras: Sequence[str],
        cfg: SolverConfig,
        offsets: bool,
        fk: dict[tuple[int, str], np.ndarray] | None = None,
    ) -> None:
        self.obs = list(obs)
        self.arm_q = arm_q
        self.cameras = list(cameras)
        self.cfg = cfg
        self.sides = sorted({camera_side(c) for c in cameras if camera_side(c)}) if offsets else []
        self.layout: list[tuple[str, int]] = [(c, 6) for c in self.cameras] + [("board", 6)]
        for s in self.sides:
            self.layout += [(f"{s}_joint{j + 1}_offset", 1) for j in OFFSET_JOINTS]
        self.n = sum(k for _, k in self.layout)
        self.col = {c: 6 * i for i, c in enumerate(self.cameras)}
        self.col["board"] = 6 * len(self.cameras)
        base = 6 * (len(self.cameras) + 1)
        self.off_col = {s: base + len(OFFSET_JOINTS) * i for i, s in enumerate(self.sides)}
        self.sqrt_info = [np.linalg.cholesky(_sym(ob.info)).T for ob in self.obs]
        self.Zinv = [se3(ob.T_cam_board).inverse() for ob in self.obs]
        self.prior = 1.0 / math.radians(cfg.joint_offset_prior_deg)
        self._fk: dict[tuple[int, str], np.ndarray] = fk if fk is not None else {}
        self._Fse3: dict[int, pin.SE3] = {}

    def F(self, ob: Observation, st: _State) -> np.ndarray:  # noqa: N802 (the paper's B_T_G)
        side = camera_side(ob.camera)
        if not side:
            return np.eye(4)
        q = np.asarray(self.arm_q[ob.pose][side], dtype=np.float64)
        if side in st.offsets:
            return gripper_pose(side, q + st.offsets[side])
        return _fk(self._fk, ob.pose, side, self.arm_q)  # without offsets the kinematics never change

    def residuals(self, st: _State, jac: bool) -> tuple[np.ndarray, np.ndarray | None, list[np.ndarray]]:
        """Whitened residuals (6 per edge, then the offset priors), their Jacobian, and raw edge twists."""
        m = 6 * len(self.obs) + len(self.sides) * len(OFFSET_JOINTS)
        r = np.zeros(m)
        J = np.zeros((m, self.n)) if jac else None
        raw: list[np.ndarray] = []
        Y = se3(st.Y)
        Xs = {c: se3(st.X[c]) for c in self.cameras}
        for k, ob in enumerate(self.obs):
            F = self.F(ob, st)
            X = Xs[ob.camera]
            Fk = self._Fse3.get(k) if not st.offsets else None
            if Fk is None:
                Fk = se3(F)
                if not st.offsets:
                    self._Fse3[k] = Fk
            FX = Fk * X
            P = FX.inverse() * Y  # predicted board in camera
            E = self.Zinv[k] * P
            e = np.asarray(pin.log6(E).vector)
            raw.append(e)
            L = self.sqrt_info[k]
            rows = slice(6 * k, 6 * k + 6)
            r[rows] = L @ e
            if J is not None:
                Jl = L @ pin.Jlog6(E)
                c = self.col[ob.camera]
                J[rows, c : c + 6] = -Jl @ P.inverse().action
                b = self.col["board"]
                J[rows, b : b + 6] = Jl
                side = camera_side(ob.camera)
                if side in self.off_col:
                    Jb = self._body_jacobian(side, ob, st, F)
                    oc = self.off_col[side]
                    J[rows, oc : oc + len(OFFSET_JOINTS)] = -Jl @ (X * P).inverse().action @ Jb
        base = 6 * len(self.obs)
        for i, s in enumerate(self.sides):
            n = len(OFFSET_JOINTS)
            r[base + n * i : base + n * (i + 1)] = self.prior * st.offsets[s][list(OFFSET_JOINTS)]
            if J is not None:
                oc = self.off_col[s]
                J[base + n * i : base + n * (i + 1), oc : oc + n] = self.prior * np.eye(n)
        return r, J, raw

    def _body_jacobian(self, side: str, ob: Observation, st: _State, F: np.ndarray) -> np.ndarray:
        """d(log(F^-1 F(q + dq)))/d(dq) for the offset joints, by central differences (6 FKs an edge)."""
        q = np.asarray(self.arm_q[ob.pose][side], dtype=np.float64) + st.offsets[side]
        h = 1e-6
        Finv = np.linalg.inv(F)
        out = np.zeros((6, len(OFFSET_JOINTS)))
        for j, jj in enumerate(OFFSET_JOINTS):
            dq = np.zeros(6)
            dq[jj] = h
            out[:, j] = (log6(Finv @ gripper_pose(side, q + dq)) - log6(Finv @ gripper_pose(side, q - dq))) / (2 * h)
        return out

    def step(self, st: _State, dx: np.ndarray) -> _State:
        X = {c: st.X[c] @ exp6(dx[self.col[c] : self.col[c] + 6]) for c in self.cameras}
        b = self.col["board"]
        Y = st.Y @ exp6(dx[b : b + 6])
        offsets = {s: v.copy() for s, v in st.offsets.items()}
        for s, oc in self.off_col.items():
            offsets[s][list(OFFSET_JOINTS)] += dx[oc : oc + len(OFFSET_JOINTS)]
        return _State(X, Y, offsets)

    def weights(self, r: np.ndarray) -> np.ndarray:
        """IRLS weight per edge from its whitened norm."""
        s = np.linalg.norm(r[: 6 * len(self.obs)].reshape(-1, 6), axis=1)
        k = self.cfg.loss_scale
        if self.cfg.loss == "huber":
            return np.where(s <= k, 1.0, k / np.maximum(s, 1e-12))
        if self.cfg.loss == "cauchy":
            out: np.ndarray = 1.0 / (1.0 + (s / k) ** 2)
            return out
        return np.ones_like(s)

    def cost(self, r: np.ndarray) -> float:
        """Robust cost: sum of rho(s) over edges plus the priors."""
        s = np.linalg.norm(r[: 6 * len(self.obs)].reshape(-1, 6), axis=1)
        k = self.cfg.loss_scale
        if self.cfg.loss == "huber":
            rho = np.where(s <= k, 0.5 * s * s, k * s - 0.5 * k * k)
        elif self.cfg.loss == "cauchy":
            rho = 0.5 * k * k * np.log1p((s / k) ** 2)
        else:
            rho = 0.5 * s * s
        return float(rho.sum() + 0.5 * np.sum(r[6 * len(self.obs) :] ** 2))

    def weighted(self, r: np.ndarray, J: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        w = np.sqrt(np.concatenate([np.repeat(self.weights(r), 6), np.ones(len(r) - 6 * len(self.obs))]))
        return r * w, J * w[:, None]


def _sym(A: np.ndarray) -> np.ndarray:
    S = 0.5 * (A + A.T)
    # A detection's information can be near-singular along a direction it cannot see; keep it positive.
    out: np.ndarray = S + 1e-9 * max(1.0, float(np.trace(S))) * np.eye(6)
    return out


def _initial_board(obs: Sequence[Observation], st: _State, problem: _Problem) -> np.ndarray:
    """Board pose from the first wrist detection (else the head's), through the initial mounts."""
    ordered = sorted(obs, key=lambda o: (not camera_side(o.camera), o.pose))
    ob = ordered[0]
    out: np.ndarray = problem.F(ob, st) @ st.X[ob.camera] @ ob.T_cam_board
    return out


def _lm(problem: _Problem, st: _State) -> tuple[_State, int, float]:
    r, J, _ = problem.residuals(st, jac=True)
    assert J is not None
    cost = problem.cost(r)
    lam = 1e-3
    it = 0
    for it in range(1, problem.cfg.max_iters + 1):  # noqa: B007 (the count is reported)
        rw, Jw = problem.weighted(r, J)
        H = Jw.T @ Jw
        g = Jw.T @ rw
        improved = converged = False
        for _ in range(10):
            A = H + lam * np.diag(np.maximum(np.diag(H), 1e-9))
            try:
                dx = -np.linalg.solve(A, g)
            except np.linalg.LinAlgError:
                lam *= 10.0
                continue
            cand = problem.step(st, dx)
            r2, _, _ = problem.residuals(cand, jac=False)
            c2 = problem.cost(r2)
            if c2 < cost:
                st = cand
                r, J, _ = problem.residuals(st, jac=True)
                assert J is not None
                converged = cost - c2 < 1e-10 * max(1.0, cost) or float(np.max(np.abs(dx))) < 1e-10
                cost = c2
                lam = max(lam / 10.0, 1e-9)
                improved = True
                break
            lam *= 10.0
        if not improved or converged:
            break
    return st, it, cost


def solve(
    observations: Sequence[Observation],
    arm_q: Mapping[int, Mapping[str, np.ndarray]],
    cameras: Sequence[str] | None = None,
    cfg: SolverConfig | None = None,
    initial: Mapping[str, np.ndarray] | None = None,
) -> Solution:
    """Solve for every camera's mount (and, optionally, joint zero offsets) from board detections.

    ``arm_q[pose][side]`` are the measured joint angles of each arm at each calibration pose.
    ``initial`` overrides the description's design mounts as the starting point.
    Raises :class:`CalibrationError` for input that cannot determine the answer.
    """
    cfg = cfg or SolverConfig()
    cams = list(cameras) if cameras is not None else sorted({o.camera for o in observations})
    kept, why, rejected = select(observations, cfg)
    fk: dict[tuple[int, str], np.ndarray] = {}
    check_input(kept, arm_q, cams, cfg, why, fk)
    kept = [o for o in kept if o.camera in cams]
    X0 = {c: np.asarray((initial or {}).get(c, nominal_mount(c)), dtype=np.float64) for c in cams}
    sides = sorted({camera_side(c) for c in cams if camera_side(c)})
    st = _State(X0, np.eye(4), {s: np.zeros(6) for s in sides} if cfg.estimate_joint_offsets else {})
    problem = _Problem(kept, arm_q, cams, cfg, offsets=cfg.estimate_joint_offsets, fk=fk)
    st.Y = _initial_board(kept, st, problem)
    st, iters, cost = _lm(problem, st)
    r, J, raw = problem.residuals(st, jac=True)
    assert J is not None
    rw, Jw = problem.weighted(r, J)
    dof = max(1, len(r) - problem.n)
    chi2 = float(rw @ rw) / dof
    H = Jw.T @ Jw
    try:
        cov = np.linalg.inv(H) * max(chi2, 1.0)
    except np.linalg.LinAlgError:
        cov = np.full((problem.n, problem.n), np.inf)
    w = problem.weights(r)
    s = np.linalg.norm(r[: 6 * len(kept)].reshape(-1, 6), axis=1)
    edges = [
        EdgeResidual(
            camera=ob.camera,
            pose=ob.pose,
            translation_mm=float(np.linalg.norm(e[:3])) * 1e3,
            rotation_deg=math.degrees(float(np.linalg.norm(e[3:]))),
            whitened=float(s[k]),
            weight=float(w[k]),
        )
        for k, (ob, e) in enumerate(zip(kept, raw, strict=True))
    ]
    results: dict[str, CameraResult] = {}
    for c in cams:
        i = problem.col[c]
        block = cov[i : i + 6, i : i + 6]
        mine = [e for e in edges if e.camera == c]
        results[c] = CameraResult(
            name=c,
            parent=camera_parent(c),
            T_parent_camera=st.X[c],
            std_mm=1e3 * math.sqrt(max(float(np.max(np.linalg.eigvalsh(block[:3, :3]))), 0.0)),
            std_deg=math.degrees(math.sqrt(max(float(np.max(np.linalg.eigvalsh(block[3:, 3:]))), 0.0))),
            n_used=len(mine),
            n_rejected=rejected.get(c, 0),
            rms_mm=_rms([e.translation_mm for e in mine]),
            rms_deg=_rms([e.rotation_deg for e in mine]),
        )
    log.info(
        "calibration solved: %d edges, %d iterations, reduced chi2 %.2f, rms %.2f mm / %.3f deg",
        len(edges),
        iters,
        chi2,
        _rms([e.translation_mm for e in edges]),
        _rms([e.rotation_deg for e in edges]),
    )
    return Solution(
        cameras=results,
        T_base_board=st.Y,
        residuals=edges,
        covariance=cov,
        layout=problem.layout,
        iterations=iters,
        cost=cost,
        reduced_chi2=chi2,
        rejected=why,
        joint_offsets_rad={s: v.copy() for s, v in st.offsets.items()},
    )


@dataclass(frozen=True)
class OffsetReport:
    """Whether estimating joint zero offsets explained the data better than the mounts alone."""

    improves: bool
    rms_mm_without: float
    rms_mm_with: float
    chi2_without: float
    chi2_with: float
    offsets_deg: dict[str, list[float]]

    def line(self) -> str:
        verdict = "improves" if self.improves else "does not improve"
        offs = "; ".join(f"{s}: " + ", ".join(f"{v:+.2f}" for v in o) for s, o in self.offsets_deg.items())
        return (
            f"joint offsets {verdict} the residual (reduced chi2 {self.chi2_without:.2f} -> {self.chi2_with:.2f}, "
            f"rms {self.rms_mm_without:.2f} -> {self.rms_mm_with:.2f} mm); offsets J1-J5 deg {offs}"
        )


def compare_joint_offsets(
    observations: Sequence[Observation],
    arm_q: Mapping[int, Mapping[str, np.ndarray]],
    cameras: Sequence[str] | None = None,
    cfg: SolverConfig | None = None,
) -> tuple[Solution, Solution, OffsetReport]:
    """Solve without and with per-joint zero offsets; 'improves' means the reduced chi-square drops by 10 %+."""
    cfg = cfg or SolverConfig()
    plain = solve(observations, arm_q, cameras, dataclasses.replace(cfg, estimate_joint_offsets=False))
    with_off = solve(observations, arm_q, cameras, dataclasses.replace(cfg, estimate_joint_offsets=True))
    report = OffsetReport(
        improves=with_off.reduced_chi2 < 0.9 * plain.reduced_chi2,
        rms_mm_without=plain.rms_mm,
        rms_mm_with=with_off.rms_mm,
        chi2_without=plain.reduced_chi2,
        chi2_with=with_off.reduced_chi2,
        offsets_deg={
            s: [math.degrees(float(v)) for v in o[list(OFFSET_JOINTS)]] for s, o in with_off.joint_offsets_rad.items()
        },
    )
    return plain, with_off, report
