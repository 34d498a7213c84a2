"""Operator models that move the simulated station devices: a task script, or the dashboard.

A *script* is a list of timed steps (drive, turn, reach, grip). The scripted
operator turns each step into what a person would do with the devices: the
foot pushes the pedal toward the displacement that maps to the wanted base
twist (compensating for the pedal's neutral centring spring, as a person
learns to), and the hands pull the leader arms toward the step's pose along
a minimum-jerk path.

The operator also watches the robot. While it does not follow (HOLD before the
first engage, after a watchdog hold, an e-stop), the operator takes the foot off
the pedal, brings the leader arms to the followers' pose at a hand's pace and
pauses the script, as a person would: the robot refuses TELEOP while a leader is
far from its follower (``safety.start_max_deviation_rad``), and a script that
kept moving the leaders away would be refused for good. Once the robot follows
again the script resumes where it paused, moving on from the followers' pose.

The operator also *feels* the pedal: when the pedal pushes back harder than
its neutral spring would (a rendered obstacle cue), the operator yields after
a reaction time and stops pushing that axis until the next step. The script
is the same with feedback on or off; only what the operator feels differs.

Scripts come from the registry :data:`SCRIPTS` or from a TOML file::

    [[step]]
    label = "drive to the table"
    duration_s = 4.0
    twist = [0.3, 0.0, 0.0]          # v_x m/s, v_y m/s, omega rad/s
    arms = "ready"                   # a named pose, or 12 joint angles in rad
    gripper = [0.07, 0.07]           # stroke in m
"""

from __future__ import annotations

import logging
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tripilot.shared import description as desc
from tripilot.shared.config import setting
from tripilot.shared.errors import ConfigError
from tripilot.shared.feedback.pedal import PedalCueConfig, foot_target
from tripilot.shared.messages import Twist2D

log = logging.getLogger(__name__)

# Named leader poses (left joints 1-6, right joints 1-6). "ready" is the description's ready pose (TCPs 0.32 m
# ahead of the arm bases, 0.15 m over a 0.75 m table); "reach" puts both TCPs 0.42 m ahead and 0.05 m above
# the arm bases, over the cube and the can of scene "room" when the base stands 0.45 m from its start
# (ArmModel.ik; tests/test_station.py checks them with forward kinematics).
_HOME = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
_READY = tuple(float(v) for v in desc.PIPER.q_ready_rad)
_REACH = (0.0, 1.827, -0.957, 0.0, 0.196, 0.0)
POSES: dict[str, tuple[float, ...]] = {
    "home": _HOME + _HOME,
    "ready": _READY + _READY,
    "reach": _REACH + _REACH,
    "wide": (0.6, 1.2, -0.9, 0.0, 0.4, 0.0, -0.6, 1.2, -0.9, 0.0, 0.4, 0.0),
}


@dataclass(frozen=True)
class Step:
    label: str
    duration_s: float
    twist: tuple[float, float, float] = (0.0, 0.0, 0.0)
    arms: tuple[float, ...] | None = None
    gripper: tuple[float, float] | None = None


@dataclass(frozen=True)
class Script:
    name: str
    steps: tuple[Step, ...]

    @property
    def duration_s(self) -> float:
        return sum(s.duration_s for s in self.steps)


def _pose(value: Any, where: str) -> tuple[float, ...]:
    if isinstance(value, str):
        if value not in POSES:
            raise ConfigError(f"{where}: unknown pose {value!r}; known poses: {', '.join(POSES)}")
        return POSES[value]
    vals = tuple(float(v) for v in value)
    if len(vals) != 12:
        raise ConfigError(f"{where}: a pose needs 12 joint angles (left 1-6, right 1-6), got {len(vals)}")
    return vals


