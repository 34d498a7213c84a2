"""The command watchdog and command handling, driven by hand on a real MuJoCo backend."""

from __future__ import annotations

import time
import uuid

import numpy as np
import pytest

from tests.conftest import free_port
from tripilot.services.robot.service import RobotService, RobotServiceConfig, _mujoco_backend
from tripilot.shared import messages as m
from tripilot.shared.config import load
from tripilot.shared.transport import Node, Received, ZenohConfig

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
    """As if the newest fresh command was sent at t0 (the robot's clock)."""
    s._mode_t_s = t0
    s._last_cmd_t_ns = int(t0 * 1e9)


def test_a_silent_station_trips_the_watchdog_just_past_the_deadline(svc):
    t0 = 1000.0
    _teleop_since(svc, t0)
    t = t0
    while t < t0 + DEADLINE_S - 0.002:
        t += 0.002
        wait = svc.watchdog_check(t)
        assert svc.modes.snapshot()[0] == "TELEOP", f"tripped early at {1e3 * (t - t0):.0f} ms"
        assert wait == pytest.approx(max(t0 + DEADLINE_S - t, 1e-4), abs=1e-6), "it sleeps until the deadline"
    svc.watchdog_check(t0 + DEADLINE_S + 0.0005)
    assert svc.modes.snapshot() == ("HOLD", "watchdog")
    assert svc.watchdog_events == 1 and svc.watchdog_trip_age_ms == pytest.approx(100.5)


def test_our_own_stall_gets_one_explicit_grace_for_the_queued_commands(svc):
    t0 = 1000.0
    _teleop_since(svc, t0)
    # This process was frozen: the watchdog thread planned to wake at the deadline but woke 150 ms later.
    # The station kept sending; its newest commands may still be queued behind our stall.
    wait = svc.watchdog_check(t0 + 0.250, late_s=0.150)
    assert svc.modes.snapshot()[0] == "TELEOP" and svc.own_stalls == 1
    assert wait == pytest.approx(svc.cfg.watchdog.stall_grace_ms * 1e-3), "the grace is stall_grace_ms, no more"
    # The subscriber runs: a fresh command arrived within the grace. The next check finds it.
    svc._last_cmd_t_ns = int((t0 + 0.240) * 1e9)
    svc.watchdog_check(t0 + 0.255)
    assert svc.modes.snapshot()[0] == "TELEOP" and svc.watchdog_events == 0


def test_the_grace_is_once_only_when_nothing_arrives(svc):
    t0 = 1000.0
    _teleop_since(svc, t0)
    svc.watchdog_check(t0 + 0.250, late_s=0.150)  # stalled: graced
    svc.watchdog_check(t0 + 0.256, late_s=0.001)  # on time after the grace, still nothing new
    assert svc.modes.snapshot() == ("HOLD", "watchdog")


def test_a_watchdog_that_is_always_late_still_trips(svc):
    t0 = 1000.0
    _teleop_since(svc, t0)
    t = t0 + DEADLINE_S
    for _ in range(2):  # every check looks like a stall: graced once, never twice in a row
        t += 0.070
        svc.watchdog_check(t, late_s=0.070)
    assert svc.modes.snapshot() == ("HOLD", "watchdog")


# --------------------------------------------------------------------------- commands, judged on the sender's clock


def _command(svc: RobotService, stamp: m.Stamper, q=None, teleop: bool = True) -> m.WholeBodyCommand:
    spec = svc.spec
    q = svc.backend.read().arm_q_rad if q is None else q
    return m.WholeBodyCommand(
        header=stamp(),
        base_twist=m.Twist2D(vx_mps=0.2),
        base_twist_pedal=m.Twist2D(vx_mps=0.2),
        base_twist_intent=m.Twist2D(),
        arm_joint_names=spec.arm_joint_names,
        arm_q_rad=m.f64(q),
        arm_dq_radps=m.f64(np.zeros(len(spec.arm_joint_names))),
        gripper_names=spec.gripper_names,
        gripper_m=m.f64(np.full(len(spec.gripper_names), 0.03)),
        teleop=teleop,
    )


def test_a_command_old_by_its_senders_clock_is_dropped_and_does_not_feed_the_watchdog(svc):
    stamp = m.Stamper("station@elsewhere:1")
    now = time.monotonic_ns()
    svc._on_command(Received(_command(svc, stamp), now, excess_ns=0))
    assert svc.commands_applied == 1
    fed = svc._last_cmd_t_ns
    # Buffered through a 2 s stall: it arrives now, but 2 s later than this sender's quickest delivery.
    late = Received(_command(svc, stamp), time.monotonic_ns(), excess_ns=2_000_000_000)
    svc._on_command(late)
    assert svc.commands_stale == 1 and svc.commands_applied == 1, "a stale command must not be applied"
    assert svc._last_cmd_t_ns == fed, "nor may it reset the watchdog"


def test_a_burst_from_one_sender_drains_to_its_newest_command(svc):
    stamp = m.Stamper("flooder@h:1")
    q0 = svc.backend.read().arm_q_rad
    t = time.monotonic_ns()
    for k in range(50):  # 50 commands within 1 ms
        q = q0.copy()
        q[0] += 1e-5 * k
        svc._on_command(Received(_command(svc, stamp, q), t + k * 20_000))
    assert svc.commands_applied == 1, "the first applies at once; the rest wait as one"
    assert svc.commands_coalesced == 48
    svc.control_tick(time.monotonic())
    assert svc.commands_applied == 2, "the next control tick applies the newest"
    assert svc._q_target[0] == pytest.approx(q0[0] + 49e-5, abs=1e-9)


def test_teleop_is_granted_only_against_a_fresh_accepted_command(svc):
    svc.modes.request("HOLD", "test")
    req = m.ModeRequest(header=m.Stamper("ui@h:1")(), mode="TELEOP")
    refused = svc._on_mode_request(req)
    assert not refused.ok and refused.mode == "HOLD" and "no command accepted" in refused.detail
    # A command that arrived, but old by its sender's clock, is not accepted either.
    stamp = m.Stamper("station@h:1")
    svc._on_command(Received(_command(svc, stamp), time.monotonic_ns(), excess_ns=500_000_000))
    assert not svc._on_mode_request(req).ok
    svc._on_command(Received(_command(svc, stamp), time.monotonic_ns()))
    granted = svc._on_mode_request(req)
    assert granted.ok and granted.mode == "TELEOP"
