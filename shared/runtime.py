"""What every service process shares: logging, signals, and the common config fields.

A service module exposes a config dataclass whose first fields are those of
:class:`ServiceBase` (``robot_id``, ``log_level``, ``zenoh``) and a
``run(cfg, stop) -> int`` function. ``stop`` is set on SIGINT/SIGTERM; ``run``
must then leave its devices in a safe state and return.
"""

from __future__ import annotations

import logging
import signal
import socket
import sys
import threading
from dataclasses import dataclass
from types import FrameType
from typing import Any, Literal

from .config import section, setting
from .errors import ConfigError
from .transport import ZenohConfig

LogLevel = Literal["DEBUG", "INFO", "WARNING", "ERROR"]


@dataclass(frozen=True)
class ServiceBase:
    """Fields every service config starts with."""

    robot_id: str = setting("robot", "Robot id; every key lives under tripilot/<robot_id>/")
    log_level: LogLevel = setting("INFO", "Logging level")
    zenoh: ZenohConfig = section(ZenohConfig, "Zenoh session")

    def validate(self) -> None:
        from .keys import check_robot_id

        try:
            check_robot_id(self.robot_id)
        except ValueError as exc:
            raise ConfigError(str(exc), field="robot_id") from None


class _StderrHandler(logging.StreamHandler):  # type: ignore[type-arg]
    """Writes to whatever ``sys.stderr`` is at each record, not the one it was made with: a service run
    in-process under a test runner that swaps stderr per test must not keep a closed stream."""

    def __init__(self) -> None:
        super().__init__(sys.stderr)

    @property
    def stream(self) -> Any:
        return sys.stderr

    @stream.setter
    def stream(self, _value: Any) -> None:
        pass


def setup_logging(level: str = "INFO") -> None:
    """One line per event: time, level, logger, message."""
    root = logging.getLogger()
    if not any(getattr(h, "_tripilot", False) for h in root.handlers):
        handler = _StderrHandler()
        handler.setFormatter(
            logging.Formatter("%(asctime)s.%(msecs)03d %(levelname)-7s %(name)s: %(message)s", "%H:%M:%S")
        )
        handler._tripilot = True  # type: ignore[attr-defined]
        root.addHandler(handler)
    root.setLevel(level)
    # Zenoh's own Rust logging is configured through RUST_LOG; keep Python-side noise down.
    logging.getLogger("zenoh").setLevel(max(logging.WARNING, logging.getLevelName(level)))


def install_stop_signals(stop: threading.Event) -> None:
    """SIGINT/SIGTERM set ``stop``; a second signal exits at once."""

    def handler(signum: int, _frame: FrameType | None) -> None:
        if stop.is_set():
            logging.getLogger(__name__).warning("second %s: exiting now", signal.Signals(signum).name)
            raise SystemExit(130)
        logging.getLogger(__name__).info("%s: shutting down", signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)


def port_in_use(host: str, port: int) -> bool:
    """Something on this machine already listens on ``host:port`` (TCP).

    The probe sets SO_REUSEADDR like the servers do, so a port that a stopped server left in
    TIME_WAIT counts as free; a listener counts as in use.
    """
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except socket.gaierror:
        return False  # an unknown host is the server's own error to report
    for family, kind, proto, _name, addr in infos:
        with socket.socket(family, kind, proto) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                s.bind(addr)
            except OSError:
                return True
    return False