def parse_script(name: str, raw: dict[str, Any]) -> Script:
    steps_raw = raw.get("step")
    if not isinstance(steps_raw, list) or not steps_raw:
        raise ConfigError(f"script {name}: needs at least one [[step]] table")
    steps = []
    allowed = {"label", "duration_s", "twist", "arms", "gripper"}
    for i, s in enumerate(steps_raw):
        where = f"script {name} step {i + 1}"
        unknown = set(s) - allowed
        if unknown:
            raise ConfigError(
                f"{where}: unknown field(s) {', '.join(sorted(unknown))}; allowed: {', '.join(sorted(allowed))}"
            )
        try:
            duration = float(s["duration_s"])
        except (KeyError, TypeError, ValueError):
            raise ConfigError(f"{where}: duration_s (seconds, > 0) is required") from None
        if duration <= 0:
            raise ConfigError(f"{where}: duration_s must be > 0, got {duration}")
        twist = tuple(float(v) for v in s.get("twist", (0.0, 0.0, 0.0)))
        if len(twist) != 3:
            raise ConfigError(f"{where}: twist needs 3 values [v_x, v_y, omega]")
        gripper = s.get("gripper")
        if gripper is not None:
            gripper = tuple(float(v) for v in gripper)
            if len(gripper) != 2:
                raise ConfigError(f"{where}: gripper needs 2 values [left, right] in m")
        steps.append(
            Step(
                label=str(s.get("label", f"step {i + 1}")),
                duration_s=duration,
                twist=twist,
                arms=_pose(s["arms"], where) if "arms" in s else None,
                gripper=gripper,
            )
        )
    return Script(name, tuple(steps))


def _script(name: str, *steps: Step) -> Script:
    return Script(name, steps)


S = Step
SCRIPTS: dict[str, Script] = {
    # The demo, in scene "room": turn in the open, drive a loop past the table (clear of it, the boxes and the
    # walls), come back, approach the table and reach the cube and the can with both arms.
    "demo": _script(
        "demo",
        S("settle", 1.0, arms=POSES["home"], gripper=(0.07, 0.07)),
        S("arms to ready", 2.5, arms=POSES["ready"]),
        S("turn left in place", 3.2, twist=(0.0, 0.0, 0.5)),
        S("turn back", 3.2, twist=(0.0, 0.0, -0.5)),
        S("slide left", 3.0, twist=(0.0, 0.3, 0.0)),
        S("drive past the table", 3.5, twist=(0.3, 0.0, 0.0)),
        S("drive back", 3.5, twist=(-0.3, 0.0, 0.0)),
        S("slide right", 3.0, twist=(0.0, -0.3, 0.0)),
        S("approach the table", 2.0, twist=(0.25, 0.0, 0.0)),
        S("reach over the cube and the can", 3.0, arms=POSES["reach"]),
        S("close the grippers", 1.5, gripper=(0.01, 0.01)),
        S("back to ready", 2.5, arms=POSES["ready"], gripper=(0.07, 0.07)),
        S("back away", 2.0, twist=(-0.25, 0.0, 0.0)),
        S("home", 2.5, arms=POSES["home"]),
    ),
    # The feedback experiment: drive straight down scene "corridor" at its end wall (4.1 m ahead) and keep
    # pushing, as an operator whose camera view is blocked by a carried box would.
    "approach": _script(
        "approach",
        S("settle", 1.0, arms=POSES["home"]),
        S("drive at the end wall", 40.0, twist=(0.4, 0.0, 0.0)),
        S("stop", 1.0),
    ),
    # Steady driving for integration tests and benchmarks.
    "cruise": _script(
        "cruise",
        S("settle", 0.5, arms=POSES["home"]),
        S("arms to ready", 2.0, arms=POSES["ready"]),
        S("cruise forward", 3600.0, twist=(0.2, 0.0, 0.0)),
    ),
    "hold": _script("hold", S("hold still", 3600.0, arms=POSES["home"])),
}


def load_script(name_or_path: str) -> Script:
    if name_or_path in SCRIPTS:
        return SCRIPTS[name_or_path]
    p = Path(name_or_path)
    if p.suffix == ".toml":
        if not p.is_file():
            raise ConfigError(f"script file {p} does not exist")
        try:
            return parse_script(p.stem, tomllib.loads(p.read_text()))
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"script file {p}: not valid TOML: {exc}") from None
    raise ConfigError(f"unknown script {name_or_path!r}: use one of {', '.join(SCRIPTS)} or a path to a .toml file")


