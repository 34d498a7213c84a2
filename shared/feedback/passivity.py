"""Time-domain passivity for force reflection over a delayed network (docs/feedback.md, "Passivity").

Eq. (1) closes a force loop over the network: the follower's contact torque comes back to the leader one
round trip late. Against a stiff wall that delay turns the loop active, and the leader buzzes or bounces.
The time-domain passivity approach (Ryu, Kwon & Hannaford, IEEE TRA 20(2), 2004; Ryu, Artigas & Preusche,
IEEE TRO 26(4), 2010, "A passivity controller for stable bilateral teleoperation with time-varying
communication delay") treats the network as a two-port and watches its energy at both ends, per joint:

* **Follower port** (the robot, :class:`PortLedger`): the network drives the follower's joint target at
  ``dq_target`` and receives the contact torque ``tau_c = effort - g(q)``; the work flowing *into* the
  network over one control tick is ``-tau_c . d(q_target)``. The environment puts energy in when it pushes
  the target back (a compressed contact releasing), takes it out when the target is driven into it.
* **Leader port** (the station, :class:`LeaderPassivity`): the network renders the reflected torque
  ``tau_net`` on the leader, and the work flowing *out* of the network into the leader over one tick is
  ``tau_net . d(q_lead)``.

Each side splits its port's work into cumulative input and output energy and sends both, cumulative, with
every message (the robot in its RobotState, the station in its WholeBodyCommand). A cumulative sum stays
right when messages are lost or arrive late: the newest one received carries everything before it.

**Observer** (leader side): ``W = s . E_in_follower(received) - E_out_leader``. With force scale ``s`` the
leader may get at most ``s`` times the energy the environment gave back; ``W < 0`` means the network (its
delay) has generated energy and is pushing it into the operator's hand.

**Controller** (leader side, impedance causality): when the torque about to be rendered would take ``W``
below zero over the next tick, it adds a damping ``alpha`` (N m s/rad) on the leader joint, just enough
to dissipate the deficit: ``alpha = -W_next / (dt . dq^2)``, at most ``damping_max_nms``. Energy it cannot
dissipate (a joint almost at rest) shows in ``W`` and is dissipated as soon as the joint moves. The damping
goes on the leader's MIT kd field, so the joint's own driver applies it at its own rate: rendered as a
feed-forward torque at the station's 250 Hz, a damping this large would chatter (``alpha . dt / I`` is well
above 2 on joint 1). The ledger books it as ``-alpha . dq`` over the tick.

**Delay scheduling** on top: the reflection scale falls and the leader's firmware damping rises with the
measured round trip (``s_eff = s / (1 + rtt / gain_rtt_ms)``, ``kd_eff = kd + kd_per_rtt_s . rtt``), so a
long link renders a softer, better damped wall before the controller has anything to do: at 150 ms the
scale is a third of the paper's and joint 1 gets 6.8 N m s/rad more damping (the operator feels a softer
wall and a heavier arm, the usual price of delay; the defaults came from the wall experiment in
``services/reflection_delay.py``).

What is not here: the follower port's own passivity controller (an admittance-type one would alter the
robot's joint targets). Both ports' ledgers travel on the wire (RobotState, WholeBodyCommand), so the
leader-to-follower balance can be observed from a recording; nothing acts on it.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from ..config import setting

_J = 6


class GravityModel(Protocol):
    """What the follower port needs of :class:`tripilot.shared.dynamics.ArmModel`."""

    def gravity(self, q: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class PassivityConfig:
    """The reflection channel's time-domain passivity observer/controller and its delay scheduling."""

    enabled: bool = setting(True, "Passivity controller on the reflection channel (the observer always runs)")
    damping_max_nms: tuple[float, float, float, float, float, float] = setting(
        (40.0, 40.0, 20.0, 2.0, 2.0, 2.0),
        "Largest damping the passivity controller adds per leader joint, through its MIT kd field (the paper's "
        "kd 0.1 alone is 4.5, 6 and 2.5 N m s/rad on J1-3)",
        min=0.0,
        unit="N m s/rad",
    )
    gain_rtt_ms: float = setting(
        75.0,
        "Delay-scheduled reflection scale: s_eff = s / (1 + rtt / gain_rtt_ms); 0 = no scheduling",
        min=0.0,
        unit="ms",
    )
    damping_release_s: float = setting(
        0.3,
        "The controller's damping decays with this time constant once no longer needed, instead of switching off "
        "(more dissipation is always passive; on/off damping chatters)",
        min=0.0,
        unit="s",
    )
    kd_per_rtt_s: tuple[float, float, float, float, float, float] = setting(
        (1.0, 1.0, 1.0, 0.25, 0.25, 0.25),
        "Delay-scheduled leader damping: kd_eff = kd + kd_per_rtt_s * rtt (MIT wire kd per second of round trip; "
        "at 150 ms, +0.15 on J1-3: 6.8, 9 and 3.8 N m s/rad)",
        min=0.0,
        unit="N m s/rad per s",
    )


