"""The MuJoCo backend drives and reads like the real robot: tracking, contact torque, base, lidar, cameras."""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest

from tripilot.services.robot.backend import ArmTargets, CameraSource, LidarSource, RobotBackend
from tripilot.services.robot.mujoco_backend import PIPER_MNM_PER_MA, MujocoBackend, MujocoBackendConfig
from tripilot.services.robot.service import FollowerGains, follower_dq
from tripilot.shared import description as desc
from tripilot.shared.config import load
from tripilot.shared.dynamics import ArmModel
from tripilot.shared.errors import ConfigError
from tripilot.shared.messages import Twist2D

WIRE_KP, WIRE_KD = 7.0, 0.8  # tab:app_control, follower


def backend(scene: str = "empty", **kw: object) -> MujocoBackend:
    cfg = MujocoBackendConfig(scene=scene, cameras_enabled=bool(kw.pop("cameras_enabled", False)), **kw)  # type: ignore[arg-type]
    b = MujocoBackend(cfg)
    b.connect()
    return b


def targets(q12: np.ndarray, dq12: np.ndarray | None = None, gripper: tuple[float, float] = (0.0, 0.0)) -> ArmTargets:
    return ArmTargets(
        q_rad=np.asarray(q12, dtype=np.float64),
        dq_radps=np.zeros(12) if dq12 is None else np.asarray(dq12, dtype=np.float64),
        kp=np.full(12, WIRE_KP),
        kd=np.full(12, WIRE_KD),
        tau_ff_nm=np.zeros(12),
        gripper_m=np.asarray(gripper, dtype=np.float64),
    )


def run_s(b: MujocoBackend, seconds: float) -> None:
    b.step_n(round(seconds / b.cfg.physics_dt_s))


@pytest.fixture(scope="module")
def arm_model() -> ArmModel:
    return ArmModel()


def test_implements_the_backend_protocols() -> None:
    b = MujocoBackend(MujocoBackendConfig(cameras_enabled=False))
    assert isinstance(b, RobotBackend) and isinstance(b, LidarSource) and isinstance(b, CameraSource)
    assert b.spec.arm_joint_names == desc.ARM_JOINT_NAMES  # readable before connect
    assert b.spec.gripper_names == desc.GRIPPER_NAMES
    assert b.camera_names == ()


def test_config_is_validated() -> None:
    with pytest.raises(ConfigError, match="6 finite non-negative") as exc:
        MujocoBackend(MujocoBackendConfig(kp_scale=(1.0, 2.0)))
    assert exc.value.field == "kp_scale"  # config loading reports it as mujoco.kp_scale
    with pytest.raises(ConfigError, match="valid scenes") as exc:
        MujocoBackend(MujocoBackendConfig(scene="moon"))
    assert exc.value.field == "scene"
    with pytest.raises(ConfigError, match="unknown camera"):
        MujocoBackend(MujocoBackendConfig(camera_names=("chest",)))
    with pytest.raises(ConfigError, match="physics_dt_s"):
        load(MujocoBackendConfig, overrides={"physics_dt_s": 0.005})


# --------------------------------------------------------------------------- arms


