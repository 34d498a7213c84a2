"""Camera calibration: solve time for 10 and 100 poses, and accuracy against pixel noise (a PNG plot).

Synthetic data (:mod:`tripilot.shared.calibration.synthetic`): the board lies on the table,
both wrist cameras and the head look at it from the default pose plan (jittered for more
poses), the true mounts are 20 mm / 2 deg off the design, the corners get Gaussian pixel
noise and go through solvePnP like real detections.

Baseline, measured in the same run on the same data: OpenCV's closed-form robot-world /
hand-eye solver (``cv2.calibrateRobotWorldHandEye``, Shah's method) for each wrist camera
alone: it needs no starting guess but ignores the head, the weights and outliers.

Goal: a 10-pose solve of all three cameras well under 1 s (it runs once per calibration,
so this is a usability bound, not a control-loop one); wrist error at 0.5 px noise below
2 mm / 0.2 deg (the accuracy the simulation test asks for).

    python benchmarks/bench_calibration.py [--repeats 20] [--plot artifacts/calibration_noise.png]
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import row, verdict

from tripilot.shared import description as desc
from tripilot.shared.calibration import synthetic
from tripilot.shared.calibration.detect import BoardSpec, Intrinsics, import_cv2
from tripilot.shared.calibration.poses import plan
from tripilot.shared.calibration.se3 import pose_error
from tripilot.shared.calibration.solver import SolverConfig, camera_side, gripper_pose, solve

CAMS = desc.CAMERA_NAMES
BOARD_AT = (0.66, 0.0, 0.75)
SOLVE_GOAL_S = 1.0
NOISE_GOAL = (0.5, 2.0, 0.2)  # at this noise (px): wrist error below the 2 mm / 0.2 deg
#: The noise sweep goes past the default reprojection gate (1.5 px) on purpose: keep every view.
NOISY = SolverConfig(max_reproj_px=10.0)


def board_pose() -> np.ndarray:
    R = desc.rpy_matrix((math.pi, 0.0, math.pi / 2 + 0.2))
    w, h = BoardSpec().size_m
    return desc.make_T(R, np.asarray(BOARD_AT) + np.array([0.0, 0.0, 0.002]) - R @ np.array([w / 2, h / 2, 0.0]))


def intrinsics() -> dict[str, Intrinsics]:
    return {c: Intrinsics(640, 480, *desc.intrinsics_from_fovy(desc.ROBOT.camera(c).fovy_deg, 640, 480)) for c in CAMS}


def poses(n: int, base: list[dict[str, np.ndarray]], seed: int) -> list[dict[str, np.ndarray]]:
    """The plan's poses, then jittered copies of them (0.06 rad a joint) up to n."""
    rng = np.random.default_rng(seed)
    out = list(base[:n])
    while len(out) < n:
        q = base[len(out) % len(base)]
        out.append({s: v + rng.normal(0.0, 0.06, 6) for s, v in q.items()})
    return out


