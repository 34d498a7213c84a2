"""The whole robot: Ranger Mini V3 base, mast, two upright PiPER arms, head and wrist cameras, front lidar.

Frames: the **base frame** has its origin at the chassis centre on the floor, x forward,
y left, z up. The planar joints ``base_x``, ``base_y`` (slides along world x, y) and
``base_yaw`` (hinge about world z) place it in the world (= odometry) frame.

Layout (all in the base frame; numbers chosen here unless a source is named):

==================  ===============================================  ==========================================
part                value                                            why
==================  ===============================================  ==========================================
chassis             0.738 x 0.500 m footprint, z 0.09-0.33 m, 60 kg  Ranger Mini V3 footprint (ranger_ros2
                                                                     RangerMiniV3Params); 60 kg with battery
                                                                     and payload
wheels              r 0.09 m at x +-0.247, y +-0.182 (visual only)   wheelbase 0.494 m, track 0.364 m
mast                column x +-0.04, y +-0.08, z 0.33-1.32 m, 10 kg  carries the head camera above the arms
shoulder bar        x 0.04-0.33, y +-0.28, z 0.77-0.80 m             a shelf the two arm bases stand on
arm bases           (0.25, +-0.20, 0.80) m, upright, x forward       shoulder (J2) at 0.923 m: a gripper pointing
                                                                     straight down reaches 3 cm over a 0.75 m
                                                                     table 0.40-0.70 m in front of the base
                                                                     centre (further with the gripper tilted);
                                                                     upright, so gravity needs no rotation
head camera         (0.10, 0, 1.30) m, pitched 40 deg down            D435 colour, vertical FOV 42 deg: sees a
                                                                     0.75 m table from x 0.4 to 1.7 m
wrist cameras       gripper frame (-0.05, 0, 0.045) m, along +z,     D405, vertical FOV 58 deg: sees the finger
                    tilted 20 deg toward the fingers; image down =   pads and what is between them; -x is the
                    gripper +x                                       top of the gripper at J6 = 0
lidar               (0.30, 0, 0.355) m, yaw 0, on the chassis top    C1 at the front, 360 deg
==================  ===============================================  ==========================================

Limits: max linear 1.5 m/s and max angular 4.8 rad/s come from ranger_ros2
(RangerMiniV3Params, §3.3). The acceleration limits are ours: 1.5 m/s² reaches full
pedal speed (1.0 m/s, tab:app_control) in 0.67 s and stops from it within 0.33 m, a
little under the pedal cue's 0.40-0.50 m active band; 3.0 rad/s² reaches the pedal's
1.57 rad/s yaw in about 0.5 s. The base follows its command with a first-order lag of
0.15 s (a geared hub-motor speed loop; estimate).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import ConfigError
from ..messages import Box2D, Pose2D
from .names import CAMERA_NAMES, check_side
from .piper import PIPER, PiperSpec, arm_link_poses
from .transforms import R_MJ_FROM_CV, frame_from_axes, intrinsics_from_fovy, make_T, quat_wxyz


@dataclass(frozen=True)
class BaseSpec:
    """The Ranger Mini V3 chassis as the simulation and the safety layer see it."""

    footprint: Box2D = field(default_factory=lambda: Box2D(x_min_m=-0.369, x_max_m=0.369, y_min_m=-0.25, y_max_m=0.25))
    track_m: float = 0.364
    wheelbase_m: float = 0.494
    wheel_radius_m: float = 0.09
    chassis_z_min_m: float = 0.09
    chassis_z_max_m: float = 0.33
    mass_kg: float = 60.0
    v_max_mps: float = 1.5
    w_max_radps: float = 4.8
    a_max_mps2: float = 1.5
    alpha_max_radps2: float = 3.0
    #: First-order lag of the base's own speed loop (estimate).
    response_tau_s: float = 0.15
    #: Most force / torque the wheels put on the ground (traction ~ 0.6 x 80 kg x g; estimate).
    force_max_n: float = 500.0
    torque_max_nm: float = 150.0

    @property
    def length_m(self) -> float:
        return self.footprint.x_max_m - self.footprint.x_min_m

    @property
    def width_m(self) -> float:
        return self.footprint.y_max_m - self.footprint.y_min_m


@dataclass(frozen=True)
class MastSpec:
    """The column on the base and the shoulder shelf the arms stand on (boxes in the base frame)."""

    column_half_m: tuple[float, float, float] = (0.04, 0.08, 0.495)
    column_centre_m: tuple[float, float, float] = (0.0, 0.0, 0.825)
    shelf_half_m: tuple[float, float, float] = (0.145, 0.28, 0.015)
    shelf_centre_m: tuple[float, float, float] = (0.185, 0.0, 0.785)
    head_half_m: tuple[float, float, float] = (0.06, 0.05, 0.03)
    head_centre_m: tuple[float, float, float] = (0.04, 0.0, 1.30)
    mass_kg: float = 10.0


@dataclass(frozen=True)
class LidarSpec:
    """SLAMTEC C1-like 360-degree scanner (§4.6): ~500 beams a revolution at 10 Hz, 0.05-12 m.

    Ranges are quantised like the C1's ``distance_q2`` field (0.25 mm); an invalid beam
    reads 0 with quality 0, a valid one quality ``quality_valid``.
    """

    mount: Pose2D = field(default_factory=lambda: Pose2D(x_m=0.30, y_m=0.0, yaw_rad=0.0))
    z_m: float = 0.355
    n_beams: int = 500
    rate_hz: float = 10.0
    range_min_m: float = 0.05
    range_max_m: float = 12.0
    range_resolution_m: float = 0.00025
    quality_valid: int = 47
    puck_radius_m: float = 0.028
    puck_height_m: float = 0.041

    def beam_angles_rad(self) -> np.ndarray:
        """Beam directions in the lidar frame, counter-clockwise from +x, covering [-pi, pi)."""
        out: np.ndarray = -math.pi + np.arange(self.n_beams, dtype=np.float64) * (2.0 * math.pi / self.n_beams)
        return out


@dataclass(frozen=True)
class CameraSpec:
    """One camera: where it sits on which body, which way it looks, and its lens.

    ``forward`` and ``down`` (parent-body frame) fix the OpenCV axes: z forward, y down, x right.
    ``parent`` is the body name in the robot model without a side prefix for the head
    (``mast``) and with one for the wrists (``left_gripper_base``).
    """

    name: str
    model: str
    fovy_deg: float
    parent: str
    pos_m: tuple[float, float, float]
    forward: tuple[float, float, float]
    down: tuple[float, float, float]
    depth_min_m: float
    depth_max_m: float
    hfov_nominal_deg: float

    @property
    def R_parent_cv(self) -> np.ndarray:  # noqa: N802 (frame notation)
        return frame_from_axes(self.forward, self.down)

    @property
    def T_parent_cv(self) -> np.ndarray:  # noqa: N802 (frame notation)
        """OpenCV-convention camera pose in its parent body's frame."""
        return make_T(self.R_parent_cv, self.pos_m)

    @property
    def mujoco_quat_wxyz(self) -> np.ndarray:
        """Orientation for the MJCF ``<camera>`` (MuJoCo looks along -z, +y up)."""
        return quat_wxyz(self.R_parent_cv @ R_MJ_FROM_CV)

    def intrinsics(self, width: int, height: int) -> tuple[float, float, float, float]:
        """(fx, fy, cx, cy) in pixels for an image of this size."""
        return intrinsics_from_fovy(self.fovy_deg, width, height)

    @property
    def side(self) -> str:
        return self.name.split("_", 1)[0] if self.name.endswith("_wrist") else ""


