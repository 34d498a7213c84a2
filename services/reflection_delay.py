"""Force reflection into a stiff wall over a delayed, lossy link: the leader/follower loop, faster than real time.

The station's reflection (:class:`~tripilot.shared.feedback.reflection.ForceReflection`, with its passivity
observer/controller and delay scheduling), the simulated leader arms pushed by a simulated hand
(:class:`~tripilot.services.station.sim_devices.SimLeaderArms`, MuJoCo) and the MuJoCo follower robot
(:class:`~tripilot.services.robot.mujoco_backend.MujocoBackend`, scene ``reflection_wall``, driven with the
robot service's gains and velocity feed-forward, its follower port booked as the robot books it) run on one
simulated clock. Between them, one delay line per direction: a one-way delay with uniform jitter that never
reorders (a TCP stream bunches bytes, it does not shuffle them) and random loss, so the run is repeatable
from a seed and takes a fraction of its simulated time. The rates are the system's: state 200 Hz, leader
loop 250 Hz, commands 100 Hz.

The hand is a spring-damper (the simulated leader's hand stiffness) pulling the right leader's joint 1 toward
a target that ramps into the wall, holds, then lets go. Used by ``benchmarks/exp_reflection_delay.py`` (the
before/after plot in docs/feedback.md) and ``tests/test_reflection_delay.py``.

:func:`push_through_services` is the same push through the real services, in real time: a running ``tripilot
robot --scene reflection_wall`` and ``tripilot station --set operator_source=dashboard`` (:data:`STATION_OFF` for
the negative control), wherever they run; the caller's Zenoh node is the operator's hand (OperatorInput hand
targets for the simulated leaders) and its recorder (the station's commands, its arm cue, the robot's state).
``tests/test_system.py`` runs it between network-namespace hosts over a lossy UDP link.
"""

from __future__ import annotations

import dataclasses
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from tripilot.services.robot.backend import ArmTargets
from tripilot.services.robot.mujoco_backend import MujocoBackend, MujocoBackendConfig
from tripilot.services.robot.service import RobotServiceConfig, follower_dq
from tripilot.services.station.sim_devices import SimLeaderArms
from tripilot.shared import description as desc
from tripilot.shared import keys
from tripilot.shared import messages as m
from tripilot.shared.devices import LeaderCommand
from tripilot.shared.dynamics import ArmModel
from tripilot.shared.feedback.passivity import FollowerPort, PassivityConfig, RoundTrip
from tripilot.shared.feedback.reflection import ForceReflection, ReflectionConfig
from tripilot.shared.transport import Node

#: The pushing joint: the right arm's joint 1 (its index among the 12 arm joints).
JOINT = 6
_DT_S = 0.001
_STATE_EVERY, _HAPTICS_EVERY, _COMMAND_EVERY = 5, 4, 10  # ms: 200, 250 and 100 Hz


@dataclass(frozen=True)
class WallRunConfig:
    delay_ms: float = 75.0  # one way, each direction
    jitter_ms: float = 15.0
    loss: float = 0.03  # per message, each direction
    seed: int = 0
    push_rad: float = -0.35  # the hand's target for the right joint 1 (contact near -0.12 rad)
    ramp_s: float = 1.0
    hold_s: float = 5.0
    release_s: float = 2.5
    passivity: PassivityConfig = field(default_factory=PassivityConfig)
    schedule: bool = True  # pass the measured round trip to the delay scheduling


@dataclass
class WallRun:
    """The run's traces (one row per leader tick) and its figures."""

    t_s: np.ndarray
    q_lead_rad: np.ndarray  # the pushing joint, leader
    q_fol_rad: np.ndarray  # the same joint, follower
    tau_ff_nm: np.ndarray  # what the leader joint was sent
    w_j: np.ndarray  # the passivity observer on that joint
    damping_nms: np.ndarray
    contacts: np.ndarray
    t_contact_s: float | None
    t_release_s: float
    figures: dict[str, float] = field(default_factory=dict)


