"""What the dashboard can make happen: e-stop, mode, feedback channels, recording, the virtual operator.

Every control that moves the robot passes :func:`authorize` first, with the id
of the browser that asked. Today's policy allows everything (the dashboard binds
to loopback by default); access control installs its policy with
:func:`set_authorizer` and plugs in nowhere else.

:class:`Commander` talks to the robot and station queryables and is free of
viser, so tests drive it directly. :class:`VirtualOperator` turns end-effector
targets (IK on the shared arm model) and a base twist (the inverse pedal map)
into :class:`~tripilot.shared.messages.OperatorInput` for a simulated station.
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from tripilot.shared import keys
from tripilot.shared import messages as m
from tripilot.shared.description import (
    ARM_JOINT_NAMES,
    ARM_JOINTS,
    GRIPPER_NAMES,
    PIPER,
    SIDES,
    T_base_armbase,
    prefixed,
)
from tripilot.shared.dynamics import ArmModel
from tripilot.shared.errors import TransportError
from tripilot.shared.feedback.pedal import PedalCueConfig, twist_to_pedal
from tripilot.shared.transport import Node, Publisher

from .overlay import invert_transform

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------- access control

#: An access policy: (browser client id or None for the service itself, action) -> allowed.
Authorizer = Callable[[int | None, str], bool]


def allow_all(client_id: int | None, action: str) -> bool:
    """Today's policy: the dashboard binds to loopback by default, so whoever reaches it may act."""
    del client_id, action
    return True


_policy: list[Authorizer] = [allow_all]


def set_authorizer(policy: Authorizer | None) -> Authorizer:
    """Install the access policy that :func:`authorize` asks (None: :func:`allow_all`); returns the previous one.

    A login or role check plugs in here and nowhere else.
    """
    previous = _policy[0]
    _policy[0] = policy if policy is not None else allow_all
    log.info("access policy now %s", getattr(_policy[0], "__name__", repr(_policy[0])))
    return previous


def authorize(client_id: int | None, action: str) -> bool:
    """The one place a control request is allowed or refused.

    ``client_id`` is viser's id of the browser connection (None: the service
    itself). Every control that moves the robot asks here: mode, channels,
    recording, and each input of the virtual operator (drive, hand gizmos,
    base and gripper sliders, hands to the robot's pose). E-stop and
    "Stop base" never ask: whoever can see the dashboard may stop the robot.
    """
    allowed = bool(_policy[0](client_id, action))
    log.debug("authorize client %s: %s (%s)", client_id, action, "allowed" if allowed else "refused")
    return allowed


class NotAuthorizedError(Exception):
    """A control request was refused by :func:`authorize`."""


def require(client_id: int | None, action: str) -> None:
    """Raise :class:`NotAuthorizedError` unless :func:`authorize` allows ``action``."""
    if not authorize(client_id, action):
        log.warning("refused %s for client %s", action, client_id)
        raise NotAuthorizedError(f"{action}: not allowed for this browser")


# --------------------------------------------------------------------------- registries


@dataclass(frozen=True)
class ModeChoice:
    """A mode the dashboard offers: the label of its button and the request it sends."""

    label: str
    request: str
    hint: str


#: The modes the dashboard offers, in button order. POLICY joins when the policy issue lands.
MODE_CHOICES: dict[str, ModeChoice] = {
    "HOLD": ModeChoice("Hold", "HOLD", "Arms hold their pose, base stopped"),
    "TELEOP": ModeChoice("Teleop", "TELEOP", "Follow the station's commands"),
}


@dataclass(frozen=True)
class RecordingAction:
    """A recording control bound to what runs it: a button in the Recording folder."""

    label: str
    run: Callable[[int | None], str]
    hint: str = ""


@dataclass(frozen=True)
class RecorderButton:
    """A button that sends one request to the recorder's ``recorder/control`` queryable."""

    label: str
    action: str
    hint: str
    success: bool | None = None


#: The recorder's buttons, in order; the dashboard binds each to its :class:`RecorderCommander`.
RECORDER_BUTTONS: dict[str, RecorderButton] = {
    "start": RecorderButton("Start episode", "start", "Start recording an episode"),
    "stop_success": RecorderButton("Stop: success", "stop", "Stop and save the episode, marked a success", True),
    "stop_failure": RecorderButton("Stop: failure", "stop", "Stop and save the episode, marked a failure", False),
    "discard": RecorderButton("Discard", "discard", "Drop the episode being recorded, or delete the last saved one"),
    "rerecord": RecorderButton("Re-record", "rerecord", "Discard as above and record that episode again"),
}

