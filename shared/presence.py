"""Who else is on the Zenoh network, and whether this service still reaches its router.

Every :class:`~tripilot.shared.transport.Node` declares a liveliness token
``tripilot/<robot_id>/alive/<service>/<instance>`` and runs one :class:`Presence`, which watches the
tokens of *every* robot id and the session's link to its router. What a user would otherwise not be told:

* **A peer is missing.** A service names the peers it works with in :data:`PEERS` (a station needs a
  robot, a robot a station). When one is not up under its own robot id ``grace_s`` after start, it logs
  a warning that names the robot ids and services it does see, and repeats it every ``REPEAT_S`` while
  it stays missing: ``--robot-id lab2`` against a robot started as ``lab1`` is said within seconds.
* **Peers coming and going.** One line each, for this robot id and for routers.
* **The router.** In client mode, losing every router is one warning and getting one back one line;
  :attr:`Presence.router_up` tells the service (the scripted operator pauses on it).

A router serves every robot, so a router counts whatever robot id it announced itself under.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from dataclasses import dataclass
from typing import Any

import zenoh

log = logging.getLogger(__name__)

#: The peers each service works with; a service not listed needs none (router, benchmarks, tests).
PEERS: dict[str, tuple[str, ...]] = {
    "robot": ("station",),
    "station": ("robot",),
    "ui": ("robot", "station"),
}
#: Services that serve every robot id.
SHARED_SERVICES = ("router",)
#: Seconds after start before a missing peer is reported, and between repeats while it stays missing.
GRACE_S = 3.0
REPEAT_S = 30.0

_ALL_ALIVE = "tripilot/*/alive/**"


@dataclass(frozen=True)
class PeerEntry:
    """One service as seen through its liveliness tokens."""

    service: str
    robot_id: str
    instances: tuple[str, ...]
    up: bool
    since_s: float  # monotonic time of the last up/down change


class Presence:
    """Liveliness of every robot id, this service's missing peers, and its router link. Thread-safe."""

    def __init__(
        self,
        session: zenoh.Session,
        service: str,
        robot_id: str,
        *,
        watch_router: bool,
        needs: tuple[str, ...] | None = None,
        grace_s: float = GRACE_S,
    ) -> None:
        self.service = service
        self.robot_id = robot_id
        self.needs = PEERS.get(service, ()) if needs is None else needs
        self.t_start = time.monotonic()
        self._lock = threading.Lock()
        self._tokens: dict[tuple[str, str], set[str]] = {}  # (robot_id, service) -> instances
        self._since: dict[tuple[str, str], float] = {}
        self._routers: set[str] = set()
        self._router_lost_at: float | None = None
        self.router_losses = 0
        self._watch_router = watch_router
        self._stop = threading.Event()
        self._declared: list[Any] = [session.liveliness().declare_subscriber(_ALL_ALIVE, self._on_token, history=True)]
        if watch_router:
            self._declared.append(session.info.declare_transport_events_listener(self._on_transport, history=True))
        self._thread: threading.Thread | None = None
        if self.needs:
            self._thread = threading.Thread(
                target=self._watch_peers, args=(grace_s,), name=f"{service}-presence", daemon=True
            )
            self._thread.start()

    # -- what others see ---------------------------------------------------------------

    @property
    def router_up(self) -> bool:
        """False from the moment the last router link closes until one opens again (always True unwatched)."""
        with self._lock:
            return not self._watch_router or self._router_lost_at is None

    def entries(self) -> list[PeerEntry]:
        """Every (robot id, service) seen so far, up or not."""
        with self._lock:
            return [
                PeerEntry(svc, rid, tuple(sorted(inst)), bool(inst), self._since.get((rid, svc), self.t_start))
                for (rid, svc), inst in sorted(self._tokens.items())
            ]

    def up(self, service: str, robot_id: str | None = None) -> bool:
        """Whether ``service`` is up under ``robot_id`` (default: ours; a shared service under any id)."""
        rid = self.robot_id if robot_id is None else robot_id
        with self._lock:
            return any(
                inst and s == service and (r == rid or (robot_id is None and s in SHARED_SERVICES))
                for (r, s), inst in self._tokens.items()
            )

    def seen_elsewhere(self) -> str:
        """The robot ids other than ours and their services, e.g. "robot id 'lab1' (robot, station)"."""
        by_id: dict[str, list[str]] = {}
        for e in self.entries():
            if e.up and e.robot_id != self.robot_id:
                by_id.setdefault(e.robot_id, []).append(e.service)
        return "; ".join(f"robot id {rid!r} ({', '.join(sorted(s))})" for rid, s in sorted(by_id.items()))

    # -- callbacks (Zenoh's threads: record, log one line, return) -------------------------------

    def _on_token(self, sample: zenoh.Sample) -> None:
        parts = str(sample.key_expr).split("/")
        if len(parts) < 5 or parts[0] != "tripilot" or parts[2] != "alive":
            return
        rid, svc, instance = parts[1], parts[3], "/".join(parts[4:])
        up = sample.kind == zenoh.SampleKind.PUT
        with self._lock:
            inst = self._tokens.setdefault((rid, svc), set())
            was = bool(inst)
            if up:
                inst.add(instance)
            else:
                inst.discard(instance)
            changed = was != bool(inst)
            if changed:
                self._since[(rid, svc)] = time.monotonic()
        if changed and (rid == self.robot_id or svc in SHARED_SERVICES):
            needed = svc in self.needs and rid == self.robot_id
            level = logging.WARNING if needed and not up else logging.INFO
            log.log(level, "%s: %s (robot id %s) %s", self.service, svc, rid, "up" if up else "gone")

    def _on_transport(self, event: zenoh.TransportEvent) -> None:
        if event.transport.whatami != zenoh.WhatAmI.ROUTER:
            return
        zid = str(event.transport.zid)
        now = time.monotonic()
        with self._lock:
            had = bool(self._routers)
            if event.kind == zenoh.SampleKind.PUT:
                self._routers.add(zid)
            else:
                self._routers.discard(zid)
            has = bool(self._routers)
            lost_at = self._router_lost_at
            if had and not has:
                self._router_lost_at = now
                self.router_losses += 1
            elif has and not had:
                self._router_lost_at = None
        if had and not has:
            log.warning("%s: lost the router: nothing reaches this service until it is back (retrying)", self.service)
        elif has and not had and lost_at is not None:
            log.info("%s: router back after %.1f s", self.service, now - lost_at)

    # -- missing peers -------------------------------------------------------------------

    def missing(self) -> tuple[str, ...]:
        """The needed peers not up under our robot id."""
        return tuple(s for s in self.needs if not self.up(s))

    def _watch_peers(self, grace_s: float) -> None:
        wait = grace_s
        while not self._stop.wait(wait):
            wait = REPEAT_S
            gone = self.missing()
            if not gone or not self.router_up:
                continue  # a lost router is said once already
            elsewhere = self.seen_elsewhere()
            log.warning(
                "%s: no %s under robot id %r after %.0f s; %s",
                self.service,
                " or ".join(gone),
                self.robot_id,
                time.monotonic() - self.t_start,
                f"this network has {elsewhere}: check --robot-id on every service"
                if elsewhere
                else "no other robot id on this network either: is it running, and connected to the same router?",
            )

    def close(self) -> None:
        self._stop.set()
        for d in self._declared:
            with contextlib.suppress(zenoh.ZError):
                d.undeclare()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
