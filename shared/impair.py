"""User-space proxies that impair one link on loopback: TCP (delay, jitter, stalls, flaps, bandwidth) and UDP (loss).

Tests (and benchmarks) put it between a Zenoh client and its router to see what the services do when the
network misbehaves, with no root, no netem and no network namespace::

    with ImpairedLink(router_port) as link:          # listens on 127.0.0.1:<link.port>
        station = Node("station", rid, zenoh_cfg(link.port))
        link.set(delay_ms=20, jitter_ms=5)             # one-way, each direction
        link.stall(2.0)                                # hold every byte for 2 s, then release them in order
        link.flap(1.0)                                 # cut every connection, refuse new ones for 1 s
        link.set(bandwidth_bps=200_000)                # cap each direction's throughput

API (all thread-safe, callable while traffic flows):

* ``ImpairedLink(target_port, *, target_host="127.0.0.1", listen_host="127.0.0.1", listen_port=0, delay_ms=0,
  jitter_ms=0, bandwidth_bps=None, seed=None)``: forward ``listen_host:listen_port`` (0 = pick a free one) to
  the target.
* ``start()`` / ``close()``, or use it as a context manager. ``port`` and ``endpoint`` ("tcp/HOST:PORT")
  say where to connect.
* ``set(delay_ms=, jitter_ms=, bandwidth_bps=)``: change the impairment; None leaves a value as it is
  (``bandwidth_bps=0`` removes the cap).
* ``stall(seconds)``: from now on, forward nothing in either direction for ``seconds``; bytes keep being
  read (so the senders' sockets do not back up) and are released in order when the stall ends - what a
  blocked TCP path does to a latest-value stream. ``stalled`` says whether one is in progress.
* ``disconnect()``: close every open connection at once (both ends see the connection drop).
* ``flap(down_s)``: ``disconnect()`` and refuse new connections for ``down_s`` seconds.
* ``stats()``: bytes forwarded per direction, connections accepted, connections cut.

Semantics. Each direction of each connection is a FIFO of chunks stamped with a release time
``arrival + delay + uniform(-jitter, +jitter)``, never earlier than the previous chunk's (a TCP stream is
never reordered: jitter bunches bytes, it does not shuffle them). The bandwidth cap is a token bucket per
direction. Delay applies one way, so a round trip sees twice the delay.

``ImpairedDatagramLink(target_port, *, target_host=, listen_host=, listen_port=0, delay_ms=0, jitter_ms=0,
loss=0, seed=None)`` is the same for UDP, which is where *loss* is real: Zenoh's ``udp/`` links carry each batch in
one datagram and never retransmit, so a dropped datagram is a lost message (on TCP a "lost" segment only comes
back later). Per datagram: one-way delay and uniform jitter, in order per direction (like the TCP proxy: what is
measured is loss and delay, not reordering), and independent loss with probability ``loss``. ``endpoint`` is
"udp/HOST:PORT"; ``set(delay_ms=, jitter_ms=, loss=)``; ``stats()`` counts datagrams forwarded and dropped.

Local only, on purpose: the target must be a loopback address, and it listens on loopback or on a private
address (RFC 1918: the veth end of a network-namespace host a test created), never on a public one. Between
namespace hosts it is the link from one host to the router host: the host connects to the proxy's address on
its veth, the proxy forwards to the router on loopback (tests/test_system.py, the 50 ms scenario).
"""

from __future__ import annotations

import contextlib
import ipaddress
import logging
import random
import socket
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from types import TracebackType
from typing import Self

log = logging.getLogger(__name__)

_CHUNK = 64 * 1024


@dataclass
class LinkStats:
    bytes_up: int = 0  # client -> target
    bytes_down: int = 0  # target -> client
    accepted: int = 0
    cut: int = 0
    refused: int = 0


@dataclass
class _Pipe:
    """One direction of one connection: a reader fills ``queue``, a writer drains it on schedule."""

    src: socket.socket
    dst: socket.socket
    up: bool
    queue: deque[tuple[float, bytes]] = field(default_factory=deque)
    cond: threading.Condition = field(default_factory=threading.Condition)
    eof: bool = False
    last_release_s: float = 0.0
    tokens: float = 0.0
    tokens_t_s: float = 0.0


def _is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(socket.gethostbyname(host)).is_loopback
    except (OSError, ValueError):
        return False


def _check_hosts(target_host: str, listen_host: str) -> None:
    if not _is_loopback(target_host):
        raise ValueError(f"an impaired link is loopback only; {target_host!r} is not a loopback address")
    if not (_is_loopback(listen_host) or ipaddress.ip_address(listen_host).is_private):
        raise ValueError(f"an impaired link listens on loopback or a private address only, not {listen_host!r}")


