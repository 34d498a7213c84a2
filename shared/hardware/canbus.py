"""The CAN seam every driver sits on: open a bus, receive in one thread, survive bus faults.

Three pieces:

* :func:`open_bus` opens a python-can bus from an interface name (a small
  registry, :data:`INTERFACES`) and turns the usual failures into a
  :class:`~tripilot.shared.errors.BusError` that names the fix, e.g. ``can0 is
  down: run `sudo ip link set can0 up type can bitrate 1000000```.
* :class:`CanEndpoint` owns one bus: a background receive thread dispatches
  frames by arbitration id to handlers, stamps arrival times on the host's
  monotonic clock, counts error frames, and detects bus-off or a failed
  interface (``can.CanOperationError``). It then closes the bus and reopens it
  with exponential backoff *inside the process*, which is the fix for the
  vendor SDK's "dead until replugged" failure (piper_sdk#109, #79). ``send``
  never blocks for more than ``send_timeout_s`` and reports failure by
  returning False. Drivers attach supervisors (periodic callbacks run by the
  receive thread) to check their own deadlines, so silence, bus-off and error
  frames are all seen within one poll period (5 ms by default) of happening.
* :class:`FaultInjector` is the fault-injection seam for simulated devices on the
  ``virtual`` interface. Every host-side bus that :func:`open_bus` opens on a
  virtual channel is a :class:`FaultableVirtualBus` that consults the channel's
  injector, so a simulated device (or a test) can put the host's view of the bus
  into bus-off (sends raise ``can.CanOperationError``, nothing is received, an
  error frame with the Linux ``CAN_ERR_BUSOFF`` class arrives), unplug it (open
  fails, send and receive raise), inject error frames, or drop everything
  received. Simulated firmware opens its own side of the channel with
  :func:`open_device_side`, which the injector does not touch: a fault models the
  host's adapter and wire, not the device.

Error frames follow Linux ``<linux/can/error.h>``: the error class lives in the
arbitration id (``CAN_ERR_BUSOFF = 0x40``, ``CAN_ERR_CRTL = 0x04``, ...), so the
same decoding serves SocketCAN and the simulation.

Threading contract: handlers and supervisors run in the endpoint's receive
thread; they must be quick and must never block. ``send`` may be called from
any thread.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import threading
import time
import weakref
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Self

import can

from ..errors import BusError

log = logging.getLogger(__name__)

Handler = Callable[[can.Message], None]
_DRAIN_MAX = 512  # frames handled per wake-up before supervisors run again
Supervisor = Callable[[float], None]

# Linux <linux/can/error.h> error classes (carried in the arbitration id of an error frame).
CAN_ERR_TX_TIMEOUT = 0x001
CAN_ERR_LOSTARB = 0x002
CAN_ERR_CRTL = 0x004
CAN_ERR_PROT = 0x008
CAN_ERR_TRX = 0x010
CAN_ERR_ACK = 0x020
CAN_ERR_BUSOFF = 0x040
CAN_ERR_BUSERROR = 0x080
CAN_ERR_RESTARTED = 0x100

_ERROR_CLASS_NAMES: dict[int, str] = {
    CAN_ERR_TX_TIMEOUT: "tx timeout",
    CAN_ERR_LOSTARB: "lost arbitration",
    CAN_ERR_CRTL: "controller problem",
    CAN_ERR_PROT: "protocol violation",
    CAN_ERR_TRX: "transceiver status",
    CAN_ERR_ACK: "no ACK on transmission",
    CAN_ERR_BUSOFF: "bus-off",
    CAN_ERR_BUSERROR: "bus error",
    CAN_ERR_RESTARTED: "controller restarted",
}


def describe_error_frame(msg: can.Message) -> str:
    """Human-readable error classes of an error frame, e.g. ``"bus-off, controller problem"``."""
    bits = msg.arbitration_id
    names = [name for bit, name in _ERROR_CLASS_NAMES.items() if bits & bit]
    return ", ".join(names) if names else f"error frame 0x{bits:x}"


def error_frame(error_class: int, data: bytes = b"\x00" * 8) -> can.Message:
    """An error frame the way SocketCAN delivers it (class bits in the arbitration id)."""
    return can.Message(arbitration_id=error_class, is_error_frame=True, data=data, dlc=len(data), is_extended_id=True)


# --------------------------------------------------------------------------- fault injection (virtual)


class FaultInjector:
    """Faults of the host's side of one virtual CAN channel, shared by every host bus on it.

    Simulated devices (and tests) use this to model what a real adapter does:

    * :meth:`bus_off` - the controller went bus-off: one ``CAN_ERR_BUSOFF`` error
      frame arrives, every ``send`` raises ``can.CanOperationError`` and nothing
      is received until :meth:`recover` (which delivers ``CAN_ERR_RESTARTED``).
    * :meth:`unplug` - the USB adapter is gone: opening the channel fails with a
      BusError and receive/send on open buses raise, until :meth:`replug`.
    * :meth:`inject_error_frames` - error frames (bad wiring, missing terminator).
    * :meth:`drop_rx` - the host receives nothing (a dead transceiver RX line).
    """

    def __init__(self, channel: str) -> None:
        self.channel = channel
        self._lock = threading.Lock()
        self._buses: weakref.WeakSet[FaultableVirtualBus] = weakref.WeakSet()
        self.is_bus_off = False
        self.is_unplugged = False
        self.is_dropping_rx = False
        self.bus_off_events = 0

    def _attach(self, bus: FaultableVirtualBus) -> None:
        with self._lock:
            self._buses.add(bus)

    def _detach(self, bus: FaultableVirtualBus) -> None:
        with self._lock:
            self._buses.discard(bus)

    def _broadcast(self, msg: can.Message) -> None:
        with self._lock:
            buses = list(self._buses)
        for bus in buses:
            bus._inject(msg)

    def bus_off(self) -> None:
        """Put the host's controller into bus-off."""
        self.is_bus_off = True
        self.bus_off_events += 1
        self._broadcast(error_frame(CAN_ERR_BUSOFF | CAN_ERR_CRTL))
        log.info("virtual %s: simulated bus-off", self.channel)

    def recover(self) -> None:
        """Leave bus-off (what ``restart-ms`` or a controller restart does)."""
        self.is_bus_off = False
        self._broadcast(error_frame(CAN_ERR_RESTARTED))
        log.info("virtual %s: simulated bus recovered", self.channel)

    def unplug(self) -> None:
        """Remove the adapter: open fails, send and receive raise."""
        self.is_unplugged = True
        log.info("virtual %s: simulated adapter unplugged", self.channel)

    def replug(self) -> None:
        """Plug the adapter back in."""
        self.is_unplugged = False
        log.info("virtual %s: simulated adapter replugged", self.channel)

    def inject_error_frames(self, count: int = 1, error_class: int = CAN_ERR_PROT | CAN_ERR_BUSERROR) -> None:
        """Deliver ``count`` error frames to every host bus on the channel."""
        for _ in range(count):
            self._broadcast(error_frame(error_class))

    def drop_rx(self, on: bool = True) -> None:
        """Drop (or stop dropping) everything the host would receive."""
        self.is_dropping_rx = on


