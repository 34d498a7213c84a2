"""The paper's policy protocol in one command: demonstrations, ACT and ACT + torque, closed-loop evaluation.

For each task: ``tripilot collect`` (skipped when the dataset already holds enough successful episodes),
``tripilot train`` twice on the same demonstrations (plain ACT with ``--no-torque``, and ACT + torque),
``tripilot eval`` of both on the same rollout seeds, then a table beside the paper's tab:simulation:

    tripilot protocol --out runs/protocol                                  # the paper's: 100 demos, 50 rollouts
    tripilot protocol --out runs/small --tasks cube_transfer --episodes 30 --rollouts 20 \\
        --preset reduced --steps 4000 --batch 16 --lr 1e-4 --backbone-lr 1e-4      # a 2-core CPU

Every step is its own ``tripilot`` process, so a step that fails names its log; the finished steps are
kept and a rerun continues where the last one stopped (``--resume`` for the training runs). Writes
OUT/protocol.json and OUT/protocol.md.
"""

from __future__ import annotations

import argparse
import json
import logging
import subprocess
import sys
from pathlib import Path

from tripilot.shared.errors import ConfigError, TripilotError
from tripilot.shared.runtime import setup_logging

from .evaluate import PAPER_SUCCESS
from .policy.demonstrators import DEMONSTRATORS

log = logging.getLogger("tripilot.protocol")

VARIANTS = {"ACT": ["--no-torque"], "ACT + torque": []}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="datasets, runs, evaluations, the table")
    p.add_argument(
        "--tasks", default=",".join(DEMONSTRATORS), help=f"comma-separated (default: {','.join(DEMONSTRATORS)})"
    )
    p.add_argument("--episodes", type=int, default=100, help="demonstrations per task (default: 100, the paper's)")
    p.add_argument("--rollouts", type=int, default=50, help="evaluation rollouts per policy (default: 50)")
    p.add_argument("--preset", choices=("paper", "reduced", "tiny"), default="paper", help="network size")
    p.add_argument("--steps", type=int, default=20000, help="training steps per policy")
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--lr", type=float, default=1e-5)
    p.add_argument("--backbone-lr", type=float, default=1e-5)
    p.add_argument("--train-arg", action="append", default=[], metavar="ARG", help="more `tripilot train` args")
    p.add_argument("--engine", default="onnx", help="the policy service's inference engine during eval")


def _run(argv: list[str], log_path: Path) -> None:
    log_path.parent.mkdir(parents=True, exist_ok=True)
    log.info("protocol: tripilot %s (log %s)", " ".join(argv), log_path)
    with open(log_path, "w") as f:
        code = subprocess.call(
            [sys.executable, "-m", "tripilot.services.cli", *argv], stdout=f, stderr=subprocess.STDOUT
        )
    if code != 0:
        tail = log_path.read_text(errors="replace").strip().splitlines()[-12:]
        raise TripilotError(f"`tripilot {argv[0]}` exited with {code}; last lines of {log_path}:\n" + "\n".join(tail))


def _saved(dataset: Path) -> int:
    report = dataset / "collect.json"
    return int(json.loads(report.read_text())["saved"]) if report.exists() else 0


def run(args: argparse.Namespace) -> int:
    setup_logging("INFO")
    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    unknown = [t for t in tasks if t not in DEMONSTRATORS]
    if unknown or not tasks:
        raise ConfigError(f"--tasks: no demonstrator for {unknown or 'nothing'}; tasks: {', '.join(DEMONSTRATORS)}")
    out: Path = args.out
    results: dict[str, dict[str, dict[str, float]]] = {}
    try:
        for task in tasks:
            data = out / task / "demos"
            if _saved(data) < args.episodes:
                _run(
                    ["collect", "--task", task, "--episodes", str(args.episodes), "--out", str(data)],
                    out / task / "collect.log",
                )
            results[task] = {}
            for name, flags in VARIANTS.items():
                slug = "act_torque" if not flags else "act"
                run_dir = out / task / slug
                train = ["train", "--data", str(data), "--out", str(run_dir), "--preset", args.preset]
                train += ["--steps", str(args.steps), "--batch", str(args.batch), "--lr", str(args.lr)]
                train += ["--backbone-lr", str(args.backbone_lr), *flags, *args.train_arg]
                if (run_dir / "checkpoints").exists():
                    train.append("--resume")
                _run(train, out / task / f"train_{slug}.log")
                ev = out / task / f"eval_{slug}"
                _run(
                    [
                        "eval",
                        "--task",
                        task,
                        "--checkpoint",
                        str(run_dir),
                        "--rollouts",
                        str(args.rollouts),
                        "--out",
                        str(ev),
                        "--engine",
                        args.engine,
                    ],
                    out / task / f"eval_{slug}.log",
                )
                r = json.loads((ev / "eval.json").read_text())
                results[task][name] = {
                    "success_rate": r["success_rate"],
                    "r_avg": r["r_avg"],
                    "rollouts": r["rollouts"],
                }
    except TripilotError as exc:
        print(f"tripilot protocol: {exc}", file=sys.stderr)
        return 3
    lines = [
        f"# Policy protocol: {args.episodes} demonstrations, {args.rollouts} rollouts, preset {args.preset}, "
        f"{args.steps} steps",
        "",
        "| task | policy | S (ours) | r (ours) | S (paper) |",
        "|---|---|---|---|---|",
    ]
    for task, by_name in results.items():
        for name, r in by_name.items():
            paper = PAPER_SUCCESS.get(task, {}).get(name)
            paper_s = "" if paper is None else f"{paper:.0%}"
            lines.append(f"| {task} | {name} | {r['success_rate']:.0%} | {r['r_avg']:.1f} | {paper_s} |")
    (out / "protocol.json").write_text(
        json.dumps({"args": {k: str(v) for k, v in vars(args).items()}, "results": results}, indent=2)
    )
    (out / "protocol.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines), flush=True)
    return 0
