"""ui service: the browser dashboard (viser) for everyone watching and steering the robot.

It reads everything from Zenoh, so it runs on any host that reaches the
router, and any number of browsers may watch at once::

    tripilot ui --connect tcp/ROUTER_HOST:7447 --port 8080
    # then open http://127.0.0.1:8080

It binds to 127.0.0.1 by default. ``--host 0.0.0.0`` (or ``ui.host``) serves
every network interface: the dashboard has e-stop, mode and drive controls
and no login yet, so anyone who can reach the port can move the robot. Do
that only on a trusted network, or tunnel instead (ssh -L 8080:127.0.0.1:8080).
"""

from __future__ import annotations

import argparse
import logging
import threading
from dataclasses import dataclass
from typing import Any

import viser

from tripilot.shared.config import section
from tripilot.shared.errors import TransportError
from tripilot.shared.runtime import ServiceBase
from tripilot.shared.transport import Node

from .config import UiConfig
from .dashboard import Dashboard

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class UiServiceConfig(ServiceBase):
    ui: UiConfig = section(UiConfig, "Dashboard")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("dashboard")
    g.add_argument("--port", type=int, metavar="PORT", help="HTTP port of the dashboard (default: ui.port, 8080)")
    g.add_argument(
        "--host",
        metavar="ADDR",
        help="address to serve on (default 127.0.0.1); anything else lets that network drive the robot",
    )
    g.add_argument(
        "--scene",
        metavar="NAME",
        help="draw this simulation scene's walls, tables and obstacles in the 3D view: the robot's --scene "
        "(default: ui.scene.environment, none; the real robot's world shows only as lidar points)",
    )


def overrides_from_args(args: argparse.Namespace) -> dict[str, Any]:
    """The ui flags as config overrides (the CLI applies them over the file and --set)."""
    out: dict[str, Any] = {}
    if getattr(args, "port", None) is not None:
        out["ui.port"] = args.port
    if getattr(args, "host", None):
        out["ui.host"] = args.host
    if getattr(args, "scene", None):
        out["ui.scene.environment"] = args.scene
    return out


def run(cfg: UiServiceConfig, stop: threading.Event) -> int:
    """Serve the dashboard until ``stop`` is set.

    The page is up at once; until the Zenoh router answers it says what it waits for.
    """
    if cfg.ui.host not in ("127.0.0.1", "localhost", "::1"):
        log.warning(
            "dashboard served on %s: anyone who can reach port %d can e-stop, change modes and drive "
            "the robot (no login yet)",
            cfg.ui.host,
            cfg.ui.port,
        )
    server = viser.ViserServer(host=cfg.ui.host, port=cfg.ui.port, label=cfg.ui.title, verbose=False)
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
        if dashboard is not None:
            dashboard.close()
        server.stop()
        if node is not None:
            node.close()
    return 0
