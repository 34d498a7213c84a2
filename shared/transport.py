"""Zenoh sessions and the per-service runtime (:class:`Node`).

One factory, :func:`open_session`, builds every session from :class:`ZenohConfig`:
client mode behind a router (the default; ``tripilot router`` is that router) or
peer mode, explicit TCP endpoints, multicast scouting off. A client whose router
is not up yet retries with exponential backoff, logging what it waits for, so
services may start in any order.

:class:`Node` wraps one session for one service: it declares the service's
liveliness token, typed publishers that stamp headers, latest-value
subscribers, queryables, a raw ping echo (the benchmarks' baseline) and the
``stats`` queryable, and watches who else is up and whether the router is
(:mod:`.presence`). Every payload is decoded and validated at the edge; a bad
one is counted, logged once per kind, and dropped.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import re
import struct
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Generic, Literal, TypeVar

import zenoh

from . import keys
from . import messages as m
from .clock import SYSTEM_CLOCK, Clock
from .config import section, setting
from .errors import ConfigError, MessageError, TransportError
from .loop import RateLoop, Samples
from .presence import Presence

log = logging.getLogger(__name__)

M = TypeVar("M", bound=m.Message)
R = TypeVar("R", bound=m.Message)

DEFAULT_ROUTER = "tcp/127.0.0.1:7447"


@dataclass(frozen=True)
class TlsConfig:
    """This identity's certificate for `tls/` and `quic/` endpoints (mutual authentication; `tripilot certs`)."""

    root_ca: str = setting("", "CA certificate (PEM) that every peer's certificate must chain to")
    certificate: str = setting("", "This identity's certificate (PEM); its common name is the identity")
    private_key: str = setting("", "This identity's private key (PEM; keep it mode 0600)")
    verify_name_on_connect: bool = setting(
        True, "Check that the router's certificate names the host in the endpoint (off only for tests)"
    )

    @property
    def configured(self) -> bool:
        return bool(self.root_ca or self.certificate or self.private_key)

    def validate(self) -> None:
        if not self.configured:
            return
        for name in ("root_ca", "certificate", "private_key"):
            path = getattr(self, name)
            if not path:
                raise ConfigError("TLS needs root_ca, certificate and private_key (tripilot certs)", field=name)
            if not os.path.isfile(path):
                raise ConfigError(f"{path} does not exist (create it with `tripilot certs`)", field=name)
        if os.stat(self.private_key).st_mode & 0o077:
            raise ConfigError(f"{self.private_key} is readable by other users: chmod 600 it", field="private_key")


def _secure(ep: str) -> bool:
    return ep.split("/", 1)[0] in ("tls", "quic")


def _loopback(ep: str) -> bool:
    host = ep.partition("/")[2].split("#", 1)[0].rpartition(":")[0].strip("[]")
    return ep.startswith("unixsock-stream/") or host in ("localhost", "::1") or host.startswith("127.")


