"""The camera reachability overlay's maths: back-projection, frames, alignment, colouring, blending."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest

from tripilot.services.ui import overlay as ov
from tripilot.shared import messages as m

INTR = ov.Intrinsics(width=320, height=240, fx_px=200.0, fy_px=210.0, cx_px=159.5, cy_px=119.5)


DOWN = np.array([0.0, 0.0, -1.0])


def look_at(eye: np.ndarray, target: np.ndarray, down_hint: np.ndarray = DOWN) -> np.ndarray:
    """OpenCV camera pose (x right, y down, z forward) at ``eye`` looking at ``target``."""
    z = target - eye
    z = z / np.linalg.norm(z)
    y = down_hint - z * (down_hint @ z)
    y = y / np.linalg.norm(y)
    x = np.cross(y, z)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, y, z])
    T[:3, 3] = eye
    return T


def floor_depth(intr: ov.Intrinsics, T_base_cam: np.ndarray) -> np.ndarray:
    """Analytic depth image (metres along the optical axis) of the plane z = 0 seen from T_base_cam."""
    us = np.arange(intr.width)
    vs = np.arange(intr.height)
    rx = (us - intr.cx_px) / intr.fx_px
    ry = (vs - intr.cy_px) / intr.fy_px
    rays = np.stack(np.broadcast_arrays(rx[None, :], ry[:, None], np.ones((intr.height, intr.width))), -1)
    d_base = rays @ T_base_cam[:3, :3].T  # ray direction (per unit camera z) in the base frame
    z0 = T_base_cam[2, 3]
    with np.errstate(divide="ignore"):
        t = -z0 / d_base[..., 2]  # camera depth at which the ray hits z = 0
    return np.where((t > 0) & np.isfinite(t), t, 0.0)


def test_backproject_pixel_formula_and_round_trip() -> None:
    depth = np.full((240, 320), 2.0)
    depth[0, 0] = 0.0  # no depth
    pts, valid = ov.backproject(depth, INTR, stride=1)
    assert pts.shape == (240, 320, 3)
    assert not valid[0, 0] and valid[10, 10]
    u, v = 300, 20
    assert pts[v, u] == pytest.approx([(u - 159.5) * 2.0 / 200.0, (v - 119.5) * 2.0 / 210.0, 2.0])
    # Projecting the points again lands on the pixels they came from.
    pu, pv, pz = ov.project(pts[valid], INTR)
    vv, uu = np.nonzero(valid)
    assert np.allclose(pu, uu) and np.allclose(pv, vv) and np.allclose(pz, 2.0)


def test_stride_samples_block_centres() -> None:
    us, vs = ov.sample_grid(320, 240, 4)
    assert us[0] == 2 and us[-1] == 318 and us.size == 80
    assert vs[0] == 2 and vs.size == 60
    depth = np.arange(240 * 320, dtype=np.float64).reshape(240, 320) * 1e-4 + 0.5
    pts, _ = ov.backproject(depth, INTR, stride=4)
    assert pts.shape == (60, 80, 3)
    assert pts[3, 5, 2] == pytest.approx(depth[3 * 4 + 2, 5 * 4 + 2])


def test_extrinsics_put_a_floor_seen_by_a_tilted_camera_at_z_zero() -> None:
    """A head camera 1.2 m up, looking forward and down: every back-projected floor pixel is on z = 0."""
    T = look_at(np.array([0.1, 0.0, 1.2]), np.array([1.0, 0.3, 0.0]))
    depth = floor_depth(INTR, T)
    pts_cam, valid = ov.backproject(depth, INTR, stride=2)
    assert valid.mean() > 0.5
    pts = ov.transform_points(T, pts_cam[valid])
    assert np.abs(pts[:, 2]).max() < 1e-9
    # The principal ray hits the floor where the camera looks.
    centre = ov.transform_points(T, ov.backproject(depth, INTR)[0][120, 160][None])[0]
    assert centre[:2] == pytest.approx([1.0, 0.3], abs=0.02)


def test_known_point_back_projects_to_itself_through_extrinsics() -> None:
    T = look_at(np.array([0.0, 0.0, 1.0]), np.array([2.0, 0.0, 1.0]))  # level, looking along base +x
    P = np.array([1.5, -0.25, 0.8])
    pc = ov.transform_points(ov.invert_transform(T), P[None])[0]
    # OpenCV convention: base -y (the robot's right) is image right (+x), base -z is image down (+y).
    assert pc[0] > 0 and pc[1] > 0 and pc[2] == pytest.approx(1.5)
    u, v, z = ov.project(pc[None], INTR)
    depth = np.full((240, 320), float(z[0]))  # a fronto-parallel wall through P
    pts, _ = ov.backproject(depth, INTR)
    ui, vi = round(float(u[0])), round(float(v[0]))
    back = ov.transform_points(T, pts[vi, ui][None])[0]
    # Only the rounding to a pixel is lost: under half a pixel at 1.5 m.
    assert np.linalg.norm(back - P) < 0.5 * 1.5 / 200.0 * math.sqrt(2) + 1e-9


def test_invert_transform() -> None:
    T = look_at(np.array([0.3, -0.2, 0.9]), np.array([1.0, 1.0, 0.0]))
    assert ov.invert_transform(T) @ T == pytest.approx(np.eye(4))


def _head_frame(stream: str, encoding: str, data: bytes, w: int = 320, h: int = 240, f: float = 0.0) -> m.CameraFrame:
    """A head-camera frame with the given payload; intrinsics fx 200, fy 210, centred, unless ``f`` is given."""
    return m.CameraFrame(
        header=m.Header(schema=1, source="t", seq=1, t_mono_ns=0, t_wall_ns=0),
        camera="head",
        stream=stream,  # type: ignore[arg-type]
        encoding=encoding,  # type: ignore[arg-type]
        width=w,
        height=h,
        fx_px=f or 200.0,
        fy_px=f or 210.0,
        cx_px=f or 159.5,
        cy_px=f or 119.5,
        T_base_camera=m.f64(np.eye(4)),
        data=data,
    )


def test_depth_and_colour_codecs() -> None:
    depth = (np.arange(240 * 320) % 5000).astype(np.uint16).reshape(240, 320)
    frame = _head_frame("depth", "zlib-u16-mm", ov.encode_depth_mm(depth))
    assert np.array_equal(ov.decode_depth_mm(frame), depth)
    rgb = np.zeros((240, 320, 3), np.uint8)
    rgb[:, :160] = (200, 30, 30)
    cf = _head_frame("color", "jpeg", ov.encode_color(rgb, 90))
    out = ov.decode_color(cf)
    assert out.shape == (240, 320, 3)
    assert np.abs(out[100, 50].astype(int) - (200, 30, 30)).max() < 12
    bad = _head_frame("color", "jpeg", cf.data, w=640, h=480, f=1.0)
    with pytest.raises(ValueError, match="header says"):
        ov.decode_color(bad)


def test_align_depth_from_a_second_camera_matches_geometry() -> None:
    """A depth camera 5 cm beside the colour camera, with other intrinsics: aligned depth is the colour view's."""
    T_color = look_at(np.array([0.1, 0.0, 1.2]), np.array([1.0, 0.3, 0.0]))
    T_depth = T_color.copy()
    T_depth[:3, 3] += T_color[:3, :3] @ np.array([0.05, 0.0, 0.0])
    d_intr = ov.Intrinsics(width=424, height=240, fx_px=215.0, fy_px=215.0, cx_px=211.5, cy_px=119.5)
    depth_d = floor_depth(d_intr, T_depth)
    aligned = ov.align_depth_to(depth_d, d_intr, T_depth, INTR, T_color, stride=4)
    truth = floor_depth(INTR, T_color)
    us, vs = ov.sample_grid(320, 240, 4)
    ref = truth[np.ix_(vs, us)]
    both = (aligned > 0) & (ref > 0)
    assert both.mean() > 0.5
    # Splatting lands within a 4 px cell: compare with a tolerance of the depth change across a cell.
    rel = np.abs(aligned[both] - ref[both]) / ref[both]
    assert np.median(rel) < 0.01 and np.percentile(rel, 95) < 0.05


