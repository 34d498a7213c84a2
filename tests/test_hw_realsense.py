"""RealSense cameras through a fake pyrealsense2 with the library's pipeline API (no camera or library here).

The fake follows librealsense's behaviour where it matters to the driver: ``wait_for_frames(timeout_ms)``
blocks up to the timeout and then raises ``RuntimeError("Frame didn't arrive within N")``; ``pipeline.start``
on a serial that is not connected raises ``RuntimeError("No device connected")``; a pipeline started before an
unplug never delivers again, even after the replug (its device handle is gone), so only a new pipeline does.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest

from tripilot.shared.errors import DeviceError
from tripilot.shared.hardware.realsense import RealSenseCameras
from tripilot.shared.hardware.rig import CameraConfig


def wait_for(cond: Callable[[], object], timeout_s: float = 3.0) -> float:
    t0 = time.monotonic()
    while not cond():
        if time.monotonic() - t0 > timeout_s:
            pytest.fail(f"condition not met within {timeout_s} s")
        time.sleep(0.005)
    return time.monotonic() - t0


# --------------------------------------------------------------------------- the fake library


@dataclass
class FakeDevice:
    """One physical camera: plugged or not, streaming or stalled; each plug-in is a new device handle."""

    serial: str
    depth_scale_m: float = 0.001
    fx: float = 600.0
    plugged: bool = True
    stalled: bool = False
    generation: int = 0
    frames_made: int = 0

    def unplug(self) -> None:
        self.plugged = False
        self.generation += 1

    def replug(self) -> None:
        self.plugged = True


class _Enum:
    def __init__(self, *names: str) -> None:
        for n in names:
            setattr(self, n, n)


@dataclass
class _Intrinsics:
    fx: float
    fy: float
    ppx: float
    ppy: float
    width: int
    height: int


class _StreamProfile:
    def __init__(self, intr: _Intrinsics) -> None:
        self._intr = intr

    def as_video_stream_profile(self) -> _StreamProfile:
        return self

    def get_intrinsics(self) -> _Intrinsics:
        return self._intr


class _DepthSensor:
    def __init__(self, scale: float) -> None:
        self._scale = scale

    def get_depth_scale(self) -> float:
        return self._scale


class _ProfileDevice:
    def __init__(self, dev: FakeDevice) -> None:
        self._dev = dev

    def first_depth_sensor(self) -> _DepthSensor:
        return _DepthSensor(self._dev.depth_scale_m)

    def get_info(self, key: str) -> str:
        assert key == "serial_number"
        return self._dev.serial


class _PipelineProfile:
    def __init__(self, dev: FakeDevice, intr: _Intrinsics) -> None:
        self._dev = dev
        self._intr = intr

    def get_stream(self, stream: str) -> _StreamProfile:
        assert stream == "color"
        return _StreamProfile(self._intr)

    def get_device(self) -> _ProfileDevice:
        return _ProfileDevice(self._dev)


class _Frame:
    def __init__(self, data: np.ndarray) -> None:
        self._data = data

    def get_data(self) -> np.ndarray:
        return self._data

    def __bool__(self) -> bool:
        return True


class _Frameset:
    def __init__(self, color: np.ndarray, depth: np.ndarray | None) -> None:
        self._color = _Frame(color)
        self._depth = _Frame(depth) if depth is not None else None

    def get_color_frame(self) -> _Frame:
        return self._color

    def get_depth_frame(self) -> _Frame | None:
        return self._depth


class _Config:
    def __init__(self) -> None:
        self.serial: str | None = None
        self.streams: dict[str, tuple[int, int, str, int]] = {}

    def enable_device(self, serial: str) -> None:
        self.serial = serial

    def enable_stream(self, stream: str, width: int, height: int, fmt: str, fps: int) -> None:
        self.streams[stream] = (width, height, fmt, fps)


class _Align:
    def __init__(self, to: str) -> None:
        assert to == "color"

    def process(self, frames: _Frameset) -> _Frameset:
        return frames  # the fake's depth is generated at colour resolution already


class FakePipeline:
    def __init__(self, lib: FakeRealSense) -> None:
        self._lib = lib
        self._dev: FakeDevice | None = None
        self._generation = -1
        self._cfg: _Config | None = None
        self._next_s = 0.0
        self.waits: list[int] = []
        lib.pipelines.append(self)

    def start(self, config: _Config) -> _PipelineProfile:
        dev = self._lib.devices.get(config.serial or "")
        if dev is None or not dev.plugged:
            raise RuntimeError("No device connected")
        w, h, fmt, _fps = config.streams["color"]
        assert fmt == "rgb8"
        self._dev, self._generation, self._cfg = dev, dev.generation, config
        self._next_s = time.monotonic()
        return _PipelineProfile(dev, _Intrinsics(dev.fx, dev.fx, w / 2, h / 2, w, h))

    def wait_for_frames(self, timeout_ms: int = 5000) -> _Frameset:
        self.waits.append(timeout_ms)
        dev, cfg = self._dev, self._cfg
        if dev is None or cfg is None:
            raise RuntimeError("wait_for_frames cannot be called before start()")
        w, h, _, fps = cfg.streams["color"]
        deadline = time.monotonic() + timeout_ms / 1000.0
        while True:
            live = dev.plugged and not dev.stalled and dev.generation == self._generation
            now = time.monotonic()
            if live and now >= self._next_s:
                self._next_s = max(self._next_s + 1.0 / fps, now)
                dev.frames_made += 1
                color = np.full((h, w, 3), dev.frames_made % 256, dtype=np.uint8)
                depth = np.full((h, w), 1000, dtype=np.uint16) if "depth" in cfg.streams else None
                return _Frameset(color, depth)
            if now >= deadline:
                raise RuntimeError(f"Frame didn't arrive within {timeout_ms}")
            time.sleep(min(0.002, max(0.0, deadline - now)))

    def stop(self) -> None:
        if self._dev is None:
            raise RuntimeError("stop() cannot be called before start()")
        self._dev = None


class _DeviceList:
    def __init__(self, devs: list[FakeDevice]) -> None:
        self._devs = devs

    def __iter__(self) -> Iterator[_ProfileDevice]:
        return iter([_ProfileDevice(d) for d in self._devs])


class _Context:
    def __init__(self, lib: FakeRealSense) -> None:
        self._lib = lib

    def query_devices(self) -> _DeviceList:
        return _DeviceList([d for d in self._lib.devices.values() if d.plugged])


@dataclass
class FakeRealSense:
    """Stands in for the ``pyrealsense2`` module."""

    devices: dict[str, FakeDevice] = field(default_factory=dict)
    pipelines: list[FakePipeline] = field(default_factory=list)
    stream: Any = field(default_factory=lambda: _Enum("color", "depth"))
    format: Any = field(default_factory=lambda: _Enum("rgb8", "z16"))
    camera_info: Any = field(default_factory=lambda: _Enum("serial_number"))

    def add(self, dev: FakeDevice) -> FakeDevice:
        self.devices[dev.serial] = dev
        return dev

    def context(self) -> _Context:
        return _Context(self)

    def pipeline(self) -> FakePipeline:
        return FakePipeline(self)

    def config(self) -> _Config:
        return _Config()

    def align(self, to: str) -> _Align:
        return _Align(to)


# --------------------------------------------------------------------------- tests


def cam_cfg(**kw: Any) -> CameraConfig:
    base: dict[str, Any] = {"name": "head", "serial": "111", "width": 32, "height": 24, "fps": 60}
    base.update(kw)
    return CameraConfig(**base)


@pytest.fixture
def cams() -> Iterator[Callable[..., RealSenseCameras]]:
    made: list[RealSenseCameras] = []

    def make(lib: FakeRealSense, *configs: CameraConfig) -> RealSenseCameras:
        c = RealSenseCameras(configs, rs=lib)
        made.append(c)
        c.open()
        return c

    yield make
    for c in made:
        c.close()


def test_frames_come_with_the_profile_intrinsics_and_depth_scale(cams: Callable[..., RealSenseCameras]) -> None:
    lib = FakeRealSense()
    lib.add(FakeDevice("111", depth_scale_m=0.0001, fx=612.5))  # a D405: 0.1 mm per depth unit
    c = cams(lib, cam_cfg())
    got: list[Any] = []
    wait_for(lambda: got.extend(c.poll_images()) or len(got) >= 2)
    color = next(i for i in got if i.stream == "color")
    depth = next(i for i in got if i.stream == "depth")
    assert color.pixels.shape == (24, 32, 3) and color.fx_px == 612.5 and color.cx_px == 16.0
    assert depth.pixels.dtype == np.uint16 and int(depth.pixels[0, 0]) == 100  # 1000 units x 0.1 mm
    assert c.faults == () and lib.pipelines[0].waits[0] == 200  # the configured frame_timeout_ms


def test_capture_timeout_is_a_fault_never_a_hang(cams: Callable[..., RealSenseCameras]) -> None:
    lib = FakeRealSense()
    dev = lib.add(FakeDevice("111"))
    c = cams(lib, cam_cfg(frame_timeout_ms=50, reopen_after_s=30.0))
    wait_for(lambda: c.camera("head").frames > 3)
    dev.stalled = True  # still plugged, delivers nothing (USB bandwidth, a wedged firmware)
    wait_for(lambda: c.faults, 1.0)
    assert "no frames within 50 ms" in c.faults[0] and "Frame didn't arrive within 50" in c.faults[0]
    c.poll_images()
    t0 = time.monotonic()
    for _ in range(20):
        assert c.poll_images() == []  # the capture thread waits, not the caller
    assert time.monotonic() - t0 < 0.5
    assert c.camera("head").timeouts >= 1 and c.camera("head").reopens == 0
    dev.stalled = False
    wait_for(lambda: not c.faults, 1.0)
    wait_for(lambda: c.poll_images(), 1.0)
    t0 = time.monotonic()
    dev.stalled = True
    c.close()  # returns although wait_for_frames is blocked in the capture thread
    assert time.monotonic() - t0 < 2.5


def test_unplugged_camera_is_reopened_with_backoff(cams: Callable[..., RealSenseCameras]) -> None:
    lib = FakeRealSense()
    dev = lib.add(FakeDevice("111"))
    c = cams(lib, cam_cfg(frame_timeout_ms=30, reopen_after_s=0.1))
    cam = c.camera("head")
    wait_for(lambda: cam.frames > 3)
    dev.unplug()
    wait_for(lambda: c.faults, 1.0)
    wait_for(lambda: cam.reopen_attempts >= 3, 3.0)  # tries again, further and further apart
    assert cam.pipeline is None and "reopening 111 with backoff" in c.faults[0]
    frames_before = cam.frames
    dev.replug()  # the old pipeline's device handle is dead: only a new pipeline delivers
    wait_for(lambda: cam.frames > frames_before + 2, 5.0)
    assert cam.reopens == 1 and not c.faults and len(lib.pipelines) >= 2
    assert c.poll_images()


def test_missing_required_camera_is_an_error_and_an_optional_one_is_left_out() -> None:
    lib = FakeRealSense()
    lib.add(FakeDevice("111"))
    with pytest.raises(DeviceError, match="serial 222 not found"):
        RealSenseCameras((cam_cfg(serial="222"),), rs=lib).open()
    c = RealSenseCameras((cam_cfg(), cam_cfg(name="left_wrist", serial="222", required=False)), rs=lib)
    c.open()
    try:
        assert c.camera_names == ("head",) and c.absent == ("left_wrist",)
    finally:
        c.close()


def test_a_camera_that_fails_to_start_names_the_mode() -> None:
    lib = FakeRealSense()
    lib.add(FakeDevice("111"))

    class Refusing(FakePipeline):
        def start(self, config: Any) -> Any:
            raise RuntimeError("Couldn't resolve requests")

    lib_pipeline = lib.pipeline
    lib.pipeline = lambda: Refusing(lib)  # type: ignore[method-assign]
    try:
        with pytest.raises(DeviceError, match=r"cannot start 32x24 at 60 Hz.*Couldn't resolve requests"):
            RealSenseCameras((cam_cfg(),), rs=lib).open()
    finally:
        lib.pipeline = lib_pipeline  # type: ignore[method-assign]
