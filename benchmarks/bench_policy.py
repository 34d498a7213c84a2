"""ACT inference latency per chunk, training samples/s, and the robot-side executor's cost per 50 Hz tick.

Sections:

1. **Inference** (3 cameras, random weights; the time does not depend on the values): the full predict path
   (JPEG decode + resize, normalisation, network, de-normalisation) per chunk, p50/p99, for every engine in
   ``services/policy/infer.py`` and each configuration. Baseline: ``eager`` of the same configuration in the
   same run. Goal: p99 under 100 ms (10 Hz) on this host.
2. **Training**: samples/s of ``Trainer.train_step`` on synthetic native episodes.
3. **Executor**: ``ChunkExecutor.action`` per 50 Hz tick with 10 overlapping 50-step chunks (a 10 Hz policy
   and 1 s chunks), against the bare loop overhead of calling a no-op. Goal: well under 1 ms.

    python benchmarks/bench_policy.py                          # paper + reduced config, every engine
    python benchmarks/bench_policy.py --configs reduced --engines inference onnx --calls 30
    python benchmarks/bench_policy.py --device cuda            # on a GPU host
"""

from __future__ import annotations

import argparse
import io
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import pct, row, verdict

from tripilot.services.policy.infer import ENGINES, Observation, Predictor
from tripilot.services.policy.model import ACT, PRESETS
from tripilot.services.policy.stats import Stat, Stats
from tripilot.services.robot.policy_executor import ChunkExecutor, PolicyExecConfig


def _stats() -> Stats:
    return Stats(
        proprio=Stat(np.zeros(17), np.ones(17)),
        torque=Stat(np.zeros(14), np.ones(14)),
        action=Stat(np.zeros(17), np.ones(17)),
        n_frames=1,
    )


def _observation(hw: tuple[int, int] = (224, 224)) -> Observation:
    from PIL import Image

    rng = np.random.default_rng(0)
    jpeg = {}
    for cam in ("head", "left_wrist", "right_wrist"):
        buf = io.BytesIO()
        Image.fromarray(rng.integers(0, 255, (*hw, 3), dtype=np.uint8)).save(buf, format="JPEG", quality=80)
        jpeg[cam] = buf.getvalue()
    return Observation(jpeg=jpeg, qpos=np.zeros(14), base_velocity=np.zeros(3), effort=np.zeros(14))


def bench_inference(configs: list[str], engines: list[str], calls: int, device: str) -> None:
    print(f"\n[1] inference per chunk, 3 cameras, device {device}, torch threads {torch.get_num_threads()}")
    obs = _observation()
    for name in configs:
        cfg = PRESETS[name]
        print(
            f"  config {name}: image {cfg.image_hw[0]}x{cfg.image_hw[1]}, hidden {cfg.hidden_dim}, "
            f"ff {cfg.ff_dim}, layers {cfg.enc_layers}/{cfg.dec_layers}, chunk {cfg.chunk}, "
            f"backbone width {cfg.backbone_width}"
        )
        base_p50 = None
        for engine in engines:
            torch.manual_seed(0)
            try:
                pred = Predictor(ACT(cfg), _stats(), engine, device)
                for _ in range(3 if engine != "compile" else 5):  # warm-up (compile: the first calls compile)
                    pred.predict(obs)
                times = [pred.time_once(obs) for _ in range(calls)]
            except Exception as exc:  # an engine unavailable here is reported, not fatal
                print(f"  {engine:<12s} unavailable: {type(exc).__name__}: {str(exc)[:120]}")
                continue
            p50, p99 = pct(times, 50, 99)
            base_p50 = base_p50 or p50
            print(row(f"{name}/{engine}", times) + f"   x{base_p50 / p50:4.2f} vs eager   10 Hz: {verdict(p99 < 100)}")


def bench_training(steps: int) -> None:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from tests.episode_fixture import write_dataset
    from tripilot.services.policy.train import TrainConfig, Trainer

    print("\n[2] training samples/s (synthetic native episodes, CPU)")
    with tempfile.TemporaryDirectory() as tmp:
        demos = write_dataset(Path(tmp) / "demos", episodes=4, n=60, hw=(96, 128))
        for name, batch in (("tiny", 8), ("reduced", 8)):
            model = replace(PRESETS[name], image_hw=PRESETS[name].image_hw)
            cfg = TrainConfig(
                data=(str(demos),),
                out=str(Path(tmp) / name),
                model=model,
                steps=steps,
                batch=batch,
                val_fraction=0.0,
                device="cpu",
                ckpt_every=10**9,
                val_every=10**9,
            )
            tr = Trainer(cfg)
            tr.train_step()  # warm-up
            t0 = time.perf_counter()
            for _ in range(steps):
                tr.train_step()
            dt = time.perf_counter() - t0
            print(f"  {name:<10s} batch {batch}: {steps * batch / dt:8.1f} samples/s  ({dt / steps * 1e3:.0f} ms/step)")


