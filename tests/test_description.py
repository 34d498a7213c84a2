"""The robot description: kinematics against the PiPER DH table, limits, inertias, scenes, cameras."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from tripilot.shared import description as desc
from tripilot.shared.errors import ConfigError

# --------------------------------------------------------------------------- an independent DH model

# hardware-protocols.md §1.15: modified DH, dh_is_offset = 1, mm and degrees.
_DH = (  # a_{i-1} mm, alpha_{i-1} rad, d_i mm, theta offset deg
    (0.0, 0.0, 123.0, 0.0),
    (0.0, -math.pi / 2, 0.0, -172.22),
    (285.03, 0.0, 0.0, -102.78),
    (-21.98, math.pi / 2, 250.75, 0.0),
    (0.0, -math.pi / 2, 0.0, 0.0),
    (0.0, math.pi / 2, 91.0, 0.0),
)


def dh_flange(q: np.ndarray) -> np.ndarray:
    """T = RotX(alpha) TransX(a) RotZ(theta + offset) TransZ(d) per link; returns the J6 flange (m)."""
    T = np.eye(4)
    for (a_mm, alpha, d_mm, off_deg), qi in zip(_DH, q, strict=True):
        ca, sa = math.cos(alpha), math.sin(alpha)
        th = qi + math.radians(off_deg)
        ct, st = math.cos(th), math.sin(th)
        link = np.array(
            [
                [ct, -st, 0.0, a_mm],
                [st * ca, ct * ca, -sa, -sa * d_mm],
                [st * sa, ct * sa, ca, ca * d_mm],
                [0.0, 0.0, 0.0, 1.0],
            ]
        )
        T = T @ link
    T[:3, 3] *= 1e-3
    return T


def random_arm_q(rng: np.random.Generator, n: int) -> np.ndarray:
    return rng.uniform(desc.PIPER.q_min_rad, desc.PIPER.q_max_rad, size=(n, 6))


@pytest.fixture(scope="module")
def arm() -> tuple[mujoco.MjModel, mujoco.MjData]:
    m = mujoco.MjModel.from_xml_string(desc.arm_mjcf())
    return m, mujoco.MjData(m)


@pytest.fixture(scope="module")
def robot() -> tuple[mujoco.MjModel, mujoco.MjData]:
    m = mujoco.MjModel.from_xml_string(desc.robot_mjcf("empty"))
    return m, mujoco.MjData(m)


# --------------------------------------------------------------------------- names


def test_names_follow_the_documented_order() -> None:
    assert desc.arm_joint_names("left") == tuple(f"left_joint{i}" for i in range(1, 7))
    assert desc.arm_joint_names("left") + desc.arm_joint_names("right") == desc.ARM_JOINT_NAMES
    assert desc.GRIPPER_NAMES == ("left_gripper", "right_gripper")
    assert desc.BASE_JOINT_NAMES == ("base_x", "base_y", "base_yaw")
    with pytest.raises(ConfigError, match="left, right"):
        desc.arm_joint_names("middle")


# --------------------------------------------------------------------------- kinematics


def _site_pose(m: mujoco.MjModel, d: mujoco.MjData, name: str) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = d.site(name).xmat.reshape(3, 3)
    T[:3, 3] = d.site(name).xpos
    return T


def test_flange_at_zero_matches_the_sdk_fk(arm: tuple[mujoco.MjModel, mujoco.MjData]) -> None:
    m, d = arm
    d.qpos[:] = 0.0
    mujoco.mj_kinematics(m, d)
    T = _site_pose(m, d, "flange")
    # piper_fk.CalFK at q = 0 with dh_is_offset = 1: [56.128, 0, 213.266 mm, rpy (0, 85 deg, 0)].
    assert np.linalg.norm(T[:3, 3] * 1000 - [56.128, 0.0, 213.266]) < 0.5
    np.testing.assert_allclose(T[:3, :3], desc.rpy_matrix((0.0, math.radians(85.0), 0.0)), atol=2e-3)


def test_flange_matches_the_dh_table_everywhere(arm: tuple[mujoco.MjModel, mujoco.MjData]) -> None:
    m, d = arm
    rng = np.random.default_rng(7)
    worst_mm, worst_rot = 0.0, 0.0
    for q in random_arm_q(rng, 300):
        d.qpos[:6] = q
        mujoco.mj_kinematics(m, d)
        T = _site_pose(m, d, "flange")
        T_dh = dh_flange(q)
        worst_mm = max(worst_mm, float(np.linalg.norm(T[:3, 3] - T_dh[:3, 3])) * 1000)
        worst_rot = max(worst_rot, float(np.abs(T[:3, :3] - T_dh[:3, :3]).max()))
        # The plain-numpy FK of the description agrees with MuJoCo too.
        np.testing.assert_allclose(desc.arm_link_poses(q)["link6"], T, atol=1e-9)
    assert worst_mm < 0.5
    assert worst_rot < 2e-3


def test_tcp_sits_on_the_flange_axis(arm: tuple[mujoco.MjModel, mujoco.MjData]) -> None:
    m, d = arm
    d.qpos[:6] = desc.PIPER.q_ready_rad
    mujoco.mj_kinematics(m, d)
    flange, tcp = _site_pose(m, d, "flange"), _site_pose(m, d, "tcp")
    np.testing.assert_allclose(tcp[:3, 3], flange[:3, 3] + flange[:3, :3] @ desc.PIPER.tcp_offset_m, atol=1e-9)
    np.testing.assert_allclose(desc.arm_link_poses(desc.PIPER.q_ready_rad)["tcp"], tcp, atol=1e-9)


# --------------------------------------------------------------------------- limits and actuators


def test_joint_limits_and_actuators_in_the_mjcf_match_the_spec(robot: tuple[mujoco.MjModel, mujoco.MjData]) -> None:
    m, _ = robot
    p = desc.PIPER
    for side in desc.SIDES:
        for i, name in enumerate(desc.arm_joint_names(side)):
            j = m.joint(name)
            assert j.type[0] == mujoco.mjtJoint.mjJNT_HINGE
            np.testing.assert_allclose(j.range, [p.q_min_rad[i], p.q_max_rad[i]])
            assert m.jnt_limited[j.id]
            assert j.armature[0] == pytest.approx(p.armature_kgm2[i])
            a = m.actuator(name)
            assert m.actuator_trnid[a.id, 0] == j.id
            np.testing.assert_allclose(a.forcerange, [-p.tau_max_nm[i], p.tau_max_nm[i]])
        for finger in ("finger1", "finger2"):
            f = m.joint(f"{side}_{finger}")
            assert f.type[0] == mujoco.mjtJoint.mjJNT_SLIDE
            np.testing.assert_allclose(f.range, [0.0, p.finger_max_m])
        g = m.actuator(f"{side}_gripper")
        assert m.actuator_trnid[g.id, 0] == m.joint(f"{side}_finger1").id
        np.testing.assert_allclose(g.ctrlrange, [0.0, p.gripper_max_m / 2])
    assert p.gripper_max_m == pytest.approx(0.07)
    np.testing.assert_allclose(np.degrees(p.dq_max_radps), [180, 195, 180, 225, 225, 225])
    np.testing.assert_allclose(p.tau_max_nm, [32, 32, 32, 8, 8, 8])
    for name, kind in zip(desc.BASE_JOINT_NAMES, ("SLIDE", "SLIDE", "HINGE"), strict=True):
        assert m.joint(name).type[0] == getattr(mujoco.mjtJoint, f"mjJNT_{kind}")
        assert m.actuator(name).trnid[0] == m.joint(name).id


def test_spec_arrays_are_read_only() -> None:
    with pytest.raises(ValueError):
        desc.PIPER.q_max_rad[0] = 10.0


# --------------------------------------------------------------------------- inertia


def test_implausible_urdf_inertias_are_replaced_and_all_used_ones_pass() -> None:
    replaced = {link.name for link in desc.PIPER.links if link.inertia_source == "estimate"}
    assert replaced == {"link2", "link3", "link5", "link6", "finger1", "finger2"}
    for link in desc.PIPER.links:
        assert desc.inertia_problems(link.mass_kg, link.inertia, link.primitive) == [], link.name
    # The check itself catches an inertia taken about a joint: a 1 kg, 0.3 m rod about its end.
    rod = desc.InertiaPrimitive("cylinder", (0.02, 0.3), axis="x")
    about_end = np.diag([2e-4, 1 * 0.3**2 / 3, 1 * 0.3**2 / 3])
    assert desc.inertia_problems(1.0, about_end, rod)
    assert desc.inertia_problems(1.0, np.diag([1e-3, 1e-3, 3e-3]), rod)  # triangle inequality


def test_mujoco_uses_the_described_masses_and_inertias(arm: tuple[mujoco.MjModel, mujoco.MjData]) -> None:
    m, _ = arm
    for link in desc.PIPER.links:
        b = m.body(link.name)
        assert b.mass[0] == pytest.approx(link.mass_kg)
        np.testing.assert_allclose(np.sort(b.inertia), np.sort(np.linalg.eigvalsh(link.inertia)), rtol=1e-6)
        np.testing.assert_allclose(b.ipos, link.com_m, atol=1e-9)
    assert desc.PIPER.total_mass_kg == pytest.approx(4.66, abs=0.05)


# --------------------------------------------------------------------------- robot layout


def test_arms_are_upright_left_and_right() -> None:
    left, right = desc.T_base_armbase("left"), desc.T_base_armbase("right")
    np.testing.assert_allclose(left[:3, :3], np.eye(3))
    np.testing.assert_allclose(right[:3, :3], np.eye(3))
    assert left[1, 3] > 0 > right[1, 3]
    assert left[2, 3] == right[2, 3] and 0.7 < left[2, 3] < 0.9


def test_the_arms_reach_a_table_in_front() -> None:
    from tripilot.shared.dynamics import ArmModel

    arm_model = ArmModel()
    down = np.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]])  # gripper z pointing down
    for side in desc.SIDES:
        T = desc.T_base_armbase(side)
        for x_base in (0.40, 0.55, 0.70):
            # Grasp point 3 cm above a 0.75 m table top, in front of this arm.
            target_base = np.array([x_base, T[1, 3], 0.78])
            target = target_base - T[:3, 3]
            q, ok = arm_model.ik(target, down, desc.PIPER.q_ready_rad, iters=300, restarts=8)
            assert ok, (side, x_base, q)


def test_robot_geoms_are_hidden_from_the_lidar_group(robot: tuple[mujoco.MjModel, mujoco.MjData]) -> None:
    m, d = robot
    robot_bodies = {m.body(n).id for n in ("base", "mast")} | {
        b for b in range(m.nbody) if m.body(b).name.startswith(("left_", "right_"))
    }
    for g in range(m.ngeom):
        group = m.geom_group[g]
        assert group == (desc.ROBOT_GROUP if m.geom_bodyid[g] in robot_bodies else desc.ENV_GROUP), m.geom(g).name
    # From the lidar site, in the empty scene, no horizontal beam hits anything.
    mujoco.mj_forward(m, d)
    n = 360
    ang = np.linspace(-math.pi, math.pi, n, endpoint=False)
    vec = np.stack([np.cos(ang), np.sin(ang), np.zeros(n)], axis=1).ravel()
    geomid = np.zeros(n, dtype=np.int32)
    dist = np.zeros(n)
    groups = np.zeros(6, dtype=np.uint8)
    groups[desc.ENV_GROUP] = 1
    mujoco.mj_multiRay(m, d, d.site("lidar").xpos, vec, groups, 1, -1, geomid, dist, None, n, 20.0)
    assert (geomid == -1).all()


def test_offscreen_buffer_fits_the_requested_cameras() -> None:
    m = mujoco.MjModel.from_xml_string(desc.robot_mjcf("empty"))
    assert m.vis.global_.offwidth >= 640 and m.vis.global_.offheight >= 480
    assert m.vis.quality.shadowsize == 0 and m.vis.quality.offsamples == 0
    big = mujoco.MjModel.from_xml_string(desc.robot_mjcf("empty", camera_width=1280, camera_height=720))
    assert big.vis.global_.offwidth >= 1280 and big.vis.global_.offheight >= 720


# --------------------------------------------------------------------------- cameras


def test_camera_poses_follow_the_opencv_convention(robot: tuple[mujoco.MjModel, mujoco.MjData]) -> None:
    m, d = robot
    rng = np.random.default_rng(3)
    for trial in range(5):
        q = random_arm_q(rng, 2)
        for side, qs in zip(desc.SIDES, q, strict=True):
            for i, name in enumerate(desc.arm_joint_names(side)):
                d.qpos[m.joint(name).qposadr[0]] = qs[i]
        mujoco.mj_kinematics(m, d)
        mujoco.mj_camlight(m, d)  # camera poses are not part of mj_kinematics
        for cam in desc.CAMERA_NAMES:
            c = m.camera(cam)
            T_mj = desc.T_cv_from_mujoco_camera(d.cam_xpos[c.id], d.cam_xmat[c.id])
            arm_q = None if cam == "head" else q[desc.SIDES.index(cam.split("_")[0])]
            np.testing.assert_allclose(desc.T_base_camera(cam, arm_q), T_mj, atol=1e-9, err_msg=f"{cam} trial {trial}")
            assert m.cam_fovy[c.id] == pytest.approx(desc.ROBOT.camera(cam).fovy_deg)
    head = desc.T_base_camera("head")
    assert head[2, 2] < -0.5 and head[0, 2] > 0.5  # looks forward and down
    assert head[2, 1] < -0.5  # image down is mostly world down
    with pytest.raises(ValueError, match="joint angles"):
        desc.T_base_camera("left_wrist")


def test_wrist_camera_image_is_upright_in_the_ready_pose() -> None:
    T = desc.T_base_camera("left_wrist", desc.PIPER.q_ready_rad)
    assert T[2, 2] < -0.9  # looking down at the table
    assert T[0, 1] < -0.9  # image down points back toward the robot, so forward is image up
    assert abs(T[2, 0]) < 1e-3 and T[1, 0] < -0.99  # image x is level and points to the robot's right


def test_intrinsics_are_square_and_centred() -> None:
    fx, fy, cx, cy = desc.ROBOT.camera("head").intrinsics(320, 240)
    assert fx == fy == pytest.approx(120 / math.tan(math.radians(21.0)))
    assert (cx, cy) == (159.5, 119.5)


# --------------------------------------------------------------------------- scenes


@pytest.mark.parametrize("scene", sorted(desc.SCENES))
def test_every_scene_builds_and_steps_without_nan(scene: str) -> None:
    m = mujoco.MjModel.from_xml_string(desc.robot_mjcf(scene))
    d = mujoco.MjData(m)
    # Hold the arms with a PD law on the MIT actuators so the scene has something to do.
    for name in desc.ARM_JOINT_NAMES:
        a = m.actuator(name).id
        m.actuator_biasprm[a, 1:3] = (-300.0, -10.0)
    mujoco.mj_step(m, d, 500)
    assert np.isfinite(d.qpos).all() and np.isfinite(d.qvel).all()
    assert d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number == 0
    assert scene in m.names.decode()


def test_unknown_scene_and_kind_raise_config_errors_naming_the_valid_ones() -> None:
    with pytest.raises(ConfigError, match="corridor, cube_pick_place, cube_transfer, empty, reflection_wall, room"):
        desc.robot_mjcf("garden")
    with pytest.raises(ConfigError, match="corridor, cube_pick_place, cube_transfer, empty, reflection_wall, room"):
        desc.get_scene("garden")
    with pytest.raises(ConfigError, match="robot, arm"):
        desc.model_file("leg")


def test_model_files_are_cached_and_loadable() -> None:
    path = desc.model_file("robot", "corridor")
    assert path == desc.model_file("robot", "corridor")
    assert mujoco.MjModel.from_xml_path(str(path)).ngeom > 0
    assert mujoco.MjModel.from_xml_path(str(desc.model_file("arm"))).nu == 7


def test_corridor_faces_are_where_the_landmarks_say(robot: tuple[mujoco.MjModel, mujoco.MjData]) -> None:
    del robot
    m = mujoco.MjModel.from_xml_string(desc.robot_mjcf("corridor"))
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    c = desc.CORRIDOR
    groups = np.zeros(6, dtype=np.uint8)
    groups[desc.ENV_GROUP] = 1
    gid = np.zeros(1, dtype=np.int32)

    def ray(p: tuple[float, float, float], v: tuple[float, float, float]) -> float:
        return float(mujoco.mj_ray(m, d, np.array(p), np.array(v), groups, 1, -1, gid))

    assert ray((0.0, 0.0, 0.4), (1.0, 0.0, 0.0)) == pytest.approx(c["end_wall_x_m"], abs=1e-6)
    assert ray((0.0, 0.6, 0.4), (1.0, 0.0, 0.0)) == pytest.approx(c["box_left_face_x_m"], abs=1e-6)
    assert ray((0.0, 0.4, 0.4), (1.0, 0.0, 0.0)) == pytest.approx(c["passage_face_x_m"], abs=1e-6)
    assert ray((2.7, 0.0, 0.4), (0.0, 1.0, 0.0)) == pytest.approx(c["passage_half_gap_m"], abs=1e-6)
    assert ray((0.0, 0.0, 0.4), (0.0, -1.0, 0.0)) == pytest.approx(c["side_wall_y_m"], abs=1e-6)
