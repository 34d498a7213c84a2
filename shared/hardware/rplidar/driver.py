"""SLAMTEC RPLIDAR C1 driver over pyserial: connect, scan, assemble revolutions, detect stalls, recover.

:class:`C1Lidar` follows the SDK's bring-up (sl_lidar_driver.cpp): STOP, GET_INFO,
GET_HEALTH (an error status refuses to start with a clear :class:`DeviceError`;
a warning is logged), motor start (GET_ACC_BOARD_FLAG decides between
SET_MOTOR_PWM and the DTR line, or the config forces one), then SCAN (or
EXPRESS_SCAN in a dense mode found through GET_LIDAR_CONF). A reader thread
parses the node stream, closes a revolution at each start flag, stamps it with
the monotonic arrival time of the bytes that completed it, and keeps only the
newest one for :meth:`C1Lidar.poll_scan`.

Failures are handled without a process restart: no nodes for
``stall_timeout_s`` is a stall (the scan is restarted: STOP, motor, SCAN); a
serial error (cable pulled) closes the port and reopens it with backoff, then
repeats the whole bring-up. Active problems are listed in :attr:`faults`.

Angles: the device reports angles that grow ``angle_direction`` (clockwise for
RPLIDARs; [NOT FOUND] for the C1) from its 0-degree mark; :class:`LidarRevolution`
angles are counter-clockwise (ROS convention) in the lidar frame, in [-pi, pi),
and the mount pose in :attr:`lidar_info` places that frame on the base.
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import math
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import serial

from ...devices import LidarInfo, LidarRevolution
from ...errors import BusError, DeviceError, DeviceTimeoutError
from ...messages import Pose2D
from ..rig import LidarConfig
from . import protocol as p

log = logging.getLogger(__name__)

_STOP_SETTLE_S = 0.1  # the SDK waits this long after STOP before talking again
_READ_CHUNK = 4096
_RECONNECT_BACKOFF_S = (0.2, 0.5, 1.0, 2.0)


@dataclass(frozen=True)
class LidarStats:
    revolutions: int
    nodes: int
    skipped_bytes: int
    resyncs: int
    outliers_dropped: int
    partial_revolutions: int
    stalls: int
    reconnects: int
    superseded: int


def _open_error(port: str, exc: Exception) -> BusError:
    text = str(exc)
    if "No such file" in text or "Errno 2" in text:
        return BusError(
            f"lidar: serial port {port} does not exist: check the USB cable and the udev rule that creates it "
            "(docs/hardware.md, 'udev rules'), or set robot.lidar.port"
        )
    if "Permission denied" in text or "Errno 13" in text:
        return BusError(
            f"lidar: no permission to open {port}: add your user to the dialout group "
            '(sudo usermod -aG dialout $USER, then log in again) or install the udev rule with MODE="0666"'
        )
    return BusError(f"lidar: cannot open {port}: {text}")


class C1Lidar:
    """The C1 as a :class:`~tripilot.services.robot.backend.LidarSource`."""

    def __init__(
        self, cfg: LidarConfig, *, name: str = "lidar", serial_factory: Callable[..., serial.Serial] = serial.Serial
    ) -> None:
        self.cfg = cfg
        self.name = name
        self._serial_factory = serial_factory
        self.lidar_info = LidarInfo(
            mount=Pose2D(x_m=cfg.mount_x_m, y_m=cfg.mount_y_m, yaw_rad=cfg.mount_yaw_rad),
            range_min_m=cfg.range_min_m,
            range_max_m=cfg.range_max_m,
            rate_hz=10.0,
        )
        self.device_info: p.DeviceInfo | None = None
        self.health: p.DeviceHealth | None = None
        self.motor_control: str = ""
        self._port: serial.Serial | None = None
        self._lock = threading.Lock()
        self._latest: LidarRevolution | None = None
        self._faults: dict[str, str] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._dense = cfg.scan_mode == "dense"
        self._dense_mode_id = -1
        self._node_parser = p.NodeStreamParser()
        self._dense_parser = p.DenseCapsuleParser()
        self._assembler = p.RevolutionAssembler(min_points=cfg.min_points_per_revolution)
        self._last_node_t = 0.0
        self._revolutions = 0
        self._stalls = 0
        self._reconnects = 0
        self._superseded = 0
        self._sign = -1.0 if cfg.angle_direction == "cw" else 1.0

    # ------------------------------------------------------------------ public API

    def connect(self) -> None:
        """Open the port, check the lidar, start the motor and the scan, start the reader thread."""
        self._open()
        try:
            self._bring_up()
        except Exception:
            self._close_port()
            raise
        self._stop.clear()
        self._thread = threading.Thread(target=self._reader, name=f"{self.name}-reader", daemon=True)
        self._thread.start()
        log.info(
            "%s: connected: %s firmware %s on %s, %s scan, motor by %s",
            self.name,
            self.device_info.model_name if self.device_info else "?",
            self.device_info.firmware if self.device_info else "?",
            self.cfg.port,
            self.cfg.scan_mode,
            self.motor_control,
        )

    def close(self) -> None:
        """Stop the scan and the motor, close the port."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._port is not None:
            try:
                self._send(p.Cmd.STOP)
                self._motor(False)
            except (serial.SerialException, OSError):
                pass
        self._close_port()
        log.info("%s: closed", self.name)

    def __enter__(self) -> C1Lidar:
        self.connect()
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def probe(self) -> tuple[p.DeviceInfo, p.DeviceHealth]:
        """Open the port, STOP, GET_INFO and GET_HEALTH, close again: no motor, no scan (``tripilot doctor``)."""
        self._open()
        try:
            self._stop_scan()
            info = p.decode_device_info(self._request(p.Cmd.GET_INFO, b"", p.AnsType.DEVINFO, "GET_INFO"))
            health = p.decode_health(self._request(p.Cmd.GET_HEALTH, b"", p.AnsType.DEVHEALTH, "GET_HEALTH"))
        finally:
            self._close_port()
        self.device_info, self.health = info, health
        return info, health

    def poll_scan(self) -> LidarRevolution | None:
        """The newest completed revolution since the last call, or None (older ones are superseded)."""
        with self._lock:
            rev, self._latest = self._latest, None
        return rev

    @property
    def faults(self) -> tuple[str, ...]:
        with self._lock:
            return tuple(sorted(self._faults.values()))

    @property
    def healthy(self) -> bool:
        with self._lock:
            return not self._faults and self._thread is not None

    def stats(self) -> LidarStats:
        parser = self._dense_parser.stats if self._dense else self._node_parser.stats
        return LidarStats(
            revolutions=self._revolutions,
            nodes=parser.nodes,
            skipped_bytes=parser.skipped_bytes,
            resyncs=parser.resyncs,
            outliers_dropped=self._assembler.dropped_outliers,
            partial_revolutions=self._assembler.dropped_partial,
            stalls=self._stalls,
            reconnects=self._reconnects,
            superseded=self._superseded,
        )

    # ------------------------------------------------------------------ requests

    def _open(self) -> None:
        try:
            self._port = self._serial_factory(self.cfg.port, self.cfg.baudrate, timeout=0.02, write_timeout=0.5)
        except (serial.SerialException, OSError) as exc:
            raise _open_error(self.cfg.port, exc) from None

    def _close_port(self) -> None:
        port, self._port = self._port, None
        if port is not None:
            with contextlib.suppress(serial.SerialException, OSError):
                port.close()

    def _send(self, cmd: int, payload: bytes = b"") -> None:
        assert self._port is not None
        self._port.write(p.encode_request(cmd, payload))
        self._port.flush()

    def _read_exact(self, n: int, deadline: float) -> bytes:
        assert self._port is not None
        out = bytearray()
        while len(out) < n:
            if time.monotonic() > deadline:
                break
            out += self._port.read(n - len(out))
        return bytes(out)

    def _read_descriptor(self, deadline: float) -> p.Descriptor | None:
        """Find ``A5 5A`` and read the rest of the descriptor; anything before it is dropped."""
        assert self._port is not None
        prev = -1
        while time.monotonic() < deadline:
            b = self._port.read(1)
            if not b:
                continue
            if prev == p.SYNC_BYTE and b[0] == p.ANS_SYNC_BYTE2:
                rest = self._read_exact(5, deadline)
                if len(rest) < 5:
                    return None
                return p.decode_descriptor(bytes((p.SYNC_BYTE, p.ANS_SYNC_BYTE2)) + rest)
            prev = b[0]
        return None

    def _request(self, cmd: int, payload: bytes, expect: int, what: str) -> bytes:
        assert self._port is not None
        self._port.reset_input_buffer()
        self._send(cmd, payload)
        deadline = time.monotonic() + self.cfg.connect_timeout_s
        desc = self._read_descriptor(deadline)
        if desc is None:
            raise DeviceTimeoutError(
                f"lidar: no answer to {what} on {self.cfg.port} within {self.cfg.connect_timeout_s:.1f} s: check "
                f"power (the C1 needs 5 V from its adapter), the baud rate ({self.cfg.baudrate}; the C1 uses 460800) "
                "and that no other program holds the port"
            )
        if desc.data_type != expect:
            raise DeviceError(f"lidar: {what} answered type 0x{desc.data_type:02x}, expected 0x{expect:02x}")
        data = self._read_exact(desc.length, deadline + 0.5)
        if len(data) != desc.length:
            raise DeviceTimeoutError(f"lidar: {what} answer truncated ({len(data)} of {desc.length} bytes)")
        return data

    def _stop_scan(self) -> None:
        assert self._port is not None
        self._send(p.Cmd.STOP)
        time.sleep(_STOP_SETTLE_S)
        self._port.reset_input_buffer()

    def _bring_up(self) -> None:
        self._stop_scan()
        info = p.decode_device_info(self._request(p.Cmd.GET_INFO, b"", p.AnsType.DEVINFO, "GET_INFO"))
        self.device_info = info
        if not info.is_c_series:
            log.warning("%s: device reports %s, not a C-series lidar (model 0x41 expected)", self.name, info.model_name)
        health = p.decode_health(self._request(p.Cmd.GET_HEALTH, b"", p.AnsType.DEVHEALTH, "GET_HEALTH"))
        self.health = health
        if health.status == 2:
            raise DeviceError(
                f"lidar: reports a health error (code 0x{health.error_code:04x}); it will not scan. "
                "Power-cycle it (or send RESET); if it persists the unit needs service"
            )
        if health.status == 1:
            log.warning("%s: reports a health warning (code 0x%04x); scanning anyway", self.name, health.error_code)
        if self._dense and self._dense_mode_id < 0:
            self._dense_mode_id = self._find_dense_mode()
        self._choose_motor_control()
        self._motor(True)
        self._start_scan()

    def _find_dense_mode(self) -> int:
        def conf(kind: int, mode: int | None = None) -> bytes:
            payload = p.encode_lidar_conf_request(kind, mode)[3:-1]
            return p.decode_lidar_conf(
                self._request(p.Cmd.GET_LIDAR_CONF, payload, p.AnsType.GET_LIDAR_CONF, "GET_LIDAR_CONF"), kind
            )

        raw = conf(p.LidarConf.SCAN_MODE_COUNT)
        count = struct.unpack_from("<H", raw)[0] if len(raw) >= 2 else 0
        for mode in range(count):
            ans = conf(p.LidarConf.SCAN_MODE_ANS_TYPE, mode)
            if ans and ans[0] == p.AnsType.DENSE_CAPSULED:
                name = conf(p.LidarConf.SCAN_MODE_NAME, mode).split(b"\x00", 1)[0].decode(errors="replace")
                log.info("%s: dense scan mode %d (%s)", self.name, mode, name)
                return mode
        raise DeviceError(
            f"lidar: none of its {count} scan modes streams dense capsules: set robot.lidar.scan_mode = 'standard'"
        )

    def _choose_motor_control(self) -> None:
        if self.cfg.motor_control != "auto":
            self.motor_control = self.cfg.motor_control
            return
        try:
            data = self._request(
                p.Cmd.GET_ACC_BOARD_FLAG, struct.pack("<I", 0), p.AnsType.ACC_BOARD_FLAG, "GET_ACC_BOARD_FLAG"
            )
            flag = struct.unpack_from("<I", data)[0] if len(data) >= 4 else 0
        except DeviceError:
            flag = 0  # no answer: the SDK then falls back to the DTR line
        self.motor_control = "pwm" if flag & p.ACC_BOARD_FLAG_MOTOR_CTRL else "dtr"

    def _motor(self, on: bool) -> None:
        assert self._port is not None
        if self.motor_control == "pwm":
            self._send(p.Cmd.SET_MOTOR_PWM, struct.pack("<H", self.cfg.motor_pwm if on else 0))
            return
        try:
            self._port.dtr = not on  # the SDK clears DTR to run the motor and sets it to stop
        except OSError as exc:
            log.warning(
                "%s: cannot drive the DTR line on %s (%s); the motor must run by itself", self.name, self.cfg.port, exc
            )

    def _start_scan(self) -> None:
        assert self._port is not None
        self._node_parser.reset()
        self._dense_parser.reset()
        self._assembler.reset()
        self._port.reset_input_buffer()
        if self._dense:
            self._send(p.Cmd.EXPRESS_SCAN, struct.pack("<BHH", self._dense_mode_id, 0, 0))
            expect, size = p.AnsType.DENSE_CAPSULED, p.DENSE_CAPSULE_SIZE
        else:
            self._send(p.Cmd.SCAN)
            expect, size = p.AnsType.MEASUREMENT, p.NODE_SIZE
        desc = self._read_descriptor(time.monotonic() + self.cfg.connect_timeout_s)
        if desc is None:
            raise DeviceTimeoutError(f"lidar: no answer to the scan request on {self.cfg.port}")
        if desc.data_type != expect or desc.length != size or not desc.streaming:
            raise DeviceError(
                f"lidar: scan answered type 0x{desc.data_type:02x} len {desc.length}, "
                f"expected 0x{expect:02x} len {size} streaming"
            )
        self._last_node_t = time.monotonic()

    # ------------------------------------------------------------------ reader thread

    def _set_fault(self, key: str, text: str | None) -> None:
        with self._lock:
            if text is None:
                if self._faults.pop(key, None) is not None:
                    log.info("%s: %s cleared", self.name, key)
            elif self._faults.get(key) != text:
                self._faults[key] = text
                log.warning("%s", text)

    def _reader(self) -> None:
        while not self._stop.is_set():
            if self._port is None:
                self._reconnect()
                continue
            try:
                data = self._port.read(max(1, min(self._port.in_waiting, _READ_CHUNK)))
            except (serial.SerialException, OSError) as exc:
                self._set_fault("port", f"lidar: port {self.cfg.port} lost ({exc}); reconnecting")
                self._close_port()
                continue
            now = time.monotonic()
            if data:
                self._ingest(data, time.monotonic_ns())
            if now - self._last_node_t > self.cfg.stall_timeout_s:
                self._stalls += 1
                self._set_fault(
                    "stall", f"lidar: stalled (no scan data for {now - self._last_node_t:.2f} s); restarting the scan"
                )
                try:
                    self._stop_scan()
                    self._motor(True)
                    self._start_scan()
                except (serial.SerialException, OSError) as exc:
                    self._set_fault("port", f"lidar: port {self.cfg.port} lost ({exc}); reconnecting")
                    self._close_port()
                except DeviceError as exc:
                    self._set_fault("stall", f"lidar: stalled and the scan restart failed ({exc}); retrying")
                    self._last_node_t = time.monotonic()

    def _ingest(self, data: bytes, t_ns: int) -> None:
        batch = self._dense_parser.feed(data) if self._dense else self._node_parser.feed(data)
        if len(batch) == 0:
            return
        self._last_node_t = time.monotonic()
        self._set_fault("stall", None)
        for rev in self._assembler.push(batch, t_ns):
            self._publish(rev)

    def _publish(self, rev: p.Revolution) -> None:
        rad = self._sign * np.radians(rev.angle_deg)
        angles = (rad + math.pi) % (2 * math.pi) - math.pi
        ranges = rev.distance_mm / 1000.0
        ranges = np.where((ranges >= self.cfg.range_min_m) & (ranges <= self.cfg.range_max_m), ranges, 0.0)
        out = LidarRevolution(
            t_mono_ns=rev.t_mono_ns, angles_rad=angles, ranges_m=ranges, quality=rev.quality.astype(np.uint8)
        )
        with self._lock:
            if self._latest is not None:
                self._superseded += 1
            self._latest = out
            self._revolutions += 1

    def _reconnect(self) -> None:
        for delay in itertools.chain(_RECONNECT_BACKOFF_S, itertools.repeat(_RECONNECT_BACKOFF_S[-1])):
            if self._stop.wait(delay):
                return
            try:
                self._open()
                self._bring_up()
            except DeviceError as exc:
                self._close_port()
                self._set_fault("port", f"{exc} (retrying)")
                continue
            except (serial.SerialException, OSError) as exc:
                self._close_port()
                self._set_fault("port", f"lidar: reopening {self.cfg.port} failed ({exc}); retrying")
                continue
            self._reconnects += 1
            self._set_fault("port", None)
            self._set_fault("stall", None)
            log.info("%s: reconnected on %s", self.name, self.cfg.port)
            return
