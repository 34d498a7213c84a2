"""The three feedback channels of TriPilot-FF (tab:channels) as pure, fast building blocks.

Each is a small state object with ``step(inputs, now) -> output`` that the
station (or, for the clearance profile, the robot) calls from its loop:

* :mod:`.clearance` (robot): lidar scan -> clearance profile r(d).
* :mod:`.pedal` (station): the pedal's velocity map and the collision-aware
  resistance cue, with the guard that keeps the operator's authority.
* :mod:`.reflection` (station): leader-follower force reflection, eq. (1).
* :mod:`.field` and :mod:`.guidance` (station): the manipulability field m-hat
  and reachability guidance, eq. (2), with base-intent fusion.
* :mod:`.freshness`: stale-input budgets ("stale inputs render zero cue").

Parameters default to the paper's tab:app_control and tab:app_timing.
"""

from .clearance import ClearanceConfig, bin_angles_rad, clearance_from_points, clearance_profile, scan_points_base
from .field import BatchKinematics, ManipulabilityField, kinematics_fingerprint
from .freshness import (
    CLEARANCE,
    FOLLOWER_EFFORT,
    JOINT_STATE,
    LEADER_STATE,
    Freshness,
    FreshnessConfig,
    InputState,
)
from .guidance import Guidance, GuidanceConfig, GuidanceOutput, fuse_base_intent, guide_direction
from .pedal import (
    PedalCue,
    PedalCueConfig,
    PedalCueOutput,
    base_twist_with_cue,
    clearance_along,
    pedal_to_twist,
    proximity_weight,
    repulsive_force_nm,
    twist_to_pedal,
)
from .reflection import ForceReflection, ReflectionConfig, ReflectionOutput

__all__ = [
    "CLEARANCE",
    "FOLLOWER_EFFORT",
    "JOINT_STATE",
    "LEADER_STATE",
    "BatchKinematics",
    "ClearanceConfig",
    "ForceReflection",
    "Freshness",
    "FreshnessConfig",
    "Guidance",
    "GuidanceConfig",
    "GuidanceOutput",
    "InputState",
    "ManipulabilityField",
    "PedalCue",
    "PedalCueConfig",
    "PedalCueOutput",
    "ReflectionConfig",
    "ReflectionOutput",
    "base_twist_with_cue",
    "bin_angles_rad",
    "clearance_along",
    "clearance_from_points",
    "clearance_profile",
    "fuse_base_intent",
    "guide_direction",
    "kinematics_fingerprint",
    "pedal_to_twist",
    "proximity_weight",
    "repulsive_force_nm",
    "scan_points_base",
    "twist_to_pedal",
]
