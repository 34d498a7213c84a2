"""The calibration file: versioned JSON, typed and validated on load (msgspec), tied to one robot description.

::

    {
      "format": "tripilot-calibration", "version": 1,
      "created_utc": "2026-12-17T19:00:00Z", "source": "sim",
      "description_id": "sha256:...",             # refused if the robot's description differs
      "board": {"squares_x": 7, ...},
      "cameras": {
        "head":       {"parent": "base",              "T_parent_camera": [[...4x4...]], "std_mm": 0.3, ...},
        "left_wrist": {"parent": "left_gripper_base", "T_parent_camera": [[...]], ...}
      },
      "joint_offsets_rad": {"left": [6 values]},  # only when estimating them improved the residual
      "quality": {"rms_mm": 0.4, "rms_deg": 0.05, "reduced_chi2": 1.1, "n_poses": 10, ...}
    }

Camera poses use OpenCV axes (x right, y down, z forward). A head camera's
``T_parent_camera`` is its pose in the base frame; a wrist camera's is its pose in its
gripper base link, so its base-frame pose is forward kinematics times it
(:meth:`CalibrationFile.T_base_camera`).
"""

from __future__ import annotations

import datetime as dt
import math
from pathlib import Path
from typing import Literal

import msgspec
import numpy as np

from ..description import description_id
from ..errors import CalibrationError, ConfigError
from .solver import camera_side, gripper_pose

FORMAT = "tripilot-calibration"
VERSION = 1


class CameraCalibration(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    parent: str
    T_parent_camera: list[list[float]]
    std_mm: float
    std_deg: float
    rms_mm: float
    rms_deg: float
    n_used: int

    def matrix(self) -> np.ndarray:
        return np.asarray(self.T_parent_camera, dtype=np.float64)


class Quality(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    rms_mm: float
    rms_deg: float
    reduced_chi2: float
    n_poses: int
    n_edges: int
    n_rejected: int
    joint_offsets: str = ""


class CalibrationFile(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    format: str
    version: int
    created_utc: str
    source: Literal["sim", "hardware", "manual"]
    description_id: str
    board: dict[str, float | int | str]
    cameras: dict[str, CameraCalibration]
    quality: Quality
    joint_offsets_rad: dict[str, list[float]] = msgspec.field(default_factory=dict)

    def age_days(self, now: dt.datetime | None = None) -> float:
        created = dt.datetime.fromisoformat(self.created_utc.replace("Z", "+00:00"))
        now = now or dt.datetime.now(dt.UTC)
        return (now - created).total_seconds() / 86400.0

    def T_base_camera(self, camera: str, arm_q_rad: np.ndarray | None = None) -> np.ndarray:  # noqa: N802
        """A camera's pose in the base frame: the head's as calibrated, a wrist's through FK of ``arm_q_rad``."""
        cal = self.cameras.get(camera)
        if cal is None:
            raise KeyError(camera)
        side = camera_side(camera)
        if not side:
            return cal.matrix()
        if arm_q_rad is None:
            raise ValueError(f"camera {camera!r} rides on an arm: pass that arm's joint angles")
        q = np.asarray(arm_q_rad, dtype=np.float64)
        off = self.joint_offsets_rad.get(side)
        if off is not None:
            q = q + np.asarray(off, dtype=np.float64)
        out: np.ndarray = gripper_pose(side, q) @ cal.matrix()
        return out


def _check_T(name: str, T: np.ndarray) -> None:  # noqa: N802 (frame notation)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise CalibrationError(f"camera {name}: T_parent_camera must be a finite 4x4 matrix")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or not math.isclose(float(np.linalg.det(R)), 1.0, abs_tol=1e-6):
        raise CalibrationError(f"camera {name}: T_parent_camera's rotation is not a rotation")
    if not np.allclose(T[3], (0.0, 0.0, 0.0, 1.0)):
        raise CalibrationError(f"camera {name}: T_parent_camera's last row must be 0 0 0 1")


def save(cal: CalibrationFile, path: str | Path) -> Path:
    """Write atomically (a crash never leaves half a file where the robot reads it)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_suffix(p.suffix + ".tmp")
    tmp.write_bytes(msgspec.json.format(msgspec.json.encode(cal), indent=2) + b"\n")
    tmp.replace(p)
    return p


def load(path: str | Path, *, expect_description: str | None = None) -> CalibrationFile:
    """Read and validate a calibration file; refuse one for another robot description or format version."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"calibration file {p} does not exist (write one with `tripilot calibrate`)")
    try:
        cal = msgspec.json.decode(p.read_bytes(), type=CalibrationFile)
    except (msgspec.ValidationError, msgspec.DecodeError) as exc:
        raise CalibrationError(f"calibration file {p} is not a valid calibration: {exc}") from None
    if cal.format != FORMAT:
        raise CalibrationError(f"calibration file {p}: format {cal.format!r} is not {FORMAT!r}")
    if cal.version != VERSION:
        raise CalibrationError(
            f"calibration file {p}: version {cal.version}, this build reads version {VERSION}; recalibrate"
        )
    want = description_id() if expect_description is None else expect_description
    if cal.description_id != want:
        raise CalibrationError(
            f"calibration file {p} was solved for robot description {cal.description_id}, this robot's is {want} "
            "(its kinematics, arm mounts or camera parents changed); recalibrate with `tripilot calibrate`"
        )
    for name, c in cal.cameras.items():
        _check_T(name, c.matrix())
        try:
            side = camera_side(name)
        except ConfigError:
            raise CalibrationError(f"calibration file {p}: unknown camera {name!r}") from None
        want_parent = f"{side}_gripper_base" if side else "base"
        if c.parent != want_parent:
            raise CalibrationError(f"calibration file {p}: camera {name}'s parent is {c.parent!r}, not {want_parent!r}")
    return cal


def now_utc() -> str:
    return dt.datetime.now(dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


class LiveExtrinsics:
    """Camera poses from a calibration, with wrist cameras through FK of the joints measured at capture time.

    The robot records each measured arm state (:meth:`record`); a frame's wrist pose uses the
    state nearest its capture stamp, so a moving arm does not smear a frame's pose by a
    publish period. Cameras the file does not cover keep the pose their source reported.
    """

    def __init__(self, cal: CalibrationFile, history: int = 64) -> None:
        self.cal = cal
        self._t = np.zeros(history, dtype=np.int64)
        self._q = np.zeros((history, 12))
        self._n = 0
        self._i = 0

    def record(self, t_mono_ns: int, arm_q_rad: np.ndarray) -> None:
        """One measured state: 12 joint angles, left arm's six then the right's."""
        self._t[self._i] = t_mono_ns
        self._q[self._i] = arm_q_rad
        self._i = (self._i + 1) % len(self._t)
        self._n = min(self._n + 1, len(self._t))

    def T_base_camera(self, camera: str, t_mono_ns: int, reported: np.ndarray) -> np.ndarray:  # noqa: N802
        if camera not in self.cal.cameras:
            return reported
        side = camera_side(camera)
        if not side:
            return self.cal.T_base_camera(camera)
        if self._n == 0:
            return reported
        k = int(np.argmin(np.abs(self._t[: self._n] - t_mono_ns)))
        q = self._q[k, :6] if side == "left" else self._q[k, 6:]
        return self.cal.T_base_camera(camera, q)