@dataclass(frozen=True)
class ZenohConfig:
    """How a service joins the Zenoh network."""

    mode: Literal["client", "peer"] = setting(
        "client", "client: talk through the router(s) in `connect`; peer: connect to other peers directly"
    )
    connect: tuple[str, ...] = setting((DEFAULT_ROUTER,), "Endpoints to connect to, e.g. tcp/10.0.0.2:7447")
    listen: tuple[str, ...] = setting((), "Endpoints to listen on (peers, routers), e.g. tcp/0.0.0.0:7447")
    multicast_scouting: bool = setting(False, "Discover peers by UDP multicast (off: explicit endpoints only)")
    shared_memory: bool = setting(False, "Zenoh shared memory for large payloads on one host (bypasses shaped links)")
    lease_ms: int = setting(3000, "Transport lease: a frozen peer is dropped after this long", min=500, unit="ms")
    connect_timeout_s: float = setting(
        0.0, "Give up connecting after this long (0 = keep retrying until stopped)", min=0.0, unit="s"
    )
    reconnect_ms: int = setting(
        250,
        "After a link drops, try the router again this often (Zenoh's own default backs off from 1 s to 4 s, so "
        "control came back about 1.1 s after a 2 s outage ended; with 250 ms, within about 0.3 s)",
        min=50,
        max=10_000,
        unit="ms",
    )
    bulk_queue_batches: int = setting(
        16,
        "Transmit queue per link for bulk data (cameras, lidar), in Zenoh batches of 64 KB (16 is Zenoh's most): "
        "a few depth frames, so that a receiver that falls behind for a moment does not lose them (Zenoh's default, "
        "2, holds a third of one); control traffic has its own queues and goes first",
        min=1,
        max=16,
    )
    tls: TlsConfig = section(TlsConfig, "Certificates for tls/ and quic/ endpoints (mutual authentication)")

    def security(self) -> str:
        """One line naming the link security in use (every service logs it at start)."""
        eps = (*self.connect, *self.listen)
        secure = [ep for ep in eps if _secure(ep)]
        if eps and len(secure) == len(eps):
            return f"TLS with mutual authentication, identity {self.tls.certificate} (CA {self.tls.root_ca})"
        plain = [ep for ep in eps if not _secure(ep)]
        text = "plain TCP (unencrypted, unauthenticated: localhost or one trusted LAN only)"
        if secure:
            text = f"mixed: TLS on {', '.join(secure)}; {text} on {', '.join(plain)}"
        return text

    def exposed_plain(self) -> list[str]:
        """Plain endpoints that leave this host (worth a warning)."""
        return [ep for ep in (*self.connect, *self.listen) if not _secure(ep) and not _loopback(ep)]

    def validate(self) -> None:
        for name, eps in (("connect", self.connect), ("listen", self.listen)):
            for ep in eps:
                try:
                    check_endpoint(ep, listen=name == "listen")
                except ValueError as exc:
                    raise ConfigError(str(exc), field=name) from None
        if self.mode == "client" and not self.connect:
            raise ConfigError("mode 'client' needs at least one `connect` endpoint (the router)", field="connect")
        if any(_secure(ep) for ep in (*self.connect, *self.listen)) and not self.tls.configured:
            raise ConfigError(
                "tls/ and quic/ endpoints need zenoh.tls.root_ca, certificate and private_key (tripilot certs)",
                field="tls",
            )


def _zerror(exc: BaseException) -> str:
    """Zenoh's error text without its Rust source locations."""
    text = re.sub(r"\s+at /\S+\.rs:\d+\.?", "", str(exc)).strip()
    return text.splitlines()[0][:200] if text else type(exc).__name__


_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream")
_LABEL = r"[A-Za-z0-9_](?:[A-Za-z0-9_-]*[A-Za-z0-9_])?"
#: A DNS name, an IPv4 address, or an IPv6 address in brackets (no slashes, spaces or empty labels).
_HOST_RE = re.compile(rf"\[[0-9A-Fa-f:.]+(?:%[\w.-]+)?\]|{_LABEL}(?:\.{_LABEL})*\.?")


def check_endpoint(ep: str, *, listen: bool) -> None:
    """A Zenoh locator we can use: PROTO/HOST:PORT (a bad one would otherwise read as "router not reachable")."""
    proto, sep, rest = ep.partition("/")
    if not sep or proto not in _PROTOCOLS:
        raise ValueError(f"endpoint {ep!r} must look like tcp/HOST:PORT (protocols: {', '.join(_PROTOCOLS)})")
    if proto == "unixsock-stream":
        return
    host, colon, port = rest.split("#", 1)[0].rpartition(":")
    if not colon or not host:
        raise ValueError(f"endpoint {ep!r} needs a host and a port, e.g. {proto}/127.0.0.1:7447")
    if not _HOST_RE.fullmatch(host):
        # e.g. "tcp//127.0.0.1:7447": zenoh would take "/127.0.0.1" for a host name and retry it forever.
        raise ValueError(
            f"endpoint {ep!r}: {host!r} is not a host name or address; write {proto}/HOST:PORT, "
            f"e.g. {proto}/127.0.0.1:7447 or {proto}/[::1]:7447"
        )
    lowest = 0 if listen else 1
    if not port.isdigit() or not lowest <= int(port) <= 65535:
        raise ValueError(f"endpoint {ep!r}: port must be a number from {lowest} to 65535")


