"""The robot service: followers, base, lidar and cameras, behind one backend seam.

Data flow (see the README's architecture section)::

    station/command --(callback: validate, clamp, apply)--> backend.write_arms / write_base
    control loop (200 Hz): backend.step (5 physics steps) -> watchdog -> base slew -> robot/state (100-200 Hz)
    lidar revolution -> robot/lidar/scan + clearance profile -> robot/lidar/clearance (10 Hz)
    camera thread: colour JPEG + depth zlib -> robot/camera/<name>/<stream> (30 Hz); the MuJoCo
    backend renders and encodes in its own process, so this thread only publishes
    policy/chunk --(callback: buffer)--> POLICY mode, 50 Hz: aggregated action -> the same clamps as teleop

Commands are applied in the Zenoh callback the moment they arrive, so the
command path adds microseconds to the network's latency, not a loop period.

A command's age is judged on its sender's clock (:class:`~tripilot.shared.transport.SenderClock`:
arrival time less the excess delay over the quickest delivery seen from that
sender), never by its arrival alone, so commands buffered through a network
stall or a flood arrive old and are dropped, not applied, and never feed the
watchdog. One sender costs at most one apply per control period: a command that
arrives sooner than that after the same sender's last applied one waits, as that
sender's newest, for the next control tick (a flood drains to its newest command).

The watchdog has its own thread, which sleeps until the newest command's
deadline and holds the moment it passes: base twist to zero, arms hold their
measured pose, and the state says so. The one grace: when the watchdog thread
itself woke more than half a deadline late (this process was stalled), it waits
``watchdog.stall_grace_ms`` more for the commands queued meanwhile.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from tripilot.shared import keys
from tripilot.shared import messages as m
from tripilot.shared.calibration.file import LiveExtrinsics
from tripilot.shared.calibration.file import load as load_calibration
from tripilot.shared.config import section, setting
from tripilot.shared.errors import CalibrationError, ConfigError, DeviceError, SafetyError
from tripilot.shared.feedback.clearance import ClearanceConfig, clearance_profile
from tripilot.shared.feedback.passivity import FollowerPort
from tripilot.shared.loop import Every, RateLoop, paced, raise_process_priority
from tripilot.shared.runtime import ServiceBase
from tripilot.shared.transport import Node, Received

from ..options import Option, wire
from .backend import ArmTargets, CameraSource, LidarSource, RobotBackend
from .imaging import decode_pixels, encode_pixels
from .modes import TRANSITIONS, ModeMachine
from .mujoco_backend import MujocoBackendConfig
from .policy_executor import ChunkExecutor, PolicyExecConfig, split_action
from .safety import CommandFilter, SafetyConfig

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class WatchdogConfig:
    deadline_ms: float = setting(
        100.0,
        "Hold when the newest station command is older than this (its age on the sender's clock); commands "
        "older than this on arrival are dropped",
        min=5.0,
        max=2000.0,
        unit="ms",
    )
    stall_grace_ms: float = setting(
        5.0,
        "Only after this process itself stalled (the watchdog thread woke more than half a deadline late): wait "
        "this much longer for the commands queued meanwhile before holding. Never twice in a row",
        min=0.0,
        max=50.0,
        unit="ms",
    )


@dataclass(frozen=True)
class RatesConfig:
    control_hz: float = setting(
        200.0,
        "Control loop: backend step, watchdog, base slew (200 Hz: the PiPER's own CAN rate; the MuJoCo backend "
        "takes its 1 ms physics steps several per call)",
        min=50.0,
        max=2000.0,
        unit="Hz",
    )
    state_hz: float = setting(100.0, "Robot state publish rate", min=1.0, max=200.0, unit="Hz")
    camera_hz: float = setting(
        30.0, "Camera publish rate (the backend captures at its own rate)", min=0.5, max=60.0, unit="Hz"
    )
    jpeg_quality: int = setting(80, "JPEG quality of colour frames", min=10, max=95)
    camera_spread: float = setting(
        0.5,
        "Spread each camera frame set's publishes over this fraction of the camera period (a burst of six "
        "frames overfills a link's bulk transmit queue, zenoh.bulk_queue_batches); 0 = back to back",
        min=0.0,
        max=0.9,
    )
    control_nice: int = setting(
        -10,
        "Nice value of the control (watchdog) thread: lower runs first on a busy host (needs CAP_SYS_NICE)",
        min=-20,
        max=19,
    )
    process_nice: int = setting(
        -5,
        "Nice value of every other thread of the robot process (Zenoh, publishers): a control loop waits for "
        "whichever thread holds the GIL, so that one must not queue behind other work (needs CAP_SYS_NICE)",
        min=-20,
        max=19,
    )
    control_rt_priority: int = setting(
        0,
        "SCHED_FIFO priority of the control thread (1-99; 0: off, control_nice only). Needs CAP_SYS_NICE or "
        "`ulimit -r`; the loop logs what it got. Off by default: Zenoh's receive threads stay at normal "
        "priority, and a real-time watchdog must not outrun the commands it judges",
        min=0,
        max=99,
    )

    def validate(self) -> None:
        if self.state_hz > self.control_hz:
            raise ConfigError(
                f"{self.state_hz:g} Hz is above control_hz ({self.control_hz:g} Hz): state is published from the "
                "control loop, so it can run at most that fast",
                field="state_hz",
            )


@dataclass(frozen=True)
class FollowerGains:
    """PiPER MIT wire values for the followers (tab:app_control)."""

    kp: float = setting(7.0, "Follower MIT Kp (wire value; the backend maps it to joint stiffness)", min=0.0, max=500.0)
    kd: float = setting(0.8, "Follower MIT Kd (wire value)", min=0.0, max=5.0)
    velocity_feedforward: bool = setting(
        True,
        "Send the leader's joint velocity as dq* (clamped to the joint speed limits, zero during the start ramp), "
        "so the damping acts on the tracking error, not on the motion: a moving leader is followed closely "
        "(docs/follower.md). Off: dq* = 0, and the follower lags a moving leader by about kd/kp x its speed",
    )


def follower_dq(
    dq_leader_radps: np.ndarray, gains: FollowerGains, dq_max_radps: np.ndarray, *, ramping: bool
) -> np.ndarray:
    """dq* for the followers' MIT law: the leader's joint velocity, clamped to the joints' speed limits.

    The paper's follower is "high-gain position tracking with targets copied from the leader, and no
    feed-forward torque"; the MIT law's damping term kd (dq* - dq) with dq* = 0 would brake every motion and
    leave the follower kd/kp x speed behind (0.1 rad at 2 rad/s in simulation), so the leader's velocity is
    copied too. Zero while the start ramp drives the targets (they are not the leader's then) or when off.
    """
    if not gains.velocity_feedforward or ramping:
        return np.zeros(np.shape(dq_leader_radps))
    lim = np.asarray(dq_max_radps, dtype=np.float64)
    out: np.ndarray = np.clip(np.nan_to_num(np.asarray(dq_leader_radps, dtype=np.float64)), -lim, lim)
    return out


@dataclass(frozen=True)
class CarryConfig:
    box: tuple[float, float, float, float] | None = setting(
        None, "Carried-object box [x_min, x_max, y_min, y_max] in the base frame, for the clearance profile", unit="m"
    )


@dataclass(frozen=True)
class RobotServiceConfig(ServiceBase):
    backend: Literal["mujoco", "sim-can", "hardware"] = setting(
        "mujoco", "What moves: the MuJoCo simulation, the real drivers over simulated buses, or the real rig"
    )
    rig_file: str = setting("", "Rig config (TOML) for backend hardware or sim-can; empty = built-in example rig")
    calibration_file: str = setting(
        "",
        "Camera calibration (JSON from `tripilot calibrate`): cameras publish T_base_camera from it (head fixed, "
        "wrists through live FK); empty = the mounts the backend knows (description or rig file)",
    )
    mujoco: MujocoBackendConfig = section(MujocoBackendConfig, "MuJoCo backend")
    watchdog: WatchdogConfig = section(WatchdogConfig, "Command watchdog")
    rates: RatesConfig = section(RatesConfig, "Loop and stream rates")
    gains: FollowerGains = section(FollowerGains, "Follower gains")
    safety: SafetyConfig = section(SafetyConfig, "Clamps, rate limits and the start-up ramp")
    clearance: ClearanceConfig = section(ClearanceConfig, "Lidar clearance profile")
    carry: CarryConfig = section(CarryConfig, "Carried-object box")
    policy: PolicyExecConfig = section(PolicyExecConfig, "POLICY mode: chunk execution and its freshness budget")
    start_mode: Literal["HOLD", "TELEOP"] = setting(
        "HOLD", "Mode after start-up; TELEOP only engages once fresh commands arrive within the deviation limit"
    )


OPTIONS = (
    Option(
        "--hardware",
        "backend: mujoco (default), sim-can (real drivers, simulated firmware), hardware (the rig)",
        "backend",
        choices=("mujoco", "sim-can", "hardware"),
    ),
    Option("--scene", "MuJoCo scene (room, corridor, empty)", "mujoco.scene"),
)
add_arguments, overrides_from_args = wire(OPTIONS)


# --------------------------------------------------------------------------- backends


def _mujoco_backend(cfg: RobotServiceConfig) -> RobotBackend:
    from .mujoco_backend import MujocoBackend

    return MujocoBackend(cfg.mujoco, jpeg_quality=cfg.rates.jpeg_quality)


def _rig_backend(cfg: RobotServiceConfig, simulated: bool) -> RobotBackend:
    from tripilot.shared.config import load
    from tripilot.shared.hardware.rig import RigConfig

    from .hardware_backend import build_hardware_backend

    rig = load(RigConfig, cfg.rig_file or None, label=cfg.rig_file or "built-in example rig")
    return build_hardware_backend(rig.robot, simulated=simulated)


BACKENDS: dict[str, Any] = {
    "mujoco": _mujoco_backend,
    "sim-can": lambda cfg: _rig_backend(cfg, simulated=True),
    "hardware": lambda cfg: _rig_backend(cfg, simulated=False),
}


# --------------------------------------------------------------------------- service


class RobotService:
    """Owns the safety logic; the backend only executes already-safe targets."""

    def __init__(
        self, cfg: RobotServiceConfig, backend: RobotBackend, node: Node, extrinsics: LiveExtrinsics | None = None
    ) -> None:
        self.cfg = cfg
        self.backend = backend
        self.node = node
        self.spec = backend.spec
        self.modes = ModeMachine()
        self.filter = CommandFilter(self.spec, cfg.safety)
        self._lock = threading.RLock()
        n = len(self.spec.arm_joint_names)
        self._kp = np.full(n, cfg.gains.kp)
        self._kd = np.full(n, cfg.gains.kd)
        self._zeros = np.zeros(n)
        self._q_target = np.zeros(n)
        self._g_target = np.full(len(self.spec.gripper_names), self.spec.gripper_max_m)
        # The follower port of the reflection channel's passivity (shared/feedback/passivity.py): the contact
        # torque needs each PiPER's gravity, so only a two-PiPER robot reports it.
        self._port: FollowerPort | None = None
        if n == 12:
            from tripilot.shared.dynamics import ArmModel

            self._port = FollowerPort([ArmModel(), ArmModel()])
        self._base_target: m.Twist2D | None = None
        self._base_applied = m.Twist2D()
        self._last_cmd_t_ns: int | None = None  # newest fresh command's send time, on our clock
        self._last_cmd_seq = 0
        self._accepted: Received[m.WholeBodyCommand] | None = None  # newest fresh, accepted command
        self._deadline_ns = int(cfg.watchdog.deadline_ms * 1e6)
        self._apply_interval_ns = int(1e9 / cfg.rates.control_hz)
        self._sender_applied_ns: dict[tuple[str, int], int] = {}
        self._pending: dict[tuple[str, int], Received[m.WholeBodyCommand]] = {}
        self.commands_stale = 0
        self.commands_coalesced = 0
        self._stale_logged_s = -1e9
        self._mode_t_s = time.monotonic()
        self.watchdog_events = 0
        self.own_stalls = 0
        self._graced = False
        self.watchdog_tripped = False
        self.watchdog_trip_age_ms = -1.0
        self._publish_now = False
        self.commands_received = 0
        self.commands_applied = 0
        self.distance_m = 0.0
        self._last_pose: m.Pose2D | None = None
        self._carry: m.Box2D | None = _box(cfg.carry.box)
        self._last_faults: tuple[str, ...] = ()
        self._state_pub = node.publisher(keys.ROBOT_STATE)
        self._scan_pub = node.publisher(keys.LIDAR_SCAN)
        self._clear_pub = node.publisher(keys.CLEARANCE)
        self._cam_pubs: dict[tuple[str, str], Any] = {}
        self.extrinsics = extrinsics  # from cfg.calibration_file, loaded by run() before the backend starts
        self._scan_count = 0
        self._cmd_latency = node.latency("command_apply_ms")  # sender stamp -> applied (same host only)
        self._cmd_handling = node.latency("command_handling_ms")  # received -> applied, this process
        self._commands = node.latest(keys.COMMAND, m.WholeBodyCommand, on_message=self._on_command)
        node.latest(keys.ESTOP, m.EStop, on_message=self._on_estop)
        node.queryable(keys.MODE.key(node.robot_id), m.ModeRequest, self._on_mode_request)
        node.queryable(keys.CARRY.key(node.robot_id), m.CarryRequest, self._on_carry_request)
        node.queryable(keys.TASK.key(node.robot_id), m.TaskRequest, self._on_task_request)
        self._task_stamp = node.header_stamper(m.TaskReply)
        self._mode_stamp = node.header_stamper(m.ModeReply)
        self._carry_stamp = node.header_stamper(m.CarryRequest)
        self.executor = ChunkExecutor(cfg.policy, len(m.POLICY_ACTION_NAMES))
        self._policy_due = Every(cfg.policy.rate_hz)
        self._policy_stamp = m.Stamper(m.source_name("robot.policy"))
        self._policy_tick_ms = node.latency("policy_tick_ms")
        self._chunks = node.latest(keys.POLICY_CHUNK, m.ActionChunk, on_message=self._on_chunk)

    # -- commands ------------------------------------------------------------------

    def _on_command(self, rec: Received[m.WholeBodyCommand]) -> None:
        cmd = rec.msg
        if cmd.arm_joint_names != self.spec.arm_joint_names or cmd.gripper_names != self.spec.gripper_names:
            from tripilot.shared.errors import MessageError

            self.node.bad_message(
                self._commands.key,
                MessageError(
                    "invalid",
                    f"joint names {cmd.arm_joint_names} do not match this robot's {self.spec.arm_joint_names}",
                ),
            )
            return
        now_ns = time.monotonic_ns()
        if now_ns - rec.t_sent_ns > self._deadline_ns:
            self._drop_stale(rec, now_ns)
            return
        sender = (cmd.header.source, cmd.header.session)
        with self._lock:
            self.commands_received += 1
            self._last_cmd_t_ns = max(self._last_cmd_t_ns or 0, rec.t_sent_ns)
            self._last_cmd_seq = cmd.header.seq
            self._accepted = rec
            if rec.t_recv_ns - self._sender_applied_ns.get(sender, -(1 << 62)) < self._apply_interval_ns:
                # This sender's previous command was applied less than a control period ago: this one waits,
                # as its newest, for the next control tick (a flood drains to its newest command).
                if self._pending.pop(sender, None) is not None:
                    self.commands_coalesced += 1
                self._pending[sender] = rec
                return
            applied = self._take(sender, rec)
        if applied:
            t_applied = time.monotonic_ns()
            self._cmd_handling.add((t_applied - rec.t_recv_ns) * 1e-6)
            if m.same_host(cmd.header.source):
                self._cmd_latency.add((t_applied - cmd.header.t_mono_ns) * 1e-6)

    def _drop_stale(self, rec: Received[m.WholeBodyCommand], now_ns: int) -> None:
        """A command older than the deadline on its sender's clock: never applied, never feeds the watchdog."""
        self.commands_stale += 1
        now_s = now_ns * 1e-9
        if now_s - self._stale_logged_s >= 5.0:  # one line per 5 s at most, however many arrive
            self._stale_logged_s = now_s
            log.warning(
                "dropping stale commands from %s: %.0f ms old by the sender's clock (> %.0f ms; %d so far)",
                rec.msg.header.source,
                (now_ns - rec.t_sent_ns) * 1e-6,
                self.cfg.watchdog.deadline_ms,
                self.commands_stale,
            )

    def _take(self, sender: tuple[str, int], rec: Received[m.WholeBodyCommand]) -> bool:
        """Act on one fresh command (under the lock): resume, hold on release, or apply. True if applied."""
        cmd = rec.msg
        now_s = rec.t_recv_ns * 1e-9
        if len(self._sender_applied_ns) > 64 and sender not in self._sender_applied_ns:
            self._sender_applied_ns.clear()  # bounded: forged senders cost memory only up to here
        self._sender_applied_ns[sender] = rec.t_recv_ns
        if cmd.teleop and self.modes.resume_pending() and not self._resume(cmd, now_s):
            return False
        mode, _ = self.modes.snapshot()
        if mode != "TELEOP":
            return False
        if not cmd.teleop:
            self._hold("operator released")
            return False
        self._apply(cmd, now_s)
        return True

    def _apply_pending(self, now_ns: int) -> None:
        """Control tick: each sender's newest waiting command, if it is still fresh."""
        with self._lock:
            if not self._pending:
                return
            pending, self._pending = self._pending, {}
            for sender, rec in pending.items():
                if now_ns - rec.t_sent_ns > self._deadline_ns:
                    self.commands_stale += 1
                elif self._take(sender, rec):
                    self._cmd_handling.add((time.monotonic_ns() - rec.t_recv_ns) * 1e-6)

    def _apply(self, cmd: m.WholeBodyCommand, now_s: float) -> None:
        q = self.filter.arm(cmd.arm_q_rad, now_s)
        g = self.filter.gripper(cmd.gripper_m)
        dq = follower_dq(cmd.arm_dq_radps, self.cfg.gains, self.spec.arm_dq_max_radps, ramping=self.filter.ramping)
        self._q_target, self._g_target = q, g
        self.backend.write_arms(
            ArmTargets(q_rad=q, dq_radps=np.asarray(dq), kp=self._kp, kd=self._kd, tau_ff_nm=self._zeros, gripper_m=g)
        )
        self._base_target = cmd.base_twist
        self._base_applied = self.filter.base(cmd.base_twist, now_s)
        self.backend.write_base(self._base_applied)
        self.commands_applied += 1

    def _resume(self, cmd: m.WholeBodyCommand, now_s: float) -> bool:
        """After a watchdog hold: resume only once the leader is within the start deviation, then ramp."""
        sample = self.backend.read()
        try:
            self.filter.check_engage(cmd.arm_q_rad, sample.arm_q_rad)
        except SafetyError as exc:
            if self.modes.defer_resume("start deviation"):
                log.warning("not resuming yet: %s", exc)
            return False
        if not self.modes.fresh_command(True):
            return False
        self.filter.begin_ramp(sample.arm_q_rad, now_s)
        self._mode_t_s = now_s
        self.watchdog_tripped = False
        return True

    def _hold(self, reason: str) -> None:
        """Base to zero at once, arms hold the measured pose."""
        sample = self.backend.read()
        now = time.monotonic()
        q = self.filter.hold(sample.arm_q_rad, now)
        self._q_target = q
        self.filter.base(None, now)
        self._base_target = None
        self._base_applied = m.Twist2D()
        self.backend.safe_stop()
        self.backend.write_arms(
            ArmTargets(
                q_rad=q, dq_radps=self._zeros, kp=self._kp, kd=self._kd, tau_ff_nm=self._zeros, gripper_m=self._g_target
            )
        )
        self.backend.write_base(m.Twist2D())
        mode, _ = self.modes.snapshot()
        if mode == "TELEOP":
            self.modes.request("HOLD", reason)
        self._publish_now = True  # everyone sees the stop on the next control tick, not the next state tick

    def _on_estop(self, rec: Received[m.EStop]) -> None:
        self.estop(rec.msg.reason or "e-stop message")

    def estop(self, reason: str) -> None:
        with self._lock:
            self.modes.request("ESTOP", reason)
            self._hold(reason)

    def _on_mode_request(self, req: m.ModeRequest) -> m.ModeReply:
        with self._lock:
            if req.mode == "ESTOP":
                self.estop(req.reason or "mode request")
                mode, _ = self.modes.snapshot()
                return m.ModeReply(header=self._mode_stamp(), ok=True, mode=mode, detail="e-stop latched")  # type: ignore[arg-type]
            before, _ = self.modes.snapshot()
            if req.mode == "TELEOP" and "TELEOP" in TRANSITIONS[before] and before != "TELEOP":
                # Only against a fresh command this robot accepted: without one there is nothing to check the
                # start deviation against, and the watchdog would take the mode away again at once.
                latest = self._accepted
                if latest is None or latest.age_s() * 1e3 > self.cfg.watchdog.deadline_ms:
                    detail = (
                        f"no command accepted in the last {self.cfg.watchdog.deadline_ms:.0f} ms: TELEOP needs a "
                        "station sending fresh commands (same --robot-id) first"
                    )
                    return m.ModeReply(header=self._mode_stamp(), ok=False, mode=before, detail=detail)  # type: ignore[arg-type]
                try:
                    self.filter.check_engage(latest.msg.arm_q_rad, self.backend.read().arm_q_rad)
                except SafetyError as exc:
                    return m.ModeReply(header=self._mode_stamp(), ok=False, mode=before, detail=str(exc))  # type: ignore[arg-type]
            if req.mode == "POLICY" and before != "POLICY":
                refusal = self._policy_refusal()
                if refusal:
                    return m.ModeReply(header=self._mode_stamp(), ok=False, mode=before, detail=refusal)  # type: ignore[arg-type]
            decision = self.modes.request(req.mode, req.reason or "request")
            if decision.changed:
                if decision.mode in ("TELEOP", "POLICY"):
                    self.filter.begin_ramp(self.backend.read().arm_q_rad, time.monotonic())
                    self._mode_t_s = time.monotonic()
                    self.watchdog_tripped = False
                elif decision.mode in ("HOLD", "ESTOP"):
                    self._hold(req.reason or "request")
                if decision.mode != "POLICY":
                    self.executor.clear()
            return m.ModeReply(
                header=self._mode_stamp(),
                ok=decision.ok,
                mode=decision.mode,  # type: ignore[arg-type]
                detail=decision.detail,
            )

    def _on_task_request(self, req: m.TaskRequest) -> m.TaskReply:
        """Simulated task scenes: re-randomise the cube (a new episode) or report the task's state."""
        task = getattr(self.backend, "task", None)
        if task is None:
            return m.TaskReply(
                header=self._task_stamp(),
                ok=False,
                detail=f"the {self.backend.name} backend runs no simulated task (start the robot with a task scene, "
                "e.g. --scene cube_transfer)",
            )
        if req.action == "reset":
            self.backend.task_reset(req.seed)  # type: ignore[attr-defined]
        x, y, z, yaw = self.backend.cube_pose()  # type: ignore[attr-defined]
        return m.TaskReply(
            header=self._task_stamp(),
            ok=True,
            task=task.name,
            reward=self.backend.read().task_reward,
            cube_pose=m.Pose2D(x_m=x, y_m=y, yaw_rad=yaw),
            cube_z_m=z,
        )

    def _on_carry_request(self, req: m.CarryRequest) -> m.CarryRequest:
        with self._lock:
            self._carry = req.box
        log.info("carried-object box set to %s", req.box)
        return m.CarryRequest(header=self._carry_stamp(), box=self._carry)

    # -- control loop ------------------------------------------------------------

    def watchdog_check(self, now_s: float, late_s: float = 0.0) -> float:
        """Hold if the newest fresh command is past the deadline; return the seconds until the next check.

        ``late_s`` is how late this check runs against its plan: more than half a deadline means this
        process itself was stalled, and the commands that arrived meanwhile may still be queued behind it,
        so it waits ``stall_grace_ms`` once for them (never twice in a row) instead of blaming the station.
        """
        deadline_s = self.cfg.watchdog.deadline_ms * 1e-3
        with self._lock:
            mode, _ = self.modes.snapshot()
            if mode != "TELEOP":
                self._graced = False
                return deadline_s
            ref_s = max(self._mode_t_s, -1.0 if self._last_cmd_t_ns is None else self._last_cmd_t_ns * 1e-9)
            age_s = now_s - ref_s
            if age_s <= deadline_s:
                self._graced = False
                return max(deadline_s - age_s, 1e-4)
            if late_s > deadline_s / 2 and not self._graced:
                self._graced = True
                self.own_stalls += 1
                return self.cfg.watchdog.stall_grace_ms * 1e-3
            self._graced = False
            if self.modes.watchdog_trip():
                self.watchdog_events += 1
                self.watchdog_tripped = True
                self.watchdog_trip_age_ms = age_s * 1e3
                log.warning(
                    "watchdog: newest command is %.0f ms old (> %.0f ms): base stopped, arms holding",
                    age_s * 1e3,
                    self.cfg.watchdog.deadline_ms,
                )
                self._hold("watchdog")
            return deadline_s

    def watchdog_loop(self, stop: threading.Event) -> None:
        """The watchdog's own thread: sleeps until the newest command's deadline, then checks at once."""
        due = time.monotonic()
        while not stop.is_set():
            now = time.monotonic()
            wait_s = self.watchdog_check(now, late_s=now - due)
            due = now + wait_s
            stop.wait(wait_s)

    def control_tick(self, now_s: float) -> None:
        self.backend.step(now_s)
        self._apply_pending(int(now_s * 1e9))
        with self._lock:
            mode, _ = self.modes.snapshot()
            if mode == "TELEOP" and self._base_target is not None:
                self._base_applied = self.filter.base(self._base_target, now_s)
                self.backend.write_base(self._base_applied)
                self.watchdog_tripped = False
            elif mode == "POLICY":
                self._policy_control(now_s)

    def state_tick(self, now_s: float) -> None:
        sample = self.backend.read()
        if self._last_pose is not None:
            self.distance_m += float(
                np.hypot(sample.base_pose.x_m - self._last_pose.x_m, sample.base_pose.y_m - self._last_pose.y_m)
            )
        self._last_pose = sample.base_pose
        if self.extrinsics is not None:
            self.extrinsics.record(sample.t_mono_ns, sample.arm_q_rad)
        if sample.faults != self._last_faults:
            log.warning("backend faults: %s", ", ".join(sample.faults) or "cleared")
            self._last_faults = sample.faults
            if sample.faults:
                with self._lock:
                    if self.modes.fault(", ".join(sample.faults)):
                        self._hold("fault")
        with self._lock:
            mode, reason = self.modes.snapshot()
            age_ms = -1.0 if self._last_cmd_t_ns is None else (time.monotonic_ns() - self._last_cmd_t_ns) * 1e-6
            t = self.filter.tally
            energy = self._book_port(mode, sample.arm_q_rad, sample.arm_tau_nm)
            state = m.RobotState(
                header=self._state_pub.header(),
                backend=self.backend.name,
                mode=mode,  # type: ignore[arg-type]
                hold_reason=reason,
                watchdog_tripped=self.watchdog_tripped,
                watchdog_events=self.watchdog_events,
                watchdog_trip_age_ms=self.watchdog_trip_age_ms,
                command_age_ms=age_ms,
                last_command_seq=self._last_cmd_seq,
                arm_joint_names=self.spec.arm_joint_names,
                arm_q_rad=sample.arm_q_rad,
                arm_dq_radps=sample.arm_dq_radps,
                arm_tau_nm=sample.arm_tau_nm,
                arm_q_target_rad=np.asarray(self._q_target, dtype=np.float64),
                gripper_names=self.spec.gripper_names,
                gripper_m=sample.gripper_m,
                gripper_effort_nm=sample.gripper_effort_nm,
                base_pose=sample.base_pose,
                base_twist=sample.base_twist,
                base_twist_applied=self._base_applied,
                clamps=m.ClampCounters(
                    joint_position=t.joint_position,
                    joint_velocity=t.joint_velocity,
                    gripper=t.gripper,
                    base_velocity=t.base_velocity,
                    base_acceleration=t.base_acceleration,
                    start_ramp=t.start_ramp,
                ),
                clamped_now=self.filter.clamped_now,
                faults=sample.faults,
                bad_messages=self.node.bad_total,
                contacts=int(sample.contacts),
                collision_events=int(getattr(self.backend, "collision_events", 0)),
                task_reward=int(sample.task_reward),
                arm_energy_in_j=energy[0] if energy else None,
                arm_energy_out_j=energy[1] if energy else None,
            )
        self._state_pub.put(state)
        c = self.node.counters
        c["commands_received"] = self.commands_received
        c["commands_applied"] = self.commands_applied
        c["watchdog_events"] = self.watchdog_events
        c["own_stalls"] = self.own_stalls
        c["commands_stale"] = self.commands_stale
        c["commands_coalesced"] = self.commands_coalesced
        c["distance_driven_m"] = self.distance_m
        c["contacts_now"] = sample.contacts
        c["collision_events"] = float(getattr(self.backend, "collision_events", 0))
        with self._lock:
            c.update(self.executor.counters())

    def _book_port(self, mode: str, q: np.ndarray, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """Book the follower port's work since the last state (-tau_c . d(q_target)); its cumulative energies."""
        if self._port is None:
            return None
        if mode in ("TELEOP", "POLICY"):
            self._port.step(self._q_target, q, tau)
        else:
            self._port.step_idle(self._q_target)  # holding: the target does not move, and a resume starts here
        return m.f64(self._port.ledger.e_in_j), m.f64(self._port.ledger.e_out_j)

    # -- policy (POLICY mode) ------------------------------------------------------

    def _on_chunk(self, rec: Received[m.ActionChunk]) -> None:
        chunk = rec.msg
        if chunk.action_names != m.POLICY_ACTION_NAMES:
            from tripilot.shared.errors import MessageError

            self.node.bad_message(
                self._chunks.key, MessageError("invalid", f"action names {chunk.action_names[:4]}...")
            )
            return
        with self._lock:
            ok = self.executor.add(chunk.actions, chunk.obs_t_mono_ns * 1e-9, chunk.dt_ms * 1e-3, rec.t_recv_ns * 1e-9)
        if not ok:
            log.debug(
                "policy chunk %d dropped (late: %.0f ms after its observation)",
                chunk.header.seq,
                (rec.t_recv_ns - chunk.obs_t_mono_ns) * 1e-6,
            )

    def _policy_refusal(self) -> str:
        """Why POLICY cannot engage now ("" if it can): fresh chunks, and their pose near the measured one."""
        now = time.monotonic()
        action = self.executor.action(now)
        if action is None:
            return "no fresh policy chunks (is `tripilot policy` running for this robot?)"
        _, q, _ = split_action(action)
        try:
            self.filter.check_engage(q, self.backend.read().arm_q_rad)
        except SafetyError as exc:
            return f"policy pose too far from the robot's: {exc}"
        return ""

    def _policy_control(self, now_s: float) -> None:
        """Called under the lock in POLICY mode: 50 Hz aggregated action through the teleop clamps, or hold."""
        if self._policy_due.due(now_s):
            t0 = time.perf_counter_ns()
            action = self.executor.action(now_s)
            if action is None:
                if self.modes.watchdog_trip("policy stale"):
                    self.watchdog_events += 1
                    self.watchdog_tripped = True
                    age = -1.0 if self.executor._last_accept_s is None else (now_s - self.executor._last_accept_s) * 1e3
                    self.watchdog_trip_age_ms = age
                    log.warning("policy: no fresh chunk covers now (newest accepted %.0f ms ago): holding", age)
                    self._hold("policy stale")
                    self.executor.clear()
                return
            base, q, g = split_action(action)
            n = len(self.spec.arm_joint_names)
            cmd = m.WholeBodyCommand(
                header=self._policy_stamp(),
                base_twist=m.Twist2D.from_array(base),
                base_twist_pedal=m.Twist2D(),
                base_twist_intent=m.Twist2D(),
                arm_joint_names=self.spec.arm_joint_names,
                arm_q_rad=q,
                arm_dq_radps=np.zeros(n),
                gripper_names=self.spec.gripper_names,
                gripper_m=g,
            )
            self._apply(cmd, now_s)
            self._policy_tick_ms.add((time.perf_counter_ns() - t0) * 1e-6)
        elif self._base_target is not None:
            self._base_applied = self.filter.base(self._base_target, now_s)
            self.backend.write_base(self._base_applied)

    def lidar_tick(self) -> None:
        if not isinstance(self.backend, LidarSource):
            return
        rev = self.backend.poll_scan()
        if rev is None:
            return
        info = self.backend.lidar_info
        scan_header = self._scan_pub.header()
        self._scan_pub.put(
            m.LidarScan(
                header=scan_header,
                angles_rad=rev.angles_rad.astype(np.float32),
                ranges_m=rev.ranges_m.astype(np.float32),
                quality=rev.quality.astype(np.uint8),
                mount=info.mount,
                range_min_m=info.range_min_m,
                range_max_m=info.range_max_m,
            )
        )
        with self._lock:
            carry = self._carry
        prof = clearance_profile(
            rev.angles_rad, rev.ranges_m, info.mount, self.spec.footprint, carry, self.cfg.clearance
        )
        self._clear_pub.put(
            m.ClearanceProfile(
                header=self._clear_pub.header(),
                scan_seq=scan_header.seq,
                scan_t_mono_ns=rev.t_mono_ns,
                clearance_m=np.asarray(prof, dtype=np.float32),
                max_range_m=self.cfg.clearance.max_range_m,
                footprint=self.spec.footprint,
                carried_box=carry,
            )
        )
        self._scan_count += 1

    def camera_tick(self, now_s: float) -> None:
        if not isinstance(self.backend, CameraSource):
            return
        # The newest frame per camera and stream: `rates.camera_hz` caps what goes on the network, whatever
        # rate the backend captures at (older frames from the same tick would only arrive in bursts).
        newest = {(img.camera, img.stream): img for img in self.backend.poll_images()}
        spread_s = self.cfg.rates.camera_spread / self.cfg.rates.camera_hz
        for key, img in paced(list(newest.items()), spread_s):
            pub = self._cam_pubs.get(key)
            if pub is None:
                pub = self._cam_pubs[key] = self.node.publisher(keys.CAMERA, camera=img.camera, stream=img.stream)
            if self.extrinsics is not None:
                T = self.extrinsics.T_base_camera(img.camera, img.t_mono_ns, img.T_base_camera)
                img = dataclasses.replace(img, T_base_camera=T)
            pub.put(encode_image(pub.header(), img, self.cfg.rates.jpeg_quality))


def _load_extrinsics(path: str) -> LiveExtrinsics | None:
    """The calibration the cameras' poses come from; a file for another robot description stops the start."""
    if not path:
        log.info("robot: no calibration file: camera poses are the backend's nominal mounts")
        return None
    try:
        cal = load_calibration(path)
    except CalibrationError as exc:
        raise ConfigError(f"calibration_file: {exc}", field="calibration_file") from None
    log.info(
        "robot: camera poses from calibration %s (%s, %.0f days old, cameras %s)",
        path,
        cal.created_utc,
        cal.age_days(),
        ", ".join(cal.cameras),
    )
    return LiveExtrinsics(cal)


def _box(box: tuple[float, float, float, float] | None) -> m.Box2D | None:
    if box is None:
        return None
    return m.Box2D(x_min_m=box[0], x_max_m=box[1], y_min_m=box[2], y_max_m=box[3])


def encode_image(header: m.Header, img: Any, jpeg_quality: int) -> m.CameraFrame:
    """Colour to JPEG, depth to zlib-compressed uint16 millimetres (lossless); a pre-encoded image as it is."""
    if getattr(img, "data", b""):
        enc: m.ImageEncoding = "jpeg" if img.encoding == "jpeg" else "zlib-u16-mm"
        data = img.data
    else:
        enc, data = encode_pixels(img.stream, img.pixels, jpeg_quality)
    h, w = img.pixels.shape[:2]
    return m.CameraFrame(
        header=header,
        camera=img.camera,
        stream=img.stream,
        encoding=enc,
        width=w,
        height=h,
        fx_px=img.fx_px,
        fy_px=img.fy_px,
        cx_px=img.cx_px,
        cy_px=img.cy_px,
        T_base_camera=np.asarray(img.T_base_camera, dtype=np.float64),
        data=data,
        capture_t_mono_ns=max(0, int(img.t_mono_ns)),
    )


def decode_image(frame: m.CameraFrame) -> np.ndarray:
    """The inverse of :func:`encode_image`: (H, W, 3) uint8 or (H, W) uint16 mm."""
    return decode_pixels(frame.encoding, frame.data, frame.width, frame.height)


def run(cfg: RobotServiceConfig, stop: threading.Event) -> int:
    extrinsics = _load_extrinsics(cfg.calibration_file)  # a bad file stops the start before anything moves
    raise_process_priority(cfg.rates.process_nice, "robot")  # before any thread starts: they inherit it
    backend = BACKENDS[cfg.backend](cfg)
    log.info("robot: connecting backend %s", cfg.backend)
    backend.connect()
    node: Node | None = None
    try:
        node = Node("robot", cfg.robot_id, cfg.zenoh, stop=stop)
        svc = RobotService(cfg, backend, node, extrinsics)
        svc.modes.enable()
        svc._hold("startup")
        if cfg.start_mode == "TELEOP":
            svc.modes.request("TELEOP", "start_mode")
            svc.filter.begin_ramp(backend.read().arm_q_rad, time.monotonic())
        control = RateLoop(
            "robot.control",
            cfg.rates.control_hz,
            nice=cfg.rates.control_nice,
            rt_priority=cfg.rates.control_rt_priority,
        )
        node.loops.append(control)
        state_due = Every(cfg.rates.state_hz)
        lidar_due = Every(50.0)  # poll often; scans complete at the lidar's own 10 Hz

        def body(now: float) -> None:
            svc.control_tick(now)
            if state_due.due(now) or svc._publish_now:
                svc._publish_now = False
                svc.state_tick(now)
            if lidar_due.due(now):
                svc.lidar_tick()

        watchdog_thread = threading.Thread(target=svc.watchdog_loop, args=(stop,), name="watchdog", daemon=True)
        watchdog_thread.start()
        cam_thread = None
        if isinstance(backend, CameraSource) and backend.camera_names:
            cam_loop = RateLoop("robot.cameras", cfg.rates.camera_hz, warn_overruns=False)
            node.loops.append(cam_loop)
            cam_thread = threading.Thread(
                target=cam_loop.run, args=(svc.camera_tick, stop), name="cameras", daemon=True
            )
            cam_thread.start()
        log.info(
            "robot: running (%s backend, control %.0f Hz, state %.0f Hz, watchdog %.0f ms)",
            backend.name,
            cfg.rates.control_hz,
            cfg.rates.state_hz,
            cfg.watchdog.deadline_ms,
        )
        try:
            control.run(body, stop)
        except DeviceError as exc:
            log.error("robot: device fault, stopping safely: %s", exc)
            return 3
        finally:
            stop.set()
            watchdog_thread.join(timeout=2.0)
            if cam_thread is not None:
                cam_thread.join(timeout=2.0)
            backend.safe_stop()
            log.info(
                "robot: %d commands received, %d applied, %.2f m driven, %d watchdog events",
                svc.commands_received,
                svc.commands_applied,
                svc.distance_m,
                svc.watchdog_events,
            )
    finally:
        backend.close()
        if node is not None:
            node.close()
    return 0
