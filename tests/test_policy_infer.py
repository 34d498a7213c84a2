"""Inference engines agree with the eager model; the service maps robot state to the policy's order."""

from __future__ import annotations

import io
from dataclasses import replace

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from tripilot.services.policy.infer import ENGINES, Observation, Predictor  # noqa: E402
from tripilot.services.policy.model import ACT, TINY  # noqa: E402
from tripilot.services.policy.service import ENGINE_NAMES, observation_from  # noqa: E402
from tripilot.services.policy.stats import Stat, Stats  # noqa: E402
from tripilot.shared import messages as m  # noqa: E402

CFG = replace(TINY, image_hw=(64, 64))


def _obs() -> Observation:
    from PIL import Image

    rng = np.random.default_rng(0)
    jpeg = {}
    for cam in CFG.cameras:
        buf = io.BytesIO()
        Image.fromarray(rng.integers(0, 255, (64, 64, 3), dtype=np.uint8)).save(buf, format="JPEG")
        jpeg[cam] = buf.getvalue()
    return Observation(jpeg, rng.standard_normal(14), rng.standard_normal(3), rng.standard_normal(14))


def _stats() -> Stats:
    return Stats(
        Stat(np.zeros(17), np.ones(17)), Stat(np.zeros(14), np.ones(14)), Stat(np.arange(17.0), np.full(17, 2.0)), 1
    )


def test_the_engine_names_the_config_and_clis_offer_are_the_registry() -> None:
    assert tuple(ENGINES) == ENGINE_NAMES


@pytest.mark.parametrize("engine", ["inference", "channels_last", "onnx"])
def test_engines_match_eager(engine: str) -> None:
    if engine == "onnx":
        pytest.importorskip("onnxruntime")
    obs = _obs()
    torch.manual_seed(0)
    ref = Predictor(ACT(CFG), _stats(), "eager").predict(obs)
    torch.manual_seed(0)
    got = Predictor(ACT(CFG), _stats(), engine).predict(obs)
    assert got.shape == (CFG.chunk, 17)
    np.testing.assert_allclose(got, ref, atol=1e-5)
    assert not np.allclose(ref, np.arange(17.0)), "de-normalised network output, not the mean"


def test_robot_state_maps_to_qpos_order() -> None:
    from tripilot.services.robot.mujoco_backend import robot_spec

    spec = robot_spec()
    q, tau = np.arange(12.0), 100 + np.arange(12.0)
    state = m.RobotState(
        header=m.Stamper("t", m.RobotState.VERSION)(),
        backend="x",
        mode="HOLD",
        hold_reason="",
        watchdog_tripped=False,
        watchdog_events=0,
        watchdog_trip_age_ms=-1.0,
        command_age_ms=-1.0,
        last_command_seq=0,
        arm_joint_names=spec.arm_joint_names,
        arm_q_rad=q,
        arm_dq_radps=np.zeros(12),
        arm_tau_nm=tau,
        arm_q_target_rad=q,
        gripper_names=spec.gripper_names,
        gripper_m=np.array([0.5, 0.6]),
        gripper_effort_nm=np.array([7.0, 8.0]),
        base_pose=m.Pose2D(),
        base_twist=m.Twist2D(vx_mps=0.3),
        base_twist_applied=m.Twist2D(),
        clamps=m.ClampCounters(),
    )
    obs = observation_from(state, {})
    assert obs.qpos.tolist() == [0, 1, 2, 3, 4, 5, 0.5, 6, 7, 8, 9, 10, 11, 0.6]
    assert obs.effort.tolist() == [100, 101, 102, 103, 104, 105, 7, 106, 107, 108, 109, 110, 111, 8]
    assert obs.base_velocity.tolist() == [0.3, 0.0, 0.0]