def zenoh_config(
    cfg: ZenohConfig, mode: str | None = None, access_control: dict[str, Any] | None = None
) -> zenoh.Config:
    """Translate our config into Zenoh's (json5 keys of zenoh 1.x)."""
    zc = zenoh.Config()
    zc.insert_json5("mode", json.dumps(mode or cfg.mode))
    zc.insert_json5("connect/endpoints", json.dumps(list(cfg.connect)))
    zc.insert_json5("listen/endpoints", json.dumps(list(cfg.listen)))
    zc.insert_json5("scouting/multicast/enabled", json.dumps(cfg.multicast_scouting))
    zc.insert_json5("transport/shared_memory/enabled", json.dumps(cfg.shared_memory))
    zc.insert_json5("transport/link/tx/lease", json.dumps(cfg.lease_ms))
    zc.insert_json5("transport/link/tx/keep_alive", json.dumps(4))
    zc.insert_json5("transport/link/tx/queue/size/data_low", json.dumps(cfg.bulk_queue_batches))
    retry = {"period_init_ms": cfg.reconnect_ms, "period_max_ms": cfg.reconnect_ms, "period_increase_factor": 1.0}
    zc.insert_json5("connect/retry", json.dumps(retry))
    if cfg.tls.configured:
        tls = {
            "root_ca_certificate": cfg.tls.root_ca,
            "listen_certificate": cfg.tls.certificate,
            "listen_private_key": cfg.tls.private_key,
            "connect_certificate": cfg.tls.certificate,
            "connect_private_key": cfg.tls.private_key,
            "enable_mtls": True,
            "verify_name_on_connect": cfg.tls.verify_name_on_connect,
        }
        zc.insert_json5("transport/link/tls", json.dumps(tls))
    if access_control is not None:
        zc.insert_json5("access_control", json.dumps(access_control))
    return zc


def open_session(
    cfg: ZenohConfig,
    *,
    mode: str | None = None,
    stop: threading.Event | None = None,
    what: str = "service",
    access_control: dict[str, Any] | None = None,
) -> zenoh.Session:
    """Open a Zenoh session, retrying with backoff while the router is unreachable."""
    delay = 0.2
    t0 = time.monotonic()
    attempt = 0
    while True:
        attempt += 1
        try:
            session = zenoh.open(zenoh_config(cfg, mode, access_control))
        except zenoh.ZError as exc:
            if (mode or cfg.mode) == "router" or not cfg.connect:
                # Nothing to wait for: a listener that cannot open (port in use, address not on this host) fails.
                where = ", ".join(cfg.listen) or "(nothing)"
                raise TransportError(
                    f"{what}: cannot open a zenoh session listening on {where}: {_zerror(exc)}. "
                    "Is another router or service already using that port?"
                ) from None
            waited = time.monotonic() - t0
            if cfg.connect_timeout_s and waited >= cfg.connect_timeout_s:
                where = ", ".join(cfg.connect)
                raise TransportError(
                    f"{what}: could not reach {where} within {cfg.connect_timeout_s:.0f} s: {_zerror(exc)}. "
                    "Is `tripilot router` running there, and is the endpoint right (--connect tcp/HOST:PORT)?"
                ) from None
            level = logging.WARNING if attempt == 1 or attempt % 10 == 0 else logging.DEBUG
            log.log(
                level,
                "%s: router %s not reachable yet (attempt %d: %s): retrying in %.1f s",
                what,
                ", ".join(cfg.connect),
                attempt,
                _zerror(exc),
                delay,
            )
            if stop is not None and stop.wait(delay):
                raise TransportError(f"{what}: stopped while waiting for the router") from None
            if stop is None:
                time.sleep(delay)
            delay = min(delay * 2, 5.0)
            continue
        log.info(
            "%s: zenoh session %s open (mode %s, connect %s, listen %s)",
            what,
            session.zid(),
            mode or cfg.mode,
            list(cfg.connect),
            list(cfg.listen),
        )
        log.info("%s: link security: %s", what, cfg.security())
        exposed = cfg.exposed_plain()
        if exposed:
            log.warning(
                "%s: plain TCP beyond this host (%s): anyone on that network can read and send; use tls/ endpoints",
                what,
                ", ".join(exposed),
            )
        return session