class DelayLine:
    """One direction of the link: delay plus uniform jitter, in order, with random loss."""

    def __init__(self, delay_s: float, jitter_s: float, loss: float, rng: np.random.Generator) -> None:
        self._delay, self._jitter, self._loss, self._rng = delay_s, jitter_s, loss, rng
        self._q: deque[tuple[float, Any]] = deque()
        self._last = 0.0
        self.sent = self.lost = 0

    def send(self, t_s: float, item: Any) -> None:
        self.sent += 1
        if self._rng.random() < self._loss:
            self.lost += 1
            return
        t = t_s + self._delay + (self._rng.uniform(-self._jitter, self._jitter) if self._jitter else 0.0)
        self._last = max(t, self._last)
        self._q.append((self._last, item))

    def newest(self, t_s: float) -> Any | None:
        """The newest item delivered by ``t_s`` (the older ones are superseded: a latest-value stream)."""
        out = None
        while self._q and self._q[0][0] <= t_s:
            out = self._q.popleft()[1]
        return out


def run_wall(cfg: WallRunConfig | None = None) -> WallRun:
    cfg = cfg or WallRunConfig()
    rng = np.random.default_rng(cfg.seed)
    down = DelayLine(cfg.delay_ms * 1e-3, cfg.jitter_ms * 1e-3, cfg.loss, rng)
    up = DelayLine(cfg.delay_ms * 1e-3, cfg.jitter_ms * 1e-3, cfg.loss, rng)
    clock = [0.0]
    q0 = np.zeros(12)
    leaders = SimLeaderArms(q0=q0, clock=lambda: clock[0])
    leaders.connect()
    robot_cfg = RobotServiceConfig()
    follower = MujocoBackend(MujocoBackendConfig(scene="reflection_wall", cameras_enabled=False))
    follower.connect()
    port = FollowerPort([ArmModel(), ArmModel()])
    refl = [ForceReflection(ArmModel(), ReflectionConfig(), passivity=cfg.passivity) for _ in desc.SIDES]
    kp_f, kd_f = np.full(12, robot_cfg.gains.kp), np.full(12, robot_cfg.gains.kd)
    dq_max = np.tile(desc.PIPER.dq_max_radps, 2)
    grip = np.full(2, desc.PIPER.gripper_max_m)
    t_release = cfg.ramp_s + cfg.hold_s
    t_end = t_release + cfg.release_s
    q_target = q0.copy()
    state: tuple[np.ndarray, np.ndarray, np.ndarray, int] | None = None
    round_trip = RoundTrip()  # the station's own estimator, on the simulated clock
    last_cmd = -1
    seq = 0
    rows: list[tuple[float, ...]] = []
    t_contact: float | None = None
    n = round(t_end / _DT_S)
    for k in range(1, n + 1):
        t = k * _DT_S
        clock[0] = t
        # The operator's hand: ramp into the wall, hold, let go.
        hand = q0.copy()
        hand[JOINT] = cfg.push_rad * min(1.0, t / cfg.ramp_s)
        leaders.set_hand_target(hand if t < t_release else None)
        follower.step(t)
        if k % _STATE_EVERY == 0:  # the robot: newest command -> targets; state (and its port energy) -> up
            cmd = down.newest(t)
            if cmd is not None:
                q_target, dq_cmd, cseq = cmd
                follower.write_arms(
                    ArmTargets(
                        q_rad=q_target,
                        dq_radps=follower_dq(dq_cmd, robot_cfg.gains, dq_max, ramping=False),
                        kp=kp_f,
                        kd=kd_f,
                        tau_ff_nm=np.zeros(12),
                        gripper_m=grip,
                    )
                )
                last_cmd = cseq
            s = follower.read()
            port.step(q_target, s.arm_q_rad, s.arm_tau_nm)
            up.send(t, (s.arm_q_rad.copy(), s.arm_tau_nm.copy(), port.ledger.e_in_j.copy(), last_cmd))
            if t_contact is None and s.contacts > 0:
                t_contact = t
        if k % _HAPTICS_EVERY == 0:  # the station's leader loop
            got = up.newest(t)
            if got is not None:
                state = got
                round_trip.echo(got[3], round(t * 1e9))
            rtt = round_trip.rtt_s if cfg.schedule else None
            lead = leaders.read()
            outs = []
            for i in range(2):
                sl = slice(6 * i, 6 * i + 6)
                tau = q_f = e_in = None
                if state is not None:
                    q_f, tau, e_in = state[0][sl], state[1][sl], state[2][sl]
                outs.append(
                    refl[i].step(
                        lead.q_rad[sl], tau, q_f, t, dq_lead=lead.dq_radps[sl], follower_energy_in_j=e_in, rtt_s=rtt
                    )
                )
            leaders.write(
                LeaderCommand(
                    q_rad=lead.q_rad.copy(),
                    dq_radps=np.zeros(12),
                    kp=np.concatenate([o.kp for o in outs]),
                    kd=np.concatenate([o.kd for o in outs]),
                    tau_ff_nm=np.concatenate([o.tau_ff_nm for o in outs]),
                )
            )
            r = outs[1]
            j = JOINT - 6
            fol_q = state[0][JOINT] if state is not None else 0.0
            rows.append(
                (
                    t,
                    lead.q_rad[JOINT],
                    fol_q,
                    r.tau_ff_nm[j],
                    r.passivity_w_j[j],
                    r.passivity_damping_nms[j],
                    float(follower.read().contacts),
                )
            )
        if k % _COMMAND_EVERY == 0:  # the station's command loop
            lead = leaders.read()
            seq += 1
            round_trip.sent(seq, round(t * 1e9))
            down.send(t, (lead.q_rad.copy(), lead.dq_radps.copy(), seq))
    follower.close()
    a = np.asarray(rows)
    out = WallRun(
        t_s=a[:, 0],
        q_lead_rad=a[:, 1],
        q_fol_rad=a[:, 2],
        tau_ff_nm=a[:, 3],
        w_j=a[:, 4],
        damping_nms=a[:, 5],
        contacts=a[:, 6],
        t_contact_s=t_contact,
        t_release_s=t_release,
    )
    out.figures = wall_figures(out)
    return out