_INJECTORS: dict[str, FaultInjector] = {}
_INJECTORS_LOCK = threading.Lock()


def fault_injector(channel: str) -> FaultInjector:
    """The fault injector of a virtual channel (created on first use)."""
    with _INJECTORS_LOCK:
        inj = _INJECTORS.get(channel)
        if inj is None:
            inj = _INJECTORS[channel] = FaultInjector(channel)
        return inj


class FaultableVirtualBus(can.BusABC):
    """A python-can ``virtual`` bus whose host-side faults come from its channel's :class:`FaultInjector`."""

    def __init__(self, channel: str, *, receive_own_messages: bool = False, **kwargs: Any) -> None:
        self._injector = fault_injector(channel)
        if self._injector.is_unplugged:
            raise BusError(f"virtual CAN adapter {channel!r} is unplugged (simulated): plug it back in")
        self._inner = can.Bus(interface="virtual", channel=channel, receive_own_messages=receive_own_messages)
        self._local: deque[can.Message] = deque()
        self.channel_info = f"virtual {channel} (fault-injectable)"
        super().__init__(channel=channel, **kwargs)
        self._injector._attach(self)

    def _inject(self, msg: can.Message) -> None:
        msg.timestamp = time.time()
        self._local.append(msg)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        inj = self._injector
        if self._local:
            return self._local.popleft(), False
        if inj.is_unplugged:
            time.sleep(min(timeout if timeout is not None else 0.01, 0.01))
            raise can.CanOperationError("CAN adapter gone (simulated unplug): No such device", errno.ENODEV)
        msg = self._inner.recv(timeout)
        if self._local:
            # An injected frame arrived while waiting: deliver it first, keep ordering sane.
            if msg is not None and not (inj.is_bus_off or inj.is_dropping_rx):
                self._local.append(msg)
            return self._local.popleft(), False
        if msg is None or inj.is_bus_off or inj.is_dropping_rx:
            return None, False
        return msg, False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        inj = self._injector
        if inj.is_unplugged:
            raise can.CanOperationError("CAN adapter gone (simulated unplug): No such device", errno.ENODEV)
        if inj.is_bus_off:
            raise can.CanOperationError("bus-off (simulated): No buffer space available", errno.ENOBUFS)
        self._inner.send(msg, timeout)

    def shutdown(self) -> None:
        self._injector._detach(self)
        with contextlib.suppress(Exception):
            self._inner.shutdown()
        super().shutdown()