#: Further recording controls other code may add (each becomes a button after the recorder's own).
RECORDING_ACTIONS: dict[str, RecordingAction] = {}


def register_recording_action(name: str, action: RecordingAction) -> None:
    """Add a recording button of your own; the recorder's are :data:`RECORDER_BUTTONS`."""
    if name in RECORDING_ACTIONS:
        raise ValueError(f"recording action {name!r} already registered")
    RECORDING_ACTIONS[name] = action


class RecorderCommander:
    """The recorder's queryable and status stream, for the dashboard (free of viser)."""

    def __init__(self, node: Node, timeout_s: float) -> None:
        self._node = node
        self._timeout_s = timeout_s
        self._key = keys.RECORDER_CONTROL.key(node.robot_id)
        self._stamp = node.header_stamper(m.RecorderRequest)
        self.status = node.latest(keys.RECORDER_STATUS, m.RecorderStatus)
        self.last_reply: m.RecorderStatus | None = None

    def request(self, client_id: int | None, action: str, **fields: object) -> ControlResult:
        req = m.RecorderRequest(header=self._stamp(), action=action, **fields)  # type: ignore[arg-type]
        try:
            reply = self._node.request(self._key, req, m.RecorderStatus, timeout_s=self._timeout_s)
        except TransportError as exc:
            log.warning("recorder %s: %s", action, exc)
            return ControlResult(False, f"Recorder: no answer ({exc})")
        self.last_reply = reply
        log.info("recorder %s by client %s: %s", action, client_id, reply.detail)
        return ControlResult(reply.ok, f"Recorder: {reply.detail}")

    def bind(self, button: RecorderButton) -> RecordingAction:
        def run(client_id: int | None) -> str:
            fields = {"success": button.success} if button.action == "stop" else {}
            res = self.request(client_id, button.action, **fields)
            if not res.ok:
                raise RecorderRefusedError(res.text)
            return res.text

        return RecordingAction(button.label, run, button.hint)

    def submit_tlx(self, client_id: int | None, ratings: dict[str, float]) -> ControlResult:
        require(client_id, "recording: NASA-TLX")
        return self.request(client_id, "tlx", tlx=dict(ratings))


class RecorderRefusedError(Exception):
    """The recorder answered but refused (its reason is the message)."""


def recorder_markdown(st: m.RecorderStatus | None, age_s: float) -> str:
    """The Recording folder's status line: state, episode time or reset countdown, the last summary."""
    if st is None:
        return "*recorder not heard yet* (`tripilot recorder` or `tripilot demo --record DIR`)"
    if age_s > 3.0:
        return f"*recorder silent for {age_s:.0f} s*"
    head = {
        "recording": f"**REC** episode {st.episode}: {st.elapsed_s:.1f} s ({st.condition or 'from the channels'})",
        "resetting": f"**Reset**: next episode in **{st.reset_remaining_s:.1f} s**",
        "finalizing": "Saving the episode...",
        "idle": f"Ready: {st.episodes_saved} saved",
        "error": "**Recorder error**",
    }[st.state]
    lines = [head]
    if st.error:
        lines.append(f"⚠ {st.error}")
    if st.last is not None:
        s = st.last
        flag = " **below rate**" if s.below_rate else ""
        lines.append(
            f"Last: episode {s.index}, {s.duration_s:.1f} s, {s.achieved_hz:.0f} Hz{flag}, success {s.success}, "
            f"dropped {sum(s.dropped.values())}, late {s.late_tuples}, gaps {s.gaps}"
        )
    return "  \n".join(lines)


CHANNELS: tuple[str, ...] = ("pedal", "force", "guidance")


# --------------------------------------------------------------------------- requests


@dataclass(frozen=True)
class ControlResult:
    """What a control request achieved, for the browser's notification."""

    ok: bool
    text: str


