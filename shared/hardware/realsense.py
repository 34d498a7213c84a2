"""Intel RealSense cameras (D435 head, D405 wrists) as a camera source: colour plus depth aligned to colour.

pyrealsense2 is an optional extra (``pip install 'tripilot-ff[realsense]'``) and
is imported only inside :meth:`RealSenseCameras.open`. Each camera is opened by
serial number with colour (rgb8) and depth (z16) at the configured size and
rate; depth is aligned to colour in librealsense, so both images share the
colour stream's intrinsics, which are read from its stream profile. The
extrinsics come from the rig config (``parent``, ``xyz_m``, ``rpy_rad``); wrist
cameras ride on the gripper, so their pose in the base frame is the parent's
pose at capture time (``parent_pose``) times the configured mount.

A capture thread per camera waits for frames with a timeout, so a camera that
stops delivering is a fault, never a hang. After ``reopen_after_s`` without a
frame (an unplugged cable: librealsense's pipeline does not come back by itself
on the old device handle) the thread stops the pipeline and reopens the camera
by serial, with backoff (0.25 s doubling to 5 s), until it delivers again; the
fault stays listed meanwhile. A missing camera (or a missing pyrealsense2) is a
clear :class:`DeviceError` if ``required``; otherwise that camera is left out
and logged once (degraded mode).

``RealSenseCameras(..., rs=module)`` injects the pyrealsense2 module (tests use a
fake with the same pipeline API where no camera or library exists).

Depth units: librealsense reports raw z16 values times the sensor's depth
scale. The D435 defaults to 1 mm per unit, the D405 to 0.1 mm, so the raw value
is rescaled to the uint16 millimetres :class:`CameraImage` carries.
"""

from __future__ import annotations

import contextlib
import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..devices import CameraImage
from ..errors import ConfigError, DeviceError
from .rig import CameraConfig

log = logging.getLogger(__name__)

INSTALL_HINT = "pip install 'tripilot-ff[realsense]' (pyrealsense2; on ARM build librealsense with its Python binding)"
#: Backoff between attempts to reopen a camera that stopped delivering (doubling from the first to the second).
REOPEN_BACKOFF_S = (0.25, 5.0)


# --------------------------------------------------------------------------- pure helpers


def rpy_to_matrix(rpy_rad: Sequence[float]) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll), the URDF convention the rig config uses."""
    r, p, y = (float(v) for v in rpy_rad)
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def mount_transform(cfg: CameraConfig) -> np.ndarray:
    """The camera's OpenCV-convention pose in its parent frame, from the config."""
    T = np.eye(4)
    T[:3, :3] = rpy_to_matrix(cfg.rpy_rad)
    T[:3, 3] = cfg.xyz_m
    return T


def depth_to_mm(raw: np.ndarray, depth_scale_m: float) -> np.ndarray:
    """Raw z16 depth times the sensor's scale, as uint16 millimetres (0 stays 0 = no depth; saturates at 65.535 m)."""
    if raw.ndim != 2:
        raise ValueError(f"depth must be 2-D, got shape {raw.shape}")
    if not depth_scale_m > 0:
        raise ValueError(f"depth scale must be positive, got {depth_scale_m}")
    if abs(depth_scale_m - 0.001) < 1e-9:
        return np.ascontiguousarray(raw, dtype=np.uint16)
    mm = np.rint(raw.astype(np.float64) * (depth_scale_m * 1000.0))
    return np.clip(mm, 0, 0xFFFF).astype(np.uint16)


def color_to_rgb(data: np.ndarray, fmt: str) -> np.ndarray:
    """A colour frame as (H, W, 3) uint8 RGB: rgb8 passes through, bgr8 is flipped, rgba8/bgra8 drop alpha."""
    if data.ndim != 3 or data.dtype != np.uint8:
        raise ValueError(f"colour frame must be (H, W, C) uint8, got {data.shape} {data.dtype}")
    conv: dict[str, Callable[[np.ndarray], np.ndarray]] = {
        "rgb8": lambda a: a,
        "bgr8": lambda a: a[:, :, ::-1],
        "rgba8": lambda a: a[:, :, :3],
        "bgra8": lambda a: a[:, :, 2::-1],
    }
    fn = conv.get(fmt)
    if fn is None:
        raise ValueError(f"unsupported colour format {fmt!r}; known: {', '.join(conv)}")
    out = fn(data)
    if out.shape[2] != 3:
        raise ValueError(f"colour format {fmt} needs 3 or 4 channels, got {data.shape[2]}")
    return np.ascontiguousarray(out)


@dataclass(frozen=True)
class Intrinsics:
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    width: int
    height: int


#: A device stamp further than this from the arrival time is not trusted (clock domain confusion).
MAX_CAPTURE_AGE_NS = 200_000_000