def open_device_side(channel: str) -> can.BusABC:
    """The simulated device's own connection to a virtual channel (never fault-injected)."""
    return can.Bus(interface="virtual", channel=channel, receive_own_messages=False)


class SimCanDevice:
    """A simulated device's firmware on the device side of one virtual CAN channel: its bus and its thread.

    The one lifecycle of every simulated CAN firmware (PiPER, DM-J4310 pedal bus, Ranger): ``start`` opens
    the device side of the channel and starts the thread (again only once closed), ``close`` stops the
    thread and releases the bus, and the object is a context manager. A subclass serves ``self._bus`` in
    ``_run`` until ``self._stop`` is set, says what it is in ``_describe`` (the start-up log line), and
    resets its clocks in ``_on_start``.
    """

    #: The thread is named ``<prefix>-<channel>``.
    thread_prefix = "sim"

    def __init__(self, channel: str) -> None:
        self.channel = channel
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._bus: can.BusABC | None = None

    def start(self) -> Self:
        if self._thread is None:
            self._bus = open_device_side(self.channel)
            self._stop.clear()
            self._on_start(time.monotonic())
            self._thread = threading.Thread(target=self._run, name=f"{self.thread_prefix}-{self.channel}", daemon=True)
            self._thread.start()
            log.info("%s on virtual %s", self._describe(), self.channel)
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._bus is not None:
            self._bus.shutdown()
            self._bus = None

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def _on_start(self, now_s: float) -> None:
        """Reset the device's clocks to the start time (its thread has not started yet)."""

    def _describe(self) -> str:
        return type(self).__name__

    def _run(self) -> None:
        raise NotImplementedError


# --------------------------------------------------------------------------- opening buses


def _errno_of(exc: BaseException) -> int | None:
    seen: set[int] = set()
    cur: BaseException | None = exc
    while cur is not None and id(cur) not in seen:
        seen.add(id(cur))
        code = getattr(cur, "errno", None) or getattr(cur, "error_code", None)
        if isinstance(code, int):
            return code
        cur = cur.__cause__ or cur.__context__
    return None


def _socketcan_fix(channel: str, bitrate: int, exc: BaseException) -> str:
    code = _errno_of(exc)
    text = str(exc)
    up = f"sudo ip link set {channel} up type can bitrate {bitrate} restart-ms 100"
    if code == errno.ENETDOWN or "Network is down" in text:
        return f"{channel} is down: run `{up}`"
    if code == errno.ENODEV or "No such device" in text:
        return f"no CAN interface {channel!r}: plug the adapter in, check `ip -br link`, then run `{up}`"
    if code == errno.EAFNOSUPPORT or "Address family not supported" in text:
        return "this kernel has no SocketCAN: load it (`sudo modprobe can_raw`) or use interface 'virtual' to simulate"
    if code == errno.ENOBUFS or "No buffer space" in text:
        return (
            f"{channel} transmit queue is full (no node ACKs: device off, wrong bitrate, missing 120 ohm terminator, "
            f"or bus-off); check wiring and `ip -details -statistics link show {channel}`"
        )
    if code in (errno.EPERM, errno.EACCES):
        return f"no permission to open {channel}: run as a user allowed to use raw CAN sockets"
    return f"check `ip -details link show {channel}`; bring it up with `{up}`"


