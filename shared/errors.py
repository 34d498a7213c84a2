"""The one error tree of TriPilot-FF.

Every error a user can meet derives from :class:`TripilotError`::

    TripilotError
    ├── ConfigError            a config file or CLI override is wrong; names the field
    ├── MessageError           a payload off the network failed to decode; has .kind
    ├── TransportError         a Zenoh session could not be opened or was lost
    ├── DeviceError            a hardware device (or its simulated firmware) faulted
    │   ├── BusError           the bus itself failed (bus-off, error frames, interface down)
    │   └── DeviceTimeoutError      a device went silent past its deadline
    ├── SafetyError            a request was refused because it is unsafe (e.g. start-up deviation)
    └── CalibrationError       calibration input or a calibration file cannot be trusted; says what to change

Services catch MessageError per message (count, log once per kind, carry on)
and DeviceError per device (go safe, report, try to recover). Anything else is a bug.
"""

from __future__ import annotations


class TripilotError(Exception):
    """Base of every error TriPilot-FF raises on purpose."""


class ConfigError(TripilotError, ValueError):
    """A configuration value is missing, unknown or out of range.

    The message always names the field (``section.key``) and what is allowed.
    """

    def __init__(self, message: str, *, field: str | None = None) -> None:
        super().__init__(message)
        self.field = field


class MessageError(TripilotError, ValueError):
    """A network payload was rejected.

    ``kind`` is one of :data:`MESSAGE_ERROR_KINDS` so services can count rejections by cause.
    """

    def __init__(self, kind: str, detail: str) -> None:
        if kind not in MESSAGE_ERROR_KINDS:
            raise ValueError(f"unknown MessageError kind {kind!r}")
        super().__init__(f"{kind}: {detail}")
        self.kind = kind
        self.detail = detail


#: Why a payload can be rejected.
MESSAGE_ERROR_KINDS = (
    "oversized",  # larger than the type's (or the global) byte limit
    "malformed",  # not msgpack, truncated, or not the envelope shape
    "unknown_type",  # envelope names a type this build does not know
    "wrong_version",  # known type, other schema version
    "unexpected_type",  # valid message, but not the type this key carries
    "invalid",  # decodes, but a field fails validation (NaN, bad shape, bad dtype...)
)


class TransportError(TripilotError):
    """The Zenoh session could not be opened, or a required peer is unreachable."""


class DeviceError(TripilotError):
    """A device reported a fault or violated its protocol."""


class BusError(DeviceError):
    """The bus (CAN interface, serial port) itself failed."""


class DeviceTimeoutError(DeviceError):
    """A device stopped sending feedback for longer than its deadline."""


class SafetyError(TripilotError):
    """A request was refused because executing it would be unsafe."""


class CalibrationError(TripilotError):
    """Calibration input cannot give a trustworthy answer, or a calibration file does not fit this robot.

    The message says what to change (more or other poses, the board, the intrinsics, recalibrate).
    """
