"""Start this host's services from its deployment profile, and supervise them.

    tripilot up --profile lan/robot                  # profiles live in DEPLOY_DIR/profiles/
    tripilot up --profile wan/station --deploy-dir /etc/tripilot
    tripilot up --list                               # the profiles there, with their descriptions

A profile (``profiles/<layout>/<host>.toml``) names the services this host runs
and holds each one's config as a table of the same name::

    [profile]
    description = "robot host: the robot service, client of the site router"
    services = ["robot"]

    [robot]                  # exactly what `tripilot robot --config FILE` reads
    robot_id = "lab1"
    [robot.zenoh]
    connect = ["tls/router.lab:7447"]

Each service runs as its own process (``tripilot <service> --config PROFILE
--config-table <service>``) with the deploy directory as its working directory,
so relative paths (certs/, rig.toml) resolve there. A service that exits is
restarted with backoff; SIGINT/SIGTERM stops them all (SIGTERM, then SIGKILL
after ``--grace`` seconds) and returns once they are gone.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import subprocess
import sys
import threading
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from tripilot.shared.errors import ConfigError

log = logging.getLogger("tripilot.up")

EXIT_CONFIG = 2  # services/cli.py's exit status for a config error


def default_deploy_dir() -> Path:
    """$TRIPILOT_DEPLOY_DIR, else /etc/tripilot when it holds profiles, else ./deploy."""
    env = os.environ.get("TRIPILOT_DEPLOY_DIR")
    if env:
        return Path(env)
    if Path("/etc/tripilot/profiles").is_dir():
        return Path("/etc/tripilot")
    return Path("deploy")


@dataclass(frozen=True)
class Profile:
    name: str
    path: Path
    description: str
    services: tuple[str, ...]


def list_profiles(deploy_dir: Path) -> list[str]:
    root = deploy_dir / "profiles"
    return sorted(str(p.relative_to(root).with_suffix("")) for p in root.rglob("*.toml")) if root.is_dir() else []


def load_profile(deploy_dir: Path, name: str) -> Profile:
    """Read and check a profile: it exists, names known services, and holds a table for each."""
    from tripilot.services.cli import COMMANDS

    path = deploy_dir / "profiles" / f"{name}.toml"
    if ".." in Path(name).parts or not path.is_file():
        known = list_profiles(deploy_dir)
        hint = f"; known profiles: {', '.join(known)}" if known else f" (no profiles under {deploy_dir / 'profiles'})"
        raise ConfigError(f"unknown profile {name!r} in {deploy_dir}{hint}")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    head = data.get("profile")
    if not isinstance(head, dict) or not isinstance(head.get("services"), list) or not head["services"]:
        raise ConfigError(f"{path}: needs a [profile] table with a non-empty `services` list")
    services = tuple(str(s) for s in head["services"])
    for svc in services:
        cmd = COMMANDS.get(svc)
        if cmd is None or not cmd.service:
            runnable = ", ".join(c.name for c in COMMANDS.values() if c.service)
            raise ConfigError(f"{path}: service {svc!r} is not a service of this installation (have: {runnable})")
        if not isinstance(data.get(svc), dict):
            raise ConfigError(f"{path}: service {svc!r} has no [{svc}] table with its config")
    return Profile(name, path, str(head.get("description", "")), services)


def check_configs(profile: Profile, deploy_dir: Path) -> None:
    """Load every service's config now, so a mistake fails before anything starts."""
    from tripilot.services.cli import COMMANDS, load_service_config

    cwd = Path.cwd()
    os.chdir(deploy_dir)
    try:
        for svc in profile.services:
            ns = argparse.Namespace(
                config=str(profile.path.resolve()),
                config_table=svc,
                overrides=[],
                robot_id=None,
                connect=None,
                listen=None,
                mode=None,
                log_level=None,
            )
            load_service_config(COMMANDS[svc], ns)
    finally:
        os.chdir(cwd)


def _die_with_parent() -> None:
    """Linux: SIGTERM this child when the supervisor dies, even by SIGKILL (best effort elsewhere)."""
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


@dataclass
class Child:
    service: str
    argv: list[str]
    cwd: Path
    proc: subprocess.Popen[bytes] | None = None
    restarts: int = 0
    backoff_s: float = 1.0
    next_start_s: float = 0.0
    started_s: float = field(default=0.0)

    def start(self) -> None:
        # Its own session: a terminal's Ctrl-C reaches only the supervisor, which stops each child once
        # (a second signal would make a service skip its safe shutdown). It dies with the supervisor.
        self.proc = subprocess.Popen(self.argv, cwd=self.cwd, start_new_session=True, preexec_fn=_die_with_parent)
        self.started_s = time.monotonic()
        log.info("up: started %s (pid %d)", self.service, self.proc.pid)


