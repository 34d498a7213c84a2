"""Clearance profile r(d) per 500-point lidar scan, against the obvious broadcast in the same run.

Scans are a cluttered room seen from a lidar at the front of the Ranger's
footprint (about 500 beams, 5 % invalid), with and without a carried box.
Baselines, timed on the same scans in the same run:

* ``broadcast``: the obvious exact method, every bin against every (point, box)
  pair as a 360 x 500 x 2 slab test in float32;
* ``floor``: the unavoidable work, turning the beams into base-frame points.

Goal: <= 0.5 ms per scan on this machine (the paper reports < 10 ms).

    python benchmarks/bench_clearance.py [--scans 3000]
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

from tripilot.shared.description import ROBOT
from tripilot.shared.feedback.clearance import (
    ClearanceConfig,
    bin_angles_rad,
    clearance_profile,
    scan_points_base,
)
from tripilot.shared.messages import Box2D, Pose2D

GOAL_MS = 0.5


def room_scan(rng: np.random.Generator, mount: Pose2D, n: int = 500) -> tuple[np.ndarray, np.ndarray]:
    """A 4 x 3 m room with a few round obstacles, ray-cast from the lidar, with noise and dropouts."""
    ang = np.linspace(-math.pi, math.pi, n, endpoint=False) + rng.uniform(0, 2 * math.pi / n)
    c, s = np.cos(ang + mount.yaw_rad), np.sin(ang + mount.yaw_rad)
    ox, oy = mount.x_m + rng.uniform(-0.5, 0.5), mount.y_m + rng.uniform(-0.4, 0.4)
    with np.errstate(divide="ignore"):
        tx = np.where(c > 0, (2.2 - ox) / c, (-1.8 - ox) / c)
        ty = np.where(s > 0, (1.5 - oy) / s, (-1.5 - oy) / s)
    r = np.minimum(tx, ty)
    for _ in range(5):
        cx, cy, rad = rng.uniform(-1.5, 2.0), rng.uniform(-1.3, 1.3), rng.uniform(0.05, 0.25)
        dx, dy = cx - ox, cy - oy
        b = dx * c + dy * s
        disc = b * b - (dx * dx + dy * dy - rad * rad)
        hit = (disc > 0) & (b > 0)
        t = b - np.sqrt(np.maximum(disc, 0.0))
        r = np.where(hit & (t > 0) & (t < r), t, r)
    r = r + rng.normal(0, 0.01, n)
    r[rng.random(n) < 0.05] = 0.0
    return ang, r


def broadcast(
    angles: np.ndarray, ranges: np.ndarray, mount: Pose2D, boxes: list[Box2D], cfg: ClearanceConfig
) -> np.ndarray:
    """The obvious exact method: every bin x every point x every box, slab test, float32."""
    pts = scan_points_base(angles, ranges, mount)
    own = np.zeros(pts.shape[0], dtype=bool)
    for b in boxes:  # the robot's own returns (inside the outline) are not obstacles
        own |= (pts[:, 0] > b.x_min_m) & (pts[:, 0] < b.x_max_m) & (pts[:, 1] > b.y_min_m) & (pts[:, 1] < b.y_max_m)
    pts = pts[~own]
    th = bin_angles_rad(cfg.n_bins).astype(np.float32)
    d = np.stack([np.cos(th), np.sin(th)], axis=1)
    inv = 1.0 / np.where(np.abs(d) < 1e-9, np.float32(1e-9), d)
    out = np.full(cfg.n_bins, np.float32(cfg.max_range_m))
    for b in boxes:
        lo = pts - np.array([b.x_max_m, b.y_max_m], dtype=np.float32)
        hi = pts - np.array([b.x_min_m, b.y_min_m], dtype=np.float32)
        t1 = lo[None, :, :] * inv[:, None, :]
        t2 = hi[None, :, :] * inv[:, None, :]
        near = np.minimum(t1, t2).max(axis=2)
        far = np.maximum(t1, t2).min(axis=2)
        hit = (near <= far) & (near > 0)
        out = np.minimum(out, np.where(hit, near, np.inf).min(axis=1))
    return out


def time_us(fn, args_list: list[tuple]) -> np.ndarray:
    out = np.empty(len(args_list))
    for i, args in enumerate(args_list):
        t0 = time.perf_counter()
        fn(*args)
        out[i] = time.perf_counter() - t0
    return out * 1e3


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scans", type=int, default=3000)
    args = ap.parse_args()
    cfg = ClearanceConfig()
    rng = np.random.default_rng(0)
    mount = ROBOT.lidar.mount
    footprint = ROBOT.base.footprint
    carried = Box2D(x_min_m=0.25, x_max_m=0.85, y_min_m=-0.35, y_max_m=0.35)
    scans = [room_scan(rng, mount) for _ in range(200)]
    print(f"clearance profile: {len(scans[0][0])}-beam scans, {cfg.n_bins} bins, cap {cfg.max_range_m} m")
    # Correctness first: the fast method equals the broadcast one on these scans.
    worst = 0.0
    for ang, r in scans[:50]:
        for box in (None, carried):
            boxes = [footprint] + ([box] if box else [])
            fast = clearance_profile(ang, r, mount, footprint, box, cfg)
            worst = max(worst, float(np.max(np.abs(fast - broadcast(ang, r, mount, boxes, cfg)))))
    print(f"  max |fast - broadcast| over 100 profiles: {worst:.2e} m")
    ok = worst < 1e-3
    reps = max(1, args.scans // len(scans))
    for label, box in (("footprint only", None), ("footprint + carried box", carried)):
        calls = [(a, r, mount, footprint, box, cfg) for a, r in scans] * reps
        for a in calls[:50]:
            clearance_profile(*a)
        fast = time_us(clearance_profile, calls)
        boxes = [footprint] + ([box] if box else [])
        slow = time_us(broadcast, [(a, r, mount, boxes, cfg) for a, r in scans[:100]])
        floor = time_us(scan_points_base, [(a, r, mount) for a, r, *_ in calls])
        print(label)
        print(row("clearance_profile", fast))
        print(row("baseline: broadcast 360 x 500 slab test", slow))
        print(row("floor: beams -> base-frame points", floor))
        p50, p99 = float(np.percentile(fast, 50)), float(np.percentile(fast, 99))
        print(f"  speed-up vs broadcast: {np.median(slow) / p50:.1f}x at p50; {p50 / np.median(floor):.1f}x the floor")
        good = p50 <= GOAL_MS
        ok &= good
        print(f"  goal p50 <= {GOAL_MS} ms: {verdict(good)} (p99 {p99:.3f} ms)")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
