"""The policy service: ACT inference at 10 Hz over Zenoh, on any host (GPU box, robot computer, station).

    robot/state + robot/camera/<cam>/color --(newest, fresh)--> ACT --> policy/chunk (ActionChunk)

Each chunk carries the robot-clock stamp of the state it was predicted from (``obs_t_mono_ns``), so the
robot's executor (services/robot/policy_executor.py) aligns it on its own clock: inference and network
latency shift which rows are used, never replay old ones. The service never commands the robot itself:
the robot executes chunks only in POLICY mode, through the same clamps as teleop, and holds when chunks stop.
An observation older than ``max_obs_age_ms`` (state) or a camera frame further than ``max_frame_skew_ms``
from the state is not used: the service skips that tick (and counts it) rather than predict from stale input.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from typing import Any, Literal, get_args

import numpy as np

from tripilot.shared import keys
from tripilot.shared import messages as m
from tripilot.shared.config import setting
from tripilot.shared.errors import ConfigError
from tripilot.shared.loop import RateLoop
from tripilot.shared.runtime import ServiceBase
from tripilot.shared.transport import Latest, Node

log = logging.getLogger(__name__)


#: The inference engines of :data:`tripilot.services.policy.infer.ENGINES`, named here without importing torch
#: (for --help and config checks); a test keeps the two equal.
Engine = Literal["eager", "inference", "channels_last", "compile", "onnx"]
ENGINE_NAMES: tuple[str, ...] = get_args(Engine)


@dataclass(frozen=True)
class PolicyServiceConfig(ServiceBase):
    checkpoint: str = setting("", "Checkpoint directory (or a training run directory: its newest checkpoint)")
    rate_hz: float = setting(
        10.0, "Inference rate (tab:app_timing: 10 Hz update, 50 Hz execution)", min=0.1, max=100.0, unit="Hz"
    )
    engine: Engine = setting("inference", "Inference engine (benchmarks/bench_policy.py compares them)")
    device: str = setting("auto", "auto (CUDA if present), cpu, cuda, cuda:N")
    threads: int = setting(0, "torch CPU threads (0: torch's default)", min=0, max=256)
    max_obs_age_ms: float = setting(
        100.0, "Skip a tick whose newest robot state is older than this on arrival", min=1.0, max=5000.0, unit="ms"
    )
    max_frame_skew_ms: float = setting(
        150.0, "Use a camera frame only within this of the state's robot-clock stamp", min=1.0, max=5000.0, unit="ms"
    )
    dt_ms: float = setting(
        20.0, "Time between a chunk's actions (the recorder's 50 Hz)", min=1.0, max=1000.0, unit="ms"
    )

    def validate(self) -> None:
        super().validate()
        if not self.checkpoint:
            raise ConfigError("a checkpoint is needed: --checkpoint DIR", field="checkpoint")


def add_arguments(p: Any) -> None:
    p.add_argument("--checkpoint", metavar="DIR", help="checkpoint (or run) directory written by `tripilot train`")
    p.add_argument("--engine", choices=ENGINE_NAMES)
    p.add_argument("--device", help="auto, cpu, cuda, cuda:N")


def overrides_from_args(args: Any) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name in ("checkpoint", "engine", "device"):
        if getattr(args, name, None):
            out[name] = getattr(args, name)
    return out


def observation_from(state: m.RobotState, frames: dict[str, bytes]) -> Any:
    """RobotState (arms left then right, grippers left, right) -> the policy's qpos order."""
    from .infer import Observation

    q, g = state.arm_q_rad, state.gripper_m
    tau, ge = state.arm_tau_nm, state.gripper_effort_nm
    qpos = np.concatenate([q[0:6], g[0:1], q[6:12], g[1:2]])
    effort = np.concatenate([tau[0:6], ge[0:1], tau[6:12], ge[1:2]])
    return Observation(jpeg=frames, qpos=qpos, base_velocity=state.base_twist.as_array(), effort=effort)