class PortLedger:
    """Cumulative energy through one network port, per joint: ``e_in_j`` into the network, ``e_out_j`` out."""

    def __init__(self, n: int) -> None:
        self.e_in_j = np.zeros(n)
        self.e_out_j = np.zeros(n)

    def add(self, work_in_j: np.ndarray) -> None:
        """Book one interval's work into the network (negative: out of it)."""
        self.e_in_j += np.maximum(work_in_j, 0.0)
        self.e_out_j += np.maximum(-work_in_j, 0.0)


class FollowerPort:
    """The robot's end, all arm joints: books ``-tau_c . d(q_target)`` per state tick, ``tau_c = effort - g(q)``.

    ``gravity`` is one model per arm (six joints each, in order), e.g. :class:`tripilot.shared.dynamics.ArmModel`.
    """

    def __init__(self, gravity: Sequence[GravityModel]) -> None:
        self._gravity = list(gravity)
        self.ledger = PortLedger(_J * len(self._gravity))
        self._q_prev: np.ndarray | None = None

    def step(self, q_target_rad: np.ndarray, q_rad: np.ndarray, tau_nm: np.ndarray) -> None:
        """The follower tracks ``q_target_rad``; ``q_rad``/``tau_nm`` are its measured joints and effort."""
        target = np.asarray(q_target_rad, dtype=np.float64)
        if self._q_prev is not None:
            g = np.concatenate([gm.gravity(q_rad[_J * i : _J * i + _J]) for i, gm in enumerate(self._gravity)])
            self.ledger.add(-(np.asarray(tau_nm, dtype=np.float64) - g) * (target - self._q_prev))
        self._q_prev = target.copy()

    def step_idle(self, q_target_rad: np.ndarray) -> None:
        """The follower is not tracking (held, disabled): nothing booked; the next booking starts here."""
        self._q_prev = np.asarray(q_target_rad, dtype=np.float64).copy()


@dataclass(frozen=True)
class PassivityOutput:
    """One leader tick of one arm: the damping torque to add and the energy balance, per joint."""

    tau_pc_nm: np.ndarray
    damping_nms: np.ndarray
    w_j: np.ndarray  # s . E_in(follower, received since observed) - E_out(leader, since then), J
    observed: bool  # the follower reported its energy (otherwise nothing is observed nor controlled)