def test_free_space_tracking_error_is_small_under_gravity(arm_model: ArmModel) -> None:
    """With the robot service's default gains the follower tracks within 0.02 rad, at rest and moving (2 rad/s).

    The targets are built as the robot service builds them from a leader's command (``follower_dq`` and the
    ``gains`` section's defaults), so this is the tracking a user gets out of the box.
    """
    gains = FollowerGains()
    assert (gains.kp, gains.kd) == (WIRE_KP, WIRE_KD)  # the paper's wire values
    dq_max = np.tile(desc.PIPER.dq_max_radps, 2)
    b = backend("empty")
    rng = np.random.default_rng(21)
    # Poses: random ones plus the one with the largest gravity load on joint 2 among many samples.
    cand = rng.uniform(desc.PIPER.q_min_rad + 0.1, desc.PIPER.q_max_rad - 0.1, (400, 6))
    heavy = cand[np.argmax([abs(arm_model.gravity(q)[1]) for q in cand])]
    assert abs(arm_model.gravity(heavy)[1]) > 10.0
    poses = [desc.PIPER.q_ready_rad, heavy, *cand[:4]]
    dt = b.cfg.physics_dt_s
    q_now = b.read().arm_q_rad[:6]
    worst = 0.0
    worst_static = 0.0
    for pose in poses:
        # A smooth move as a leader makes it, at least 1 s long and peaking at 2 rad/s on the largest joint
        # (within every joint's speed limit, 3.1-3.9 rad/s), then a hold.
        start = q_now.copy()
        duration = max(1.0, 0.5 * math.pi * float(np.abs(pose - start).max()) / 2.0)
        steps = round(duration / dt)
        for k in range(steps + 300):
            s = min(1.0, (k + 1) / steps)
            blend = 0.5 - 0.5 * math.cos(math.pi * s)
            rate = 0.5 * math.pi * math.sin(math.pi * s) / duration if k < steps else 0.0
            q_des = start + (pose - start) * blend
            dq_des = (pose - start) * rate
            dq_cmd = follower_dq(np.concatenate([dq_des, dq_des]), gains, dq_max, ramping=False)
            b.write_arms(targets(np.concatenate([q_des, q_des]), dq_cmd))
            b.step_n(1)
            if k % 10 == 0 and k > 50:
                err = float(np.abs(b.read().arm_q_rad - np.concatenate([q_des, q_des])).max())
                worst = max(worst, err)
                if k >= steps + 200:
                    worst_static = max(worst_static, err)
        q_now = pose
    sample = b.read()
    assert np.isfinite(sample.arm_tau_nm).all() and sample.faults == ()
    assert worst < 0.02, worst
    assert worst_static < 0.012, worst_static
    b.close()


def test_effort_includes_gravity_and_is_quantised_like_the_piper(arm_model: ArmModel) -> None:
    b = backend("empty")
    q = np.concatenate([desc.PIPER.q_ready_rad, desc.PIPER.q_ready_rad])
    b.write_arms(targets(q))
    run_s(b, 1.0)
    s = b.read()
    k = np.tile(PIPER_MNM_PER_MA, 2) / 1000.0
    np.testing.assert_allclose(s.arm_tau_nm / k, np.rint(s.arm_tau_nm / k), atol=1e-6)
    for side in range(2):
        qs = s.arm_q_rad[6 * side : 6 * side + 6]
        g = arm_model.gravity(qs)
        np.testing.assert_allclose(s.arm_tau_nm[6 * side : 6 * side + 6], g, atol=0.01)
    assert abs(s.arm_tau_nm[1]) > 1.0  # joint 2 holds real weight
    # Joint angles are reported in 0.001 degree steps.
    steps = s.arm_q_rad / math.radians(0.001)
    np.testing.assert_allclose(steps, np.rint(steps), atol=1e-6)
    b.close()


def test_an_emulated_effort_report_scale_still_reads_joint_torque(arm_model: ArmModel) -> None:
    """Firmware <= S-V1.8-2 reports a quarter of J1-J3's torque; the backend converts it back, as the driver does.

    Eq. (1) subtracts Pinocchio gravity in joint N·m from the efforts, so efforts in any other unit would turn
    gravity itself into a reflected "contact" torque.
    """
    scale = (0.25, 0.25, 0.25, 1.0, 1.0, 1.0)
    b = backend("empty", effort_report_scale=scale)
    q = np.concatenate([desc.PIPER.q_ready_rad, desc.PIPER.q_ready_rad])
    b.write_arms(targets(q))
    run_s(b, 1.0)
    s = b.read()
    for side in range(2):
        qs = s.arm_q_rad[6 * side : 6 * side + 6]
        np.testing.assert_allclose(s.arm_tau_nm[6 * side : 6 * side + 6], arm_model.gravity(qs), atol=0.02)
    # What the emulated firmware quantised: 4x coarser steps on J1-J3, in joint units.
    k = np.tile(PIPER_MNM_PER_MA, 2) / 1000.0 / np.tile(scale, 2)
    np.testing.assert_allclose(s.arm_tau_nm / k, np.rint(s.arm_tau_nm / k), atol=1e-6)
    b.close()
    with pytest.raises(ConfigError, match="> 0") as exc:
        MujocoBackend(MujocoBackendConfig(effort_report_scale=(0.0, 1.0, 1.0, 1.0, 1.0, 1.0)))
    assert exc.value.field == "effort_report_scale"