class PolicyService:
    def __init__(self, cfg: PolicyServiceConfig, node: Node, predictor: Any) -> None:
        self.cfg = cfg
        self.node = node
        self.predictor = predictor
        self.state = node.latest(keys.ROBOT_STATE, m.RobotState)
        self.frames: dict[str, Latest[m.CameraFrame]] = {
            cam: node.latest(keys.CAMERA, m.CameraFrame, camera=cam, stream="color") for cam in predictor.cfg.cameras
        }
        self.pub = node.publisher(keys.POLICY_CHUNK)
        self.infer_ms = node.latency("inference_ms")
        self.published = 0
        self.skipped: dict[str, int] = {"no_state": 0, "stale_state": 0, "no_frame": 0, "frame_skew": 0}
        self._last_state_seq = -1
        self._model_name = str(getattr(predictor, "name", ""))[:256]

    def _skip(self, why: str) -> None:
        if self.skipped[why] == 0:
            log.warning("policy: skipping ticks (%s)", why.replace("_", " "))
        self.skipped[why] += 1
        self.node.counters[f"skipped_{why}"] = float(self.skipped[why])

    def tick(self, now_s: float) -> None:
        self.step(now_s)

    def step(self, now_s: float) -> m.ActionChunk | None:
        """One inference from the newest fresh observation; the chunk published, or None (skipped, counted)."""
        rec = self.state.get()
        if rec is None:
            self._skip("no_state")
            return None
        if rec.age_s() * 1e3 > self.cfg.max_obs_age_ms:
            self._skip("stale_state")
            return None
        state = rec.msg
        frames: dict[str, bytes] = {}
        for cam, sub in self.frames.items():
            fr = sub.get()
            if fr is None:
                self._skip("no_frame")
                return None
            if abs(fr.msg.header.t_mono_ns - state.header.t_mono_ns) * 1e-6 > self.cfg.max_frame_skew_ms:
                self._skip("frame_skew")
                return None
            frames[cam] = fr.msg.data
        t0 = time.perf_counter()
        actions = self.predictor.predict(observation_from(state, frames))
        ms = (time.perf_counter() - t0) * 1e3
        self.infer_ms.add(ms)
        chunk = m.ActionChunk(
            header=self.pub.header(),
            obs_t_mono_ns=state.header.t_mono_ns,
            obs_state_seq=state.header.seq,
            dt_ms=self.cfg.dt_ms,
            action_names=m.POLICY_ACTION_NAMES,
            actions=np.asarray(actions, dtype=np.float32),
            inference_ms=ms,
            model=self._model_name,
        )
        self.pub.put(chunk)
        self.published += 1
        self.node.counters["chunks_published"] = float(self.published)
        return chunk


def run(cfg: PolicyServiceConfig, stop: threading.Event) -> int:
    import torch

    from .infer import Predictor
    from .train import pick_device

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    try:
        device = pick_device(cfg.device)
        predictor = Predictor.from_checkpoint(cfg.checkpoint, cfg.engine, str(device))
    except (FileNotFoundError, ValueError) as exc:
        raise ConfigError(str(exc), field="checkpoint") from None
    predictor.name = cfg.checkpoint  # type: ignore[attr-defined]
    node = Node("policy", cfg.robot_id, cfg.zenoh, stop=stop)
    try:
        svc = PolicyService(cfg, node, predictor)
        loop = RateLoop("policy.infer", cfg.rate_hz, warn_overruns=False)
        node.loops.append(loop)
        log.info("policy: running %s on %s at %.0f Hz (%s engine)", cfg.checkpoint, device, cfg.rate_hz, cfg.engine)
        loop.run(svc.tick, stop)
        p50, p99, _, n = svc.infer_ms.summary()
        log.info(
            "policy: %d chunks published, inference p50 %.1f ms p99 %.1f ms (%d), skipped %s",
            svc.published,
            p50,
            p99,
            n,
            svc.skipped,
        )
    finally:
        node.close()
    return 0
