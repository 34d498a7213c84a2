"""Clearance profile r(d): hand-computed cases, invalid beams, mount pose, and a brute-force cross-check."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tripilot.shared.feedback.clearance import (
    ClearanceConfig,
    bin_angles_rad,
    clearance_from_points,
    clearance_profile,
)
from tripilot.shared.messages import Box2D, ClearanceProfile, Header, Pose2D

FOOTPRINT = Box2D(x_min_m=-0.4, x_max_m=0.4, y_min_m=-0.3, y_max_m=0.3)
CFG = ClearanceConfig()  # 360 bins, 3 m cap, no margin
ANGLES = bin_angles_rad(360)


def _bin(deg: float) -> int:
    """Index of the bin whose centre is ``deg`` (centres sit at half degrees)."""
    i = int(np.argmin(np.abs(np.degrees(ANGLES) - deg)))
    assert abs(math.degrees(ANGLES[i]) - deg) < 1e-9
    return i


def _scan(*beams: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    ang = np.array([a for a, _ in beams], dtype=np.float64)
    rng = np.array([r for _, r in beams], dtype=np.float64)
    return ang, rng


def test_bins_match_the_message_definition() -> None:
    msg = ClearanceProfile(
        header=Header(schema=1, source="t", seq=1, t_mono_ns=0, t_wall_ns=0),
        scan_seq=1,
        scan_t_mono_ns=0,
        clearance_m=np.zeros(360),
        max_range_m=3.0,
        footprint=FOOTPRINT,
    )
    assert np.allclose(msg.bin_angles_rad(), ANGLES)


def test_single_point_straight_ahead() -> None:
    # Lidar at x = 0.3 on the centre line, one beam straight ahead at 1.0 m: the point is at x = 1.3,
    # 0.9 m beyond the footprint's front face (x = 0.4).
    ang, rng = _scan((0.0, 1.0))
    r = clearance_profile(ang, rng, Pose2D(x_m=0.3), FOOTPRINT, None, CFG)
    assert r.shape == (360,)
    for deg in (0.5, -0.5, 10.5, 17.5):
        assert r[_bin(deg)] == pytest.approx(0.9 / math.cos(math.radians(deg)), abs=1e-5)
    # The front face (half-width 0.3) passes beside the point beyond atan(0.3 / 0.9) = 18.43 degrees.
    assert r[_bin(18.5)] == pytest.approx(3.0)
    # Directions away from the obstacle, and sideways, are free.
    for deg in (90.5, -90.5, 179.5, -179.5, 135.5, 45.5):
        assert r[_bin(deg)] == pytest.approx(3.0)


def test_wall_ahead_is_a_secant() -> None:
    ys = np.arange(-2.0, 2.0001, 0.01)
    pts = np.stack([np.full_like(ys, 1.3), ys], axis=1)
    r = clearance_from_points(pts, FOOTPRINT, None, CFG)
    deg = np.degrees(ANGLES)
    ahead = np.abs(deg) < 68.0  # the wall (2.0 + 0.3 m half-extent wide) subtends +-68.6 deg at 0.9 m
    expected = np.minimum(0.9 / np.cos(ANGLES[ahead]), 3.0)
    assert np.allclose(r[ahead], expected, atol=1e-4)
    assert np.all(r[np.abs(deg) > 90.0] == pytest.approx(3.0))


def test_carried_box_that_sticks_out_blocks_sooner() -> None:
    ang, rng = _scan((0.0, 1.0))
    mount = Pose2D(x_m=0.3)
    bare = clearance_profile(ang, rng, mount, FOOTPRINT, None, CFG)
    box = Box2D(x_min_m=0.2, x_max_m=0.9, y_min_m=-0.35, y_max_m=0.35)
    carried = clearance_profile(ang, rng, mount, FOOTPRINT, box, CFG)
    assert bare[_bin(0.5)] == pytest.approx(0.9 / math.cos(math.radians(0.5)), abs=1e-5)
    assert carried[_bin(0.5)] == pytest.approx(0.4 / math.cos(math.radians(0.5)), abs=1e-5)
    # Wider than the footprint, so it also blocks directions the footprint alone passes by.
    assert bare[_bin(22.5)] == pytest.approx(3.0)
    assert carried[_bin(22.5)] == pytest.approx(0.4 / math.cos(math.radians(22.5)), abs=1e-5)
    assert np.all(carried <= bare + 1e-9)


def test_carried_box_sideways() -> None:
    pts = np.array([[0.0, 1.0]])
    box = Box2D(x_min_m=-0.2, x_max_m=0.2, y_min_m=0.0, y_max_m=0.6)
    bare = clearance_from_points(pts, FOOTPRINT, None, CFG)
    carried = clearance_from_points(pts, FOOTPRINT, box, CFG)
    assert bare[_bin(89.5)] == pytest.approx(0.7 / math.sin(math.radians(89.5)), abs=1e-5)
    assert carried[_bin(89.5)] == pytest.approx(0.4 / math.sin(math.radians(89.5)), abs=1e-5)
    assert carried[_bin(-89.5)] == pytest.approx(3.0)


def test_invalid_beams_are_ignored() -> None:
    ang, rng = _scan((0.0, 0.0), (0.01, float("nan")), (-0.01, float("inf")), (math.pi / 2, 0.0))
    r = clearance_profile(ang, rng, Pose2D(x_m=0.3), FOOTPRINT, None, CFG)
    assert np.all(r == pytest.approx(3.0))
    ang2, rng2 = _scan((0.0, 0.0), (0.0, 1.0))
    r2 = clearance_profile(ang2, rng2, Pose2D(x_m=0.3), FOOTPRINT, None, CFG)
    assert r2[_bin(0.5)] == pytest.approx(0.9 / math.cos(math.radians(0.5)), abs=1e-5)


def test_mount_offset_and_yaw() -> None:
    # The lidar sits at (0.3, 0.1) turned 90 degrees left: its beam 0 looks along base +y.
    mount = Pose2D(x_m=0.3, y_m=0.1, yaw_rad=math.pi / 2)
    ang, rng = _scan((0.0, 1.0))
    r = clearance_profile(ang, rng, mount, FOOTPRINT, None, CFG)
    # Point at (0.3, 1.1): 0.8 m beyond the left side (y = 0.3).
    assert r[_bin(89.5)] == pytest.approx(0.8 / math.sin(math.radians(89.5)), abs=1e-5)
    assert r[_bin(0.5)] == pytest.approx(3.0)
    # Its beam at -90 degrees looks along base +x: point at (1.3, 0.1).
    r2 = clearance_profile(*_scan((-math.pi / 2, 1.0)), mount, FOOTPRINT, None, CFG)
    assert r2[_bin(0.5)] == pytest.approx(0.9 / math.cos(math.radians(0.5)), abs=1e-5)


def test_own_returns_inside_the_outline_are_ignored() -> None:
    pts = np.array([[0.1, 0.0], [-0.3, 0.2]])
    assert np.all(clearance_from_points(pts, FOOTPRINT, None, CFG) == pytest.approx(3.0))
    # A point inside the carried box is the box itself.
    box = Box2D(x_min_m=0.3, x_max_m=1.0, y_min_m=-0.2, y_max_m=0.2)
    assert np.all(clearance_from_points(np.array([[0.8, 0.0]]), FOOTPRINT, box, CFG) == pytest.approx(3.0))


def test_margin_inflates_the_outline_and_blocks_towards_points_inside_it() -> None:
    cfg = ClearanceConfig(footprint_margin_m=0.05)
    r = clearance_from_points(np.array([[1.3, 0.0]]), FOOTPRINT, None, cfg)
    assert r[_bin(0.5)] == pytest.approx(0.85 / math.cos(math.radians(0.5)), abs=1e-5)
    # A point 2 cm in front of the footprint is inside the 5 cm margin: touching in every direction
    # that closes on it, free in the others.
    r = clearance_from_points(np.array([[0.42, 0.0]]), FOOTPRINT, None, cfg)
    deg = np.degrees(ANGLES)
    assert np.all(r[np.abs(deg) < 89.0] == 0.0)
    assert np.all(r[np.abs(deg) > 91.0] == pytest.approx(3.0))


def test_cap_and_empty_scan() -> None:
    cfg = ClearanceConfig(n_bins=90, max_range_m=1.5)
    assert np.all(clearance_from_points(np.zeros((0, 2)), FOOTPRINT, None, cfg) == 1.5)
    r = clearance_from_points(np.array([[5.0, 0.0]]), FOOTPRINT, None, cfg)
    assert r.shape == (90,) and np.all(r == 1.5)


def _brute_force(pts: np.ndarray, boxes: list[Box2D], n: int, cap: float, margin: float) -> np.ndarray:
    """Every bin against every point with a plain slab test (float64), the definition of r(d)."""
    th = bin_angles_rad(n)
    d = np.stack([np.cos(th), np.sin(th)], axis=1)
    out = np.full(n, cap)
    own = np.zeros(len(pts), dtype=bool)
    for b in boxes:
        own |= (pts[:, 0] > b.x_min_m) & (pts[:, 0] < b.x_max_m) & (pts[:, 1] > b.y_min_m) & (pts[:, 1] < b.y_max_m)
    for b in boxes:
        lo_b = np.array([b.x_min_m - margin, b.y_min_m - margin])
        hi_b = np.array([b.x_max_m + margin, b.y_max_m + margin])
        for p in pts[~own]:
            if np.all(p > lo_b) and np.all(p < hi_b):
                nrm = p - np.clip(p, [b.x_min_m, b.y_min_m], [b.x_max_m, b.y_max_m])
                out = np.where(d @ nrm > 1e-3 * np.linalg.norm(nrm), 0.0, out)
                continue
            with np.errstate(divide="ignore", invalid="ignore"):
                t1 = (p - hi_b) / d
                t2 = (p - lo_b) / d
            t_near = np.minimum(t1, t2).max(axis=1)
            t_far = np.maximum(t1, t2).min(axis=1)
            hit = (t_near <= t_far) & (t_far > 0)
            out = np.where(hit, np.minimum(out, np.maximum(t_near, 0.0)), out)
    return out


def test_matches_brute_force_on_random_scenes() -> None:
    rs = np.random.default_rng(7)
    for _ in range(60):
        n = int(rs.choice([8, 36, 90, 360, 361, 720]))
        fp = Box2D(
            x_min_m=-rs.uniform(0.1, 0.6),
            x_max_m=rs.uniform(0.1, 0.6),
            y_min_m=-rs.uniform(0.1, 0.5),
            y_max_m=rs.uniform(0.1, 0.5),
        )
        boxes = [fp]
        carried = None
        if rs.random() < 0.5:
            x0, y0 = rs.uniform(-1.0, 1.0, size=2)
            carried = Box2D(
                x_min_m=x0, x_max_m=x0 + rs.uniform(0.05, 1.0), y_min_m=y0, y_max_m=y0 + rs.uniform(0.05, 1.0)
            )
            boxes.append(carried)
        margin = float(rs.choice([0.0, 0.0, 0.04]))
        cap = float(rs.uniform(0.5, 5.0))
        pts = rs.uniform(-3.0, 3.0, size=(int(rs.integers(1, 40)), 2))
        cfg = ClearanceConfig(n_bins=n, max_range_m=cap, footprint_margin_m=margin)
        fast = clearance_from_points(pts, fp, carried, cfg)
        slow = _brute_force(pts, boxes, n, cap, margin)
        assert np.allclose(fast, slow, atol=1e-4), (n, margin, np.abs(fast - slow).max())
