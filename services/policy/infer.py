"""Inference: a checkpoint turned into ``predict(observation) -> action chunk``, on one of several engines.

Engines are a registry (:data:`ENGINES`); ``benchmarks/bench_policy.py`` measures them side by side:

* ``eager``: the module as trained, under ``torch.no_grad``.
* ``inference``: ``torch.inference_mode`` (no autograd bookkeeping at all).
* ``channels_last``: inference mode with the backbone's tensors in NHWC, which oneDNN convolutions prefer.
* ``compile``: ``torch.compile`` (inductor) of the inference graph; the first calls compile (slow).
* ``onnx``: the inference graph exported to ONNX and run by ONNX Runtime (CPU or CUDA provider).

Only the CVAE's prior path runs at inference (z = 0): the CVAE encoder is training-only.
"""

from __future__ import annotations

import logging
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from . import checkpoint as ckpt_mod
from .data import decode_jpeg
from .model import ACT, ActConfig
from .stats import Stats

log = logging.getLogger(__name__)


class _InferenceGraph(torch.nn.Module):
    """The deployed path only: observation -> normalised chunk, latent fixed at zero."""

    def __init__(self, model: ACT) -> None:
        super().__init__()
        self.model = model

    def forward(self, images: torch.Tensor, proprio: torch.Tensor, torque: torch.Tensor) -> torch.Tensor:
        z = torch.zeros(proprio.shape[0], self.model.cfg.latent_dim, dtype=proprio.dtype, device=proprio.device)
        return self.model.decode(z, images, proprio, torque if self.model.cfg.use_torque else None)


Runner = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]


def _torch_runner(graph: torch.nn.Module, device: torch.device, mode: str) -> Runner:
    def run(images: np.ndarray, proprio: np.ndarray, torque: np.ndarray) -> np.ndarray:
        ctx = torch.no_grad() if mode == "eager" else torch.inference_mode()
        with ctx:
            img = torch.from_numpy(images).to(device)
            out = graph(img, torch.from_numpy(proprio).to(device), torch.from_numpy(torque).to(device))
        result: np.ndarray = out.float().cpu().numpy()
        return result

    return run


def _eager(model: ACT, device: torch.device) -> Runner:
    return _torch_runner(_InferenceGraph(model).eval(), device, "eager")


def _inference(model: ACT, device: torch.device) -> Runner:
    return _torch_runner(_InferenceGraph(model).eval(), device, "inference")


def _channels_last(model: ACT, device: torch.device) -> Runner:
    model.backbone.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
    model.input_proj.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
    return _torch_runner(_InferenceGraph(model).eval(), device, "inference")


def _compile(model: ACT, device: torch.device) -> Runner:
    graph = torch.compile(_InferenceGraph(model).eval(), dynamic=False)
    return _torch_runner(graph, device, "inference")  # type: ignore[arg-type]


def _onnx(model: ACT, device: torch.device) -> Runner:
    import onnxruntime as ort

    cfg = model.cfg
    h, w = cfg.image_hw
    example = (
        torch.zeros(1, len(cfg.cameras), 3, h, w),
        torch.zeros(1, cfg.proprio_dim),
        torch.zeros(1, cfg.torque_dim),
    )
    path = Path(tempfile.mkdtemp(prefix="tripilot-act-")) / "act.onnx"
    graph = _InferenceGraph(model.cpu()).eval()
    with torch.no_grad():
        torch.onnx.export(
            graph,
            example,
            str(path),
            input_names=["images", "proprio", "torque"],
            output_names=["actions"],
            dynamo=False,
            opset_version=17,
        )
    model.to(device)
    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    providers = ["CUDAExecutionProvider"] if device.type == "cuda" else []
    providers.append("CPUExecutionProvider")
    sess = ort.InferenceSession(str(path), opts, providers=providers)
    names = [i.name for i in sess.get_inputs()]

    def run(images: np.ndarray, proprio: np.ndarray, torque: np.ndarray) -> np.ndarray:
        feeds = dict(zip(("images", "proprio", "torque"), (images, proprio, torque), strict=True))
        out: np.ndarray = sess.run(None, {n: feeds[n] for n in names})[0]
        return out

    return run


ENGINES: dict[str, Callable[[ACT, torch.device], Runner]] = {
    "eager": _eager,
    "inference": _inference,
    "channels_last": _channels_last,
    "compile": _compile,
    "onnx": _onnx,
}


def make_runner(model: ACT, engine: str, device: torch.device) -> Runner:
    if engine not in ENGINES:
        raise ValueError(f"unknown inference engine {engine!r}; valid: {', '.join(ENGINES)}")
    model.eval()
    return ENGINES[engine](model, device)


@dataclass
class Observation:
    """What one prediction needs, in the policy's units: qpos order (INTERFACES.md)."""

    jpeg: dict[str, bytes]  # camera -> JPEG
    qpos: np.ndarray  # (14,)
    base_velocity: np.ndarray  # (3,)
    effort: np.ndarray  # (14,)


class Predictor:
    """Checkpoint + statistics + engine: raw observation in, chunk in physical units out."""

    def __init__(self, model: ACT, stats: Stats, engine: str = "inference", device: str = "cpu") -> None:
        self.model = model
        self.cfg: ActConfig = model.cfg
        self.stats = stats
        self.device = torch.device(device)
        self.model.to(self.device)
        self.engine = engine
        self._run = make_runner(model, engine, self.device)

    @staticmethod
    def from_checkpoint(path: str | Path, engine: str = "inference", device: str = "cpu") -> Predictor:
        ck = ckpt_mod.load(path)
        model = ACT(ck.model_cfg)
        model.load_state_dict(ck.model_state(), strict=True)
        log.info(
            "policy: loaded %s (step %d, %s)", ck.path, ck.step, "ACT+torque" if ck.model_cfg.use_torque else "ACT"
        )
        return Predictor(model, ck.stats, engine, device)

    def prepare(self, obs: Observation) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        images = np.stack([decode_jpeg(obs.jpeg.get(c, b""), self.cfg.image_hw) for c in self.cfg.cameras])[None]
        proprio = self.stats.proprio.norm(np.concatenate([obs.qpos, obs.base_velocity]))[None]
        torque = self.stats.torque.norm(obs.effort)[None]
        return np.ascontiguousarray(images, dtype=np.float32), proprio, torque

    def predict(self, obs: Observation) -> np.ndarray:
        """(chunk, 17) actions in physical units."""
        out = self._run(*self.prepare(obs))
        return self.stats.action.denorm(out[0])

    def time_once(self, obs: Observation) -> float:
        t0 = time.perf_counter()
        self.predict(obs)
        return (time.perf_counter() - t0) * 1e3