def capture_mono_ns(frames: Any, now_mono_ns: int | None = None, now_wall_ns: int | None = None) -> int:
    """The capture time of a frameset on this host's monotonic clock.

    librealsense stamps frames in milliseconds; in the global-time and system-time domains that is
    this host's wall clock, so the capture moment is "now" minus how long ago that was. Any other
    domain (the camera's own hardware clock), a missing stamp or an implausible one falls back to
    the arrival time, which is late by the USB transfer (a few ms).
    """
    mono = time.monotonic_ns() if now_mono_ns is None else now_mono_ns
    wall = time.time_ns() if now_wall_ns is None else now_wall_ns
    try:
        domain = str(frames.get_frame_timestamp_domain()).rsplit(".", 1)[-1]
        ts_ms = float(frames.get_timestamp())
    except (AttributeError, RuntimeError, TypeError, ValueError):
        return mono
    if domain not in ("global_time", "system_time"):
        return mono
    age_ns = wall - int(ts_ms * 1e6)
    if not 0 <= age_ns <= MAX_CAPTURE_AGE_NS:
        return mono
    return mono - age_ns


def frames_to_images(
    name: str,
    t_mono_ns: int,
    color: np.ndarray | None,
    color_format: str,
    depth_raw: np.ndarray | None,
    depth_scale_m: float,
    intr: Intrinsics,
    T_base_camera: np.ndarray,
) -> list[CameraImage]:
    """One capture (colour, depth aligned to colour) as CameraImages with the colour intrinsics."""
    out: list[CameraImage] = []
    T = np.asarray(T_base_camera, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError("T_base_camera must be 4x4")

    def image(stream: str, pixels: np.ndarray) -> CameraImage:
        img: CameraImage = CameraImage(
            camera=name,
            stream=stream,
            t_mono_ns=t_mono_ns,
            pixels=pixels,
            fx_px=intr.fx_px,
            fy_px=intr.fy_px,
            cx_px=intr.cx_px,
            cy_px=intr.cy_px,
            T_base_camera=T,
        )
        return img

    if color is not None:
        rgb = color_to_rgb(color, color_format)
        if rgb.shape[:2] != (intr.height, intr.width):
            raise ValueError(
                f"camera {name}: colour {rgb.shape[:2]} does not match intrinsics {(intr.height, intr.width)}"
            )
        out.append(image("color", rgb))
    if depth_raw is not None:
        mm = depth_to_mm(depth_raw, depth_scale_m)
        if mm.shape != (intr.height, intr.width):
            raise ValueError(f"camera {name}: depth {mm.shape} is not aligned to colour {(intr.height, intr.width)}")
        out.append(image("depth", mm))
    return out


@dataclass(frozen=True)
class CameraMatch:
    """Which configured cameras are connected: matched serials, missing required, missing optional."""

    serials: dict[str, str]
    missing_required: tuple[str, ...]
    missing_optional: tuple[str, ...]
    problems: tuple[str, ...]


def match_cameras(configs: Sequence[CameraConfig], connected: Sequence[str]) -> CameraMatch:
    """Match configs to connected serial numbers; '' takes the only connected camera nobody else claimed."""
    serials: dict[str, str] = {}
    missing_req: list[str] = []
    missing_opt: list[str] = []
    problems: list[str] = []
    claimed = {c.serial for c in configs if c.serial}
    free = [s for s in connected if s not in claimed]
    have = ", ".join(connected) or "none"
    for cfg in configs:
        if cfg.serial:
            if cfg.serial in connected:
                serials[cfg.name] = cfg.serial
                continue
            problems.append(
                f"camera {cfg.name}: serial {cfg.serial} not found (connected: {have}); check the "
                "USB 3 cable and `rs-enumerate-devices`, or fix robot.cameras serial"
            )
        elif len(free) == 1:
            serials[cfg.name] = free.pop()
            continue
        else:
            problems.append(
                f"camera {cfg.name}: serial is empty and {len(free)} unclaimed cameras are connected "
                f"({', '.join(free) or 'none'}): set robot.cameras serial"
            )
        (missing_req if cfg.required else missing_opt).append(cfg.name)
    return CameraMatch(serials, tuple(missing_req), tuple(missing_opt), tuple(problems))


def import_pyrealsense2() -> Any:
    """pyrealsense2, or DeviceError naming the install command."""
    try:
        import pyrealsense2 as rs
    except ImportError as exc:
        raise DeviceError(f"RealSense: pyrealsense2 is not installed ({exc}): {INSTALL_HINT}") from None
    return rs


def connected_serials(rs: Any) -> list[str]:
    """Serial numbers of the RealSense devices librealsense sees."""
    ctx = rs.context()
    return [str(d.get_info(rs.camera_info.serial_number)) for d in ctx.query_devices()]


# --------------------------------------------------------------------------- cameras


ParentPose = Callable[[str], np.ndarray]


class _Camera:
    """One opened camera: pipeline, align, intrinsics, depth scale, capture thread (with reopen), latest capture."""

    def __init__(self, rs: Any, cfg: CameraConfig, serial: str, parent_pose: ParentPose | None) -> None:
        self.cfg = cfg
        self.serial = serial
        self._rs = rs
        self._parent_pose = parent_pose
        self._mount = mount_transform(cfg)
        self.pipeline: Any = None
        self.align: Any = None
        self.intrinsics = Intrinsics(0.0, 0.0, 0.0, 0.0, cfg.width, cfg.height)
        self.depth_scale_m = 0.001
        self._start()
        self.latest: list[CameraImage] = []
        self.fault = ""
        self.frames = 0
        self.timeouts = 0
        self.reopens = 0
        self.reopen_attempts = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._capture, name=f"rs-{cfg.name}", daemon=True)
        self._thread.start()

    def _start(self) -> None:
        """Start a pipeline on this serial (colour, and depth if configured); read intrinsics and depth scale."""
        rs, cfg, serial = self._rs, self.cfg, self.serial
        pipeline = rs.pipeline()
        config = rs.config()
        config.enable_device(serial)
        config.enable_stream(rs.stream.color, cfg.width, cfg.height, rs.format.rgb8, cfg.fps)
        if cfg.depth:
            config.enable_stream(rs.stream.depth, cfg.width, cfg.height, rs.format.z16, cfg.fps)
        try:
            profile = pipeline.start(config)
        except RuntimeError as exc:
            raise DeviceError(
                f"camera {cfg.name} ({serial}): cannot start {cfg.width}x{cfg.height} at {cfg.fps} Hz "
                f"({exc}); check that {cfg.model.upper()} supports this mode (rs-enumerate-devices -c) "
                "and is on a USB 3 port"
            ) from None
        vsp = profile.get_stream(rs.stream.color).as_video_stream_profile()
        i = vsp.get_intrinsics()
        self.intrinsics = Intrinsics(float(i.fx), float(i.fy), float(i.ppx), float(i.ppy), int(i.width), int(i.height))
        self.depth_scale_m = 0.001
        if cfg.depth:
            self.depth_scale_m = float(profile.get_device().first_depth_sensor().get_depth_scale())
        self.align = rs.align(rs.stream.color) if cfg.depth else None
        self.pipeline = pipeline

    def _T_base_camera(self) -> np.ndarray:  # noqa: N802 (frame notation)
        if self.cfg.parent == "base" or self._parent_pose is None:
            return self._mount
        out: np.ndarray = self._parent_pose(self.cfg.parent) @ self._mount
        return out

    def _set_fault(self, text: str) -> None:
        if text != self.fault:
            log.warning("%s", text)
        self.fault = text

    def _drop_pipeline(self) -> None:
        pipeline, self.pipeline = self.pipeline, None
        if pipeline is not None:
            with contextlib.suppress(RuntimeError):
                pipeline.stop()

    def _reopen(self) -> bool:
        """One attempt to get the camera back; True when it streams again."""
        self.reopen_attempts += 1
        name = self.cfg.name
        try:
            if self.serial not in connected_serials(self._rs):
                raise DeviceError("not connected")
            self._start()
        except (DeviceError, RuntimeError) as exc:
            self._drop_pipeline()
            self._set_fault(f"camera {name}: not delivering; reopening {self.serial} with backoff ({exc})")
            return False
        self.reopens += 1
        log.info("camera %s: reopened %s (reopen %d)", name, self.serial, self.reopens)
        return True

    def _capture(self) -> None:
        last_frame_s = time.monotonic()
        backoff = REOPEN_BACKOFF_S[0]
        next_reopen_s = 0.0
        while not self._stop.is_set():
            if self.pipeline is None:
                now = time.monotonic()
                if now < next_reopen_s:
                    self._stop.wait(min(next_reopen_s - now, 0.05))
                    continue
                if self._reopen():
                    backoff = REOPEN_BACKOFF_S[0]
                    last_frame_s = time.monotonic()
                else:
                    next_reopen_s = time.monotonic() + backoff
                    backoff = min(2.0 * backoff, REOPEN_BACKOFF_S[1])
                continue
            try:
                frames = self.pipeline.wait_for_frames(self.cfg.frame_timeout_ms)
            except RuntimeError as exc:
                self.timeouts += 1
                self._set_fault(f"camera {self.cfg.name}: no frames within {self.cfg.frame_timeout_ms} ms ({exc})")
                silent_s = time.monotonic() - last_frame_s
                if silent_s >= self.cfg.reopen_after_s:
                    log.warning(
                        "camera %s: no frames for %.1f s (unplugged?): closing its pipeline to reopen it",
                        self.cfg.name,
                        silent_s,
                    )
                    self._drop_pipeline()
                    next_reopen_s = time.monotonic()
                continue
            last_frame_s = time.monotonic()
            t_ns = capture_mono_ns(frames)
            if self.align is not None:
                frames = self.align.process(frames)
            color = frames.get_color_frame()
            depth = frames.get_depth_frame() if self.cfg.depth else None
            try:
                images = frames_to_images(
                    self.cfg.name,
                    t_ns,
                    np.asanyarray(color.get_data()) if color else None,
                    "rgb8",
                    np.asanyarray(depth.get_data()) if depth else None,
                    self.depth_scale_m,
                    self.intrinsics,
                    self._T_base_camera(),
                )
            except ValueError as exc:
                self.fault = f"camera {self.cfg.name}: bad frame ({exc})"
                continue
            if self.fault:
                log.info("camera %s: frames again", self.cfg.name)
            self.fault = ""
            with self._lock:
                self.latest = images
                self.frames += 1

    def take(self) -> list[CameraImage]:
        with self._lock:
            out, self.latest = self.latest, []
        return out

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0 + self.cfg.frame_timeout_ms / 1000.0)
        self._drop_pipeline()