def _pitch_down(pitch_deg: float) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    p = math.radians(pitch_deg)
    return (math.cos(p), 0.0, -math.sin(p)), (-math.sin(p), 0.0, -math.cos(p))


def _wrist_camera(side: str) -> CameraSpec:
    t = math.radians(20.0)
    return CameraSpec(
        name=f"{side}_wrist",
        model="D405",
        fovy_deg=58.0,
        parent=f"{side}_gripper_base",
        pos_m=(-0.05, 0.0, 0.045),
        forward=(math.sin(t), 0.0, math.cos(t)),
        down=(math.cos(t), 0.0, -math.sin(t)),
        depth_min_m=0.07,
        depth_max_m=4.0,
        hfov_nominal_deg=87.0,
    )


_HEAD_FWD, _HEAD_DOWN = _pitch_down(40.0)


@dataclass(frozen=True)
class ArmMount:
    """Where an arm's base frame sits in the robot base frame (upright, x forward)."""

    side: str
    pos_m: tuple[float, float, float]

    @property
    def T_base_armbase(self) -> np.ndarray:  # noqa: N802 (frame notation)
        return make_T(None, self.pos_m)


@dataclass(frozen=True, eq=False)
class RobotDescription:
    """The single source of truth for the robot the simulation builds and the station models."""

    base: BaseSpec = field(default_factory=BaseSpec)
    mast: MastSpec = field(default_factory=MastSpec)
    lidar: LidarSpec = field(default_factory=LidarSpec)
    cameras: tuple[CameraSpec, ...] = (
        CameraSpec(
            name="head",
            model="D435",
            fovy_deg=42.0,
            parent="mast",
            pos_m=(0.10, 0.0, 1.30),
            forward=_HEAD_FWD,
            down=_HEAD_DOWN,
            depth_min_m=0.1,
            depth_max_m=10.0,
            hfov_nominal_deg=69.0,
        ),
        _wrist_camera("left"),
        _wrist_camera("right"),
    )
    arm_mounts: tuple[ArmMount, ...] = (ArmMount("left", (0.25, 0.20, 0.80)), ArmMount("right", (0.25, -0.20, 0.80)))
    piper: PiperSpec = PIPER

    def camera(self, name: str) -> CameraSpec:
        for cam in self.cameras:
            if cam.name == name:
                return cam
        raise ConfigError(f"unknown camera {name!r}; cameras: {', '.join(CAMERA_NAMES)}")

    def mount(self, side: str) -> ArmMount:
        check_side(side)
        for m in self.arm_mounts:
            if m.side == side:
                return m
        raise AssertionError(f"no mount for side {side}")