def _serial_fix(kind: str) -> Callable[[str, int, BaseException], str]:
    def fix(channel: str, bitrate: int, exc: BaseException) -> str:
        del bitrate, exc
        return (
            f"{kind} adapter on {channel!r} could not be opened: check the device path "
            "(`ls /dev/ttyACM* /dev/ttyUSB*`), that your user is in the `dialout` group, and that no other program "
            "holds the port"
        )

    return fix


def _pcan_fix(channel: str, bitrate: int, exc: BaseException) -> str:
    del bitrate
    if isinstance(exc, can.CanInterfaceNotImplementedError):
        return (
            "the PCAN-Basic library is not installed (Linux: install `libpcanbasic`; or use the peak_usb SocketCAN "
            "driver)"
        )
    return (
        f"PCAN channel {channel!r} (e.g. PCAN_USBBUS1) could not be opened: is the adapter plugged in and not in use?"
    )


def _gs_usb_fix(channel: str, bitrate: int, exc: BaseException) -> str:
    del bitrate
    if isinstance(exc, (can.CanInterfaceNotImplementedError, ImportError)):
        return (
            "gs_usb needs pyusb (`pip install pyusb`) and libusb; on Linux the kernel gs_usb driver + socketcan "
            "is easier"
        )
    return f"gs_usb adapter index {channel!r} not found or busy: check `lsusb` and udev permissions"


def _virtual_fix(channel: str, bitrate: int, exc: BaseException) -> str:
    del bitrate, exc
    return f"virtual channel {channel!r}: replug the simulated adapter (FaultInjector.replug)"


def _virtual_open(channel: str, bitrate: int, receive_own_messages: bool) -> can.BusABC:
    del bitrate
    return FaultableVirtualBus(channel, receive_own_messages=receive_own_messages)


def _socketcan_open(channel: str, bitrate: int, receive_own_messages: bool) -> can.BusABC:
    del bitrate  # set with `ip link`, not from user space
    state = Path(f"/sys/class/net/{channel}/operstate")
    if state.exists() and state.read_text().strip() == "down":
        raise OSError(errno.ENETDOWN, "Network is down")
    return can.Bus(interface="socketcan", channel=channel, receive_own_messages=receive_own_messages)


def _plain_open(python_can: str) -> Callable[[str, int, bool], can.BusABC]:
    def opener(channel: str, bitrate: int, receive_own_messages: bool) -> can.BusABC:
        return can.Bus(
            interface=python_can, channel=channel, bitrate=bitrate, receive_own_messages=receive_own_messages
        )

    return opener


def _gs_usb_open(channel: str, bitrate: int, receive_own_messages: bool) -> can.BusABC:
    kwargs: dict[str, Any] = {"interface": "gs_usb", "channel": channel, "bitrate": bitrate}
    if channel.isdigit():
        kwargs["index"] = int(channel)
    if receive_own_messages:
        kwargs["receive_own_messages"] = True
    return can.Bus(**kwargs)


@dataclass(frozen=True)
class InterfaceSpec:
    """How to open one kind of CAN interface, and what to tell the user when that fails."""

    name: str
    doc: str
    channel_example: str
    opener: Callable[[str, int, bool], can.BusABC]
    fix: Callable[[str, int, BaseException], str]


