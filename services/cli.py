"""The `tripilot` command line: one entry point, one subcommand per piece.

Subcommands are a registry (:data:`COMMANDS`), not an if/elif chain. Service
subcommands (router, robot, station, ui) share the same options for joining
the network, so starting services on separate hosts needs no config editing::

    tripilot router  --listen tcp/0.0.0.0:7447
    tripilot robot   --connect tcp/ROUTER_HOST:7447 --robot-id lab1
    tripilot station --connect tcp/ROUTER_HOST:7447 --robot-id lab1
    tripilot ui      --connect tcp/ROUTER_HOST:7447 --robot-id lab1
    tripilot recorder --connect tcp/ROUTER_HOST:7447 --robot-id lab1 --dataset data/pick

Errors a user can fix (bad config, unreachable router) print one clear
message and exit non-zero, without a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import re
import sys
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from tripilot.shared import config as config_mod
from tripilot.shared.errors import ConfigError, TripilotError
from tripilot.shared.runtime import install_stop_signals, setup_logging

from .options import Option

log = logging.getLogger("tripilot")

EXIT_CONFIG = 2
EXIT_RUNTIME = 3


@dataclass(frozen=True)
class Command:
    """A subcommand: where its code lives and how it is wired."""

    name: str
    help: str
    module: str
    service: bool = False  # a long-running service taking the common network options
    config_class: str = ""  # for services: the config dataclass in `module`


COMMANDS: dict[str, Command] = {
    c.name: c
    for c in (
        Command(
            "router",
            "run a Zenoh router (the rendezvous point for clients)",
            "tripilot.services.router",
            service=True,
            config_class="RouterServiceConfig",
        ),
        Command(
            "robot",
            "run the robot service (followers, base, lidar, cameras; MuJoCo or hardware)",
            "tripilot.services.robot.service",
            service=True,
            config_class="RobotServiceConfig",
        ),
        Command(
            "station",
            "run the operator station (pedal, leader arms, feedback cues)",
            "tripilot.services.station.service",
            service=True,
            config_class="StationServiceConfig",
        ),
        Command(
            "ui",
            "serve the browser dashboard (viser)",
            "tripilot.services.ui.service",
            service=True,
            config_class="UiServiceConfig",
        ),
        Command(
            "recorder",
            "run the recorder (episodes of every stream, aligned into HDF5)",
            "tripilot.services.recorder.service",
            service=True,
            config_class="RecorderServiceConfig",
        ),
        Command(
            "record",
            "start, stop, discard episodes on the recorder (or single keys)",
            "tripilot.services.recorder.record_cli",
        ),
        Command(
            "episodes",
            "list, show, validate, delete, recover episodes; export to LeRobot v3",
            "tripilot.services.recorder.episodes_cli",
        ),
        Command(
            "metrics", "teleoperation metrics of a dataset: table, JSON, plots", "tripilot.services.recorder.metrics"
        ),
        Command(
            "replay",
            "replay an episode's commands on the MuJoCo robot and report drift",
            "tripilot.services.recorder.replay",
        ),
        Command(
            "demo",
            "start router, MuJoCo robot, scripted station and dashboard on this machine",
            "tripilot.services.demo",
        ),
        Command(
            "keys", "print every Zenoh key expression (key, message, publisher, rate)", "tripilot.services.keys_cli"
        ),
        Command(
            "config",
            "print a service's effective config, or the reference of every field",
            "tripilot.services.config_cli",
        ),
        Command("doctor", "check a rig config against this machine and name what is wrong", "tripilot.services.doctor"),
        Command("field", "train or inspect the manipulability field artifact", "tripilot.services.field_cli"),
        Command(
            "collect",
            "record scripted demonstrations of a simulated task through station, robot and recorder",
            "tripilot.services.collect",
        ),
        Command(
            "train", "train (torque-augmented) ACT on recorded demonstrations", "tripilot.services.policy.train_cli"
        ),
        Command(
            "eval",
            "closed-loop rollouts of a trained policy on a simulated task: success rate and reward",
            "tripilot.services.evaluate",
        ),
        Command(
            "protocol",
            "the paper's policy protocol: collect, train ACT and ACT + torque, evaluate, table beside the paper's",
            "tripilot.services.protocol",
        ),
        Command(
            "policy",
            "run the ACT policy service: 10 Hz inference, action chunks for the robot's POLICY mode",
            "tripilot.services.policy.service",
            service=True,
            config_class="PolicyServiceConfig",
        ),
        Command(
            "calibrate",
            "calibrate the head and wrist cameras (ChArUco board, SE(3) solve) and write the calibration file",
            "tripilot.services.calibrate",
        ),
        Command(
            "up", "start this host's services from its deployment profile and supervise them", "tripilot.services.up"
        ),
        Command("certs", "create a CA and per-identity TLS certificates for a deployment", "tripilot.services.certs"),
        Command("users", "add, list or remove the dashboard's users (hashed passwords)", "tripilot.services.users_cli"),
    )
}


#: The options every service shares; like a service's own (services/options.py) each overrides a config field.
NETWORK_OPTIONS = (
    Option("--robot-id", "robot id: keys live under tripilot/<ID>/ (default: robot)", "robot_id", metavar="ID"),
    Option(
        "--connect",
        "endpoint to connect to, e.g. tcp/10.0.0.2:7447 (repeatable; replaces the config's list)",
        "zenoh.connect",
        metavar="ENDPOINT",
        repeat=True,
    ),
    Option(
        "--listen",
        "endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable; replaces the config's list)",
        "zenoh.listen",
        metavar="ENDPOINT",
        repeat=True,
    ),
    Option("--mode", "client (behind a router) or peer (full mesh)", "zenoh.mode", choices=("client", "peer")),
    Option("--log-level", "logging level", "log_level", choices=("DEBUG", "INFO", "WARNING", "ERROR")),
)


def add_network_arguments(p: argparse.ArgumentParser) -> None:
    """The options every service shares; they override the config file."""
    g = p.add_argument_group("network (override the config file)")
    g.add_argument("--config", metavar="FILE", help="TOML config file for this service (default: built-in defaults)")
    g.add_argument(
        "--config-table",
        metavar="NAME",
        help="read the config from table NAME of --config (a `tripilot up` profile holds one per service)",
    )
    for opt in NETWORK_OPTIONS:
        opt.add_to(g)
    g.add_argument(
        "--set",
        metavar="KEY=VALUE",
        action="append",
        default=[],
        dest="overrides",
        help="override any config field, e.g. --set watchdog.deadline_ms=150 (repeatable)",
    )


def service_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """Turn the common options into dotted config overrides (the named options win over --set)."""
    out: dict[str, Any] = {}
    for text in args.overrides:
        key, value = config_mod.parse_override(text)
        out[key] = value
    for opt in NETWORK_OPTIONS:
        out.update(opt.overrides(args))
    return out


def load_service_config(cmd: Command, args: argparse.Namespace, extra: dict[str, Any] | None = None) -> Any:
    module = importlib.import_module(cmd.module)
    cls = getattr(module, cmd.config_class)
    overrides = service_overrides(args)
    hook: Callable[[argparse.Namespace], dict[str, Any]] | None = getattr(module, "overrides_from_args", None)
    if hook is not None:
        overrides.update(hook(args))
    overrides.update(extra or {})
    table = getattr(args, "config_table", None)
    label = f"{args.config} [{table}]" if table else args.config
    return config_mod.load(cls, args.config, overrides, label=label or f"{cmd.name} config", table=table)


def _run_service(cmd: Command, args: argparse.Namespace) -> int:
    cfg = load_service_config(cmd, args)
    setup_logging(cfg.log_level)
    # Zenoh callbacks (commands, efforts) must not wait out CPython's default 5 ms GIL switch interval
    # behind a busy control loop: hand the GIL over every 0.5 ms instead.
    sys.setswitchinterval(0.0005)
    stop = threading.Event()
    install_stop_signals(stop)
    module = importlib.import_module(cmd.module)
    result: int = module.run(cfg, stop)
    return result


_ROLE = re.compile(r":[a-z]+(?::[a-z]+)?:`(~?)([^`<]*?)(?:\s*<[^`>]*>)?`")


def plain_text(doc: str) -> str:
    """A module docstring as a terminal shows it: without reST roles, double backquotes or literal-block colons.

    Module docstrings are written for Sphinx-style readers (``:func:`x```, ````x````, ``text::``); ``--help``
    prints them as the description, so the markup is turned into the plain words it stands for.
    """

    def role(match: re.Match[str]) -> str:
        tilde, target = match.group(1), match.group(2).strip()
        return target.rsplit(".", 1)[-1] if tilde else target

    text = _ROLE.sub(role, doc)
    text = re.sub(r"``(.+?)``", r"\1", text, flags=re.S)
    text = re.sub(r"\*\*(\S.*?)\*\*", r"\1", text)
    lines = []
    for line in text.splitlines():
        stripped = line.rstrip()
        if stripped.strip() == "::":
            continue
        if stripped.endswith("::"):
            stripped = stripped[:-1]  # "as follows::" introduces the block below: one colon in plain text
        lines.append(stripped)
    return "\n".join(lines)


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="tripilot",
        description="TriPilot-FF: feedback-guided whole-body teleoperation over Zenoh. "
        "Start each service on its own host, or everything at once with `tripilot demo`.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="Run `tripilot <command> --help` for the options of one command.",
    )
    sub = parser.add_subparsers(dest="command", metavar="<command>")
    only = _requested_command(argv)
    for cmd in COMMANDS.values():
        module = None
        missing = ""
        if only is None or only == cmd.name:
            try:
                module = importlib.import_module(cmd.module)
            except ImportError as exc:  # an optional extra is not installed on this host
                missing = f"{exc.name or exc}"
        doc = plain_text((module.__doc__ if module is not None else None) or cmd.help)
        if missing:
            doc += f"\n\nUnavailable on this host: module {missing!r} is missing (pip install 'tripilot-ff[ui]'?)."
        p = sub.add_parser(
            cmd.name, help=cmd.help, description=doc.strip(), formatter_class=argparse.RawDescriptionHelpFormatter
        )
        if cmd.service:
            add_network_arguments(p)
        add_args = getattr(module, "add_arguments", None)
        if add_args is not None:
            add_args(p)
        p.set_defaults(_cmd=cmd, _missing=missing, _parser=p)
    return parser


def _requested_command(argv: list[str] | None) -> str | None:
    """The subcommand named on the command line, so only its module is imported."""
    words = sys.argv[1:] if argv is None else argv
    for word in words:
        if word in COMMANDS:
            return word
        if not word.startswith("-"):
            return None
    return None


def main(argv: list[str] | None = None) -> int:
    parser = build_parser(argv)
    args, unknown = parser.parse_known_args(argv)
    if unknown:
        # Name the subcommand's own usage, not the top level's.
        getattr(args, "_parser", parser).error(f"unrecognized arguments: {' '.join(unknown)}")
    cmd: Command | None = getattr(args, "_cmd", None)
    if cmd is None:
        parser.print_help()
        return EXIT_CONFIG
    if args._missing:
        print(
            f"tripilot {cmd.name}: needs the missing module {args._missing!r}; install the matching extra, "
            "e.g. pip install 'tripilot-ff[ui]'",
            file=sys.stderr,
        )
        return EXIT_CONFIG
    try:
        if cmd.service:
            return _run_service(cmd, args)
        module = importlib.import_module(cmd.module)
        result: int = module.run(args)
        return result
    except ConfigError as exc:
        print(f"tripilot {cmd.name}: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    except TripilotError as exc:
        print(f"tripilot {cmd.name}: {exc}", file=sys.stderr)
        return EXIT_RUNTIME
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
