"""The robot's hardware backend end to end on simulated buses: SimPiperFirmware x2, SimRanger and SimC1 in
this process, driven through the real drivers exactly as ``tripilot robot --hardware sim-can`` does."""

from __future__ import annotations

import dataclasses
import importlib.util
import math
import threading
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest

from tripilot.services.robot.backend import ArmTargets, CameraSource, LidarSource, RobotBackend
from tripilot.services.robot.hardware_backend import HardwareBackend, build_hardware_backend
from tripilot.shared.description import ARM_JOINT_NAMES, GRIPPER_NAMES
from tripilot.shared.errors import SafetyError
from tripilot.shared.hardware.rig import RigConfig, RobotRigConfig
from tripilot.shared.messages import Twist2D

RIG = RigConfig().robot


class Driver:
    """Stands in for the robot service's control loop: step() at ~250 Hz in a thread."""

    def __init__(self, be: HardwareBackend) -> None:
        self.be = be
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            self.be.step(time.monotonic())
            time.sleep(0.004)

    def close(self) -> None:
        self._stop.set()
        self._t.join()


def _wait(cond: Callable[[], object], timeout_s: float, what: str) -> None:
    t_end = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > t_end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.01)


def _targets(q: np.ndarray, grip: float = 0.03) -> ArmTargets:
    n = len(q)
    return ArmTargets(
        q_rad=q,
        dq_radps=np.zeros(n),
        kp=np.full(n, 7.0),
        kd=np.full(n, 0.8),
        tau_ff_nm=np.zeros(n),
        gripper_m=np.array([grip, grip]),
    )


@pytest.fixture
def backend() -> Iterator[HardwareBackend]:
    be = build_hardware_backend(RIG, simulated=True)
    be.connect()
    drv = Driver(be)
    try:
        yield be
    finally:
        drv.close()
        be.close()


def test_it_is_a_robot_backend_with_lidar_and_cameras(backend: HardwareBackend) -> None:
    assert isinstance(backend, RobotBackend)
    assert isinstance(backend, LidarSource) and isinstance(backend, CameraSource)
    assert backend.name == "sim-can"
    assert backend.spec.arm_joint_names == ARM_JOINT_NAMES and backend.spec.gripper_names == GRIPPER_NAMES
    assert backend.spec.base_w_max_radps <= RIG.base.max_angular_radps
    s = backend.read()
    assert s.arm_q_rad.shape == (12,) and s.gripper_m.shape == (2,) and s.faults == ()
    assert backend.camera_names == ()  # no RealSense in the simulated rig


def test_follower_mit_targets_move_the_simulated_arms(backend: HardwareBackend) -> None:
    assert backend.sim is not None
    q0 = backend.read().arm_q_rad
    q = q0.copy()
    q[1] += 0.3  # left J2
    q[7] += 0.2  # right J2
    q[9] -= 0.25  # right J4
    t_end = time.monotonic() + 2.5
    while time.monotonic() < t_end:
        backend.write_arms(_targets(q, grip=0.04))
        if backend.follower_state("left") == "tracking" and np.abs(backend.read().arm_q_rad - q).max() < 0.03:
            break
        time.sleep(0.01)
    s = backend.read()
    np.testing.assert_allclose(s.arm_q_rad, q, atol=0.03)
    np.testing.assert_allclose(backend.sim.right.snapshot().q_rad[[1, 3]], [0.2, -0.25], atol=0.03)
    _wait(lambda: np.allclose(backend.read().gripper_m, 0.04, atol=0.005), 2.0, "grippers")
    assert backend.sim.left.snapshot().mit_frames > 0


def test_first_target_is_ramped_in(backend: HardwareBackend) -> None:
    q0 = backend.read().arm_q_rad
    q = q0.copy()
    q[1] += 0.3
    backend.write_arms(_targets(q))
    assert backend.follower_state("left") == "ramping"
    time.sleep(0.3)  # a third of the 1 s ramp: part of the way, not there
    mid = backend.read().arm_q_rad[1]
    assert 0.005 < mid - q0[1] < 0.25


def test_start_deviation_is_refused_with_a_safety_message(backend: HardwareBackend) -> None:
    q0 = backend.read().arm_q_rad
    far = q0.copy()
    far[1] += 1.0  # 1 rad on left J2, limit 0.35
    backend.write_arms(_targets(far))
    assert backend.follower_state("left") == "refused"
    faults = backend.read().faults
    assert any("refused to start tracking" in f and "J2" in f and "start_max_deviation_rad" in f for f in faults)
    time.sleep(0.3)
    assert abs(backend.read().arm_q_rad[1] - q0[1]) < 0.02  # it held
    assert not backend.safe  # holding already; the service's hold targets must still get through
    assert isinstance(backend.start_refusal("left"), SafetyError)
    assert backend.start_refusal("right") is None
    backend.write_arms(_targets(q0))  # what the robot service sends when it holds
    assert backend.follower_state("left") == "ramping"
    assert backend.start_refusal("left") is None
    assert not any("refused" in f for f in backend.read().faults)


