"""SLAMTEC RPLIDAR C1 serial protocol: requests, descriptors, payloads, scan nodes, dense capsules.

Pure functions and small parsers, no I/O; the facts are hardware-protocols.md §4
(Slamtec/rplidar_sdk@99478e5: sl_lidar_cmd.h, sl_lidar_protocol.h,
sl_lidarprotocol_codec.cpp, handler_capsules.cpp). Multi-byte fields on this
link are little-endian, unlike the CAN devices.

* A request is ``A5 cmd`` or, for commands with bit 0x80, ``A5 cmd size payload
  checksum`` where checksum is the XOR of every preceding byte.
* Every answer starts with a 7-byte descriptor ``A5 5A <u32 LE: length | mode<<30>
  <type>``; mode 1 means the answer streams (scans).
* A standard scan streams 5-byte nodes. They carry no sync bytes, so
  :class:`NodeStreamParser` finds them by consistency: S and !S must differ, the
  check bit must be 1, and the angle must be below 360 degrees (our addition: a
  q6 angle of 360 degrees or more never occurs and catches misalignment). After
  a bad byte it slides by one and relocks only on ``lock_nodes`` consecutive
  consistent nodes, so random garbage rarely produces a false node.
* DenseBoost-type modes stream 84-byte dense capsules (type 0x85) with sync
  nibbles and an XOR checksum; the angles of one capsule are interpolated up to
  the next capsule's start angle. Whether the C1 offers such a mode is
  [UNCONFIRMED]; :class:`DenseCapsuleParser` is here so the driver can use it.
"""

from __future__ import annotations

import struct
from collections.abc import Iterable
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

from ...errors import DeviceError

SYNC_BYTE = 0xA5
ANS_SYNC_BYTE2 = 0x5A
CMDFLAG_HAS_PAYLOAD = 0x80
DESCRIPTOR_SIZE = 7
NODE_SIZE = 5
DENSE_CAPSULE_SIZE = 84
DENSE_CABINS = 40
_LENGTH_MASK = 0x3FFFFFFF
_MODE_SHIFT = 30
#: A q6 angle is below 360 * 64 on a well-formed node.
ANGLE_Q6_FULL = 360 * 64


class Cmd(IntEnum):
    """Request commands (sl_lidar_cmd.h)."""

    STOP = 0x25
    RESET = 0x40
    SCAN = 0x20
    FORCE_SCAN = 0x21
    GET_INFO = 0x50
    GET_HEALTH = 0x52
    GET_SAMPLERATE = 0x59
    EXPRESS_SCAN = 0x82
    HQ_SCAN = 0x83
    GET_LIDAR_CONF = 0x84
    SET_LIDAR_CONF = 0x85
    NEW_BAUDRATE_CONFIRM = 0x90
    HQ_MOTOR_SPEED_CTRL = 0xA8
    SET_MOTOR_PWM = 0xF0
    GET_ACC_BOARD_FLAG = 0xFF


class AnsType(IntEnum):
    """Response data types in the descriptor (sl_lidar_cmd.h)."""

    DEVINFO = 0x04
    DEVHEALTH = 0x06
    SAMPLE_RATE = 0x15
    GET_LIDAR_CONF = 0x20
    SET_LIDAR_CONF = 0x21
    MEASUREMENT = 0x81
    CAPSULED = 0x82
    HQ = 0x83
    ULTRA_CAPSULED = 0x84
    DENSE_CAPSULED = 0x85
    ULTRA_DENSE = 0x86
    ACC_BOARD_FLAG = 0xFF


class LidarConf(IntEnum):
    """GET_LIDAR_CONF types the driver and the simulator use (sl_lidar_cmd.h)."""

    SCAN_MODE_COUNT = 0x70
    SCAN_MODE_US_PER_SAMPLE = 0x71
    SCAN_MODE_MAX_DISTANCE = 0x74
    SCAN_MODE_ANS_TYPE = 0x75
    SCAN_MODE_TYPICAL = 0x7C
    SCAN_MODE_NAME = 0x7F


