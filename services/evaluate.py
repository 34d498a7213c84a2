"""Closed-loop evaluation of a trained policy on a simulated task: tab:simulation's S and r.

``tripilot eval`` starts the task stack of ``tripilot collect`` (router, MuJoCo robot on the task scene, a
station moved by virtual hands) plus the policy service on the checkpoint, each its own process on
loopback, so the policy drives the robot over Zenoh exactly as it would from another host. Per rollout:

1. the hands bring the arms home in TELEOP, as between demonstrations;
2. the cube is re-randomised from the rollout's seed (``--seed``, default 100000: not a training seed);
3. the robot is switched to POLICY through its mode queryable: the policy's chunks are executed at 50 Hz
   through the same clamps and watchdog as teleoperation;
4. for the task's horizon the staged reward r_t (docs/tasks.md) is read at 50 Hz; the rollout succeeds
   when r_t reaches 4, and its cumulative reward is the sum of r_t;
5. the robot is put in HOLD, the leaders are brought to the followers' pose and TELEOP is engaged again.

    tripilot eval --task cube_transfer --checkpoint runs/ct --rollouts 50 --out runs/ct/eval

Writes OUT/eval.json, OUT/report.md and OUT/eval.png (reward traces and the success rate).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from tripilot.shared import keys
from tripilot.shared import messages as m
from tripilot.shared.errors import ConfigError, TransportError, TripilotError
from tripilot.shared.runtime import install_stop_signals, setup_logging
from tripilot.shared.transport import Node, ZenohConfig

from .collect import RATE_HZ, VirtualHands, go_home, reset_task, task_stack
from .policy.service import ENGINE_NAMES

log = logging.getLogger("tripilot.eval")

#: The policy service's observation budgets on a small host (frames software-rendered beside everything else).
_POLICY_BUDGETS = ("--set", "max_obs_age_ms=300", "--set", "max_frame_skew_ms=400")

#: The paper's tab:simulation (success rate S), for the report.
PAPER_SUCCESS: dict[str, dict[str, float]] = {
    "cube_transfer": {"ACT": 0.22, "ACT + torque": 0.50},
    "cube_pick_place": {"ACT": 0.28, "ACT + torque": 0.36},
}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--task", default="cube_transfer", help="task (cube_transfer, cube_pick_place)")
    p.add_argument("--checkpoint", required=True, metavar="DIR", help="checkpoint, or a run directory (its newest)")
    p.add_argument("--rollouts", type=int, default=50, help="closed-loop rollouts (default: 50)")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="where eval.json, report.md, eval.png go")
    p.add_argument("--seed", type=int, default=100_000, help="rollout k resets the cube from seed + k")
    p.add_argument("--horizon", type=float, help="seconds per rollout (default: the task's horizon)")
    p.add_argument(
        "--engine",
        default="onnx",
        choices=ENGINE_NAMES,
        help="the policy service's inference engine (default: onnx, the fastest on CPU here)",
    )
    p.add_argument("--camera-hz", type=float, metavar="HZ", help="camera rate (default: as tripilot collect)")
    p.add_argument("--robot-id", default="eval", help="robot id of the local stack (default: eval)")
    p.add_argument("--log-dir", type=Path, help="each service's log (default: a temporary folder)")


@dataclass
class Rollout:
    seed: int
    cube: tuple[float, float, float]
    success: bool
    max_reward: int
    cumulative_reward: int
    steps: int
    rewards: list[int]
    policy_holds: int  # times the robot left POLICY by itself (policy stale, watchdog, fault)
    policy_s: float  # time the robot spent in POLICY


def _ask_mode(node: Node, mode: str, reason: str) -> m.ModeReply:
    req = m.ModeRequest(header=node.header_stamper(m.ModeRequest)(), mode=mode, reason=reason)  # type: ignore[arg-type]
    return node.request(keys.MODE.key(node.robot_id), req, m.ModeReply, timeout_s=5.0)


def _engage(hands: VirtualHands, mode: str, timeout_s: float) -> None:
    """Ask for ``mode`` until the robot takes it, holding the hands still meanwhile."""
    deadline = time.monotonic() + timeout_s
    last = ""
    while time.monotonic() < deadline:
        reply = _ask_mode(hands.node, mode, "tripilot eval")
        if reply.ok and reply.mode == mode:
            return
        last = reply.detail
        for _ in range(round(0.5 * RATE_HZ)):
            hands.send(hands.q, hands.g)
    raise TripilotError(f"eval: the robot did not enter {mode} within {timeout_s:.0f} s: {last}")


def _align_leaders(hands: VirtualHands) -> None:
    """After a rollout: bring the leaders to where the followers are, so TELEOP may engage again."""
    rec = hands.state.fresh(1.0)
    if rec is None:
        raise TripilotError("eval: no robot state")
    q = np.asarray(rec.msg.arm_q_rad, dtype=np.float64)
    hands.reset_correction()
    hands.move(q, np.asarray(rec.msg.gripper_m, dtype=np.float64), 1.0)
    _engage(hands, "TELEOP", 30.0)


def rollout(hands: VirtualHands, seed: int, horizon_s: float) -> Rollout:
    go_home(hands)
    cube = reset_task(hands.node, seed)
    for _ in range(round(0.3 * RATE_HZ)):
        hands.send(hands.q, hands.g)
    _engage(hands, "POLICY", 30.0)
    rewards: list[int] = []
    holds, in_policy, ticks_in_policy = 0, True, 0
    for _ in range(round(horizon_s * RATE_HZ)):
        hands.send(hands.q, hands.g)  # the hands keep still; the robot follows the policy
        rec = hands.state.fresh(0.2)
        if rec is None:  # no fresh state this tick (a stalled host): the newest reward stands
            rewards.append(rewards[-1] if rewards else 0)
            continue
        rewards.append(int(rec.msg.task_reward))
        now_policy = rec.msg.mode == "POLICY"
        ticks_in_policy += now_policy
        if in_policy and not now_policy:
            holds += 1
            log.warning("eval: the robot left POLICY: %s (%s)", rec.msg.mode, rec.msg.hold_reason or "no reason")
        in_policy = now_policy
    _ask_mode(hands.node, "HOLD", "tripilot eval: rollout over")
    _align_leaders(hands)
    r = np.asarray(rewards)
    return Rollout(
        seed=seed,
        cube=tuple(round(v, 4) for v in cube),  # type: ignore[arg-type]
        success=bool((r >= 4).any()),
        max_reward=int(r.max(initial=0)),
        cumulative_reward=int(r.sum()),
        steps=len(rewards),
        rewards=rewards,
        policy_holds=holds,
        policy_s=ticks_in_policy / RATE_HZ,
    )


def _plot(path: Path, task: str, rollouts: list[Rollout], success: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 3.8), gridspec_kw={"width_ratios": [3, 1]})
    for r in rollouts:
        t = np.arange(len(r.rewards)) / RATE_HZ
        a.step(t, r.rewards, where="post", alpha=0.45, color="tab:green" if r.success else "tab:red")
    a.set(xlabel="time in the rollout (s)", ylabel="staged reward r_t", title=f"{task}: {len(rollouts)} rollouts")
    a.set_yticks(range(5))
    names = ["ours", *PAPER_SUCCESS.get(task, {})]
    values = [success, *PAPER_SUCCESS.get(task, {}).values()]
    b.bar(names, values, color=["tab:blue"] + ["0.7"] * (len(names) - 1))
    b.set(ylim=(0, 1), ylabel="success rate S", title="S (paper: grey)")
    b.tick_params(axis="x", rotation=30)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    setup_logging("INFO")
    from tripilot.services.robot.sim_tasks import get_task

    task = get_task(args.task)
    if args.rollouts < 1:
        raise ConfigError(f"--rollouts must be at least 1, got {args.rollouts}")
    horizon = args.horizon if args.horizon is not None else task.horizon_s
    if horizon <= 0:
        raise ConfigError(f"--horizon must be positive, got {horizon}")
    ckpt = Path(args.checkpoint)
    if not ckpt.exists():
        raise ConfigError(f"--checkpoint {ckpt}: no such directory")
    stop = threading.Event()
    install_stop_signals(stop)
    # The station only brings the arms home between rollouts: it must not ask for TELEOP by itself, or it
    # could take the robot out of POLICY. The freshness budgets are a small host's: a chunk covers 1 s, and
    # with the cameras software-rendered beside everything else, frames come late.
    stack = task_stack(
        task.scene,
        args.robot_id,
        args.log_dir,
        args.camera_hz,
        extra={
            "station": ["--set", "auto_engage=false"],
            "robot": ["--set", "policy.freshness_ms=1000", "--set", "policy.max_latency_ms=1000"],
        },
    )
    rollouts: list[Rollout] = []
    node: Node | None = None
    bar = None
    model = ""
    try:
        stack.start()
        net = ["--connect", stack.endpoint, "--robot-id", args.robot_id]
        stack._spawn(
            "policy",
            [
                "policy",
                *net,
                "--checkpoint",
                str(ckpt),
                "--set",
                "threads=1",
                "--set",
                f"engine={args.engine}",
                *_POLICY_BUDGETS,
            ],
        )
        node = Node("eval", args.robot_id, ZenohConfig(connect=(stack.endpoint,), connect_timeout_s=30.0), stop=stop)
        stack.wait_ready(node)
        chunks = node.latest(keys.POLICY_CHUNK, m.ActionChunk)
        hands = VirtualHands(node, stop)
        hands.hold_until(lambda s: s.task_reward >= 0, 60.0, "the robot reporting its task")
        _engage(hands, "TELEOP", 60.0)
        deadline = time.monotonic() + 180.0
        while chunks.get() is None:
            stack._check_children()
            if time.monotonic() > deadline:
                raise TripilotError("eval: the policy service published no chunk within 180 s")
            hands.send(hands.q, hands.g)
        model = chunks.get().msg.model  # type: ignore[union-attr]
        if sys.stderr.isatty():
            from tqdm import tqdm

            bar = tqdm(total=args.rollouts, unit="rollout", desc=f"eval {args.task}")
        for k in range(args.rollouts):
            stack._check_children()
            r = rollout(hands, args.seed + k, horizon)
            rollouts.append(r)
            log.info(
                "eval: rollout %d/%d (seed %d): max reward %d, cumulative %d%s",
                k + 1,
                args.rollouts,
                r.seed,
                r.max_reward,
                r.cumulative_reward,
                ", SUCCESS" if r.success else "",
            )
            if bar is not None:
                bar.update(1)
                bar.set_postfix(S=f"{sum(x.success for x in rollouts) / len(rollouts):.0%}")
    except KeyboardInterrupt:
        log.warning("eval: interrupted after %d rollouts", len(rollouts))
    except (TripilotError, TransportError) as exc:
        print(f"tripilot eval: {exc}; service logs in {stack.log_dir}", file=sys.stderr)
        return 3
    finally:
        if bar is not None:
            bar.close()
        if node is not None:
            node.close()
        stack.shutdown()
    if not rollouts:
        print("tripilot eval: no rollout finished", file=sys.stderr)
        return 1
    return _report(args, task.name, horizon, model, rollouts)


def _report(args: argparse.Namespace, task: str, horizon: float, model: str, rollouts: list[Rollout]) -> int:
    n = len(rollouts)
    success = sum(r.success for r in rollouts) / n
    r_avg = float(np.mean([r.cumulative_reward for r in rollouts]))
    args.out.mkdir(parents=True, exist_ok=True)
    result = {
        "task": task,
        "checkpoint": str(args.checkpoint),
        "model": model,
        "rollouts": n,
        "horizon_s": horizon,
        "success_rate": success,
        "r_avg": r_avg,
        "max_reward_histogram": {str(k): sum(r.max_reward == k for r in rollouts) for k in range(5)},
        "paper_success_rate": PAPER_SUCCESS.get(task, {}),
        "per_rollout": [asdict(r) for r in rollouts],
    }
    (args.out / "eval.json").write_text(json.dumps(result, indent=2))
    _plot(args.out / "eval.png", task, rollouts, success)
    paper = PAPER_SUCCESS.get(task, {})
    lines = [
        f"# {task}: {n} closed-loop rollouts of {args.checkpoint}",
        "",
        "| | S | r (avg cumulative) |",
        "|---|---|---|",
        f"| this checkpoint | {success:.0%} ({sum(r.success for r in rollouts)}/{n}) | {r_avg:.1f} |",
        *(f"| paper, {name} | {v:.0%} | |" for name, v in paper.items()),
        "",
        f"Highest stage reached: {result['max_reward_histogram']} (rollouts per stage 0-4); horizon {horizon:.0f} s "
        f"at {RATE_HZ:.0f} Hz; model {model or 'unnamed'}.",
        "",
        "![rollouts](eval.png)",
    ]
    (args.out / "report.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines[: 5 + len(paper)]), flush=True)
    print(f"(JSON, report and plot in {args.out})", flush=True)
    return 0