def test_twist_moves_the_simulated_base(backend: HardwareBackend) -> None:
    assert backend.sim is not None and backend.sim.base is not None
    x0 = backend.sim.base.pose[0]
    t_end = time.monotonic() + 4.0
    while time.monotonic() < t_end and backend.sim.base.pose[0] - x0 < 0.25:
        backend.write_base(Twist2D(vx_mps=0.4))
        time.sleep(0.01)
    s = backend.read()  # still driving: the command is fresh
    moved = backend.sim.base.pose[0] - x0
    assert moved >= 0.25
    assert abs(backend.sim.base.pose[1] - 2.0) < 1e-6  # straight ahead, in the base frame's +x
    assert s.base_pose.x_m == pytest.approx(moved, abs=0.05)  # 0x221 odometry follows the base
    assert s.base_twist.vx_mps == pytest.approx(0.4, abs=0.1)
    backend.safe_stop()
    _wait(lambda: abs(backend.sim.base.twist[0]) < 0.01, 1.5, "safe_stop to stop the base")


def test_scans_arrive_at_10hz_and_see_the_room(backend: HardwareBackend) -> None:
    assert backend.lidar is not None and backend.sim is not None and backend.sim.lidar is not None
    lidar, device = backend.lidar, backend.sim.lidar
    _wait(lambda: lidar.stats().revolutions > 0, 3.0, "the first revolution")
    lidar.poll_scan()
    n_drv, n_dev = lidar.stats().revolutions, device.revolutions
    revs = []
    t_end = time.monotonic() + 5.0
    while time.monotonic() < t_end and len(revs) < 12:
        r = backend.poll_scan()
        if r is not None:
            revs.append(r)
        time.sleep(0.01)
    assert len(revs) == 12
    # At most one revolution out per revolution the firmware streamed (none split; +1 at the window's end), and
    # most of them (none merged: a merge would halve the count). The firmware's own count is the baseline: its
    # thread shares this process's GIL, so on a starved host the simulated device itself slows, and a reader
    # starved past the pty's buffer loses a revolution now and then, as a real UART overrun would.
    out, streamed = lidar.stats().revolutions - n_drv, device.revolutions - n_dev
    assert 0.7 * streamed <= out <= streamed + 1, (out, streamed)
    period_s = float(np.median(np.diff([r.t_mono_ns for r in revs]))) * 1e-9
    assert period_s >= 0.08  # never faster than its 10 Hz (less the jitter of the firmware's 4 ms polling)
    rev = revs[-1]
    # Base at the room centre (2.5, 2.0); lidar 0.30 m ahead; a box's near face at x = 3.8: 1.0 m ahead.
    i = int(np.argmin(np.abs(rev.angles_rad)))
    assert rev.ranges_m[i] == pytest.approx(1.0, abs=0.03)
    j = int(np.argmin(np.abs(np.abs(rev.angles_rad) - math.pi)))
    assert rev.ranges_m[j] == pytest.approx(2.8, abs=0.03)  # back wall at x = 0
    assert backend.lidar_info.mount.x_m == RIG.lidar.mount_x_m


def test_base_fault_goes_safe_and_recovers(backend: HardwareBackend) -> None:
    assert backend.sim is not None and backend.sim.base is not None
    q0 = backend.read().arm_q_rad
    t_end = time.monotonic() + 0.5
    while time.monotonic() < t_end:
        backend.write_base(Twist2D(vx_mps=0.4))
        backend.write_arms(_targets(q0))
        time.sleep(0.01)
    backend.sim.base.inject_error(0x0020)  # motor 3 communication error, latched in the base
    _wait(lambda: backend.safe, 1.0, "the safe state")
    assert any("motor 3 communication error" in f for f in backend.read().faults)
    # Safe: arms ignore new targets and hold; the base is stopped.
    moved = q0.copy()
    moved[1] += 0.2
    for _ in range(50):
        backend.write_arms(_targets(moved))
        backend.write_base(Twist2D(vx_mps=0.4))
        time.sleep(0.01)
    assert abs(backend.read().arm_q_rad[1] - q0[1]) < 0.02
    _wait(lambda: abs(backend.sim.base.twist[0]) < 0.02, 1.0, "the base to stop")
    assert backend.base is not None
    backend.base.clear_faults()
    _wait(lambda: not backend.safe, 1.0, "the faults to clear")
    assert backend.read().faults == ()
    backend.write_arms(_targets(moved))
    _wait(lambda: abs(backend.read().arm_q_rad[1] - moved[1]) < 0.03, 2.5, "tracking again")