def test_contact_shows_up_in_the_torque_residual(arm_model: ArmModel) -> None:
    """Pressing the left gripper onto the table: tau_fol - g(q_fol) rises far above the free-space residual."""
    b = backend("room")
    ready = np.concatenate([desc.PIPER.q_ready_rad, desc.PIPER.q_ready_rad])
    b.write_arms(targets(ready))
    # Drive 0.5 m toward the table: it ends 0.13 m in front of the chassis, under the grippers.
    b.write_base(Twist2D(vx_mps=0.5))
    run_s(b, 1.0)
    b.write_base(Twist2D())
    run_s(b, 1.0)
    x = b.read().base_pose.x_m
    assert 0.4 < x < 0.65
    # Hover 3 cm over a free spot of the table, between the cube and the block.
    T_arm = desc.T_base_armbase("left")
    top = desc.ROOM["table_top_z_m"]
    down = np.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]])
    spot_world = np.array([1.10, 0.06])
    hover = np.array([spot_world[0] - x, spot_world[1], top + 0.03]) - T_arm[:3, 3]
    q_hover, ok = arm_model.ik(hover, down, desc.PIPER.q_ready_rad, iters=300, restarts=8)
    assert ok
    press = hover - np.array([0.0, 0.0, 0.06])  # 3 cm below the table surface
    q_press, ok = arm_model.ik(press, down, q_hover, iters=300)
    assert ok

    def residual() -> np.ndarray:
        s = b.read()
        return s.arm_tau_nm[:6] - arm_model.gravity(s.arm_q_rad[:6])

    cmd = ready.copy()
    for q_left in (q_hover,):
        for a in np.linspace(0.0, 1.0, 100):
            cmd[:6] = desc.PIPER.q_ready_rad + (q_left - desc.PIPER.q_ready_rad) * a
            b.write_arms(targets(cmd))
            b.step_n(10)
    run_s(b, 0.5)
    free = np.abs(residual())
    assert b.read().contacts == 0
    events_before = b.collision_events
    for a in np.linspace(0.0, 1.0, 50):
        cmd[:6] = q_hover + (q_press - q_hover) * a
        b.write_arms(targets(cmd))
        b.step_n(10)
    run_s(b, 0.5)
    contact = np.abs(residual())
    s = b.read()
    assert s.contacts > 0
    assert b.collision_events == events_before + 1
    assert free.max() < 0.3, free
    assert contact.max() > 3.0, contact
    assert contact.max() > 10 * free.max()
    b.close()


def test_gripper_follows_its_stroke_command() -> None:
    b = backend("empty")
    q = np.concatenate([desc.PIPER.q_ready_rad, desc.PIPER.q_ready_rad])
    b.write_arms(targets(q, gripper=(0.05, 0.02)))
    run_s(b, 0.5)
    s = b.read()
    np.testing.assert_allclose(s.gripper_m, [0.05, 0.02], atol=1e-3)
    assert np.abs(s.gripper_effort_nm).max() < 0.2  # nothing to squeeze
    b.write_arms(targets(q, gripper=(0.2, -1.0)))  # out of range: clamped to the stroke
    run_s(b, 0.5)
    np.testing.assert_allclose(b.read().gripper_m, [0.07, 0.0], atol=1e-3)
    b.close()


# --------------------------------------------------------------------------- base