class _Proxy:
    """What both proxies share: local addresses only, a one-way delay with jitter, their threads, ``with``."""

    _SCHEME = ""

    def __init__(
        self,
        target_port: int,
        target_host: str,
        listen_host: str,
        listen_port: int,
        delay_ms: float,
        jitter_ms: float,
        seed: int | None,
    ) -> None:
        _check_hosts(target_host, listen_host)
        self.target = (target_host, int(target_port))
        self._listen = (listen_host, listen_port)
        self._lock = threading.Lock()
        self._delay_s = self._jitter_s = 0.0
        self._set_delay(delay_ms, jitter_ms)
        self._rng = random.Random(seed)
        self._closed = threading.Event()
        self._threads: list[threading.Thread] = []
        self.port = 0

    @property
    def endpoint(self) -> str:
        """The Zenoh locator to connect to instead of the target."""
        return f"{self._SCHEME}/{self._listen[0]}:{self.port}"

    def start(self) -> Self:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def _set_delay(self, delay_ms: float | None, jitter_ms: float | None) -> None:
        for name, v in (("delay_ms", delay_ms), ("jitter_ms", jitter_ms)):
            if v is not None and v < 0:
                raise ValueError(f"{name} must be >= 0")
        with self._lock:
            if delay_ms is not None:
                self._delay_s = delay_ms * 1e-3
            if jitter_ms is not None:
                self._jitter_s = jitter_ms * 1e-3

    def _release_s(self, now_s: float, last_s: float) -> float:
        """When a chunk read at ``now_s`` goes out: the delay and a uniform jitter, never before ``last_s`` (a
        direction is never reordered). Call with the lock held."""
        delay = self._delay_s + (self._rng.uniform(-self._jitter_s, self._jitter_s) if self._jitter_s else 0.0)
        return max(now_s + max(delay, 0.0), last_s)

    def _spawn(self, target: object, name: str, *args: object) -> None:
        t = threading.Thread(target=target, args=args, name=name, daemon=True)  # type: ignore[arg-type]
        t.start()
        self._threads.append(t)


