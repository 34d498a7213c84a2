"""The services as separate processes, talking over real Zenoh through a real router.

Each test starts `tripilot router`, `tripilot robot` (MuJoCo) and `tripilot
station` (simulated devices, scripted operator) through the CLI and watches
the robot's state stream from the test process.
"""

from __future__ import annotations

import math
import os
import shutil
import struct
import subprocess
import time
import uuid
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.conftest import Proc, free_port, wait_for, zenoh_cfg
from tripilot.services.station.operator import POSES
from tripilot.shared import keys
from tripilot.shared import messages as m
from tripilot.shared.transport import Node

pytestmark = pytest.mark.slow


#: The namespace host each service runs on when a System is spread over hosts: the recorder beside the robot,
#: the dashboard beside the operator. The router runs on the router host (this namespace), with the test.
HOST_OF = {"robot": "robot", "recorder": "robot", "station": "station", "ui": "station"}


class System:
    """Router, services and a monitor for one robot id. With ``hosts`` (from ``_namespaces``) the robot and the
    station each run on their own network-namespace host, reaching the router only over their veth."""

    def __init__(
        self,
        procs: list[Proc],
        robot_id: str,
        script: str = "cruise",
        scene: str = "empty",
        hosts: dict[str, tuple[str, str]] | None = None,
    ) -> None:
        self.procs = procs
        self.robot_id = robot_id
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"  # the router host's own: the monitor's
        self.script = script
        self.scene = scene
        self.hosts = hosts
        self.listen = [self.endpoint, *(f"tcp/{net}.1:{self.port}" for _ns, net in (hosts or {}).values())]

    def start_router(self) -> Proc:
        listen = [arg for e in self.listen for arg in ("--listen", e)]
        p = Proc("router", ["router", *listen, "--robot-id", self.robot_id])
        self.procs.append(p)
        return p

    def start(self, service: str, *args: str) -> Proc:
        """``tripilot <service>`` on its host, connected to the router's address on that host's link."""
        netns, endpoint = None, self.endpoint
        if self.hosts:
            netns, net = self.hosts[HOST_OF[service]]
            endpoint = f"tcp/{net}.1:{self.port}"
        p = Proc(service, [service, "--connect", endpoint, "--robot-id", self.robot_id, *args], netns=netns)
        self.procs.append(p)
        return p

    def start_robot(self, *extra: str) -> Proc:
        return self.start("robot", "--scene", self.scene, "--set", "mujoco.cameras_enabled=false", *extra)

    def start_station(self, *extra: str) -> Proc:
        return self.start("station", "--set", f"operator.script={self.script}", *extra)

    def monitor(self) -> Node:
        return Node("test", self.robot_id, zenoh_cfg(self.port))


def _state(sub) -> m.RobotState:
    rec = sub.get()
    assert rec is not None
    return rec.msg


def _describe(sub, procs: list[Proc]) -> str:
    """What the robot was doing when a wait gave up, and the tail of every service's log."""
    rec = sub.get()
    if rec is None:
        what = "no robot state at all"
    else:
        st = rec.msg
        what = (
            f"mode {st.mode} ({st.hold_reason or 'no hold reason'}), {st.watchdog_events} watchdog events, "
            f"command age {st.command_age_ms:.0f} ms, base at x {st.base_pose.x_m:.3f} m moving "
            f"{st.base_twist.vx_mps:+.3f} m/s (applied {st.base_twist_applied.vx_mps:+.3f}), faults {st.faults}"
        )
    logs = "\n".join(f"--- {p.name}:\n" + "\n".join(p.output().splitlines()[-12:]) for p in procs)
    return f"robot: {what}\n{logs}"


@pytest.fixture
def system(procs):
    return System(procs, f"t{uuid.uuid4().hex[:8]}")


def test_commands_from_the_station_move_the_base_and_arms(system):
    system.start_router()
    system.start_robot()
    system.start_station()
    node = system.monitor()
    try:
        sub = node.latest(keys.ROBOT_STATE, m.RobotState)
        wait_for(lambda: sub.get() is not None, 60, "robot state")
        wait_for(lambda: _state(sub).mode == "TELEOP", 60, "station engages TELEOP")
        start = _state(sub)
        wait_for(lambda: _state(sub).base_pose.x_m > start.base_pose.x_m + 0.3, 30, "base drives forward")
        s = _state(sub)
        assert s.watchdog_tripped is False and s.command_age_ms < 100
        # The cruise script holds the arms in the "ready" pose: the followers got there from "home".
        ready = np.asarray(POSES["ready"])
        wait_for(lambda: np.max(np.abs(_state(sub).arm_q_rad - ready)) < 0.05, 30, "both arms reach 'ready'")
    finally:
        node.close()