def test_base_twist_is_in_the_base_frame_after_a_yaw() -> None:
    b = backend("empty")
    b.write_base(Twist2D(wz_radps=1.0))
    run_s(b, math.pi / 2)
    b.write_base(Twist2D())
    run_s(b, 0.5)
    s0 = b.read()
    yaw = s0.base_pose.yaw_rad
    assert abs(yaw - math.pi / 2) < 0.2  # the first-order lag costs a little
    b.write_base(Twist2D(vx_mps=0.5))
    run_s(b, 1.0)
    s1 = b.read()
    assert abs(s1.base_twist.vx_mps - 0.5) < 0.02 and abs(s1.base_twist.vy_mps) < 0.02
    b.write_base(Twist2D(vy_mps=0.5))
    run_s(b, 1.0)
    s2 = b.read()
    b.write_base(Twist2D())
    run_s(b, 0.5)
    # Forward in the base frame was world (-sin yaw, cos yaw) ~ +y; left was world -x.
    d1 = np.array([s1.base_pose.x_m - s0.base_pose.x_m, s1.base_pose.y_m - s0.base_pose.y_m])
    d2 = np.array([s2.base_pose.x_m - s1.base_pose.x_m, s2.base_pose.y_m - s1.base_pose.y_m])
    fwd = np.array([math.cos(yaw), math.sin(yaw)])
    left = np.array([-math.sin(yaw), math.cos(yaw)])
    assert d1 @ fwd > 0.35 and abs(d1 @ left) < 0.03
    assert d2 @ left > 0.35
    # The forward speed decays with the base's lag: about v * (tau + 20 ms servo) = 0.085 m more forward.
    assert 0.04 < d2 @ fwd < 0.12
    assert abs(b.read().base_twist.vx_mps) < 0.01


def test_base_response_is_first_order_and_clamped() -> None:
    b = backend("empty")
    b.write_base(Twist2D(vx_mps=1.0))
    run_s(b, desc.ROBOT.base.response_tau_s)
    v_tau = b.read().base_twist.vx_mps
    assert 0.45 < v_tau < 0.75  # ~63 % after one time constant (plus the servo's own 20 ms)
    b.write_base(Twist2D(vx_mps=5.0))  # beyond the Ranger's 1.5 m/s
    run_s(b, 1.5)
    assert b.read().base_twist.vx_mps == pytest.approx(desc.ROBOT.base.v_max_mps, abs=0.02)


def test_safe_stop_stops_the_base_and_holds_the_arms() -> None:
    b = backend("empty")
    b.write_base(Twist2D(vx_mps=1.0, wz_radps=0.5))
    run_s(b, 1.0)
    moving = b.read()
    assert moving.base_twist.vx_mps > 0.8
    b.safe_stop()
    q_stop = b.read().arm_q_rad
    run_s(b, 0.4)
    s = b.read()
    assert abs(s.base_twist.vx_mps) < 0.01 and abs(s.base_twist.wz_radps) < 0.01
    travelled = math.hypot(s.base_pose.x_m - moving.base_pose.x_m, s.base_pose.y_m - moving.base_pose.y_m)
    assert travelled < 0.15
    assert np.abs(s.arm_q_rad - q_stop).max() < 0.02
    b.close()


def test_step_follows_the_wall_clock_and_skips_ahead_when_far_behind() -> None:
    b = backend("empty", max_catchup_s=0.1)
    b.step(100.0)  # sets the origin
    assert b.sim_time_s == 0.0
    b.step(100.05)
    assert b.sim_time_s == pytest.approx(0.05, abs=1.5e-3)
    b.step(103.0)  # 2.95 s behind: skip ahead instead of catching up
    assert b.sim_lag_events == 1
    assert b.sim_time_s == pytest.approx(0.05, abs=1.5e-3)
    b.step(103.02)
    assert b.sim_time_s == pytest.approx(0.07, abs=1.5e-3)
    assert b.read().t_mono_ns == pytest.approx(103.02e9, abs=2e6)
    b.close()


