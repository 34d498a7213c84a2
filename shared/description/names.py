"""Joint, gripper and element names: the vocabulary every consumer of the description shares.

MJCF element names follow one scheme (``{side}_{name}`` inside the robot, bare
``{name}`` in the single-arm model), so code can find a joint, actuator, site or
camera without parsing anything:

========================  =====================================  ==========================
element                   robot model                            arm-only model
========================  =====================================  ==========================
arm joints / actuators    ``left_joint1`` ... ``right_joint6``   ``joint1`` ... ``joint6``
finger joints             ``left_finger1`` (driven), ``..2``     ``finger1``, ``finger2``
gripper actuator          ``left_gripper``                       ``gripper``
sites                     ``left_tcp``, ``left_flange``,         ``tcp``, ``flange``
                          ``lidar``
cameras                   ``head``, ``left_wrist``,              ``wrist``
                          ``right_wrist``
base joints / actuators   ``base_x``, ``base_y``, ``base_yaw``   (none)
========================  =====================================  ==========================
"""

from __future__ import annotations

from ..errors import ConfigError

SIDES: tuple[str, ...] = ("left", "right")
ARM_JOINTS: tuple[str, ...] = ("joint1", "joint2", "joint3", "joint4", "joint5", "joint6")
GRIPPER_NAMES: tuple[str, ...] = ("left_gripper", "right_gripper")
BASE_JOINT_NAMES: tuple[str, ...] = ("base_x", "base_y", "base_yaw")
FINGER_JOINTS: tuple[str, ...] = ("finger1", "finger2")
CAMERA_NAMES: tuple[str, ...] = ("head", "left_wrist", "right_wrist")


def check_side(side: str) -> str:
    """Sides are a closed set; a typo must fail loudly, not build a third arm."""
    if side not in SIDES:
        raise ConfigError(f"unknown arm side {side!r}; valid sides: {', '.join(SIDES)}")
    return side


def prefixed(side: str, name: str) -> str:
    """``left_joint1`` for a side, ``joint1`` for the arm-only model (side ``""``)."""
    return f"{side}_{name}" if side else name


def arm_joint_names(side: str) -> tuple[str, ...]:
    """The six joint names of one follower arm, e.g. ``("left_joint1", ..., "left_joint6")``."""
    check_side(side)
    return tuple(prefixed(side, j) for j in ARM_JOINTS)


ARM_JOINT_NAMES: tuple[str, ...] = arm_joint_names("left") + arm_joint_names("right")