class LeaderPassivity:
    """The station's end for one arm: books the leader port, observes W, adds damping when W would go negative."""

    def __init__(self, cfg: PassivityConfig | None = None) -> None:
        self.cfg = cfg or PassivityConfig()
        self.ledger = PortLedger(_J)
        self._alpha_max = np.asarray(self.cfg.damping_max_nms, dtype=np.float64)
        self._q_prev: np.ndarray | None = None
        self._tau_prev = np.zeros(_J)  # the network torque (reflected term + controller) rendered since then
        self._alpha = np.zeros(_J)  # the damping added last tick
        self._remote_in = np.zeros(_J)
        self._avail_j = np.zeros(_J)  # s . the follower's input energy, each increment at the scale of its arrival
        self._out_base_j = np.zeros(_J)  # the leader's output energy when observing began
        self.observed = False

    def remote(self, e_in_follower_j: np.ndarray | None, scale: np.ndarray) -> None:
        """The follower's cumulative input energy from the newest state (cumulative: a lost one costs nothing).

        Each increment is credited at the scale in force when it arrives, so a scale that falls with the delay
        never rewrites the past.
        """
        if e_in_follower_j is None or len(e_in_follower_j) != _J:
            return
        e = np.asarray(e_in_follower_j, dtype=np.float64)
        if not self.observed:
            self._remote_in = e.copy()  # the robot's ledger predates us: both start from where they are
            self._out_base_j = self.ledger.e_out_j.copy()
            self.observed = True
            return
        gained = np.maximum(e - self._remote_in, 0.0)  # a reordered older state adds nothing
        self._remote_in = np.maximum(self._remote_in, e)
        self._avail_j += np.asarray(scale, dtype=np.float64) * gained

    def step(
        self, q_lead_rad: np.ndarray, dq_lead_radps: np.ndarray, tau_net_nm: np.ndarray, dt_s: float
    ) -> PassivityOutput:
        """Book the last tick's work, then the damping for the torque ``tau_net_nm`` about to be rendered."""
        q = np.asarray(q_lead_rad, dtype=np.float64)
        if self._q_prev is not None:
            # Work out of the network into the leader over the last tick: the torque it rendered times the motion.
            self.ledger.add(-self._tau_prev * (q - self._q_prev))
        self._q_prev = q.copy()
        w = self.w_j()
        tau_net = np.asarray(tau_net_nm, dtype=np.float64)
        alpha = np.zeros(_J)
        if self.observed and self.cfg.enabled and dt_s > 0.0:
            dq = np.asarray(dq_lead_radps, dtype=np.float64)
            w_next = w - np.maximum(tau_net * dq * dt_s, 0.0)
            v2 = dq * dq * dt_s
            need = (w_next < 0.0) & (v2 > 1e-12)
            alpha = np.where(need, np.minimum(-w_next / np.where(need, v2, 1.0), self._alpha_max), 0.0)
            rel = self.cfg.damping_release_s
            decay = np.exp(-dt_s / rel) if rel > 0.0 else 0.0
            alpha = np.maximum(alpha, self._alpha * decay)
            tau_pc = -alpha * dq
        else:
            tau_pc = np.zeros(_J)
        self._alpha = alpha
        self._tau_prev = tau_net + tau_pc
        return PassivityOutput(tau_pc_nm=tau_pc, damping_nms=alpha, w_j=w, observed=self.observed)

    def w_j(self) -> np.ndarray:
        """The energy balance now (J per joint), without booking anything."""
        out: np.ndarray = self._avail_j - (self.ledger.e_out_j - self._out_base_j)
        return out

    def idle(self, q_lead_rad: np.ndarray) -> None:
        """A tick that rendered no network torque (stale input, channel off): book it, render nothing next."""
        q = np.asarray(q_lead_rad, dtype=np.float64)
        if self._q_prev is not None:
            self.ledger.add(-self._tau_prev * (q - self._q_prev))
        self._q_prev = q.copy()
        self._tau_prev = np.zeros(_J)
        self._alpha = np.zeros(_J)


def delay_scheduled(
    scale: np.ndarray, kd: np.ndarray, rtt_s: float | None, cfg: PassivityConfig
) -> tuple[np.ndarray, np.ndarray]:
    """(s_eff, kd_eff) for a measured round trip; None (not measured yet) leaves both as they are."""
    if rtt_s is None or rtt_s <= 0.0:
        return scale, kd
    s = scale / (1.0 + rtt_s * 1e3 / cfg.gain_rtt_ms) if cfg.gain_rtt_ms > 0.0 else scale
    return s, kd + np.asarray(cfg.kd_per_rtt_s, dtype=np.float64) * rtt_s


class RoundTrip:
    """The command round trip the delay scheduling uses, with no clock shared between the hosts.

    The robot's state echoes the sequence number of the newest command it accepted; the station remembers when
    it sent each one. ``rtt_s`` is the median of the last ``window`` echoes (so jitter and the odd foreign
    sequence number do not move it), in ``step_ms`` steps (so the leader's gains change only when the link
    does). It includes up to one state period of the robot's publishing.
    """

    def __init__(self, window: int = 32, step_ms: float = 5.0, max_s: float = 2.0) -> None:
        self._sent: dict[int, int] = {}
        self._order: deque[int] = deque()
        self._samples: deque[float] = deque(maxlen=window)
        self._last_echo: int | None = None
        self._step_s = step_ms * 1e-3
        self._max_s = max_s
        self.rtt_s: float | None = None

    def sent(self, seq: int, t_ns: int) -> None:
        self._sent[seq] = t_ns
        self._order.append(seq)
        while len(self._order) > 512:  # five seconds of commands at 100 Hz
            self._sent.pop(self._order.popleft(), None)

    def echo(self, seq: int, t_recv_ns: int) -> None:
        if seq == self._last_echo:
            return
        self._last_echo = seq
        t = self._sent.get(seq)
        if t is None or not 0 <= t_recv_ns - t <= self._max_s * 1e9:
            return
        self._samples.append((t_recv_ns - t) * 1e-9)
        rtt = float(np.median(self._samples))
        self.rtt_s = round(rtt / self._step_s) * self._step_s
