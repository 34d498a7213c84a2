"""Camera calibration: the simulated rig end to end (render, detect, solve), the solver's guarantees, bad input."""

from __future__ import annotations

import dataclasses
import json
import math

import msgspec
import numpy as np
import pytest

from tripilot.services import calibrate as cal_cli
from tripilot.services.cli import main
from tripilot.services.ui.overlay import Intrinsics as OverlayIntrinsics
from tripilot.services.ui.overlay import backproject, transform_points
from tripilot.shared import description as desc
from tripilot.shared.calibration import file as calfile
from tripilot.shared.calibration import synthetic
from tripilot.shared.calibration.detect import BoardDetector, BoardSpec, Intrinsics
from tripilot.shared.calibration.poses import plan
from tripilot.shared.calibration.se3 import exp6, pose_error
from tripilot.shared.calibration.sim import SimCalibrationRig, TableSpec
from tripilot.shared.calibration.solver import (
    SolverConfig,
    compare_joint_offsets,
    gripper_pose,
    nominal_mount,
    solve,
)
from tripilot.shared.errors import CalibrationError

CAMS = desc.CAMERA_NAMES
BOARD_AT = (0.66, 0.0, 0.75)
#: The true mounts are this far off the design (random directions per camera); the solver is not told.
MOUNT_MM, MOUNT_DEG = 30.0, 3.0


@pytest.fixture(scope="module")
def poses():
    return plan(10, BOARD_AT)


@pytest.fixture(scope="module")
def sim_run(poses):
    """The command's own procedure on the simulated rig with perturbed true mounts."""
    errors = synthetic.random_mount_errors(CAMS, MOUNT_MM, MOUNT_DEG, seed=3)
    rig = cal_cli.SimRig(640, 480, errors)
    try:
        out = cal_cli.calibrate(rig, poses=poses)
        # One more look from the last pose, with depth, for the overlay check.
        caps = rig.sim.capture(depth=True)
        yield rig.sim, out, caps
    finally:
        rig.close()


def test_simulated_rig_recovers_the_true_mounts_within_2_mm_and_0_2_deg(sim_run):
    sim, out, _ = sim_run
    assert not out.problems, out.problems
    for cam in CAMS:
        res = out.solution.cameras[cam]
        was_mm, was_deg = pose_error(nominal_mount(cam), sim.true_mount(cam))
        assert was_mm > 25 and was_deg > 2.5, "the scene's mounts really are off the design"
        err_mm, err_deg = pose_error(res.T_parent_camera, sim.true_mount(cam))
        assert err_mm < 2.0 and err_deg < 0.2, f"{cam}: {err_mm:.2f} mm, {err_deg:.3f} deg"
        # The reported uncertainty is honest: the true error is within a few sigma of it.
        assert err_mm < 4 * res.std_mm + 0.2 and err_deg < 4 * res.std_deg + 0.02, cam
    assert out.collected.seen["head"] >= 8 and all(out.collected.seen[c] >= 6 for c in CAMS)
    assert len(out.solution.residuals) == sum(c.n_used for c in out.solution.cameras.values())