def opencv_baseline(data: synthetic.SyntheticData, cam: str) -> np.ndarray:
    """G_T_C from cv2.calibrateRobotWorldHandEye on the same detections (world = board, base = robot base)."""
    cv2 = import_cv2()
    side = camera_side(cam)
    R_w2c, t_w2c, R_b2g, t_b2g = [], [], [], []
    for ob in data.observations:
        if ob.camera != cam:
            continue
        Z = ob.T_cam_board  # board (world) -> camera
        R_w2c.append(Z[:3, :3])
        t_w2c.append(Z[:3, 3].reshape(3, 1))
        G = np.linalg.inv(gripper_pose(side, data.arm_q[ob.pose][side]))  # base -> gripper
        R_b2g.append(G[:3, :3])
        t_b2g.append(G[:3, 3].reshape(3, 1))
    _, _, R_g2c, t_g2c = cv2.calibrateRobotWorldHandEye(R_w2c, t_w2c, R_b2g, t_b2g)
    T_g2c = desc.make_T(R_g2c, np.asarray(t_g2c).reshape(3))  # gripper -> camera
    out: np.ndarray = np.linalg.inv(T_g2c)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=20, help="solves per timing row")
    ap.add_argument("--seeds", type=int, default=5, help="noise draws per noise level")
    ap.add_argument("--plot", default="artifacts/calibration_noise.png", help="where to write the accuracy plot")
    args = ap.parse_args()
    base = plan(12, BOARD_AT)
    intr, T_board = intrinsics(), board_pose()
    errors = synthetic.random_mount_errors(CAMS, 20.0, 2.0, seed=5)
    print("camera calibration (synthetic; 3 cameras; mounts 20 mm / 2 deg off the design)")
    ok = True
    for n in (10, 100):
        data = synthetic.make(
            poses(n, base, 1), CAMS, intr, T_board, mount_error=errors, noise_px=0.3, seed=2, min_coverage=0.3
        )
        ours, theirs = [], []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            sol = solve(data.observations, data.arm_q, CAMS)
            ours.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            for c in ("left_wrist", "right_wrist"):
                opencv_baseline(data, c)
            theirs.append(time.perf_counter() - t0)
        print(row(f"{n} poses, {len(data.observations)} views: LM solve (s)", ours, "s"))
        print(row(f"{n} poses: baseline OpenCV hand-eye, 2 wrists (s)", theirs, "s"))
        errs = {c: pose_error(sol.cameras[c].T_parent_camera, data.true_mounts[c]) for c in CAMS}
        base_errs = {
            c: pose_error(opencv_baseline(data, c), data.true_mounts[c]) for c in ("left_wrist", "right_wrist")
        }
        print(
            "    error at 0.3 px: "
            + ", ".join(f"{c} {e[0]:.2f} mm {e[1]:.3f} deg" for c, e in errs.items())
            + " | baseline "
            + ", ".join(f"{c} {e[0]:.2f} mm {e[1]:.3f} deg" for c, e in base_errs.items())
        )
        if n == 10:
            good = float(np.median(ours)) < SOLVE_GOAL_S
            ok &= good
            print(f"  {verdict(good)}  10-pose solve median < {SOLVE_GOAL_S:g} s")
    noise = [0.0, 0.1, 0.2, 0.5, 1.0, 2.0]
    table: dict[str, list[tuple[float, float]]] = {c: [] for c in CAMS}
    table_cv: dict[str, list[tuple[float, float]]] = {"left_wrist": [], "right_wrist": []}
    q10 = poses(10, base, 1)
    for sigma in noise:
        per: dict[str, list[tuple[float, float]]] = {c: [] for c in (*CAMS, "cv_left_wrist", "cv_right_wrist")}
        for seed in range(args.seeds):
            data = synthetic.make(
                q10, CAMS, intr, T_board, mount_error=errors, noise_px=sigma, seed=10 + seed, min_coverage=0.3
            )
            sol = solve(data.observations, data.arm_q, CAMS, NOISY)
            for c in CAMS:
                per[c].append(pose_error(sol.cameras[c].T_parent_camera, data.true_mounts[c]))
            for c in ("left_wrist", "right_wrist"):
                per[f"cv_{c}"].append(pose_error(opencv_baseline(data, c), data.true_mounts[c]))
        for c in CAMS:
            table[c].append((float(np.median([e[0] for e in per[c]])), float(np.median([e[1] for e in per[c]]))))
        for c in table_cv:
            v = per[f"cv_{c}"]
            table_cv[c].append((float(np.median([e[0] for e in v])), float(np.median([e[1] for e in v]))))
        print(
            f"  noise {sigma:3.1f} px (10 poses, median of {args.seeds}): "
            + ", ".join(f"{c} {table[c][-1][0]:.2f} mm {table[c][-1][1]:.3f} deg" for c in CAMS)
            + " | baseline "
            + ", ".join(f"{c} {table_cv[c][-1][0]:.2f} mm {table_cv[c][-1][1]:.3f} deg" for c in table_cv)
        )
    i = noise.index(NOISE_GOAL[0])
    good = all(table[c][i][0] < NOISE_GOAL[1] and table[c][i][1] < NOISE_GOAL[2] for c in ("left_wrist", "right_wrist"))
    ok &= good
    print(f"  {verdict(good)}  wrist error at {NOISE_GOAL[0]} px < {NOISE_GOAL[1]} mm / {NOISE_GOAL[2]} deg")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("  (matplotlib missing: pip install 'tripilot-ff[plots]' for the plot)")
        return 0 if ok else 1
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for k, (ax, unit) in enumerate(zip(axes, ("translation error (mm)", "rotation error (deg)"), strict=True)):
        for c in CAMS:
            ax.plot(noise, [e[k] for e in table[c]], marker="o", label=f"{c} (LM, all cameras)")
        for c in table_cv:
            ax.plot(noise, [e[k] for e in table_cv[c]], ls="--", marker="x", label=f"{c} (OpenCV hand-eye)")
        ax.set_xlabel("corner noise sigma (px)")
        ax.set_ylabel(unit)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle(f"Calibration accuracy vs pixel noise (10 poses, 640x480, median of {args.seeds})")
    fig.tight_layout()
    out = Path(args.plot)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    print(f"  plot: {out}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
