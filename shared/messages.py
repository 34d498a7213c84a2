"""Typed, versioned messages: the only things that cross the network.

Wire format (msgpack)::

    [ "TP", <type name>, <schema version>, <body> ]

``body`` is the message struct as a msgpack map. Every message starts with a
:class:`Header` (schema version, source, sequence number, sender monotonic and
wall-clock timestamps). Arrays travel as ``{dtype, shape, data}`` with the raw
little-endian bytes; images travel as a small header plus their encoded bytes
(JPEG colour, zlib-compressed 16-bit millimetre depth), never as packed arrays.

Decoding never unpickles and never evaluates anything: :func:`decode` either
returns a fully validated, immutable message or raises :class:`MessageError`
with a ``kind`` (see :data:`tripilot.shared.errors.MESSAGE_ERROR_KINDS`).
Validation rejects non-finite floats anywhere, arrays whose byte length does not
match their shape, dtypes outside a small allow-list, and joint vectors whose
length does not match their joint names. A rejected payload never reaches a
control loop, so a bad message can never move the robot.

Field names carry units: ``_rad``, ``_radps``, ``_nm`` (N·m), ``_m``, ``_mps``,
``_ns``, ``_ms``, ``_hz``.
"""

from __future__ import annotations

import itertools
import math
import os
import socket
import types
from collections.abc import Iterator
from typing import Annotated, Any, ClassVar, Literal, TypeVar, Union, get_args, get_origin, get_type_hints

import msgspec
import numpy as np
from msgspec import Meta

from .clock import SYSTEM_CLOCK, Clock
from .errors import MessageError

MAGIC = "TP"
#: Upper bound for any payload; per-type limits are tighter (``Message.MAX_BYTES``).
MAX_PAYLOAD_BYTES = 8 * 1024 * 1024
_MAX_ARRAY_DIMS = 4
_ALLOWED_DTYPES = frozenset({"<f4", "<f8", "<i2", "<u2", "<i4", "<u4", "<i8", "|u1", "|i1", "|b1"})


# --------------------------------------------------------------------------- arrays