#: Every interface :func:`open_bus` knows, by the name used in rig configs.
INTERFACES: dict[str, InterfaceSpec] = {
    spec.name: spec
    for spec in (
        InterfaceSpec(
            "socketcan",
            "Linux SocketCAN (PiPER's USB-CAN, candleLight, PEAK with peak_usb); bitrate is set with `ip link`",
            "can0",
            _socketcan_open,
            _socketcan_fix,
        ),
        InterfaceSpec(
            "virtual",
            "python-can in-process virtual bus with fault injection (simulated devices; no kernel support needed)",
            "sim-left-arm",
            _virtual_open,
            _virtual_fix,
        ),
        InterfaceSpec(
            "slcan",
            "Serial-line CAN adapters (CANable with slcan firmware)",
            "/dev/ttyACM0",
            _plain_open("slcan"),
            _serial_fix("slcan"),
        ),
        InterfaceSpec("pcan", "PEAK PCAN-Basic library", "PCAN_USBBUS1", _plain_open("pcan"), _pcan_fix),
        InterfaceSpec("gs_usb", "candleLight/gs_usb through libusb (no kernel driver)", "0", _gs_usb_open, _gs_usb_fix),
    )
}

# Buses opened here remember how, so an endpoint can reopen them after a failure.
_OPEN_ARGS: weakref.WeakKeyDictionary[can.BusABC, tuple[str, str, int, bool]] = weakref.WeakKeyDictionary()


def open_bus(interface: str, channel: str, bitrate: int, *, receive_own_messages: bool = False) -> can.BusABC:
    """Open a CAN bus, or raise a BusError that says how to fix the problem."""
    spec = INTERFACES.get(interface)
    if spec is None:
        raise BusError(f"unknown CAN interface {interface!r}; known: {', '.join(sorted(INTERFACES))}")
    try:
        bus = spec.opener(channel, bitrate, receive_own_messages)
    except BusError:
        raise
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        raise BusError(
            f"cannot open {interface} CAN {channel!r}: {exc}. Fix: {spec.fix(channel, bitrate, exc)}"
        ) from exc
    _OPEN_ARGS[bus] = (interface, channel, bitrate, receive_own_messages)
    log.info("opened %s CAN %s at %d bit/s", interface, channel, bitrate)
    return bus


def reopener_for(bus: can.BusABC) -> Callable[[], can.BusABC] | None:
    """A function that opens the same bus again, if it was opened by :func:`open_bus`."""
    args = _OPEN_ARGS.get(bus)
    if args is None:
        return None
    interface, channel, bitrate, own = args
    return lambda: open_bus(interface, channel, bitrate, receive_own_messages=own)


def explain_send_error(bus: can.BusABC, exc: BaseException) -> str:
    """The fix hint for a failed send on a bus opened by :func:`open_bus` (empty if unknown)."""
    args = _OPEN_ARGS.get(bus)
    if args is None:
        return ""
    spec = INTERFACES[args[0]]
    return spec.fix(args[1], args[2], exc)


# --------------------------------------------------------------------------- endpoint


@dataclass(frozen=True)
class BusHealth:
    """A snapshot of one endpoint's bus, for faults lists and ``tripilot doctor``."""

    name: str
    up: bool
    faults: tuple[str, ...]
    rx_frames: int
    tx_frames: int
    error_frames: int
    bus_off_events: int
    reconnects: int
    send_failures: int
    handler_errors: int
    last_rx_age_s: float | None


class Watch:
    """Arrival times of a group of arbitration ids: the input to a device's silence check."""

    def __init__(self, name: str, ids: Iterable[int], deadline_s: float) -> None:
        self.name = name
        self.ids = frozenset(ids)
        self.deadline_s = float(deadline_s)
        self.last_rx_s: float | None = None
        self.frames = 0

    def mark(self, now_s: float) -> None:
        self.last_rx_s = now_s
        self.frames += 1

    def age_s(self, now_s: float | None = None) -> float | None:
        """Seconds since the last frame, or None before the first one."""
        if self.last_rx_s is None:
            return None
        return (time.monotonic() if now_s is None else now_s) - self.last_rx_s

    def silent(self, now_s: float | None = None) -> bool:
        """True when no frame arrived for longer than the deadline (or none ever did)."""
        age = self.age_s(now_s)
        return age is None or age > self.deadline_s


