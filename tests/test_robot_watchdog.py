"""The command watchdog, ticked by hand on a real MuJoCo backend: what trips it and what does not."""

from __future__ import annotations

import uuid

import pytest

from tests.conftest import free_port
from tripilot.services.robot.service import RobotService, RobotServiceConfig, _mujoco_backend
from tripilot.shared.config import load
from tripilot.shared.transport import Node, ZenohConfig

DEADLINE_S = 0.100


@pytest.fixture
def svc():
    cfg = load(RobotServiceConfig, overrides={"mujoco.cameras_enabled": False, "watchdog.deadline_ms": 100.0})
    backend = _mujoco_backend(cfg)
    backend.connect()
    zc = ZenohConfig(mode="peer", connect=(), listen=(f"tcp/127.0.0.1:{free_port()}",))
    node = Node("robot", f"w{uuid.uuid4().hex[:8]}", zc)
    s = RobotService(cfg, backend, node)
    s.modes.enable()
    assert s.modes.request("TELEOP", "test")
    yield s
    node.close()
    backend.close()


def _teleop_since(s: RobotService, t0: float) -> None:
    """As if the newest command arrived at t0 (the robot's clock)."""
    s._mode_t_s = t0
    s._last_cmd_t_ns = int(t0 * 1e9)


def test_a_silent_station_trips_the_watchdog_just_past_the_deadline(svc):
    t0 = 1000.0
    _teleop_since(svc, t0)
    t = t0
    while t < t0 + DEADLINE_S - 0.002:
        t += 0.002
        svc.control_tick(t)
        assert svc.modes.snapshot()[0] == "TELEOP", f"tripped early at {1e3 * (t - t0):.0f} ms"
    svc.control_tick(t0 + DEADLINE_S + 0.002)
    assert svc.modes.snapshot() == ("HOLD", "watchdog")
    assert svc.watchdog_events == 1


def test_our_own_stall_gets_one_tick_of_grace_for_the_queued_commands(svc):
    t0 = 1000.0
    _teleop_since(svc, t0)
    svc.control_tick(t0 + 0.002)
    # This process was frozen for 150 ms; the station kept sending, but its commands are still queued.
    svc.control_tick(t0 + 0.152)
    assert svc.modes.snapshot()[0] == "TELEOP" and svc.own_stalls == 1
    # The subscriber runs: a command arrived. The next tick finds it fresh.
    svc._last_cmd_t_ns = int((t0 + 0.153) * 1e9)
    svc.control_tick(t0 + 0.154)
    assert svc.modes.snapshot()[0] == "TELEOP" and svc.watchdog_events == 0


def test_the_grace_is_one_tick_only_when_nothing_arrives(svc):
    t0 = 1000.0
    _teleop_since(svc, t0)
    svc.control_tick(t0 + 0.002)
    svc.control_tick(t0 + 0.152)  # stalled: graced
    svc.control_tick(t0 + 0.154)  # on time, still nothing new
    assert svc.modes.snapshot() == ("HOLD", "watchdog")


def test_a_loop_that_is_always_late_still_trips(svc):
    t0 = 1000.0
    _teleop_since(svc, t0)
    t = t0
    for _ in range(3):  # a control loop running at ~14 Hz: every tick looks like a stall
        t += 0.070
        svc.control_tick(t)
    assert svc.modes.snapshot() == ("HOLD", "watchdog")
