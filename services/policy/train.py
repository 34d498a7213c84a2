"""Training loop for ACT: single process, or DDP under ``torchrun`` (one process per GPU, or gloo on CPU).

Every step draws its global batch as a pure function of (seed, step); each DDP rank takes its slice. With the
CVAE noise drawn with the samples and the loss a plain mean over samples, a DDP step's gradient equals the
single-process gradient on the same global batch, and ``--resume`` continues exactly (the torch RNG state,
used by dropout, is saved with the optimizer).
"""

from __future__ import annotations

import csv
import json
import logging
import os
import time
from contextlib import nullcontext
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from . import checkpoint as ckpt_mod
from .data import Batch, ChunkSampler, Episode, compute_stats, load_dataset, split
from .model import ACT, PRESETS, ActConfig, act_loss, build

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrainConfig:
    """Defaults per tab:app_train (AdamW, lr 1e-5, backbone lr 1e-5, weight decay 1e-4, batch 32)."""

    data: tuple[str, ...]
    out: str
    model: ActConfig = field(default_factory=ActConfig)
    co_train: str = ""
    co_train_weight: float = 0.5
    steps: int = 20000
    batch: int = 32
    lr: float = 1e-5
    backbone_lr: float = 1e-5
    weight_decay: float = 1e-4
    val_fraction: float = 0.1
    val_every: int = 500
    ckpt_every: int = 1000
    seed: int = 0
    device: str = "auto"
    amp: bool = True
    backbone_weights: str = ""
    resume: bool = False
    threads: int = 0

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def pick_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"device {name!r} asked for, but torch sees no CUDA device here")
    return torch.device(name)