_QOS: dict[str, dict[str, Any]] = {
    "control": {
        "priority": zenoh.Priority.REAL_TIME,
        "express": True,
        "congestion_control": zenoh.CongestionControl.DROP,
    },
    "cue": {
        "priority": zenoh.Priority.INTERACTIVE_HIGH,
        "express": True,
        "congestion_control": zenoh.CongestionControl.DROP,
    },
    "bulk": {"priority": zenoh.Priority.DATA_LOW, "express": False, "congestion_control": zenoh.CongestionControl.DROP},
    "event": {
        "priority": zenoh.Priority.REAL_TIME,
        "express": True,
        "congestion_control": zenoh.CongestionControl.BLOCK,
    },
    "raw": {"priority": zenoh.Priority.REAL_TIME, "express": True, "congestion_control": zenoh.CongestionControl.DROP},
}


@dataclass(frozen=True)
class Received(Generic[M]):
    """A decoded message and when it arrived, on the receiver's monotonic clock.

    ``excess_ns`` is how much longer this message took than the quickest one seen from its sender
    (:class:`SenderClock`): a message buffered through a stall arrives with the stall as excess. Ages
    count from ``t_sent_ns``, the arrival time less that excess, so a message is never younger than it
    was when its sender stamped it, whatever its arrival time says.
    """

    msg: M
    t_recv_ns: int
    excess_ns: int = 0

    @property
    def t_sent_ns(self) -> int:
        """When the sender stamped it, on our clock (plus the sender's quickest observed delivery)."""
        return self.t_recv_ns - self.excess_ns

    def age_s(self, now_ns: int | None = None) -> float:
        return ((now_ns if now_ns is not None else time.monotonic_ns()) - self.t_sent_ns) * 1e-9


class SenderClock:
    """Judges a message's age on its sender's clock without assuming the two clocks are synchronised.

    For each sender (source, session) it keeps the smallest ``arrival - send`` offset observed, i.e.
    clock offset plus the quickest delivery. A message's *excess delay* is its own offset minus that
    minimum: zero on an idle network, the stall's length for a message buffered through a stall. The
    minimum is taken over the last ``window`` one-second buckets that saw traffic (not wall time), so
    it survives a stall of any length, follows clock drift, and re-baselines within about ``window``
    seconds after a lasting change of path latency (until then such messages count as late: safe).
    The first message of a sender has excess 0: it can only look as old as its arrival, never younger.
    """

    BUCKET_NS = 1_000_000_000

    def __init__(self, window: int = 10, max_senders: int = 64) -> None:
        self.window = window
        self.max_senders = max_senders
        self._buckets: dict[tuple[str, int], deque[list[int]]] = {}

    def excess_ns(self, sender: tuple[str, int], t_sent_ns: int, t_recv_ns: int) -> int:
        offset = t_recv_ns - t_sent_ns
        buckets = self._buckets.get(sender)
        if buckets is None:
            if len(self._buckets) >= self.max_senders:
                self._buckets.pop(next(iter(self._buckets)))
            buckets = self._buckets[sender] = deque(maxlen=self.window)
        if not buckets or t_recv_ns - buckets[-1][0] >= self.BUCKET_NS:
            buckets.append([t_recv_ns, offset])
        elif offset < buckets[-1][1]:
            buckets[-1][1] = offset
        best = min(b[1] for b in buckets)
        return max(0, offset - best)

    def forget(self, sender: tuple[str, int]) -> None:
        self._buckets.pop(sender, None)


