"""Calibrate the head and wrist cameras: pose the arms, detect the ChArUco board, solve on SE(3), save.

    tripilot calibrate                                  # simulation: MuJoCo robot, table and board
    tripilot calibrate --mount-error 30,3               # simulation with true mounts 30 mm / 3 deg off
    tripilot calibrate --hardware --rig rig.toml --out calibration.json
    tripilot calibrate --hardware --manual              # place the arms by hand, Enter at each pose

With the board lying flat at ``--board-at`` (base frame; default the simulated table's
spot, 0.66 m ahead of the base centre at table height), the arms move slowly (the robot's
start-up ramp speed, joint limits clamped) through ``--poses`` viewpoints (ten, as in the
paper) from the default plan, or the operator places them (``--manual``: no arm targets
are sent, the joints are read after each placement; the arms must be compliant, e.g. in
the PiPER's teach mode). At each pose every camera looks for the
board; then all detections are solved together (docs/calibration.md). The summary lists
each camera's mount, its change from the design, its uncertainty and residuals.

A clearly bad calibration is not saved (exit 1), and the summary says why: a camera's
uncertainty or residual above the limits, too many rejected views, or a mount implausibly
far from the design. On the rig this command owns the robot's buses while it runs: stop
``tripilot robot`` first. The file is then given to the robot with
``--set calibration_file=FILE``.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import msgspec
import numpy as np

from tripilot.shared import description as desc
from tripilot.shared.calibration import file as calfile
from tripilot.shared.calibration.detect import BoardDetector, BoardSpec, Intrinsics
from tripilot.shared.calibration.se3 import pose_error
from tripilot.shared.calibration.solver import (
    Observation,
    OffsetReport,
    Solution,
    SolverConfig,
    compare_joint_offsets,
    nominal_mount,
    solve,
)
from tripilot.shared.errors import CalibrationError, ConfigError
from tripilot.shared.runtime import setup_logging

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class QualityLimits:
    """What 'clearly bad' means: beyond any of these the calibration is refused."""

    max_std_mm: float = 2.0
    max_std_deg: float = 0.2
    max_rms_mm: float = 5.0
    max_rms_deg: float = 0.5
    #: A mount this far from the design is a swapped camera or a wrong board size, not a calibration.
    max_from_design_mm: float = 100.0
    max_from_design_deg: float = 30.0
    min_inlier_share: float = 0.7


@dataclass
class View:
    camera: str
    image: np.ndarray
    intrinsics: Intrinsics


class CalibrationRig(Protocol):
    """What the command drives: the simulated rig or the real robot's backend."""

    cameras: tuple[str, ...]

    def move_to(self, q: dict[str, np.ndarray]) -> dict[str, np.ndarray]: ...

    def capture_views(self) -> list[View]: ...

    def close(self) -> None: ...


