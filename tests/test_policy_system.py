"""Policy, robot and router as separate processes: a short closed-loop rollout in POLICY mode.

The checkpoint is a tiny ACT whose normalisation statistics centre its output on the robot's own pose and a
slow forward base twist, so the closed loop is predictable: in POLICY the base drives forward at that twist
(through the robot's clamps and slew limits), the arms hold near their pose, the robot counts accepted
chunks; when the policy process dies the robot holds on its own ("policy stale").
"""

from __future__ import annotations

import uuid
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from tests.conftest import Proc, free_port, wait_for, zenoh_cfg  # noqa: E402
from tripilot.shared import keys  # noqa: E402
from tripilot.shared import messages as m  # noqa: E402
from tripilot.shared.transport import Node  # noqa: E402

pytestmark = pytest.mark.slow

VX = 0.08  # m/s, the policy's forward twist


def _checkpoint(path: Path, state: m.RobotState) -> Path:
    from tripilot.services.policy import checkpoint
    from tripilot.services.policy.model import ACT, TINY
    from tripilot.services.policy.stats import Stat, Stats

    q, g = state.arm_q_rad, state.gripper_m
    qpos = np.concatenate([q[0:6], g[0:1], q[6:12], g[1:2]])
    action_mean = np.concatenate([[VX, 0.0, 0.0], qpos])
    cfg = replace(TINY, image_hw=(32, 32), chunk=200)  # 4 s: covers the latency of a heavily loaded 2-core host
    torch.manual_seed(0)
    model = ACT(cfg)
    tiny = np.full(17, 1e-4)  # the network's output barely moves the action off its mean
    stats = Stats(
        proprio=Stat(np.zeros(17), np.ones(17)),
        torque=Stat(np.zeros(14), np.ones(14)),
        action=Stat(action_mean, tiny),
        n_frames=1,
    )
    return checkpoint.save(path, model, cfg, stats, 0)


def test_closed_loop_policy_drives_and_holds_when_silent(procs, tmp_path: Path) -> None:
    rid = f"p{uuid.uuid4().hex[:8]}"
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    net = ["--connect", ep, "--robot-id", rid]
    procs.append(Proc("router", ["router", "--listen", ep, "--robot-id", rid]))
    cams = [
        "--set",
        "mujoco.camera_width=64",
        "--set",
        "mujoco.camera_height=48",
        "--set",
        "mujoco.camera_rate_hz=10",
        "--set",
        "rates.camera_hz=10",
        "--set",
        "mujoco.depth_enabled=false",
    ]
    budget = ["--set", "policy.freshness_ms=3000", "--set", "policy.max_latency_ms=3000"]  # a loaded 2-core host
    procs.append(Proc("robot", ["robot", *net, *cams, *budget]))
    node = Node("test", rid, zenoh_cfg(port))
    try:
        sub = node.latest(keys.ROBOT_STATE, m.RobotState)
        chunks = node.latest(keys.POLICY_CHUNK, m.ActionChunk)
        wait_for(lambda: sub.get() is not None, 90, "robot state")
        ckpt = _checkpoint(tmp_path / "ckpt", sub.get().msg)
        policy = Proc(
            "policy",
            [
                "policy",
                *net,
                "--checkpoint",
                str(ckpt),
                "--set",
                "threads=1",
                "--set",
                "max_obs_age_ms=400",
                "--set",
                "max_frame_skew_ms=3000",
            ],
        )
        procs.append(policy)
        first = wait_for(chunks.get, 120, "a policy chunk").msg
        assert first.actions.shape == (200, 17) and first.action_names == m.POLICY_ACTION_NAMES
        assert np.allclose(first.actions[:, 0], VX, atol=1e-3)

        def ask(mode: str) -> m.ModeReply:
            req = m.ModeRequest(header=m.Stamper("t")(), mode=mode, reason="test")  # type: ignore[arg-type]
            return node.request(keys.MODE.key(rid), req, m.ModeReply, timeout_s=10)

        replies: list[m.ModeReply] = []
        reply = wait_for(lambda: ((r := ask("POLICY")).ok and r) or replies.append(r), 60, "POLICY engages")
        assert reply.mode == "POLICY"
        x0 = sub.get().msg.base_pose.x_m
        wait_for(lambda: sub.get().msg.base_pose.x_m > x0 + 0.05, 60, "the policy drives the base forward")
        s = sub.get().msg
        assert s.mode == "POLICY"
        assert 0.0 < s.base_twist_applied.vx_mps <= VX + 1e-3, "the policy's twist (VX +- its 1e-3 spread), slewed"
        assert np.abs(s.arm_q_target_rad - s.arm_q_rad).max() < 0.1, "arms hold near their pose"
        stats = node.request(keys.STATS.key(rid, service="robot"), None, m.ServiceStats, timeout_s=10)
        assert stats.counters["policy_chunks_accepted"] > 0

        policy.stop()  # the policy goes silent: past its freshness budget the robot holds by itself
        held = wait_for(lambda: (st := sub.get().msg).mode == "HOLD" and st, 30, "robot holds")
        assert held.hold_reason == "policy stale"
        wait_for(lambda: sub.get().msg.base_twist_applied.vx_mps == 0.0, 10, "base stopped")
        refused = ask("POLICY")
        assert not refused.ok and "no fresh policy chunks" in refused.detail
    finally:
        node.close()
