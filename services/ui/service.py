"""ui service: the browser dashboard (viser) for everyone watching and steering the robot.

It reads everything from Zenoh, so it runs on any host that reaches the
router, and any number of browsers may watch at once::

    tripilot ui --connect tcp/ROUTER_HOST:7447 --port 8080
    # then open http://127.0.0.1:8080

It binds to 127.0.0.1 by default. ``--host 0.0.0.0`` (or ``ui.host``) serves
every network interface; then the controls (mode, channels, recording, the
virtual operator) need a login as an ``operator`` of ``ui.auth.users_file``
(``tripilot users add NAME --file FILE``), while e-stop stays with every
viewer. Over plain HTTP the password crosses the network in clear: put a TLS
proxy in front, or tunnel (ssh -L 8080:127.0.0.1:8080). See services/ui/auth.py.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass

import viser

from tripilot.shared.config import section
from tripilot.shared.errors import ConfigError, TransportError
from tripilot.shared.runtime import ServiceBase, port_in_use
from tripilot.shared.transport import Node

from ..options import Option, wire
from . import controls
from .auth import Gate, gated_viser_server
from .config import UiConfig
from .dashboard import Dashboard

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class UiServiceConfig(ServiceBase):
    ui: UiConfig = section(UiConfig, "Dashboard")


OPTIONS = (
    Option("--port", "HTTP port of the dashboard (default: ui.port, 8080)", "ui.port", type=int, metavar="PORT"),
    Option(
        "--host",
        "address to serve on (default 127.0.0.1); beyond localhost the controls need an operator login",
        "ui.host",
        metavar="ADDR",
    ),
    Option(
        "--scene",
        "draw this simulation scene's walls, tables and obstacles in the 3D view: the robot's --scene "
        "(default: ui.scene.environment, none; the real robot's world shows only as lidar points)",
        "ui.scene.environment",
        metavar="NAME",
    ),
)
add_arguments, overrides_from_args = wire(OPTIONS, group="dashboard")


def _busy(cfg: UiServiceConfig) -> str:
    return (
        f"port {cfg.ui.port} on {cfg.ui.host} is already in use (another dashboard, or `tripilot demo`?): "
        f"stop it, or serve on another port with --port {cfg.ui.port + 1 if cfg.ui.port < 65535 else 8090}"
    )


def _login_status(gate: Gate, client: viser.ClientHandle) -> None:
    """One line per browser: who it is logged in as, or where to log in."""
    if not gate.required:
        return
    s = gate.session_of_client(client.client_id)
    if s is not None:
        text = f"Logged in as **{s.user}** ({s.role}). [Log out](/logout)"
    else:
        text = "**View only**: E-STOP works; the other controls need an operator. [Log in](/login)"
    client.gui.add_markdown(text, order=-1000)


def run(cfg: UiServiceConfig, stop: threading.Event) -> int:
    """Serve the dashboard until ``stop`` is set.

    The page is up at once; until the Zenoh router answers it says what it waits for.
    """
    gate = Gate(cfg.ui.auth, cfg.ui.host)
    if gate.required:
        log.info(
            "ui: served on %s: controls need an operator login (%s), view %s, e-stop for everyone",
            cfg.ui.host,
            cfg.ui.auth.users_file or "no users file: controls locked for everyone",
            "open" if cfg.ui.auth.view_without_login else "after login",
        )
    # viser would quietly serve the next free port instead (8081 while the README says 8080): refuse.
    if port_in_use(cfg.ui.host, cfg.ui.port):
        raise ConfigError(_busy(cfg))
    server = gated_viser_server(gate, host=cfg.ui.host, port=cfg.ui.port, label=cfg.ui.title, verbose=False)
    if server.get_port() != cfg.ui.port:  # taken between the check and the bind
        server.stop()
        raise ConfigError(_busy(cfg))
    previous = controls.set_authorizer(gate.authorize)
    server.on_client_connect(lambda client: _login_status(gate, client))
    log.info("ui: dashboard at http://%s:%d/ (robot id %s)", cfg.ui.host, server.get_port(), cfg.robot_id)
    waiting = server.gui.add_markdown(
        f"**Waiting for the Zenoh network** at {', '.join(cfg.zenoh.connect) or 'peers'} "
        f"(robot id `{cfg.robot_id}`): is `tripilot router` running there?"
    )
    node: Node | None = None
    dashboard: Dashboard | None = None
    try:
        try:
            node = Node("ui", cfg.robot_id, cfg.zenoh, stop=stop)
        except TransportError:
            if stop.is_set():
                return 0
            raise
        waiting.remove()
        dashboard = Dashboard(server, node, cfg.ui, stop)
        dashboard.run()
    finally:
        stop.set()
        controls.set_authorizer(previous)
        if dashboard is not None:
            dashboard.close()
        server.stop()
        if node is not None:
            node.close()
    return 0