SEND_MODE_SINGLE = 0
SEND_MODE_LOOP = 1
#: GET_ACC_BOARD_FLAG answer bit: the lidar takes SET_MOTOR_PWM (else the DTR line drives the motor).
ACC_BOARD_FLAG_MOTOR_CTRL = 0x1

HEALTH_STATUS = {0: "OK", 1: "warning", 2: "error"}


def checksum(data: bytes | bytearray) -> int:
    """XOR of every byte: the request checksum (covers 0xA5, cmd and size)."""
    out = 0
    for b in data:
        out ^= b
    return out


def encode_request(cmd: int, payload: bytes = b"") -> bytes:
    """``A5 cmd`` or, with a payload (or for a payload command), ``A5 cmd size payload checksum``."""
    if not 0 <= cmd <= 0xFF:
        raise ValueError(f"command {cmd} out of range")
    if not payload and not cmd & CMDFLAG_HAS_PAYLOAD:
        return bytes((SYNC_BYTE, cmd))
    if len(payload) > 0xFF:
        raise ValueError(f"payload of {len(payload)} bytes is too long")
    head = bytes((SYNC_BYTE, cmd, len(payload))) + payload
    return head + bytes((checksum(head),))


@dataclass(frozen=True)
class Request:
    cmd: int
    payload: bytes


def decode_requests(buf: bytearray) -> list[Request]:
    """Pop every complete request off the front of ``buf`` (the simulator's side of the link).

    Bytes before a 0xA5 are dropped; a payload request with a wrong checksum is dropped whole.
    """
    out: list[Request] = []
    while buf:
        if buf[0] != SYNC_BYTE:
            del buf[0]
            continue
        if len(buf) < 2:
            break
        cmd = buf[1]
        if not cmd & CMDFLAG_HAS_PAYLOAD:
            out.append(Request(cmd, b""))
            del buf[:2]
            continue
        if len(buf) < 3:
            break
        size = buf[2]
        total = 3 + size + 1
        if len(buf) < total:
            break
        frame = bytes(buf[:total])
        del buf[:total]
        if checksum(frame[:-1]) == frame[-1]:
            out.append(Request(cmd, frame[3:-1]))
    return out


@dataclass(frozen=True)
class Descriptor:
    """The 7-byte answer header: payload length, send mode (1 = streaming) and data type."""

    length: int
    send_mode: int
    data_type: int

    @property
    def streaming(self) -> bool:
        return self.send_mode == SEND_MODE_LOOP


def encode_descriptor(length: int, send_mode: int, data_type: int) -> bytes:
    if not 0 <= length <= _LENGTH_MASK or not 0 <= send_mode <= 3:
        raise ValueError("descriptor length or send mode out of range")
    word = (length & _LENGTH_MASK) | (send_mode << _MODE_SHIFT)
    return bytes((SYNC_BYTE, ANS_SYNC_BYTE2)) + struct.pack("<IB", word, data_type)


def decode_descriptor(data: bytes) -> Descriptor:
    if len(data) != DESCRIPTOR_SIZE or data[0] != SYNC_BYTE or data[1] != ANS_SYNC_BYTE2:
        raise DeviceError(f"lidar: bad response descriptor {data.hex(' ')}")
    word, data_type = struct.unpack_from("<IB", data, 2)
    return Descriptor(word & _LENGTH_MASK, word >> _MODE_SHIFT, data_type)


# --------------------------------------------------------------------------- payloads


@dataclass(frozen=True)
class DeviceInfo:
    """GET_INFO answer (20 bytes)."""

    model: int
    firmware_major: int
    firmware_minor: int
    hardware: int
    serial: bytes

    @property
    def model_name(self) -> str:
        """``C1M1`` for 0x41: the C series is major id 4 (sl_lidar_driver.cpp ``GetModelNameStringByModelID``)."""
        major, sub = self.model >> 4, self.model & 0x0F
        if major == 4:
            return f"C{major - 3}M{sub}"
        return f"model 0x{self.model:02x}"

    @property
    def is_c_series(self) -> bool:
        return self.model >> 4 == 4

    @property
    def firmware(self) -> str:
        return f"{self.firmware_major}.{self.firmware_minor:02d}"

    @property
    def serial_hex(self) -> str:
        return self.serial.hex().upper()


