"""The seam between the robot service and whatever moves: MuJoCo or the real rig.

The robot service owns safety (watchdog, clamps, modes); a backend only turns
already-safe targets into motion and reports what it measures. Both the MuJoCo
backend and the hardware backend implement :class:`RobotBackend`; lidar and
cameras are optional capabilities with interfaces of their own.

Threading contract: ``write_arms`` and ``write_base`` may be called from a
Zenoh callback thread while ``step`` and ``read`` run in the control loop, so
implementations guard their targets with a lock and never block in ``write_*``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from tripilot.shared.devices import CameraImage, CameraSource, LidarInfo, LidarRevolution, LidarSource
from tripilot.shared.messages import Box2D, Pose2D, Twist2D


@dataclass(frozen=True)
class RobotSpec:
    """What a backend drives, readable before it connects. Arrays follow the name order."""

    arm_joint_names: tuple[str, ...]
    gripper_names: tuple[str, ...]
    arm_q_min_rad: np.ndarray
    arm_q_max_rad: np.ndarray
    arm_dq_max_radps: np.ndarray
    arm_tau_max_nm: np.ndarray
    gripper_min_m: float
    gripper_max_m: float
    base_v_max_mps: float
    base_w_max_radps: float
    base_a_max_mps2: float
    base_alpha_max_radps2: float
    footprint: Box2D


@dataclass(frozen=True)
class ArmTargets:
    """Per-joint MIT targets for both follower arms: tau = kp(q* - q) + kd(dq* - dq) + tau_ff.

    ``kp`` and ``kd`` are the values sent in the PiPER MIT wire fields (tab:app_control
    units); a backend maps them to joint-side gains (see the MuJoCo backend's docs).
    """

    q_rad: np.ndarray
    dq_radps: np.ndarray
    kp: np.ndarray
    kd: np.ndarray
    tau_ff_nm: np.ndarray
    gripper_m: np.ndarray


@dataclass(frozen=True)
class RobotSample:
    """One reading of everything proprioceptive, stamped on the robot's monotonic clock."""

    t_mono_ns: int
    arm_q_rad: np.ndarray
    arm_dq_radps: np.ndarray
    arm_tau_nm: np.ndarray
    gripper_m: np.ndarray
    gripper_effort_nm: np.ndarray
    base_pose: Pose2D
    base_twist: Twist2D
    faults: tuple[str, ...] = ()
    contacts: int = 0
    task_reward: int = -1  # simulated task scenes: the staged reward now (services/robot/sim_tasks.py)


@runtime_checkable
class RobotBackend(Protocol):
    """Arms and base. Everything else is optional (see LidarSource, CameraSource)."""

    name: str
    spec: RobotSpec

    def connect(self) -> None:
        """Open buses / build the simulation, enable motors, hold the current pose."""

    def close(self) -> None:
        """Stop the base, hold or relax the arms safely, release buses."""

    def write_arms(self, targets: ArmTargets) -> None:
        """Set follower MIT targets (already clamped by the robot service)."""

    def write_base(self, twist: Twist2D) -> None:
        """Set the base twist in the base frame (already clamped)."""

    def step(self, now_s: float) -> None:
        """Advance: a simulation catches up to ``now_s``; hardware sends its periodic frames."""

    def read(self) -> RobotSample:
        """Latest measurements."""

    def safe_stop(self) -> None:
        """Immediate safe state: base twist zero, arms hold their current measured pose."""


@dataclass
class BackendFaults:
    """Helper for backends: a set of active fault strings with change detection."""

    active: set[str] = field(default_factory=set)

    def set(self, fault: str, on: bool) -> bool:
        before = fault in self.active
        if on:
            self.active.add(fault)
        else:
            self.active.discard(fault)
        return before != on

    def snapshot(self) -> tuple[str, ...]:
        return tuple(sorted(self.active))


__all__ = [
    "ArmTargets",
    "BackendFaults",
    "CameraImage",
    "CameraSource",
    "LidarInfo",
    "LidarRevolution",
    "LidarSource",
    "RobotBackend",
    "RobotSample",
    "RobotSpec",
]
