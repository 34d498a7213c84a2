"""Checkpoints: safetensors for tensors, JSON for everything else. Never pickle.

A checkpoint is a directory::

    step_000500/
      model.safetensors      the network's state dict
      optimizer.safetensors  AdamW moments and step counts (training only)
      checkpoint.json        model config, normalisation stats, step, train config, optimizer hyper-parameters,
                             and the names of the RNG-state tensors in optimizer.safetensors

RNG states (torch CPU, CUDA) are stored as uint8 tensors beside the optimizer state, so ``--resume``
continues exactly where the interrupted run would have been.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

from .model import ActConfig
from .stats import Stats

FORMAT = "tripilot-act-checkpoint"
VERSION = 1


@dataclass
class Checkpoint:
    path: Path
    model_cfg: ActConfig
    stats: Stats
    step: int
    meta: dict[str, Any]

    def model_state(self) -> dict[str, torch.Tensor]:
        return load_file(str(self.path / "model.safetensors"))


def save(
    path: Path,
    model: torch.nn.Module,
    model_cfg: ActConfig,
    stats: Stats,
    step: int,
    *,
    optimizer: torch.optim.Optimizer | None = None,
    extra: dict[str, Any] | None = None,
) -> Path:
    """Write atomically: into a temporary directory, then rename."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    save_file(state, str(tmp / "model.safetensors"))
    meta: dict[str, Any] = {
        "format": FORMAT,
        "version": VERSION,
        "step": step,
        "model": model_cfg.to_json(),
        "stats": stats.to_json(),
        "extra": extra or {},
    }
    if optimizer is not None:
        tensors, meta["optimizer"] = _optimizer_tensors(optimizer)
        tensors["rng.torch"] = torch.get_rng_state()
        if torch.cuda.is_available():
            for i, s in enumerate(torch.cuda.get_rng_state_all()):
                tensors[f"rng.cuda.{i}"] = s
        save_file(tensors, str(tmp / "optimizer.safetensors"))
    (tmp / "checkpoint.json").write_text(json.dumps(meta, indent=1))
    if path.exists():
        for p in path.iterdir():
            p.unlink()
        path.rmdir()
    os.replace(tmp, path)
    return path


def _optimizer_tensors(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    sd = opt.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    for idx, st in sd["state"].items():
        for name, value in st.items():
            t = value if isinstance(value, torch.Tensor) else torch.tensor(value)
            tensors[f"state.{idx}.{name}"] = t.detach().cpu().contiguous()
    return tensors, {"param_groups": sd["param_groups"]}


def load(path: str | Path) -> Checkpoint:
    """Read a checkpoint directory (or a run directory: its newest checkpoint)."""
    path = Path(path)
    if not (path / "checkpoint.json").is_file():
        newest = latest(path)
        if newest is None:
            raise FileNotFoundError(f"{path}: no checkpoint.json and no checkpoints/step_* inside")
        path = newest
    meta = json.loads((path / "checkpoint.json").read_text())
    if meta.get("format") != FORMAT or meta.get("version") != VERSION:
        raise ValueError(f"{path}: not a {FORMAT} v{VERSION} checkpoint")
    return Checkpoint(path, ActConfig.from_json(meta["model"]), Stats.from_json(meta["stats"]), meta["step"], meta)


def load_optimizer(ckpt: Checkpoint, opt: torch.optim.Optimizer) -> None:
    """Restore AdamW state and the RNG states saved beside it."""
    tensors = load_file(str(ckpt.path / "optimizer.safetensors"))
    state: dict[int, dict[str, torch.Tensor]] = {}
    for key, value in tensors.items():
        if key.startswith("state."):
            _, idx, name = key.split(".", 2)
            state.setdefault(int(idx), {})[name] = value
    opt.load_state_dict({"state": state, "param_groups": ckpt.meta["optimizer"]["param_groups"]})
    torch.set_rng_state(tensors["rng.torch"])
    cuda = [tensors[k] for k in sorted(tensors) if k.startswith("rng.cuda.")]
    if cuda and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(cuda)


def latest(run_dir: Path) -> Path | None:
    found = sorted(p for p in (run_dir / "checkpoints").glob("step_*") if (p / "checkpoint.json").is_file())
    return found[-1] if found else None