def sphere_field(peak_m: float) -> ov.FieldFn:
    """m̂ = 1 at ``peak_m`` from the arm base, falling linearly to 0 at the base and at twice the distance."""

    def fn(p: np.ndarray) -> np.ndarray:
        r = np.linalg.norm(p, axis=1)
        return np.clip(1.0 - np.abs(r - peak_m) / peak_m, 0.0, 1.0)

    return fn


def ball_arm(name: str, T: np.ndarray, field: ov.FieldFn, reach_m: float) -> ov.ArmField:
    """An arm that reaches a ball of ``reach_m`` around its base (the tests' stand-in for a voxel mask)."""

    def reach(p: np.ndarray) -> np.ndarray:
        return np.einsum("ij,ij->i", p, p) <= reach_m**2

    return ov.ArmField(name, T, field, reach, np.full(3, -reach_m), np.full(3, reach_m))


def arm_at(name: str, y_m: float, reach_m: float = 0.7) -> ov.ArmField:
    T = np.eye(4)
    T[:3, 3] = (0.0, y_m, 0.8)
    return ball_arm(name, T, sphere_field(0.35), reach_m)


def test_reachability_picks_the_best_arm_and_respects_reach() -> None:
    arms = [arm_at("left", 0.2), arm_at("right", -0.2)]
    pts = np.array(
        [
            [0.35, 0.2, 0.8],  # at the left arm's peak
            [0.35, -0.2, 0.8],  # at the right arm's peak
            [0.0, 0.0, 0.8],  # between the bases: both see 0.2 m -> equal value
            [3.0, 0.0, 0.8],  # out of reach of both
        ]
    )
    val, which = ov.reachability(pts, arms)
    assert val[0] == pytest.approx(1.0) and which[0] == 0
    assert val[1] == pytest.approx(1.0) and which[1] == 1
    assert which[2] in (0, 1) and val[2] == pytest.approx(1.0 - 0.15 / 0.35)
    assert which[3] == -1 and val[3] == 0.0


