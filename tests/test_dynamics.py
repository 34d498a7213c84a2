"""Pinocchio arm model: agrees with MuJoCo (arm alone and inside the robot) and with the DH table."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pinocchio as pin
import pytest
from test_description import dh_flange, random_arm_q

from tripilot.shared import description as desc
from tripilot.shared.dynamics import ArmModel
from tripilot.shared.errors import ConfigError


@pytest.fixture(scope="module")
def arm_model() -> ArmModel:
    return ArmModel()


def test_joint_names_and_limits(arm_model: ArmModel) -> None:
    assert arm_model.joint_names == desc.ARM_JOINTS
    np.testing.assert_allclose(arm_model.q_min_rad, desc.PIPER.q_min_rad)
    np.testing.assert_allclose(arm_model.q_max_rad, desc.PIPER.q_max_rad)
    with pytest.raises(ConfigError, match="stroke"):
        ArmModel(gripper_m=0.1)


def test_flange_fk_matches_the_dh_table(arm_model: ArmModel) -> None:
    rng = np.random.default_rng(11)
    for q in random_arm_q(rng, 200):
        p, R = arm_model.fk_flange(q)
        T = dh_flange(q)
        assert np.linalg.norm(p - T[:3, 3]) < 0.5e-3
        assert np.abs(R - T[:3, :3]).max() < 2e-3


def test_fk_and_gravity_match_mujoco_for_the_arm_alone() -> None:
    rng = np.random.default_rng(12)
    m = mujoco.MjModel.from_xml_string(desc.arm_mjcf())
    d = mujoco.MjData(m)
    for gripper_m in (0.0, 0.05):
        model = ArmModel(gripper_m=gripper_m)
        for q in random_arm_q(rng, 100):
            d.qpos[:6] = q
            d.qpos[6:8] = gripper_m / 2
            d.qvel[:] = 0.0
            mujoco.mj_forward(m, d)
            p, R = model.fk(q)
            np.testing.assert_allclose(p, d.site("tcp").xpos, atol=1e-9)
            np.testing.assert_allclose(R, d.site("tcp").xmat.reshape(3, 3), atol=1e-9)
            np.testing.assert_allclose(model.gravity(q), d.qfrc_bias[:6], atol=1e-9)


def test_gravity_and_fk_match_mujoco_for_the_arms_inside_the_robot(arm_model: ArmModel) -> None:
    """qfrc_bias at zero velocity on each arm's dofs is that arm's g(q), whatever the base pose."""
    rng = np.random.default_rng(13)
    m = mujoco.MjModel.from_xml_string(desc.robot_mjcf("empty"))
    d = mujoco.MjData(m)
    for _ in range(60):
        x, y, yaw = rng.uniform(-2, 2), rng.uniform(-2, 2), rng.uniform(-math.pi, math.pi)
        d.qpos[:] = 0.0
        d.qpos[m.joint("base_x").qposadr[0]] = x
        d.qpos[m.joint("base_y").qposadr[0]] = y
        d.qpos[m.joint("base_yaw").qposadr[0]] = yaw
        qs = random_arm_q(rng, 2)
        for side, q in zip(desc.SIDES, qs, strict=True):
            for i, name in enumerate(desc.arm_joint_names(side)):
                d.qpos[m.joint(name).qposadr[0]] = q[i]
        d.qvel[:] = 0.0
        mujoco.mj_forward(m, d)
        c, s = math.cos(yaw), math.sin(yaw)
        T_world_base = np.array([[c, -s, 0, x], [s, c, 0, y], [0, 0, 1, 0], [0, 0, 0, 1.0]])
        for side, q in zip(desc.SIDES, qs, strict=True):
            dofs = [m.joint(n).dofadr[0] for n in desc.arm_joint_names(side)]
            np.testing.assert_allclose(d.qfrc_bias[dofs], arm_model.gravity(q), atol=1e-8)
            p, R = arm_model.fk(q)
            T = T_world_base @ desc.T_base_armbase(side)
            np.testing.assert_allclose(d.site(f"{side}_tcp").xpos, T[:3, :3] @ p + T[:3, 3], atol=1e-9)
            np.testing.assert_allclose(d.site(f"{side}_tcp").xmat.reshape(3, 3), T[:3, :3] @ R, atol=1e-9)


def test_gravity_is_physical(arm_model: ArmModel) -> None:
    rng = np.random.default_rng(14)
    qs = random_arm_q(rng, 500)
    g = np.array([arm_model.gravity(q) for q in qs])
    assert np.abs(g[:, 0]).max() < 1e-9  # joint 1 turns about the vertical
    # Stretched horizontally, joint 2 carries the whole arm: ~11-12 N·m (docs/design.md).
    assert 10.0 < np.abs(g[:, 1]).max() < 14.0
    assert np.abs(g).max(axis=0)[3:].max() < 1.5  # the wrist carries only the gripper


def test_jacobian_matches_finite_differences(arm_model: ArmModel) -> None:
    rng = np.random.default_rng(15)
    eps = 1e-6
    for q in random_arm_q(rng, 20):
        J = arm_model.jacobian(q)
        p0, R0 = arm_model.fk(q)
        for k in range(6):
            dq = np.zeros(6)
            dq[k] = eps
            p1, R1 = arm_model.fk(q + dq)
            np.testing.assert_allclose(J[:3, k], (p1 - p0) / eps, atol=1e-5)
            np.testing.assert_allclose(J[3:, k], pin.log3(R1 @ R0.T) / eps, atol=1e-5)


def test_manipulability(arm_model: ArmModel) -> None:
    rng = np.random.default_rng(16)
    for q in random_arm_q(rng, 50):
        J = arm_model.jacobian(q)
        assert arm_model.manipulability(q) == pytest.approx(math.sqrt(max(np.linalg.det(J[:3] @ J[:3].T), 0)))
        assert arm_model.manipulability(q, "full") == pytest.approx(abs(np.linalg.det(J)), abs=1e-12)
    # Wrist singularity: with joint 5 at zero, joints 4 and 6 are aligned.
    # (Not exactly zero: URDF (A) writes pi/2 as 1.5708 and offsets joint 6 by 0.09 mm.)
    singular = np.array([0.3, 1.5, -1.0, 0.2, 0.0, 0.4])
    bent = singular + np.array([0.0, 0.0, 0.0, 0.0, 0.5, 0.0])
    assert arm_model.manipulability(singular, "full") < 1e-3 * arm_model.manipulability(bent, "full")
    assert arm_model.manipulability(singular) > 1e-3  # translation is still fine
    with pytest.raises(ConfigError, match="translational, full"):
        arm_model.manipulability(singular, "rotational")


def test_ik_reaches_reachable_poses_within_limits(arm_model: ArmModel) -> None:
    rng = np.random.default_rng(17)
    solved = 0
    trials = 60
    for q_true in random_arm_q(rng, trials):
        p, R = arm_model.fk(q_true)
        seed = np.clip(q_true + rng.normal(0.0, 0.3, 6), arm_model.q_min_rad, arm_model.q_max_rad)
        q, ok = arm_model.ik(p, R, seed)
        assert (q >= arm_model.q_min_rad - 1e-12).all() and (q <= arm_model.q_max_rad + 1e-12).all()
        if ok:
            solved += 1
            p2, R2 = arm_model.fk(q)
            assert np.linalg.norm(p2 - p) < 1e-4
            assert np.linalg.norm(pin.log3(R @ R2.T)) < 1e-3
    assert solved >= 0.9 * trials
    # Position-only IK.
    q, ok = arm_model.ik(np.array([0.3, 0.1, 0.1]), None, desc.PIPER.q_ready_rad)
    assert ok and np.linalg.norm(arm_model.fk(q)[0] - [0.3, 0.1, 0.1]) < 1e-4


def test_ik_restarts_escape_a_bad_seed(arm_model: ArmModel) -> None:
    """From a wrist-bent-back seed, a gripper-down target off the arm's axis stalls; restarts find it."""
    down = np.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]])
    target = np.array([0.35, -0.14, -0.02])
    bad_seed = np.array([0.0, 1.84, -0.454, 0.0, -0.514, 0.0])
    _, ok = arm_model.ik(target, down, bad_seed, iters=300)
    q, ok_restarts = arm_model.ik(target, down, bad_seed, iters=300, restarts=8)
    assert not ok and ok_restarts
    assert np.linalg.norm(arm_model.fk(q)[0] - target) < 1e-4


def test_ik_reports_an_unreachable_target(arm_model: ArmModel) -> None:
    q, ok = arm_model.ik(np.array([2.0, 0.0, 0.2]), None, desc.PIPER.q_ready_rad)
    assert not ok
    assert (q >= arm_model.q_min_rad).all() and (q <= arm_model.q_max_rad).all()
    # The closest iterate points at the target: the arm is stretched toward +x.
    assert arm_model.fk(q)[0][0] > 0.5
