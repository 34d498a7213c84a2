"""Train torque-augmented ACT on recorded demonstrations.

Reads the recorder's native episodes (DIR/episode_*.hdf5) or a LeRobotDataset v3 folder. Defaults are the
paper's (tab:app_act_hyper, tab:app_train); `--preset reduced` is the configuration that keeps 10 Hz on a
2-core CPU. Writes OUT/checkpoints/step_*/ (safetensors + JSON), OUT/loss.csv and OUT/loss.png.

    tripilot train --data demos/cube_transfer --out runs/ct --preset reduced --steps 3000
    tripilot train --data demos/ct --out runs/ct --resume                # continue exactly
    tripilot train --data demos/ct --no-torque --out runs/ct_plain       # the plain-ACT ablation
    torchrun --nproc-per-node 4 -m tripilot.services.cli train --data demos/ct --out runs/ct   # DDP
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import Any

from tripilot.shared.errors import ConfigError

log = logging.getLogger(__name__)


def _hw(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"image size {text!r} must be HxW, e.g. 224x224") from None
    return h, w


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", action="append", required=True, metavar="DIR", help="dataset folder (repeatable)")
    p.add_argument("--out", required=True, metavar="DIR", help="run directory (checkpoints, loss.csv, loss.png)")
    p.add_argument("--co-train", default="", metavar="DIR", help="second dataset for co-training (BasketPack)")
    p.add_argument("--co-train-weight", type=float, default=0.5, help="fraction of samples from --co-train")
    m = p.add_argument_group("model (preset, then overrides)")
    m.add_argument("--preset", choices=("paper", "reduced", "tiny"), default="paper", help="network size")
    m.add_argument("--no-torque", action="store_true", help="plain ACT (the ablation): no torque tokens")
    m.add_argument("--chunk", type=int, help="action chunk length in 50 Hz steps (paper: 30 to 100)")
    m.add_argument("--image-size", type=_hw, metavar="HxW", help="model input size (paper: 224x224)")
    m.add_argument("--hidden-dim", type=int)
    m.add_argument("--dec-layers", type=int, help="decoder layers (paper: 7); every one reaches the output")
    m.add_argument("--enc-layers", type=int)
    m.add_argument("--kl-weight", type=float)
    m.add_argument("--dropout", type=float, help="transformer dropout (paper: 0.1)")
    m.add_argument(
        "--backbone-weights",
        default="",
        metavar="FILE",
        help="torchvision ResNet-18 ImageNet weights (.pth or .safetensors); default random init",
    )
    t = p.add_argument_group("optimisation (tab:app_train defaults)")
    t.add_argument("--steps", type=int, default=20000)
    t.add_argument("--batch", type=int, default=32, help="global batch (split across DDP processes)")
    t.add_argument("--lr", type=float, default=1e-5)
    t.add_argument("--backbone-lr", type=float, default=1e-5)
    t.add_argument("--weight-decay", type=float, default=1e-4)
    t.add_argument("--val-fraction", type=float, default=0.1, help="fraction of episodes held out")
    t.add_argument("--val-every", type=int, default=500)
    t.add_argument("--ckpt-every", type=int, default=1000)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--device", default="auto", help="auto (CUDA if present), cpu, cuda, cuda:N")
    t.add_argument("--no-amp", action="store_true", help="no bf16 autocast on CUDA")
    t.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    t.add_argument("--resume", action="store_true", help="continue exactly from the newest checkpoint in --out")
    t.add_argument("--dump-grads", metavar="FILE", help="write step 0's gradients (safetensors) and exit")


def config_from_args(args: argparse.Namespace) -> Any:
    from .model import PRESETS
    from .train import TrainConfig, model_config_from_args

    overrides: dict[str, Any] = {
        "chunk": args.chunk,
        "image_hw": args.image_size,
        "hidden_dim": args.hidden_dim,
        "dec_layers": args.dec_layers,
        "enc_layers": args.enc_layers,
        "kl_weight": args.kl_weight,
        "dropout": args.dropout,
    }
    if args.no_torque:
        overrides["use_torque"] = False
    mcfg = model_config_from_args(args.preset, overrides)
    if args.resume:
        from . import checkpoint

        newest = checkpoint.latest(Path(args.out))
        if newest is not None:  # the run's own model config wins; flags may not silently change it
            saved = checkpoint.load(newest).model_cfg
            if saved != mcfg and mcfg != PRESETS[args.preset]:
                raise ConfigError(f"--resume: model flags differ from the checkpoint's config ({newest})")
            mcfg = saved
    try:
        mcfg.validate()
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    if not 0.0 <= args.co_train_weight <= 1.0:
        raise ConfigError(f"--co-train-weight {args.co_train_weight} must be within 0..1")
    return TrainConfig(
        data=tuple(args.data),
        out=args.out,
        model=mcfg,
        co_train=args.co_train,
        co_train_weight=args.co_train_weight,
        steps=args.steps,
        batch=args.batch,
        lr=args.lr,
        backbone_lr=args.backbone_lr,
        weight_decay=args.weight_decay,
        val_fraction=args.val_fraction,
        val_every=args.val_every,
        ckpt_every=args.ckpt_every,
        seed=args.seed,
        device=args.device,
        amp=not args.no_amp,
        backbone_weights=args.backbone_weights,
        resume=args.resume,
        threads=args.threads,
    )


def run(args: argparse.Namespace) -> int:
    from tripilot.shared.runtime import setup_logging

    setup_logging("INFO")
    from .data import DatasetError
    from .train import Trainer, dump_gradients

    cfg = config_from_args(args)
    try:
        trainer = Trainer(cfg)
        if args.dump_grads:
            dump_gradients(trainer, Path(args.dump_grads))
            return 0
        trainer.run()
    except (DatasetError, FileNotFoundError, ValueError) as exc:
        raise ConfigError(str(exc)) from None
    return 0