class Commander:
    """Sends the dashboard's requests; every method checks :func:`authorize` first."""

    def __init__(self, node: Node, timeout_s: float) -> None:
        self._node = node
        self._timeout_s = timeout_s
        self._estop_pub: Publisher[m.EStop] = node.publisher(keys.ESTOP)
        self._mode_key = keys.MODE.key(node.robot_id)
        self._channels_key = keys.CHANNELS.key(node.robot_id)
        self._mode_stamp = node.header_stamper(m.ModeRequest)
        self._channels_stamp = node.header_stamper(m.ChannelsRequest)
        self.last_mode_reply: m.ModeReply | None = None
        self.last_channels: m.ChannelsReply | None = None

    def _check(self, client_id: int | None, action: str) -> None:
        require(client_id, action)

    def send_estop(self, client_id: int | None, reason: str = "dashboard e-stop") -> None:
        """The fire-and-forget EStop (event QoS: real-time, never dropped). Never refused."""
        self._estop_pub.put(m.EStop(header=self._estop_pub.header(), reason=f"{reason} (client {client_id})"))
        log.warning("e-stop sent by client %s", client_id)

    def estop(self, client_id: int | None, reason: str = "dashboard e-stop") -> ControlResult:
        """EStop first (the fastest path), then the mode request that reports the state the robot applied."""
        self.send_estop(client_id, reason)
        return self._mode(client_id, "ESTOP", reason)

    def set_mode_after_estop(self, client_id: int | None, reason: str = "dashboard e-stop") -> ControlResult:
        """The ESTOP mode request that follows :meth:`send_estop` (never refused either)."""
        return self._mode(client_id, "ESTOP", reason)

    def set_mode(self, client_id: int | None, mode: str, reason: str = "") -> ControlResult:
        self._check(client_id, f"mode {mode}")
        return self._mode(client_id, mode, reason)

    def _mode(self, client_id: int | None, mode: str, reason: str) -> ControlResult:
        req = m.ModeRequest(
            header=self._mode_stamp(),
            mode=mode,  # type: ignore[arg-type]
            reason=reason or f"dashboard client {client_id}",
        )
        try:
            reply = self._node.request(self._mode_key, req, m.ModeReply, timeout_s=self._timeout_s)
        except TransportError as exc:
            log.warning("mode %s: %s", mode, exc)
            return ControlResult(False, f"Mode {mode}: no answer from the robot ({exc})")
        self.last_mode_reply = reply
        log.info(
            "mode %s requested by client %s: applied %s (%s)",
            mode,
            client_id,
            reply.mode,
            "ok" if reply.ok else reply.detail,
        )
        text = f"Mode now {reply.mode}" + ("" if reply.ok else f" (refused: {reply.detail})")
        if not reply.ok and mode == "TELEOP":
            text += ". The status panel's leader − follower row shows every joint's deviation."
        return ControlResult(reply.ok, text)

    def set_channels(
        self,
        client_id: int | None,
        *,
        pedal: bool | None = None,
        force: bool | None = None,
        guidance: bool | None = None,
    ) -> ControlResult:
        self._check(client_id, f"channels pedal={pedal} force={force} guidance={guidance}")
        req = m.ChannelsRequest(header=self._channels_stamp(), pedal=pedal, force=force, guidance=guidance)
        try:
            reply = self._node.request(self._channels_key, req, m.ChannelsReply, timeout_s=self._timeout_s)
        except TransportError as exc:
            log.warning("channels: %s", exc)
            return ControlResult(False, f"Channels: no answer from the station ({exc})")
        self.last_channels = reply
        log.info(
            "channels set by client %s: pedal %s, force %s, guidance %s",
            client_id,
            reply.pedal,
            reply.force,
            reply.guidance,
        )
        return ControlResult(
            True,
            f"Feedback: pedal {_onoff(reply.pedal)}, force {_onoff(reply.force)}, guidance {_onoff(reply.guidance)}",
        )

    def query_channels(self) -> m.ChannelsReply | None:
        """The station's channels as they are (an empty request changes nothing)."""
        req = m.ChannelsRequest(header=self._channels_stamp())
        try:
            self.last_channels = self._node.request(self._channels_key, req, m.ChannelsReply, timeout_s=self._timeout_s)
        except TransportError:
            return None
        return self.last_channels

    def close(self) -> None:
        self._estop_pub.undeclare()


def _onoff(on: bool) -> str:
    return "on" if on else "off"


# --------------------------------------------------------------------------- virtual operator