def encode_device_info(info: DeviceInfo) -> bytes:
    if len(info.serial) != 16:
        raise ValueError("serial must be 16 bytes")
    fw = (info.firmware_major << 8) | info.firmware_minor
    return struct.pack("<BHB", info.model, fw, info.hardware) + info.serial


def decode_device_info(data: bytes) -> DeviceInfo:
    if len(data) != 20:
        raise DeviceError(f"lidar: GET_INFO answer has {len(data)} bytes, expected 20")
    model, fw, hw = struct.unpack_from("<BHB", data)
    return DeviceInfo(model, fw >> 8, fw & 0xFF, hw, bytes(data[4:20]))


@dataclass(frozen=True)
class DeviceHealth:
    """GET_HEALTH answer: status 0 OK, 1 warning, 2 error, plus an error code (meanings [NOT FOUND] for the C1)."""

    status: int
    error_code: int

    @property
    def status_name(self) -> str:
        return HEALTH_STATUS.get(self.status, f"unknown status {self.status}")


def encode_health(health: DeviceHealth) -> bytes:
    return struct.pack("<BH", health.status, health.error_code)


def decode_health(data: bytes) -> DeviceHealth:
    if len(data) != 3:
        raise DeviceError(f"lidar: GET_HEALTH answer has {len(data)} bytes, expected 3")
    status, code = struct.unpack("<BH", data)
    return DeviceHealth(status, code)


@dataclass(frozen=True)
class SampleRate:
    """GET_SAMPLERATE answer: microseconds per sample in standard and express scans."""

    standard_us: int
    express_us: int


def encode_sample_rate(rate: SampleRate) -> bytes:
    return struct.pack("<HH", rate.standard_us, rate.express_us)


def decode_sample_rate(data: bytes) -> SampleRate:
    if len(data) != 4:
        raise DeviceError(f"lidar: GET_SAMPLERATE answer has {len(data)} bytes, expected 4")
    std, exp = struct.unpack("<HH", data)
    return SampleRate(std, exp)


def encode_lidar_conf_request(conf: int, scan_mode: int | None = None) -> bytes:
    """GET_LIDAR_CONF payload: u32 type, plus the u16 scan-mode id for per-mode queries."""
    payload = struct.pack("<I", conf)
    if scan_mode is not None:
        payload += struct.pack("<H", scan_mode)
    return encode_request(Cmd.GET_LIDAR_CONF, payload)


def decode_lidar_conf(data: bytes, conf: int) -> bytes:
    """The data part of a GET_LIDAR_CONF answer (u32 type echo, then data)."""
    if len(data) < 4:
        raise DeviceError(f"lidar: GET_LIDAR_CONF answer has {len(data)} bytes")
    (echo,) = struct.unpack_from("<I", data)
    if echo != conf:
        raise DeviceError(f"lidar: GET_LIDAR_CONF answered type 0x{echo:x}, asked 0x{conf:x}")
    return bytes(data[4:])


# --------------------------------------------------------------------------- standard scan nodes


@dataclass(frozen=True)
class ScanNode:
    """One standard measurement: quality 0-63, start-of-revolution flag, angle, distance (0 = invalid)."""

    quality: int
    start: bool
    angle_q6: int
    distance_q2: int

    @property
    def angle_deg(self) -> float:
        return self.angle_q6 / 64.0

    @property
    def distance_mm(self) -> float:
        return self.distance_q2 / 4.0


