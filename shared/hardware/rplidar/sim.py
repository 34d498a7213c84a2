"""Simulated SLAMTEC C1 firmware on a pseudo-terminal, speaking the same bytes as the real lidar.

:class:`SimC1` opens a pty, puts a stable symlink to its slave side at
:attr:`SimC1.port` (like a udev rule gives the real lidar ``/dev/rplidar``), and
answers the driver exactly as §4 of hardware-protocols.md describes: GET_INFO
(model 0x41, a C1M1), GET_HEALTH, GET_SAMPLERATE, GET_ACC_BOARD_FLAG,
GET_LIDAR_CONF (scan modes "Standard" and, optionally, "DenseBoost"),
SET_MOTOR_PWM, SCAN, EXPRESS_SCAN, STOP and RESET. Scans stream in real time:
``points_per_revolution`` nodes per turn at ``rate_hz`` (500 at 10 Hz: the C1's
5 kHz), ray-cast against a 2-D world of wall segments from the lidar's pose.

Behaviours that are our assumptions, not documented facts: the motor spins up in
``spin_up_s`` after SET_MOTOR_PWM; a health error stops the scan data; RESET
stops the motor and prints a short text banner (as RPLIDARs do after a reset);
bytes written while nobody reads the port are lost, like a UART overrun.

Fault injection: :meth:`inject_bad_checkbits`, :meth:`inject_dropped_bytes`,
:meth:`inject_garbage`, :meth:`set_health`, :meth:`stall`, :meth:`unplug` and
:meth:`replug` (a new pty behind the same symlink, like a USB replug).
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import logging
import math
import os
import select
import struct
import tempfile
import threading
import time
import tty
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from . import protocol as p

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Segment:
    """A wall segment in the world frame."""

    x0_m: float
    y0_m: float
    x1_m: float
    y1_m: float


def box_segments(cx_m: float, cy_m: float, sx_m: float, sy_m: float) -> tuple[Segment, ...]:
    """The four sides of an axis-aligned box centred at (cx, cy) with side lengths (sx, sy)."""
    x0, x1, y0, y1 = cx_m - sx_m / 2, cx_m + sx_m / 2, cy_m - sy_m / 2, cy_m + sy_m / 2
    return (Segment(x0, y0, x1, y0), Segment(x1, y0, x1, y1), Segment(x1, y1, x0, y1), Segment(x0, y1, x0, y0))


def room_world(
    length_m: float = 5.0, width_m: float = 4.0, boxes: Sequence[tuple[float, float, float, float]] | None = None
) -> tuple[Segment, ...]:
    """A closed room with its corner at the origin (x along the length), plus boxes (cx, cy, sx, sy).

    The default is a 5 m x 4 m room with two boxes; the robot starts at its centre.
    """
    walls = box_segments(length_m / 2, width_m / 2, length_m, width_m)
    if boxes is None:
        boxes = ((4.0, 2.0, 0.4, 0.6), (1.2, 0.8, 0.5, 0.5))
    out = list(walls)
    for b in boxes:
        out.extend(box_segments(*b))
    return tuple(out)


def raycast(world: Sequence[Segment], x_m: float, y_m: float, angles_rad: np.ndarray, max_range_m: float) -> np.ndarray:
    """Distance to the nearest segment along each world-frame angle; inf where nothing is within range."""
    seg = np.asarray([(s.x0_m, s.y0_m, s.x1_m, s.y1_m) for s in world], dtype=np.float64)
    if seg.size == 0:
        return np.full(angles_rad.shape, np.inf)
    dx, dy = np.cos(angles_rad)[:, None], np.sin(angles_rad)[:, None]
    ax, ay = seg[None, :, 0] - x_m, seg[None, :, 1] - y_m
    ex, ey = seg[None, :, 2] - seg[None, :, 0], seg[None, :, 3] - seg[None, :, 1]
    denom = dx * ey - dy * ex
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (ax * ey - ay * ex) / denom  # along the ray
        u = (ax * dy - ay * dx) / denom  # along the segment
    hit = (np.abs(denom) > 1e-12) & (t > 0) & (u >= 0) & (u <= 1)
    t = np.where(hit, t, np.inf)
    r: np.ndarray = t.min(axis=1)
    r[r > max_range_m] = np.inf
    return r


@dataclass(frozen=True)
class SimC1Config:
    model: int = 0x41
    firmware: tuple[int, int] = (1, 2)
    hardware: int = 18
    serial: bytes = bytes.fromhex("C1C1C1C1000000000000000000000001")
    rate_hz: float = 10.0
    points_per_revolution: int = 500
    range_min_m: float = 0.05
    range_max_m: float = 12.0
    noise_m: float = 0.003
    quality: int = 47
    #: Direction the device angle grows, seen from above; must match LidarConfig.angle_direction.
    angle_direction: Literal["cw", "ccw"] = "cw"
    #: GET_ACC_BOARD_FLAG motor-control bit: True means the motor obeys SET_MOTOR_PWM (else it always spins).
    pwm_motor_control: bool = True
    offer_dense_mode: bool = True
    spin_up_s: float = 0.15
    seed: int = 1


_STANDARD_MODE = 0
_DENSE_MODE = 1
_BANNER = b"RP LIDAR C1 (sim)\r\nReady.\r\n"


class SimC1:
    """The C1's firmware on a pty. ``pose`` is the lidar's (x, y, yaw) in the world, or a callable returning it."""

    def __init__(
        self,
        world: Sequence[Segment] | None = None,
        pose: tuple[float, float, float] | Callable[[], tuple[float, float, float]] = (2.5, 2.0, 0.0),
        config: SimC1Config | None = None,
        *,
        link_dir: str | Path | None = None,
    ) -> None:
        self.cfg = config or SimC1Config()
        self.world = tuple(world) if world is not None else room_world()
        self._pose = pose
        self._rng = np.random.default_rng(self.cfg.seed)
        self._own_dir = link_dir is None
        self._dir = Path(link_dir) if link_dir is not None else Path(tempfile.mkdtemp(prefix="simc1-"))
        self.port = str(self._dir / "rplidar")
        self.requests: Counter[int] = Counter()
        self.dropped_tx_bytes = 0
        self._lock = threading.Lock()
        self._master = -1
        self._slave = -1
        self._rx = bytearray()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._plugged = False
        # Device state.
        self._scan: Literal["", "standard", "dense"] = ""
        self._motor_on_at: float | None = None if self.cfg.pwm_motor_control else 0.0
        self.motor_pwm = 0
        self._health = p.DeviceHealth(0, 0)
        self._stalled = False
        self._stall_clears_on_scan = True
        self._bad_checkbits = 0
        self._drop_bytes = 0
        self._garbage = 0
        self._pending_out = bytearray()
        # Scan generation.
        self._t_next = 0.0
        self._rev_ranges_mm: np.ndarray = np.zeros(0)
        self._rev_angles: np.ndarray = np.zeros(0)
        self._rev_idx = 0
        self._first_capsule = True
        #: Revolutions begun streaming: the rate the firmware really kept, which a starved host slows.
        self.revolutions = 0
        self._capsule: list[float] = []
        self._capsule_start_deg = 0.0

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> SimC1:
        self._open_pty()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="sim-c1", daemon=True)
        self._thread.start()
        log.info("simulated C1 on %s", self.port)
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self._close_pty()
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.port)
        if self._own_dir:
            with contextlib.suppress(OSError):
                self._dir.rmdir()

    def __enter__(self) -> SimC1:
        return self.start()

    def __exit__(self, *_exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ fault injection

    def inject_bad_checkbits(self, count: int) -> None:
        """The next ``count`` nodes go out with their check bit cleared."""
        with self._lock:
            self._bad_checkbits += count

    def inject_dropped_bytes(self, count: int) -> None:
        """Drop one byte from each of the next ``count`` chunks written (a UART overrun)."""
        with self._lock:
            self._drop_bytes += count

    def inject_garbage(self, nbytes: int) -> None:
        """Insert a burst of random bytes into the stream (line noise)."""
        with self._lock:
            self._garbage += nbytes

    def set_health(self, status: int, error_code: int = 0) -> None:
        """What GET_HEALTH answers: 0 OK, 1 warning, 2 error (an error also stops scan data)."""
        with self._lock:
            self._health = p.DeviceHealth(status, error_code)

    def stall(self, on: bool = True, *, clears_on_scan: bool = True) -> None:
        """Stop streaming while the scan nominally runs; by default a new SCAN request clears it."""
        with self._lock:
            self._stalled = on
            self._stall_clears_on_scan = clears_on_scan

    def unplug(self) -> None:
        """Close the pty under the driver (the USB cable pulled); the symlink goes away."""
        with self._lock:
            self._close_pty()
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.port)
            self._scan = ""
            if self.cfg.pwm_motor_control:
                self._motor_on_at = None
                self.motor_pwm = 0
        log.info("simulated C1 unplugged")

    def replug(self) -> None:
        """A fresh pty behind the same symlink, in power-on state."""
        with self._lock:
            self._open_pty()
        log.info("simulated C1 replugged on %s", self.port)

    @property
    def scanning(self) -> str:
        return self._scan

    @property
    def plugged(self) -> bool:
        return self._plugged

    # ------------------------------------------------------------------ pty

    def _open_pty(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)
        flags = fcntl.fcntl(master, fcntl.F_GETFL)
        fcntl.fcntl(master, fcntl.F_SETFL, flags | os.O_NONBLOCK)
        self._master, self._slave = master, slave
        tmp = self.port + ".tmp"
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        os.symlink(os.ttyname(slave), tmp)
        os.replace(tmp, self.port)
        self._rx.clear()
        self._plugged = True

    def _close_pty(self) -> None:
        for fd in (self._master, self._slave):
            if fd >= 0:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._master = self._slave = -1
        self._plugged = False

    def _write(self, data: bytes) -> None:
        if self._master < 0 or not data:
            return
        try:
            n = os.write(self._master, data)
        except OSError as exc:
            if exc.errno in (errno.EAGAIN, errno.EIO):
                self.dropped_tx_bytes += len(data)
                return
            raise
        self.dropped_tx_bytes += len(data) - n

    # ------------------------------------------------------------------ main loop

    def _run(self) -> None:
        while not self._stop.is_set():
            with self._lock:
                fd = self._master
            if fd < 0:
                self._stop.wait(0.01)
                continue
            try:
                ready, _, _ = select.select([fd], [], [], 0.004)
            except (OSError, ValueError):
                continue
            with self._lock:
                if self._master != fd:
                    continue
                if ready:
                    try:
                        chunk = os.read(fd, 4096)
                    except OSError:
                        chunk = b""
                    if chunk:
                        self._rx += chunk
                        for req in p.decode_requests(self._rx):
                            self._handle(req)
                self._stream(time.monotonic())

    def _handle(self, req: p.Request) -> None:
        self.requests[req.cmd] += 1
        handler = _HANDLERS.get(req.cmd)
        if handler is not None:
            handler(self, req.payload)

    def _answer(self, data_type: int, payload: bytes, *, loop: bool = False) -> None:
        mode = p.SEND_MODE_LOOP if loop else p.SEND_MODE_SINGLE
        self._write(p.encode_descriptor(len(payload), mode, data_type) + payload)

    def _on_get_info(self, _payload: bytes) -> None:
        c = self.cfg
        info = p.DeviceInfo(c.model, c.firmware[0], c.firmware[1], c.hardware, c.serial)
        self._answer(p.AnsType.DEVINFO, p.encode_device_info(info))

    def _on_get_health(self, _payload: bytes) -> None:
        self._answer(p.AnsType.DEVHEALTH, p.encode_health(self._health))

    def _on_get_samplerate(self, _payload: bytes) -> None:
        us = round(1e6 / (self.cfg.rate_hz * self.cfg.points_per_revolution))
        self._answer(p.AnsType.SAMPLE_RATE, p.encode_sample_rate(p.SampleRate(us, us)))

    def _on_acc_board_flag(self, _payload: bytes) -> None:
        flag = p.ACC_BOARD_FLAG_MOTOR_CTRL if self.cfg.pwm_motor_control else 0
        self._answer(p.AnsType.ACC_BOARD_FLAG, struct.pack("<I", flag))

    def _on_set_motor_pwm(self, payload: bytes) -> None:
        if len(payload) < 2 or not self.cfg.pwm_motor_control:
            return
        (pwm,) = struct.unpack_from("<H", payload)
        if pwm > 0 and self._motor_on_at is None:
            self._motor_on_at = time.monotonic() + self.cfg.spin_up_s
        elif pwm == 0:
            self._motor_on_at = None
            self._scan = ""
        self.motor_pwm = pwm

    def _on_get_lidar_conf(self, payload: bytes) -> None:
        if len(payload) < 4:
            return
        (conf,) = struct.unpack_from("<I", payload)
        mode = struct.unpack_from("<H", payload, 4)[0] if len(payload) >= 6 else 0
        n_modes = 2 if self.cfg.offer_dense_mode else 1
        us_q8 = round(1e6 / (self.cfg.rate_hz * self.cfg.points_per_revolution) * 256)
        names = {_STANDARD_MODE: b"Standard\x00", _DENSE_MODE: b"DenseBoost\x00"}
        ans_types = {_STANDARD_MODE: p.AnsType.MEASUREMENT, _DENSE_MODE: p.AnsType.DENSE_CAPSULED}
        data: bytes
        if conf == p.LidarConf.SCAN_MODE_COUNT:
            data = struct.pack("<H", n_modes)
        elif conf == p.LidarConf.SCAN_MODE_TYPICAL:
            data = struct.pack("<H", _STANDARD_MODE)
        elif mode >= n_modes:
            data = b""
        elif conf == p.LidarConf.SCAN_MODE_US_PER_SAMPLE:
            data = struct.pack("<I", us_q8)
        elif conf == p.LidarConf.SCAN_MODE_MAX_DISTANCE:
            data = struct.pack("<I", int(self.cfg.range_max_m * 256))
        elif conf == p.LidarConf.SCAN_MODE_ANS_TYPE:
            data = struct.pack("<B", ans_types[mode])
        elif conf == p.LidarConf.SCAN_MODE_NAME:
            data = names[mode]
        else:
            data = b""
        self._answer(p.AnsType.GET_LIDAR_CONF, struct.pack("<I", conf) + data)

    def _on_scan(self, _payload: bytes) -> None:
        self._start_scan("standard")
        self._write(p.encode_descriptor(p.NODE_SIZE, p.SEND_MODE_LOOP, p.AnsType.MEASUREMENT))

    def _on_express_scan(self, payload: bytes) -> None:
        mode = payload[0] if payload else 0
        if mode == _DENSE_MODE and self.cfg.offer_dense_mode:
            self._start_scan("dense")
            self._write(p.encode_descriptor(p.DENSE_CAPSULE_SIZE, p.SEND_MODE_LOOP, p.AnsType.DENSE_CAPSULED))
        else:
            self._start_scan("standard")
            self._write(p.encode_descriptor(p.NODE_SIZE, p.SEND_MODE_LOOP, p.AnsType.MEASUREMENT))

    def _on_stop(self, _payload: bytes) -> None:
        self._scan = ""

    def _on_reset(self, _payload: bytes) -> None:
        self._scan = ""
        self._stalled = False
        if self.cfg.pwm_motor_control:
            self._motor_on_at = None
            self.motor_pwm = 0
        self._write(_BANNER)

    def _start_scan(self, kind: Literal["standard", "dense"]) -> None:
        if self._stalled and self._stall_clears_on_scan:
            self._stalled = False
        self._scan = kind
        self._t_next = time.monotonic()
        self._rev_idx = self.cfg.points_per_revolution  # start a fresh turn
        self._first_capsule = True
        self._capsule = []

    # ------------------------------------------------------------------ streaming

    def _motor_running(self, now: float) -> bool:
        return self._motor_on_at is not None and now >= self._motor_on_at

    def _new_revolution(self) -> None:
        c = self.cfg
        n = c.points_per_revolution
        step = 360.0 / n
        phase = float(self._rng.uniform(0.0, step))
        dev_deg = phase + step * np.arange(n)
        pose = self._pose() if callable(self._pose) else self._pose
        x, y, yaw = pose
        sign = -1.0 if c.angle_direction == "cw" else 1.0
        world_angles = yaw + sign * np.radians(dev_deg)
        exact = raycast(self.world, x, y, world_angles, c.range_max_m)
        r: np.ndarray = exact + self._rng.normal(0.0, c.noise_m, n) if c.noise_m > 0 else exact
        valid = np.isfinite(r) & (r >= c.range_min_m) & (r <= c.range_max_m)
        self._rev_angles = dev_deg
        self._rev_ranges_mm = np.where(valid, r * 1000.0, 0.0)
        self._rev_idx = 0
        self.revolutions += 1

    def _stream(self, now: float) -> None:
        if not self._scan or self._master < 0:
            return
        period = 1.0 / (self.cfg.rate_hz * self.cfg.points_per_revolution)
        if not self._motor_running(now) or self._stalled or self._health.status == 2:
            self._t_next = now
            return
        due = int((now - self._t_next) / period) + 1
        if due <= 0:
            return
        if due > 2 * self.cfg.points_per_revolution:  # fell far behind (e.g. paused): skip ahead
            due = 1
            self._t_next = now
        self._t_next += due * period
        out = bytearray()
        for _ in range(due):
            if self._rev_idx >= len(self._rev_angles):
                self._new_revolution()
            i = self._rev_idx
            self._rev_idx += 1
            angle, dist = float(self._rev_angles[i]), float(self._rev_ranges_mm[i])
            if self._scan == "standard":
                check = 1
                if self._bad_checkbits > 0:
                    self._bad_checkbits -= 1
                    check = 0
                quality = self.cfg.quality if dist > 0 else 0
                out += p.encode_node(quality, i == 0, angle, dist, check_bit=check)
            else:
                if not self._capsule:
                    self._capsule_start_deg = angle
                self._capsule.append(dist)
                if len(self._capsule) == p.DENSE_CABINS:
                    out += p.encode_dense_capsule(
                        self._capsule_start_deg, self._capsule, new_stream=self._first_capsule
                    )
                    self._first_capsule = False
                    self._capsule = []
        self._write(self._corrupt(bytes(out)))

    def _corrupt(self, data: bytes) -> bytes:
        if not data:
            return data
        if self._drop_bytes > 0:
            self._drop_bytes -= 1
            k = int(self._rng.integers(0, len(data)))
            data = data[:k] + data[k + 1 :]
        if self._garbage > 0:
            burst = self._rng.integers(0, 256, self._garbage, dtype=np.uint8).tobytes()
            self._garbage = 0
            k = int(self._rng.integers(0, len(data) + 1))
            data = data[:k] + burst + data[k:]
        return data


_HANDLERS: dict[int, Callable[[SimC1, bytes], None]] = {
    p.Cmd.GET_INFO: SimC1._on_get_info,
    p.Cmd.GET_HEALTH: SimC1._on_get_health,
    p.Cmd.GET_SAMPLERATE: SimC1._on_get_samplerate,
    p.Cmd.GET_ACC_BOARD_FLAG: SimC1._on_acc_board_flag,
    p.Cmd.SET_MOTOR_PWM: SimC1._on_set_motor_pwm,
    p.Cmd.GET_LIDAR_CONF: SimC1._on_get_lidar_conf,
    p.Cmd.SCAN: SimC1._on_scan,
    p.Cmd.FORCE_SCAN: SimC1._on_scan,
    p.Cmd.EXPRESS_SCAN: SimC1._on_express_scan,
    p.Cmd.STOP: SimC1._on_stop,
    p.Cmd.RESET: SimC1._on_reset,
}


def lidar_pose_in_world(
    base_pose: Callable[[], tuple[float, float, float]], mount: tuple[float, float, float]
) -> Callable[[], tuple[float, float, float]]:
    """Compose a base pose provider with the lidar's mount pose (x, y, yaw in the base frame)."""
    mx, my, myaw = mount

    def pose() -> tuple[float, float, float]:
        x, y, yaw = base_pose()
        c, s = math.cos(yaw), math.sin(yaw)
        return (x + c * mx - s * my, y + s * mx + c * my, yaw + myaw)

    return pose