class RealSenseCameras:
    """The rig's RealSense cameras as a :class:`~tripilot.services.robot.backend.CameraSource`.

    ``parent_pose(parent)`` returns the 4x4 pose of ``left_gripper``/``right_gripper``
    in the base frame now; it is required when a camera's parent is not ``base``.
    """

    def __init__(
        self, configs: Sequence[CameraConfig], *, parent_pose: ParentPose | None = None, rs: Any = None
    ) -> None:
        names = [c.name for c in configs]
        if len(set(names)) != len(names):
            raise ConfigError(f"cameras: names must be unique, got {names}")
        for c in configs:
            if c.parent != "base" and parent_pose is None:
                raise ConfigError(f"camera {c.name}: parent {c.parent!r} moves; a parent_pose provider is needed")
        self.configs = tuple(configs)
        self._parent_pose = parent_pose
        self._rs = rs
        self._cams: dict[str, _Camera] = {}
        self.absent: tuple[str, ...] = ()
        self.camera_names: tuple[str, ...] = ()

    def open(self) -> None:
        """Find and start every configured camera; raise for a missing required one, log the optional ones."""
        if not self.configs:
            return
        try:
            rs = self._rs if self._rs is not None else import_pyrealsense2()
        except DeviceError as exc:
            required = [c.name for c in self.configs if c.required]
            if required:
                raise DeviceError(
                    f"{exc}; cameras {', '.join(required)} are required (or set required = false)"
                ) from None
            self.absent = tuple(c.name for c in self.configs)
            log.warning(
                "RealSense: pyrealsense2 missing; running without cameras %s (all optional)", ", ".join(self.absent)
            )
            return
        match = match_cameras(self.configs, connected_serials(rs))
        if match.missing_required:
            raise DeviceError("; ".join(match.problems))
        for problem in match.problems:
            log.warning("%s; it is optional, so running without it", problem)
        self.absent = match.missing_optional
        try:
            for cfg in self.configs:
                serial = match.serials.get(cfg.name)
                if serial is None:
                    continue
                try:
                    self._cams[cfg.name] = _Camera(rs, cfg, serial, self._parent_pose)
                except DeviceError as exc:
                    if cfg.required:
                        raise
                    log.warning("%s; it is optional, so running without it", exc)
                    self.absent = (*self.absent, cfg.name)
                    continue
                log.info(
                    "camera %s: %s %s at %dx%d %d Hz, depth scale %.4g m",
                    cfg.name,
                    cfg.model.upper(),
                    serial,
                    cfg.width,
                    cfg.height,
                    cfg.fps,
                    self._cams[cfg.name].depth_scale_m,
                )
        except Exception:
            self.close()
            raise
        self.camera_names = tuple(self._cams)

    def poll_images(self) -> list[CameraImage]:
        out: list[CameraImage] = []
        for cam in self._cams.values():
            out.extend(cam.take())
        return out

    @property
    def faults(self) -> tuple[str, ...]:
        return tuple(c.fault for c in self._cams.values() if c.fault)

    def camera(self, name: str) -> _Camera:
        """One opened camera (its counters: frames, timeouts, reopens, reopen_attempts)."""
        return self._cams[name]

    def close(self) -> None:
        cams, self._cams = self._cams, {}
        for cam in cams.values():
            cam.close()
        self.camera_names = ()