def test_silent_arm_goes_safe_and_recovers(backend: HardwareBackend) -> None:
    assert backend.sim is not None
    backend.sim.left.go_silent()
    _wait(
        lambda: any(f.startswith("left follower: ") and "silent" in f for f in backend.read().faults),
        5.0,
        "arm silence fault",
    )
    _wait(lambda: backend.safe, 5.0, "the safe state")
    assert backend.sim.base is not None and abs(backend.sim.base.twist[0]) < 0.02
    backend.sim.left.resume_feedback()
    _wait(lambda: not backend.safe, 2.0, "recovery")
    assert backend.follower_state("left") == "idle"  # the next target is checked again


def test_lidar_unplug_goes_safe_and_recovers(backend: HardwareBackend) -> None:
    assert backend.sim is not None and backend.sim.lidar is not None
    backend.sim.lidar.unplug()
    _wait(lambda: any(f.startswith("lidar:") for f in backend.read().faults), 1.0, "lidar fault")
    _wait(lambda: backend.safe, 0.5, "the safe state")
    backend.sim.lidar.replug()
    _wait(lambda: not backend.safe, 4.0, "lidar recovery")
    _wait(lambda: backend.poll_scan() is not None, 1.0, "scans again")


def test_position_mode_tracks_with_the_firmware_loop() -> None:
    rig = dataclasses.replace(
        RIG,
        left_follower=dataclasses.replace(RIG.left_follower, mode="position"),
        lidar=dataclasses.replace(RIG.lidar, enabled=False),
        base=dataclasses.replace(RIG.base, enabled=False),
    )
    be = build_hardware_backend(rig, simulated=True)
    be.connect()
    drv = Driver(be)
    try:
        assert be.lidar is None and be.base is None and be.poll_scan() is None
        q = be.read().arm_q_rad.copy()
        q[1] += 0.3
        t_end = time.monotonic() + 3.0
        while time.monotonic() < t_end and abs(be.read().arm_q_rad[1] - q[1]) > 0.02:
            be.write_arms(_targets(q))
            time.sleep(0.01)
        assert abs(be.read().arm_q_rad[1] - q[1]) < 0.02
        assert be.sim is not None and be.sim.left.snapshot().mit_frames == 0
    finally:
        drv.close()
        be.close()


def test_mit_on_unconfirmed_firmware_is_refused_at_connect() -> None:
    rig: RobotRigConfig = dataclasses.replace(
        RIG,
        left_follower=dataclasses.replace(RIG.left_follower, firmware_override="S-V1.8-8"),
        lidar=dataclasses.replace(RIG.lidar, enabled=False),
        base=dataclasses.replace(RIG.base, enabled=False),
    )
    be = build_hardware_backend(rig, simulated=True)
    with pytest.raises(SafetyError, match="mode = 'position'"):
        be.connect()
    assert be.sim is None  # close() ran and stopped the simulated firmware


# --------------------------------------------------------------------------- rig config


def test_example_rig_file_loads_with_the_papers_devices() -> None:
    from tripilot.shared.hardware.rig import load_example_rig

    rig = load_example_rig()
    r, s = rig.robot, rig.station
    assert (r.left_follower.bus.bitrate, r.base.bus.bitrate, s.pedal_bus.bitrate) == (1_000_000, 500_000, 1_000_000)
    assert r.lidar.baudrate == 460_800 and r.lidar.angle_direction in ("cw", "ccw")
    assert [c.model for c in r.cameras] == ["d435", "d405", "d405"]
    assert [m.motor_id for m in s.pedal_motors] == [1, 2, 3]
    channels = {
        r.left_follower.bus.channel,
        r.right_follower.bus.channel,
        r.base.bus.channel,
        s.pedal_bus.channel,
        s.left_leader.bus.channel,
        s.right_leader.bus.channel,
    }
    assert len(channels) == 6