class ImpairedLink(_Proxy):
    """Forward one loopback TCP port to another through delay, jitter, stalls, flaps and a bandwidth cap."""

    _SCHEME = "tcp"

    def __init__(
        self,
        target_port: int,
        *,
        target_host: str = "127.0.0.1",
        listen_host: str = "127.0.0.1",
        listen_port: int = 0,
        delay_ms: float = 0.0,
        jitter_ms: float = 0.0,
        bandwidth_bps: float | None = None,
        seed: int | None = None,
    ) -> None:
        super().__init__(target_port, target_host, listen_host, listen_port, delay_ms, jitter_ms, seed)
        self._bw: float | None = None
        self.set(bandwidth_bps=bandwidth_bps or 0)
        self._stall_until_s = 0.0
        self._refuse_until_s = 0.0
        self._server: socket.socket | None = None
        self._conns: list[tuple[socket.socket, socket.socket, list[_Pipe]]] = []
        self._stats = LinkStats()

    # -- lifecycle -------------------------------------------------------------------

    def start(self) -> Self:
        srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        srv.bind(self._listen)
        srv.listen(16)
        srv.settimeout(0.2)
        self._server = srv
        self.port = srv.getsockname()[1]
        self._spawn(self._accept_loop, "impair-accept")
        log.info("impaired link %s:%d -> %s:%d up", self._listen[0], self.port, *self.target)
        return self

    def close(self) -> None:
        self._closed.set()
        if self._server is not None:
            with contextlib.suppress(OSError):
                self._server.close()
        self.disconnect(count=False)
        for t in self._threads:
            t.join(timeout=2.0)
        self._threads.clear()

    # -- controls --------------------------------------------------------------------

    def set(
        self, *, delay_ms: float | None = None, jitter_ms: float | None = None, bandwidth_bps: float | None = None
    ) -> None:
        """Change the one-way delay, its jitter, or the per-direction bandwidth cap (0 = no cap)."""
        if bandwidth_bps is not None and bandwidth_bps < 0:
            raise ValueError("bandwidth_bps must be >= 0")
        self._set_delay(delay_ms, jitter_ms)
        if bandwidth_bps is not None:
            with self._lock:
                self._bw = float(bandwidth_bps) or None

    def stall(self, seconds: float) -> None:
        """Forward nothing for ``seconds`` (bytes are kept and released in order afterwards)."""
        with self._lock:
            self._stall_until_s = max(self._stall_until_s, time.monotonic() + seconds)
        self._wake_all()

    @property
    def stalled(self) -> bool:
        with self._lock:
            return time.monotonic() < self._stall_until_s

    def disconnect(self, *, count: bool = True) -> None:
        """Close every open connection now."""
        with self._lock:
            conns, self._conns = self._conns, []
            if count:
                self._stats.cut += len(conns)
        for a, b, pipes in conns:
            for s in (a, b):
                with contextlib.suppress(OSError):
                    s.shutdown(socket.SHUT_RDWR)
                with contextlib.suppress(OSError):
                    s.close()
            for p in pipes:
                with p.cond:
                    p.eof = True
                    p.queue.clear()
                    p.cond.notify_all()

    def flap(self, down_s: float) -> None:
        """Cut every connection and refuse new ones for ``down_s`` seconds (the link goes down, then up)."""
        with self._lock:
            self._refuse_until_s = time.monotonic() + down_s
        self.disconnect()

    def stats(self) -> LinkStats:
        with self._lock:
            return LinkStats(**vars(self._stats))

    # -- machinery -------------------------------------------------------------------

    def _wake_all(self) -> None:
        with self._lock:
            pipes = [p for _, _, ps in self._conns for p in ps]
        for p in pipes:
            with p.cond:
                p.cond.notify_all()

    def _accept_loop(self) -> None:
        assert self._server is not None
        while not self._closed.is_set():
            try:
                client, _ = self._server.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            with self._lock:
                refuse = time.monotonic() < self._refuse_until_s
                if refuse:
                    self._stats.refused += 1
            if refuse:
                client.close()
                continue
            try:
                upstream = socket.create_connection(self.target, timeout=2.0)
            except OSError:
                client.close()
                continue
            for s in (client, upstream):
                s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                s.settimeout(None)
            pipes = [_Pipe(client, upstream, up=True), _Pipe(upstream, client, up=False)]
            with self._lock:
                self._conns.append((client, upstream, pipes))
                self._stats.accepted += 1
            for p in pipes:
                self._spawn(self._reader, "impair-read", p)
                self._spawn(self._writer, "impair-write", p)

    def _reader(self, p: _Pipe) -> None:
        while True:
            try:
                data = p.src.recv(_CHUNK)
            except OSError:
                data = b""
            now = time.monotonic()
            with self._lock:
                release = self._release_s(now, p.last_release_s)  # only this reader moves last_release_s
            with p.cond:
                if not data:
                    p.eof = True
                    p.cond.notify_all()
                    return
                p.last_release_s = release
                p.queue.append((release, data))
                p.cond.notify_all()

    def _writer(self, p: _Pipe) -> None:
        while True:
            with p.cond:
                while not p.queue and not p.eof:
                    p.cond.wait(0.5)
                if not p.queue:
                    break  # eof and drained
                release, data = p.queue[0]
                with self._lock:
                    hold = max(release, self._stall_until_s)
                wait = hold - time.monotonic()
                if wait > 0:
                    p.cond.wait(min(wait, 0.05))
                    continue
                p.queue.popleft()
            if not self._throttle(p, len(data)):
                break
            try:
                p.dst.sendall(data)
            except OSError:
                break
            with self._lock:
                if p.up:
                    self._stats.bytes_up += len(data)
                else:
                    self._stats.bytes_down += len(data)
        with contextlib.suppress(OSError):
            p.dst.shutdown(socket.SHUT_WR)

    def _throttle(self, p: _Pipe, n: int) -> bool:
        """Token bucket: wait until ``n`` bytes may go (False if the link closed meanwhile)."""
        while True:
            with self._lock:
                bw = self._bw
            if bw is None:
                return True
            now = time.monotonic()
            burst = max(bw * 0.05, float(_CHUNK))  # up to 50 ms worth at once
            p.tokens = min(burst, p.tokens + (now - p.tokens_t_s) * bw) if p.tokens_t_s else burst
            p.tokens_t_s = now
            if p.tokens >= n or p.tokens >= burst:
                p.tokens -= n
                return True
            if self._closed.wait(min((n - p.tokens) / bw, 0.05)) or p.eof:
                return False


@dataclass
class DatagramStats:
    up: int = 0  # datagrams forwarded client -> target
    down: int = 0  # target -> client
    lost_up: int = 0
    lost_down: int = 0
    peers: int = 0


class _Lane:
    """One direction of one peer: datagrams waiting for their release time, in order."""

    def __init__(self) -> None:
        self.queue: deque[tuple[float, bytes]] = deque()
        self.last_release_s = 0.0


