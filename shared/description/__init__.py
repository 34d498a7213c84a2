"""The robot description: one Python source of truth from which MJCF is generated.

MuJoCo (the simulated robot), Pinocchio (:mod:`tripilot.shared.dynamics`, the station's
gravity and manipulability model) and the dashboard all load what this package
generates, so kinematics, masses and limits cannot drift apart.

* :mod:`.names`: joint, gripper, camera names and the MJCF naming scheme.
* :mod:`.piper`: the PiPER arm (URDF (A) kinematics and masses, checked inertias, limits).
* :mod:`.robot`: base, mast, arm mounts, cameras, lidar (:data:`ROBOT`).
* :mod:`.scenes`: the scene registry (:data:`SCENES`).
* :mod:`.mjcf`: :func:`robot_mjcf`, :func:`arm_mjcf`, :func:`model_file`.
"""

from ._xml import ENV_GROUP, ROBOT_GROUP
from .mjcf import TIMESTEP_S, arm_mjcf, model_file, robot_mjcf
from .names import (
    ARM_JOINT_NAMES,
    ARM_JOINTS,
    BASE_JOINT_NAMES,
    CAMERA_NAMES,
    FINGER_JOINTS,
    GRIPPER_NAMES,
    SIDES,
    arm_joint_names,
    check_side,
    prefixed,
)
from .piper import (
    GRIPPER_EFFORT_LEVER_M,
    PIPER,
    GeomSpec,
    InertiaPrimitive,
    LinkSpec,
    PiperSpec,
    arm_link_poses,
    inertia_problems,
)
from .robot import (
    ROBOT,
    ArmMount,
    BaseSpec,
    CameraSpec,
    LidarSpec,
    MastSpec,
    RobotDescription,
    T_base_armbase,
    T_base_camera,
    description_id,
)
from .scenes import CORRIDOR, ROOM, SCENES, Scene, get_scene
from .transforms import (
    R_MJ_FROM_CV,
    T_cv_from_mujoco_camera,
    frame_from_axes,
    intrinsics_from_fovy,
    inv_T,
    make_T,
    quat_wxyz,
    rpy_matrix,
)

__all__ = [
    "ARM_JOINTS",
    "ARM_JOINT_NAMES",
    "BASE_JOINT_NAMES",
    "CAMERA_NAMES",
    "CORRIDOR",
    "ENV_GROUP",
    "FINGER_JOINTS",
    "GRIPPER_EFFORT_LEVER_M",
    "GRIPPER_NAMES",
    "PIPER",
    "ROBOT",
    "ROBOT_GROUP",
    "ROOM",
    "R_MJ_FROM_CV",
    "SCENES",
    "SIDES",
    "TIMESTEP_S",
    "ArmMount",
    "BaseSpec",
    "CameraSpec",
    "GeomSpec",
    "InertiaPrimitive",
    "LidarSpec",
    "LinkSpec",
    "MastSpec",
    "PiperSpec",
    "RobotDescription",
    "Scene",
    "T_base_armbase",
    "T_base_camera",
    "T_cv_from_mujoco_camera",
    "arm_joint_names",
    "arm_link_poses",
    "arm_mjcf",
    "check_side",
    "description_id",
    "frame_from_axes",
    "get_scene",
    "inertia_problems",
    "intrinsics_from_fovy",
    "inv_T",
    "make_T",
    "model_file",
    "prefixed",
    "quat_wxyz",
    "robot_mjcf",
    "rpy_matrix",
]
