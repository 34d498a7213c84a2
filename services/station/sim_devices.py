"""Simulated station devices: the foot pedal and the two leader arms, with an operator in the loop.

Both obey the same MIT law as the real motors, tau = kp(q* - q) + kd(dq* - dq)
+ tau_ff, so a rendered cue acts physically on them:

* :class:`SimPedal` - three axes (x, y, yaw), each a rotor with inertia and
  friction behind a DM-J4310-like MIT loop (torque limit 10 N·m), between
  mechanical stops. The operator's foot is a compliant spring-damper toward
  the displacement the operator intends. A spring-centre shift therefore
  really moves the pedal's equilibrium and so the commanded velocity. The
  command passes through the DM-J4310 MIT frame first (fields clamped to the
  J4310's ±PMAX 12.5 rad, ±VMAX 30 rad/s, kp 0-500, kd 0-5 and ±T_MAX, then
  quantised), as on the real motor, and :attr:`SimPedal.last_sent` reports it
  as the real driver's ``DamiaoPedal.last_sent`` does.
* :class:`SimLeaderArms` - two PiPER arms simulated in MuJoCo from the shared
  description (gravity included), driven by the leader MIT command (low gains
  plus the reflected feed-forward) and by the operator's hands, modelled as
  joint-space spring-dampers toward the operator's intended pose. The gains
  pass through the PiPER MIT frame's 12-bit kp/kd fields first, as on the real
  arm (and the simulated firmware of ``--hardware sim-can``): the paper's
  leader kp of 0.05-0.1 is below one code and acts as 0.

The simulations advance lazily: every ``read``/``write`` first integrates up
to the current monotonic time in fixed 1 ms steps, so there is no extra
thread and the result does not depend on how often the station polls.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import mujoco
import numpy as np

from tripilot.shared import description as desc
from tripilot.shared.config import setting
from tripilot.shared.hardware.damiao import DmMitSent
from tripilot.shared.hardware.damiao import protocol as dp
from tripilot.shared.hardware.piper.firmware import MIT_CODE_EPS
from tripilot.shared.hardware.piper.protocol import MIT_KD_RANGE, MIT_KP_RANGE

from .devices import LeaderCommand, LeaderSample, PedalCommand, PedalSample

log = logging.getLogger(__name__)

_DT_S = 0.001
_MAX_CATCHUP_S = 0.2


@dataclass(frozen=True)
class SimPedalConfig:
    rotor_inertia_kgm2: float = setting(
        0.004, "Inertia of one pedal axis (rotor, linkage and plate)", min=1e-5, unit="kg m^2"
    )
    friction_nms: float = setting(0.05, "Viscous friction of one axis", min=0.0, unit="N m s/rad")
    travel_rad: tuple[float, float, float] = setting(
        (0.40, 0.40, 0.60), "Mechanical stops per axis (x, y, yaw)", unit="rad"
    )
    tau_max_nm: float = setting(10.0, "Motor torque limit (DM-J4310 T_MAX)", min=0.1, unit="N m")
    foot_stiffness_nm_per_rad: float = setting(
        20.0, "Operator's foot: stiffness toward the intended displacement", min=0.1, unit="N m/rad"
    )
    foot_damping_nms: float = setting(0.6, "Operator's foot: damping", min=0.0, unit="N m s/rad")


class SimPedal:
    """Three simulated pedal axes behind MIT loops, with the operator's foot."""

    name = "sim-pedal"

    def __init__(self, cfg: SimPedalConfig | None = None) -> None:
        self.cfg = cfg or SimPedalConfig()
        self._lock = threading.Lock()
        self._q = np.zeros(3)
        self._dq = np.zeros(3)
        self._tau = np.zeros(3)
        self._cmd = PedalCommand(centre_rad=np.zeros(3), kp=np.zeros(3), kd=np.zeros(3), tau_ff_nm=np.zeros(3))
        self._dq_des = np.zeros(3)
        self._foot = np.zeros(3)
        self._foot_on = np.ones(3, dtype=bool)
        self._t: float | None = None
        self._stop = np.asarray(self.cfg.travel_rad, dtype=np.float64)
        self._limits = dp.MotorLimits(t_max=self.cfg.tau_max_nm)  # J4310 PMAX/VMAX defaults, TMAX as configured
        #: Per axis, the MIT frame last "sent" (clamped, quantised), as ``DamiaoPedal.last_sent``.
        self.last_sent: tuple[DmMitSent | None, ...] = (None, None, None)

    def connect(self) -> None:
        self._t = time.monotonic()
        log.info("sim pedal: connected (3 axes, foot stiffness %.1f N m/rad)", self.cfg.foot_stiffness_nm_per_rad)

    def close(self) -> None:
        self.limp()

    def limp(self) -> None:
        z = np.zeros(3)
        self.write(PedalCommand(centre_rad=z, kp=z, kd=z, tau_ff_nm=z))

    def write(self, cmd: PedalCommand) -> None:
        sent = tuple(
            DmMitSent.from_encoded(
                dp.encode_mit(
                    dp.DmMitCommand(
                        float(cmd.centre_rad[i]), 0.0, float(cmd.kp[i]), float(cmd.kd[i]), float(cmd.tau_ff_nm[i])
                    ),
                    self._limits,
                ),
                True,
            )
            for i in range(3)
        )
        wire = PedalCommand(
            centre_rad=np.array([s.q_rad for s in sent]),
            kp=np.array([s.kp for s in sent]),
            kd=np.array([s.kd for s in sent]),
            tau_ff_nm=np.array([s.tau_nm for s in sent]),
        )
        with self._lock:
            self._advance()
            self._cmd = wire
            self._dq_des = np.array([s.dq_radps for s in sent])
            self.last_sent = sent

    def read(self) -> PedalSample:
        with self._lock:
            self._advance()
            return PedalSample(
                t_mono_ns=time.monotonic_ns(), q_rad=self._q.copy(), dq_radps=self._dq.copy(), tau_nm=self._tau.copy()
            )

    def set_foot_target(self, target_rad: np.ndarray | None) -> None:
        """Where the operator's foot pushes the pedal; None lifts the foot off."""
        with self._lock:
            self._advance()
            if target_rad is None:
                self._foot_on[:] = False
            else:
                self._foot = np.clip(np.asarray(target_rad, dtype=np.float64), -self._stop, self._stop)
                self._foot_on[:] = True

    def foot_torque(self) -> np.ndarray:
        """The torque the foot currently exerts: what the operator feels as resistance."""
        with self._lock:
            return self._foot_torque()

    def _foot_torque(self) -> np.ndarray:
        c = self.cfg
        tau = c.foot_stiffness_nm_per_rad * (self._foot - self._q) - c.foot_damping_nms * self._dq
        return np.where(self._foot_on, tau, 0.0)

    def _advance(self) -> None:
        now = time.monotonic()
        if self._t is None:
            self._t = now
            return
        span = min(now - self._t, _MAX_CATCHUP_S)
        n = int(span / _DT_S)
        if n <= 0:
            return
        c, cmd = self.cfg, self._cmd
        t_max, inertia, friction = c.tau_max_nm, c.rotor_inertia_kgm2, c.friction_nms
        k_foot, d_foot = c.foot_stiffness_nm_per_rad, c.foot_damping_nms
        q, dq, tau = self._q.tolist(), self._dq.tolist(), self._tau.tolist()
        # Each axis on its own, in Python floats: three of them at 1 kHz cost numpy more in calls than in work.
        for a, (kp, kd, centre, ff, dq_des, foot, on, stop) in enumerate(
            zip(
                cmd.kp.tolist(),
                cmd.kd.tolist(),
                cmd.centre_rad.tolist(),
                cmd.tau_ff_nm.tolist(),
                self._dq_des.tolist(),
                self._foot.tolist(),
                self._foot_on.tolist(),
                self._stop.tolist(),
                strict=True,
            )
        ):
            qa, va, motor = q[a], dq[a], tau[a]
            for _ in range(n):
                motor = min(max(kp * (centre - qa) + kd * (dq_des - va) + ff, -t_max), t_max)
                foot_tau = k_foot * (foot - qa) - d_foot * va if on else 0.0
                va += (motor + foot_tau - friction * va) / inertia * _DT_S
                qa += va * _DT_S
                if abs(qa) > stop:
                    qa, va = min(max(qa, -stop), stop), 0.0
            q[a], dq[a], tau[a] = qa, va, motor
        self._q, self._dq, self._tau = np.array(q), np.array(dq), np.array(tau)
        self._t += n * _DT_S


