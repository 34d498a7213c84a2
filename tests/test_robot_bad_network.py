"""The robot under a stalling link and a command flood: real Zenoh sessions, a real MuJoCo robot service.

The station (a command publisher) and the robot are separate Zenoh sessions; the station reaches the
router through :class:`tripilot.shared.impair.ImpairedLink`, a user-space TCP proxy that can hold every
byte for seconds and release them in order, as a stalled TCP path does (Zenoh shared memory is off, so
all traffic crosses it). Everything runs on one host, so a command's true age is ``now - t_mono_ns``.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
import threading
import time
import uuid
from dataclasses import dataclass, field

import numpy as np
import pytest

from tests.conftest import free_port, wait_for, zenoh_cfg
from tripilot.services.robot.service import RobotService, RobotServiceConfig, _mujoco_backend
from tripilot.shared import keys
from tripilot.shared import messages as m
from tripilot.shared.config import load
from tripilot.shared.impair import ImpairedLink
from tripilot.shared.loop import Every, RateLoop
from tripilot.shared.transport import Node, ZenohConfig, open_session

pytestmark = pytest.mark.slow

DEADLINE_MS = 100.0


@dataclass
class Robot:
    """A robot service with its control loop and watchdog thread, recording every applied command."""

    svc: RobotService
    stop: threading.Event
    threads: list[threading.Thread]
    applied: list[tuple[str, int, float, int]] = field(default_factory=list)  # source, seq, true age ms, t_ns

    def pose(self) -> np.ndarray:
        return self.svc.backend.read().arm_q_rad

    def mode(self) -> tuple[str, str]:
        return self.svc.modes.snapshot()


def start_robot(router_port: int, rid: str) -> Robot:
    cfg = load(RobotServiceConfig, overrides={"mujoco.cameras_enabled": False, "watchdog.deadline_ms": DEADLINE_MS})
    backend = _mujoco_backend(cfg)
    backend.connect()
    node = Node("robot", rid, zenoh_cfg(router_port))
    svc = RobotService(cfg, backend, node)
    svc.modes.enable()
    svc._hold("startup")
    stop = threading.Event()
    robot = Robot(svc, stop, [])
    apply = svc._apply

    def recording_apply(cmd: m.WholeBodyCommand, now_s: float) -> None:
        t = time.monotonic_ns()
        robot.applied.append((cmd.header.source, cmd.header.seq, (t - cmd.header.t_mono_ns) * 1e-6, t))
        apply(cmd, now_s)

    svc._apply = recording_apply  # type: ignore[method-assign]
    state_due = Every(cfg.rates.state_hz)

    def body(now: float) -> None:
        svc.control_tick(now)
        if state_due.due(now) or svc._publish_now:
            svc._publish_now = False
            svc.state_tick(now)

    loop = RateLoop("robot.control", cfg.rates.control_hz, warn_overruns=False)
    robot.threads = [
        threading.Thread(target=loop.run, args=(body, stop), daemon=True),
        threading.Thread(target=svc.watchdog_loop, args=(stop,), daemon=True),
    ]
    for t in robot.threads:
        t.start()
    return robot


def stop_robot(robot: Robot) -> None:
    robot.stop.set()
    for t in robot.threads:
        t.join(timeout=5.0)
    robot.svc.node.close()
    robot.svc.backend.close()


def command(header: m.Header, q: np.ndarray, spec, teleop: bool = True) -> m.WholeBodyCommand:
    return m.WholeBodyCommand(
        header=header,
        base_twist=m.Twist2D(),
        base_twist_pedal=m.Twist2D(),
        base_twist_intent=m.Twist2D(),
        arm_joint_names=spec.arm_joint_names,
        arm_q_rad=m.f64(q),
        arm_dq_radps=m.f64(np.zeros(len(q))),
        gripper_names=spec.gripper_names,
        gripper_m=m.f64(np.full(len(spec.gripper_names), 0.03)),
        teleop=teleop,
    )


class Station:
    """A 100 Hz command publisher on its own Zenoh session (the station's command path)."""

    def __init__(self, node: Node, robot: Robot) -> None:
        self.node = node
        self.robot = robot
        self.pub = node.publisher(keys.COMMAND)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        q = self.robot.pose()
        while not self.stop.wait(0.01):
            self.pub.put(command(self.pub.header(), q, self.robot.svc.spec))

    def engage(self) -> None:
        def granted() -> bool:
            req = m.ModeRequest(header=self.node.header_stamper(m.ModeRequest)(), mode="TELEOP", reason="test")
            return self.node.request(keys.MODE.key(self.node.robot_id), req, m.ModeReply, timeout_s=5.0).ok

        wait_for(granted, 30.0, "TELEOP granted against fresh commands", interval=0.2)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(timeout=2.0)
        self.node.close()


@pytest.fixture
def router_port():
    port = free_port()
    session = open_session(ZenohConfig(mode="peer", connect=(), listen=(f"tcp/127.0.0.1:{port}",)), mode="router")
    yield port
    session.close()


def test_after_a_2_s_stall_no_buffered_command_is_applied_and_the_watchdog_holds(router_port):
    rid = f"s{uuid.uuid4().hex[:8]}"
    robot = start_robot(router_port, rid)
    with ImpairedLink(router_port) as link:
        station = Station(Node("station", rid, zenoh_cfg(link.port)), robot)
        try:
            station.engage()
            wait_for(lambda: len(robot.applied) > 50, 30.0, "commands applied through the link")
            link.stall(2.0)
            wait_for(lambda: robot.mode() == ("HOLD", "watchdog"), 5.0, "the watchdog holding during the stall")
            n_before = len(robot.applied)
            wait_for(lambda: not link.stalled, 5.0, "the stall to end")
            # The ~200 commands sent during the stall now arrive in one burst; then fresh ones follow.
            wait_for(lambda: robot.mode()[0] == "TELEOP", 20.0, "TELEOP resumed on fresh commands")
            wait_for(lambda: len(robot.applied) > n_before + 30, 20.0, "fresh commands applied again")
        finally:
            station.close()
    stop_robot(robot)
    after = robot.applied[n_before:]
    worst = max(age for _, _, age, _ in after)
    # A few ms of slack over the deadline for the robot's own lock wait between the age check and the apply.
    assert worst <= DEADLINE_MS + 25.0, f"a command {worst:.0f} ms old was applied after the stall"
    # Non-vacuity: some of the buffered commands did reach the robot and were refused. About 200 do on a quiet
    # host; on a starved one Zenoh's drop congestion control (the control QoS) sheds most of the burst, so any.
    assert robot.svc.commands_stale >= 1, "no buffered command reached the robot after the stall"
    assert robot.svc.watchdog_events >= 1


FLOOD = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    from tripilot.shared import keys
    from tripilot.shared import messages as m
    from tripilot.shared.transport import Node, ZenohConfig
    from tests.test_robot_bad_network import command
    from tripilot.services.robot.mujoco_backend import MujocoBackend

    port, rid, seconds = int(sys.argv[1]), sys.argv[2], float(sys.argv[3])
    node = Node("flood", rid, ZenohConfig(connect=(f"tcp/127.0.0.1:{port}",)))
    state = node.latest(keys.ROBOT_STATE, m.RobotState)
    while state.get() is None:
        time.sleep(0.05)
    s = state.get().msg
    spec = type("Spec", (), {"arm_joint_names": s.arm_joint_names, "gripper_names": s.gripper_names})
    pub = node.publisher(keys.COMMAND)
    q = np.asarray(s.arm_q_rad)
    time.sleep(0.5)
    t0 = time.monotonic_ns()
    print("start", t0, flush=True)
    n = 0
    while time.monotonic_ns() - t0 < seconds * 1e9:
        pub.put(command(pub.header(), q, spec))
        n += 1
    print("end", time.monotonic_ns(), n, flush=True)
    node.close()
    """
)


def test_a_command_flood_drains_to_the_newest_and_leaves_nothing_stale_behind(router_port):
    """An outside client floods for 1 s through a link that stalls for its last 0.4 s and 0.6 s beyond.

    The stall queues the flood's tail, as a saturated path does; it all arrives after the client stopped.
    """
    rid = f"f{uuid.uuid4().hex[:8]}"
    robot = start_robot(router_port, rid)
    station = Station(Node("station", rid, zenoh_cfg(router_port)), robot)
    monitor = Node("monitor", rid, zenoh_cfg(router_port))
    states: list[int] = []
    monitor.latest(keys.ROBOT_STATE, m.RobotState, on_message=lambda rec: states.append(rec.t_recv_ns))
    link = ImpairedLink(router_port).start()
    try:
        station.engage()
        wait_for(lambda: len(robot.applied) > 20, 30.0, "station commands applied")
        flooder = subprocess.Popen(
            [sys.executable, "-c", FLOOD, str(link.port), rid, "1.0"], stdout=subprocess.PIPE, text=True
        )
        assert flooder.stdout is not None
        t_start = int(flooder.stdout.readline().split()[1])
        time.sleep(max(0.0, 0.6 - (time.monotonic_ns() - t_start) * 1e-9))
        link.stall(1.0)
        out, _ = flooder.communicate(timeout=120)
        _, t_end_s, sent_s = out.split()
        t_end, sent = int(t_end_s), int(sent_s)
        wait_for(lambda: not link.stalled, 5.0, "the stall to end")
        wait_for(lambda: time.monotonic_ns() - t_end > 2.0e9, 5.0, "2 s after the flood")
    finally:
        link.close()
        station.close()
        monitor.close()
    stop_robot(robot)
    flood = [(age, t) for src, _, age, t in robot.applied if src.startswith("flood@")]
    assert sent > 300, f"the flood only sent {sent} commands"
    assert flood, "the flood's commands are valid and were applied while fresh"
    late = [(age, (t - t_end) * 1e-6) for age, t in flood if age > DEADLINE_MS + 25.0]
    assert not late, f"stale flood commands applied (age ms, ms after the flood): {late[:5]}"
    per_tick = len(flood) / ((t_end - t_start) * 1e-9 * robot.svc.cfg.rates.control_hz)
    assert per_tick <= 1.2, f"the flood cost {per_tick:.2f} applies per control period: no drain to the newest"
    during = [t for t in states if t_start <= t <= t_end]
    gaps = np.diff(during) * 1e-6 if len(during) > 1 else np.array([1e9])
    assert len(during) >= 10, f"only {len(during)} robot states during the 1 s flood"
    print(
        f"flood: {sent} sent, {len(flood)} applied, {robot.svc.commands_stale} stale dropped, "
        f"{robot.svc.commands_coalesced} coalesced; states during it {len(during)}, longest gap {gaps.max():.0f} ms"
    )