def test_write_from_another_thread_while_stepping() -> None:
    b = backend("empty")
    ready = np.concatenate([desc.PIPER.q_ready_rad, desc.PIPER.q_ready_rad])
    stop = threading.Event()

    def writer() -> None:
        while not stop.is_set():
            b.write_arms(targets(ready))
            b.write_base(Twist2D(vy_mps=0.2))
            b.read()

    th = threading.Thread(target=writer)
    th.start()
    try:
        for _ in range(100):
            b.step_n(10)
    finally:
        stop.set()
        th.join()
    s = b.read()
    assert np.abs(s.arm_q_rad - ready).max() < 0.02
    assert s.base_twist.vy_mps == pytest.approx(0.2, abs=0.02)
    b.close()


# --------------------------------------------------------------------------- lidar


def _expected_corridor_range(angle: float, lidar_x: float, lidar_y: float) -> float:
    c = desc.CORRIDOR
    dx, dy = math.cos(angle), math.sin(angle)
    best = math.inf
    planes = [
        (c["end_wall_x_m"], "x"),
        (c["back_wall_x_m"], "x"),
        (c["side_wall_y_m"], "y"),
        (-c["side_wall_y_m"], "y"),
    ]
    for value, axis in planes:
        den = dx if axis == "x" else dy
        if abs(den) < 1e-9:
            continue
        t = (value - (lidar_x if axis == "x" else lidar_y)) / den
        if t > 0:
            best = min(best, t)
    return best


def test_lidar_ranges_match_the_corridor() -> None:
    b = backend("corridor", lidar_noise_m=0.0)
    run_s(b, 0.25)
    rev = b.poll_scan()
    assert rev is not None and b.poll_scan() is None
    li = desc.ROBOT.lidar
    assert rev.angles_rad.shape == rev.ranges_m.shape == rev.quality.shape == (li.n_beams,)
    assert rev.quality.dtype == np.uint8
    mount = b.lidar_info.mount
    lx, ly = mount.x_m, mount.y_m
    ang = rev.angles_rad

    def beam(a: float) -> int:
        return int(np.argmin(np.abs(np.angle(np.exp(1j * (ang - a))))))

    c = desc.CORRIDOR
    # Straight ahead through the passage to the end wall; sideways to the walls; behind to the back wall.
    for a in (0.0, math.pi / 2, -math.pi / 2, -math.pi):
        i = beam(a)
        assert rev.ranges_m[i] == pytest.approx(_expected_corridor_range(ang[i], lx, ly), abs=3e-4), a
    # The beam toward the middle of box_left's face.
    a_box = math.atan2(0.5 * (c["box_left_inner_y_m"] + c["side_wall_y_m"]) - ly, c["box_left_face_x_m"] - lx)
    i = beam(a_box)
    assert rev.ranges_m[i] == pytest.approx((c["box_left_face_x_m"] - lx) / math.cos(ang[i]), abs=3e-4)
    # Quantised to 0.25 mm, all valid (the corridor is closed), quality 47.
    q = rev.ranges_m / li.range_resolution_m
    np.testing.assert_allclose(q, np.rint(q), atol=1e-6)
    assert (rev.ranges_m > 0).all() and (rev.quality == li.quality_valid).all()
    b.close()


def test_lidar_noise_rate_and_invalid_beams() -> None:
    b = backend("corridor", lidar_noise_m=0.01, seed=3)
    run_s(b, 1.0)
    assert b.scans_completed == 10
    rev = b.poll_scan()
    assert rev is not None
    lx, ly = b.lidar_info.mount.x_m, b.lidar_info.mount.y_m
    i = np.arange(0, rev.angles_rad.size, 5)
    expected = np.array([_expected_corridor_range(rev.angles_rad[k], lx, ly) for k in i])
    open_lane = np.abs(np.sin(rev.angles_rad[i])) * expected < 0.3  # beams along the centre line only
    err = rev.ranges_m[i][open_lane] - expected[open_lane]
    assert abs(err.mean()) < 0.01 and 0.005 < err.std() < 0.02
    b.close()
    # In the empty scene nothing returns a beam: every range reads 0 with quality 0.
    e = backend("empty")
    run_s(e, 0.15)
    rev = e.poll_scan()
    assert rev is not None and (rev.ranges_m == 0).all() and (rev.quality == 0).all()
    e.close()


