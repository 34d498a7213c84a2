"""AgileX PiPER arm: wire protocol, firmware profiles, driver and simulated firmware."""

from .driver import ArmState, MitSent, PiperArm, PiperFeedback
from .firmware import FirmwareProfile, joint_tau_limits_nm, parse_version, profile_for, quantize_mit_torque
from .sim import SimPiperFirmware, SimPiperParams

__all__ = [
    "ArmState",
    "FirmwareProfile",
    "MitSent",
    "PiperArm",
    "PiperFeedback",
    "SimPiperFirmware",
    "SimPiperParams",
    "joint_tau_limits_nm",
    "parse_version",
    "profile_for",
    "quantize_mit_torque",
]