class Supervisor:
    """Runs the children, restarts the ones that die, stops them all on request."""

    def __init__(self, children: list[Child], grace_s: float, restart: bool) -> None:
        self.children = children
        self.grace_s = grace_s
        self.restart = restart

    def run(self, stop: threading.Event) -> int:
        for c in self.children:
            c.start()
        failed = 0
        while not stop.wait(0.2):
            now = time.monotonic()
            for c in self.children:
                if c.proc is None:
                    if now >= c.next_start_s:
                        c.start()
                    continue
                rc = c.proc.poll()
                if rc is None:
                    if now - c.started_s > 30.0:
                        c.backoff_s = 1.0  # it ran long enough: the next failure starts the backoff again
                    continue
                if not self.restart or rc == EXIT_CONFIG:  # a config error does not fix itself by restarting
                    log.error("up: %s exited with status %d; stopping the others", c.service, rc)
                    failed = rc or 1
                    stop.set()
                    break
                c.restarts += 1
                c.proc = None
                c.next_start_s = now + c.backoff_s
                log.warning(
                    "up: %s exited with status %d; restart %d in %.0f s", c.service, rc, c.restarts, c.backoff_s
                )
                c.backoff_s = min(c.backoff_s * 2, 30.0)
        self.stop_all()
        return failed

    def stop_all(self) -> None:
        running = [c for c in self.children if c.proc is not None and c.proc.poll() is None]
        for c in reversed(running):  # the router (listed first) goes last
            assert c.proc is not None
            c.proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + self.grace_s
        for c in reversed(running):
            assert c.proc is not None
            try:
                c.proc.wait(max(0.1, deadline - time.monotonic()))
                log.info("up: %s stopped (status %d)", c.service, c.proc.returncode)
            except subprocess.TimeoutExpired:
                log.warning("up: %s did not stop within %.0f s: killing it", c.service, self.grace_s)
                c.proc.kill()
                c.proc.wait(5)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--profile", metavar="NAME", help="profile to start, e.g. lan/robot (see --list)")
    p.add_argument(
        "--deploy-dir",
        metavar="DIR",
        type=Path,
        default=None,
        help="deployment directory with profiles/ and certs/ (default: $TRIPILOT_DEPLOY_DIR, /etc/tripilot "
        "if it has profiles, else ./deploy)",
    )
    p.add_argument("--list", action="store_true", help="list the profiles in the deploy directory and exit")
    p.add_argument("--check", action="store_true", help="load every service's config and exit (starts nothing)")
    p.add_argument("--grace", type=float, default=10.0, help="seconds a service gets to stop before SIGKILL")
    p.add_argument(
        "--no-restart", action="store_true", help="stop everything when one service exits (default: restart it)"
    )


def run(args: argparse.Namespace) -> int:
    from tripilot.shared.runtime import install_stop_signals, setup_logging

    setup_logging("INFO")
    deploy_dir: Path = args.deploy_dir or default_deploy_dir()
    if not deploy_dir.is_dir():
        raise ConfigError(f"deploy directory {deploy_dir} does not exist (--deploy-dir DIR)")
    if args.list:
        for name in list_profiles(deploy_dir):
            try:
                print(f"{name:24s} {load_profile(deploy_dir, name).description}")
            except ConfigError as exc:
                print(f"{name:24s} (unavailable here: {exc})")
        return 0
    if not args.profile:
        raise ConfigError("name a profile: --profile NAME (tripilot up --list shows them)")
    profile = load_profile(deploy_dir, args.profile)
    check_configs(profile, deploy_dir)
    if args.check:
        print(f"profile {profile.name}: {', '.join(profile.services)}: configs are valid")
        return 0
    children = [
        Child(
            svc,
            [
                sys.executable,
                "-m",
                "tripilot.services.cli",
                svc,
                "--config",
                str(profile.path.resolve()),
                "--config-table",
                svc,
            ],
            deploy_dir.resolve(),
        )
        for svc in profile.services
    ]
    log.info("up: profile %s (%s): %s", profile.name, profile.description, ", ".join(profile.services))
    stop = threading.Event()
    install_stop_signals(stop)
    return Supervisor(children, args.grace, restart=not args.no_restart).run(stop)