@dataclass(frozen=True)
class OperatorConfig:
    script: str = setting("demo", f"Task script: one of {', '.join(SCRIPTS)}, or a path to a TOML script")
    loop: bool = setting(False, "Start the script again when it ends")
    haptic_reaction: bool = setting(True, "The operator yields when the pedal pushes back (a person would)")
    yield_threshold_nm: float = setting(0.5, "Extra pedal push-back the operator notices", min=0.0, unit="N m")
    reaction_time_s: float = setting(0.25, "Operator reaction time to a felt cue", min=0.0, unit="s")
    foot_stiffness_nm_per_rad: float = setting(
        20.0, "The foot stiffness the operator's plan assumes", min=0.1, unit="N m/rad"
    )
    pause_after_s: float = setting(
        0.5,
        "Pause the script while the robot's newest state is older than this, or the router is lost "
        "(foot off the pedal, hands still), as a person would; 0 = never pause",
        min=0.0,
        unit="s",
    )
    align_before_engage: bool = setting(
        True,
        "While the robot does not follow, bring the leaders to the followers' pose and pause the script (a person "
        "would; TELEOP is refused while a leader is far from its follower)",
    )
    align_speed_radps: float = setting(
        0.8,
        "Joint speed at which the operator's hands bring the leaders to the followers' pose",
        min=0.05,
        max=3.0,
        unit="rad/s",
    )

    def validate(self) -> None:
        # A typo in the script name should fail at start-up, not once the station has reached its router.
        if self.script not in SCRIPTS and not self.script.endswith(".toml"):
            raise ConfigError(f"{self.script!r} is not one of {', '.join(SCRIPTS)}, nor a .toml path", field="script")


#: A pause this soon after the script resumed is counted, not logged (the robot's link flaps on a loaded host).
PAUSE_QUIET_S = 5.0


def _min_jerk(s: float) -> float:
    s = min(max(s, 0.0), 1.0)
    return float(s * s * s * (10 - 15 * s + 6 * s * s))


@dataclass(frozen=True)
class FollowerView:
    """What the operator sees of the robot (a fresh RobotState): is it following, and where are the followers."""

    following: bool
    arm_q_rad: np.ndarray
    mode: str = ""


@dataclass
class OperatorOutput:
    pedal_target_rad: np.ndarray
    arm_q_rad: np.ndarray
    gripper_m: np.ndarray
    step: str
    done: bool
    yielded: np.ndarray = field(default_factory=lambda: np.zeros(3, dtype=bool))
    paused: bool = False
    aligning: bool = False