def encode_node(quality: int, start: bool, angle_deg: float, distance_mm: float, *, check_bit: int = 1) -> bytes:
    """Pack one 5-byte node (``check_bit`` other than 1 makes a corrupt node, for fault injection)."""
    q6 = round(angle_deg * 64.0) % ANGLE_Q6_FULL
    q2 = round(distance_mm * 4.0)
    if not 0 <= q2 <= 0xFFFF:
        raise ValueError(f"distance {distance_mm} mm does not fit distance_q2")
    b0 = ((quality & 0x3F) << 2) | (0b01 if start else 0b10)
    return struct.pack("<BHH", b0, (q6 << 1) | (check_bit & 1), q2)


def node_valid(data: bytes) -> bool:
    b0, ang = data[0], data[1] | (data[2] << 8)
    return ((b0 ^ (b0 >> 1)) & 1) == 1 and (ang & 1) == 1 and (ang >> 1) < ANGLE_Q6_FULL


def decode_node(data: bytes) -> ScanNode:
    """Decode one 5-byte node; raise DeviceError if it is inconsistent."""
    if len(data) != NODE_SIZE:
        raise DeviceError(f"lidar: a scan node has 5 bytes, got {len(data)}")
    if not node_valid(data):
        raise DeviceError(f"lidar: inconsistent scan node {data.hex(' ')}")
    b0, ang, dist = struct.unpack("<BHH", data)
    return ScanNode(quality=b0 >> 2, start=bool(b0 & 1), angle_q6=ang >> 1, distance_q2=dist)


def encode_nodes(quality: np.ndarray, start: np.ndarray, angle_deg: np.ndarray, distance_mm: np.ndarray) -> bytes:
    """Vectorised :func:`encode_node` for a whole block (the simulator streams these)."""
    n = len(angle_deg)
    out = np.empty((n, NODE_SIZE), dtype=np.uint8)
    q6 = np.round(np.asarray(angle_deg) * 64.0).astype(np.int64) % ANGLE_Q6_FULL
    q2 = np.clip(np.round(np.asarray(distance_mm) * 4.0), 0, 0xFFFF).astype(np.uint32)
    s = np.asarray(start, dtype=bool)
    out[:, 0] = ((np.asarray(quality, dtype=np.uint32) & 0x3F) << 2) | np.where(s, 1, 2)
    a = ((q6 << 1) | 1).astype(np.uint32)
    out[:, 1] = a & 0xFF
    out[:, 2] = a >> 8
    out[:, 3] = q2 & 0xFF
    out[:, 4] = q2 >> 8
    return out.tobytes()


@dataclass(frozen=True)
class NodeBatch:
    """Nodes parsed from one chunk, as arrays (angles in degrees as the lidar reports them)."""

    start: np.ndarray
    quality: np.ndarray
    angle_deg: np.ndarray
    distance_mm: np.ndarray

    def __len__(self) -> int:
        return int(self.angle_deg.shape[0])

    @staticmethod
    def empty() -> NodeBatch:
        return NodeBatch(
            np.zeros(0, dtype=bool), np.zeros(0, dtype=np.uint8), np.zeros(0), np.zeros(0, dtype=np.float64)
        )


@dataclass
class ParserStats:
    nodes: int = 0
    skipped_bytes: int = 0
    resyncs: int = 0