def test_a_table_pixel_back_projects_to_the_table_height_with_the_recovered_extrinsics(sim_run):
    sim, out, caps = sim_run
    table_z = TableSpec().top_z_m
    saved = out.file
    q = sim.q
    for cam, point in (("head", (0.50, 0.25, table_z)), ("left_wrist", None)):
        cap = caps[cam]
        T_true = cap.T_base_camera
        T_cal = saved.T_base_camera(cam, q[desc.ROBOT.camera(cam).side] if cam != "head" else None)
        T_design = (
            nominal_mount(cam)
            if cam == "head"
            else gripper_pose(desc.ROBOT.camera(cam).side, q[desc.ROBOT.camera(cam).side]) @ nominal_mount(cam)
        )
        intr = OverlayIntrinsics(
            cap.intrinsics.width,
            cap.intrinsics.height,
            cap.intrinsics.fx_px,
            cap.intrinsics.fy_px,
            cap.intrinsics.cx_px,
            cap.intrinsics.cy_px,
        )
        pts_cam, valid = backproject(cap.depth_m, intr)
        if point is None:  # a wrist: the table pixel farthest from the board, wherever the camera looks
            world = transform_points(T_true, pts_cam)
            on_table = valid & (np.abs(world[..., 2] - table_z) < 1e-3) & (np.abs(world[..., 1]) > 0.2)
            assert on_table.any(), f"{cam} sees some table off the board"
            v, u = np.argwhere(on_table)[len(np.argwhere(on_table)) // 2]
        else:  # the head: the pixel where a known table point is imaged
            p = transform_points(np.linalg.inv(T_true), np.asarray(point))
            u = round(intr.fx_px * p[0] / p[2] + intr.cx_px)
            v = round(intr.fy_px * p[1] / p[2] + intr.cy_px)
        assert valid[v, u]
        truth = transform_points(T_true, pts_cam[v, u])
        p_cal = transform_points(T_cal, pts_cam[v, u])
        p_design = transform_points(T_design, pts_cam[v, u])
        assert abs(p_cal[2] - table_z) < 0.003, f"{cam}: {p_cal[2]:.4f} m vs table {table_z} m"
        assert np.linalg.norm(p_cal - truth) < 0.005, f"{cam}: the point lands where it is"
        assert np.linalg.norm(p_design - truth) > 0.01, f"{cam}: the design mount alone is a centimetre or more off"


def test_the_saved_file_round_trips_and_is_refused_for_another_robot_description(sim_run, tmp_path):
    _, out, _ = sim_run
    path = calfile.save(out.file, tmp_path / "cal.json")
    back = calfile.load(path)
    np.testing.assert_allclose(back.T_base_camera("head"), out.solution.cameras["head"].T_parent_camera)
    with pytest.raises(CalibrationError, match="robot description"):
        calfile.load(path, expect_description="sha256:0000000000000000")
    doc = json.loads(path.read_text())
    doc["description_id"] = "sha256:feedfacefeedface"
    other = tmp_path / "other.json"
    other.write_text(json.dumps(doc))
    with pytest.raises(CalibrationError, match=r"solved for robot description sha256:feedfacefeedface.*recalibrate"):
        calfile.load(other)
    # The robot service refuses to start with it (a config error naming the field).
    from tripilot.services.robot.service import _load_extrinsics
    from tripilot.shared.errors import ConfigError

    with pytest.raises(ConfigError, match="calibration_file"):
        _load_extrinsics(str(other))
    # A description with a changed link gets a different identity.
    moved = dataclasses.replace(
        desc.ROBOT, arm_mounts=(desc.ArmMount("left", (0.26, 0.2, 0.8)), desc.ROBOT.mount("right"))
    )
    assert desc.description_id(moved) != desc.description_id()


def test_live_extrinsics_put_wrist_cameras_through_fk_at_the_capture_time(sim_run):
    _, out, _ = sim_run
    live = calfile.LiveExtrinsics(out.file)
    qa, qb = desc.PIPER.q_ready_rad, desc.PIPER.q_ready_rad + 0.3
    live.record(1_000_000, np.concatenate([qa, qa]))
    live.record(2_000_000, np.concatenate([qb, qa]))
    reported = np.eye(4)
    T = live.T_base_camera("left_wrist", 1_100_000, reported)
    np.testing.assert_allclose(T, gripper_pose("left", qa) @ out.file.cameras["left_wrist"].matrix())
    T = live.T_base_camera("left_wrist", 1_900_000, reported)
    np.testing.assert_allclose(T, gripper_pose("left", qb) @ out.file.cameras["left_wrist"].matrix())
    np.testing.assert_allclose(live.T_base_camera("head", 0, reported), out.file.cameras["head"].matrix())
    assert live.T_base_camera("elsewhere", 0, reported) is reported


def test_a_clearly_bad_calibration_is_refused_with_the_reason(sim_run):
    _, out, _ = sim_run
    strict = cal_cli.QualityLimits(max_std_mm=1e-4)
    problems = cal_cli.judge(out.solution, strict)
    assert problems and all("uncertainty" in p for p in problems)
    sol = dataclasses.replace(out.solution, cameras=dict(out.solution.cameras))
    head = dataclasses.replace(sol.cameras["head"], T_parent_camera=nominal_mount("head") @ exp6([0.2, 0, 0, 0, 0, 0]))
    sol.cameras["head"] = head
    assert any("from the design" in p for p in cal_cli.judge(sol, cal_cli.QualityLimits()))


# --------------------------------------------------------------------------- bad input


def test_too_few_poses_is_refused(sim_run):
    _, out, _ = sim_run
    obs = [o for o in out.collected.observations if o.pose < 3]
    arm_q = {i: out.collected.arm_q[i] for i in range(3)}
    with pytest.raises(CalibrationError, match=r"too few poses: 3 calibration poses, at least 4"):
        solve(obs, arm_q, CAMS)


def test_degenerate_poses_rotating_about_one_axis_are_refused(poses):
    """Turning only joint 6 spins the gripper about one axis: the mounts cannot be separated from the board."""
    rig = SimCalibrationRig(cameras=("left_wrist",), width=640, height=480)
    det = BoardDetector(BoardSpec())
    obs, arm_q = [], {}
    try:
        for i, dq6 in enumerate((-0.4, -0.2, 0.0, 0.2, 0.4)):
            q = {s: v.copy() for s, v in poses[0].items()}
            q["left"][5] += dq6
            arm_q[i] = rig.move_to(q)
            d = det.detect("left_wrist", rig.capture()["left_wrist"].image, rig.capture()["left_wrist"].intrinsics)
            assert d is not None, "the board stays in view while the wrist spins"
            obs.append(d.observation(i))
    finally:
        rig.close()
    with pytest.raises(CalibrationError, match=r"degenerate poses: .*rotation about one axis"):
        solve(obs, arm_q, ["left_wrist"])


def test_a_board_that_is_not_visible_is_named(poses):
    rig = cal_cli.SimRig(320, 240, None)
    rig.sim.close()
    rig.sim = SimCalibrationRig(width=320, height=240, with_board=False)
    try:
        with pytest.raises(CalibrationError, match=r"board not visible: camera \w+ saw the board in none of the 4"):
            cal_cli.calibrate(rig, poses=poses[:4])
    finally:
        rig.close()


def test_mismatched_intrinsics_are_refused(sim_run):
    _, _, caps = sim_run
    cap = caps["head"]
    det = BoardDetector(BoardSpec())
    half = Intrinsics(320, 240, cap.intrinsics.fx_px / 2, cap.intrinsics.fy_px / 2, 159.5, 119.5)
    with pytest.raises(CalibrationError, match=r"mismatched intrinsics: camera head's image is 640x480.*320x240"):
        det.detect("head", cap.image, half)
    off = dataclasses.replace(cap.intrinsics, cx_px=900.0)
    with pytest.raises(CalibrationError, match="principal point"):
        det.detect("head", cap.image, off)
    assert det.detect("head", cap.image, cap.intrinsics) is not None


def test_the_command_refuses_too_few_poses_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "cal.json"
    code = main(["calibrate", "--poses", "2", "--width", "320", "--height", "240", "--out", str(out)])
    assert code == 1
    assert "too few poses" in capsys.readouterr().err
    assert not out.exists()


# --------------------------------------------------------------------------- the solver on synthetic data


def _synthetic(poses, noise_px=0.2, mount_seed=5, q_offset=None):
    intr = {c: Intrinsics(640, 480, *desc.intrinsics_from_fovy(desc.ROBOT.camera(c).fovy_deg, 640, 480)) for c in CAMS}
    R = desc.rpy_matrix((math.pi, 0.0, math.pi / 2 + 0.2))  # lying face up, turned a little on the table
    w, h = BoardSpec().size_m
    board_T = desc.make_T(R, np.asarray(BOARD_AT) + np.array([0, 0, 0.002]) - R @ [w / 2, h / 2, 0.0])
    errors = synthetic.random_mount_errors(CAMS, 20.0, 2.0, seed=mount_seed)
    true_poses = poses
    if q_offset is not None:
        true_poses = [{s: q[s] + q_offset.get(s, 0.0) for s in q} for q in poses]
    data = synthetic.make(
        true_poses, CAMS, intr, board_T, mount_error=errors, noise_px=noise_px, seed=1, min_coverage=0.3
    )
    if q_offset is not None:  # the encoders read the commanded angle, the arm sits at angle + offset
        data.arm_q = {i: {s: q[s] - q_offset.get(s, 0.0) for s in q} for i, q in data.arm_q.items()}
    return data


def test_an_outlier_view_is_down_weighted_by_the_robust_loss(poses):
    data = _synthetic(poses)
    k = next(i for i, o in enumerate(data.observations) if o.camera == "left_wrist")
    bad = data.observations[k]
    data.observations[k] = dataclasses.replace(bad, T_cam_board=bad.T_cam_board @ exp6([0.03, 0, 0, 0, 0.05, 0]))
    sol = solve(data.observations, data.arm_q, CAMS)
    worst = max(sol.residuals, key=lambda e: e.whitened)
    assert (worst.camera, worst.pose) == (bad.camera, bad.pose) and worst.weight < 0.2
    e_mm, e_deg = pose_error(sol.cameras["left_wrist"].T_parent_camera, data.true_mounts["left_wrist"])
    plain = solve(data.observations, data.arm_q, CAMS, SolverConfig(loss="none"))
    p_mm, _ = pose_error(plain.cameras["left_wrist"].T_parent_camera, data.true_mounts["left_wrist"])
    assert e_mm < 1.0 and e_deg < 0.1 and p_mm > 2 * e_mm


def test_views_with_a_large_reprojection_error_or_little_board_are_rejected_before_solving(poses):
    data = _synthetic(poses)
    data.observations[0] = dataclasses.replace(data.observations[0], reproj_rms_px=4.0)
    data.observations[1] = dataclasses.replace(data.observations[1], coverage=0.1)
    sol = solve(data.observations, data.arm_q, CAMS)
    assert len(sol.rejected) == 2 and "reprojection error 4.00 px" in sol.rejected[0] and "10%" in sol.rejected[1]
    assert len(sol.residuals) == len(data.observations) - 2


def test_joint_zero_offsets_are_estimated_and_reported_only_when_they_help(poses):
    off = np.radians([0.0, 0.6, -0.5, 0.0, 0.4, 0.0])
    data = _synthetic(poses, noise_px=0.1, q_offset={"left": off, "right": np.zeros(6)})
    _, with_off, report = compare_joint_offsets(data.observations, data.arm_q, CAMS)
    assert report.improves, report.line()
    np.testing.assert_allclose(with_off.joint_offsets_rad["left"][[1, 2, 4]], off[[1, 2, 4]], atol=np.radians(0.1))
    clean = _synthetic(poses, noise_px=0.1)
    _, _, report = compare_joint_offsets(clean.observations, clean.arm_q, CAMS)
    assert not report.improves, report.line()


# --------------------------------------------------------------------------- the robot service


def _calibration(shift: dict[str, np.ndarray], description_id: str | None = None) -> calfile.CalibrationFile:
    def cam(name: str) -> calfile.CameraCalibration:
        T = nominal_mount(name) @ shift[name]
        return calfile.CameraCalibration(
            parent="base" if name == "head" else f"{desc.ROBOT.camera(name).side}_gripper_base",
            T_parent_camera=T.tolist(),
            std_mm=0.3,
            std_deg=0.03,
            rms_mm=0.2,
            rms_deg=0.02,
            n_used=10,
        )

    return calfile.CalibrationFile(
        format=calfile.FORMAT,
        version=calfile.VERSION,
        created_utc=calfile.now_utc(),
        source="hardware",
        description_id=description_id or desc.description_id(),
        board={"squares_x": 7},
        cameras={c: cam(c) for c in shift},
        quality=calfile.Quality(rms_mm=0.2, rms_deg=0.02, reduced_chi2=1.0, n_poses=10, n_edges=30, n_rejected=0),
    )


@pytest.mark.slow
def test_the_robot_publishes_calibrated_camera_poses_head_fixed_wrists_through_fk(tmp_path, procs):
    import time
    import uuid

    from tests.conftest import Proc, free_port, wait_for, zenoh_cfg
    from tripilot.shared import keys
    from tripilot.shared import messages as m
    from tripilot.shared.transport import Node

    shift = {c: exp6([0.01, -0.02, 0.015, 0.02, -0.01, 0.03]) for c in ("head", "left_wrist")}
    path = calfile.save(_calibration(shift), tmp_path / "cal.json")
    rid, port = f"r{uuid.uuid4().hex[:8]}", free_port()
    ep = f"tcp/127.0.0.1:{port}"
    procs.append(Proc("router", ["router", "--listen", ep, "--robot-id", rid]))
    sets = ["mujoco.camera_width=160", "mujoco.camera_height=120", "rates.camera_hz=10", f"calibration_file={path}"]
    procs.append(Proc("robot", ["robot", "--connect", ep, "--robot-id", rid, *[a for s in sets for a in ("--set", s)]]))
    node = Node("test", rid, zenoh_cfg(port))
    try:
        head = node.latest(keys.CAMERA, m.CameraFrame, camera="head", stream="color")
        wrist = node.latest(keys.CAMERA, m.CameraFrame, camera="left_wrist", stream="depth")
        right = node.latest(keys.CAMERA, m.CameraFrame, camera="right_wrist", stream="color")
        state = node.latest(keys.ROBOT_STATE, m.RobotState)
        wait_for(lambda: head.get() and wrist.get() and right.get() and state.get(), 90, "camera frames and state")
        cal = calfile.load(path)
        np.testing.assert_allclose(head.get().msg.T_base_camera, cal.T_base_camera("head"), atol=1e-9)

        def still() -> bool:  # the arms settle under their hold gains after start-up
            q0 = np.asarray(state.get().msg.arm_q_rad)
            time.sleep(0.3)
            return bool(np.max(np.abs(np.asarray(state.get().msg.arm_q_rad) - q0)) < 2e-4)

        wait_for(still, 60, "the arms to hold still")
        seq = wrist.get().msg.header.seq
        wait_for(lambda: wrist.get().msg.header.seq > seq + 1, 30, "a wrist frame captured while still")
        q_left = np.asarray(state.get().msg.arm_q_rad)[:6]
        e_mm, e_deg = pose_error(np.asarray(wrist.get().msg.T_base_camera), cal.T_base_camera("left_wrist", q_left))
        assert e_mm < 0.5 and e_deg < 0.05, (e_mm, e_deg)
        assert pose_error(np.asarray(wrist.get().msg.T_base_camera), desc.T_base_camera("left_wrist", q_left))[0] > 10
        assert pose_error(np.asarray(head.get().msg.T_base_camera), desc.T_base_camera("head"))[0] > 10
        # A camera the file does not cover keeps the pose the backend reports (the model's).
        T_right = desc.T_base_camera("right_wrist", np.asarray(state.get().msg.arm_q_rad)[6:])
        np.testing.assert_allclose(right.get().msg.T_base_camera, T_right, atol=1e-4)
    finally:
        node.close()


def test_the_robot_refuses_a_calibration_for_another_description(tmp_path):
    import subprocess
    import sys

    path = calfile.save(_calibration({"head": np.eye(4)}, "sha256:0123456789abcdef"), tmp_path / "cal.json")
    out = subprocess.run(
        [sys.executable, "-m", "tripilot.services.cli", "robot", "--set", f"calibration_file={path}"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 2, out.stderr
    assert "calibration_file: calibration file" in out.stderr and "recalibrate" in out.stderr
    assert "Traceback" not in out.stderr


def test_doctor_reports_a_missing_foreign_or_stale_calibration(tmp_path):
    from tripilot.services.doctor import check_calibration

    every = {c: np.eye(4) for c in CAMS}
    assert check_calibration("").status == "WARN"
    missing = check_calibration(str(tmp_path / "none.json"))
    assert missing.status == "FAIL" and "missing" in missing.detail and "tripilot calibrate" in missing.fix
    foreign = calfile.save(_calibration(every, "sha256:0123456789abcdef"), tmp_path / "foreign.json")
    c = check_calibration(str(foreign))
    assert c.status == "FAIL" and "robot description" in c.detail
    good = calfile.save(_calibration(every), tmp_path / "good.json")
    assert check_calibration(str(good), CAMS).status == "OK"
    stale = msgspec.structs.replace(_calibration(every), created_utc="2020-01-01T00:00:00Z")
    c = check_calibration(str(calfile.save(stale, tmp_path / "stale.json")), CAMS)
    assert c.status == "WARN" and c.detail.startswith("stale:")
    partial = calfile.save(_calibration({"head": np.eye(4)}), tmp_path / "partial.json")
    c = check_calibration(str(partial), CAMS)
    assert c.status == "WARN" and "not calibrated: left_wrist, right_wrist" in c.detail


@pytest.mark.slow
def test_the_rig_path_drives_a_robot_backend_to_a_pose_and_captures_every_camera(poses):
    """The path `--hardware` takes, on the MuJoCo backend: ramped moves through the command filter, settle, capture."""
    from tripilot.services.robot.mujoco_backend import MujocoBackend, MujocoBackendConfig

    backend = MujocoBackend(MujocoBackendConfig(camera_width=160, camera_height=120, camera_rate_hz=10.0))
    rig = cal_cli.BackendRig(backend, manual=False, ramp_radps=0.6, settle_timeout_s=30.0)
    try:
        target = poses[0]
        got = rig.move_to(target)
        for side in ("left", "right"):
            np.testing.assert_allclose(got[side], target[side], atol=0.03)
        views = rig.capture_views(timeout_s=30.0)
        assert sorted(v.camera for v in views) == sorted(CAMS)
        for v in views:
            assert v.image.shape == (120, 160, 3) and (v.intrinsics.width, v.intrinsics.height) == (160, 120)
    finally:
        rig.close()
