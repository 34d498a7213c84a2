"""Everything the dashboard reads from Zenoh: latest-value streams, presence, service stats.

The ui never works in a Zenoh callback. Streams are :class:`~tripilot.shared.transport.Latest`
subscribers (the callback only swaps a reference, and for depth frames appends
one to a short :class:`DepthBuffer`); the liveliness callback records one key in
a dict; service stats are polled by a thread of their own, and so are the raw
pings of :class:`Pinger`.
The dashboard's fixed-rate loops read all of it when they tick, so however
many browsers watch, the control traffic sees one more subscriber and nothing else.
"""

from __future__ import annotations

import logging
import os
import struct
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

import zenoh

from tripilot.shared import keys
from tripilot.shared import messages as m
from tripilot.shared.errors import TransportError
from tripilot.shared.loop import Samples
from tripilot.shared.presence import SHARED_SERVICES, PeerEntry
from tripilot.shared.transport import Latest, Node, Received

from .config import UiConfig

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class StreamStatus:
    """One stream as the status panel shows it (ages on the ui's own clock)."""

    name: str
    rate_hz: float
    age_ms: float | None
    stale: bool
    received: int
    gaps: int
    limit_ms: float
    optional: bool = False


class RateMeter:
    """Message rate over a sliding window of (time, count) readings."""

    def __init__(self, window_s: float = 2.0) -> None:
        self.window_s = window_s
        self._samples: deque[tuple[float, int]] = deque()

    def update(self, now_s: float, count: int) -> float:
        self._samples.append((now_s, count))
        while len(self._samples) > 2 and now_s - self._samples[0][0] > self.window_s:
            self._samples.popleft()
        t0, c0 = self._samples[0]
        return (count - c0) / (now_s - t0) if now_s > t0 else 0.0


@dataclass(frozen=True)
class PresenceEntry:
    service: str
    instances: tuple[str, ...]
    up: bool
    since_s: float
    robot_id: str = ""  # the id it announced itself under (a router's may differ from ours)


class Presence:
    """Which services are up, from their liveliness tokens (``alive/<service>/<instance>``).

    A view on the node's :class:`~tripilot.shared.presence.Presence` (which watches every robot id):
    the services under our robot id, and routers under whatever id they announced, since a router
    serves every robot (``tripilot router`` without ``--robot-id`` announces itself as ``robot``).
    """

    def __init__(self, node: Node, expected: tuple[str, ...]) -> None:
        self._peers = node.presence
        self._robot_id = node.robot_id
        self._expected = expected
        self._t0 = time.monotonic()

    def snapshot(self) -> list[PresenceEntry]:
        groups: dict[str, list[PeerEntry]] = {}
        for e in self._peers.entries():
            if e.robot_id == self._robot_id or e.service in SHARED_SERVICES:
                groups.setdefault(e.service, []).append(e)
        rows = {s: PresenceEntry(s, (), False, self._t0, self._robot_id) for s in self._expected}
        for svc, entries in groups.items():
            ups = sorted((e for e in entries if e.up), key=lambda e: e.robot_id != self._robot_id)
            if ups:  # a router up under two ids is one row with every instance
                instances = tuple(sorted({i for e in ups for i in e.instances}))
                rows[svc] = PresenceEntry(svc, instances, True, min(e.since_s for e in ups), ups[0].robot_id)
            else:
                last = max(entries, key=lambda e: e.since_s)
                rows[svc] = PresenceEntry(svc, (), False, last.since_s, last.robot_id)
        return [rows[s] for s in sorted(rows)]

    def live_services(self) -> list[str]:
        return [e.service for e in self.snapshot() if e.up]

    def live(self) -> list[PresenceEntry]:
        """The services up now, each with the robot id to reach it under."""
        return [e for e in self.snapshot() if e.up]

    def close(self) -> None:
        pass  # the node's presence is closed with the node


class StatsPoller:
    """Asks every live service for its :class:`ServiceStats`, in a thread of its own."""

    def __init__(self, node: Node, presence: Presence, period_s: float, timeout_s: float) -> None:
        self._node = node
        self._presence = presence
        self._period_s = period_s
        self._timeout_s = timeout_s
        self._lock = threading.Lock()
        self._stats: dict[str, tuple[float, m.ServiceStats]] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="ui-stats", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(self._period_s):
            for entry in self._presence.live():
                if self._stop.is_set():
                    return
                service = entry.service
                key = keys.STATS.key(entry.robot_id or self._node.robot_id, service=service)
                try:
                    stats = self._node.request(key, None, m.ServiceStats, timeout_s=self._timeout_s)
                except TransportError as exc:
                    log.debug("stats of %s: %s", service, exc)
                    continue
                with self._lock:
                    self._stats[service] = (time.monotonic(), stats)

    def snapshot(self) -> dict[str, tuple[float, m.ServiceStats]]:
        with self._lock:
            return dict(self._stats)

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=self._timeout_s + 1.0)


