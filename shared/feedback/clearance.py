"""Robot side: turn one lidar revolution into the clearance profile r(d).

For every planar direction ``d`` (the bin centres of
:meth:`tripilot.shared.messages.ClearanceProfile.bin_angles_rad`), ``r(d)`` is
how far the robot's outline can translate along ``d`` before it touches a lidar
point. The outline is the footprint united with the carried-object box, both
axis-aligned in the base frame and inflated by ``footprint_margin_m``; ``r(d)``
is capped at ``max_range_m``.

Geometry. Translating a box ``B`` by ``t d`` touches point ``p`` when ``t d``
enters the Minkowski box ``p - B``, so every (point, box) pair is an
axis-aligned box seen from the origin and ``r(d)`` is the first hit of the ray
``t d`` over all of them. A ray enters such a box through one of the (at most
two) faces that face the origin, and through the x-face at distance
``|x_face| / |cos d|``: for one bin, the nearest x-face covering it wins. So each
face is an angular interval of bins with a scalar key (its distance to the
origin along its normal), and the profile is an offline "minimum over the
intervals covering each bin" problem. That is solved with a sparse table: an
interval of length L is covered by the two blocks of size 2^floor(log2 L) at its
ends, so each face costs two ``np.minimum.at`` entries however wide it is, and
pushing the ~8 levels down yields the per-bin minimum. The work is O(points +
bins log bins) instead of the 360 x 500 x 2 ray-box broadcast (about 0.15-0.2
ms per 500-point scan here, float32, numpy only; see benchmarks/bench_clearance.py).

Points inside the raw outline are the robot's own returns (mast, arms, the
carried object itself) and are ignored: a real obstacle cannot be inside the
body. A point inside the margin band (inflated outline, not the raw one) is
already "touching": it blocks, at distance 0, every direction that brings the
outline closer to it (``d . n > 0``, ``n`` from the nearest outline point to it)
and leaves the others free.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from ..config import setting
from ..messages import Box2D, Pose2D

_TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class ClearanceConfig:
    """How the robot builds the clearance profile from a scan."""

    n_bins: int = setting(360, "Number of direction bins over the full circle", min=4, max=4096)
    max_range_m: float = setting(
        3.0, "Cap on r(d); farther obstacles read as this (the pedal cue needs only r_far)", min=0.1, max=50.0, unit="m"
    )
    footprint_margin_m: float = setting(
        0.0, "Inflate the footprint and carried box by this much before measuring", min=0.0, max=0.5, unit="m"
    )


@functools.lru_cache(maxsize=8)
def _bin_trig(n: int) -> tuple[np.ndarray, np.ndarray]:
    """|1/cos| and |1/sin| of the bin centres (float32), cached per bin count."""
    ang = -math.pi + (np.arange(n, dtype=np.float64) + 0.5) * (_TWO_PI / n)
    c = np.maximum(np.abs(np.cos(ang)), 1e-12)
    s = np.maximum(np.abs(np.sin(ang)), 1e-12)
    # Far from the face direction the product key * |1/cos| is huge but never used: the other face wins.
    inv_c = np.minimum(1.0 / c, 1e30).astype(np.float32)
    inv_s = np.minimum(1.0 / s, 1e30).astype(np.float32)
    inv_c.setflags(write=False)
    inv_s.setflags(write=False)
    return inv_c, inv_s


def bin_angles_rad(n_bins: int) -> np.ndarray:
    """Bin centre directions, exactly as :class:`ClearanceProfile` defines them."""
    out: np.ndarray = -math.pi + (np.arange(n_bins, dtype=np.float64) + 0.5) * (_TWO_PI / n_bins)
    return out


def scan_points_base(angles_rad: np.ndarray, ranges_m: np.ndarray, mount: Pose2D) -> np.ndarray:
    """Valid lidar returns as (N, 2) float32 points in the base frame (range 0 / non-finite dropped)."""
    r = np.asarray(ranges_m, dtype=np.float32)
    a = np.asarray(angles_rad, dtype=np.float32)
    valid = r > 0.0
    valid &= np.isfinite(r) & np.isfinite(a)
    r = r[valid]
    a = a[valid] + np.float32(mount.yaw_rad)
    pts = np.empty((r.shape[0], 2), dtype=np.float32)
    pts[:, 0] = r * np.cos(a) + np.float32(mount.x_m)
    pts[:, 1] = r * np.sin(a) + np.float32(mount.y_m)
    return pts


def _box_array(box: Box2D) -> tuple[float, float, float, float]:
    return (box.x_min_m, box.x_max_m, box.y_min_m, box.y_max_m)


def _inside(px: np.ndarray, py: np.ndarray, b: tuple[float, float, float, float]) -> np.ndarray:
    inside: np.ndarray = (px > b[0]) & (px < b[1]) & (py > b[2]) & (py < b[3])
    return inside


def clearance_profile(
    angles_rad: np.ndarray,
    ranges_m: np.ndarray,
    mount: Pose2D,
    footprint: Box2D,
    carried_box: Box2D | None,
    cfg: ClearanceConfig,
) -> np.ndarray:
    """r(d) per direction bin (float64, ``cfg.n_bins``), capped at ``cfg.max_range_m``.

    ``angles_rad``/``ranges_m`` are in the lidar frame (range 0 = invalid beam);
    ``mount`` is the lidar's pose in the base frame.
    """
    pts = scan_points_base(angles_rad, ranges_m, mount)
    return clearance_from_points(pts, footprint, carried_box, cfg)


def clearance_from_points(
    points_base: np.ndarray, footprint: Box2D, carried_box: Box2D | None, cfg: ClearanceConfig
) -> np.ndarray:
    """r(d) from obstacle points already in the base frame ((N, 2), any float dtype)."""
    n = cfg.n_bins
    cap = np.float32(cfg.max_range_m)
    out = np.full(n, cap, dtype=np.float32)
    pts = np.asarray(points_base, dtype=np.float32)
    if pts.shape[0] == 0:
        return out.astype(np.float64)
    px = pts[:, 0]
    py = pts[:, 1]

    raw = [_box_array(footprint)]
    if carried_box is not None:
        raw.append(_box_array(carried_box))
    own = _inside(px, py, raw[0])
    for b in raw[1:]:
        own |= _inside(px, py, b)
    if own.any():
        keep = ~own
        px = px[keep]
        py = py[keep]
        if px.shape[0] == 0:
            return out.astype(np.float64)

    margin = cfg.footprint_margin_m
    starts: list[np.ndarray] = []
    spans: list[np.ndarray] = []
    keys: list[np.ndarray] = []
    faces: list[np.ndarray] = []
    cap2 = cap * cap
    for rb in raw:
        # Minkowski box p - B: the translations t*d that make box B touch point p.
        lo_x = px - np.float32(rb[1] + margin)
        hi_x = px - np.float32(rb[0] - margin)
        lo_y = py - np.float32(rb[3] + margin)
        hi_y = py - np.float32(rb[2] - margin)
        # Signed distance to the face nearest the origin on each axis (0: the slab holds the origin).
        xn = np.where(lo_x > 0.0, lo_x, np.minimum(hi_x, 0.0))
        yn = np.where(lo_y > 0.0, lo_y, np.minimum(hi_y, 0.0))
        dist2 = xn * xn + yn * yn
        band = dist2 == 0.0
        if band.any():
            # Margin band: distance 0 over the open half-plane of directions towards the point.
            bx = px[band]
            by = py[band]
            nx = bx - np.clip(bx, np.float32(rb[0]), np.float32(rb[1]))
            ny = by - np.clip(by, np.float32(rb[2]), np.float32(rb[3]))
            on_face = (nx == 0.0) & (ny == 0.0)
            if on_face.any():
                # Exactly on the outline: the outward normal of the face it lies on.
                ux = (bx - np.float32(0.5 * (rb[0] + rb[1]))) / np.float32(0.5 * (rb[1] - rb[0]))
                uy = (by - np.float32(0.5 * (rb[2] + rb[3]))) / np.float32(0.5 * (rb[3] - rb[2]))
                x_dom = np.abs(ux) >= np.abs(uy)
                nx = np.where(on_face, np.where(x_dom, np.sign(ux), 0.0), nx).astype(np.float32)
                ny = np.where(on_face, np.where(x_dom, 0.0, np.sign(uy)), ny).astype(np.float32)
            eps = np.float32(1e-4)
            starts.append(np.arctan2(ny, nx) - np.float32(0.5 * math.pi) + eps)
            spans.append(np.full(bx.shape[0], math.pi - 2 * 1e-4, dtype=np.float32))
            keys.append(np.zeros(bx.shape[0], dtype=np.float32))
            faces.append(np.zeros(bx.shape[0], dtype=np.intp))
        # Entry faces facing the origin: an x-face (x = xn) and/or a y-face (y = yn).
        sel = (xn != 0.0) & (np.abs(xn) < cap) & (dist2 < cap2)
        if sel.any():
            _face_intervals(xn[sel], lo_y[sel], xn[sel], hi_y[sel], np.abs(xn[sel]), 0, starts, spans, keys, faces)
        sel = (yn != 0.0) & (np.abs(yn) < cap) & (dist2 < cap2)
        if sel.any():
            _face_intervals(lo_x[sel], yn[sel], hi_x[sel], yn[sel], np.abs(yn[sel]), 1, starts, spans, keys, faces)
    if keys:
        _paint(out, np.concatenate(starts), np.concatenate(spans), np.concatenate(keys), np.concatenate(faces), n)
    np.maximum(out, 0.0, out=out)
    return out.astype(np.float64)


def _face_intervals(
    ax: np.ndarray,
    ay: np.ndarray,
    bx: np.ndarray,
    by: np.ndarray,
    key: np.ndarray,
    face: int,
    starts: list[np.ndarray],
    spans: list[np.ndarray],
    keys: list[np.ndarray],
    faces: list[np.ndarray],
) -> None:
    """Angular interval (counter-clockwise start, span < pi) of each face segment A-B seen from the origin."""
    cross = ax * by - ay * bx
    first_a = cross >= 0.0
    sx = np.where(first_a, ax, bx)
    sy = np.where(first_a, ay, by)
    starts.append(np.arctan2(sy, sx))
    spans.append(np.arctan2(np.abs(cross), ax * bx + ay * by))
    keys.append(key)
    faces.append(np.full(key.shape[0], face, dtype=np.intp))


def _paint(out: np.ndarray, start: np.ndarray, span: np.ndarray, key: np.ndarray, face: np.ndarray, n: int) -> None:
    """out[b] = min(out[b], key * |1/cos| or |1/sin| of bin b) over every interval that covers bin b.

    Offline range-min: each interval of length L is covered by the two blocks of
    size 2^floor(log2 L) at its ends (a sparse table), so it costs two
    ``minimum.at`` entries whatever its length; pushing the levels down then
    gives the per-bin minimum. Indices are offset by n so that windows that wrap
    past +-pi need no modulo; the three copies are folded at the end.
    """
    scale = np.float32(n / _TWO_PI)
    base = np.float32(math.pi)
    i_lo = np.ceil((start + base) * scale - np.float32(0.5)).astype(np.intp)
    i_hi = np.floor((start + span + base) * scale - np.float32(0.5)).astype(np.intp)
    length = i_hi - i_lo + 1
    ok = length > 0
    if not ok.all():
        i_lo, i_hi, length, key, face = i_lo[ok], i_hi[ok], length[ok], key[ok], face[ok]
        if length.shape[0] == 0:
            return
    i_lo += n
    i_hi += n
    level = np.frexp(length.astype(np.float64))[1].astype(np.intp) - 1  # floor(log2(length))
    levels = int(level.max()) + 1
    width = 3 * n
    table = np.full((2, levels, width), np.inf, dtype=np.float32)
    row = (face * levels + level) * width
    flat = table.reshape(-1)
    np.minimum.at(flat, row + i_lo, key)
    np.minimum.at(flat, row + (i_hi - (np.left_shift(1, level)) + 1), key)
    for k in range(levels - 1, 0, -1):
        h = 1 << (k - 1)
        upper = table[:, k, :]
        lower = table[:, k - 1, :]
        np.minimum(lower, upper, out=lower)
        np.minimum(lower[:, h:], upper[:, :-h], out=lower[:, h:])
    per_bin = table[:, 0, :n].copy()
    np.minimum(per_bin, table[:, 0, n : 2 * n], out=per_bin)
    np.minimum(per_bin, table[:, 0, 2 * n :], out=per_bin)
    abs_inv_c, abs_inv_s = _bin_trig(n)
    np.minimum(out, per_bin[0] * abs_inv_c, out=out)
    np.minimum(out, per_bin[1] * abs_inv_s, out=out)
