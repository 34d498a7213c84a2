"""The feedback channels across the network, with the station and robot as separate processes."""

from __future__ import annotations

import uuid

import numpy as np
import pytest

from tests.conftest import Proc, free_port, wait_for, zenoh_cfg
from tripilot.services.approach import approach_args, service_args, watch_approach
from tripilot.shared import keys
from tripilot.shared import messages as m
from tripilot.shared.transport import Node

pytestmark = pytest.mark.slow

ROBOT_INPUTS = ("clearance", "follower_effort", "joint_state")  # what a dead robot stops


def _start(procs: list[Proc], scene: str, script: str, *station_extra: str) -> tuple[str, int]:
    rid = f"f{uuid.uuid4().hex[:8]}"
    port = free_port()
    for name, args in service_args(f"tcp/127.0.0.1:{port}", rid, scene, script, *station_extra):
        procs.append(Proc(name, args))
    return rid, port


def test_cues_flow_go_stale_with_the_robot_and_come_back(procs):
    # Driving at the corridor's end wall, so the pedal cue is on (its centre shifted) when the robot dies.
    rid, port = _start(procs, "corridor", "approach")
    node = Node("test", rid, zenoh_cfg(port))
    try:
        status = node.latest(keys.CUE_STATUS, m.CueStatus)
        arm = node.latest(keys.ARM_CUE, m.ArmCue)
        pedal = node.latest(keys.PEDAL_CUE, m.PedalCue)
        guide = node.latest(keys.GUIDANCE_CUE, m.GuidanceCue)
        wait_for(lambda: all(s.get() for s in (status, arm, pedal, guide)), 60, "all four cue streams")
        wait_for(lambda: not status.get().msg.stale.any(), 30, "every cue input fresh")
        assert set(status.get().msg.channels_enabled) == {"pedal", "force", "guidance"}
        # The arm cue published next says so too (the one held may predate the status that saw all fresh).
        wait_for(lambda: not arm.get().msg.stale, 30, "the arm cue fresh")
        wait_for(lambda: np.abs(pedal.get().msg.spring_centre_rad).max() > 0.05, 60, "pedal cue on at the wall")
        assert not pedal.get().msg.stale
        # Kill the robot: every input goes stale on the station's clock and the cues render zero.
        robot = next(p for p in procs if p.name == "robot")
        robot.kill()

        def robot_inputs(values: np.ndarray) -> np.ndarray:
            names = status.get().msg.inputs
            return np.array([v for n, v in zip(names, values, strict=True) if n in ROBOT_INPUTS])

        wait_for(lambda: robot_inputs(status.get().msg.stale).all(), 5, "inputs flagged stale")
        assert not status.get().msg.stale[status.get().msg.inputs.index("leader_state")]  # the leaders are fine
        wait_for(lambda: arm.get().msg.stale, 5, "arm cue stale")
        a = arm.get().msg
        np.testing.assert_allclose(a.tau_ff_nm, a.gravity_leader_nm, atol=0.1), "gravity compensation only"
        assert np.allclose(a.tau_residual_nm, 0.0) and a.stale_arms.all()
        wait_for(lambda: guide.get().msg.stale and not guide.get().msg.active.any(), 5, "guidance off")
        wait_for(lambda: pedal.get().msg.stale, 5, "pedal cue stale")
        assert np.allclose(pedal.get().msg.spring_centre_rad, 0.0)  # was shifted a moment ago
        events = robot_inputs(status.get().msg.stale_events)
        assert len(events) == len(ROBOT_INPUTS) and (events >= 1).all()
        # A new robot brings every cue back.
        procs.append(
            Proc(
                "robot",
                [
                    "robot",
                    "--connect",
                    f"tcp/127.0.0.1:{port}",
                    "--robot-id",
                    rid,
                    "--scene",
                    "corridor",
                    "--set",
                    "mujoco.cameras_enabled=false",
                ],
            )
        )
        wait_for(lambda: not status.get().msg.stale.any(), 60, "inputs fresh again")
        wait_for(lambda: not arm.get().msg.stale, 5, "reflection again")
    finally:
        node.close()


def test_channel_toggles_apply_and_show_in_the_cue_stream(procs):
    rid, port = _start(procs, "empty", "hold")
    node = Node("test", rid, zenoh_cfg(port))
    try:
        status = node.latest(keys.CUE_STATUS, m.CueStatus)
        pedal = node.latest(keys.PEDAL_CUE, m.PedalCue)
        wait_for(lambda: status.get() and pedal.get(), 60, "cue streams")
        req = m.ChannelsRequest(header=m.Stamper("test")(), pedal=False)
        reply = node.request(keys.CHANNELS.key(rid), req, m.ChannelsReply)
        assert (reply.pedal, reply.force, reply.guidance) == (False, True, True)
        wait_for(lambda: "pedal" not in status.get().msg.channels_enabled, 5, "status shows pedal off")
        wait_for(lambda: not pedal.get().msg.enabled, 5, "pedal cue disabled")
        reply = node.request(
            keys.CHANNELS.key(rid), m.ChannelsRequest(header=m.Stamper("test")(), pedal=True), m.ChannelsReply
        )
        assert reply.pedal
        wait_for(lambda: pedal.get().msg.enabled, 5, "pedal cue enabled again")
    finally:
        node.close()


def _approach(procs: list[Proc], pedal_on: bool) -> dict[str, float]:
    """Drive the 'approach' script at the corridor's end wall; return speeds near it and collisions.

    The measurement is services/approach.py's, the same the benchmark (benchmarks/exp_pedal_feedback.py) prints.
    """
    rid = f"f{uuid.uuid4().hex[:8]}"
    port = free_port()
    for name, args in approach_args(f"tcp/127.0.0.1:{port}", rid, pedal_on):
        procs.append(Proc(name, args))
    node = Node("test", rid, zenoh_cfg(port))
    try:
        # Until the base has spent 5 s near the wall (it keeps pushing), however slow a loaded host is.
        run = watch_approach(node, near_s=5.0, teleop_timeout_s=60.0, timeout_s=90.0)
    finally:
        node.close()
        for p in reversed(procs):
            p.stop()
        procs.clear()
    return {
        "speed_near_max": run.speed_near_max_mps,
        "speed_near_median": run.speed_near_median_mps,
        "collisions": run.collisions,
        "final_gap_m": run.final_gap_m,
        "near_samples": len(run.near_speeds_mps),
    }


def test_pedal_feedback_lowers_approach_speed_and_prevents_the_collision(procs):
    off = _approach(procs, pedal_on=False)
    on = _approach(procs, pedal_on=True)
    assert off["near_samples"] > 0, f"never got within 0.30 m of the wall: {off}"
    assert off["collisions"] >= 1, off
    assert on["collisions"] < off["collisions"], (on, off)
    assert on["speed_near_median"] < 0.8 * off["speed_near_median"], (on, off)
    assert on["final_gap_m"] > 0.0, on