class DepthBuffer:
    """The last few depth frames of one camera, for pairing each colour frame with the depth of its capture.

    A depth frame is larger and published after its colour frame, so the newest depth is often
    the previous capture's when a colour frame is shown. The robot publishes one colour and
    one depth frame per capture from two publishers of the same process, so a capture's two
    frames share source and sequence number: that is the key. Appending runs in Zenoh's
    callback (one deque append under a lock).
    """

    def __init__(self, maxlen: int) -> None:
        self._lock = threading.Lock()
        self._frames: deque[Received[m.CameraFrame]] = deque(maxlen=maxlen)
        self.received = 0

    def add(self, rec: Received[m.CameraFrame]) -> None:
        with self._lock:
            self._frames.append(rec)
            self.received += 1

    def snapshot(self) -> list[Received[m.CameraFrame]]:
        with self._lock:
            return list(self._frames)

    def matching(self, color: m.CameraFrame, window_ns: int) -> Received[m.CameraFrame] | None:
        """The depth frame of the same capture (same source and sequence, stamps within ``window_ns``)."""
        h = color.header
        for rec in reversed(self.snapshot()):
            d = rec.msg.header
            if d.source == h.source and d.seq == h.seq and abs(d.t_mono_ns - h.t_mono_ns) <= window_ns:
                return rec
        return None

    def nearest_earlier(self, color: m.CameraFrame, window_ns: int) -> Received[m.CameraFrame] | None:
        """The newest depth frame stamped no later than the colour frame and at most ``window_ns`` before it."""
        t = color.header.t_mono_ns
        best: Received[m.CameraFrame] | None = None
        for rec in self.snapshot():
            dt = t - rec.msg.header.t_mono_ns
            if (
                rec.msg.header.source == color.header.source
                and 0 <= dt <= window_ns
                and (best is None or rec.msg.header.t_mono_ns > best.msg.header.t_mono_ns)
            ):
                best = rec
        return best

    def latest(self) -> Received[m.CameraFrame] | None:
        with self._lock:
            return self._frames[-1] if self._frames else None


class Pinger:
    """Round trips to services over the raw PING/PING_ECHO keys, on the ui's own clock (any host).

    Each ping carries its send time, a sequence number and this pinger's token; a service's
    :class:`~tripilot.shared.transport.Node` echoes it back prefixed with its receive time. Echoes
    of other pingers (benchmarks, a second dashboard) carry another token and are ignored. Half a
    round trip is the one-way estimate the status panel shows when the robot and the station run on
    different hosts (their own publish-to-apply latency needs one clock).
    """

    _REQUEST = struct.Struct("<qqQ")

    def __init__(self, node: Node, services: tuple[str, ...], rate_hz: float) -> None:
        self._node = node
        self.services = services
        self._period_s = 1.0 / rate_hz
        self._token = int.from_bytes(os.urandom(8), "little") | 1
        self.rtt_ms: dict[str, Samples] = {s: Samples(window=128) for s in services}
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._subs: list[zenoh.Subscriber[None]] = []
        for service in services:
            self._pubs[service] = node.session.declare_publisher(
                keys.PING.key(node.robot_id, service=service),
                priority=zenoh.Priority.REAL_TIME,
                express=True,
                congestion_control=zenoh.CongestionControl.DROP,
            )
            self._subs.append(
                node.session.declare_subscriber(
                    keys.PING_ECHO.key(node.robot_id, service=service), self._echo_handler(service)
                )
            )
        self._seq = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="ui-ping", daemon=True)

    def _echo_handler(self, service: str) -> Any:
        samples = self.rtt_ms[service]
        size = 8 + self._REQUEST.size

        def on_echo(sample: zenoh.Sample) -> None:
            t_back = time.monotonic_ns()
            raw = sample.payload.to_bytes()
            if len(raw) < size:
                return
            t_send, _seq, token = self._REQUEST.unpack_from(raw, 8)
            if token != self._token:
                return  # someone else's ping
            samples.add((t_back - t_send) * 1e-6)

        return on_echo

    def ping_once(self) -> None:
        self._seq += 1
        for pub in self._pubs.values():
            pub.put(self._REQUEST.pack(time.monotonic_ns(), self._seq, self._token))

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(self._period_s):
            self.ping_once()

    def one_way_ms(self, service: str) -> tuple[float, float, int] | None:
        """Half the round trip to ``service``: (p50, p99, round trips measured), or None before the first echo."""
        s = self.rtt_ms.get(service)
        if s is None or s.count == 0:
            return None
        p50, p99, _mx, n = s.summary()
        return 0.5 * p50, 0.5 * p99, n

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        for sub in self._subs:
            sub.undeclare()  # type: ignore[no-untyped-call]
        for pub in self._pubs.values():
            pub.undeclare()  # type: ignore[no-untyped-call]