def test_teleop_engages_when_the_leaders_are_far_from_the_followers_at_start(system):
    """A slow host: the script has moved the leaders to 'ready' (J2 1.4 rad off) before the robot is up.

    The robot refuses TELEOP while a leader is more than 0.8 rad from its follower; the scripted operator, as a
    person would, brings the leaders to the followers' pose before engaging, then carries on with its script.
    """
    system.start_router()
    # The script runs on without a robot (no pause while it is unreachable), as it did before the robot's
    # state came, or as it would on a host too slow to notice: the leaders end up far from the followers.
    system.start_station("--set", "operator.pause_after_s=0")
    node = system.monitor()
    try:
        cmd = node.latest(keys.COMMAND, m.WholeBodyCommand)
        ready = np.asarray(POSES["ready"])
        wait_for(
            lambda: cmd.get() is not None and np.abs(np.asarray(cmd.get().msg.arm_q_rad) - ready).max() < 0.05,
            60,
            "leaders at 'ready' with no robot",
        )
        system.start_robot()
        sub = node.latest(keys.ROBOT_STATE, m.RobotState)
        wait_for(lambda: sub.get() is not None, 60, "robot state")
        assert np.abs(_state(sub).arm_q_rad - ready).max() > 0.8  # the followers start far from the leaders
        wait_for(lambda: _state(sub).mode == "TELEOP", 60, "TELEOP engaged")
        wait_for(lambda: np.abs(_state(sub).arm_q_rad - ready).max() < 0.05, 60, "followers at 'ready'")
        wait_for(lambda: _state(sub).base_twist.vx_mps > 0.1, 30, "the script drives on")
    finally:
        node.close()


def test_killing_the_station_stops_the_base_within_the_deadline_and_restarting_resumes(system):
    system.start_router()
    system.start_robot("--set", "watchdog.deadline_ms=100")
    station = system.start_station()
    node = system.monitor()
    try:
        trips: list[m.RobotState] = []
        sub = node.latest(
            keys.ROBOT_STATE,
            m.RobotState,
            on_message=lambda rec: trips.append(rec.msg) if rec.msg.watchdog_tripped else None,
        )
        wait_for(lambda: sub.get() is not None and _state(sub).mode == "TELEOP", 60, "TELEOP")
        wait_for(lambda: _state(sub).base_twist.vx_mps > 0.1, 30, "base moving")
        # A starved host can trip the watchdog before the kill too (it holds, then resumes): count from here.
        events_before = _state(sub).watchdog_events
        station.kill()
        wait_for(lambda: any(t.watchdog_events > events_before for t in trips), 5, "watchdog trip")
        first = next(t for t in trips if t.watchdog_events > events_before)
        # Measured on the robot's own clock: the watchdog fired within the deadline plus a few control periods.
        assert 100 <= first.watchdog_trip_age_ms <= 100 + 30, first.watchdog_trip_age_ms
        assert first.mode == "HOLD" and first.hold_reason == "watchdog"
        assert first.base_twist_applied == m.Twist2D()
        held = first.arm_q_target_rad.copy()
        wait_for(lambda: abs(_state(sub).base_twist.vx_mps) < 0.02, 3, "base at rest")
        time.sleep(0.5)
        s = _state(sub)
        # (A command delayed in transit past the trip may resume and trip again: the hold pose is re-measured.)
        np.testing.assert_allclose(s.arm_q_target_rad, held, atol=5e-3)
        assert np.max(np.abs(s.arm_q_rad - held)) < 0.03, "arms hold their pose"
        x_stopped = s.base_pose.x_m
        system.start_station()
        wait_for(lambda: _state(sub).mode == "TELEOP", 60, "control resumes after the restart")
        wait_for(lambda: _state(sub).base_pose.x_m > x_stopped + 0.2, 30, "base drives again")
    finally:
        node.close()


def test_each_service_killed_and_restarted_reconnects_by_itself_and_the_dashboard_presence_shows_it(spread, tmp_path):
    """Robot and recorder on one namespace host, station and ui on another, the router on a third: SIGKILL each
    service in turn, then the router, while the rest run; restart only the one killed. The dashboard's presence
    view (the ui's own code) shows it gone, then up as a new instance; nobody else restarted; teleoperation
    resumes after the robot, station and router come back."""
    from tripilot.services.ui.feeds import Presence as DashboardPresence

    system = spread()

    starts = {
        "robot": system.start_robot,
        "station": system.start_station,
        "recorder": lambda: system.start("recorder", "--dataset", str(tmp_path / "ds")),
        "ui": lambda: system.start("ui", "--set", f"ui.port={free_port()}", "--scene", "empty"),
    }
    router = system.start_router()
    live = {name: start() for name, start in starts.items()}
    node = system.monitor()
    try:
        sub = node.latest(keys.ROBOT_STATE, m.RobotState)
        view = DashboardPresence(node, ("router", *starts))

        def row(svc: str):  # type: ignore[no-untyped-def]
            return next(e for e in view.snapshot() if e.service == svc)

        def engaged_and_driving(what: str) -> None:
            wait_for(lambda: sub.get() is not None and _state(sub).mode == "TELEOP", 90, f"TELEOP {what}")
            x0 = _state(sub).base_pose.x_m
            wait_for(lambda: _state(sub).base_pose.x_m > x0 + 0.1, 60, f"the base driving {what}")

        wait_for(lambda: all(row(s).up for s in ("router", *starts)), 90, "every service up in the presence view")
        engaged_and_driving("at start")
        for name in starts:
            before = row(name).instances
            others = {n: p.p.pid for n, p in live.items() if n != name}
            live[name].kill()
            wait_for(lambda name=name: not row(name).up, 30, f"the presence view showing {name} gone")
            live[name] = starts[name]()
            wait_for(
                lambda name=name, before=before: row(name).up and row(name).instances != before,
                90,
                f"the presence view showing {name} up again, as a new instance",
            )
            assert all(live[n].alive() and live[n].p.pid == pid for n, pid in others.items()), f"{name}: others"
            if name in ("robot", "station"):
                engaged_and_driving(f"after the {name} restarted")
        router.kill()
        wait_for(lambda: not row("station").up, 30, "the presence view losing the services with the router")
        router = system.start_router()
        wait_for(lambda: all(row(s).up for s in ("router", *starts)), 90, "every service back after the router")
        assert all(p.alive() for p in live.values()), "a service died with the router"
        engaged_and_driving("after the router restarted")
    finally:
        node.close()