def test_rig_validation_names_collisions(tmp_path) -> None:
    from tripilot.shared.config import load
    from tripilot.shared.errors import ConfigError

    f = tmp_path / "rig.toml"
    f.write_text('[robot.left_follower.bus]\nchannel = "can0"\n[robot.right_follower.bus]\nchannel = "can0"\n')
    with pytest.raises(ConfigError, match="same CAN ids"):
        load(RigConfig, f)
    f.write_text('[robot.base.bus]\nchannel = "can_left"\n')
    with pytest.raises(ConfigError, match="500000 vs 1000000"):
        load(RigConfig, f)
    f.write_text("[robot.left_follower]\njoint_signs = [1, 1, 2, 1, 1, 1]\nid_offset = 3\n")
    with pytest.raises(ConfigError, match="joint_signs"):
        load(RigConfig, f)
    f.write_text(
        "[[station.pedal_motors]]\nmotor_id = 1\nfeedback_id = 0x11\n[[station.pedal_motors]]\n"
        "motor_id = 1\nfeedback_id = 0x12\n[[station.pedal_motors]]\nmotor_id = 3\nfeedback_id = 0x13\n"
    )
    with pytest.raises(ConfigError, match="motor_id values"):
        load(RigConfig, f)
    f.write_text('[robot.lidar]\nangle_direction = "up"\n')
    with pytest.raises(ConfigError, match="angle_direction"):
        load(RigConfig, f)
    # Two arms on one bus with distinct 0x470 id offsets still mix 0x251-0x266 and 0x4AF: refused unless both opt in.
    shared = (
        '[robot.left_follower.bus]\nchannel = "can0"\n[robot.right_follower]\nid_offset = 16\n{opt}'
        '[robot.right_follower.bus]\nchannel = "can0"\n'
    )
    f.write_text(shared.format(opt=""))
    with pytest.raises(
        ConfigError,
        match=r"0x251-0x266.*\[UNCONFIRMED\].*trust_unconfirmed_shared_bus = true in "
        r"\[robot\.left_follower\] and \[robot\.right_follower\]",
    ):
        load(RigConfig, f)
    f.write_text(shared.format(opt="trust_unconfirmed_shared_bus = true\n"))
    with pytest.raises(ConfigError, match=r"true in \[robot\.left_follower\]$"):
        load(RigConfig, f)
    f.write_text(
        "[robot.left_follower]\ntrust_unconfirmed_shared_bus = true\n"
        + shared.format(opt="trust_unconfirmed_shared_bus = true\n")
    )
    assert load(RigConfig, f).robot.right_follower.id_offset == 16
    # The driver's staleness stop must come before the base's own receive timeout.
    f.write_text("[robot.base]\ntimeout_s = 0.6\nbase_timeout_s = 0.5\n")
    with pytest.raises(ConfigError, match=r"robot\.base: timeout_s 0\.6 s must be below base_timeout_s 0\.5 s"):
        load(RigConfig, f)
    f.write_text("[robot.base]\ncommand_rate_hz = 50.0\n")
    with pytest.raises(ConfigError, match=r"command_rate_hz: 50\.0 is below the minimum 60\.0"):
        load(RigConfig, f)
    f.write_text("[robot.left_follower]\nenable_all_code = 8\n")
    with pytest.raises(ConfigError, match="enable_all_code: 8 must be 7"):
        load(RigConfig, f)


def test_the_rigs_unconfirmed_settings_reach_the_drivers_and_the_simulators() -> None:
    base = dataclasses.replace(RIG.base, timeout_s=0.15, base_timeout_s=0.35)
    left = dataclasses.replace(
        RIG.left_follower, firmware_override="S-V1.8-8", trust_unconfirmed_mit=True, enable_all_code=255
    )
    rig = dataclasses.replace(RIG, left_follower=left, base=base, lidar=dataclasses.replace(RIG.lidar, enabled=False))
    be = build_hardware_backend(rig, simulated=True)
    be.connect()  # MIT on S-V1.8-8 is refused unless the rig trusts it
    try:
        assert be.sim is not None and be.sim.base is not None
        assert be.sim.base.cfg.receive_timeout_s == 0.35  # the rig's base_timeout_s, not the simulator's 0.5 s
        assert be.sim.left.snapshot().last_enable_motor_num == 255
        assert be.sim.right.snapshot().last_enable_motor_num == 7
        assert be._followers["left"].arm.trust_unconfirmed_mit and be._followers["left"].arm.profile.name.startswith(
            "S-V1.8-8"
        )
    finally:
        be.close()


def test_the_example_rig_ships_inside_the_package() -> None:
    """One example rig file, package data; the repository holds no second copy to drift from it."""
    from tests.conftest import REPO
    from tripilot.shared.hardware.rig import EXAMPLE_RIG_RESOURCE, example_rig_text

    assert example_rig_text() == (REPO / "shared" / "hardware" / EXAMPLE_RIG_RESOURCE).read_text(encoding="utf-8")
    copies = [p for p in REPO.rglob("*.toml") if ".venv" not in p.parts and p.read_text() == example_rig_text()]
    assert copies == [REPO / "shared" / "hardware" / EXAMPLE_RIG_RESOURCE], copies


