"""Run a Zenoh router in this Python process (there is no separate zenohd to install).

Clients (every other service, in the default client mode) connect to it; it
relays between them. Listen on a reachable address to serve other hosts:

    tripilot router --listen tcp/0.0.0.0:7447

Routers may also connect to each other (--connect) to bridge networks.

Across hosts, listen on ``tls/`` with the router's certificate (``tripilot
certs``) and turn on ``access_control``: then only the identities named there
may publish, query or even see the robot's keys, each only what its role owns
(shared/acl.py derives the rules from the key table)::

    tripilot router --listen tls/0.0.0.0:7447 --set access_control.enabled=true \
        --set zenoh.tls.root_ca=certs/ca.pem --set zenoh.tls.certificate=certs/router.pem \
        --set zenoh.tls.private_key=certs/router.key
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass

from tripilot.shared.acl import AccessControlConfig, acl_json, summary
from tripilot.shared.config import section, setting
from tripilot.shared.errors import ConfigError
from tripilot.shared.loop import raise_process_priority
from tripilot.shared.runtime import ServiceBase
from tripilot.shared.transport import DEFAULT_ROUTER, Node, ZenohConfig, open_session

log = logging.getLogger(__name__)


def _router_zenoh() -> ZenohConfig:
    # `mode` is ignored (a router is a router); "peer" only spares it the client's need for `connect`.
    return ZenohConfig(mode="peer", connect=(), listen=(DEFAULT_ROUTER,))


@dataclass(frozen=True)
class RouterServiceConfig(ServiceBase):
    zenoh: ZenohConfig = section(ZenohConfig, "Zenoh session; the router listens on `listen`", _router_zenoh)
    access_control: AccessControlConfig = section(
        AccessControlConfig, "Who may do what, by certificate common name (shared/acl.py)"
    )
    process_nice: int = setting(
        -5,
        "Nice value of the router's threads: every command and cue passes through them, so they must not "
        "queue behind the services they relay for, which run at this nice too (needs CAP_SYS_NICE)",
        min=-20,
        max=19,
    )

    def validate(self) -> None:
        super().validate()
        if not self.zenoh.listen:
            raise ValueError("the router needs at least one `zenoh.listen` endpoint (e.g. --listen tcp/0.0.0.0:7447)")
        if self.access_control.enabled:
            plain = [ep for ep in (*self.zenoh.listen, *self.zenoh.connect) if not ep.startswith(("tls/", "quic/"))]
            if plain:
                raise ConfigError(
                    f"access control keys identities by certificate, so every endpoint must be tls/ or quic/, "
                    f"not {', '.join(plain)}",
                    field="access_control.enabled",
                )


def run(cfg: RouterServiceConfig, stop: threading.Event) -> int:
    acl = acl_json(cfg.access_control, cfg.robot_id) if cfg.access_control.enabled else None
    raise_process_priority(cfg.process_nice, "router")  # before Zenoh starts its threads: they inherit it
    session = open_session(cfg.zenoh, mode="router", stop=stop, what="router", access_control=acl)
    if acl is not None:
        roles = "; ".join(f"{r}={','.join(c)}" for r, c in summary(cfg.access_control).items())
        log.info("router: access control on (default deny) for robot %s: %s", cfg.robot_id, roles)
    else:
        log.warning("router: access control off: any client that reaches this router may publish and query anything")
    node = Node("router", cfg.robot_id, cfg.zenoh, session=session)
    log.info("router: listening on %s", ", ".join(cfg.zenoh.listen))
    try:
        stop.wait()
    finally:
        node.close()
        session.close()  # type: ignore[no-untyped-call]
    return 0