class CanEndpoint:
    """One CAN bus with a receive thread, dispatch by id, fault detection and in-process recovery.

    ``reopen`` opens the bus again after a failure; it defaults to the way
    :func:`open_bus` opened ``bus`` (a bus from elsewhere cannot be reopened, so
    its faults are detected and reported but recovery needs the bus itself to
    come back).

    Bus faults (reported by :attr:`faults`):

    * ``bus_off`` - a ``CAN_ERR_BUSOFF`` error frame arrived, or a send said so;
    * ``bus_down: <reason>`` - receive or send raised; the endpoint is reopening;
    * ``can_errors: ...`` - error frames within the last ``error_window_s``.
    """

    def __init__(
        self,
        bus: can.BusABC,
        *,
        name: str = "",
        reopen: Callable[[], can.BusABC] | None = None,
        poll_s: float = 0.005,
        backoff_s: tuple[float, float] = (0.02, 0.5),
        error_window_s: float = 0.5,
        send_timeout_s: float = 0.002,
        send_failures_to_down: int = 3,
    ) -> None:
        self.name = name or str(getattr(bus, "channel_info", "can"))
        self._bus: can.BusABC | None = bus
        self._reopen = reopen or reopener_for(bus)
        self.poll_s = poll_s
        self.backoff_min_s, self.backoff_max_s = backoff_s
        self.error_window_s = error_window_s
        self.send_timeout_s = send_timeout_s
        self.send_failures_to_down = send_failures_to_down
        self._handlers: dict[int, list[Handler]] = {}
        self._watches: dict[int, list[Watch]] = {}
        self._supervisors: list[tuple[Supervisor, float, list[float]]] = []
        self._listeners: list[Callable[[str, str], None]] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        # State (written by the receive thread unless noted).
        self._up = True
        self._bus_off = False
        self._down_reason = ""
        self._pending_failure: str | None = None  # set by senders, acted on by the receive thread
        self._next_reopen_s = 0.0
        self._backoff_s = self.backoff_min_s
        self._probing = False
        self._consecutive_send_failures = 0
        self._last_error_s: float | None = None
        self._last_error_text = ""
        self._recent_errors: deque[float] = deque(maxlen=1024)
        self._last_rx_s: float | None = None
        self.rx_frames = 0
        self.tx_frames = 0
        self.error_frames = 0
        self.bus_off_events = 0
        self.reconnects = 0
        self.send_failures = 0
        self.handler_errors = 0
        self._handler_error_logged: set[int] = set()

    @classmethod
    def open(
        cls,
        interface: str,
        channel: str,
        bitrate: int,
        *,
        name: str = "",
        receive_own_messages: bool = False,
        **kwargs: Any,
    ) -> CanEndpoint:
        """Open a bus with :func:`open_bus` and wrap it (not started yet)."""
        bus = open_bus(interface, channel, bitrate, receive_own_messages=receive_own_messages)
        return cls(bus, name=name or f"{interface}:{channel}", **kwargs)

    # ------------------------------------------------------------------ wiring

    def subscribe(self, arbitration_ids: int | Iterable[int], handler: Handler) -> None:
        """Call ``handler(msg)`` in the receive thread for every frame with one of these ids."""
        ids = [arbitration_ids] if isinstance(arbitration_ids, int) else list(arbitration_ids)
        with self._lock:
            for i in ids:
                self._handlers.setdefault(i, []).append(handler)

    def unsubscribe(self, handler: Handler) -> None:
        with self._lock:
            for i in list(self._handlers):
                self._handlers[i] = [h for h in self._handlers[i] if h != handler]
                if not self._handlers[i]:
                    del self._handlers[i]

    def watch(self, name: str, ids: Iterable[int], deadline_s: float) -> Watch:
        """Track arrival of a device's frames; check ``Watch.silent`` from a supervisor."""
        w = Watch(name, ids, deadline_s)
        with self._lock:
            for i in w.ids:
                self._watches.setdefault(i, []).append(w)
        return w

    def unwatch(self, w: Watch) -> None:
        with self._lock:
            for i in w.ids:
                self._watches[i] = [x for x in self._watches.get(i, []) if x is not w]

    def add_supervisor(self, callback: Supervisor, period_s: float) -> None:
        """Run ``callback(now_s)`` from the receive thread about every ``period_s`` (also while the bus is down)."""
        with self._lock:
            self._supervisors.append((callback, period_s, [0.0]))

    def remove_supervisor(self, callback: Supervisor) -> None:
        with self._lock:
            self._supervisors = [s for s in self._supervisors if s[0] != callback]

    def add_listener(self, callback: Callable[[str, str], None]) -> None:
        """``callback(event, detail)`` on bus events: ``down``, ``up``, ``bus_off``, ``error_frame``."""
        with self._lock:
            self._listeners.append(callback)

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> CanEndpoint:
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name=f"can-rx-{self.name}", daemon=True)
            self._thread.start()
            log.info("CAN endpoint %s started", self.name)
        return self

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        with self._lock:
            bus, self._bus = self._bus, None
        if bus is not None:
            with contextlib.suppress(Exception):
                bus.shutdown()
        log.info(
            "CAN endpoint %s closed (%d rx, %d tx, %d error frames, %d reconnects)",
            self.name,
            self.rx_frames,
            self.tx_frames,
            self.error_frames,
            self.reconnects,
        )

    def __enter__(self) -> CanEndpoint:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ sending

    def send(self, arbitration_id: int, data: bytes | bytearray | Iterable[int]) -> bool:
        """Queue one standard-id data frame; False (and counted) if the bus cannot take it now."""
        bus = self._bus
        if bus is None or not self._up:
            self.send_failures += 1
            return False
        payload = bytes(data)
        msg = can.Message(arbitration_id=arbitration_id, data=payload, dlc=len(payload), is_extended_id=False)
        try:
            bus.send(msg, timeout=self.send_timeout_s)
        except (can.CanError, OSError, ValueError) as exc:
            self.send_failures += 1
            self._consecutive_send_failures += 1
            text = str(exc)
            if (
                "bus-off" in text.lower()
                or _errno_of(exc) in (errno.ENETDOWN, errno.ENODEV)
                or (self._consecutive_send_failures >= self.send_failures_to_down)
            ):
                hint = explain_send_error(bus, exc)
                self._pending_failure = f"send failed: {text}" + (f" ({hint})" if hint else "")
                if "bus-off" in text.lower():
                    self._bus_off = True
            return False
        self.tx_frames += 1
        self._consecutive_send_failures = 0
        if self._probing:  # the controller took a frame after reopening: the bus is back
            self._probing = False
            self._bus_off = False
        return True

    # ------------------------------------------------------------------ state

    @property
    def up(self) -> bool:
        """The bus is open and not known to be failed (frames may still be missing: see watches)."""
        return self._up and not self._bus_off and self._bus is not None

    @property
    def faults(self) -> tuple[str, ...]:
        now = time.monotonic()
        out: list[str] = []
        if self._bus_off:
            out.append("bus_off")
        if not self._up:
            out.append(f"bus_down: {self._down_reason}")
        if self._last_error_s is not None and now - self._last_error_s <= self.error_window_s:
            n = sum(1 for t in self._recent_errors if now - t <= self.error_window_s)
            out.append(f"can_errors: {n} error frames in {self.error_window_s:.1f} s (last: {self._last_error_text})")
        return tuple(out)

    def health(self) -> BusHealth:
        now = time.monotonic()
        return BusHealth(
            name=self.name,
            up=self.up,
            faults=self.faults,
            rx_frames=self.rx_frames,
            tx_frames=self.tx_frames,
            error_frames=self.error_frames,
            bus_off_events=self.bus_off_events,
            reconnects=self.reconnects,
            send_failures=self.send_failures,
            handler_errors=self.handler_errors,
            last_rx_age_s=None if self._last_rx_s is None else now - self._last_rx_s,
        )

    # ------------------------------------------------------------------ receive thread

    def _emit(self, event: str, detail: str) -> None:
        for cb in list(self._listeners):
            try:
                cb(event, detail)
            except Exception:
                log.exception("CAN %s: listener failed on %s", self.name, event)

    def _fail(self, reason: str, now: float) -> None:
        with self._lock:
            bus, self._bus = self._bus, None
        if bus is not None:
            with contextlib.suppress(Exception):
                bus.shutdown()
        if self._up:
            log.warning("CAN %s down: %s; reopening with backoff", self.name, reason)
        self._up = False
        self._probing = False
        self._down_reason = reason
        self._next_reopen_s = now + self._backoff_s
        self._backoff_s = min(self._backoff_s * 2.0, self.backoff_max_s)
        self._emit("down", reason)

    def _try_reopen(self, now: float) -> None:
        if now < self._next_reopen_s:
            return
        if self._reopen is None:
            self._next_reopen_s = now + self.backoff_max_s
            self._down_reason = f"{self._down_reason.split(' [')[0]} [cannot reopen: bus not opened by open_bus]"
            return
        try:
            bus = self._reopen()
        except BusError as exc:
            self._next_reopen_s = now + self._backoff_s
            self._backoff_s = min(self._backoff_s * 2.0, self.backoff_max_s)
            log.debug("CAN %s reopen failed: %s", self.name, exc)
            return
        with self._lock:
            self._bus = bus
        self.reconnects += 1
        self._up = True
        self._probing = True
        self._consecutive_send_failures = 0
        log.info("CAN %s reopened (reconnect %d)", self.name, self.reconnects)
        self._emit("up", "reopened")

    def _on_error_frame(self, msg: can.Message, now: float) -> None:
        self.error_frames += 1
        text = describe_error_frame(msg)
        self._emit("error_frame", text)
        if msg.arbitration_id & CAN_ERR_BUSOFF:
            self.bus_off_events += 1
            self._bus_off = True
            self._last_error_s = now
            self._last_error_text = text
            self._recent_errors.append(now)
            self._emit("bus_off", text)
            self._fail("bus-off", now)
            return
        if msg.arbitration_id & CAN_ERR_RESTARTED:
            return  # informational: the controller left bus-off
        self._last_error_s = now
        self._last_error_text = text
        self._recent_errors.append(now)

    def _dispatch(self, msg: can.Message, now: float) -> None:
        self.rx_frames += 1
        self._last_rx_s = now
        if self._probing:
            self._probing = False
        if self._bus_off:
            self._bus_off = False
            self._backoff_s = self.backoff_min_s
        aid = msg.arbitration_id
        for w in self._watches.get(aid, ()):
            w.mark(now)
        for h in self._handlers.get(aid, ()):
            try:
                h(msg)
            except Exception:
                self.handler_errors += 1
                if id(h) not in self._handler_error_logged:
                    self._handler_error_logged.add(id(h))
                    log.exception("CAN %s: handler for 0x%x failed (logged once per handler)", self.name, aid)

    def _run_supervisors(self, now: float) -> None:
        for cb, period, last in self._supervisors:
            if now - last[0] >= period:
                last[0] = now
                try:
                    cb(now)
                except Exception:
                    self.handler_errors += 1
                    log.exception("CAN %s: supervisor failed", self.name)

    def _run(self) -> None:
        while not self._stop.is_set():
            now = time.monotonic()
            pending = self._pending_failure
            if pending is not None:
                self._pending_failure = None
                if self._bus is not None:
                    self._fail(pending, now)
            bus = self._bus
            if bus is None:
                self._try_reopen(now)
                self._run_supervisors(now)
                if self._bus is None:
                    self._stop.wait(min(self.poll_s, max(0.0, self._next_reopen_s - now)) or self.poll_s)
                continue
            try:
                msg = bus.recv(timeout=self.poll_s)
            except (can.CanError, OSError, ValueError) as exc:
                now = time.monotonic()
                hint = explain_send_error(bus, exc)
                self._fail(f"receive failed: {exc}" + (f" ({hint})" if hint else ""), now)
                continue
            now = time.monotonic()
            # Drain what is queued before any supervisor judges silence: if this thread was starved, the frames
            # that arrived meanwhile are in the queue, and the device was not silent.
            drained = 0
            while msg is not None:
                if msg.is_error_frame:
                    self._on_error_frame(msg, now)
                    if self._bus is None:
                        break
                else:
                    if self._up and not self._probing:
                        self._backoff_s = self.backoff_min_s
                    self._dispatch(msg, now)
                drained += 1
                if drained >= _DRAIN_MAX:
                    break
                try:
                    msg = bus.recv(timeout=0.0)
                except (can.CanError, OSError, ValueError) as exc:
                    self._fail(f"receive failed: {exc}", time.monotonic())
                    break
            self._run_supervisors(time.monotonic())