# --------------------------------------------------------------------------- RealSense (without the library)


def test_realsense_missing_library_is_a_clear_error_or_a_degraded_mode(caplog: pytest.LogCaptureFixture) -> None:
    from tripilot.shared.errors import DeviceError
    from tripilot.shared.hardware.realsense import RealSenseCameras
    from tripilot.shared.hardware.rig import CameraConfig

    if importlib.util.find_spec("pyrealsense2") is not None:
        pytest.skip("pyrealsense2 is installed here; the missing-library path cannot be exercised")
    required = RealSenseCameras((CameraConfig(name="head", serial="1"),))
    with pytest.raises(DeviceError, match=r"pyrealsense2 is not installed.*tripilot-ff\[realsense\]"):
        required.open()
    optional = RealSenseCameras((CameraConfig(name="head", serial="1", required=False),))
    optional.open()
    assert optional.camera_names == () and optional.absent == ("head",)
    assert optional.poll_images() == [] and "running without cameras head" in caplog.text


def test_realsense_camera_matching_by_serial() -> None:
    from tripilot.shared.hardware.realsense import match_cameras
    from tripilot.shared.hardware.rig import CameraConfig

    cams = (
        CameraConfig(name="head", serial="A1"),
        CameraConfig(name="left_wrist", serial="B2", required=False),
        CameraConfig(name="right_wrist", serial=""),
    )
    m = match_cameras(cams, ["A1", "C3"])
    assert m.serials == {"head": "A1", "right_wrist": "C3"}  # '' takes the one unclaimed camera
    assert m.missing_optional == ("left_wrist",) and m.missing_required == ()
    assert "serial B2 not found (connected: A1, C3)" in m.problems[0]
    m2 = match_cameras(cams, ["B2"])
    assert m2.missing_required == ("head", "right_wrist")
    m3 = match_cameras((CameraConfig(name="head", serial=""),), ["X", "Y"])
    assert m3.missing_required == ("head",) and "2 unclaimed cameras" in m3.problems[0]


def test_realsense_frame_conversion_on_synthetic_arrays() -> None:
    from tripilot.shared.hardware.realsense import (
        Intrinsics,
        color_to_rgb,
        depth_to_mm,
        frames_to_images,
        mount_transform,
    )
    from tripilot.shared.hardware.rig import CameraConfig

    bgr = np.zeros((4, 6, 3), dtype=np.uint8)
    bgr[..., 0] = 200  # blue in BGR order
    assert color_to_rgb(bgr, "bgr8")[0, 0].tolist() == [0, 0, 200]
    assert color_to_rgb(np.dstack([bgr, np.full((4, 6), 9, np.uint8)]), "rgba8").shape == (4, 6, 3)
    raw = np.array([[0, 1000, 65535]], dtype=np.uint16)
    assert depth_to_mm(raw, 0.001).tolist() == [[0, 1000, 65535]]  # D435: 1 mm per unit
    assert depth_to_mm(raw, 0.0001).tolist() == [[0, 100, 6554]]  # D405: 0.1 mm per unit
    assert depth_to_mm(np.array([[60000]], np.uint16), 0.01).tolist() == [[65535]]  # saturates, never wraps
    intr = Intrinsics(380.0, 381.0, 2.5, 1.5, 6, 4)
    cfg = CameraConfig(name="head", xyz_m=(0.1, 0.0, 1.3), rpy_rad=(-math.pi / 2, 0.0, -math.pi / 2))
    T = mount_transform(cfg)
    np.testing.assert_allclose(T[:3, 2], [1.0, 0.0, 0.0], atol=1e-12)  # optical z looks along base x
    np.testing.assert_allclose(T[:3, 0], [0.0, -1.0, 0.0], atol=1e-12)  # image x to the robot's right
    imgs = frames_to_images("head", 7, bgr[..., ::-1].copy(), "rgb8", np.full((4, 6), 5000, np.uint16), 0.0001, intr, T)
    assert [(i.stream, i.pixels.shape, i.pixels.dtype.name) for i in imgs] == [
        ("color", (4, 6, 3), "uint8"),
        ("depth", (4, 6), "uint16"),
    ]
    assert imgs[1].pixels[0, 0] == 500 and imgs[0].fx_px == 380.0 and imgs[0].t_mono_ns == 7
    with pytest.raises(ValueError, match="not aligned"):
        frames_to_images("head", 0, None, "rgb8", np.zeros((2, 2), np.uint16), 0.001, intr, T)