def wall_figures(r: WallRun) -> dict[str, float]:
    """The three pass criteria as numbers: settled contact motion, the worst energy balance, ringing after release."""
    t = r.t_s
    settle_from = (r.t_contact_s if r.t_contact_s is not None else r.t_release_s) + 3.0
    held = (t >= settle_from) & (t < r.t_release_s)
    after = t >= r.t_release_s + 1.0
    p2p = float(np.ptp(r.q_lead_rad[held])) if held.any() else float("nan")
    ring = float("nan")
    if after.sum() > 2:
        # Ringing, not the slow drift of a let-go arm: the motion about its own straight-line trend.
        tail, tt = r.q_lead_rad[after], t[after]
        ring = float(np.ptp(tail - np.polyval(np.polyfit(tt, tail, 1), tt)))
    return {
        "contact_s": float("nan") if r.t_contact_s is None else r.t_contact_s,
        "held_p2p_rad": p2p,
        "w_min_j": float(r.w_j.min()),
        "after_release_ring_rad": ring,
        "damping_max_nms": float(r.damping_nms.max()),
    }


def off(cfg: WallRunConfig) -> WallRunConfig:
    """The same run with the passivity controller and the delay scheduling off (the negative control)."""
    return dataclasses.replace(cfg, passivity=dataclasses.replace(cfg.passivity, enabled=False), schedule=False)


#: ``tripilot station`` options for the negative control: no passivity controller, no delay scheduling.
STATION_OFF = (
    "--set",
    "passivity.enabled=false",
    "--set",
    "passivity.gain_rtt_ms=0",
    "--set",
    "passivity.kd_per_rtt_s=[0,0,0,0,0,0]",
)

#: The station's hands let go once its newest OperatorInput is this old (``operator_source=dashboard``).
_HANDS_OFF_AFTER_S = 0.5