class SimRig:
    """:class:`~tripilot.shared.calibration.sim.SimCalibrationRig` behind the command's interface."""

    def __init__(
        self,
        width: int,
        height: int,
        mount_error: dict[str, np.ndarray] | None,
        board: BoardSpec | None = None,
        board_at: Sequence[float] = (0.66, 0.0, 0.75),
    ) -> None:
        from tripilot.shared.calibration.sim import SimCalibrationRig

        x, y, z = (float(v) for v in board_at)
        self.sim = SimCalibrationRig(
            board, width=width, height=height, mount_error=mount_error, board_centre_m=(x, y, z)
        )
        self.cameras = self.sim.cameras

    def move_to(self, q: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return self.sim.move_to(q)

    def capture_views(self) -> list[View]:
        return [View(c.camera, c.image, c.intrinsics) for c in self.sim.capture().values()]

    def read_q(self) -> dict[str, np.ndarray]:
        return {s: v.copy() for s, v in self.sim.q.items()}

    def close(self) -> None:
        self.sim.close()


class BackendRig:
    """The robot's own backend (hardware, or anything with cameras): slow ramped moves, settle, capture.

    Moves go through the robot service's :class:`CommandFilter` (joint limits, start-up ramp
    speed) at follower gains; a move that does not settle in ``settle_timeout_s`` is an error.
    """

    def __init__(self, backend: Any, *, manual: bool, ramp_radps: float = 0.3, settle_timeout_s: float = 8.0) -> None:
        from tripilot.services.robot.backend import ArmTargets
        from tripilot.services.robot.safety import CommandFilter, SafetyConfig

        self.backend = backend
        self.manual = manual
        self._ArmTargets = ArmTargets
        self.filter = CommandFilter(backend.spec, SafetyConfig(start_ramp_speed_radps=ramp_radps))
        self.cameras: tuple[str, ...] = tuple(getattr(backend, "camera_names", ()))
        self.settle_timeout_s = settle_timeout_s
        backend.connect()
        self.cameras = tuple(getattr(backend, "camera_names", ()))
        n = len(backend.spec.arm_joint_names)
        self._kp, self._kd = np.full(n, 7.0), np.full(n, 0.8)

    def read_q(self) -> dict[str, np.ndarray]:
        q = self.backend.read().arm_q_rad
        return {"left": q[:6].copy(), "right": q[6:].copy()}

    def move_to(self, q: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        if self.manual:
            return self.read_q()
        target = np.concatenate([q["left"], q["right"]])
        now = time.monotonic()
        self.filter.begin_ramp(self.backend.read().arm_q_rad, now)
        deadline = now + self.settle_timeout_s + float(np.max(np.abs(target - self.backend.read().arm_q_rad))) / 0.3
        still_since: float | None = None
        while True:
            now = time.monotonic()
            self.backend.step(now)
            cmd = self.filter.arm(target, now)
            self.backend.write_arms(
                self._ArmTargets(
                    q_rad=cmd,
                    dq_radps=np.zeros(12),
                    kp=self._kp,
                    kd=self._kd,
                    tau_ff_nm=np.zeros(12),
                    gripper_m=np.zeros(2),
                )
            )
            s = self.backend.read()
            if s.faults:
                self.backend.safe_stop()
                raise CalibrationError(f"the robot reported faults while moving: {', '.join(s.faults)}")
            settled = not self.filter.ramping and float(np.max(np.abs(s.arm_dq_radps))) < 0.01
            still_since = (still_since or now) if settled else None
            if still_since is not None and now - still_since > 0.5:
                return self.read_q()
            if now > deadline:
                self.backend.safe_stop()
                raise CalibrationError("an arm did not reach its calibration pose in time (blocked?); stopped")
            time.sleep(0.002)

    def capture_views(self, timeout_s: float = 3.0) -> list[View]:
        t0_ns = time.monotonic_ns()
        self.backend.poll_images()  # drop what was captured while moving
        got: dict[str, View] = {}
        end = time.monotonic() + timeout_s
        while time.monotonic() < end and len(got) < len(self.cameras):
            self.backend.step(time.monotonic())
            for img in self.backend.poll_images():
                if img.stream == "color" and img.t_mono_ns >= t0_ns:
                    h, w = img.pixels.shape[:2]
                    got[img.camera] = View(
                        img.camera, img.pixels, Intrinsics(w, h, img.fx_px, img.fy_px, img.cx_px, img.cy_px)
                    )
            time.sleep(0.005)
        return list(got.values())

    def close(self) -> None:
        self.backend.safe_stop()
        self.backend.close()


# --------------------------------------------------------------------------- the procedure


@dataclass
class Collected:
    observations: list[Observation]
    arm_q: dict[int, dict[str, np.ndarray]]
    seen: dict[str, int]


def collect(
    rig: Any, poses: Sequence[dict[str, np.ndarray]] | None, n_manual: int, detector: BoardDetector, progress: bool
) -> Collected:
    """Visit every pose (or wait for the operator), detect the board in every camera."""
    from tqdm import tqdm

    obs: list[Observation] = []
    arm_q: dict[int, dict[str, np.ndarray]] = {}
    seen = {c: 0 for c in rig.cameras}
    n = len(poses) if poses is not None else n_manual
    for i in tqdm(range(n), desc="calibration poses", disable=not progress, unit="pose"):
        if poses is not None:
            q = rig.move_to(poses[i])
        else:
            input(f"pose {i + 1}/{n}: place the arms so the wrist cameras see the board, then press Enter ")
            q = rig.read_q()
        arm_q[i] = q
        found = []
        for view in rig.capture_views():
            det = detector.detect(view.camera, view.image, view.intrinsics)
            if det is not None:
                obs.append(det.observation(i))
                seen[view.camera] = seen.get(view.camera, 0) + 1
                found.append(f"{view.camera} ({det.n_corners} corners, {det.reproj_rms_px:.2f} px)")
        log.info("pose %d: board seen by %s", i, ", ".join(found) or "no camera")
    return Collected(obs, arm_q, seen)


def judge(sol: Solution, limits: QualityLimits) -> list[str]:
    """Every reason the calibration is clearly bad (empty: good enough to save)."""
    bad = []
    for c in sol.cameras.values():
        if not (math.isfinite(c.std_mm) and c.std_mm <= limits.max_std_mm):
            bad.append(f"{c.name}: uncertainty {c.std_mm:.2f} mm > {limits.max_std_mm:g} mm (add varied poses)")
        if not (math.isfinite(c.std_deg) and c.std_deg <= limits.max_std_deg):
            bad.append(f"{c.name}: uncertainty {c.std_deg:.3f} deg > {limits.max_std_deg:g} deg (add varied poses)")
        if c.rms_mm > limits.max_rms_mm or c.rms_deg > limits.max_rms_deg:
            bad.append(
                f"{c.name}: residual {c.rms_mm:.2f} mm / {c.rms_deg:.3f} deg is above {limits.max_rms_mm:g} mm / "
                f"{limits.max_rms_deg:g} deg (wrong board size, intrinsics or joint zeros?)"
            )
        dmm, ddeg = pose_error(c.T_parent_camera, nominal_mount(c.name))
        if dmm > limits.max_from_design_mm or ddeg > limits.max_from_design_deg:
            bad.append(
                f"{c.name}: mount is {dmm:.0f} mm / {ddeg:.1f} deg from the design (more than "
                f"{limits.max_from_design_mm:g} mm / {limits.max_from_design_deg:g} deg): swapped cameras or a wrong "
                "board size?"
            )
        total = c.n_used + c.n_rejected
        if total and c.n_used / total < limits.min_inlier_share:
            bad.append(f"{c.name}: only {c.n_used} of {total} views were usable")
    return bad


def summary(sol: Solution, offsets: OffsetReport | None, seen: dict[str, int], n_poses: int) -> str:
    lines = [
        f"{'camera':<12} {'seen':>5} {'used':>5} {'vs design':>17} {'std':>16} {'residual rms':>17}",
    ]
    for c in sol.cameras.values():
        dmm, ddeg = pose_error(c.T_parent_camera, nominal_mount(c.name))
        lines.append(
            f"{c.name:<12} {seen.get(c.name, 0):>2}/{n_poses:<2} {c.n_used:>5} {dmm:>7.1f} mm {ddeg:>5.2f} deg "
            f"{c.std_mm:>6.2f} mm {c.std_deg:>5.3f} deg {c.rms_mm:>6.2f} mm {c.rms_deg:>5.3f} deg"
        )
    lines.append(
        f"{len(sol.residuals)} edges, {sol.iterations} LM iterations, reduced chi2 {sol.reduced_chi2:.2f}, "
        f"rms {sol.rms_mm:.2f} mm / {sol.rms_deg:.3f} deg, {len(sol.rejected)} views rejected"
    )
    lines += [f"  rejected: {r}" for r in sol.rejected[:10]]
    worst = sorted(sol.residuals, key=lambda e: -e.whitened)[:3]
    lines += [
        f"  worst edge: {e.camera} pose {e.pose}: {e.translation_mm:.2f} mm {e.rotation_deg:.3f} deg "
        f"(weight {e.weight:.2f})"
        for e in worst
    ]
    if offsets is not None:
        lines.append(offsets.line())
    return "\n".join(lines)


def to_file(
    sol: Solution, board: BoardSpec, source: str, n_poses: int, offsets: OffsetReport | None
) -> calfile.CalibrationFile:
    return calfile.CalibrationFile(
        format=calfile.FORMAT,
        version=calfile.VERSION,
        created_utc=calfile.now_utc(),
        source=source,  # type: ignore[arg-type]
        description_id=desc.description_id(),
        board={
            "squares_x": board.squares_x,
            "squares_y": board.squares_y,
            "square_m": board.square_m,
            "marker_m": board.marker_m,
            "dictionary": board.dictionary,
        },
        cameras={
            c.name: calfile.CameraCalibration(
                parent=c.parent,
                T_parent_camera=[[float(v) for v in row] for row in c.T_parent_camera],
                std_mm=c.std_mm,
                std_deg=c.std_deg,
                rms_mm=c.rms_mm,
                rms_deg=c.rms_deg,
                n_used=c.n_used,
            )
            for c in sol.cameras.values()
        },
        quality=calfile.Quality(
            rms_mm=sol.rms_mm,
            rms_deg=sol.rms_deg,
            reduced_chi2=sol.reduced_chi2,
            n_poses=n_poses,
            n_edges=len(sol.residuals),
            n_rejected=len(sol.rejected),
            joint_offsets=offsets.line() if offsets is not None else "",
        ),
        joint_offsets_rad={s: [float(x) for x in v] for s, v in sol.joint_offsets_rad.items()},
    )


@dataclass
class Outcome:
    solution: Solution
    offsets: OffsetReport | None
    problems: list[str]
    file: calfile.CalibrationFile
    collected: Collected


def calibrate(
    rig: Any,
    *,
    n_poses: int = 10,
    board: BoardSpec | None = None,
    board_at: Sequence[float] = (0.66, 0.0, 0.75),
    manual: bool = False,
    joint_offsets: bool = False,
    solver: SolverConfig | None = None,
    limits: QualityLimits | None = None,
    source: str = "sim",
    progress: bool = False,
    poses: Sequence[dict[str, np.ndarray]] | None = None,
) -> Outcome:
    """The whole procedure without the command line: collect, solve, judge, and build the file.

    ``poses`` replaces the default plan (``n_poses`` viewpoints of the board at ``board_at``).
    """
    from tripilot.shared.calibration.poses import plan

    board = board or BoardSpec()
    detector = BoardDetector(board)
    if poses is not None:
        n_poses = len(poses)
    elif not manual:
        poses = plan(n_poses, board_at)
    got = collect(rig, poses, n_poses, detector, progress)
    cfg = solver or SolverConfig()
    cams = [c for c in rig.cameras]
    report = None
    if joint_offsets:
        plain, with_off, report = compare_joint_offsets(got.observations, got.arm_q, cams, cfg)
        sol = with_off if report.improves else plain
    else:
        sol = solve(got.observations, got.arm_q, cams, cfg)
    problems = judge(sol, limits or QualityLimits())
    return Outcome(sol, report, problems, to_file(sol, board, source, n_poses, report), got)


# --------------------------------------------------------------------------- command line


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--hardware", action="store_true", help="calibrate the real rig (default: the MuJoCo simulation)")
    p.add_argument("--rig", metavar="FILE", default="", help="rig config for --hardware (default: the example rig)")
    p.add_argument("--manual", action="store_true", help="the operator places the arms (Enter at each pose)")
    p.add_argument("--poses", type=int, default=10, help="number of calibration poses (default 10, as in the paper)")
    p.add_argument("--out", metavar="FILE", default="calibration.json", help="where to write the calibration")
    p.add_argument(
        "--board-at", metavar="X,Y,Z", default="0.66,0,0.75", help="board centre in the base frame (m), lying flat"
    )
    p.add_argument(
        "--board", metavar="NX,NY,SQUARE,MARKER", default="7,5,0.04,0.03", help="ChArUco squares and sides (m)"
    )
    p.add_argument("--joint-offsets", action="store_true", help="also estimate per-joint zero offsets (J1-J5)")
    p.add_argument("--width", type=int, default=640, help="simulation: rendered width (px)")
    p.add_argument("--height", type=int, default=480, help="simulation: rendered height (px)")
    p.add_argument(
        "--mount-error",
        metavar="MM,DEG",
        default="20,2",
        help="simulation: displace the true camera mounts by this much (random directions) unbeknown to the solver",
    )
    p.add_argument("--seed", type=int, default=0, help="simulation: seed of the mount displacement")
    p.add_argument("--dry-run", action="store_true", help="solve and report, but do not write the file")
    p.add_argument("--json", action="store_true", help="print the result as JSON")


def _floats(text: str, n: int, what: str) -> list[float]:
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        raise ConfigError(f"{what}: {text!r} is not {n} comma-separated numbers") from None
    if len(vals) != n:
        raise ConfigError(f"{what}: {text!r} needs {n} comma-separated numbers")
    return vals


def run(args: argparse.Namespace) -> int:
    from tripilot.shared.calibration.synthetic import random_mount_errors

    setup_logging("INFO")
    logging.getLogger("OpenGL").setLevel(logging.WARNING)  # PyOpenGL announces its optional accelerator
    nx, ny, sq, mk = _floats(args.board, 4, "--board")
    board = BoardSpec(int(nx), int(ny), sq, mk)
    board.validate()
    board_at = _floats(args.board_at, 3, "--board-at")
    if args.poses < 1:
        raise ConfigError("--poses: must be at least 1")
    if args.hardware:
        from tripilot.services.robot.service import BACKENDS, RobotServiceConfig

        cfg = RobotServiceConfig(backend="hardware", rig_file=args.rig)
        rig: Any = BackendRig(BACKENDS["hardware"](cfg), manual=args.manual)
        source = "manual" if args.manual else "hardware"
    else:
        if args.manual:
            raise ConfigError("--manual places the real arms by hand: use it with --hardware")
        mm, deg = _floats(args.mount_error, 2, "--mount-error")
        errors = random_mount_errors(desc.CAMERA_NAMES, mm, deg, args.seed) if (mm or deg) else None
        rig = SimRig(args.width, args.height, errors, board, board_at)
        source = "sim"
    try:
        out = calibrate(
            rig,
            n_poses=args.poses,
            board=board,
            board_at=board_at,
            manual=args.manual,
            joint_offsets=args.joint_offsets,
            source=source,
            progress=sys.stderr.isatty(),
        )
        if not args.hardware:
            for c, res in out.solution.cameras.items():
                e_mm, e_deg = pose_error(res.T_parent_camera, rig.sim.true_mount(c))
                log.info("simulation truth: %s recovered within %.2f mm / %.3f deg", c, e_mm, e_deg)
    except CalibrationError as exc:
        print(f"tripilot calibrate: cannot calibrate: {exc}", file=sys.stderr)
        return 1
    finally:
        rig.close()
    text = summary(out.solution, out.offsets, out.collected.seen, args.poses)
    if args.json:
        json.dump(
            {
                "ok": not out.problems,
                "problems": out.problems,
                "calibration": json.loads(msgspec.json.encode(out.file)),
            },
            sys.stdout,
            indent=2,
        )
        sys.stdout.write("\n")
    else:
        print(text)
    if out.problems:
        print("refusing to save a clearly bad calibration:", file=sys.stderr)
        for p in out.problems:
            print(f"  {p}", file=sys.stderr)
        return 1
    if args.dry_run:
        print("dry run: not saved")
        return 0
    path = calfile.save(out.file, args.out)
    print(f"saved {path} (give it to the robot: tripilot robot --set calibration_file={path})")
    return 0