def _enc_hook(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        arr = np.ascontiguousarray(obj)
        if arr.dtype.byteorder == ">":
            arr = arr.astype(arr.dtype.newbyteorder("<"))
        return {"dtype": arr.dtype.str, "shape": list(arr.shape), "data": arr.tobytes()}
    if isinstance(obj, (np.floating, np.integer, np.bool_, np.str_)):
        return obj.item()
    raise NotImplementedError(f"cannot encode {type(obj).__name__}")


def _dec_hook(tp: Any, obj: Any) -> Any:
    if tp is np.ndarray:
        if not isinstance(obj, dict) or set(obj) != {"dtype", "shape", "data"}:
            raise ValueError("array must be a map with exactly dtype, shape, data")
        dtype, shape, data = obj["dtype"], obj["shape"], obj["data"]
        if dtype not in _ALLOWED_DTYPES:
            raise ValueError(f"array dtype {dtype!r} not allowed")
        if (
            not isinstance(shape, list)
            or len(shape) > _MAX_ARRAY_DIMS
            or not all(isinstance(n, int) and not isinstance(n, bool) and 0 <= n < 1 << 24 for n in shape)
        ):
            raise ValueError(f"bad array shape {shape!r}")
        if not isinstance(data, bytes):
            raise ValueError("array data must be bytes")
        dt = np.dtype(dtype)
        if math.prod(shape) * dt.itemsize != len(data):
            need = math.prod(shape) * dt.itemsize
            raise ValueError(f"array of shape {shape} and dtype {dtype} needs {need} bytes, got {len(data)}")
        return np.frombuffer(data, dtype=dt).reshape(shape)
    raise NotImplementedError(f"cannot decode {tp}")


def _check_finite(name: str, value: Any) -> None:
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ValueError(f"{name} is not finite")
    elif isinstance(value, np.ndarray) and value.dtype.kind == "f" and not np.isfinite(value).all():
        raise ValueError(f"{name} has non-finite values")


def f64(values: Any) -> np.ndarray:
    """A read-only float64 copy, the form arrays take inside messages."""
    arr = np.array(values, dtype=np.float64)
    arr.setflags(write=False)
    return arr


# --------------------------------------------------------------------------- base


def _may_hold_float(tp: Any) -> bool:
    """Whether a field of this annotation can hold a float or a float array (what _check_finite checks)."""
    if get_origin(tp) is Annotated:
        return _may_hold_float(get_args(tp)[0])
    if tp in (int, str, bool, bytes, type(None)) or get_origin(tp) in (Literal, tuple, list, dict):
        return False  # containers were never looked into; nested Structs check themselves
    if isinstance(tp, type) and issubclass(tp, msgspec.Struct):
        return False
    args = get_args(tp)
    if args and get_origin(tp) in (Union, types.UnionType):
        return any(_may_hold_float(a) for a in args)
    return True  # float, np.ndarray, Any, or anything unrecognised: check it


_FLOAT_FIELDS: dict[type, tuple[str, ...]] = {}


def _float_fields(cls: type[msgspec.Struct]) -> tuple[str, ...]:
    """The fields of ``cls`` that can hold floats, found once per class from its annotations."""
    out = _FLOAT_FIELDS.get(cls)
    if out is None:
        try:
            hints = get_type_hints(cls, include_extras=True)
            out = tuple(f for f in cls.__struct_fields__ if _may_hold_float(hints.get(f, Any)))
        except Exception:
            out = tuple(cls.__struct_fields__)
        _FLOAT_FIELDS[cls] = out
    return out


class Struct(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """Base of every wire struct: rejects non-finite floats in any field.

    Only the fields whose annotation can hold a float are looked at (msgspec has already checked every
    decoded value against its annotation): a command decodes in the robot's receive path, where each
    microsecond is command latency.
    """

    def __post_init__(self) -> None:
        for field in _float_fields(type(self)):
            value = getattr(self, field)
            if type(value) is float:
                if not math.isfinite(value):
                    raise ValueError(f"{field} is not finite")
            else:
                _check_finite(field, value)


class Header(Struct, frozen=True):
    """Stamped by the sender's publisher; see :class:`Stamper`.

    ``session`` is a random id drawn once per sending process (:data:`PROCESS_SESSION`): ``seq`` is ordered
    within one (source, session), so a publisher restarted under the same source name (same host name and
    PID, as in a container) starts a new sequence that receivers accept instead of dropping as replays.
    """

    schema: Annotated[int, Meta(ge=0)]
    source: Annotated[str, Meta(max_length=256)]
    seq: Annotated[int, Meta(ge=0)]
    t_mono_ns: Annotated[int, Meta(ge=0)]
    t_wall_ns: Annotated[int, Meta(ge=0)]
    session: Annotated[int, Meta(ge=0, le=(1 << 63) - 1)] = 0


class Message(Struct, frozen=True):
    """A top-level message. Subclasses set ``TYPE``, ``VERSION`` and ``MAX_BYTES``."""

    TYPE: ClassVar[str] = ""
    VERSION: ClassVar[int] = 1
    #: Older versions this build still reads: ones that lacked only fields with defaults (which they take).
    READS: ClassVar[tuple[int, ...]] = ()
    MAX_BYTES: ClassVar[int] = 64 * 1024

    header: Header


_REGISTRY: dict[str, type[Message]] = {}
_DECODERS: dict[str, msgspec.msgpack.Decoder[Any]] = {}
M = TypeVar("M", bound=Message)


def register(cls: type[M]) -> type[M]:
    """Class decorator: make a message type known to :func:`decode`."""
    if not cls.TYPE or cls.TYPE in _REGISTRY:
        raise ValueError(f"message type name {cls.TYPE!r} missing or taken")
    _REGISTRY[cls.TYPE] = cls
    _DECODERS[cls.TYPE] = msgspec.msgpack.Decoder(cls, dec_hook=_dec_hook)
    return cls


def message_types() -> dict[str, type[Message]]:
    """Every registered message type by wire name."""
    return dict(_REGISTRY)


# --------------------------------------------------------------------------- codec

_ENCODER = msgspec.msgpack.Encoder(enc_hook=_enc_hook)
_ENVELOPE = msgspec.msgpack.Decoder(tuple[str, str, int, msgspec.Raw])


def encode(msg: Message) -> bytes:
    """Serialize a message with its envelope."""
    if msg.header.schema != msg.VERSION:
        raise ValueError(f"{msg.TYPE}: header schema {msg.header.schema} != {msg.VERSION}")
    return _ENCODER.encode((MAGIC, msg.TYPE, msg.VERSION, msg))


def decode(payload: bytes | bytearray | memoryview, expect: type[M] | None = None) -> M:
    """Decode and validate a payload; raise :class:`MessageError` on any problem, never anything else.

    Nesting depth is bounded by the decoder: msgspec stops at the interpreter's recursion limit and
    raises ``RecursionError`` (a 1 KB "nesting bomb" of a thousand nested arrays does that), which is
    reported as ``malformed`` ("nested too deeply"); the payload size limits bound the work before that.
    Every other exception the decoder or a validator can raise becomes a :class:`MessageError` too, so
    a callback that catches ``MessageError`` has caught everything a hostile payload can cause. (A
    pre-scan of the nesting in Python would cost more than the decode itself on the command path.)
    """
    try:
        return _decode(payload, expect)
    except MessageError:
        raise
    except RecursionError:
        raise MessageError("malformed", "nested too deeply") from None
    except Exception as exc:  # anything else a hostile payload can provoke is still a bad payload
        raise MessageError("malformed", f"{type(exc).__name__}: {str(exc)[:200]}") from None


def _decode(payload: bytes | bytearray | memoryview, expect: type[M] | None) -> M:
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise MessageError("oversized", f"{len(payload)} bytes > {MAX_PAYLOAD_BYTES}")
    try:
        magic, type_name, version, body = _ENVELOPE.decode(payload)
    except msgspec.DecodeError as exc:  # includes ValidationError: the envelope's shape is wrong
        raise MessageError("malformed", str(exc)) from None
    if magic != MAGIC:
        raise MessageError("malformed", f"bad magic {magic!r}")
    cls = _REGISTRY.get(type_name)
    if cls is None:
        raise MessageError("unknown_type", f"unknown message type {type_name[:40]!r}")
    if expect is not None and cls is not expect:
        raise MessageError("unexpected_type", f"got {type_name}, expected {expect.TYPE}")
    if version != cls.VERSION and version not in cls.READS:
        speaks = ", ".join(f"v{v}" for v in (*cls.READS, cls.VERSION))
        raise MessageError("wrong_version", f"{type_name} v{version}, this build speaks {speaks}")
    if len(payload) > cls.MAX_BYTES:
        raise MessageError("oversized", f"{type_name} of {len(payload)} bytes > {cls.MAX_BYTES}")
    try:
        msg = _DECODERS[type_name].decode(body)
    except (msgspec.ValidationError, ValueError, TypeError) as exc:  # ValidationError first: it is a DecodeError
        raise MessageError("invalid", f"{type_name}: {exc}") from None
    except msgspec.DecodeError as exc:
        raise MessageError("malformed", f"{type_name}: {exc}") from None
    if msg.header.schema != version:
        raise MessageError("wrong_version", f"{type_name}: header schema {msg.header.schema} != envelope {version}")
    return msg  # type: ignore[no-any-return]


def _new_session() -> int:
    return int.from_bytes(os.urandom(8), "little") >> 1 or 1


#: This process's session id (see :class:`Header`); a forked child draws its own.
PROCESS_SESSION = _new_session()


def _after_fork() -> None:
    global PROCESS_SESSION
    PROCESS_SESSION = _new_session()


os.register_at_fork(after_in_child=_after_fork)


class Stamper:
    """Makes headers for one publisher: one sequence counter, this process's source name and session.

    Safe to call from several threads (the counter is an ``itertools.count``, atomic in CPython).
    ``session`` defaults to :data:`PROCESS_SESSION`; tests pass their own to play a restarted process.
    """

    def __init__(
        self, source: str, version: int = 1, clock: Clock = SYSTEM_CLOCK, *, session: int | None = None
    ) -> None:
        self.source = source
        self.version = version
        self.clock = clock
        self.session = PROCESS_SESSION if session is None else session
        self._counter = itertools.count(1)

    def __call__(self) -> Header:
        return Header(
            schema=self.version,
            source=self.source,
            seq=next(self._counter),
            t_mono_ns=self.clock.mono_ns(),
            t_wall_ns=self.clock.wall_ns(),
            session=self.session,
        )


def source_name(service: str) -> str:
    """``service@host:pid``: unique per process, so a restart shows as a new source."""
    return f"{service}@{socket.gethostname()}:{os.getpid()}"


_HOST = socket.gethostname()


def source_service(source: str) -> str:
    """The service part of a header's ``service@host:pid`` source."""
    return source.split("@", 1)[0]


def source_host(source: str) -> str:
    """The host part of a header's ``service@host:pid`` source ("" if it has none)."""
    return source.split("@", 1)[1].rsplit(":", 1)[0] if "@" in source else ""


def same_host(source: str) -> bool:
    """Whether a header's source runs on this host, so its monotonic stamps share our clock.

    Latency figures subtract a sender's ``t_mono_ns`` from our own clock; that is only meaningful on one
    host (CLOCK_MONOTONIC is system-wide). Across hosts we never compare clocks.
    """
    return source_host(source) == _HOST


# --------------------------------------------------------------------------- small value types


class Twist2D(Struct, frozen=True):
    """Planar base twist in the base frame."""

    vx_mps: float = 0.0
    vy_mps: float = 0.0
    wz_radps: float = 0.0

    def as_array(self) -> np.ndarray:
        return np.asarray([self.vx_mps, self.vy_mps, self.wz_radps], dtype=np.float64)

    @staticmethod
    def from_array(v: Any) -> Twist2D:
        return Twist2D(vx_mps=float(v[0]), vy_mps=float(v[1]), wz_radps=float(v[2]))


class Pose2D(Struct, frozen=True):
    """Planar pose of the base in the odometry frame."""

    x_m: float = 0.0
    y_m: float = 0.0
    yaw_rad: float = 0.0


class Box2D(Struct, frozen=True):
    """Axis-aligned rectangle in the base frame (footprint, carried object)."""

    x_min_m: float
    x_max_m: float
    y_min_m: float
    y_max_m: float

    def __post_init__(self) -> None:
        super().__post_init__()
        if not (self.x_min_m < self.x_max_m and self.y_min_m < self.y_max_m):
            raise ValueError("Box2D needs x_min < x_max and y_min < y_max")


def _check_joint_vector(names: tuple[str, ...], **arrays: np.ndarray) -> None:
    for label, arr in arrays.items():
        if arr.shape != (len(names),):
            raise ValueError(f"{label} has shape {arr.shape}, expected ({len(names)},) to match its joint names")


def _check_energy(names: tuple[str, ...], e_in: np.ndarray | None, e_out: np.ndarray | None) -> None:
    """A port's energy ledger: both or neither, one per joint, cumulative (so never negative)."""
    if (e_in is None) != (e_out is None):
        raise ValueError("arm_energy_in_j and arm_energy_out_j come together")
    if e_in is not None and e_out is not None:
        _check_joint_vector(names, arm_energy_in_j=e_in, arm_energy_out_j=e_out)
        if (e_in < 0).any() or (e_out < 0).any():
            raise ValueError("a cumulative port energy is negative")


Mode = Literal["DISABLED", "HOLD", "TELEOP", "POLICY", "ESTOP"]
MODES: tuple[str, ...] = ("DISABLED", "HOLD", "TELEOP", "POLICY", "ESTOP")


# --------------------------------------------------------------------------- station -> robot


@register
class WholeBodyCommand(Message, frozen=True):
    """a_t = [u_b; q^L; q^R; grippers], published by the station at 100 Hz.

    ``base_twist`` is the fused command u_b = u_pedal + v_intent; the two parts
    travel beside it for logging. ``teleop`` is the operator's request to move:
    false means "hold", and the robot holds.
    """

    TYPE: ClassVar[str] = "WholeBodyCommand"
    VERSION: ClassVar[int] = 2  # v2: the leader port's energy
    READS: ClassVar[tuple[int, ...]] = (1,)
    MAX_BYTES: ClassVar[int] = 4096

    base_twist: Twist2D
    base_twist_pedal: Twist2D
    base_twist_intent: Twist2D
    arm_joint_names: tuple[str, ...]
    arm_q_rad: np.ndarray
    arm_dq_radps: np.ndarray
    gripper_names: tuple[str, ...]
    gripper_m: np.ndarray
    teleop: bool = True
    #: Time-domain passivity (docs/feedback.md): the leader port's cumulative energy per arm joint flowing into
    #: the network and out of it (into the leader), J. None from a sender that does not track it.
    arm_energy_in_j: np.ndarray | None = None
    arm_energy_out_j: np.ndarray | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_joint_vector(self.arm_joint_names, arm_q_rad=self.arm_q_rad, arm_dq_radps=self.arm_dq_radps)
        _check_joint_vector(self.gripper_names, gripper_m=self.gripper_m)
        _check_energy(self.arm_joint_names, self.arm_energy_in_j, self.arm_energy_out_j)


# --------------------------------------------------------------------------- robot -> everyone


class ClampCounters(Struct, frozen=True):
    """Cumulative counts of commands the robot had to clamp, by reason."""

    joint_position: int = 0
    joint_velocity: int = 0
    gripper: int = 0
    base_velocity: int = 0
    base_acceleration: int = 0
    start_ramp: int = 0


@register
class RobotState(Message, frozen=True):
    """Proprioception, base odometry and the robot's own view of safety, 100-200 Hz.

    ``arm_tau_nm`` is the measured motor effort (it includes gravity), read the
    way PiPER reports it. ``command_age_ms`` is measured on the robot's clock;
    ``watchdog_trip_age_ms`` is how old the newest command was when the watchdog
    last fired (-1 if it never did).
    """

    TYPE: ClassVar[str] = "RobotState"
    VERSION: ClassVar[int] = 2  # v2: the follower port's energy
    READS: ClassVar[tuple[int, ...]] = (1,)
    MAX_BYTES: ClassVar[int] = 8192

    backend: str
    mode: Mode
    hold_reason: str
    watchdog_tripped: bool
    watchdog_events: int
    watchdog_trip_age_ms: float
    command_age_ms: float
    last_command_seq: int
    arm_joint_names: tuple[str, ...]
    arm_q_rad: np.ndarray
    arm_dq_radps: np.ndarray
    arm_tau_nm: np.ndarray
    arm_q_target_rad: np.ndarray
    gripper_names: tuple[str, ...]
    gripper_m: np.ndarray
    gripper_effort_nm: np.ndarray
    base_pose: Pose2D
    base_twist: Twist2D
    base_twist_applied: Twist2D
    clamps: ClampCounters
    clamped_now: tuple[str, ...] = ()
    faults: tuple[str, ...] = ()
    bad_messages: int = 0
    #: Simulation only: robot-environment contacts now, and the cumulative collision count (0 on hardware).
    contacts: int = 0
    collision_events: int = 0
    #: Simulation with a task scene only: the task's staged reward r_t now (docs/tasks.md); -1 without a task.
    task_reward: Annotated[int, Meta(ge=-1, le=4)] = -1
    #: Time-domain passivity (docs/feedback.md): the follower port's cumulative energy per arm joint flowing into
    #: the network (the environment pushing the joint targets back) and out of it, J. None if not tracked.
    arm_energy_in_j: np.ndarray | None = None
    arm_energy_out_j: np.ndarray | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_joint_vector(
            self.arm_joint_names,
            arm_q_rad=self.arm_q_rad,
            arm_dq_radps=self.arm_dq_radps,
            arm_tau_nm=self.arm_tau_nm,
            arm_q_target_rad=self.arm_q_target_rad,
        )
        _check_joint_vector(self.gripper_names, gripper_m=self.gripper_m, gripper_effort_nm=self.gripper_effort_nm)
        _check_energy(self.arm_joint_names, self.arm_energy_in_j, self.arm_energy_out_j)


@register
class LidarScan(Message, frozen=True):
    """One full revolution. Range 0 marks an invalid beam (as the C1 reports it).

    ``mount`` is the lidar's pose in the base frame, so consumers need no config.
    """

    TYPE: ClassVar[str] = "LidarScan"
    MAX_BYTES: ClassVar[int] = 256 * 1024

    angles_rad: np.ndarray
    ranges_m: np.ndarray
    quality: np.ndarray
    mount: Pose2D
    range_min_m: float
    range_max_m: float

    def __post_init__(self) -> None:
        super().__post_init__()
        n = self.angles_rad.shape
        if len(n) != 1 or self.ranges_m.shape != n or self.quality.shape != n:
            raise ValueError("angles_rad, ranges_m and quality must be 1-D and equally long")


@register
class ClearanceProfile(Message, frozen=True):
    """Free distance r(d) from the robot's outline along planar directions, 10 Hz.

    Bin ``i`` covers the direction ``angle_i = -pi + (i + 0.5) * 2*pi / n`` in the
    base frame; ``clearance_m[i]`` is the distance an obstacle is from the
    footprint (or the carried-object box, whichever sticks out further) along it.
    ``scan_t_mono_ns`` is the scan's arrival time on the robot's clock (logging only).
    """

    TYPE: ClassVar[str] = "ClearanceProfile"
    MAX_BYTES: ClassVar[int] = 64 * 1024

    scan_seq: int
    scan_t_mono_ns: int
    clearance_m: np.ndarray
    max_range_m: float
    footprint: Box2D
    carried_box: Box2D | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.clearance_m.ndim != 1 or self.clearance_m.shape[0] < 4:
            raise ValueError("clearance_m must be 1-D with at least 4 bins")

    def bin_angles_rad(self) -> np.ndarray:
        n = int(self.clearance_m.shape[0])
        out: np.ndarray = -math.pi + (np.arange(n, dtype=np.float64) + 0.5) * (2 * math.pi / n)
        return out


CameraStream = Literal["color", "depth"]
ImageEncoding = Literal["jpeg", "zlib-u16-mm"]


@register
class CameraFrame(Message, frozen=True):
    """An encoded image plus what is needed to back-project it.

    Colour is JPEG; depth is uint16 millimetres, row-major, zlib-compressed
    (lossless). ``T_base_camera`` is the camera pose in the base frame at capture
    time (OpenCV convention: x right, y down, z forward). ``capture_t_mono_ns`` is
    the capture time on the robot's monotonic clock (the header says when it was
    sent); colour and depth of one capture share it, and recorders align by it.
    0 means a sender that does not know it.
    """

    TYPE: ClassVar[str] = "CameraFrame"
    MAX_BYTES: ClassVar[int] = 4 * 1024 * 1024

    camera: str
    stream: CameraStream
    encoding: ImageEncoding
    width: int
    height: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    T_base_camera: np.ndarray
    data: bytes
    capture_t_mono_ns: Annotated[int, Meta(ge=0)] = 0

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.T_base_camera.shape != (4, 4):
            raise ValueError("T_base_camera must be 4x4")
        if not (0 < self.width <= 4096 and 0 < self.height <= 4096):
            raise ValueError("image size out of range")


# --------------------------------------------------------------------------- station cues


@register
class PedalCue(Message, frozen=True):
    """Collision-aware pedal resistance as rendered, one per pedal render tick.

    Axes are (x, y, yaw). ``spring_centre_rad`` is what the pedal motors' MIT
    loops are centred on; ``resistance_nm`` is the torque the cue adds at the
    current pedal position; ``guidance_nm`` the reachability guidance torque.
    """

    TYPE: ClassVar[str] = "PedalCue"

    enabled: bool
    stale: bool
    form: str
    direction_rad: float
    clearance_m: float
    weight_raw: float
    weight_filtered: float
    spring_centre_rad: np.ndarray
    resistance_nm: np.ndarray
    guidance_nm: np.ndarray
    pedal_q_rad: np.ndarray
    #: The pedal device's own faults (limp, silent, bus-off, motor errors) as it reported them.
    device_faults: tuple[str, ...] = ()
    #: True while the station sends a zero base twist because the pedal is faulted.
    base_zeroed: bool = False
    #: (3,) bool per axis: the pedal driver clamped an MIT field of the frame it last sent (spring centre to
    #: ±PMAX, torque to ±TMAX, kp/kd to their ranges), as ``ArmCue.clamped`` per joint; None: not reported.
    clamped: np.ndarray | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.clamped is not None and self.clamped.shape != (3,):
            raise ValueError(f"clamped has shape {self.clamped.shape}, expected (3,): one flag per axis (x, y, yaw)")


@register
class ArmCue(Message, frozen=True):
    """Leader-arm force reflection of eq. (1), per joint of both arms (left joints 1-6, then right).

    ``stale`` is true when either arm renders gravity compensation only because an input is stale;
    ``stale_arms`` says which (rows: left, right). ``tau_requested_nm`` is eq. (1) before any limit,
    ``tau_ff_nm`` what was sent; ``clamped`` marks every joint where a limit acted: the 18 N·m clip,
    the MIT torque field on the station's side, or the leader driver's own clamp when it reports one.
    ``tau_filtered_nm`` is the filtered follower effort tau^r (zero while stale). ``hold``: the station
    asks the robot to hold (teleop false) because a leader arm is faulted (``leader_faults``).
    """

    TYPE: ClassVar[str] = "ArmCue"
    VERSION: ClassVar[int] = 2  # v2: the passivity observer and controller
    READS: ClassVar[tuple[int, ...]] = (1,)

    enabled: bool
    stale: bool
    arm_joint_names: tuple[str, ...]
    tau_ff_nm: np.ndarray
    tau_residual_nm: np.ndarray
    gravity_leader_nm: np.ndarray
    clamped: np.ndarray
    tau_requested_nm: np.ndarray | None = None
    tau_filtered_nm: np.ndarray | None = None
    stale_arms: np.ndarray | None = None
    leader_faults: tuple[str, ...] = ()
    hold: bool = False
    #: Passivity (docs/feedback.md), per joint: the observed energy balance W (J; negative: the delayed network
    #: generated energy), the damping the controller adds now (N m s/rad), and the round trip it schedules on (ms,
    #: -1 until measured).
    passivity_w_j: np.ndarray | None = None
    passivity_damping_nms: np.ndarray | None = None
    rtt_ms: float = -1.0

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_joint_vector(
            self.arm_joint_names,
            tau_ff_nm=self.tau_ff_nm,
            tau_residual_nm=self.tau_residual_nm,
            gravity_leader_nm=self.gravity_leader_nm,
            clamped=self.clamped,
        )
        optional = {
            "tau_requested_nm": self.tau_requested_nm,
            "tau_filtered_nm": self.tau_filtered_nm,
            "passivity_w_j": self.passivity_w_j,
            "passivity_damping_nms": self.passivity_damping_nms,
        }
        _check_joint_vector(self.arm_joint_names, **{k: v for k, v in optional.items() if v is not None})
        if self.stale_arms is not None and self.stale_arms.shape != (len(self.arm_joint_names) // 6,):
            raise ValueError(f"stale_arms has shape {self.stale_arms.shape}, expected one flag per arm")


@register
class GuidanceCue(Message, frozen=True):
    """Reachability guidance of eq. (2) for both arms (rows: left, right).

    ``manipulability`` is w(q) of the current leader pose on the field's scale (normalised as the artifact
    says), so it compares directly with ``m_hat`` (the field at the end-effector) and m_min.
    """

    TYPE: ClassVar[str] = "GuidanceCue"

    enabled: bool
    stale: bool
    arms: tuple[str, ...]
    manipulability: np.ndarray
    m_hat: np.ndarray
    ee_pos_m: np.ndarray
    stretched: np.ndarray
    active: np.ndarray
    v_guide: np.ndarray
    base_twist_intent: Twist2D
    #: Per arm (rows as ``arms``): no fresh joint state (follower state or leader sample), so no guidance.
    stale_arms: np.ndarray | None = None


@register
class CueStatus(Message, frozen=True):
    """Freshness of every cue input, judged on the station's own clock; and where a scripted operator is.

    ``operator_step`` is the label of the route step the scripted operator is running ("" when no script
    drives the station), ``operator_step_index`` counts from 0 of ``operator_steps``, ``operator_lap`` from 1.
    """

    TYPE: ClassVar[str] = "CueStatus"

    inputs: tuple[str, ...]
    stale: np.ndarray
    age_ms: np.ndarray
    budget_ms: np.ndarray
    stale_events: np.ndarray
    channels_enabled: tuple[str, ...]
    operator_step: str = ""
    operator_step_index: int = -1
    operator_steps: int = 0
    operator_lap: int = 0
    operator_done: bool = False


# --------------------------------------------------------------------------- requests (queryables)


@register
class ModeRequest(Message, frozen=True):
    """Ask the robot to change mode. ``mode`` may also be "RESET" (leave ESTOP)."""

    TYPE: ClassVar[str] = "ModeRequest"
    MAX_BYTES: ClassVar[int] = 2048

    mode: Literal["HOLD", "TELEOP", "POLICY", "ESTOP", "RESET", "QUERY"]
    reason: str = ""


@register
class ModeReply(Message, frozen=True):
    """The mode actually applied, and why a request was refused if it was."""

    TYPE: ClassVar[str] = "ModeReply"
    MAX_BYTES: ClassVar[int] = 2048

    ok: bool
    mode: Mode
    detail: str = ""


@register
class EStop(Message, frozen=True):
    """Fire-and-forget emergency stop, for any process on the network."""

    TYPE: ClassVar[str] = "EStop"
    MAX_BYTES: ClassVar[int] = 2048

    reason: str = ""


@register
class CarryRequest(Message, frozen=True):
    """Set (or clear, with ``box=None``) the carried-object box on the robot."""

    TYPE: ClassVar[str] = "CarryRequest"
    MAX_BYTES: ClassVar[int] = 2048

    box: Box2D | None = None


TaskAction = Literal["reset", "query"]


@register
class TaskRequest(Message, frozen=True):
    """Simulated task only: ``reset`` re-randomises the task's objects from ``seed``; ``query`` reads the state."""

    TYPE: ClassVar[str] = "TaskRequest"
    MAX_BYTES: ClassVar[int] = 2048

    action: TaskAction
    seed: Annotated[int, Meta(ge=0, le=2**32 - 1)] = 0


@register
class TaskReply(Message, frozen=True):
    """The simulated task's state: its name, the staged reward now, and where the cube is (world frame)."""

    TYPE: ClassVar[str] = "TaskReply"
    MAX_BYTES: ClassVar[int] = 2048

    ok: bool
    detail: str = ""
    task: str = ""
    reward: int = -1
    cube_pose: Pose2D = msgspec.field(default_factory=Pose2D)
    cube_z_m: float = 0.0


@register
class ChannelsRequest(Message, frozen=True):
    """Switch feedback channels on the station; ``None`` leaves one as it is."""

    TYPE: ClassVar[str] = "ChannelsRequest"
    MAX_BYTES: ClassVar[int] = 2048

    pedal: bool | None = None
    force: bool | None = None
    guidance: bool | None = None


@register
class ChannelsReply(Message, frozen=True):
    TYPE: ClassVar[str] = "ChannelsReply"
    MAX_BYTES: ClassVar[int] = 2048

    pedal: bool
    force: bool
    guidance: bool


@register
class OperatorInput(Message, frozen=True):
    """A virtual operator's intent (dashboard in simulation): pedal and hand targets.

    ``pedal_target_rad`` is where the simulated foot pushes the pedal (x, y, yaw);
    ``arm_q_target_rad`` is where the simulated hands pull the leader joints.
    """

    TYPE: ClassVar[str] = "OperatorInput"
    MAX_BYTES: ClassVar[int] = 4096

    pedal_target_rad: np.ndarray
    arm_joint_names: tuple[str, ...]
    arm_q_target_rad: np.ndarray
    gripper_m: np.ndarray

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.pedal_target_rad.shape != (3,):
            raise ValueError("pedal_target_rad must have 3 axes")
        _check_joint_vector(self.arm_joint_names, arm_q_target_rad=self.arm_q_target_rad)


# --------------------------------------------------------------------------- policy -> robot

#: The 17-D policy action: base twist, then each arm's six joints and its gripper (qpos order).
POLICY_ACTION_NAMES: tuple[str, ...] = (
    "base_vx_mps",
    "base_vy_mps",
    "base_wz_radps",
    *(f"left_joint{i}_rad" for i in range(1, 7)),
    "left_gripper_m",
    *(f"right_joint{i}_rad" for i in range(1, 7)),
    "right_gripper_m",
)


@register
class ActionChunk(Message, frozen=True):
    """A predicted chunk of actions, published by the policy service at 10 Hz.

    ``obs_t_mono_ns`` is the robot's own monotonic stamp of the state the prediction came from (the
    ``RobotState`` header), so the robot aligns the chunk on its own clock, whatever host ran the policy:
    ``actions_[i]`` is meant for robot time ``obs_t_mono_ns + i * dt_ms``. Rows follow ``action_names``.
    """

    TYPE: ClassVar[str] = "ActionChunk"
    MAX_BYTES: ClassVar[int] = 128 * 1024

    obs_t_mono_ns: Annotated[int, Meta(ge=0)]
    obs_state_seq: Annotated[int, Meta(ge=0)]
    dt_ms: Annotated[float, Meta(gt=0.0, le=1000.0)]
    action_names: tuple[str, ...]
    actions: np.ndarray
    inference_ms: float = 0.0
    model: Annotated[str, Meta(max_length=256)] = ""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.actions.ndim != 2 or self.actions.shape[1] != len(self.action_names) or self.actions.shape[0] < 1:
            raise ValueError(f"actions has shape {self.actions.shape}, expected (n >= 1, {len(self.action_names)})")
        if self.actions.shape[0] > 1000:
            raise ValueError("a chunk holds at most 1000 actions")


class LoopStats(Struct, frozen=True):
    """What :class:`tripilot.shared.loop.RateLoop` measured."""

    name: str
    rate_hz: float
    ticks: int
    overruns: int
    achieved_hz: float
    period_p50_ms: float
    period_p99_ms: float
    jitter_p50_ms: float
    jitter_p99_ms: float
    jitter_max_ms: float
    busy_p99_ms: float


@register
class ServiceStats(Message, frozen=True):
    """A service's loops, message counters and latencies, answered on request."""

    TYPE: ClassVar[str] = "ServiceStats"

    service: str
    uptime_s: float
    loops: tuple[LoopStats, ...]
    bad_messages: dict[str, int]
    counters: dict[str, float]
    latencies_ms: dict[str, tuple[float, float, float, int]]


# --------------------------------------------------------------------------- clocks and recording


@register
class ClockReply(Message, frozen=True):
    """A service's clocks at a clock query: when it received it and when it replied (its monotonic ns).

    The asker keeps its own send and receive times; :mod:`tripilot.shared.clock` turns the four
    stamps into an offset and a round trip.
    """

    TYPE: ClassVar[str] = "ClockReply"
    MAX_BYTES: ClassVar[int] = 2048

    service: str
    host: str
    recv_mono_ns: Annotated[int, Meta(ge=0)]
    recv_wall_ns: Annotated[int, Meta(ge=0)]
    reply_mono_ns: Annotated[int, Meta(ge=0)]


RecorderAction = Literal["status", "start", "stop", "discard", "rerecord", "tlx"]
RecorderState = Literal["idle", "recording", "finalizing", "resetting", "error"]

#: NASA-TLX subscales (the paper's tab:nasa_tlx), each rated 0-100 (performance: 0 = perfect, 100 = failure).
TLX_SUBSCALES: tuple[str, ...] = ("mental", "physical", "temporal", "performance", "effort", "frustration")


@register
class RecorderRequest(Message, frozen=True):
    """Drive the recorder: start, stop, discard or re-record an episode, attach a NASA-TLX, or ask its status.

    ``task``, ``operator`` and ``condition`` (start/rerecord) override the recorder's defaults for
    that episode; ``success`` (stop) marks the outcome; ``tlx`` maps every subscale of
    :data:`TLX_SUBSCALES` to 0-100 and goes to ``episode`` (-1: the newest saved one).
    """

    TYPE: ClassVar[str] = "RecorderRequest"
    MAX_BYTES: ClassVar[int] = 4096

    action: RecorderAction
    task: str = ""
    operator: str = ""
    condition: str = ""
    success: bool | None = None
    episode: int = -1
    tlx: dict[str, float] | None = None
    note: str = ""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.tlx is not None:
            missing = [k for k in TLX_SUBSCALES if k not in self.tlx]
            extra = [k for k in self.tlx if k not in TLX_SUBSCALES]
            if missing or extra:
                raise ValueError(f"tlx needs exactly the subscales {', '.join(TLX_SUBSCALES)}")
            if not all(0.0 <= float(v) <= 100.0 for v in self.tlx.values()):
                raise ValueError("tlx ratings must be between 0 and 100")


class EpisodeSummary(Struct, frozen=True):
    """What the recorder says about a saved episode."""

    index: int
    path: str
    status: str
    duration_s: float
    tuples: int
    condition: str
    success: bool | None
    below_rate: bool
    achieved_hz: float
    dropped: dict[str, int]
    late_tuples: int
    gaps: int
    close_ms: float


@register
class RecorderStatus(Message, frozen=True):
    """The recorder's state, as a reply and on ``recorder/status`` (2 Hz), so dashboards show it live.

    ``reset_remaining_s`` counts the reset phase between episodes down to 0.
    """

    TYPE: ClassVar[str] = "RecorderStatus"
    MAX_BYTES: ClassVar[int] = 16 * 1024

    ok: bool
    detail: str
    state: RecorderState
    dataset: str
    episode: int
    elapsed_s: float
    reset_remaining_s: float
    episodes_saved: int
    task: str
    condition: str
    streams: dict[str, int]
    error: str = ""
    last: EpisodeSummary | None = None


def iter_fields(msg: Struct) -> Iterator[tuple[str, Any]]:
    """Field name/value pairs, for recorders and the dashboard."""
    for name in msg.__struct_fields__:
        yield name, getattr(msg, name)