def push_through_services(
    node: Node,
    cfg: WallRunConfig,
    *,
    on_engaged: Callable[[], None] | None = None,
    engage_timeout_s: float = 90.0,
) -> WallRun:
    """The hand's push through running services: wait for TELEOP, ramp into the wall, hold, let go.

    ``on_engaged`` runs once the robot is in TELEOP, before the push: where the caller turns the link's loss
    on. Zenoh does not resend its declarations over a lossy ``udp/`` link, so a session that starts on one
    can lose, for good, the subscriber declaration that makes a publisher send at all (docs/deploy.md).

    The leader's joint comes from the station's commands as ``node`` receives them, W and the torque sent from
    its arm cue, the follower and its contacts from the robot's state; times are the senders' stamps (one
    host's CLOCK_MONOTONIC, network namespaces included) from the start of the ramp."""
    lead: list[tuple[float, float]] = []
    cue: list[tuple[float, float, float, float]] = []
    fol: list[tuple[float, float, int, bool]] = []
    t0 = [0.0]

    def on_cmd(rec: Any) -> None:
        lead.append((rec.msg.header.t_mono_ns * 1e-9 - t0[0], float(rec.msg.arm_q_rad[JOINT])))

    def on_cue(rec: Any) -> None:
        c = rec.msg
        if c.passivity_w_j is not None:
            t = c.header.t_mono_ns * 1e-9 - t0[0]
            cue.append(
                (t, float(c.passivity_w_j[JOINT]), float(c.tau_ff_nm[JOINT]), float(c.passivity_damping_nms[JOINT]))
            )

    def on_state(rec: Any) -> None:
        s = rec.msg
        t = s.header.t_mono_ns * 1e-9 - t0[0]
        fol.append((t, float(s.arm_q_rad[JOINT]), int(s.contacts), s.mode != "TELEOP"))

    state = node.latest(keys.ROBOT_STATE, m.RobotState, on_message=on_state)
    commands = node.latest(keys.COMMAND, m.WholeBodyCommand, on_message=on_cmd)
    arm_cues = node.latest(keys.ARM_CUE, m.ArmCue, on_message=on_cue)
    pub = node.publisher(keys.OPERATOR_INPUT)
    hand = np.zeros(12)

    def send(q: np.ndarray) -> None:
        pub.put(
            m.OperatorInput(
                header=pub.header(),
                pedal_target_rad=m.f64(np.zeros(3)),
                arm_joint_names=desc.ARM_JOINT_NAMES,
                arm_q_target_rad=m.f64(q),
                gripper_m=m.f64(np.full(2, desc.PIPER.gripper_max_m)),
            )
        )

    deadline = time.monotonic() + engage_timeout_s
    while not ((s := state.get()) is not None and s.msg.mode == "TELEOP"):
        if time.monotonic() > deadline:
            seen = "no robot state" if s is None else f"the robot in {s.msg.mode}"
            raise TimeoutError(f"the robot never reached TELEOP within {engage_timeout_s:.0f} s ({seen})")
        send(hand)
        time.sleep(0.02)
    if on_engaged is not None:
        on_engaged()
    t0[0] = time.monotonic()
    for buf in (lead, cue, fol):
        buf.clear()
    t_release = cfg.ramp_s + cfg.hold_s
    while (t := time.monotonic() - t0[0]) < t_release:  # the hand: ramp into the wall, hold
        hand[JOINT] = cfg.push_rad * min(1.0, t / cfg.ramp_s)
        send(hand)
        time.sleep(0.02)
    # No more hand targets: the station's hands let go; wait for the commands covering the release.
    end = t_release + _HANDS_OFF_AFTER_S + cfg.release_s
    deadline = time.monotonic() + end - t_release + 15.0
    while not (lead and lead[-1][0] > end - 0.3):
        if time.monotonic() > deadline:
            raise TimeoutError(f"the station's commands stopped arriving ({len(lead)} received)")
        time.sleep(0.05)
    for sub in (state, commands, arm_cues):
        sub.undeclare()
    pub.undeclare()
    a, c, f = (np.asarray(x, dtype=np.float64) for x in (list(lead), list(cue), list(fol)))
    if not (len(a) and len(c) and len(f)):
        raise RuntimeError(f"nothing to judge: {len(a)} commands, {len(c)} arm cues, {len(f)} robot states")
    contact = f[f[:, 2] > 0, 0]
    contact = contact[contact >= 0.0]
    run = WallRun(
        t_s=a[:, 0],
        q_lead_rad=a[:, 1],
        q_fol_rad=np.interp(a[:, 0], f[:, 0], f[:, 1]),
        tau_ff_nm=np.interp(a[:, 0], c[:, 0], c[:, 2]),
        w_j=np.interp(a[:, 0], c[:, 0], c[:, 1]),
        damping_nms=np.interp(a[:, 0], c[:, 0], c[:, 3]),
        contacts=np.interp(a[:, 0], f[:, 0], f[:, 2]),
        t_contact_s=float(contact[0]) if contact.size else None,
        t_release_s=t_release + _HANDS_OFF_AFTER_S,
    )
    run.figures = wall_figures(run)
    # The robot leaving TELEOP inside the judged span (from 3 s after contact on): a command over the watchdog's
    # 100 ms late by its sender's clock, which a link with 30 ms of jitter does not make; a host that stalled did.
    judged = f[:, 0] >= (run.t_contact_s if run.t_contact_s is not None else run.t_release_s) + 3.0
    held = f[judged, 3] > 0
    run.figures["holds_judged"] = float(np.count_nonzero(held[1:] & ~held[:-1]) + (1 if held.size and held[0] else 0))
    return run