def test_lidar_scans_are_stamped_when_they_complete() -> None:
    b = backend("corridor")
    b.step(50.0)
    stamps = []
    for k in range(1, 31):
        b.step(50.0 + 0.01 * k)
        rev = b.poll_scan()
        if rev is not None:
            stamps.append(rev.t_mono_ns)
    assert len(stamps) == 3
    assert np.diff(stamps) == pytest.approx([1e8, 1e8], abs=2e6)
    b.close()


# --------------------------------------------------------------------------- cameras


def _wait_images(b: MujocoBackend, newer_than_ns: int, timeout_s: float = 20.0) -> dict[tuple[str, str], object]:
    got: dict[tuple[str, str], object] = {}
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for img in b.poll_images():
            if img.t_mono_ns >= newer_than_ns:
                got[(img.camera, img.stream)] = img
        if len(got) == 2 * len(b.camera_names):
            return got
        b.step_n(34)
        time.sleep(0.02)
    raise AssertionError(f"only got {sorted(got)} within {timeout_s} s")


def test_camera_frames_and_depth_to_a_wall() -> None:
    b = backend("corridor", cameras_enabled=True)
    try:
        # Drive through the 0.70 m passage so the head camera's optical axis meets the end wall.
        b.write_base(Twist2D(vx_mps=1.2))
        run_s(b, 2.9)
        b.write_base(Twist2D())
        run_s(b, 1.0)
        s = b.read()
        assert 2.85 < s.base_pose.x_m < 4.0
        assert b.collision_events == 0  # the passage fits the base
        mark = time.monotonic_ns()
        images = _wait_images(b, mark)
        W, H = b.cfg.camera_width, b.cfg.camera_height
        for name in desc.CAMERA_NAMES:
            color, depth = images[(name, "color")], images[(name, "depth")]
            assert color.pixels.shape == (H, W, 3) and color.pixels.dtype == np.uint8  # type: ignore[attr-defined]
            assert depth.pixels.shape == (H, W) and depth.pixels.dtype == np.uint16  # type: ignore[attr-defined]
            assert color.pixels.std() > 5  # type: ignore[attr-defined]
            fx, fy, cx, cy = desc.ROBOT.camera(name).intrinsics(W, H)
            assert (color.fx_px, color.fy_px, color.cx_px, color.cy_px) == (fx, fy, cx, cy)  # type: ignore[attr-defined]
        head_c, head_d = images[("head", "color")], images[("head", "depth")]
        np.testing.assert_allclose(head_d.T_base_camera, desc.T_base_camera("head"), atol=1e-6)  # type: ignore[attr-defined]
        # Depth at the pixel next to the image centre, against the end wall's known x.
        u, v = W // 2, H // 2
        T = head_d.T_base_camera  # type: ignore[attr-defined]
        ray = T[:3, :3] @ np.array([(u - cx) / fx, (v - cy) / fy, 1.0])
        p = T[:3, 3]
        x_base = b.read().base_pose.x_m
        wall_x = desc.CORRIDOR["end_wall_x_m"] - x_base
        z_wall = (wall_x - p[0]) / ray[0]
        hit_z = p[2] + z_wall * ray[2]
        assert 0.0 < hit_z < 1.0  # the ray meets the wall, not the floor or over the top
        measured = head_d.pixels[v, u] / 1000.0  # type: ignore[attr-defined]
        assert measured == pytest.approx(z_wall, abs=0.01)
        assert head_c.t_mono_ns == head_d.t_mono_ns  # type: ignore[attr-defined]
    finally:
        b.close()


