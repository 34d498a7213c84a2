"""`tripilot collect` and `tripilot eval` as a user runs them: every service its own process, on loopback.

collect: one scripted CubePickPlace demonstration goes leader arms and pedal -> station -> robot -> recorder
(the arms pick and place, the foot drives the base to the goal table); the saved episode carries the task's
staged reward, the outcome collect reported and the base motion. eval: a checkpoint whose
actions hold the home pose is rolled out in POLICY mode; the rollout is scored (it cannot succeed: the
cube is never touched) and reported as JSON, Markdown and a plot.
"""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from tripilot.services.policy.demonstrators import OPEN_M

pytestmark = pytest.mark.slow


def _tripilot(*args: str, timeout: float) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "tripilot.services.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**__import__("os").environ, "MUJOCO_GL": "egl"},
    )


def test_collect_records_a_scripted_demonstration_with_its_reward_and_base_motion(tmp_path: Path) -> None:
    h5py = pytest.importorskip("h5py")
    out = tmp_path / "demos"
    p = _tripilot(
        "collect",
        *("--task", "cube_pick_place", "--episodes", "1", "--keep-failed"),
        *("--out", str(out), "--robot-id", "tcollect"),
        timeout=400,
    )
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    report = json.loads((out / "collect.json").read_text())
    assert report["attempted"] == 1 and report["saved"] == 1
    ep = report["episodes"][0]
    with h5py.File(ep["path"], "r") as f:
        assert f.attrs["task"] == "cube_pick_place" and f.attrs["operator"] == "scripted"
        assert bool(f.attrs["success"]) == ep["success"]
        reward = f["sim/reward"][:]
        assert reward.max() >= 1, "the right gripper reached the cube"
        assert reward.max() == ep["max_reward"] or not ep["success"]
        assert f["observations/effort"].shape[0] == reward.shape[0] > 100
        valid = f["valid"][:]  # a gap (no state or command: a stall on a busy host) is NaN
        right_j2 = f["action"][:, 8][valid]
        assert right_j2.max() - right_j2.min() > 1.0, "the recorded action is the demonstration's leader motion"
        assert f["observations/images/head"].shape[0] == reward.shape[0]
        # The foot backed the base away from the start table and slid it left to the goal table, and the
        # base followed (its measured twist): commanded through the pedal, not teleported.
        base_cmd, base_vel = f["base_action"][:][valid], f["observations/base_velocity"][:][valid]
        assert base_cmd[:, 0].min() < -0.15 and base_cmd[:, 1].max() > 0.15, (base_cmd.min(0), base_cmd.max(0))
        assert base_vel[:, 0].min() < -0.1 and base_vel[:, 1].max() > 0.1, (base_vel.min(0), base_vel.max(0))
    assert "scripted demonstrator succeeded in" in p.stdout


def test_eval_rolls_out_a_checkpoint_in_policy_mode_and_reports(tmp_path: Path) -> None:
    torch = pytest.importorskip("torch")
    from tripilot.services.policy import checkpoint
    from tripilot.services.policy.model import ACT, TINY
    from tripilot.services.policy.stats import Stat, Stats

    # A tiny ACT whose normalisation centres every action on the home pose, grippers open, base still.
    home = np.concatenate([np.zeros(6), [OPEN_M], np.zeros(6), [OPEN_M]])
    cfg = replace(TINY, image_hw=(32, 32), chunk=200)
    torch.manual_seed(0)
    stats = Stats(
        proprio=Stat(np.zeros(17), np.ones(17)),
        torque=Stat(np.zeros(14), np.ones(14)),
        action=Stat(np.concatenate([np.zeros(3), home]), np.full(17, 1e-4)),
        n_frames=1,
    )
    ckpt = checkpoint.save(tmp_path / "ckpt", ACT(cfg), cfg, stats, 0)
    out = tmp_path / "eval"
    p = _tripilot(
        "eval", "--checkpoint", str(ckpt), "--rollouts", "1", "--horizon", "3", "--out", str(out),
        "--engine", "eager", "--robot-id", "teval", timeout=400,
    )  # fmt: skip
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    result = json.loads((out / "eval.json").read_text())
    assert result["rollouts"] == 1 and result["success_rate"] == 0.0 and result["r_avg"] == 0.0
    r = result["per_rollout"][0]
    assert r["steps"] == 150, "three seconds at 50 Hz"
    assert r["policy_s"] >= 1.0, "the policy drove the robot (a loaded host may still end it early: policy stale)"
    assert result["paper_success_rate"]["ACT + torque"] == 0.5
    assert (out / "eval.png").stat().st_size > 10_000
    assert "| this checkpoint | 0% (0/1) |" in (out / "report.md").read_text()
    left = subprocess.run(["pgrep", "-f", "robot-id teval"], capture_output=True, text=True).stdout.split()
    assert not left, f"eval left processes running: {left}"