@dataclass
class Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed(device: torch.device) -> Dist:
    """torchrun sets WORLD_SIZE/RANK/LOCAL_RANK; NCCL on CUDA, gloo on CPU."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist()
    import torch.distributed as dist

    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return Dist(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")))


def to_tensors(b: Batch, device: torch.device) -> dict[str, torch.Tensor]:
    return {
        "images": torch.from_numpy(b.images).to(device),
        "proprio": torch.from_numpy(b.proprio).to(device),
        "torque": torch.from_numpy(b.torque).to(device),
        "actions": torch.from_numpy(b.actions).to(device),
        "is_pad": torch.from_numpy(b.is_pad).to(device),
        "noise": torch.from_numpy(b.noise).to(device),
    }


class Trainer:
    """Owns the model, optimizer and sampler of one run (one rank under DDP)."""

    def __init__(self, cfg: TrainConfig, episodes: list[Episode] | None = None) -> None:
        self.cfg = cfg
        self.device = pick_device(cfg.device)
        if cfg.threads:
            torch.set_num_threads(cfg.threads)
        self.dist = init_distributed(self.device)
        if self.device.type == "cuda" and self.dist.world > 1:
            self.device = torch.device("cuda", self.dist.local_rank)
            torch.cuda.set_device(self.device)
        if cfg.batch % self.dist.world:
            raise ValueError(f"batch {cfg.batch} is not divisible by the {self.dist.world} DDP processes")
        mcfg = cfg.model
        mcfg.validate()
        eps = episodes if episodes is not None else load_dataset(cfg.data[0], mcfg.cameras)
        if episodes is None:
            for extra in cfg.data[1:]:
                eps += load_dataset(extra, mcfg.cameras)
        self.train_eps, self.val_eps = split(eps, cfg.val_fraction, cfg.seed)
        datasets: list[list[Episode]] = [self.train_eps]
        weights = [1.0]
        if cfg.co_train:
            co = load_dataset(cfg.co_train, mcfg.cameras)
            datasets.append(co)
            weights = [1.0 - cfg.co_train_weight, cfg.co_train_weight]
        self.run_dir = Path(cfg.out)
        resume_from = ckpt_mod.latest(self.run_dir) if cfg.resume else None
        if cfg.resume and resume_from is None:
            raise FileNotFoundError(f"--resume: no checkpoint under {self.run_dir}/checkpoints")
        resumed = ckpt_mod.load(resume_from) if resume_from is not None else None
        # Statistics come from the training set (all datasets sampled), or from the checkpoint on resume.
        self.stats = resumed.stats if resumed else compute_stats([e for d in datasets for e in d])
        self.sampler = ChunkSampler(
            datasets, weights, self.stats, mcfg.chunk, mcfg.cameras, mcfg.image_hw, mcfg.latent_dim
        )
        self.val_sampler = (
            ChunkSampler([self.val_eps], [1.0], self.stats, mcfg.chunk, mcfg.cameras, mcfg.image_hw, mcfg.latent_dim)
            if self.val_eps
            else None
        )
        torch.manual_seed(cfg.seed)  # identical initial weights on every rank (DDP also broadcasts rank 0's)
        bb_file = cfg.backbone_weights if resumed is None and cfg.backbone_weights else None  # resume: checkpoint's
        self.model: ACT = build(mcfg, bb_file).to(self.device)
        self.module: torch.nn.Module = self.model
        if self.dist.world > 1:
            from torch.nn.parallel import DistributedDataParallel

            ids = [self.device.index] if self.device.type == "cuda" else None
            self.module = DistributedDataParallel(self.model, device_ids=ids)
        self.opt = torch.optim.AdamW(self.model.param_groups(cfg.lr, cfg.backbone_lr, cfg.weight_decay))
        self.step = 0
        if resumed is not None:
            self.model.load_state_dict(resumed.model_state(), strict=True)
            ckpt_mod.load_optimizer(resumed, self.opt)
            self.step = resumed.step
            log.info("resumed from %s at step %d", resumed.path, self.step)
        self.amp = cfg.amp and self.device.type == "cuda"
        self.history: list[dict[str, float]] = self._read_history() if resumed else []

    # -- one step --------------------------------------------------------------------------------

    def _autocast(self) -> Any:
        return torch.autocast("cuda", dtype=torch.bfloat16) if self.amp else nullcontext()

    def global_batch(self, step: int) -> Batch:
        per = self.cfg.batch // self.dist.world
        part = slice(self.dist.rank * per, (self.dist.rank + 1) * per)
        return self.sampler.batch(self.cfg.seed, step, self.cfg.batch, part)

    def gradients(self, step: int) -> dict[str, torch.Tensor]:
        """Loss and backward for ``step``'s batch, leaving the (all-reduced) gradients in the model."""
        self.module.train()
        self.opt.zero_grad(set_to_none=True)
        t = to_tensors(self.global_batch(step), self.device)
        with self._autocast():
            pred, mu, logvar = self.module(
                t["images"], t["proprio"], t["torque"], t["actions"], t["is_pad"], t["noise"]
            )
            assert mu is not None and logvar is not None
            losses = act_loss(
                pred.float(), t["actions"], t["is_pad"], mu.float(), logvar.float(), self.cfg.model.kl_weight
            )
        losses["loss"].backward()  # type: ignore[no-untyped-call]
        return {k: v.detach() for k, v in losses.items()}

    def train_step(self) -> dict[str, float]:
        losses = self.gradients(self.step)
        self.opt.step()
        self.step += 1
        return {k: float(v) for k, v in losses.items()}

    @torch.no_grad()
    def validate(self) -> dict[str, float]:
        if self.val_sampler is None:
            return {}
        self.model.eval()
        l1s, inf = [], []
        for b in self.val_sampler.fixed(32):
            t = to_tensors(b, self.device)
            with self._autocast():
                pred, mu, logvar = self.model(
                    t["images"], t["proprio"], t["torque"], t["actions"], t["is_pad"], t["noise"]
                )
                prior, _, _ = self.model(t["images"], t["proprio"], t["torque"])
            assert mu is not None and logvar is not None
            l1s.append(float(act_loss(pred.float(), t["actions"], t["is_pad"], mu, logvar, 0.0)["l1"]))
            valid = (~t["is_pad"]).unsqueeze(-1).float()
            inf.append(float(((prior.float() - t["actions"]).abs() * valid).mean()))
        return {"val_l1": float(np.mean(l1s)), "val_l1_prior": float(np.mean(inf))}

    # -- run -----------------------------------------------------------------------------------

    def save(self) -> Path:
        path = self.run_dir / "checkpoints" / f"step_{self.step:07d}"
        extra = {"train": self.cfg.to_json(), "world_size": self.dist.world}
        ckpt_mod.save(path, self.model, self.cfg.model, self.stats, self.step, optimizer=self.opt, extra=extra)
        self._write_history()
        return path

    def run(self) -> Path | None:
        from tqdm import tqdm

        cfg = self.cfg
        self.run_dir.mkdir(parents=True, exist_ok=True)
        if self.dist.main:
            (self.run_dir / "train_config.json").write_text(json.dumps(cfg.to_json(), indent=1))
            log.info(
                "training %s on %s: %d train / %d val episodes, %d steps from %d, batch %d x %d processes",
                "ACT+torque" if cfg.model.use_torque else "ACT",
                self.device,
                len(self.train_eps),
                len(self.val_eps),
                cfg.steps,
                self.step,
                cfg.batch // self.dist.world,
                self.dist.world,
            )
        last: Path | None = None
        bar = tqdm(total=cfg.steps, initial=self.step, disable=not self.dist.main, desc="train", unit="step")
        t0, n0 = time.perf_counter(), self.step
        while self.step < cfg.steps:
            row: dict[str, float] = {"step": float(self.step + 1), **self.train_step()}
            if self.step % cfg.val_every == 0 or self.step == cfg.steps:
                row.update(self.validate())
            self.history.append(row)
            bar.update(1)
            bar.set_postfix(loss=f"{row['loss']:.3f}", l1=f"{row['l1']:.3f}")
            if self.dist.main and (self.step % cfg.ckpt_every == 0 or self.step == cfg.steps):
                last = self.save()
        bar.close()
        if self.dist.main:
            rate = (self.step - n0) * cfg.batch / max(time.perf_counter() - t0, 1e-9)
            log.info("training done at step %d (%.1f samples/s); checkpoint %s", self.step, rate, last)
            self._write_history()
        if self.dist.world > 1:
            import torch.distributed as dist

            dist.barrier()
        return last

    # -- curves ---------------------------------------------------------------------------------

    def _read_history(self) -> list[dict[str, float]]:
        p = self.run_dir / "loss.csv"
        if not p.is_file():
            return []
        with p.open() as f:
            rows = [{k: float(v) for k, v in r.items() if v != ""} for r in csv.DictReader(f)]
        return [r for r in rows if r["step"] <= self.step]

    def _write_history(self) -> None:
        if not self.dist.main or not self.history:
            return
        cols = ["step", "loss", "l1", "kl", "val_l1", "val_l1_prior"]
        with (self.run_dir / "loss.csv").open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=cols, extrasaction="ignore")
            w.writeheader()
            for r in self.history:
                w.writerow({k: r.get(k, "") for k in cols})
        plot_curves(self.history, self.run_dir / "loss.png")


def plot_curves(history: list[dict[str, float]], path: Path) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # plots are optional ([plots] extra); the CSV is always written
        return
    steps = [r["step"] for r in history]
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(steps, [r["l1"] for r in history], label="train L1", lw=1)
    ax.plot(steps, [r["loss"] for r in history], label="train loss (L1 + w KL)", lw=1, alpha=0.6)
    vals = [(r["step"], r["val_l1_prior"]) for r in history if "val_l1_prior" in r]
    if vals:
        ax.plot(*zip(*vals, strict=True), "o-", label="val L1 (z = 0, as deployed)")
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("loss (normalised units)")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def dump_gradients(trainer: Trainer, path: Path) -> None:
    """The gradients of step 0 (all-reduced under DDP), for checking a distributed setup against one process."""
    from safetensors.torch import save_file

    trainer.gradients(0)
    if trainer.dist.main:
        grads = {
            n: p.grad.detach().cpu().contiguous() for n, p in trainer.model.named_parameters() if p.grad is not None
        }
        save_file(grads, str(path))


def model_config_from_args(preset: str, overrides: dict[str, Any]) -> ActConfig:
    base = PRESETS[preset]
    return replace(base, **{k: v for k, v in overrides.items() if v is not None})