class Publisher(Generic[M]):
    """Publishes one message type on one key, stamping headers."""

    def __init__(self, node: Node, spec: keys.KeySpec, key: str) -> None:
        self.spec = spec
        self.key = key
        cls = spec.message_type()
        self._stamp = m.Stamper(node.source, cls.VERSION if cls else 1, node.clock)
        self._pub = node.session.declare_publisher(key, **_QOS[spec.qos])
        self.sent = 0

    def header(self) -> m.Header:
        return self._stamp()

    def put(self, msg: M) -> None:
        self._pub.put(m.encode(msg))
        self.sent += 1

    def undeclare(self) -> None:
        self._pub.undeclare()


class Latest(Generic[M]):
    """Latest-value subscriber: keeps only the newest message, never a queue.

    Out-of-order or replayed messages from the same sender (source and session; sequence not
    increasing) are dropped and counted. A new session under a known source name (a restarted
    process) starts its own sequence and is accepted; late messages of the sessions it replaced are
    dropped. Every accepted message carries its excess delay by the sender's clock (:class:`SenderClock`).
    ``on_message`` (optional) runs in Zenoh's thread right after a message is accepted; keep it short.
    """

    #: Sessions remembered per source as replaced (their late messages are dropped).
    RETIRED_SESSIONS = 4

    def __init__(
        self,
        node: Node,
        spec: keys.KeySpec,
        key: str,
        cls: type[M],
        on_message: Callable[[Received[M]], None] | None = None,
    ) -> None:
        self.key = key
        self.cls = cls
        self._node = node
        self._lock = threading.Lock()
        self._latest: Received[M] | None = None
        self._last_seq: dict[str, tuple[int, int]] = {}  # source -> (session, last seq)
        self._retired: dict[str, deque[int]] = {}
        self.clock = SenderClock()
        self._on_message = on_message
        self.received = 0
        self.dropped_old = 0
        self.gaps = 0
        self.new_sessions = 0
        self._session_logged_ns = -(1 << 62)
        self._sub = node.session.declare_subscriber(key, self._handle)

    def _handle(self, sample: zenoh.Sample) -> None:
        t_recv = time.monotonic_ns()
        try:
            msg = m.decode(sample.payload.to_bytes(), expect=self.cls)
        except MessageError as exc:
            self._node.bad_message(str(sample.key_expr), exc)
            return
        except Exception as exc:  # decode promises MessageError only; never let a payload raise in zenoh's thread
            self._node.bad_message(str(sample.key_expr), MessageError("malformed", type(exc).__name__))
            return
        h = msg.header
        with self._lock:
            known = self._last_seq.get(h.source)
            if known is not None and known[0] != h.session:
                retired = self._retired.setdefault(h.source, deque(maxlen=self.RETIRED_SESSIONS))
                if h.session in retired:
                    self.dropped_old += 1  # a late message of a session that has been replaced
                    return
                retired.append(known[0])
                self.clock.forget((h.source, known[0]))
                self.new_sessions += 1
                if t_recv - self._session_logged_ns >= 5_000_000_000:  # forged sessions cannot flood the log
                    self._session_logged_ns = t_recv
                    log.info("%s: %s restarted (new session): its sequence starts again", self.key, h.source)
                known = None
            if known is not None and h.seq <= known[1]:
                self.dropped_old += 1
                return
            if known is not None and h.seq > known[1] + 1:
                self.gaps += h.seq - known[1] - 1
            self._last_seq[h.source] = (h.session, h.seq)
            excess = self.clock.excess_ns((h.source, h.session), h.t_mono_ns, t_recv)
            rec = Received(msg, t_recv, excess)
            self._latest = rec
            self.received += 1
        if self._on_message is not None:
            try:
                self._on_message(rec)
            except Exception as exc:  # a handler bug must not kill zenoh's thread, nor flood the log
                self._node.handler_failed(self.key, exc)

    def get(self) -> Received[M] | None:
        with self._lock:
            return self._latest

    def fresh(self, max_age_s: float, now_ns: int | None = None) -> Received[M] | None:
        """The latest message if it is at most ``max_age_s`` old (receiver clock, less its excess delay), else None."""
        rec = self.get()
        if rec is None or rec.age_s(now_ns) > max_age_s:
            return None
        return rec

    def undeclare(self) -> None:
        self._sub.undeclare()


