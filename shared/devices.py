"""Device-level interfaces shared by the services and the hardware drivers.

Station devices: the foot pedal (three DM-J4310 motors, axes x, y, yaw) and
the two PiPER leader arms. Both are MIT-controlled: the device closes
tau = kp(q* - q) + kd(dq* - dq) + tau_ff itself at its own rate, and the
station only moves the targets (the pedal's spring centre, the leader's
feed-forward). Robot sensors: lidar revolutions and camera images.

Simulated devices and hardware drivers implement the same protocols, so the
services cannot tell which is behind them. Threading contract: ``write``
never blocks; ``read`` and ``poll_*`` return the latest data.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from .messages import Pose2D

PEDAL_AXES = ("x", "y", "yaw")


@dataclass(frozen=True)
class PedalSample:
    t_mono_ns: int
    q_rad: np.ndarray
    dq_radps: np.ndarray
    tau_nm: np.ndarray
    faults: tuple[str, ...] = ()


@dataclass(frozen=True)
class PedalCommand:
    """MIT fields per axis: the spring centre is ``centre_rad`` with stiffness ``kp``."""

    centre_rad: np.ndarray
    kp: np.ndarray
    kd: np.ndarray
    tau_ff_nm: np.ndarray


@dataclass(frozen=True)
class LeaderSample:
    """Both leader arms (left joints 1-6, then right) and their gripper handles."""

    t_mono_ns: int
    q_rad: np.ndarray
    dq_radps: np.ndarray
    tau_nm: np.ndarray
    gripper_m: np.ndarray
    faults: tuple[str, ...] = ()


@dataclass(frozen=True)
class LeaderCommand:
    """MIT fields for the 12 leader joints (low gains plus the reflected feed-forward)."""

    q_rad: np.ndarray
    dq_radps: np.ndarray
    kp: np.ndarray
    kd: np.ndarray
    tau_ff_nm: np.ndarray


@runtime_checkable
class PedalDevice(Protocol):
    name: str

    def connect(self) -> None:
        """Enable the motors with a neutral spring."""

    def close(self) -> None:
        """Go limp (zero torque): the safe state for a foot."""

    def read(self) -> PedalSample: ...

    def write(self, cmd: PedalCommand) -> None: ...

    def limp(self) -> None:
        """Zero stiffness, zero torque, at once."""


@runtime_checkable
class LeaderArms(Protocol):
    name: str

    def connect(self) -> None:
        """Enable MIT mode with gravity compensation only."""

    def close(self) -> None:
        """Relax safely (damping only) and disable."""

    def read(self) -> LeaderSample: ...

    def write(self, cmd: LeaderCommand) -> None: ...


@runtime_checkable
class OperatorDriven(Protocol):
    """Simulated devices that an operator model (script, dashboard) pushes around."""

    def set_operator_target(
        self, pedal_rad: np.ndarray | None, arm_q_rad: np.ndarray | None, gripper_m: np.ndarray | None
    ) -> None: ...


# --------------------------------------------------------------------------- robot sensors


@dataclass(frozen=True)
class LidarRevolution:
    """One assembled 360-degree scan, as the lidar (or its simulation) delivered it."""

    t_mono_ns: int
    angles_rad: np.ndarray
    ranges_m: np.ndarray
    quality: np.ndarray


@dataclass(frozen=True)
class LidarInfo:
    mount: Pose2D
    range_min_m: float
    range_max_m: float
    rate_hz: float


@dataclass(frozen=True)
class CameraImage:
    """One captured camera image: colour (H, W, 3) uint8 or depth (H, W) uint16 millimetres.

    ``t_mono_ns`` is the capture time (for a simulated camera: the simulation state that was rendered, on
    this host's monotonic clock). A source that already encoded the image (the MuJoCo render process) gives
    ``encoding`` and ``data`` too, so the publisher does not encode it again.
    """

    camera: str
    stream: str
    t_mono_ns: int
    pixels: np.ndarray
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    T_base_camera: np.ndarray
    encoding: str = ""
    data: bytes = b""


@runtime_checkable
class LidarSource(Protocol):
    lidar_info: LidarInfo

    def poll_scan(self) -> LidarRevolution | None:
        """A newly completed revolution since the last call, or None."""


@runtime_checkable
class CameraSource(Protocol):
    camera_names: tuple[str, ...]

    def poll_images(self) -> list[CameraImage]:
        """Images captured since the last call (colour and depth per camera)."""
