"""Scripted demonstrations of a simulated policy task, recorded through the whole stack.

``tripilot collect`` starts a router, the MuJoCo robot on the task's scene, a station whose simulated leader
arms are moved by a virtual operator, and the recorder, each its own process on loopback (as ``tripilot
demo`` does). It then plays the task's scripted demonstrator (``services/policy/demonstrators.py``) into
the station's operator input, so every demonstration goes leader arms -> station -> robot -> recorder, and
the recorded efforts are the followers' own. Per episode:

1. the hands bring the leaders back to the home pose, grippers open (not recorded);
2. the robot's ``task`` queryable re-randomises the cube from the episode's seed, puts the base back at its
   start pose and reports the cube's pose;
3. the recorder starts; the demonstrator's plan for that pose plays at 50 Hz (the hands' leader targets and,
   where the plan moves the base, the foot's pedal target);
4. the episode succeeded if the staged reward (published with the robot's state) reached 4; the recorder
   saves it marked with that outcome (a failed one is discarded unless ``--keep-failed``).

    tripilot collect --task cube_transfer --episodes 50 --out demos/cube_transfer
    tripilot train --data demos/cube_transfer --out runs/ct --preset reduced

It prints the demonstrator's own success rate and writes ``OUT/collect.json``.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tripilot.shared import description as desc
from tripilot.shared import keys
from tripilot.shared import messages as m
from tripilot.shared.errors import ConfigError, TransportError, TripilotError
from tripilot.shared.feedback.pedal import PedalCueConfig, foot_target
from tripilot.shared.runtime import install_stop_signals, setup_logging
from tripilot.shared.transport import Node, ZenohConfig

from . import demo as demo_mod
from .policy.demonstrators import DEMONSTRATORS, OPEN_M, Plan, base_reached, base_twist, get_demonstrator
from .recorder.record_cli import Client as RecorderClient
from .recorder.record_cli import _saved_after
from .station.sim_devices import SimPedalConfig

log = logging.getLogger("tripilot.collect")

RATE_HZ = 50.0
HOME_Q = np.zeros(12)  # where the robot and the simulated leaders start (every joint at 0)
HOME_TOL_RAD = 0.03
CORRECT_PER_S = 4.0  # the hands' integral correction of the followers' error, per second ...
CORRECT_MAX_RAD = 0.25  # ... and its bound per joint
ALIGN_AFTER_S = 0.3  # a robot not following this long: the hands bring the leaders to the followers' pose
SETTLE_S = 1.0  # keep the plan's last pose this long after it ends before judging the episode
SETTLE_TOL_RAD = 0.015  # a settling waypoint is reached when every follower joint is this close ...
SETTLE_MAX_S = 1.5  # ... or after waiting this long
RESYNC_TOL_RAD = 0.03  # after a hold, the plan goes on once the followers are this close to its pose ...
RESYNC_MAX_S = 10.0  # ... or after this long
BASE_SETTLE_MAX_S = 5.0  # a base waypoint waits this long at most for the base (the pedal cue may slow it)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--task", default="cube_transfer", help=f"task ({', '.join(DEMONSTRATORS)})")
    p.add_argument("--episodes", type=int, default=10, help="demonstrations to attempt (default: 10)")
    p.add_argument("--out", type=Path, required=True, metavar="DATASET", help="dataset folder (created if missing)")
    p.add_argument("--seed", type=int, default=0, help="episode k resets the cube from seed + k (default: 0)")
    p.add_argument("--keep-failed", action="store_true", help="save failed demonstrations too (marked failed)")
    p.add_argument(
        "--pace", type=float, default=1.0, help="stretch the demonstrator's timing (2 = half speed; default: 1)"
    )
    p.add_argument(
        "--camera-hz",
        type=float,
        metavar="HZ",
        help="camera rate (default: 30 Hz, 10 Hz on <= 2 cores; the recorder's camera window follows it)",
    )
    p.add_argument(
        "--channels",
        default="pedal,force,guidance",
        help="station feedback channels on (comma-separated, or 'none'; stored as the episodes' condition)",
    )
    p.add_argument("--robot-id", default="collect", help="robot id of the local stack (default: collect)")
    p.add_argument("--log-dir", type=Path, help="each service's log (default: a temporary folder)")


@dataclass
class EpisodeResult:
    seed: int
    cube: tuple[float, float, float]
    max_reward: int
    success: bool
    saved: bool
    watchdog_events: int
    seconds: float
    path: str = ""


@dataclass
class CollectReport:
    task: str
    episodes: list[EpisodeResult] = field(default_factory=list)

    @property
    def success_rate(self) -> float:
        return sum(e.success for e in self.episodes) / max(1, len(self.episodes))


class VirtualHands:
    """The operator's hands on the simulated leader arms: targets published on the station's operator input."""

    def __init__(self, node: Node, stop: threading.Event) -> None:
        self.node = node
        self.stop = stop
        self._pub = node.publisher(keys.OPERATOR_INPUT)
        self.state = node.latest(keys.ROBOT_STATE, m.RobotState)
        self.q = HOME_Q.copy()
        self.g = np.full(2, OPEN_M)
        self._correction = np.zeros(12)
        self._not_following_since: float | None = None
        self._next = time.monotonic()
        self._pedal_cfg, self._foot_k = PedalCueConfig(), SimPedalConfig().foot_stiffness_nm_per_rad

    def send(self, q: np.ndarray, g: np.ndarray, twist: tuple[float, float, float] | None = None) -> None:
        """Pull the leaders towards ``q`` for one 50 Hz tick, correcting for where the followers really are.

        The hands are springs on the leaders, so gravity and the reflected efforts leave the leaders (and the
        followers that track them) off the intended pose by up to ~0.1 rad at the shoulder. As a person
        watching the arm does, the hands add the integrated error between the intended pose and the
        followers' measured one (gain ``CORRECT_PER_S``, bounded by ``CORRECT_MAX_RAD``).

        While the robot does not follow for longer than ``ALIGN_AFTER_S`` (a hold, a policy driving it), the
        hands bring the leaders to the followers' measured pose instead: the robot resumes TELEOP only with
        the leaders close to the followers (``safety.start_max_deviation_rad``).
        """
        self.q, self.g = np.asarray(q, dtype=np.float64), np.asarray(g, dtype=np.float64)
        rec = self.state.fresh(0.2)
        now = time.monotonic()
        target = self.q + self._correction
        if rec is not None and rec.msg.mode == "TELEOP":
            self._not_following_since = None
            err = self.q - np.asarray(rec.msg.arm_q_rad)
            self._correction = np.clip(
                self._correction + err * (CORRECT_PER_S / RATE_HZ), -CORRECT_MAX_RAD, CORRECT_MAX_RAD
            )
            target = self.q + self._correction
        elif rec is not None:
            if self._not_following_since is None:
                self._not_following_since = now
            if now - self._not_following_since > ALIGN_AFTER_S:
                target = np.asarray(rec.msg.arm_q_rad, dtype=np.float64)
                self._correction = np.zeros(12)
        foot = np.zeros(3)
        if twist is not None and rec is not None and rec.msg.mode == "TELEOP":
            foot = foot_target(m.Twist2D.from_array(twist), self._pedal_cfg, self._foot_k)
        self._pub.put(
            m.OperatorInput(
                header=self._pub.header(),
                pedal_target_rad=foot,
                arm_joint_names=desc.ARM_JOINT_NAMES,
                arm_q_target_rad=target,
                gripper_m=self.g,
            )
        )
        self._next += 1.0 / RATE_HZ
        delay = self._next - time.monotonic()
        if delay > 0:
            self.stop.wait(delay)
        else:
            self._next = time.monotonic()
        if self.stop.is_set():
            raise KeyboardInterrupt

    def reset_correction(self) -> None:
        """Forget the integrated correction (the followers left the leaders' control, e.g. under a policy)."""
        self._correction = np.zeros(12)
        self.q = self.q.copy()

    def move(self, q: np.ndarray, g: np.ndarray, seconds: float) -> None:
        """A minimum-jerk move of the leaders from the present targets."""
        q0, g0 = self.q.copy(), self.g.copy()
        n = max(1, round(seconds * RATE_HZ))
        for k in range(1, n + 1):
            s = k / n
            mj = s**3 * (10.0 - 15.0 * s + 6.0 * s * s)
            self.send(q0 + mj * (q - q0), g0 + s * (g - g0))

    def hold_until(self, done: Any, timeout_s: float, what: str) -> m.RobotState:
        """Keep sending the present target until ``done(state)``; raise TripilotError after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while True:
            rec = self.state.fresh(0.5)
            if rec is not None and done(rec.msg):
                return rec.msg
            if time.monotonic() > deadline:
                st = "no robot state" if rec is None else f"mode {rec.msg.mode} ({rec.msg.hold_reason or 'no reason'})"
                raise TripilotError(f"collect: {what} did not happen within {timeout_s:.0f} s ({st})")
            self.send(self.q, self.g)


def _at_home(st: m.RobotState) -> bool:
    return st.mode == "TELEOP" and float(np.max(np.abs(np.asarray(st.arm_q_rad) - HOME_Q))) < HOME_TOL_RAD


def _look(node: Node, plan: Plan) -> Plan:
    """Where the cube really is now (the task queryable), and the rest of the plan solved again for it."""
    assert plan.refine is not None
    try:
        reply = ask_task(node, "query", timeout_s=2.0)
        return plan.refine(np.array([reply.cube_pose.x_m, reply.cube_pose.y_m, reply.cube_z_m]))
    except (ConfigError, TripilotError) as exc:
        log.warning("collect: keeping the plan as it was: %s", exc)
        return plan


def collect_episode(
    hands: VirtualHands, recorder: RecorderClient, task: str, seed: int, args: argparse.Namespace, condition: str
) -> EpisodeResult:
    node = hands.node
    t0 = time.monotonic()
    # 1. Open the hands, bring the leaders home; the robot must follow (TELEOP) before anything is recorded.
    go_home(hands)
    # 2. A fresh cube pose.
    cube = reset_task(node, seed)
    plan = get_demonstrator(task)(*cube).scaled(args.pace)
    ends = plan.ends_s()
    for _ in range(round(0.5 * RATE_HZ)):
        hands.send(HOME_Q, np.full(2, OPEN_M))
    # 3. Record the demonstration.
    st = recorder.request("start", task=task, operator="scripted", condition=condition)
    if not st.ok:
        raise TripilotError(f"collect: the recorder refused to start: {st.detail}")
    first = hands.state.get()
    wd0 = first.msg.watchdog_events if first is not None else 0
    best, wd = 0, wd0
    t_plan, waited, k, behind = 0.0, 0.0, 0, False
    horizon = plan.duration_s + SETTLE_S
    advancing = True
    while t_plan < horizon:
        q, g, _ = plan.sample(t_plan, HOME_Q, np.full(2, OPEN_M))
        twist, pose = None, None
        seen = hands.state.fresh(0.2)
        if plan.moves_base and seen is not None:
            # The foot steers the base along the plan's base path, watching where it really is; while
            # playback waits, it only holds the base at the present reference.
            p = seen.msg.base_pose
            pose = (p.x_m, p.y_m, p.yaw_rad)
            ref, vel = plan.base_sample(t_plan)
            twist = base_twist(ref, vel if advancing else np.zeros(3), pose)
        hands.send(q, g, twist)
        advancing = False
        rec = hands.state.fresh(0.2)
        if rec is not None:
            best = max(best, int(rec.msg.task_reward))
            wd = rec.msg.watchdog_events
        # While the robot does not follow (a watchdog hold, a start ramp after it) the hands wait, as a person
        # would: playback resumes once the followers have caught up with the present target.
        following = rec is not None and rec.msg.mode == "TELEOP"
        off = np.inf if rec is None else float(np.max(np.abs(np.asarray(rec.msg.arm_q_rad) - q)))
        if not following:
            behind = True
        if behind and (not following or off > RESYNC_TOL_RAD) and waited < RESYNC_MAX_S:
            waited += 1.0 / RATE_HZ
            continue
        if behind:
            behind, waited = False, 0.0
        # Playback time stops at the end of a settling waypoint until the followers are there (or SETTLE_MAX_S).
        if k < len(ends) and t_plan >= ends[k]:
            w = plan.waypoints[k]
            if rec is not None:
                off = float(np.max(np.abs(np.asarray(rec.msg.arm_q_rad) - np.asarray(w.q_rad))))
            if w.settle and off > SETTLE_TOL_RAD and waited < SETTLE_MAX_S:
                waited += 1.0 / RATE_HZ
                continue
            base_off = w.base is not None and not (pose and base_reached(w.base, pose))
            if w.settle and base_off and waited < BASE_SETTLE_MAX_S:
                waited += 1.0 / RATE_HZ
                continue
            if w.label == plan.look_after and plan.refine is not None:
                plan = _look(node, plan)
            k, waited = k + 1, 0.0
        t_plan += 1.0 / RATE_HZ
        advancing = True
    success = best >= 4
    path = ""
    if success or args.keep_failed:
        before = recorder.request("status").episodes_saved
        st = recorder.request("stop", success=success, note=f"seed {seed}, scripted demonstrator")
        if not st.ok:
            raise TripilotError(f"collect: the recorder refused to stop: {st.detail}")
        st = recorder.wait_state(_saved_after(before))
        if st.error:
            raise TripilotError(f"collect: the recorder failed to save the episode: {st.error}")
        path = st.last.path if st.last is not None else ""
    else:
        recorder.request("discard")
    return EpisodeResult(
        seed=seed,
        cube=tuple(round(v, 4) for v in cube),  # type: ignore[arg-type]
        max_reward=best,
        success=success,
        saved=bool(path),
        watchdog_events=int(wd - wd0),
        seconds=round(time.monotonic() - t0, 1),
        path=path,
    )


def task_stack(
    scene: str,
    robot_id: str,
    log_dir: Path | None,
    camera_hz: float | None,
    channels: str = "pedal,force,guidance",
    record: Path | None = None,
    extra: dict[str, list[str]] | None = None,
) -> demo_mod.Demo:
    """Router, MuJoCo robot on a task scene, a station moved by virtual hands, and the recorder if ``record``;
    ``extra`` adds arguments per service."""
    parser = argparse.ArgumentParser()
    demo_mod.add_arguments(parser)
    argv = ["--headless", "--scene", scene, "--operator", "dashboard", "--channels", channels, "--robot-id", robot_id]
    if record is not None:
        argv += ["--record", str(record)]
    if camera_hz is not None:
        argv += ["--camera-hz", f"{camera_hz:g}"]
    if log_dir is not None:
        argv += ["--log-dir", str(log_dir)]
    window_ms = max(50.0, 1000.0 / demo_mod.camera_rate_hz(camera_hz) + 10.0)
    recorder = ["--set", "recording.reset_s=0", "--set", f"recording.camera_window_ms={window_ms:g}"]
    recorder += ["--set", f"recording.rig=simulation: MuJoCo scene {scene}, scripted demonstrator"]
    # A demonstrator's hands hold the leaders three times as firmly as the dashboard's virtual operator does.
    # The followers reach a table 5 cm below their bases, so the leaders stand on a riser (their desk 0.2 m down).
    station = ["--set", "sim_leader.desk_below_base_m=0.2"]
    station += ["--set", "sim_leader.hand_stiffness_nm_per_rad=[75, 75, 60, 18, 18, 9]"]
    station += ["--set", "sim_leader.hand_damping_nms=[3.5, 3.5, 2.6, 0.7, 0.7, 0.35]"]
    # The policy sees colour only: no depth rendering, encoding or recording.
    # Frames at 160x120: above the reduced policy's 96x128 input, and a quarter of the software rendering.
    robot = [
        "--set",
        "mujoco.depth_enabled=false",
        "--set",
        "mujoco.camera_width=160",
        "--set",
        "mujoco.camera_height=120",
    ]
    recorder += ["--set", "recording.depth=off"]
    more = extra or {}
    per_service = {"recorder": recorder, "station": station, "robot": robot}
    return demo_mod.Demo(parser.parse_args(argv), extra_argv={k: v + more.get(k, []) for k, v in per_service.items()})


def go_home(hands: VirtualHands) -> None:
    """Hands open, leaders home; returns once the robot follows (TELEOP) at the home pose."""
    hands.move(hands.q, np.full(2, OPEN_M), 0.6)
    hands.move(HOME_Q, np.full(2, OPEN_M), 2.5)
    hands.hold_until(_at_home, 60.0, "the robot following the leaders home")


def ask_task(node: Node, action: str, seed: int = 0, timeout_s: float = 5.0) -> m.TaskReply:
    """The robot's task queryable (``reset`` from ``seed``, or ``query``); a refusal raises TripilotError."""
    req = m.TaskRequest(header=node.header_stamper(m.TaskRequest)(), action=action, seed=seed)  # type: ignore[arg-type]
    reply = node.request(keys.TASK.key(node.robot_id), req, m.TaskReply, timeout_s=timeout_s)
    if not reply.ok:
        raise TripilotError(f"the robot refused the task {action}: {reply.detail}")
    return reply


def reset_task(node: Node, seed: int) -> tuple[float, float, float]:
    """A fresh cube pose from ``seed``, through the robot's task queryable: (x, y, yaw)."""
    pose = ask_task(node, "reset", seed).cube_pose
    return pose.x_m, pose.y_m, pose.yaw_rad


def _discard_open(node: Node | None) -> None:
    """An unfinished demonstration is not kept (the recorder would save it at shutdown, outcome unknown)."""
    if node is None:
        return
    try:
        client = RecorderClient(node, timeout_s=3.0)
        if client.request("status").state == "recording":
            client.request("discard")
    except TransportError as exc:
        log.warning("collect: could not discard the unfinished episode: %s", exc)


def run(args: argparse.Namespace) -> int:
    setup_logging("INFO")
    if args.episodes < 1:
        raise ConfigError(f"--episodes must be at least 1, got {args.episodes}")
    if args.pace <= 0 or not math.isfinite(args.pace):
        raise ConfigError(f"--pace must be a positive number, got {args.pace}")
    get_demonstrator(args.task)
    from tripilot.services.robot.sim_tasks import get_task

    task = get_task(args.task)
    stop = threading.Event()
    install_stop_signals(stop)
    stack = task_stack(task.scene, args.robot_id, args.log_dir, args.camera_hz, args.channels, record=args.out)
    condition = "scripted"
    report = CollectReport(task=args.task)
    node: Node | None = None
    bar = None
    try:
        stack.start()
        node = Node("collect", args.robot_id, ZenohConfig(connect=(stack.endpoint,), connect_timeout_s=30.0), stop=stop)
        stack.wait_ready(node)
        hands = VirtualHands(node, stop)
        recorder = RecorderClient(node)
        hands.hold_until(lambda s: s.task_reward >= 0, 60.0, "the robot reporting its task")
        if sys.stderr.isatty():
            from tqdm import tqdm

            bar = tqdm(total=args.episodes, unit="demo", desc=f"collect {args.task}")
        for k in range(args.episodes):
            stack._check_children()
            res = collect_episode(hands, recorder, args.task, args.seed + k, args, condition)
            report.episodes.append(res)
            log.info(
                "collect: episode %d/%d (seed %d): reward %d, %s, %d watchdog events",
                k + 1,
                args.episodes,
                res.seed,
                res.max_reward,
                "saved" if res.saved else "failed, discarded" if not res.success else "not saved",
                res.watchdog_events,
            )
            if bar is not None:
                bar.update(1)
                bar.set_postfix(success=f"{report.success_rate:.0%}")
    except KeyboardInterrupt:
        log.warning("collect: interrupted after %d episodes; the one in progress is discarded", len(report.episodes))
        _discard_open(node)
    except (TripilotError, TransportError) as exc:
        _discard_open(node)
        print(f"tripilot collect: {exc}; service logs in {stack.log_dir}", file=sys.stderr)
        return 3
    finally:
        if bar is not None:
            bar.close()
        if node is not None:
            node.close()
        stack.shutdown()
    args.out.mkdir(parents=True, exist_ok=True)
    out = {
        "task": args.task,
        "attempted": len(report.episodes),
        "succeeded": sum(e.success for e in report.episodes),
        "saved": sum(e.saved for e in report.episodes),
        "demonstrator_success_rate": report.success_rate,
        "episodes": [asdict(e) for e in report.episodes],
    }
    (args.out / "collect.json").write_text(json.dumps(out, indent=2))
    print(
        f"collect {args.task}: the scripted demonstrator succeeded in {out['succeeded']} of {out['attempted']} "
        f"episodes ({report.success_rate:.0%}); {out['saved']} saved to {args.out} "
        f"(report: {args.out / 'collect.json'})",
        flush=True,
    )
    return 0 if out["saved"] > 0 else 1