ROBOT = RobotDescription()


def T_base_armbase(side: str) -> np.ndarray:  # noqa: N802 (frame notation)
    """4x4 pose of an arm's base frame in the robot base frame (pure translation: arms stand upright)."""
    return ROBOT.mount(side).T_base_armbase


def T_base_camera(  # noqa: N802 (frame notation)
    name: str, arm_q_rad: np.ndarray | None = None
) -> np.ndarray:
    """OpenCV-convention pose (x right, y down, z forward) of a camera in the robot base frame.

    Wrist cameras move with their arm: pass that arm's six joint angles (``arm_q_rad``).
    """
    cam = ROBOT.camera(name)
    if cam.parent == "mast":
        return cam.T_parent_cv
    if arm_q_rad is None:
        raise ValueError(f"camera {name!r} rides on an arm: pass that arm's joint angles")
    side = cam.side
    T_arm_gripper = arm_link_poses(np.asarray(arm_q_rad, dtype=np.float64))["gripper_base"]
    out: np.ndarray = T_base_armbase(side) @ T_arm_gripper @ cam.T_parent_cv
    return out


def description_id(d: RobotDescription | None = None) -> str:
    """A short hash of what camera extrinsics depend on: arm kinematics, arm mounts, camera parents.

    A calibration names the description it was solved on; one solved on another (a changed
    link length, mount or camera parent) is refused rather than silently applied.
    """
    import hashlib
    import json

    d = ROBOT if d is None else d

    def r(v: object) -> object:
        return [round(float(x), 9) for x in np.asarray(v, dtype=np.float64).ravel()]

    canon = {
        "links": [
            [lk.name, lk.joint, lk.joint_type, r(lk.joint_pos_m), r(lk.joint_rpy_rad), r(lk.joint_axis)]
            for lk in d.piper.links
        ],
        "mounts": [[m.side, r(m.pos_m)] for m in d.arm_mounts],
        "cameras": [[c.name, c.parent] for c in d.cameras],
    }
    text = json.dumps(canon, sort_keys=True, separators=(",", ":"))
    return "sha256:" + hashlib.sha256(text.encode()).hexdigest()[:16]
