"""Run a Zenoh router in this Python process (there is no separate zenohd to install).

Clients (every other service, in the default client mode) connect to it; it
relays between them. Listen on a reachable address to serve other hosts:

    tripilot router --listen tcp/0.0.0.0:7447

Routers may also connect to each other (--connect) to bridge networks.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass

from tripilot.shared.config import section
from tripilot.shared.runtime import ServiceBase
from tripilot.shared.transport import DEFAULT_ROUTER, Node, ZenohConfig, open_session

log = logging.getLogger(__name__)


def _router_zenoh() -> ZenohConfig:
    # `mode` is ignored (a router is a router); "peer" only spares it the client's need for `connect`.
    return ZenohConfig(mode="peer", connect=(), listen=(DEFAULT_ROUTER,))


@dataclass(frozen=True)
class RouterServiceConfig(ServiceBase):
    zenoh: ZenohConfig = section(ZenohConfig, "Zenoh session; the router listens on `listen`", _router_zenoh)

    def validate(self) -> None:
        super().validate()
        if not self.zenoh.listen:
            raise ValueError("the router needs at least one `zenoh.listen` endpoint (e.g. --listen tcp/0.0.0.0:7447)")


def run(cfg: RouterServiceConfig, stop: threading.Event) -> int:
    session = open_session(cfg.zenoh, mode="router", stop=stop, what="router")
    node = Node("router", cfg.robot_id, cfg.zenoh, session=session)
    log.info("router: listening on %s", ", ".join(cfg.zenoh.listen))
    try:
        stop.wait()
    finally:
        node.close()
        session.close()  # type: ignore[no-untyped-call]
    return 0