class ScriptedOperator:
    """Plays a :class:`Script`; call :meth:`step` at the station's command rate."""

    def __init__(
        self, script: Script, cfg: OperatorConfig, pedal_cfg: PedalCueConfig, q_start: Sequence[float] | None = None
    ) -> None:
        self.script = script
        self.cfg = cfg
        self.pedal_cfg = pedal_cfg
        self._t0: float | None = None
        self._index = -1
        self._arm_from = np.asarray(q_start if q_start is not None else POSES["home"], dtype=np.float64)
        self._arm_to = self._arm_from.copy()
        self._arm_now = self._arm_from.copy()
        self._gripper = np.full(2, 0.07)
        self._step_t0 = 0.0
        self._arm_t0 = 0.0
        self._last_now_s: float | None = None
        self.aligning = False
        self.align_events = 0
        self._last_seen: FollowerView | None = None
        self._yielded = np.zeros(3, dtype=bool)
        self._felt_since: list[float | None] = [None, None, None]
        self._paused_at: float | None = None
        self._resumed_at = -float("inf")
        self._quiet_pauses = 0  # short pauses soon after a resume, counted instead of logged (a flapping link)
        self._pause_logged = False
        self._pause_quiet = False
        self.pauses = 0
        self.done = False
        self.lap = 0

    @property
    def progress(self) -> tuple[int, int, str, int]:
        """(step index from 0, number of steps, its label, lap from 1); index -1 before the first step."""
        label = self.script.steps[self._index].label if self._index >= 0 else ""
        return self._index, len(self.script.steps), label, self.lap

    def _enter(self, index: int, now_s: float) -> None:
        if index == 0:
            self.lap += 1
        self._index = index
        step = self.script.steps[index]
        self._step_t0 = now_s
        self._arm_t0 = now_s
        self._arm_from = self._arm_now.copy()
        if step.arms is not None:
            self._arm_to = np.asarray(step.arms, dtype=np.float64)
        if step.gripper is not None:
            self._gripper = np.asarray(step.gripper, dtype=np.float64)
        self._yielded[:] = False
        self._felt_since = [None, None, None]
        log.info(
            "operator: step %d/%d: %s (%.1f s)%s",
            index + 1,
            len(self.script.steps),
            step.label,
            step.duration_s,
            f", lap {self.lap}" if self.cfg.loop else "",
        )

    def intent(self, twist: tuple[float, float, float]) -> np.ndarray:
        """Foot target for a wanted twist, compensating the neutral centring spring."""
        return foot_target(Twist2D.from_array(twist), self.pedal_cfg, self.cfg.foot_stiffness_nm_per_rad)

    def step(
        self,
        now_s: float,
        pedal_q_rad: np.ndarray | None = None,
        follower: FollowerView | None = None,
        *,
        paused: bool = False,
    ) -> OperatorOutput:
        """The operator's targets at ``now_s``. ``follower`` is the robot as last seen fresh (None: not seen,
        carry on). ``paused`` (the robot is unreachable): the foot comes off the pedal, the hands hold still,
        and the script's clock stops, so it resumes where it was."""
        if paused:
            self._last_now_s = None  # the pause is not time the alignment below may spend again
            return self._pause(now_s)
        if self._paused_at is not None:
            away = now_s - self._paused_at
            self._paused_at = None
            if self._t0 is not None:
                self._t0 += away
                self._step_t0 += away
                self._arm_t0 += away
                self._felt_since = [None if t is None else t + away for t in self._felt_since]
            self._resumed_at = now_s
            if self._pause_logged:
                log.info("operator: the robot is reachable again: script resumes after %.1f s", away)
            else:
                log.debug("operator: script resumes after %.1f s", away)
        if self._t0 is None:
            self._t0 = now_s
            self._enter(0, now_s)
        dt = 0.0 if self._last_now_s is None else max(0.0, now_s - self._last_now_s)
        self._last_now_s = now_s
        if self.cfg.align_before_engage and not self.done:
            if follower is not None and not follower.following:
                self._last_seen = follower
                return self._align(now_s, dt, follower)
            if follower is None and self.aligning and self._last_seen is not None:
                # Lost sight of the robot while waiting for it: keep waiting; only seeing it follow resumes.
                return self._align(now_s, dt, self._last_seen)
        if self.aligning:
            self.aligning = False
            # Move on from where the hands are now (the followers' pose) to the step's pose.
            self._arm_from = self._arm_now.copy()
            self._arm_t0 = now_s
            log.info("operator: the robot follows again; resuming %r", self.script.steps[self._index].label)
        step = self.script.steps[self._index]
        while now_s - self._step_t0 >= step.duration_s:
            if self._index + 1 < len(self.script.steps):
                self._enter(self._index + 1, self._step_t0 + step.duration_s)
            elif self.cfg.loop:
                self._enter(0, self._step_t0 + step.duration_s)
            else:
                if not self.done:
                    log.info(
                        "operator: script %s finished; standing still (operator.loop repeats it)", self.script.name
                    )
                self.done = True
                break
            step = self.script.steps[self._index]
        s = (now_s - self._arm_t0) / max(min(step.duration_s, 2.0), 1e-3)
        self._arm_now = self._arm_from + (self._arm_to - self._arm_from) * _min_jerk(s)
        target = np.zeros(3) if self.done else self.intent(step.twist)
        if pedal_q_rad is not None and self.cfg.haptic_reaction and not self.done:
            self._react(now_s, target, np.asarray(pedal_q_rad))
        target = np.where(self._yielded, 0.0, target)
        return OperatorOutput(
            pedal_target_rad=target,
            arm_q_rad=self._arm_now.copy(),
            gripper_m=self._gripper.copy(),
            step=step.label,
            done=self.done,
            yielded=self._yielded.copy(),
        )

    def _align(self, now_s: float, dt: float, follower: FollowerView) -> OperatorOutput:
        """The robot does not follow: foot off, leaders to the followers' pose, the script's clock stopped."""
        q_fol = np.asarray(follower.arm_q_rad, dtype=np.float64)
        if not self.aligning:
            self.aligning = True
            self.align_events += 1
            dev = np.abs(self._arm_now - q_fol)
            worst = int(np.argmax(dev))
            log.info(
                "operator: the robot is in %s, not following: bringing the leaders to the followers' pose "
                "(largest deviation %.2f rad on %s) and pausing the script",
                follower.mode or "another mode",
                float(dev[worst]),
                desc.ARM_JOINT_NAMES[worst],
            )
        self._step_t0 += dt  # the script waits
        self._arm_t0 += dt
        step_max = self.cfg.align_speed_radps * dt
        self._arm_now = self._arm_now + np.clip(q_fol - self._arm_now, -step_max, step_max)
        return OperatorOutput(
            pedal_target_rad=np.zeros(3),
            arm_q_rad=self._arm_now.copy(),
            gripper_m=self._gripper.copy(),
            step=self.script.steps[self._index].label,
            done=False,
            yielded=self._yielded.copy(),
            aligning=True,
        )

    def elapsed_s(self, now_s: float) -> float:
        """Script time played so far (its clock stops while paused)."""
        if self._t0 is None:
            return 0.0
        return (self._paused_at if self._paused_at is not None else now_s) - self._t0

    def _pause(self, now_s: float) -> OperatorOutput:
        """Pause; one line per outage. A pause soon after a resume is counted, and logged once it lasts."""
        if self._paused_at is None:
            self._paused_at = now_s
            self.pauses += 1
            self._pause_logged = False
            self._pause_quiet = now_s - self._resumed_at < PAUSE_QUIET_S
            if self._pause_quiet:
                self._quiet_pauses += 1
                log.debug("operator: the robot is unreachable again: script paused")
        if not self._pause_logged and (not self._pause_quiet or now_s - self._paused_at >= PAUSE_QUIET_S):
            self._pause_logged = True
            where = self.script.steps[self._index].label if self._index >= 0 else "before its first step"
            before = self._quiet_pauses - int(self._pause_quiet)
            short = f"; {before} short pauses before this one" if before else ""
            log.warning("operator: the robot is unreachable: script paused (%s), foot off the pedal%s", where, short)
            self._quiet_pauses = 0
        return self._paused_output()

    def _paused_output(self) -> OperatorOutput:
        return OperatorOutput(
            pedal_target_rad=np.zeros(3),
            arm_q_rad=self._arm_now.copy(),
            gripper_m=self._gripper.copy(),
            step=self.script.steps[self._index].label if self._index >= 0 else "",
            done=self.done,
            yielded=self._yielded.copy(),
            paused=True,
        )

    def _react(self, now_s: float, target: np.ndarray, q: np.ndarray) -> None:
        """Yield an axis once its push-back exceeds the neutral spring's by the threshold for the reaction time."""
        kp = np.asarray(self.pedal_cfg.kp, dtype=np.float64)
        k_f = self.cfg.foot_stiffness_nm_per_rad
        q_expected = k_f * target / (k_f + kp)
        extra = k_f * (q_expected - q) * np.sign(target)  # > 0: pushed back harder than the neutral spring
        for axis in range(3):
            if target[axis] == 0.0 or self._yielded[axis]:
                self._felt_since[axis] = None
                continue
            if extra[axis] > self.cfg.yield_threshold_nm:
                since = self._felt_since[axis]
                if since is None:
                    self._felt_since[axis] = now_s
                elif now_s - since >= self.cfg.reaction_time_s:
                    self._yielded[axis] = True
                    log.info(
                        "operator: felt the pedal push back on axis %d (%.2f N m extra): easing off", axis, extra[axis]
                    )
            else:
                self._felt_since[axis] = None