#: What the robot and the station read (subscriptions and queryables that decode a request): the storm's
#: bad payloads on these must each be counted by that service. The storm itself covers every key in the table.
ROBOT_READS = (keys.COMMAND, keys.ESTOP, keys.POLICY_CHUNK, keys.MODE, keys.CARRY, keys.TASK)
STATION_READS = (keys.ROBOT_STATE, keys.CLEARANCE, keys.OPERATOR_INPUT, keys.CHANNELS)


def _poisoned(body: object) -> object:
    """The body with every float NaN and every float array's data NaN (what no constructor lets through)."""
    if isinstance(body, dict):
        if set(body) == {"dtype", "shape", "data"} and str(body["dtype"]).endswith("f8"):
            return {**body, "data": struct.pack("<d", math.nan) * max(1, len(body["data"]) // 8)}
        return {k: (v if k == "header" else _poisoned(v)) for k, v in body.items()}
    if isinstance(body, list):
        return [_poisoned(v) for v in body]
    return math.nan if isinstance(body, float) else body


def _bad_payloads(spec: keys.KeySpec, rng: np.random.Generator) -> list[bytes]:
    """Random bytes, truncated, oversized, the wrong type, the wrong version, non-finite numbers, a nesting bomb."""
    import msgspec

    from tests.test_messages import examples

    by_type = {type(x).TYPE: x for x in examples()}
    valid = m.encode(by_type.get(spec.message, by_type["WholeBodyCommand"]))
    magic, type_name, version, body = msgspec.msgpack.decode(valid)
    other = m.encode(by_type["EStop" if spec.message != "EStop" else "WholeBodyCommand"])
    nil_body = msgspec.msgpack.encode([magic, type_name, version, None])
    bomb = nil_body[:-1] + b"\x91" * 3000 + b"\xc0"  # the body nested in 3000 one-element arrays
    out = [
        b"",
        rng.bytes(7),
        rng.bytes(300),
        valid[: len(valid) // 2],
        valid[:-1],
        b"\x00" * (m.MAX_PAYLOAD_BYTES + 1),
        other,
        msgspec.msgpack.encode([magic, type_name, version + 7, body]),
        msgspec.msgpack.encode(["XX", type_name, version, body]),
        bomb,
    ]
    poisoned = msgspec.msgpack.encode([magic, type_name, version, _poisoned(body)])
    if poisoned != valid:
        out.append(poisoned)
    return out


def _bad_total(node: Node, service: str) -> int:
    stats = node.request(keys.STATS.key(node.robot_id, service=service), None, m.ServiceStats, timeout_s=10.0)
    return sum(stats.bad_messages.values())


def test_a_malformed_storm_on_every_key_moves_nothing_and_each_service_counts_what_it_read(spread):
    """Robot and station on their own namespace hosts; from the router host, an outside client without
    credentials storms every key in the table (queryables asked, the rest put):
    random bytes, truncated, oversized, wrong type and version, non-finite numbers, nesting bombs. The robot,
    in TELEOP under a station that holds still, stays put and keeps streaming state; the station keeps
    commanding; each counts every bad payload on what it reads, and neither logs a handler failure."""
    import zenoh

    system = spread(script="hold")
    system.start_router()
    robot = system.start_robot()
    station = system.start_station()
    node = system.monitor()
    rng = np.random.default_rng(7)
    try:
        home = np.asarray(POSES["home"])
        worst = {"arm_rad": 0.0, "watching": False}

        def watch(rec) -> None:  # type: ignore[no-untyped-def]
            if worst["watching"]:
                worst["arm_rad"] = max(worst["arm_rad"], float(np.abs(rec.msg.arm_q_rad - home).max()))

        sub = node.latest(keys.ROBOT_STATE, m.RobotState, on_message=watch)
        cmd = node.latest(keys.COMMAND, m.WholeBodyCommand)
        wait_for(lambda: sub.get() is not None and _state(sub).mode == "TELEOP", 90, "the station engages TELEOP")
        wait_for(lambda: np.abs(_state(sub).arm_q_rad - home).max() < 0.02, 60, "the arms hold 'home'")
        before = _state(sub)
        worst["watching"] = True
        bad0 = {svc: _bad_total(node, svc) for svc in ("robot", "station")}
        sent = {"robot": 0, "station": 0}
        reads = {s.name: svc for svc, specs in (("robot", ROBOT_READS), ("station", STATION_READS)) for s in specs}
        n_states, n_cmds = before.header.seq, cmd.get().msg.header.seq
        for spec in keys.ALL:
            if spec.qos in ("raw", "liveliness"):
                continue
            params = {"camera": "head", "stream": "color", "service": "robot"}
            key = spec.key(system.robot_id, **{k: v for k, v in params.items() if "{" + k + "}" in spec.template})
            payloads = _bad_payloads(spec, rng)
            cheap = [p for p in payloads if len(p) < 65536]
            for payload in payloads + cheap * 9:  # each kind once, the small ones nine times more
                if spec.qos == "query":
                    list(node.session.get(key, payload=payload, timeout=5.0))
                else:
                    node.session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
                if spec.name in reads:
                    sent[reads[spec.name]] += 1
        for svc in ("robot", "station"):
            wait_for(
                lambda svc=svc: _bad_total(node, svc) - bad0[svc] >= sent[svc],
                30,
                f"the {svc} counting the {sent[svc]} bad payloads on what it reads",
            )
        after = _state(sub)
        assert after.mode != "ESTOP", "a bad payload latched the e-stop"
        assert after.header.seq > n_states + 10, "the robot stopped streaming its state"
        assert cmd.get().msg.header.seq > n_cmds + 10, "the station stopped commanding"
        moved = np.hypot(after.base_pose.x_m - before.base_pose.x_m, after.base_pose.y_m - before.base_pose.y_m)
        assert moved < 0.005, _describe(sub, system.procs)
        # The base is the detector: the storm's payloads are built from a command that drives at 0.3 m/s. The arms
        # sit about 19 mrad below 'home' under gravity. On a busy host the storm's traffic can delay the station's
        # commands past the watchdog's deadline; each hold keeps the measured (sagged) pose, and sags once more,
        # until the resume ramp brings the arms back. A loaded run saw 3 holds and more than 20 mrad of that.
        print(f"storm: arms at most {worst['arm_rad']:.4f} rad from 'home'; {after.watchdog_events} watchdog events")
        assert worst["arm_rad"] < 0.1, _describe(sub, system.procs)
        wait_for(lambda: _state(sub).mode == "TELEOP", 60, "TELEOP after the storm")
        for p in (robot, station):
            assert "handler for" not in p.output(), p.output()[-3000:]
        print(f"storm: {sent} bad payloads on what robot and station read; all counted")
    finally:
        node.close()


def test_headless_demo_runs_and_prints_a_summary(tmp_path):
    out = subprocess.run(
        ["tripilot", "demo", "--headless", "--duration", "12", "--no-cameras", "--log-dir", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=180,
        env=dict(os.environ, MUJOCO_GL="egl"),
    )
    assert out.returncode == 0, out.stderr[-3000:]
    text = out.stdout
    for needle in ("commands received by the robot", "distance driven", "watchdog events", "overruns"):
        assert needle in text
    received = int(text.split("commands received by the robot:")[1].split()[0])
    assert received > 500


NETNS_OK = shutil.which("ip") is not None and os.geteuid() == 0


def _sh(*cmd: str) -> None:
    subprocess.run(cmd, check=True, capture_output=True)


@contextmanager
def _namespaces(procs: list[Proc]) -> Iterator[dict[str, tuple[str, str]] | None]:
    """Two network namespaces (robot host, station host), each linked to the router host by its own veth; None
    where this machine cannot make them (not root, no iproute2).

    The services started in them are stopped before the namespaces are deleted: a process whose veth vanished
    cannot close its links, and Zenoh's session close then waits out its 10 s timeout."""
    if not NETNS_OK:
        yield None
        return
    tag = uuid.uuid4().hex[:5]
    hosts = {"robot": (f"tpr{tag}", "10.231.1"), "station": (f"tps{tag}", "10.231.2")}
    made: list[str] = []
    try:
        try:
            for role, (ns, net) in hosts.items():
                _sh("ip", "netns", "add", ns)
                made.append(ns)
                outer, inner = f"v{role[0]}{tag}o", f"v{role[0]}{tag}i"
                _sh("ip", "link", "add", outer, "type", "veth", "peer", "name", inner)
                _sh("ip", "link", "set", inner, "netns", ns)
                _sh("ip", "addr", "add", f"{net}.1/24", "dev", outer)
                _sh("ip", "link", "set", outer, "up")
                _sh("ip", "netns", "exec", ns, "ip", "addr", "add", f"{net}.2/24", "dev", inner)
                _sh("ip", "netns", "exec", ns, "ip", "link", "set", inner, "up")
                _sh("ip", "netns", "exec", ns, "ip", "link", "set", "lo", "up")
        except subprocess.CalledProcessError as exc:
            print(f"cannot create network namespaces here: {exc.stderr.decode().strip()}")
            made_ok = None
        else:
            made_ok = hosts
        yield made_ok
    finally:
        for p in reversed(procs):
            p.stop()
        for ns in made:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
        for role in hosts:
            subprocess.run(["ip", "link", "del", f"v{role[0]}{tag}o"], capture_output=True)


@pytest.fixture
def two_hosts(procs):
    """The two namespace hosts, or a skip where this machine cannot make them."""
    with _namespaces(procs) as hosts:
        if hosts is None:
            pytest.skip("needs root and iproute2 to create network namespaces")
        yield hosts


@pytest.fixture
def spread(procs):
    """Makes a System with the robot (and recorder) on one namespace host and the station (and ui) on another,
    each reaching the router host over its own veth; on loopback where this machine cannot make namespaces."""
    with _namespaces(procs) as hosts:
        yield lambda **kw: System(procs, f"h{uuid.uuid4().hex[:8]}", hosts=hosts, **kw)


@pytest.mark.netns
def test_two_hosts_talk_only_through_the_router(procs, two_hosts):
    robot_ns, robot_net = two_hosts["robot"]
    station_ns, station_net = two_hosts["station"]
    port = free_port()
    rid = f"n{uuid.uuid4().hex[:6]}"
    # The router host listens on its two link addresses only.
    router = Proc(
        "router",
        [
            "router",
            "--robot-id",
            rid,
            "--listen",
            f"tcp/{robot_net}.1:{port}",
            "--listen",
            f"tcp/{station_net}.1:{port}",
        ],
    )
    procs.append(router)
    procs.append(
        Proc(
            "robot",
            [
                "robot",
                "--robot-id",
                rid,
                "--connect",
                f"tcp/{robot_net}.1:{port}",
                "--scene",
                "empty",
                "--set",
                "mujoco.cameras_enabled=false",
            ],
            netns=robot_ns,
        )
    )
    procs.append(
        Proc(
            "station",
            [
                "station",
                "--robot-id",
                rid,
                "--connect",
                f"tcp/{station_net}.1:{port}",
                "--set",
                "operator.script=cruise",
            ],
            netns=station_ns,
        )
    )
    # The station host cannot reach the robot host directly: only the router's endpoint.
    probe = (
        f"import socket,sys\ntry: socket.create_connection(('{robot_net}.2', 9), timeout=1)\n"
        "except OSError: sys.exit(1)"
    )
    direct = subprocess.run(["ip", "netns", "exec", station_ns, "python3", "-c", probe], capture_output=True)
    assert direct.returncode != 0, "the two hosts must not have a direct route"
    from tripilot.shared.transport import ZenohConfig

    node = Node("test", rid, ZenohConfig(connect=(f"tcp/{robot_net}.1:{port}",), connect_timeout_s=20))
    try:
        sub = node.latest(keys.ROBOT_STATE, m.RobotState)
        wait_for(lambda: sub.get() is not None, 60, "robot state across namespaces")
        wait_for(lambda: _state(sub).mode == "TELEOP", 60, "station engages across namespaces")
        x0 = _state(sub).base_pose.x_m
        wait_for(lambda: _state(sub).base_pose.x_m > x0 + 0.3, 30, "commands from the station host drive the base")
    finally:
        node.close()


@dataclass
class LinkedHosts:
    """Router host (this namespace), robot host on its own veth, station host behind an ImpairedLink on its veth."""

    rid: str
    link: Any
    router: Proc
    robot: Proc
    station: Proc
    node: Node


def _linked_hosts(
    procs: list[Proc],
    two_hosts: dict,
    tag: str,
    delay_ms: float = 0.0,
    *,
    jitter_ms: float = 0.0,
    udp: bool = False,
    scene: str = "empty",
    station_args: tuple[str, ...] = ("--set", "operator.script=cruise"),
) -> LinkedHosts:
    """With ``udp``, the station host's link is UDP (an ImpairedDatagramLink, whose ``set(loss=)`` really drops
    datagrams), else TCP."""
    from tripilot.shared.impair import ImpairedDatagramLink, ImpairedLink
    from tripilot.shared.transport import ZenohConfig

    robot_ns, robot_net = two_hosts["robot"]
    station_ns, station_net = two_hosts["station"]
    port = free_port()
    rid = f"{tag}{uuid.uuid4().hex[:6]}"
    listen = ["--listen", f"tcp/{robot_net}.1:{port}", "--listen", f"tcp/127.0.0.1:{port}"]
    impair = dict(listen_host=f"{station_net}.1", delay_ms=delay_ms, jitter_ms=jitter_ms, seed=0)
    if udp:
        listen += ["--listen", f"udp/127.0.0.1:{port}"]
        link: Any = ImpairedDatagramLink(port, **impair).start()
    else:
        link = ImpairedLink(port, **impair).start()
    router = Proc("router", ["router", "--robot-id", rid, *listen])
    procs.append(router)
    robot_cmd = ["robot", "--robot-id", rid, "--connect", f"tcp/{robot_net}.1:{port}", "--scene", scene]
    robot = Proc("robot", [*robot_cmd, "--set", "mujoco.cameras_enabled=false"], netns=robot_ns)
    station = Proc(
        "station", ["station", "--robot-id", rid, "--connect", link.endpoint, *station_args], netns=station_ns
    )
    procs += [robot, station]
    node = Node("test", rid, ZenohConfig(connect=(f"tcp/127.0.0.1:{port}",), connect_timeout_s=20))
    return LinkedHosts(rid, link, router, robot, station, node)


@pytest.mark.netns
def test_at_50_ms_rtt_between_hosts_teleop_and_cues_work_and_the_command_path_adds_only_the_link(procs, two_hosts):
    """The station host reaches the router host through a proxy adding 25 ms each way (shared memory is off, so
    every byte crosses it); the robot host is on its own link. The station engages and drives the base, every
    cue input is fresh at the station, and the robot applies commands 25 ms after the station stamped them
    plus only what the services themselves add (one host's CLOCK_MONOTONIC spans the namespaces)."""
    hosts = _linked_hosts(procs, two_hosts, "d", delay_ms=25.0)
    node, link, rid = hosts.node, hosts.link, hosts.rid
    try:
        sub = node.latest(keys.ROBOT_STATE, m.RobotState)
        status = node.latest(keys.CUE_STATUS, m.CueStatus)
        pedal = node.latest(keys.PEDAL_CUE, m.PedalCue)
        arm = node.latest(keys.ARM_CUE, m.ArmCue)
        wait_for(lambda: sub.get() is not None and _state(sub).mode == "TELEOP", 90, "the station engages at 50 ms")
        x0 = _state(sub).base_pose.x_m
        wait_for(lambda: _state(sub).base_pose.x_m > x0 + 0.3, 60, "the base drives at 50 ms RTT")
        wait_for(lambda: status.get() is not None and not status.get().msg.stale.any(), 30, "every cue input fresh")
        wait_for(lambda: all(c.get() and not c.get().msg.stale for c in (pedal, arm)), 30, "pedal and arm cues")
        assert link.stats().bytes_up > 0 and link.stats().bytes_down > 0
        stats = node.request(keys.STATS.key(rid, service="robot"), None, m.ServiceStats, timeout_s=10.0)
        p50, p99, _mx, n = stats.latencies_ms["command_apply_ms"]
        print(f"50 ms RTT: command stamp -> applied p50 {p50:.1f} ms, p99 {p99:.1f} ms over {n} (link adds 25 ms)")
        assert n > 100 and 25.0 <= p50 <= 25.0 + 10.0, f"p50 {p50:.1f} ms against the link's 25 ms"
    finally:
        node.close()
        link.close()


def _family(pids: Iterable[int]) -> Iterator[tuple[Path, list[str]]]:
    """Each process among ``pids`` or their children (the CLI may run a service in a child): its /proc folder
    and the fields of its stat after the command name."""
    wanted = set(pids)
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        if int(d.name) in wanted or int(stat[1]) in wanted:
            yield d, stat


def _rss_mb(pid: int) -> float:
    """Resident memory of a process and its children, in MB."""
    total = 0.0
    for d, _stat in _family([pid]):
        try:
            rss = [ln for ln in (d / "status").read_text().splitlines() if ln.startswith("VmRSS:")]
        except OSError:
            continue
        total += int(rss[0].split()[1]) / 1024 if rss else 0.0
    return total


@pytest.mark.netns
def test_a_minute_of_link_flaps_crashes_nothing_leaks_nothing_logs_each_transition_and_control_resumes(
    procs, two_hosts
):
    """The station host's link to the router host goes down for 1 s every 4 s, for a minute. Every service keeps
    running, none grows its memory without bound, the station logs each loss and return of the router (one line
    each), and afterwards the station engages again and drives the base."""
    hosts = _linked_hosts(procs, two_hosts, "f")
    node, link, station = hosts.node, hosts.link, hosts.station
    services = (hosts.router, hosts.robot, hosts.station)
    try:
        sub = node.latest(keys.ROBOT_STATE, m.RobotState)
        wait_for(lambda: sub.get() is not None and _state(sub).mode == "TELEOP", 90, "the station engages")
        rss: list[list[float]] = []
        t_end = time.monotonic() + 60.0
        flaps = 0
        while time.monotonic() < t_end:
            link.flap(1.0)
            flaps += 1
            time.sleep(4.0)
            rss.append([_rss_mb(p.p.pid) for p in services])
            assert all(p.alive() for p in services), "\n".join(p.output()[-2000:] for p in services)
        growth = [rss[-1][k] - rss[1][k] for k in range(len(services))]  # from after the first flaps settled
        print(f"{flaps} flaps; RSS MB first {[round(v) for v in rss[1]]}, last {[round(v) for v in rss[-1]]}")
        assert max(growth) < 40.0, f"memory grew by {growth} MB over a minute of flaps"
        wait_for(lambda: _state(sub).mode == "TELEOP", 90, "TELEOP after the flaps")
        x0 = _state(sub).base_pose.x_m
        wait_for(lambda: _state(sub).base_pose.x_m > x0 + 0.2, 60, "the base drives after the flaps")
        out = station.output()
        lost, back = out.count("lost the router"), out.count("router back after")
        print(f"station logged {lost} router losses and {back} returns")
        assert lost >= flaps // 2 and abs(lost - back) <= 1, f"{flaps} flaps: {lost} losses and {back} returns logged"
        assert link.stats().cut >= flaps // 2
    finally:
        node.close()
        link.close()


@pytest.mark.netns
def test_a_2_s_stall_between_hosts_holds_the_robot_zeroes_the_cues_replays_nothing_and_control_resumes(
    procs, two_hosts
):
    """The station host's link stalls for 2 s (every byte held, then released in order, as a blocked TCP path
    does). The robot's watchdog holds within its deadline; the station's cues rendered meanwhile are stale and
    zero; the buffered commands are refused when they arrive; control then resumes on fresh commands."""
    hosts = _linked_hosts(procs, two_hosts, "s")
    node, link = hosts.node, hosts.link
    states: list[m.RobotState] = []
    cues: list[tuple[int, bool, float]] = []  # station stamp, stale, largest filtered follower effort it reflects

    def on_cue(rec) -> None:  # type: ignore[no-untyped-def]
        c = rec.msg
        reflected = np.inf if c.tau_filtered_nm is None else float(np.abs(c.tau_filtered_nm).max())
        cues.append((c.header.t_mono_ns, c.stale, reflected))

    node.latest(keys.ROBOT_STATE, m.RobotState, on_message=lambda rec: states.append(rec.msg))
    node.latest(keys.ARM_CUE, m.ArmCue, on_message=on_cue)
    try:
        wait_for(lambda: states and states[-1].mode == "TELEOP", 90, "the station engages")
        wait_for(lambda: states[-1].base_twist_applied.vx_mps > 0.1, 60, "the base cruising")
        stale0 = node.request(keys.STATS.key(hosts.rid, service="robot"), None, m.ServiceStats).counters
        t_stall = time.monotonic_ns()
        link.stall(2.0)
        wait_for(lambda: not link.stalled, 10, "the stall to end")
        t_back = time.monotonic_ns()
        wait_for(
            lambda: states[-1].mode == "TELEOP" and states[-1].base_twist_applied.vx_mps > 0.1, 60, "control resumes"
        )
        during = [x for x in states if t_stall < x.header.t_mono_ns < t_back]
        held = [x for x in during if x.watchdog_tripped and x.base_twist_applied.vx_mps == 0.0]
        assert held, "the robot never held during the stall"
        hold_ms = (held[0].header.t_mono_ns - t_stall) * 1e-6
        print(f"2 s stall: held {hold_ms:.0f} ms after it began (deadline 100 ms)")
        assert hold_ms <= 100.0 + 150.0, f"the robot held {hold_ms:.0f} ms into the stall"  # slack: a loaded host
        assert all(x.base_twist_applied.vx_mps == 0.0 for x in during if x.header.t_mono_ns > held[0].header.t_mono_ns)
        late = [c for c in cues if t_stall + 300_000_000 < c[0] < t_back]  # the station's 50 ms effort budget, and more
        # Gravity compensation only: no follower effort is reflected from stale data.
        assert late and all(stale and tau == 0.0 for _, stale, tau in late), late[:5]
        stats = node.request(keys.STATS.key(hosts.rid, service="robot"), None, m.ServiceStats)
        assert stats.counters["commands_stale"] > stale0["commands_stale"], "no buffered command was refused"
        assert stats.latencies_ms["command_apply_ms"][2] <= 100.0 + 25.0, "a command older than the deadline applied"
    finally:
        node.close()
        link.close()


def _cpu_jiffies(pids: list[int]) -> tuple[int, int]:
    """(busy jiffies of the whole host, jiffies of ``pids`` and their children), from /proc."""
    fields = [int(v) for v in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    host = sum(fields) - fields[3] - fields[4]  # all but idle and iowait
    return host, sum(int(stat[11]) + int(stat[12]) for _d, stat in _family(pids))


@contextmanager
def _link_priority() -> Iterator[None]:
    """This process (the impairment proxy's threads, and the hand that reads and writes through Zenoh) at the
    services' priority for the duration. The proxy stands in for a network, whose delay does not grow when the
    hosts are busy: at normal priority beside two busy loops it added its own stalls of over 100 ms, so the
    robot's watchdog held and restarted the push. Threads are back at their nice value afterwards."""
    from tripilot.shared.loop import raise_process_priority

    before = os.getpriority(os.PRIO_PROCESS, 0)
    raise_process_priority(-10, "test (impaired link)")
    try:
        yield
    finally:
        raise_process_priority(before, "test")


@pytest.mark.netns
@pytest.mark.parametrize("passivity", [True, False], ids=["passivity", "negative-control"])
def test_at_150_ms_rtt_with_jitter_and_loss_between_hosts_force_reflection_into_a_wall_stays_stable(
    procs, two_hosts, passivity
):
    """The robot host presses its right arm into the stiff wall of scene reflection_wall; the station host
    reaches the router over a Zenoh UDP link through a proxy adding 75 +- 15 ms each way and, from TELEOP on,
    dropping 3 % of the datagrams each way; this test is the operator's hand on the simulated leader (ramp into
    the wall, hold 5 s, let go). With the passivity controller and delay scheduling, the leader settles against
    the wall, the observed energy balance stays above zero and nothing rings after release. The negative control
    (both off) must fail the first criterion, or the scenario is not hard enough."""
    from tripilot.services.reflection_delay import STATION_OFF, WallRunConfig, push_through_services

    cfg = WallRunConfig(delay_ms=75.0, jitter_ms=15.0, loss=0.03)
    args = ("--set", "operator_source=dashboard", *(() if passivity else STATION_OFF))
    with _link_priority():
        hosts = _linked_hosts(
            procs, two_hosts, "w", 75.0, jitter_ms=15.0, udp=True, scene="reflection_wall", station_args=args
        )
        pids = [os.getpid(), hosts.router.p.pid, hosts.robot.p.pid, hosts.station.p.pid]
        cpu0 = _cpu_jiffies(pids)
        t0 = time.monotonic()
        try:
            try:
                # The loss starts once the robot is in TELEOP: Zenoh does not resend a declaration lost on udp/.
                run = push_through_services(hosts.node, cfg, on_engaged=lambda: hosts.link.set(loss=cfg.loss))
            except (TimeoutError, RuntimeError) as exc:
                raise AssertionError(f"{exc}\n{hosts.station.output()[-3000:]}") from None
            link = hosts.link.stats()
            cpu1, span_s = _cpu_jiffies(pids), time.monotonic() - t0
            hosts.link.set(loss=0.0)  # the push is over; a query lost on udp/ is not resent
            stats = hosts.node.request(keys.STATS.key(hosts.rid, service="station"), None, m.ServiceStats, timeout_s=10)
        finally:
            hosts.node.close()
            hosts.link.close()
    haptics = next(lp for lp in stats.loops if lp.name == "station.haptics")
    tick = os.sysconf("SC_CLK_TCK")
    other = ((cpu1[0] - cpu0[0]) - (cpu1[1] - cpu0[1])) / tick / span_s  # cores busy with work not ours
    f = {**run.figures, "haptics_hz": haptics.achieved_hz, "other_work_cores": round(other, 2)}
    print(f"150 ms RTT, 3 % loss, passivity {'on' if passivity else 'off'}: {f}; link {link}")
    assert link.lost_up > 0 and link.lost_down > 0 and link.up > 1000, link  # the loss was real, and traffic crossed
    assert run.t_contact_s is not None, "the follower never reached the wall"
    # What the criteria judge is the link, so the hosts must keep real time, as a robot's and an operator's
    # computers do: here they share 2 cores with this test, so other work on the machine (two busy loops take about
    # 1 core of it) starves the leader loop and its simulated arm, and the criteria failed with the controller on
    # (13-89 mrad) even with no watchdog hold. A hold in the judged span (a command over 100 ms late by its
    # sender's clock, against the link's 30 ms of jitter) restarts the followers' ramp mid-push.
    if passivity and (other > 0.6 or f["holds_judged"] > 0):  # quiet: -0.1 to 0.25 cores; two busy loops: 1.3
        pytest.skip(f"hosts too busy to judge the link (other work on the machine, or watchdog holds): {f}")
    if passivity:
        assert f["held_p2p_rad"] < 0.005, f  # from 3 s after contact until the hand lets go
        assert f["w_min_j"] > -0.05, f  # the network never pushed meaningful energy into the hand
        assert f["after_release_ring_rad"] < 0.005, f
    else:
        assert f["held_p2p_rad"] > 0.05, f  # the same push, without the controller, bounces off the wall


@pytest.mark.skipif(
    (os.cpu_count() or 1) <= 2,
    reason="needs more than 2 cores: with their simulated firmware in-process the robot takes about 95 % of a core "
    "and the station 110 %, so with the router and this test's monitor 2 cores are oversubscribed; commands then "
    "arrive over 100 ms old, every one a safe watchdog hold, and each hold pauses the scripted operator",
)
def test_both_services_run_end_to_end_on_the_simulated_buses(system):
    """`--hardware sim-can`: the real drivers on python-can's virtual bus and a pty, against simulated firmware."""
    system.start_router()
    system.start("robot", "--hardware", "sim-can")
    system.start("station", "--hardware", "sim-can", "--set", "operator.script=cruise")
    node = system.monitor()
    try:
        sub = node.latest(keys.ROBOT_STATE, m.RobotState)
        scans = node.latest(keys.LIDAR_SCAN, m.LidarScan)
        try:
            wait_for(lambda: sub.get() is not None, 120, "the first robot state over simulated buses")
            assert _state(sub).backend == "sim-can"
            wait_for(lambda: _state(sub).mode == "TELEOP", 120, "TELEOP over simulated buses")
        except AssertionError as exc:
            raise AssertionError(f"{exc}\n{_describe(sub, system.procs)}") from None
        x0 = _state(sub).base_pose.x_m
        # Generous deadlines: on a loaded host the drivers' bus threads and the watchdog's holds slow the
        # cruise down; the test is that it drives and reaches the pose, and it says where it was if not.
        try:
            wait_for(lambda: _state(sub).base_pose.x_m > x0 + 0.2, 120, "the simulated Ranger to drive 0.2 m")
            ready = np.asarray(POSES["ready"])
            wait_for(
                lambda: np.max(np.abs(_state(sub).arm_q_rad - ready)) < 0.1,
                120,
                "the simulated followers to reach 'ready'",
            )
        except AssertionError as exc:
            raise AssertionError(f"{exc}\n{_describe(sub, system.procs)}") from None
        wait_for(lambda: scans.get() is not None and len(scans.get().msg.ranges_m) > 300, 10, "C1 scans")
    finally:
        node.close()


def test_a_router_restart_holds_the_robot_then_control_resumes(system):
    router = system.start_router()
    system.start_robot()
    system.start_station()
    node = system.monitor()
    try:
        sub = node.latest(keys.ROBOT_STATE, m.RobotState)
        wait_for(lambda: sub.get() is not None and _state(sub).mode == "TELEOP", 60, "TELEOP")
        wait_for(lambda: _state(sub).base_twist.vx_mps > 0.1, 30, "cruising, arms at 'ready'")
        events = _state(sub).watchdog_events
        router.kill()
        time.sleep(1.0)
        system.start_router()
        # Everyone reconnects on their own; the robot held meanwhile (no commands could arrive).
        wait_for(
            lambda: _state(sub).watchdog_events > events and _state(sub).mode == "TELEOP",
            60,
            "watchdog held the robot, and fresh commands resumed TELEOP",
        )
        assert _state(sub).command_age_ms < 100
    finally:
        node.close()
