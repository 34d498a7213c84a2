"""Camera calibration: wrist and head camera extrinsics in one base-centred frame (the paper's SE(3) solve).

* :mod:`.solver`: the pose graph, Levenberg-Marquardt on SE(3), robust loss, covariance,
  joint zero offsets, and the input checks (too few or degenerate poses, board not seen).
* :mod:`.detect`: ChArUco board detection and its pose (OpenCV), with each detection's weight.
* :mod:`.file`: the versioned calibration file, tied to the robot description.
* :mod:`.poses`: the default pose plan (inverse kinematics toward board viewpoints).
* :mod:`.sim`: a simulated rig (MuJoCo robot, table, textured board, perturbed true mounts).

See docs/calibration.md for the method, what is observable, and the commands.
"""

from ..errors import CalibrationError
from .se3 import exp6, log6, pose_error
from .solver import (
    Observation,
    Solution,
    SolverConfig,
    camera_parent,
    camera_side,
    compare_joint_offsets,
    gripper_pose,
    nominal_mount,
    solve,
)

__all__ = [
    "CalibrationError",
    "Observation",
    "Solution",
    "SolverConfig",
    "camera_parent",
    "camera_side",
    "compare_joint_offsets",
    "exp6",
    "gripper_pose",
    "log6",
    "nominal_mount",
    "pose_error",
    "solve",
]
