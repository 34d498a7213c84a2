"""Start the whole system on this machine: router, MuJoCo robot, scripted station and dashboard.

Every piece runs as its own process and talks over Zenoh on loopback, exactly
as it would across hosts. No display and no GPU are needed (MuJoCo renders
with EGL in software). Open the printed URL in a browser to watch.

    tripilot demo                         # loops the scripted route until Ctrl-C; prints the dashboard URL
    tripilot demo --once                  # the route once, then the robot stands still
    tripilot demo --headless --duration 30    # no dashboard; prints a summary and exits 0

The summary lists commands received by the robot, distance driven, watchdog
events, collisions and every loop's overruns, read from the services' own
``stats`` queryables.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tripilot.shared import keys
from tripilot.shared import messages as m
from tripilot.shared.errors import ConfigError, TransportError, TripilotError
from tripilot.shared.runtime import install_stop_signals, port_in_use, setup_logging
from tripilot.shared.transport import DEFAULT_ROUTER, Node, ZenohConfig

log = logging.getLogger("tripilot.demo")

CHANNELS = ("pedal", "force", "guidance")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--headless", action="store_true", help="no dashboard; run for --duration and print a summary")
    p.add_argument(
        "--duration",
        type=float,
        metavar="SECONDS",
        help="stop after this long (default: the script's length with --headless, else until Ctrl-C)",
    )
    p.add_argument("--scene", default="room", help="MuJoCo scene (default: room)")
    p.add_argument("--script", default="demo", help="station operator script (default: demo), or a .toml path")
    p.add_argument(
        "--once",
        action="store_true",
        help="run the scripted route once, then stand still (default: loop it until Ctrl-C or --duration)",
    )
    p.add_argument(
        "--operator",
        choices=("script", "dashboard"),
        default="script",
        help="who drives: the task script, or you from the dashboard's virtual operator",
    )
    p.add_argument(
        "--channels",
        default="pedal,force,guidance",
        help="feedback channels on, comma-separated from pedal,force,guidance, or 'none'",
    )
    p.add_argument("--no-cameras", action="store_true", help="do not render or stream the cameras")
    p.add_argument(
        "--camera-hz",
        type=float,
        metavar="HZ",
        help="camera rate (default: the paper's 30 Hz, or 10 Hz on a host with 2 cores or fewer: software "
        "rendering of three RGB-D cameras costs about 40-50 ms of CPU a frame set, 1.2-1.5 cores at 30 Hz)",
    )
    p.add_argument("--robot-id", default="demo", help="robot id (default: demo)")
    p.add_argument(
        "--router-port",
        type=int,
        default=0,
        help="router TCP port on 127.0.0.1 (default: 7447 if free, else a free one)",
    )
    p.add_argument("--ui-port", type=int, default=8080, help="dashboard port on 127.0.0.1 (default: 8080)")
    p.add_argument("--log-dir", type=Path, help="write each service's log here (default: a temporary folder)")
    p.add_argument(
        "--record",
        type=Path,
        metavar="DATASET",
        help="also run the recorder, saving episodes to this folder (drive it with `tripilot record --robot-id "
        "demo`); the operator script then loops, so every episode has someone driving",
    )


def camera_rate_hz(requested: float | None, cores: int | None = None) -> float:
    """The demo's camera rate: as asked, else 30 Hz (the paper's), or 10 Hz where there are <= 2 cores."""
    if requested is not None:
        if not 0.5 <= requested <= 60.0:
            raise ConfigError(f"--camera-hz must be between 0.5 and 60, got {requested:g}")
        return requested
    n = cores if cores is not None else (os.cpu_count() or 1)
    if n <= 2:
        log.info(
            "demo: %d CPU cores: cameras at 10 Hz (software rendering at 30 Hz needs 1.2-1.5 cores; --camera-hz 30)", n
        )
        return 10.0
    return 30.0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


DEFAULT_PORT = int(DEFAULT_ROUTER.rsplit(":", 1)[1])


def _router_port() -> int:
    """Zenoh's usual 7447 when it is free, so that `tripilot record`, `episodes` and the rest reach the demo with
    their default --connect; else any free port (the demo then says which --connect to use)."""
    return _free_port() if port_in_use("127.0.0.1", DEFAULT_PORT) else DEFAULT_PORT


@dataclass
class Child:
    name: str
    proc: subprocess.Popen[bytes]
    log_path: Path
    returncode: int | None = None


@dataclass
class Summary:
    duration_s: float = 0.0
    stats: dict[str, m.ServiceStats] = field(default_factory=dict)
    exit_codes: dict[str, int] = field(default_factory=dict)

    def counter(self, service: str, name: str) -> float:
        s = self.stats.get(service)
        return float(s.counters.get(name, 0.0)) if s else 0.0

    def lines(self) -> list[str]:
        out = [f"demo ran for {self.duration_s:.1f} s"]
        out.append(
            f"  commands received by the robot: {self.counter('robot', 'commands_received'):.0f}"
            f" (applied {self.counter('robot', 'commands_applied'):.0f})"
        )
        out.append(f"  distance driven: {self.counter('robot', 'distance_driven_m'):.2f} m")
        out.append(
            f"  watchdog events: {self.counter('robot', 'watchdog_events'):.0f}"
            f" (and {self.counter('robot', 'own_stalls'):.0f} stalls of the robot's own loop, waited out)"
        )
        out.append(f"  collisions (robot-environment contact events): {self.counter('robot', 'collision_events'):.0f}")
        lat = self.stats.get("robot")
        if lat and "command_apply_ms" in lat.latencies_ms:
            p50, p99, _mx, n = lat.latencies_ms["command_apply_ms"]
            out.append(f"  command publish-to-apply latency: p50 {p50:.2f} ms, p99 {p99:.2f} ms ({n} samples)")
        for name, st in self.stats.items():
            for lp in st.loops:
                out.append(
                    f"  loop {lp.name}: {lp.ticks} ticks at {lp.achieved_hz:.1f}/{lp.rate_hz:.0f} Hz, "
                    f"{lp.overruns} overruns, jitter p99 {lp.jitter_p99_ms:.2f} ms"
                )
            if st.bad_messages:
                out.append(f"  {name}: rejected messages {st.bad_messages}")
        for name, code in self.exit_codes.items():
            if code != 0:
                out.append(f"  {name} exited with code {code}")
        return out


class Demo:
    def __init__(self, args: argparse.Namespace, extra_argv: dict[str, list[str]] | None = None) -> None:
        self.args = args
        self.extra_argv = extra_argv or {}  # more arguments per service (tripilot collect's recorder settings)
        self.port = args.router_port or _router_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.children: list[Child] = []
        if args.log_dir:
            self.log_dir = Path(args.log_dir)
        else:
            import tempfile

            self.log_dir = Path(tempfile.mkdtemp(prefix="tripilot-demo-"))
        self.log_dir.mkdir(parents=True, exist_ok=True)
        channels = set() if args.channels == "none" else {c.strip() for c in args.channels.split(",") if c.strip()}
        unknown = channels - set(CHANNELS)
        if unknown:
            raise TripilotError(
                f"--channels: unknown channel(s) {', '.join(sorted(unknown))}; use {', '.join(CHANNELS)}"
            )
        self.channels = channels
        self.camera_hz = None if args.no_cameras else camera_rate_hz(args.camera_hz)

    def _spawn(self, name: str, argv: list[str]) -> Child:
        path = self.log_dir / f"{name}.log"
        logf = open(path, "wb")  # noqa: SIM115 - owned by the child's lifetime
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        env.setdefault("MUJOCO_GL", "egl")
        proc = subprocess.Popen(
            [sys.executable, "-m", "tripilot.services.cli", *argv, *self.extra_argv.get(name, [])],
            stdout=logf,
            stderr=subprocess.STDOUT,
            env=env,
            start_new_session=True,
        )
        child = Child(name, proc, path)
        self.children.append(child)
        log.info("started %s (pid %d), log %s", name, proc.pid, path)
        return child

    def start(self) -> None:
        a = self.args
        net = ["--connect", self.endpoint, "--robot-id", a.robot_id]
        self._spawn("router", ["router", "--listen", self.endpoint, "--robot-id", a.robot_id])
        robot = ["robot", *net, "--scene", a.scene]
        if self.camera_hz is None:
            robot += ["--set", "mujoco.cameras_enabled=false"]
        else:
            hz = self.camera_hz
            robot += ["--set", f"mujoco.camera_rate_hz={hz:g}", "--set", f"rates.camera_hz={hz:g}"]
        self._spawn("robot", robot)
        station = ["station", *net, "--set", f"operator.script={a.script}", "--set", f"operator_source={a.operator}"]
        station += ["--set", f"operator.loop={'false' if a.once else 'true'}"]
        for ch in CHANNELS:
            station += ["--set", f"channels.{ch}={'true' if ch in self.channels else 'false'}"]
        if a.record is not None:
            station += ["--set", "operator.loop=true"]
        self._spawn("station", station)
        if a.record is not None:
            rig = f"simulation: MuJoCo scene {a.scene}, script {a.script}"
            self._spawn("recorder", ["recorder", *net, "--dataset", str(a.record), "--set", f"recording.rig={rig}"])
            where = "" if self.port == DEFAULT_PORT else f"--connect {self.endpoint} "
            log.info("recording to %s: drive it with `tripilot record %s--robot-id %s`", a.record, where, a.robot_id)
        if not a.headless:
            self._spawn("ui", ["ui", *net, "--set", f"ui.port={a.ui_port}", "--scene", a.scene])

    def wait_ready(self, node: Node, timeout_s: float = 60.0) -> None:
        wanted = {"router", "robot", "station"} | (set() if self.args.headless else {"ui"})
        if self.args.record is not None:
            wanted.add("recorder")
        seen: set[str] = set()
        lock = threading.Lock()

        def on_token(sample: Any) -> None:
            parts = str(sample.key_expr).split("/")
            if len(parts) >= 4 and "PUT" in str(sample.kind):
                with lock:
                    seen.add(parts[3])

        node.session.liveliness().declare_subscriber(
            keys.alive_prefix(self.args.robot_id) + "/**", on_token, history=True
        )
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self._check_children()
            with lock:
                if wanted <= seen:
                    return
            time.sleep(0.1)
        with lock:
            missing = wanted - seen
        raise TransportError(
            f"demo: {', '.join(sorted(missing))} did not come up within {timeout_s:.0f} s; "
            f"see the logs in {self.log_dir}"
        )

    def _check_children(self) -> None:
        for c in self.children:
            code = c.proc.poll()
            if code is not None and c.returncode is None:
                c.returncode = code
                tail = c.log_path.read_text(errors="replace").strip().splitlines()[-15:]
                raise TripilotError(
                    f"demo: {c.name} exited early with code {code}; last lines of {c.log_path}:\n"
                    + "\n".join("    " + t for t in tail)
                )

    def collect(self, node: Node) -> dict[str, m.ServiceStats]:
        out: dict[str, m.ServiceStats] = {}
        for name in ("robot", "station", "ui"):
            try:
                out[name] = node.request(
                    keys.STATS.key(self.args.robot_id, service=name), None, m.ServiceStats, timeout_s=2.0
                )
            except TransportError:
                continue
        return out

    def shutdown(self) -> dict[str, int]:
        codes: dict[str, int] = {}
        # Clients first (any this demo does not know by name, e.g. tripilot eval's policy), the router last.
        order = ["recorder", "station", "ui", "robot", "router"]
        rank = {name: i for i, name in enumerate(order)}
        for c in sorted(self.children, key=lambda c: rank.get(c.name, -1)):
            if c.proc.poll() is None:
                c.proc.send_signal(signal.SIGTERM)
                try:
                    c.proc.wait(15)
                except subprocess.TimeoutExpired:
                    log.warning("%s did not stop within 15 s: killing it", c.name)
                    c.proc.kill()
                    c.proc.wait(5)
            codes[c.name] = int(c.proc.returncode)
        return codes


def run(args: argparse.Namespace) -> int:
    setup_logging("INFO")
    stop = threading.Event()
    install_stop_signals(stop)
    if args.duration is not None and args.duration <= 0:
        raise ConfigError(f"--duration must be a positive number of seconds, got {args.duration:g}")
    if not args.headless and port_in_use("127.0.0.1", args.ui_port):
        raise ConfigError(
            f"--ui-port {args.ui_port}: something on this machine already listens there; "
            "pick another (--ui-port 8090) or stop it"
        )
    demo = Demo(args)
    duration = args.duration
    if duration is None and args.headless:
        from tripilot.services.station.operator import load_script

        duration = load_script(args.script).duration_s + 2.0
    summary = Summary()
    node: Node | None = None
    t0 = time.monotonic()
    try:
        demo.start()
        node = Node("demo", args.robot_id, ZenohConfig(connect=(demo.endpoint,), connect_timeout_s=30.0), stop=stop)
        demo.wait_ready(node)
        if not args.headless:
            print(f"\n  TriPilot-FF dashboard: http://127.0.0.1:{args.ui_port}\n", flush=True)
        log.info("demo: running%s", f" for {duration:.0f} s" if duration else " until Ctrl-C")
        t0 = time.monotonic()
        _wait(demo, stop, duration, t0)
        summary.stats = demo.collect(node)
    except TripilotError as exc:
        print(f"tripilot demo: {exc}", file=sys.stderr)
        summary.exit_codes = demo.shutdown()
        return 3
    finally:
        summary.duration_s = time.monotonic() - t0
        if node is not None:
            node.close()
    summary.exit_codes = demo.shutdown()
    print("\n".join(summary.lines()), flush=True)
    failed = [n for n, c in summary.exit_codes.items() if c != 0]
    if failed:
        print(f"tripilot demo: {', '.join(failed)} did not exit cleanly; logs in {demo.log_dir}", file=sys.stderr)
        return 1
    if summary.counter("robot", "commands_received") <= 0:
        print("tripilot demo: the robot received no commands", file=sys.stderr)
        return 1
    return 0


def _wait(demo: Demo, stop: threading.Event, duration: float | None, t0: float) -> None:
    """Wait for the end, with a progress bar when there is a known duration and a terminal."""
    bar = None
    if duration and sys.stderr.isatty():
        from tqdm import tqdm

        bar = tqdm(total=round(duration), unit="s", desc="demo", leave=False)
    try:
        last = 0
        while not stop.is_set():
            demo._check_children()
            elapsed = time.monotonic() - t0
            if duration and elapsed >= duration:
                break
            if bar is not None and int(elapsed) > last:
                bar.update(int(elapsed) - last)
                last = int(elapsed)
            stop.wait(0.2)
    finally:
        if bar is not None:
            bar.close()