class Node:
    """One service's presence on the network: session, token, endpoints, counters."""

    def __init__(
        self,
        service: str,
        robot_id: str,
        cfg: ZenohConfig,
        *,
        stop: threading.Event | None = None,
        session: zenoh.Session | None = None,
        clock: Clock = SYSTEM_CLOCK,
    ) -> None:
        self.service = service
        self.clock = clock
        self.robot_id = keys.check_robot_id(robot_id)
        self.source = m.source_name(service)
        self.t_start = time.monotonic()
        self.session = session if session is not None else open_session(cfg, stop=stop, what=service)
        self._owns_session = session is None
        watch_router = session is None and cfg.mode == "client"
        self._bad_lock = threading.Lock()
        self.bad_counts: dict[str, int] = {}
        self._bad_logged: set[tuple[str, str]] = set()
        self.handler_errors: dict[str, int] = {}
        self.loops: list[RateLoop] = []
        self.counters: dict[str, float] = {}
        self.latencies: dict[str, Samples] = {}
        self._declared: list[Any] = []
        instance = self.source.split("@", 1)[1].replace(":", "-").replace(".", "-")
        alive_key = keys.ALIVE.key(self.robot_id, service=service, instance=instance)
        self._token = self.session.liveliness().declare_token(alive_key)
        # Who else is up (every robot id) and whether the router is: missing peers and router loss are logged.
        self.presence = Presence(self.session, service, self.robot_id, watch_router=watch_router)
        self._ping_echo = self.session.declare_publisher(
            keys.PING_ECHO.key(self.robot_id, service=service), **_QOS["raw"]
        )
        self._declared.append(
            self.session.declare_subscriber(keys.PING.key(self.robot_id, service=service), self._on_ping)
        )
        self.queryable(keys.STATS.key(self.robot_id, service=service), None, self._stats_reply)
        self._clock_stamp = m.Stamper(self.source, m.ClockReply.VERSION, clock)
        self._declared.append(
            self.session.declare_queryable(keys.CLOCK.key(self.robot_id, service=service), self._on_clock)
        )
        if clock.offset_ns:
            log.warning("%s: clock deliberately offset by %+.3f s (testing)", service, clock.offset_ns * 1e-9)
        log.info("%s: up as %s (robot id %s)", service, self.source, self.robot_id)

    # -- endpoints -----------------------------------------------------------------

    def publisher(self, spec: keys.KeySpec, **params: str) -> Publisher[Any]:
        return Publisher(self, spec, spec.key(self.robot_id, **params))

    def latest(
        self, spec: keys.KeySpec, cls: type[M], on_message: Callable[[Received[M]], None] | None = None, **params: str
    ) -> Latest[M]:
        sub = Latest(self, spec, spec.key(self.robot_id, **params), cls, on_message)
        self._declared.append(sub)
        return sub

    def queryable(self, key: str, request_cls: type[m.Message] | None, handler: Callable[[Any], m.Message]) -> None:
        """Serve ``key``: decode the request (if a type is given), answer ``handler``'s reply."""

        def on_query(query: zenoh.Query) -> None:
            try:
                req = None
                if request_cls is not None:
                    if query.payload is None:
                        raise MessageError("malformed", "empty request")
                    req = m.decode(query.payload.to_bytes(), expect=request_cls)
                reply = m.encode(handler(req))
            except MessageError as exc:
                self.bad_message(key, exc)
                with contextlib.suppress(zenoh.ZError):
                    query.reply_err(str(exc).encode())
                return
            except Exception as exc:
                self.handler_failed(key, exc)
                with contextlib.suppress(zenoh.ZError):
                    query.reply_err(f"internal error: {type(exc).__name__}".encode())
                return
            with contextlib.suppress(zenoh.ZError):
                query.reply(key, reply)

        self._declared.append(self.session.declare_queryable(key, on_query))

    def request(self, key: str, req: m.Message | None, reply_cls: type[R], timeout_s: float = 2.0) -> R:
        """Ask a queryable and return its validated reply; raise TransportError if none comes."""
        payload = m.encode(req) if req is not None else None
        errors: list[str] = []
        for reply in self.session.get(key, payload=payload, timeout=timeout_s):
            if reply.ok is not None:
                try:
                    return m.decode(reply.ok.payload.to_bytes(), expect=reply_cls)
                except MessageError as exc:
                    self.bad_message(key, exc)
                    errors.append(str(exc))
            elif reply.err is not None:
                errors.append(reply.err.payload.to_bytes().decode(errors="replace"))
        detail = "; ".join(errors) if errors else f"no answer within {timeout_s:.1f} s (is the service running?)"
        raise TransportError(f"request to {key} failed: {detail}")

    def header_stamper(self, cls: type[m.Message]) -> m.Stamper:
        return m.Stamper(self.source, cls.VERSION, self.clock)

    # -- accounting ------------------------------------------------------------------

    def bad_message(self, key: str, exc: MessageError) -> None:
        """Count a rejected payload; log it once per (kind, key)."""
        with self._bad_lock:
            self.bad_counts[exc.kind] = self.bad_counts.get(exc.kind, 0) + 1
            first = (exc.kind, key) not in self._bad_logged
            self._bad_logged.add((exc.kind, key))
        if first:
            log.warning(
                "%s: rejected a payload on %s (%s); further ones of this kind are counted, not logged",
                self.service,
                key,
                exc,
            )
        else:
            log.debug("%s: rejected payload on %s: %s", self.service, key, exc)

    def handler_failed(self, key: str, exc: BaseException) -> None:
        """A callback raised (a bug, not a bad payload): count it; the traceback once per (key, type), then debug."""
        what = type(exc).__name__
        with self._bad_lock:
            n = self.handler_errors.get(key, 0) + 1
            self.handler_errors[key] = n
            first = (what, key) not in self._bad_logged
            self._bad_logged.add((what, key))
        if first:
            log.error(
                "%s: handler for %s failed (%s); further failures of this kind are counted, not logged",
                self.service,
                key,
                what,
                exc_info=exc,
            )
        else:
            log.debug("%s: handler for %s failed again (%d): %s", self.service, key, n, exc)

    @property
    def bad_total(self) -> int:
        with self._bad_lock:
            return sum(self.bad_counts.values())

    def latency(self, name: str) -> Samples:
        s = self.latencies.get(name)
        if s is None:
            s = self.latencies[name] = Samples()
        return s

    def _on_ping(self, sample: zenoh.Sample) -> None:
        t = time.monotonic_ns()
        self._ping_echo.put(struct.pack("<q", t) + sample.payload.to_bytes())

    def _on_clock(self, query: zenoh.Query) -> None:
        """Answer a clock query at once (no decoding first): the receive stamp is what the asker measures."""
        t2 = self.clock.mono_ns()
        w2 = self.clock.wall_ns()
        reply = m.ClockReply(
            header=self._clock_stamp(),
            service=self.service,
            host=m.source_host(self.source),
            recv_mono_ns=t2,
            recv_wall_ns=w2,
            reply_mono_ns=self.clock.mono_ns(),
        )
        query.reply(str(query.key_expr), m.encode(reply))

    def stats(self) -> m.ServiceStats:
        with self._bad_lock:
            bad = dict(self.bad_counts)
        return m.ServiceStats(
            header=m.Stamper(self.source, clock=self.clock)(),
            service=self.service,
            uptime_s=time.monotonic() - self.t_start,
            loops=tuple(lp.stats() for lp in self.loops),
            bad_messages=bad,
            counters={**self.counters, "handler_errors": float(sum(self.handler_errors.values()))},
            latencies_ms={k: v.summary() for k, v in self.latencies.items()},
        )

    def _stats_reply(self, _req: Any) -> m.Message:
        return self.stats()

    def close(self) -> None:
        for lp in self.loops:
            log.info("%s: %s", self.service, lp.summary_line())
        self.presence.close()
        with contextlib.suppress(zenoh.ZError):
            self._token.undeclare()
        if self._owns_session:
            self.session.close()
        log.info("%s: stopped", self.service)