def bench_executor(ticks: int) -> None:
    print("\n[3] executor per 50 Hz tick (10 overlapping 50-step chunks)")
    ex = ChunkExecutor(PolicyExecConfig(freshness_ms=1e3, max_latency_ms=1e3))
    rng = np.random.default_rng(0)
    t = 0.0
    times, bare = [], []
    for i in range(ticks):
        now = 1.0 + i * 0.02
        if i % 5 == 0:
            ex.add(rng.standard_normal((50, 17)), t_obs_s=now - 0.03, dt_s=0.02, now_s=now)
        t0 = time.perf_counter_ns()
        ex.action(now)
        times.append((time.perf_counter_ns() - t0) * 1e-3)
        t0 = time.perf_counter_ns()
        (lambda _n: None)(now)
        bare.append((time.perf_counter_ns() - t0) * 1e-3)
        t += 0.02
    print(row("ChunkExecutor.action", times, "us"))
    print(row("baseline: a no-op call", bare, "us"))
    print(f"  goal < 1000 us at p99: {verdict(pct(times, 99)[0] < 1000)}")


def bench_lerobot(calls: int) -> None:
    """LeRobot's ACT at the paper's size beside ours, same inputs, same run (opt-in: ``--lerobot``)."""
    print("\n[4] LeRobot ACT vs ours, paper configuration, 3 cameras 224x224, CPU, inference mode")
    try:
        from lerobot.configs.types import FeatureType, PolicyFeature
        from lerobot.policies.act.configuration_act import ACTConfig
        from lerobot.policies.act.modeling_act import ACTPolicy
    except Exception as exc:  # not installed, or its torchvision import fails beside this CPU torch
        print(f"  LeRobot ACT unavailable here: {type(exc).__name__}: {str(exc)[:160]}")
        print("  (install lerobot where a torchvision build matches the installed torch, then rerun)")
        return
    cams = ("head", "left_wrist", "right_wrist")
    feats = {f"observation.images.{c}": PolicyFeature(type=FeatureType.VISUAL, shape=(3, 224, 224)) for c in cams}
    feats["observation.state"] = PolicyFeature(type=FeatureType.STATE, shape=(17,))
    lcfg = ACTConfig(
        input_features=feats,
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(17,))},
        chunk_size=50,
        n_action_steps=50,
        dim_model=512,
        n_heads=8,
        dim_feedforward=3200,
        n_encoder_layers=4,
        n_decoder_layers=7,
        latent_dim=32,
        pretrained_backbone_weights=None,
    )
    theirs = ACTPolicy(lcfg).eval()
    batch = {k: torch.rand(1, *f.shape) for k, f in feats.items()}
    ours = ACT(PRESETS["paper"]).eval()
    images, proprio, torque = torch.rand(1, 3, 3, 224, 224), torch.rand(1, 17), torch.rand(1, 14)

    def timed(fn: object) -> list[float]:
        out = []
        with torch.inference_mode():
            for i in range(calls + 2):
                t0 = time.perf_counter()
                fn()  # type: ignore[operator]
                if i >= 2:
                    out.append((time.perf_counter() - t0) * 1e3)
        return out

    t_theirs = timed(lambda: theirs.predict_action_chunk(batch))
    t_ours = timed(lambda: ours(images, proprio, torque))
    print(row("LeRobot ACTPolicy.predict_action_chunk", t_theirs))
    print(row("ours: ACT forward at inference (torque tokens on)", t_ours))
    print(f"  ratio of medians, LeRobot / ours: {pct(t_theirs, 50)[0] / pct(t_ours, 50)[0]:.2f}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--configs", nargs="+", default=["paper", "reduced"], choices=list(PRESETS))
    ap.add_argument("--engines", nargs="+", default=list(ENGINES), choices=list(ENGINES))
    ap.add_argument("--calls", type=int, default=20)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--train-steps", type=int, default=5)
    ap.add_argument("--skip", nargs="*", default=[], choices=["inference", "training", "executor"])
    ap.add_argument("--lerobot", action="store_true", help="also time LeRobot's ACT at the same size (heavy)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if "inference" not in args.skip:
        bench_inference(args.configs, args.engines, args.calls, args.device)
    if "training" not in args.skip:
        bench_training(args.train_steps)
    if "executor" not in args.skip:
        bench_executor(2000)
    if args.lerobot:
        bench_lerobot(args.calls)
    return 0


if __name__ == "__main__":
    sys.exit(main())