class NodeStreamParser:
    """Turns an arbitrary byte stream of standard scan nodes into node arrays, resynchronising on errors.

    Feed whatever the serial port returned; bytes not yet decidable are kept for
    the next call. A node is accepted only if it is consistent (S != !S, check
    bit set, angle below 360 degrees) *and* the node after it is consistent and
    continues its angle by less than ``max_step_deg``: the reported angle always
    grows slowly, so this rejects a node whose distance bytes were hit by a
    dropped byte (the one corruption the per-node checks cannot see) and
    misaligned windows over real data, which pass the bit checks far more often
    than random bytes do. The newest node therefore waits for its successor.

    Vectorised with numpy: validity at every byte offset is computed at once,
    then the parser walks runs of accepted nodes, so a clean stream costs a few
    array operations per chunk.
    """

    def __init__(self, lock_nodes: int = 3, max_step_deg: float = 10.0) -> None:
        if lock_nodes < 1:
            raise ValueError("lock_nodes must be >= 1")
        self.lock_nodes = lock_nodes
        self.max_step_q6 = int(max_step_deg * 64)
        self.stats = ParserStats()
        self._pending = b""
        self._locked = False

    def reset(self) -> None:
        self._pending = b""
        self._locked = False

    def feed(self, data: bytes) -> NodeBatch:
        buf = self._pending + bytes(data) if self._pending else bytes(data)
        n = len(buf)
        whole = n - (NODE_SIZE - 1)  # offsets at which a whole node can be checked
        m = whole - NODE_SIZE  # offsets whose successor node can be checked too
        if m <= 0:
            self._pending = buf
            return NodeBatch.empty()
        arr = np.frombuffer(buf, dtype=np.uint8)
        b0 = arr[:whole]
        ang = arr[1 : whole + 1].astype(np.int32) | (arr[2 : whole + 2].astype(np.int32) << 8)
        q6 = ang >> 1
        consistent = (((b0 ^ (b0 >> 1)) & 1) == 1) & ((ang & 1) == 1) & (q6 < ANGLE_Q6_FULL)
        step = (q6[NODE_SIZE:] - q6[:m]) % ANGLE_Q6_FULL
        valid = consistent[:m] & consistent[NODE_SIZE:] & (step < self.max_step_q6)
        run = _runs_by_stride(valid, NODE_SIZE)
        offsets: list[np.ndarray] = []
        pos = 0
        good_idx: np.ndarray | None = None
        while pos < m:
            if self._locked:
                if valid[pos]:
                    r = int(run[pos])
                    offsets.append(pos + NODE_SIZE * np.arange(r))
                    pos += NODE_SIZE * r
                    continue
                self._locked = False
                self.stats.resyncs += 1
                self.stats.skipped_bytes += 1
                pos += 1
                continue
            if good_idx is None:
                # Lock candidates: enough consistent nodes in a row, or a run cut short by the end of data.
                reaches_end = np.arange(m) + NODE_SIZE * run >= m
                good_idx = np.flatnonzero(valid & ((run >= self.lock_nodes) | reaches_end))
            k = int(np.searchsorted(good_idx, pos))
            if k == len(good_idx):
                self.stats.skipped_bytes += m - pos
                pos = m
                break
            j = int(good_idx[k])
            self.stats.skipped_bytes += j - pos
            if run[j] >= self.lock_nodes:
                self._locked = True
                pos = j
                continue
            pos = j  # too few nodes to decide yet: wait for more data
            break
        self._pending = buf[pos:] if pos < n else b""
        if not offsets:
            return NodeBatch.empty()
        idx = np.concatenate(offsets)
        self.stats.nodes += len(idx)
        q0 = arr[idx]
        a = (arr[idx + 1].astype(np.uint16) | (arr[idx + 2].astype(np.uint16) << 8)) >> 1
        d = arr[idx + 3].astype(np.uint16) | (arr[idx + 4].astype(np.uint16) << 8)
        return NodeBatch(
            start=(q0 & 1).astype(bool),
            quality=(q0 >> 2).astype(np.uint8),
            angle_deg=a.astype(np.float64) / 64.0,
            distance_mm=d.astype(np.float64) / 4.0,
        )