class ImpairedDatagramLink(_Proxy):
    """Forward one loopback UDP port to another through delay, jitter and datagram loss."""

    _SCHEME = "udp"

    def __init__(
        self,
        target_port: int,
        *,
        target_host: str = "127.0.0.1",
        listen_host: str = "127.0.0.1",
        listen_port: int = 0,
        delay_ms: float = 0.0,
        jitter_ms: float = 0.0,
        loss: float = 0.0,
        seed: int | None = None,
    ) -> None:
        super().__init__(target_port, target_host, listen_host, listen_port, delay_ms, jitter_ms, seed)
        self._cond = threading.Condition(self._lock)
        self._loss = 0.0
        self.set(loss=loss)
        self._sock: socket.socket | None = None
        self._peers: dict[tuple[str, int], socket.socket] = {}
        self._lanes: list[tuple[_Lane, socket.socket, tuple[str, int] | None, bool]] = []
        self._stats = DatagramStats()

    def start(self) -> Self:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(self._listen)
        sock.settimeout(0.2)
        self._sock = sock
        self.port = sock.getsockname()[1]
        self._spawn(self._from_clients, "impair-udp-up")
        self._spawn(self._release_loop, "impair-udp-release")
        log.info("impaired datagram link %s:%d -> %s:%d up", self._listen[0], self.port, *self.target)
        return self

    def close(self) -> None:
        self._closed.set()
        with self._cond:
            self._cond.notify_all()
        for t in self._threads:
            t.join(timeout=2.0)
        self._threads.clear()
        with self._lock:
            socks = [*self._peers.values(), *([self._sock] if self._sock else [])]
            self._peers.clear()
        for s in socks:
            with contextlib.suppress(OSError):
                s.close()

    def set(self, *, delay_ms: float | None = None, jitter_ms: float | None = None, loss: float | None = None) -> None:
        """Change the one-way delay, its jitter, or the per-datagram loss probability (each direction)."""
        if loss is not None and not 0.0 <= loss < 1.0:
            raise ValueError("loss must be in [0, 1)")
        self._set_delay(delay_ms, jitter_ms)
        if loss is not None:
            with self._lock:
                self._loss = float(loss)

    def stats(self) -> DatagramStats:
        with self._lock:
            return DatagramStats(**vars(self._stats))

    def _enqueue(self, lane: _Lane, data: bytes, up: bool) -> None:
        now = time.monotonic()
        with self._cond:
            if self._rng.random() < self._loss:
                if up:
                    self._stats.lost_up += 1
                else:
                    self._stats.lost_down += 1
                return
            lane.last_release_s = self._release_s(now, lane.last_release_s)
            lane.queue.append((lane.last_release_s, data))
            self._cond.notify_all()

    def _from_clients(self) -> None:
        """Datagrams from clients: each client address gets its own upstream socket, so replies find it."""
        assert self._sock is not None
        lanes: dict[tuple[str, int], _Lane] = {}
        while not self._closed.is_set():
            try:
                data, addr = self._sock.recvfrom(65535)
            except TimeoutError:
                continue
            except OSError:
                return
            lane = lanes.get(addr)
            if lane is None:
                up_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                up_sock.connect(self.target)
                up_sock.settimeout(0.2)
                lane, back = _Lane(), _Lane()
                lanes[addr] = lane
                with self._lock:
                    self._peers[addr] = up_sock
                    self._lanes += [(lane, up_sock, None, True), (back, self._sock, addr, False)]
                    self._stats.peers += 1
                self._spawn(self._from_target, "impair-udp-down", up_sock, back)
            self._enqueue(lane, data, up=True)

    def _from_target(self, up_sock: socket.socket, back: _Lane) -> None:
        while not self._closed.is_set():
            try:
                data = up_sock.recv(65535)
            except (TimeoutError, ConnectionRefusedError):
                continue  # nothing yet, or the target's port is not open (yet): the peer's next datagram retries
            except OSError:
                return
            self._enqueue(back, data, up=False)

    def _release_loop(self) -> None:
        """One thread sends every lane's datagrams at their release times."""
        while not self._closed.is_set():
            due: list[tuple[socket.socket, tuple[str, int] | None, bytes, bool]] = []
            with self._cond:
                now = time.monotonic()
                wake = now + 0.2
                for lane, sock, addr, up in self._lanes:
                    while lane.queue and lane.queue[0][0] <= now:
                        due.append((sock, addr, lane.queue.popleft()[1], up))
                    if lane.queue:
                        wake = min(wake, lane.queue[0][0])
                if not due:
                    self._cond.wait(max(wake - now, 0.0))
                    continue
            for sock, addr, data, up in due:
                try:
                    if addr is None:
                        sock.send(data)
                    else:
                        sock.sendto(data, addr)
                except OSError:
                    continue  # as a network would: the datagram is gone
                with self._lock:
                    if up:
                        self._stats.up += 1
                    else:
                        self._stats.down += 1