@dataclass(frozen=True)
class ArmTarget:
    """An end-effector target in the robot base frame, the joints IK found for it, and how close they get.

    ``pos_err_m`` and ``rot_err_rad`` are what forward kinematics of ``q_rad`` misses the target by;
    ``reachable`` is whether both are within the operator's tolerances. ``at_limit`` names the joints
    the solution had to stop at their (margin-shrunk) limits.
    """

    pos_m: np.ndarray
    R: np.ndarray
    q_rad: np.ndarray
    reachable: bool
    pos_err_m: float = 0.0
    rot_err_rad: float = 0.0
    at_limit: tuple[str, ...] = ()

    def describe(self) -> str:
        """What the operator panel says about this hand."""
        if self.reachable:
            return "ok" + (f" (at limit: {', '.join(self.at_limit)})" if self.at_limit else "")
        why = f" at limit: {', '.join(self.at_limit)}" if self.at_limit else ""
        return f"**out of reach** by {self.pos_err_m * 1e3:.0f} mm, {math.degrees(self.rot_err_rad):.0f}°" + (
            f" ({why.strip()})" if why else ""
        )


def _rotation_angle_rad(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Angle of the rotation between two rotation matrices."""
    c = (float(np.trace(R_a.T @ R_b)) - 1.0) / 2.0
    return math.acos(max(-1.0, min(1.0, c)))


class VirtualOperator:
    """A simulated operator driven from the browser: hands by IK, foot by the inverse pedal map.

    Joint targets always stay ``joint_margin_rad`` inside the description's joint limits
    (the robot clamps anything closer than its own ``safety.joint_margin_rad``, 0.01 rad,
    and a simulated leader pulled onto a limit sags past it), so what the browser asks
    for is what the robot is told. A target IK cannot meet within ``reach_tol_m`` and
    ``reach_tol_rad`` is reported out of reach, with by how much and at which limits.

    Thread-safety: setters run in viser's callback threads, :meth:`input` in the
    publishing loop; one lock guards the state, and each arm has its own
    :class:`ArmModel` (not thread-safe) used only under that lock.
    """

    def __init__(
        self,
        pedal_cfg: PedalCueConfig | None = None,
        ik_iters: int = 60,
        *,
        joint_margin_rad: float = 0.03,
        reach_tol_m: float = 0.005,
        reach_tol_rad: float = 0.05,
    ) -> None:
        self._lock = threading.Lock()
        self._pedal_cfg = pedal_cfg or PedalCueConfig()
        self._ik_iters = ik_iters
        self.reach_tol_m = reach_tol_m
        self.reach_tol_rad = reach_tol_rad
        self.q_min_rad = np.asarray(PIPER.q_min_rad, dtype=np.float64) + joint_margin_rad
        self.q_max_rad = np.asarray(PIPER.q_max_rad, dtype=np.float64) - joint_margin_rad
        if np.any(self.q_min_rad >= self.q_max_rad):
            raise ValueError(f"joint margin {joint_margin_rad} rad leaves no joint range")
        self._models = {side: ArmModel() for side in SIDES}
        for model in self._models.values():
            # IK keeps every iterate inside these bounds: the margin-shrunk range is the one it searches.
            model.q_min_rad = self.q_min_rad.copy()
            model.q_max_rad = self.q_max_rad.copy()
        self._T_base_arm = {side: np.asarray(T_base_armbase(side), dtype=np.float64) for side in SIDES}
        self._T_arm_base = {side: invert_transform(T) for side, T in self._T_base_arm.items()}
        self._targets: dict[str, ArmTarget] = {}
        self._twist = m.Twist2D()
        self._gripper_m = np.zeros(len(GRIPPER_NAMES))
        self.enabled = False

    # -- hands --------------------------------------------------------------------

    def clamp_joints(self, q_rad: np.ndarray) -> np.ndarray:
        """One arm's joints (6,) moved inside the margin-shrunk limits."""
        out: np.ndarray = np.clip(np.asarray(q_rad, dtype=np.float64), self.q_min_rad, self.q_max_rad)
        return out

    def _at_limit(self, side: str, q: np.ndarray) -> tuple[str, ...]:
        on = (q <= self.q_min_rad + 1e-9) | (q >= self.q_max_rad - 1e-9)
        return tuple(prefixed(side, ARM_JOINTS[j]) for j in np.nonzero(on)[0])

    def _judge(self, side: str, q: np.ndarray, pos_m: np.ndarray, R: np.ndarray) -> ArmTarget:
        """The target as FK of ``q`` really meets it (base frame)."""
        pos_a, R_a = self._models[side].fk(q)
        T = self._T_base_arm[side]
        pos_err = float(np.linalg.norm(T[:3, :3] @ pos_a + T[:3, 3] - pos_m))
        rot_err = _rotation_angle_rad(T[:3, :3] @ R_a, R)
        return ArmTarget(
            pos_m=np.asarray(pos_m, dtype=np.float64),
            R=np.asarray(R, dtype=np.float64),
            q_rad=q,
            reachable=pos_err <= self.reach_tol_m and rot_err <= self.reach_tol_rad,
            pos_err_m=pos_err,
            rot_err_rad=rot_err,
            at_limit=self._at_limit(side, q),
        )

    def seed_from_joints(self, arm_q_rad: np.ndarray, gripper_m: np.ndarray | None = None) -> dict[str, ArmTarget]:
        """Start from where the robot is: targets = FK of its joints, moved inside the margin if need be.

        A follower resting on a limit (PiPER's folded rest pose has J2 and J3 on theirs) is seeded a
        margin away from it, so the first input already lies in the range the robot accepts unclamped.
        """
        q_all = np.asarray(arm_q_rad, dtype=np.float64).reshape(len(SIDES), -1)
        with self._lock:
            for i, side in enumerate(SIDES):
                q = self.clamp_joints(q_all[i])
                pos_a, R_a = self._models[side].fk(q)
                T = self._T_base_arm[side]
                self._targets[side] = self._judge(side, q, T[:3, :3] @ pos_a + T[:3, 3], T[:3, :3] @ R_a)
            if gripper_m is not None:
                self._gripper_m = np.clip(np.asarray(gripper_m, dtype=np.float64), 0.0, PIPER.gripper_max_m)
            return dict(self._targets)

    def set_ee_target(self, side: str, pos_m: np.ndarray, R: np.ndarray) -> ArmTarget:
        """Move one hand's target (base frame); IK from the previous solution keeps the arm's branch."""
        if side not in self._T_base_arm:
            raise ValueError(f"unknown arm {side!r}; arms are {', '.join(SIDES)}")
        pos_m = np.asarray(pos_m, dtype=np.float64)
        R = np.asarray(R, dtype=np.float64)
        with self._lock:
            prev = self._targets.get(side)
            q0 = prev.q_rad if prev is not None else self.clamp_joints(np.zeros(6))
            T = self._T_arm_base[side]
            pos_a = T[:3, :3] @ pos_m + T[:3, 3]
            R_a = T[:3, :3] @ R
            q, _ = self._models[side].ik(pos_a, R_a, q0, iters=self._ik_iters)
            target = self._judge(side, self.clamp_joints(q), pos_m, R)
            self._targets[side] = target
            return target

    def ee_of(self, side: str, q_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Forward kinematics of one arm, in the base frame."""
        with self._lock:
            pos_a, R_a = self._models[side].fk(np.asarray(q_rad, dtype=np.float64))
        T = self._T_base_arm[side]
        return T[:3, :3] @ pos_a + T[:3, 3], T[:3, :3] @ R_a

    def target(self, side: str) -> ArmTarget | None:
        with self._lock:
            return self._targets.get(side)

    def set_gripper(self, index: int, opening_m: float) -> None:
        with self._lock:
            self._gripper_m[index] = min(max(float(opening_m), PIPER.gripper_min_m), PIPER.gripper_max_m)

    def gripper(self, index: int) -> float:
        with self._lock:
            return float(self._gripper_m[index])

    # -- foot ---------------------------------------------------------------------

    def set_twist(self, twist: m.Twist2D) -> None:
        with self._lock:
            self._twist = twist

    @property
    def twist(self) -> m.Twist2D:
        with self._lock:
            return self._twist

    def pedal_target(self) -> np.ndarray:
        with self._lock:
            twist = self._twist
        return np.asarray(twist_to_pedal(twist, self._pedal_cfg), dtype=np.float64)

    # -- output -------------------------------------------------------------------

    def ready(self) -> bool:
        with self._lock:
            return all(side in self._targets for side in SIDES)

    def input(self, header: m.Header) -> m.OperatorInput:
        """The OperatorInput for now; needs targets for both arms (see :meth:`seed_from_joints`)."""
        pedal = self.pedal_target()
        with self._lock:
            q = np.concatenate([self._targets[side].q_rad for side in SIDES])
            grip = self._gripper_m.copy()
        return m.OperatorInput(
            header=header,
            pedal_target_rad=m.f64(pedal),
            arm_joint_names=tuple(ARM_JOINT_NAMES),
            arm_q_target_rad=m.f64(q),
            gripper_m=m.f64(grip),
        )