class Feeds:
    """Every stream the dashboard shows, as latest-value subscribers with rate/age accounting."""

    def __init__(self, node: Node, cfg: UiConfig) -> None:
        st = cfg.stale
        self.robot_state: Latest[m.RobotState] = node.latest(keys.ROBOT_STATE, m.RobotState)
        self.command: Latest[m.WholeBodyCommand] = node.latest(keys.COMMAND, m.WholeBodyCommand)
        self.lidar: Latest[m.LidarScan] = node.latest(keys.LIDAR_SCAN, m.LidarScan)
        self.clearance: Latest[m.ClearanceProfile] = node.latest(keys.CLEARANCE, m.ClearanceProfile)
        self.pedal_cue: Latest[m.PedalCue] = node.latest(keys.PEDAL_CUE, m.PedalCue)
        self.arm_cue: Latest[m.ArmCue] = node.latest(keys.ARM_CUE, m.ArmCue)
        self.guidance_cue: Latest[m.GuidanceCue] = node.latest(keys.GUIDANCE_CUE, m.GuidanceCue)
        self.cue_status: Latest[m.CueStatus] = node.latest(keys.CUE_STATUS, m.CueStatus)
        self.operator: Latest[m.OperatorInput] = node.latest(keys.OPERATOR_INPUT, m.OperatorInput)
        self.depth: dict[str, DepthBuffer] = {cam: DepthBuffer(cfg.cameras.depth_buffer) for cam in cfg.cameras.names}
        self.cameras: dict[tuple[str, str], Latest[m.CameraFrame]] = {}
        for cam in cfg.cameras.names:
            self.cameras[(cam, "color")] = node.latest(keys.CAMERA, m.CameraFrame, camera=cam, stream="color")
            self.cameras[(cam, "depth")] = node.latest(
                keys.CAMERA, m.CameraFrame, self.depth[cam].add, camera=cam, stream="depth"
            )
        self._streams: list[tuple[str, Latest[Any], float]] = [
            ("robot state", self.robot_state, st.robot_state_ms),
            ("command", self.command, st.command_ms),
            ("lidar scan", self.lidar, st.lidar_ms),
            ("clearance", self.clearance, st.clearance_ms),
            ("pedal cue", self.pedal_cue, st.cue_ms),
            ("arm cue", self.arm_cue, st.cue_ms),
            ("guidance cue", self.guidance_cue, st.cue_ms),
            ("cue status", self.cue_status, st.cue_status_ms),
            ("operator input", self.operator, st.operator_ms),
        ]
        #: Streams that only exist in some setups (the virtual operator): never seen is "unused", not an alarm.
        self.optional = {"operator input"}
        self._streams += [(f"{cam} {stream}", sub, st.camera_ms) for (cam, stream), sub in self.cameras.items()]
        self._meters = {name: RateMeter() for name, _, _ in self._streams}

    def status(self, now_ns: int | None = None) -> list[StreamStatus]:
        """Rate, age and staleness of every stream; a stream never seen is stale, unless it is optional."""
        now_ns = now_ns if now_ns is not None else time.monotonic_ns()
        out = []
        for name, sub, limit_ms in self._streams:
            rec = sub.get()
            age_ms = (now_ns - rec.t_recv_ns) * 1e-6 if rec is not None else None
            rate = self._meters[name].update(now_ns * 1e-9, sub.received)
            out.append(
                StreamStatus(
                    name=name,
                    rate_hz=rate,
                    age_ms=age_ms,
                    stale=(age_ms is None and name not in self.optional) or (age_ms is not None and age_ms > limit_ms),
                    received=sub.received,
                    gaps=sub.gaps,
                    limit_ms=limit_ms,
                    optional=name in self.optional,
                )
            )
        return out