def _runs_by_stride(valid: np.ndarray, stride: int) -> np.ndarray:
    """``run[i]`` = how many of ``valid[i], valid[i+stride], ...`` are True before the first False (or the end)."""
    m = valid.shape[0]
    rows = -(-m // stride) + 1
    grid = np.zeros(rows * stride, dtype=bool)
    grid[:m] = valid
    grid = grid.reshape(rows, stride)
    row_idx = np.arange(rows)[:, None]
    false_at = np.where(grid, rows - 1, row_idx)  # the padded last row is all False
    next_false = np.minimum.accumulate(false_at[::-1], axis=0)[::-1]
    run = (next_false - row_idx).reshape(-1)[:m]
    return run


# --------------------------------------------------------------------------- dense capsules


@dataclass(frozen=True)
class DenseCapsule:
    """One 84-byte dense capsule: start angle, the stream-restart flag and 40 distances in mm."""

    start_angle_q6: int
    new_stream: bool
    distances_mm: tuple[int, ...]

    @property
    def start_angle_deg(self) -> float:
        return self.start_angle_q6 / 64.0


def encode_dense_capsule(start_angle_deg: float, distances_mm: Iterable[float], *, new_stream: bool = False) -> bytes:
    dists = [round(d) for d in distances_mm]
    if len(dists) != DENSE_CABINS:
        raise ValueError(f"a dense capsule has {DENSE_CABINS} distances, got {len(dists)}")
    q6 = round(start_angle_deg * 64.0) % ANGLE_Q6_FULL
    body = struct.pack("<H", q6 | (0x8000 if new_stream else 0)) + struct.pack(
        f"<{DENSE_CABINS}H", *(min(max(d, 0), 0xFFFF) for d in dists)
    )
    cs = checksum(body)
    return bytes((0xA0 | (cs & 0x0F), 0x50 | (cs >> 4))) + body


def decode_dense_capsule(data: bytes) -> DenseCapsule:
    if len(data) != DENSE_CAPSULE_SIZE:
        raise DeviceError(f"lidar: a dense capsule has {DENSE_CAPSULE_SIZE} bytes, got {len(data)}")
    if data[0] >> 4 != 0xA or data[1] >> 4 != 0x5:
        raise DeviceError("lidar: dense capsule sync nibbles missing")
    expect = (data[0] & 0x0F) | ((data[1] & 0x0F) << 4)
    if checksum(data[2:]) != expect:
        raise DeviceError("lidar: dense capsule checksum mismatch")
    (sa,) = struct.unpack_from("<H", data, 2)
    dists = struct.unpack_from(f"<{DENSE_CABINS}H", data, 4)
    return DenseCapsule(start_angle_q6=sa & 0x7FFF, new_stream=bool(sa & 0x8000), distances_mm=tuple(dists))


#: A capsule-to-capsule angle step above this means capsules were lost: do not interpolate across it.
_DENSE_MAX_STEP_DEG = 90.0


@dataclass
class DenseCapsuleParser:
    """Byte stream of dense capsules to node arrays (like the SDK's dense unpacker, slide-by-one on errors)."""

    stats: ParserStats = field(default_factory=ParserStats)
    _buf: bytearray = field(default_factory=bytearray)
    _prev: DenseCapsule | None = None
    _last_angle_deg: float = -1.0

    def reset(self) -> None:
        self._buf.clear()
        self._prev = None
        self._last_angle_deg = -1.0

    def feed(self, data: bytes) -> NodeBatch:
        self._buf += data
        starts: list[bool] = []
        angles: list[float] = []
        dists: list[float] = []
        buf = self._buf
        while len(buf) >= DENSE_CAPSULE_SIZE:
            if buf[0] >> 4 != 0xA or buf[1] >> 4 != 0x5:
                del buf[0]
                self.stats.skipped_bytes += 1
                self._prev = None
                continue
            try:
                cap = decode_dense_capsule(bytes(buf[:DENSE_CAPSULE_SIZE]))
            except DeviceError:
                del buf[0]
                self.stats.skipped_bytes += 1
                self.stats.resyncs += 1
                self._prev = None
                continue
            del buf[:DENSE_CAPSULE_SIZE]
            if cap.new_stream:
                self._prev = None
            prev = self._prev
            self._prev = cap
            if prev is None:
                continue
            step = (cap.start_angle_deg - prev.start_angle_deg) % 360.0
            if step <= 0.0 or step > _DENSE_MAX_STEP_DEG:
                continue
            inc = step / DENSE_CABINS
            for i, d in enumerate(prev.distances_mm):
                a = (prev.start_angle_deg + i * inc) % 360.0
                starts.append(a < self._last_angle_deg)
                self._last_angle_deg = a
                angles.append(a)
                dists.append(float(d))
        if not angles:
            return NodeBatch.empty()
        self.stats.nodes += len(angles)
        dist = np.asarray(dists)
        return NodeBatch(
            start=np.asarray(starts, dtype=bool),
            quality=np.where(dist > 0, 47, 0).astype(np.uint8),
            angle_deg=np.asarray(angles),
            distance_mm=dist,
        )


# --------------------------------------------------------------------------- revolutions


@dataclass(frozen=True)
class Revolution:
    """One assembled 360-degree scan as the lidar reports it (degrees, mm), stamped at arrival."""

    t_mono_ns: int
    angle_deg: np.ndarray
    distance_mm: np.ndarray
    quality: np.ndarray


class RevolutionAssembler:
    """Collects node batches and closes a revolution at each start of a new turn.

    A turn starts at a node with the start flag, or where the angle wraps (falls
    by more than 180 degrees) in case the start node itself was lost. An isolated
    node whose angle is more than ``max_step_deg`` off both of its neighbours is
    dropped: it is what a misaligned window of a corrupted stream looks like (the
    reported angle always grows with time, whichever way the head spins). The
    nodes before the first turn start (a partial revolution) are dropped, and so
    is any revolution with fewer than ``min_points`` nodes.
    """

    def __init__(self, min_points: int = 50, max_step_deg: float = 10.0) -> None:
        self.min_points = min_points
        self.max_step_deg = max_step_deg
        self.dropped_partial = 0
        self.dropped_outliers = 0
        self._parts: list[NodeBatch] = []
        self._synced = False
        self._last_angle: float | None = None

    def reset(self) -> None:
        self._parts.clear()
        self._synced = False
        self._last_angle = None

    def push(self, batch: NodeBatch, t_mono_ns: int) -> list[Revolution]:
        out: list[Revolution] = []
        if len(batch) == 0:
            return out
        batch = self._drop_outliers(batch)
        if len(batch) == 0:
            return out
        a = batch.angle_deg
        prev_a = np.empty_like(a)
        prev_a[0] = a[0] if self._last_angle is None else self._last_angle
        prev_a[1:] = a[:-1]
        self._last_angle = float(a[-1])
        turn = batch.start | (a < prev_a - 180.0)
        cuts: list[int] = np.flatnonzero(turn).tolist()
        prev = 0
        for c in cuts:
            if self._synced:
                self._parts.append(_slice(batch, prev, c))
                rev = self._close(t_mono_ns)
                if rev is not None:
                    out.append(rev)
            else:
                self._synced = True
            self._parts = []
            prev = c
        if self._synced:
            self._parts.append(_slice(batch, prev, len(batch)))
        return out

    def _drop_outliers(self, batch: NodeBatch) -> NodeBatch:
        a = batch.angle_deg
        n = len(a)
        before = np.empty(n)
        before[0] = np.nan if self._last_angle is None else self._last_angle
        before[1:] = a[:-1]
        after = np.empty(n)
        after[-1] = np.nan
        after[:-1] = a[1:]
        with np.errstate(invalid="ignore"):
            bad_before = (a - before) % 360.0 > self.max_step_deg
            bad_after = (after - a) % 360.0 > self.max_step_deg
        drop = bad_before & bad_after
        if not drop.any():
            return batch
        self.dropped_outliers += int(drop.sum())
        keep = ~drop
        return NodeBatch(batch.start[keep], batch.quality[keep], a[keep], batch.distance_mm[keep])

    def _close(self, t_mono_ns: int) -> Revolution | None:
        parts = [p for p in self._parts if len(p)]
        count = sum(len(p) for p in parts)
        if count < self.min_points:
            self.dropped_partial += 1
            return None
        return Revolution(
            t_mono_ns=t_mono_ns,
            angle_deg=np.concatenate([p.angle_deg for p in parts]),
            distance_mm=np.concatenate([p.distance_mm for p in parts]),
            quality=np.concatenate([p.quality for p in parts]),
        )


def _slice(b: NodeBatch, lo: int, hi: int) -> NodeBatch:
    return NodeBatch(b.start[lo:hi], b.quality[lo:hi], b.angle_deg[lo:hi], b.distance_mm[lo:hi])