def test_colour_ramp() -> None:
    c = ov.ReachColours(m_min=0.2, m_good=0.5)
    out = ov.colour_m_hat(np.array([0.0, 0.2, 0.5, 0.9]), c)
    assert tuple(out[0]) == c.low and tuple(out[1]) == c.mid and tuple(out[2]) == c.high and tuple(out[3]) == c.high
    half = ov.colour_m_hat(np.array([0.1]), c)[0]
    assert tuple(half) == tuple(round((a + b) / 2) for a, b in zip(c.low, c.mid, strict=True))


def test_blend() -> None:
    rgb = np.full((10, 12, 3), 100, np.uint8)
    over = np.zeros((3, 3, 3), np.uint8)
    over[..., 0] = 255
    mask = np.zeros((3, 3), bool)
    mask[0, 0] = True
    out = ov.blend(rgb, over, mask, 0.5, stride=4)
    assert tuple(out[0, 0]) == (178, 50, 50) and tuple(out[3, 3]) == (178, 50, 50)
    assert tuple(out[4, 4]) == (100, 100, 100)  # outside the mask: untouched
    assert np.array_equal(ov.blend(rgb, over, mask, 0.0, 4), rgb)
    assert tuple(ov.blend(rgb, over, mask, 1.0, 4)[1, 1]) == (255, 0, 0)
    with pytest.raises(ValueError):
        ov.blend(rgb, over, mask, 1.5, 4)