def _wire_gains(values: np.ndarray, row: int = 2) -> np.ndarray:
    """kp (row 2) or kd (row 3) of both arms as the PiPER MIT frame carries them (12 bits over 0-500 / -5..5).

    The encoder's arithmetic (:func:`~tripilot.shared.hardware.piper.protocol.encode_mit_batch`: clamp, the SDK's
    ``FloatToUint``, truncate), vectorised: the station's passivity controller changes the leaders' kd on most
    ticks, and encoding two full MIT frames per write cost 0.2 ms.
    """
    v = np.asarray(values, dtype=np.float64)
    if not np.isfinite(v).all():
        raise ValueError(f"MIT {'kp' if row == 2 else 'kd'} is not finite: {v}")
    lo, hi = MIT_KP_RANGE if row == 2 else MIT_KD_RANGE
    levels = 4095.0
    span = hi - lo
    u = np.minimum(np.floor((np.clip(v, lo, hi) - lo) * levels / span + MIT_CODE_EPS), levels)
    out: np.ndarray = u * span / levels + lo
    return out


@dataclass(frozen=True)
class SimLeaderConfig:
    desk_below_base_m: float = setting(
        0.0,
        "How far below the leader arms' bases their desk is (0: standing on it; more: clamped on a riser at the "
        "desk's edge, so the grippers reach below the bases, as table-height tasks need)",
        min=0.0,
        max=1.0,
        unit="m",
    )
    hand_stiffness_nm_per_rad: tuple[float, float, float, float, float, float] = setting(
        (25.0, 25.0, 20.0, 6.0, 6.0, 3.0), "Operator's hand: joint stiffness toward the intended pose", unit="N m/rad"
    )
    hand_damping_nms: tuple[float, float, float, float, float, float] = setting(
        (2.0, 2.0, 1.5, 0.4, 0.4, 0.2), "Operator's hand: joint damping", unit="N m s/rad"
    )
    kp_scale: tuple[float, ...] = setting(
        desc.PIPER.mit_kp_scale, "Joint stiffness per unit of MIT wire Kp (the followers' mapping)"
    )
    kd_scale: tuple[float, ...] = setting(desc.PIPER.mit_kd_scale, "Joint damping per unit of MIT wire Kd")


