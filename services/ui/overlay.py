"""Per-pixel reachability overlay for camera images: pure, vectorised maths.

A depth pixel (u, v) with depth z back-projects through the pinhole model
(OpenCV convention: x right, y down, z forward; pixel centres at integer
coordinates) to the camera-frame point ``((u - cx) z / fx, (v - cy) z / fy, z)``.
``T_base_camera`` carries it into the robot base frame, ``inv(T_base_armbase)``
into each arm's base frame, where the manipulability field m̂ is defined. The
pixel is coloured by the best arm's m̂ and blended over the colour image.

Cheap enough for >= 10 Hz on a 2-core host because it samples the image on a
``stride`` grid (a 320x240 image at stride 4 is 4800 field queries per arm), the
ray directions of that grid are cached per intrinsics, every step is a numpy
array operation, and the low-resolution colour map is blown up by block repeat.

Everything here is a function of its arguments (the ray cache is a pure
memoisation), so the dashboard, tests and benchmarks call the same code.
"""

from __future__ import annotations

import functools
import io
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from PIL import Image

from tripilot.shared.messages import CameraFrame

#: A batched field: points (N, 3) in one arm's base frame -> m̂ (N,).
FieldFn = Callable[[np.ndarray], np.ndarray]
#: Where an arm reaches: points (N, 3) in its base frame -> bool (N,) (the field artifact's reached-voxel mask).
ReachFn = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of one image (pixels)."""

    width: int
    height: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float

    @staticmethod
    def of(frame: CameraFrame) -> Intrinsics:
        return Intrinsics(frame.width, frame.height, frame.fx_px, frame.fy_px, frame.cx_px, frame.cy_px)

    def matrix(self) -> np.ndarray:
        return np.array([[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class ArmField:
    """One arm for the overlay: where its base is, how to ask its field, and where it reaches.

    ``reach`` decides what is reachable at all (the field artifact's reached-voxel
    mask, :meth:`~tripilot.shared.feedback.field.ManipulabilityField.reachable`),
    whatever a smooth approximation of m̂ says outside it; ``reach_lo_m`` and
    ``reach_hi_m`` are the box around that reach (arm base frame), for grids.
    """

    name: str
    T_base_armbase: np.ndarray
    field: FieldFn
    reach: ReachFn
    reach_lo_m: np.ndarray
    reach_hi_m: np.ndarray


@dataclass(frozen=True)
class ReachColours:
    """The colour ramp of m̂: red below ``m_min`` (guidance active), through yellow, to green."""

    m_min: float = 0.175
    m_good: float = 0.5
    low: tuple[int, int, int] = (220, 40, 40)
    mid: tuple[int, int, int] = (245, 200, 40)
    high: tuple[int, int, int] = (40, 200, 90)


# --------------------------------------------------------------------------- decoding


def decode_color(frame: CameraFrame) -> np.ndarray:
    """JPEG colour frame -> (H, W, 3) uint8 RGB."""
    with Image.open(io.BytesIO(frame.data)) as img:
        rgb = np.asarray(img.convert("RGB"))
    if rgb.shape[:2] != (frame.height, frame.width):
        raise ValueError(
            f"{frame.camera} colour JPEG is {rgb.shape[1]}x{rgb.shape[0]}, header says {frame.width}x{frame.height}"
        )
    return rgb


def decode_depth_mm(frame: CameraFrame) -> np.ndarray:
    """zlib uint16 millimetre depth frame -> (H, W) uint16; 0 means no depth."""
    raw = zlib.decompress(frame.data, bufsize=frame.width * frame.height * 2)
    if len(raw) != frame.width * frame.height * 2:
        raise ValueError(f"{frame.camera} depth has {len(raw)} bytes, expected {frame.width * frame.height * 2}")
    return np.frombuffer(raw, dtype="<u2").reshape(frame.height, frame.width)


def encode_depth_mm(depth_mm: np.ndarray) -> bytes:
    """The inverse of :func:`decode_depth_mm` (for publishers and tests)."""
    return zlib.compress(np.ascontiguousarray(depth_mm, dtype="<u2").tobytes(), 1)


def encode_color(rgb: np.ndarray, quality: int = 80) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(rgb, dtype=np.uint8)).save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


# --------------------------------------------------------------------------- geometry


def sample_grid(width: int, height: int, stride: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel columns and rows sampled every ``stride`` pixels: the centre pixel of each block."""
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    us = np.arange(stride // 2, width, stride, dtype=np.int64)
    vs = np.arange(stride // 2, height, stride, dtype=np.int64)
    return us, vs


@functools.lru_cache(maxsize=32)
def _rays_cached(intr: Intrinsics, stride: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    us, vs = sample_grid(intr.width, intr.height, stride)
    rx = ((us.astype(np.float64) - intr.cx_px) / intr.fx_px)[None, :]
    ry = ((vs.astype(np.float64) - intr.cy_px) / intr.fy_px)[:, None]
    rays = np.empty((vs.size, us.size, 3))
    rays[..., 0] = rx
    rays[..., 1] = ry
    rays[..., 2] = 1.0
    rays.setflags(write=False)
    us.setflags(write=False)
    vs.setflags(write=False)
    return rays, us, vs


def pixel_rays(intr: Intrinsics, stride: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rays (h, w, 3) with z = 1, sampled columns, sampled rows), cached per intrinsics and stride."""
    return _rays_cached(intr, stride)


def backproject(depth_m: np.ndarray, intr: Intrinsics, stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points of the sampled pixels and which of them have depth.

    ``depth_m`` is the full-resolution (H, W) depth in metres (0 = none).
    Returns points (h, w, 3) and valid (h, w), with h, w the sampled grid.
    """
    if depth_m.shape != (intr.height, intr.width):
        raise ValueError(f"depth is {depth_m.shape}, intrinsics are for {(intr.height, intr.width)}")
    rays, us, vs = pixel_rays(intr, stride)
    z = depth_m[np.ix_(vs, us)].astype(np.float64)
    valid = np.isfinite(z) & (z > 0.0)
    z = np.where(valid, z, 0.0)
    return rays * z[..., None], valid


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 rigid transform to points of shape (..., 3)."""
    R = T[:3, :3]
    t = T[:3, 3]
    out: np.ndarray = points @ R.T + t
    return out


def invert_transform(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform (no general matrix inverse)."""
    R = T[:3, :3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def project(points_cam: np.ndarray, intr: Intrinsics) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pinhole projection of camera-frame points (N, 3) -> (u, v) floats and z."""
    z = points_cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = intr.fx_px * points_cam[:, 0] / z + intr.cx_px
        v = intr.fy_px * points_cam[:, 1] / z + intr.cy_px
    return u, v, z


def align_depth_to(
    depth_m: np.ndarray,
    depth_intr: Intrinsics,
    T_base_depth: np.ndarray,
    color_intr: Intrinsics,
    T_base_color: np.ndarray,
    stride: int,
) -> np.ndarray:
    """Depth (metres) on the colour image's sampled grid, for a depth camera that is not the colour camera.

    Depth pixels are back-projected, moved into the colour camera and splatted
    onto its stride grid, keeping the nearest surface per cell (a z-buffer).
    Cells no depth pixel lands in stay 0 (no overlay there).
    """
    pts_d, valid = backproject(depth_m, depth_intr, 1)
    pts = pts_d[valid]
    T_color_depth = invert_transform(T_base_color) @ T_base_depth
    pc = transform_points(T_color_depth, pts)
    u, v, z = project(pc, color_intr)
    us, vs = sample_grid(color_intr.width, color_intr.height, stride)
    ok = (z > 0) & (u >= -0.5) & (v >= -0.5) & (u < color_intr.width - 0.5) & (v < color_intr.height - 0.5)
    col = np.minimum(np.round(u[ok]).astype(np.int64) // stride, us.size - 1)
    row = np.minimum(np.round(v[ok]).astype(np.int64) // stride, vs.size - 1)
    zbuf = np.full(vs.size * us.size, np.inf)
    np.minimum.at(zbuf, row * us.size + col, z[ok])
    zbuf[~np.isfinite(zbuf)] = 0.0
    return zbuf.reshape(vs.size, us.size)


def same_view(a: Intrinsics, Ta: np.ndarray, b: Intrinsics, Tb: np.ndarray, tol_px: float = 0.5) -> bool:
    """Whether two streams see through the same pixels (depth already aligned to colour)."""
    return (
        a.width == b.width
        and a.height == b.height
        and abs(a.fx_px - b.fx_px) <= tol_px
        and abs(a.fy_px - b.fy_px) <= tol_px
        and abs(a.cx_px - b.cx_px) <= tol_px
        and abs(a.cy_px - b.cy_px) <= tol_px
        and bool(np.allclose(Ta, Tb, atol=1e-4))
    )


# --------------------------------------------------------------------------- field and colour


class FieldGrid:
    """A field sampled once on a regular grid, evaluated by trilinear interpolation (a cache of m̂).

    m̂ is static in the arm's base frame, so the dashboard asks the network once
    per grid point at start-up and then answers every pixel and hand query by
    interpolation: no matrix products (and no BLAS threads) per frame. The grid
    spans the box ``lo_m``..``hi_m`` (the arm's reach); outside it the value is 0.
    With the grid step at the field's own voxel size the interpolation error stays
    well below the field's.
    """

    def __init__(self, field: FieldFn, lo_m: np.ndarray, hi_m: np.ndarray, step_m: float, chunk: int = 65536) -> None:
        lo = np.asarray(lo_m, dtype=np.float64).reshape(3)
        hi = np.asarray(hi_m, dtype=np.float64).reshape(3)
        if step_m <= 0 or not np.all(hi > lo):
            raise ValueError("FieldGrid needs a positive step and a box with hi > lo on every axis")
        shape = tuple(int(v) for v in np.ceil((hi - lo) / step_m))
        self.step_m = float(step_m)
        self.shape = tuple(v + 2 for v in shape)  # one step of margin past hi
        self.n = int(np.prod(self.shape))
        self.origin_m = lo
        axes = [lo[i] + np.arange(self.shape[i]) * step_m for i in range(3)]
        pts = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        vals = np.empty(pts.shape[0])
        for k in range(0, pts.shape[0], chunk):
            vals[k : k + chunk] = np.asarray(field(pts[k : k + chunk]), dtype=np.float64).reshape(-1)
        self.values = np.clip(vals, 0.0, None).reshape(self.shape)
        self.values.setflags(write=False)

    def __call__(self, points: np.ndarray) -> np.ndarray:
        p = (np.asarray(points, dtype=np.float64).reshape(-1, 3) - self.origin_m) / self.step_m
        i0 = np.floor(p).astype(np.int64)
        inside = np.all((i0 >= 0) & (i0 < np.asarray(self.shape) - 1), axis=1)
        out = np.zeros(p.shape[0])
        if not inside.any():
            return out
        i0 = i0[inside]
        f = p[inside] - i0
        v = self.values
        x, y, z = i0[:, 0], i0[:, 1], i0[:, 2]
        fx, fy, fz = f[:, 0], f[:, 1], f[:, 2]
        c00 = v[x, y, z] * (1 - fx) + v[x + 1, y, z] * fx
        c10 = v[x, y + 1, z] * (1 - fx) + v[x + 1, y + 1, z] * fx
        c01 = v[x, y, z + 1] * (1 - fx) + v[x + 1, y, z + 1] * fx
        c11 = v[x, y + 1, z + 1] * (1 - fx) + v[x + 1, y + 1, z + 1] * fx
        out[inside] = (c00 * (1 - fy) + c10 * fy) * (1 - fz) + (c01 * (1 - fy) + c11 * fy) * fz
        return out


def reachability(points_base: np.ndarray, arms: Sequence[ArmField]) -> tuple[np.ndarray, np.ndarray]:
    """Best m̂ over the arms at base-frame points (N, 3), and which arm gave it (-1: none reaches).

    Points outside an arm's ``reach`` (its reached-voxel mask) get no value from that arm.
    """
    n = points_base.shape[0]
    best = np.zeros(n)
    which = np.full(n, -1, dtype=np.int64)
    for i, arm in enumerate(arms):
        local = transform_points(invert_transform(arm.T_base_armbase), points_base)
        inside = np.asarray(arm.reach(local), dtype=bool).reshape(-1)
        if not inside.any():
            continue
        vals = np.zeros(n)
        vals[inside] = np.clip(np.asarray(arm.field(local[inside]), dtype=np.float64).reshape(-1), 0.0, None)
        better = inside & ((which < 0) | (vals > best))
        best[better] = vals[better]
        which[better] = i
    return best, which


def colour_m_hat(values: np.ndarray, colours: ReachColours = ReachColours()) -> np.ndarray:
    """m̂ -> RGB uint8 (..., 3): red at 0, yellow at m_min, green from m_good up."""
    v = np.asarray(values, dtype=np.float64)
    xs = np.array([0.0, colours.m_min, max(colours.m_good, colours.m_min + 1e-6)])
    stops = np.array([colours.low, colours.mid, colours.high], dtype=np.float64)
    out = np.empty((*v.shape, 3))
    for c in range(3):
        out[..., c] = np.interp(v, xs, stops[:, c])
    return np.round(out).astype(np.uint8)


def blend(
    rgb: np.ndarray, overlay_lowres: np.ndarray, mask_lowres: np.ndarray, alpha: float, stride: int
) -> np.ndarray:
    """Blend a stride-grid overlay (h, w, 3) where ``mask_lowres`` over a full image (H, W, 3).

    Integer arithmetic (alpha in 1/256 steps): a 320x240 frame blends in about a millisecond.
    """
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must be in [0, 1], got {alpha}")
    H, W = rgb.shape[:2]
    a = round(alpha * 256)
    over = _blow_up(overlay_lowres, stride, H, W)
    mask = _blow_up(mask_lowres, stride, H, W)
    mixed = (rgb.astype(np.uint16) * (256 - a) + over.astype(np.uint16) * a + 128) >> 8
    out: np.ndarray = np.where(mask[..., None], mixed.astype(np.uint8), rgb)
    return out


def _blow_up(lowres: np.ndarray, stride: int, H: int, W: int) -> np.ndarray:
    """Repeat each grid cell over its stride x stride block; extend the last block to the image edge."""
    big = np.repeat(np.repeat(lowres, stride, axis=0), stride, axis=1)[:H, :W]
    if big.shape[:2] != (H, W):  # image not a multiple of the stride
        pad = [(0, H - big.shape[0]), (0, W - big.shape[1])] + [(0, 0)] * (big.ndim - 2)
        big = np.pad(big, pad, mode="edge")
    return big


@dataclass(frozen=True)
class OverlayResult:
    """A blended image and what went into it (for the panel's caption and tests)."""

    image: np.ndarray
    m_hat: np.ndarray
    arm: np.ndarray
    valid: np.ndarray
    points_base: np.ndarray


def reach_overlay(
    rgb: np.ndarray,
    color_intr: Intrinsics,
    T_base_color: np.ndarray,
    depth_m: np.ndarray,
    depth_intr: Intrinsics,
    T_base_depth: np.ndarray,
    arms: Sequence[ArmField],
    *,
    alpha: float = 0.45,
    stride: int = 4,
    colours: ReachColours = ReachColours(),
) -> OverlayResult:
    """The whole overlay for one camera: back-project, evaluate m̂ per arm, colour, blend.

    Pixels without depth, or out of every arm's reach, keep their colour.
    """
    if same_view(color_intr, T_base_color, depth_intr, T_base_depth):
        pts_cam, valid = backproject(depth_m, color_intr, stride)
    else:
        z = align_depth_to(depth_m, depth_intr, T_base_depth, color_intr, T_base_color, stride)
        rays, _, _ = pixel_rays(color_intr, stride)
        valid = z > 0
        pts_cam = rays * z[..., None]
    pts_base = transform_points(T_base_color, pts_cam)
    h, w = valid.shape
    m_hat = np.zeros((h, w))
    arm = np.full((h, w), -1, dtype=np.int64)
    if valid.any():
        vals, which = reachability(pts_base[valid], arms)
        m_hat[valid] = vals
        arm[valid] = which
    mask = arm >= 0
    image = blend(rgb, colour_m_hat(m_hat, colours), mask, alpha, stride) if mask.any() else rgb
    return OverlayResult(image=image, m_hat=m_hat, arm=arm, valid=valid, points_base=pts_base)


def workspace_grid(arm: ArmField, step_m: float) -> np.ndarray:
    """Grid points (N, 3) an arm reaches, in its base frame, every ``step_m`` (for the 3D overlay)."""
    # On multiples of the step (as the slice view's layers are), within the reach's box.
    axes = [
        step_m * np.arange(np.ceil(arm.reach_lo_m[i] / step_m), np.floor(arm.reach_hi_m[i] / step_m) + 1)
        for i in range(3)
    ]
    g = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    out: np.ndarray = g[np.asarray(arm.reach(g), dtype=bool)]
    return out