def test_reach_overlay_colours_only_reachable_pixels() -> None:
    """A wall 0.6 m in front of a level camera between two arms: the middle band is in reach, the rest not."""
    T = look_at(np.array([0.0, 0.0, 0.8]), np.array([1.0, 0.0, 0.8]))
    depth = np.full((240, 320), 0.6)
    depth[:, :10] = 0.0  # a strip without depth
    rgb = np.full((240, 320, 3), 128, np.uint8)
    arms = [arm_at("left", 0.2, reach_m=0.7), arm_at("right", -0.2, reach_m=0.7)]
    res = ov.reach_overlay(rgb, INTR, T, depth, INTR, T, arms, alpha=0.5, stride=4)
    assert res.image.shape == rgb.shape
    # Image centre: the wall point (0.6, 0, 0.8) is 0.63 m from each base: in reach, value 1 - 0.28/0.35.
    c = res.m_hat[30, 40]
    assert res.arm[30, 40] in (0, 1) and c == pytest.approx(1 - (math.hypot(0.6, 0.2) - 0.35) / 0.35, abs=0.03)
    assert not np.array_equal(res.image[120, 160], rgb[120, 160])
    # Top-left corner: about 0.6 * (159.5/200) = 0.48 m to the side and 0.34 m up: beyond 0.7 m of both arms.
    assert res.arm[0, 5] == -1 and np.array_equal(res.image[0, 20], rgb[0, 20])
    # No depth: no overlay.
    assert not res.valid[:, :2].any() and np.array_equal(res.image[120, 3], rgb[120, 3])


def test_workspace_grid() -> None:
    g = ov.workspace_grid(ball_arm("a", np.eye(4), sphere_field(0.3), 0.5), 0.1)
    assert np.linalg.norm(g, axis=1).max() <= 0.5 + 1e-9
    assert len(g) == pytest.approx(4 / 3 * math.pi * 0.5**3 / 0.1**3, rel=0.15)
    assert np.allclose(g / 0.1, np.rint(g / 0.1))  # on multiples of the step, like the slice view's layers


@pytest.fixture(scope="module")
def shipped_arms() -> tuple[ov.ArmField, ...]:
    from tripilot.services.ui.dashboard import reach_arms
    from tripilot.shared.feedback.field import ManipulabilityField

    return reach_arms(ManipulabilityField.load(), 0.025)


def _shipped_voxels() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centres of the shipped artifact's mask voxels (arm base frame), whether each is reached, and m̂ there."""
    from tripilot.shared.feedback.field import ManipulabilityField

    f = ManipulabilityField.load()
    lo, hi = f.reach_bounds_m()
    axes = [np.arange(lo[i] + 0.0125, hi[i], 0.025) for i in range(3)]
    c = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    return c, f.reachable(c), np.asarray(f.value(c)).reshape(-1)


def test_the_overlay_uses_the_artifacts_reach_mask_not_a_sphere(shipped_arms: tuple[ov.ArmField, ...]) -> None:
    """Unreached voxels are never coloured, whatever m̂ says there; reached ones are, however far out."""
    from tripilot.shared import description as desc

    centres, reached, m_hat = _shipped_voxels()
    r = np.linalg.norm(centres, axis=1)
    m_min = ov.ReachColours().m_min
    fooled = ~reached & (r <= 0.75) & (m_hat > m_min)  # a fixed 0.75 m sphere coloured these reachable
    far = reached & (r > 0.75)  # ...and left these uncoloured
    assert fooled.sum() > 100 and far.sum() > 1000, (fooled.sum(), far.sum())
    arm = shipped_arms[0]
    T = np.asarray(desc.T_base_armbase(arm.name), dtype=np.float64)
    for pts, expect in ((centres[fooled], False), (centres[far], True)):
        # Points in the robot base frame, as a camera's depth pixels back-project; only this arm asked.
        val, which = ov.reachability(ov.transform_points(T, pts), [arm])
        if expect:
            assert (which == 0).all() and (val > 0.0).all()
        else:
            assert (which == -1).all() and (val == 0.0).all()
    # The 3D view draws only reached grid points, out to the edge of reach.
    g = ov.workspace_grid(arm, 0.05)
    from tripilot.shared.feedback.field import ManipulabilityField

    assert ManipulabilityField.load().reachable(g).all() and np.linalg.norm(g, axis=1).max() > 0.8