class SimLeaderArms:
    """Two PiPER leader arms in MuJoCo, pushed by the MIT command and by the operator's hands."""

    name = "sim-leaders"

    def __init__(
        self, cfg: SimLeaderConfig | None = None, q0: np.ndarray | None = None, clock: Callable[[], float] | None = None
    ) -> None:
        """``clock``: monotonic seconds the arms advance on (default the host's; a test may run them faster)."""
        self.cfg = cfg or SimLeaderConfig()
        self._clock = clock or time.monotonic
        self._lock = threading.Lock()
        self._model = mujoco.MjModel.from_xml_string(desc.arm_mjcf(floor_z_m=-self.cfg.desk_below_base_m))
        self._model.opt.timestep = _DT_S
        self._data = [mujoco.MjData(self._model) for _ in desc.SIDES]
        self._qadr = np.array([self._model.joint(n).qposadr[0] for n in desc.ARM_JOINTS])
        self._vadr = np.array([self._model.joint(n).dofadr[0] for n in desc.ARM_JOINTS])
        # The arm joints lead qpos and qvel (the fingers follow): slices, not copies, in the 1 kHz loop.
        if not (np.array_equal(self._qadr, np.arange(6)) and np.array_equal(self._vadr, np.arange(6))):
            raise RuntimeError(f"leader arm joints at qpos {self._qadr}, qvel {self._vadr}; expected 0-5")
        q_init = np.zeros(12) if q0 is None else np.asarray(q0, dtype=np.float64)
        for i, d in enumerate(self._data):
            d.qpos[self._qadr] = q_init[6 * i : 6 * i + 6]
            mujoco.mj_forward(self._model, d)
        self._hand_q = q_init.copy()
        self._hand_on = True
        self._gripper = np.full(2, desc.PIPER.gripper_max_m)
        self._cmd = LeaderCommand(
            q_rad=q_init.copy(), dq_radps=np.zeros(12), kp=np.zeros(12), kd=np.zeros(12), tau_ff_nm=np.zeros(12)
        )
        self._motor = np.zeros(12)
        self._kp_scale = np.tile(np.asarray(self.cfg.kp_scale), 2)
        self._kd_scale = np.tile(np.asarray(self.cfg.kd_scale), 2)
        self._k_hand = np.tile(np.asarray(self.cfg.hand_stiffness_nm_per_rad), 2)
        self._d_hand = np.tile(np.asarray(self.cfg.hand_damping_nms), 2)
        self._tau_max = np.tile(desc.PIPER.tau_max_nm, 2)
        self._gains_in: tuple[bytes, bytes] | None = None
        self._gains = (np.zeros(12), np.zeros(12))
        self._t: float | None = None

    def connect(self) -> None:
        self._t = self._clock()
        log.info("sim leaders: connected (two PiPER arms in MuJoCo)")

    def close(self) -> None:
        with self._lock:
            self._cmd = LeaderCommand(
                q_rad=self._q(), dq_radps=np.zeros(12), kp=np.zeros(12), kd=np.zeros(12), tau_ff_nm=np.zeros(12)
            )

    def write(self, cmd: LeaderCommand) -> None:
        gains_in = (cmd.kp.tobytes(), cmd.kd.tobytes())
        if gains_in != self._gains_in:  # the gains rarely change: quantise them once
            self._gains_in, self._gains = gains_in, (_wire_gains(cmd.kp), _wire_gains(cmd.kd, row=3))
        kp, kd = self._gains
        with self._lock:
            self._advance()
            self._cmd = LeaderCommand(q_rad=cmd.q_rad, dq_radps=cmd.dq_radps, kp=kp, kd=kd, tau_ff_nm=cmd.tau_ff_nm)

    def read(self) -> LeaderSample:
        with self._lock:
            self._advance()
            return LeaderSample(
                t_mono_ns=int(self._clock() * 1e9),
                q_rad=self._q(),
                dq_radps=self._dq(),
                tau_nm=self._motor.copy(),
                gripper_m=self._gripper.copy(),
            )

    def set_hand_target(self, q_rad: np.ndarray | None, gripper_m: np.ndarray | None = None) -> None:
        """Where the operator's hands pull the leader joints; None lets go."""
        with self._lock:
            self._advance()
            if q_rad is None:
                self._hand_on = False
            else:
                self._hand_q = np.asarray(q_rad, dtype=np.float64).copy()
                self._hand_on = True
            if gripper_m is not None:
                self._gripper = np.clip(np.asarray(gripper_m, dtype=np.float64), 0.0, desc.PIPER.gripper_max_m)

    def _q(self) -> np.ndarray:
        return np.concatenate([d.qpos[:6] for d in self._data])

    def _dq(self) -> np.ndarray:
        return np.concatenate([d.qvel[:6] for d in self._data])

    def _advance(self) -> None:
        now = self._clock()
        if self._t is None:
            self._t = now
            return
        span = min(now - self._t, _MAX_CATCHUP_S)
        n = int(span / _DT_S)
        if n <= 0:
            return
        cmd = self._cmd
        model = self._model
        kp = cmd.kp * self._kp_scale
        kd = cmd.kd * self._kd_scale
        # Per arm, its six-joint slices of every gain and target (the same law as one 12-joint expression).
        arms = []
        for i, d in enumerate(self._data):
            sl = slice(6 * i, 6 * i + 6)
            d.qfrc_applied[:] = 0.0
            arms.append(
                (
                    d,
                    sl,
                    kp[sl],
                    kd[sl],
                    cmd.q_rad[sl],
                    cmd.dq_radps[sl],
                    cmd.tau_ff_nm[sl],
                    self._tau_max[sl],
                    self._k_hand[sl],
                    self._d_hand[sl],
                    self._hand_q[sl],
                )
            )
        hand_on = self._hand_on
        motor = self._motor
        for _ in range(n):
            for d, sl, kp_i, kd_i, q_i, dq_i, ff_i, lim, k_h, d_h, hq in arms:
                q, dq = d.qpos[:6], d.qvel[:6]
                m_i = np.minimum(np.maximum(kp_i * (q_i - q) + kd_i * (dq_i - dq) + ff_i, -lim), lim)
                d.qfrc_applied[:6] = m_i + (k_h * (hq - q) - d_h * dq) if hand_on else m_i
                mujoco.mj_step(model, d)
                motor[sl] = m_i
        self._t += n * _DT_S