@pytest.mark.parametrize("scene", ["room", "corridor", "empty"])
def test_the_wrist_cameras_see_a_backdrop_not_black_above_the_walls(scene: str) -> None:
    """Above the 1 m walls there was nothing to draw, so the top of a wrist image rendered solid black."""
    import mujoco

    model = mujoco.MjModel.from_xml_string(desc.robot_mjcf(scene))
    data = mujoco.MjData(model)
    for side in desc.SIDES:
        for j, name in enumerate(desc.ARM_JOINTS):
            data.qpos[model.joint(f"{side}_{name}").qposadr[0]] = desc.PIPER.q_ready_rad[j]
    mujoco.mj_forward(model, data)
    with mujoco.Renderer(model, 120, 160) as r:
        for cam in desc.CAMERA_NAMES:
            r.update_scene(data, camera=cam)
            top = r.render()[:30].astype(np.int64)
            black = float((top.sum(axis=2) < 15).mean())
            assert black < 0.01, f"{scene} {cam}: {black:.0%} of the top quarter is black"
    assert model.ntex >= 1 and model.tex_type[0] == mujoco.mjtTexture.mjTEXTURE_SKYBOX
    assert model.vis.quality.shadowsize == 0  # and the backdrop casts no shadows: rendering stays cheap


def test_cameras_off_means_no_render_thread() -> None:
    b = backend("empty")
    run_s(b, 0.1)
    assert b.poll_images() == [] and b.frames_rendered == 0
    b.close()


# --------------------------------------------------------------------------- robustness


@pytest.mark.parametrize("scene", sorted(desc.SCENES))
def test_random_commands_never_produce_nan(scene: str) -> None:
    b = backend(scene)
    rng = np.random.default_rng(5)
    for _ in range(10):
        q = rng.uniform(np.tile(desc.PIPER.q_min_rad, 2), np.tile(desc.PIPER.q_max_rad, 2))
        b.write_arms(targets(q, gripper=tuple(rng.uniform(0, 0.07, 2))))
        b.write_base(Twist2D(vx_mps=rng.uniform(-0.3, 0.3), vy_mps=rng.uniform(-0.3, 0.3), wz_radps=rng.uniform(-1, 1)))
        b.step_n(100)
        s = b.read()
        for arr in (s.arm_q_rad, s.arm_dq_radps, s.arm_tau_nm, s.gripper_m, s.gripper_effort_nm):
            assert np.isfinite(arr).all()
        assert s.faults == ()
        assert (np.abs(s.arm_tau_nm) <= np.tile(desc.PIPER.tau_max_nm, 2) + 0.01).all()
    b.close()


@pytest.mark.parametrize("vx, vy", [(1000.0, 1000.0), (-3.0, 0.4), (0.0, -7.0), (0.9, 0.9)])
def test_the_simulated_base_limits_planar_speed_like_the_ranger_driver(vx: float, vy: float) -> None:
    """Simulation and hardware agree: both limit the norm of (v_x, v_y), not each axis."""
    from tripilot.shared.hardware.ranger.driver import plan_twist
    from tripilot.shared.hardware.ranger.protocol import MotionMode
    from tripilot.shared.hardware.rig import RangerConfig

    b = backend("empty")
    b.write_base(Twist2D(vx_mps=vx, vy_mps=vy))
    sim_vx, sim_vy, _ = b._base_cmd
    b.close()
    cfg = RangerConfig()
    hw = plan_twist(vx, vy, 0.0, MotionMode.PARALLEL, cfg)
    assert cfg.max_linear_mps == pytest.approx(desc.ROBOT.base.v_max_mps)
    assert math.hypot(sim_vx, sim_vy) == pytest.approx(min(math.hypot(vx, vy), desc.ROBOT.base.v_max_mps))
    assert math.hypot(sim_vx, sim_vy) == pytest.approx(abs(hw.command.linear_mps), abs=1e-6)
    assert math.atan2(sim_vy, sim_vx) == pytest.approx(math.atan2(vy, vx)), "direction kept"