def test_mujoco_rendered_depth_of_a_wall_back_projects_onto_the_wall() -> None:
    """Render a wall 1.5 m in front of a MuJoCo camera, convert the camera to OpenCV, back-project: x = 1.5 m."""
    mujoco = pytest.importorskip("mujoco")
    os.environ.setdefault("MUJOCO_GL", "egl")
    from tripilot.shared.description.transforms import T_cv_from_mujoco_camera, intrinsics_from_fovy

    xml = """
    <mujoco>
      <visual><quality shadowsize="0" offsamples="0"/><global offwidth="320" offheight="240"/>
        <map znear="0.01" zfar="20"/></visual>
      <worldbody>
        <geom name="wall" type="box" pos="2.0 0 1" size="0.5 3 2" rgba="0.8 0.8 0.8 1"/>
        <camera name="cam" pos="0 0.1 1.0" xyaxes="0 -1 0 0.2 0 1" fovy="58"/>
      </worldbody>
    </mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    try:
        renderer = mujoco.Renderer(model, 240, 320)
    except Exception as exc:  # no EGL on this host
        pytest.skip(f"MuJoCo cannot render here: {exc}")
    try:
        renderer.enable_depth_rendering()
        renderer.update_scene(data, camera="cam")
        depth = renderer.render().astype(np.float64)
    finally:
        renderer.close()
    fx, fy, cx, cy = intrinsics_from_fovy(58.0, 320, 240)
    intr = ov.Intrinsics(320, 240, fx, fy, cx, cy)
    cam = model.camera("cam").id
    T = T_cv_from_mujoco_camera(data.cam_xpos[cam], data.cam_xmat[cam])
    # Through the depth codec, as it travels (uint16 millimetres).
    mm = np.round(depth * 1000.0).astype(np.uint16)
    pts, valid = ov.backproject(mm.astype(np.float64) * 1e-3, intr, stride=4)
    world = ov.transform_points(T, pts[valid])
    assert valid.all()
    # The wall's face is at x = 1.5 m; the camera is tilted, so depth varies but the face does not.
    assert np.abs(world[:, 0] - 1.5).max() < 0.003
    # The centre pixel sees along the camera's forward axis.
    fwd = T[:3, 2]
    centre = ov.transform_points(T, ov.backproject(mm * 1e-3, intr)[0][120, 160][None])[0]
    assert centre[0] == pytest.approx(1.5, abs=0.003)
    assert np.cross(centre - T[:3, 3], fwd) == pytest.approx(np.zeros(3), abs=0.01)


def test_field_grid_interpolates_and_is_zero_outside() -> None:
    calls: list[int] = []

    def linear(p: np.ndarray) -> np.ndarray:
        calls.append(len(p))
        return 0.5 + 0.3 * p[:, 0] - 0.2 * p[:, 1] + 0.1 * p[:, 2]

    grid = ov.FieldGrid(linear, np.full(3, -0.5), np.full(3, 0.5), 0.05)
    n_calls = len(calls)
    rng = np.random.default_rng(1)
    pts = rng.uniform(-0.45, 0.45, (500, 3))
    # Trilinear interpolation reproduces a linear field exactly, without asking the field again.
    assert grid(pts) == pytest.approx(linear(pts), abs=1e-9)
    assert len(calls) == n_calls + 1  # only the reference call above
    assert np.all(grid(np.array([[0.9, 0.0, 0.0], [0.0, -0.6, 0.0]])) == 0.0)
    # A curved field: error of the order of the curvature times step^2.
    bowl = sphere_field(0.3)
    g2 = ov.FieldGrid(bowl, np.full(3, -0.7), np.full(3, 0.7), 0.025)
    p2 = rng.uniform(-0.5, 0.5, (2000, 3))
    assert np.abs(g2(p2) - bowl(p2)).max() < 0.05
    assert np.median(np.abs(g2(p2) - bowl(p2))) < 0.005


def test_table_top_in_the_mujoco_room_back_projects_to_its_height() -> None:
    """The real scene, the real path: the MuJoCo robot in room renders its head camera; the frames go through the
    robot's wire encoding; the overlay's back-projection puts known table-top points back on the 0.75 m top."""
    pytest.importorskip("mujoco")
    os.environ.setdefault("MUJOCO_GL", "egl")
    import time

    from tripilot.services.robot.mujoco_backend import MujocoBackend, MujocoBackendConfig
    from tripilot.services.robot.service import encode_image
    from tripilot.shared import description as desc

    W, H = 160, 120
    cfg = MujocoBackendConfig(
        scene="room", cameras_enabled=True, camera_names=("head",), camera_width=W, camera_height=H
    )
    b = MujocoBackend(cfg)
    try:
        b.connect()
    except Exception as exc:  # no EGL on this host
        pytest.skip(f"MuJoCo cannot render here: {exc}")
    try:
        got: dict[str, object] = {}
        deadline = time.monotonic() + 20.0
        while len(got) < 2 and time.monotonic() < deadline:
            b.step_n(34)
            time.sleep(0.01)
            for img in b.poll_images():
                got[img.stream] = img
        assert len(got) == 2, f"no head colour+depth pair from the renderer, got {sorted(got)}"
    finally:
        b.close()
    stamp = m.Header(schema=1, source="robot@h:1", seq=1, t_mono_ns=0, t_wall_ns=0)
    color = encode_image(stamp, got["color"], 90)
    depth = encode_image(stamp, got["depth"], 90)
    intr = ov.Intrinsics.of(depth)
    T = np.asarray(depth.T_base_camera)
    np.testing.assert_allclose(T, desc.T_base_camera("head"), atol=1e-6)  # base at the room's start pose
    r = desc.ROOM
    top = r["table_top_z_m"]
    # Known points of the table top, away from its edges and from the cube, can and block on it.
    xs = np.linspace(r["table_x_min_m"] + 0.05, r["table_x_max_m"] - 0.05, 12)
    ys = np.linspace(-r["table_y_half_m"] + 0.05, r["table_y_half_m"] - 0.05, 16)
    P = np.array([(x, y, top) for x in xs for y in ys])
    T_cam_base = ov.invert_transform(T)
    u, v, z = ov.project(ov.transform_points(T_cam_base, P), intr)
    ui, vi = np.round(u).astype(int), np.round(v).astype(int)
    inside = (z > 0) & (ui >= 0) & (vi >= 0) & (ui < W) & (vi < H)
    # Leave out what the objects hide: the pixel box of each (cube, can, block: at most 5 cm across and 10 cm
    # tall), two pixels wider, covers the object and the table behind it.
    corners = np.array([(dx, dy, dz) for dx in (-0.05, 0.05) for dy in (-0.05, 0.05) for dz in (0.0, 0.10)])
    for name in ("cube", "can", "block"):
        c = np.array([r[f"{name}_x_m"], r[f"{name}_y_m"], top]) + corners
        cu, cv, _ = ov.project(ov.transform_points(T_cam_base, c), intr)
        hidden = (u >= cu.min() - 2) & (u <= cu.max() + 2) & (v >= cv.min() - 2) & (v <= cv.max() + 2)
        inside &= ~hidden
    assert inside.sum() >= 40, "the head camera should see most of the table"
    depth_m = ov.decode_depth_mm(depth).astype(np.float64) * 1e-3
    pts_cam, valid = ov.backproject(depth_m, intr, stride=1)
    assert valid[vi[inside], ui[inside]].all()  # the top has depth everywhere it is seen
    back = ov.transform_points(T, pts_cam[vi[inside], ui[inside]])
    # On the top: at its height within the millimetre depth quantisation and the sub-pixel rounding ...
    assert np.abs(back[:, 2] - top).max() < 0.01
    # ... and where the point was, within what rounding to a pixel moves it at that range (under 1.5 cm).
    assert np.linalg.norm(back[:, :2] - P[inside, :2], axis=1).max() < 0.015
    # The overlay itself (the dashboard's path, colour and depth from the same camera) sees the same surface.
    res = ov.reach_overlay(
        ov.decode_color(color),
        ov.Intrinsics.of(color),
        np.asarray(color.T_base_camera),
        depth_m,
        intr,
        T,
        [ball_arm("any", np.eye(4), lambda p: np.ones(p.shape[0]), 10.0)],
        stride=1,
    )
    assert np.allclose(res.points_base[vi[inside], ui[inside]], back)
