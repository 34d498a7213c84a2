"""Station side: leader-follower force reflection, eq. (1) of the paper, for one arm.

    tau_ff_lead = -(tau_fol_filtered - g(q_fol)) * s + g(q_lead)

The follower's measured effort includes gravity; subtracting the model gravity
at the follower's configuration leaves the interaction (contact) torque, which
is scaled per joint by s and rendered on the leader, on top of the leader's own
gravity compensation. The follower effort is filtered with alpha_tau (once per
new effort sample, not per leader tick: the effort arrives at 100 Hz, the leader
loop runs at 200 Hz or more), the sum is clipped at tau_max_lead = 18 N·m, and
then clamped and quantised to what the leader's PiPER MIT torque field can
really carry on its firmware (:func:`~tripilot.shared.hardware.piper.firmware.quantize_mit_torque`),
so the value rendered is exactly what reaches the joint, nothing overflows and
nothing exceeds the 18 N·m clip (the field truncates towards -inf, so a clipped
negative torque takes the next code towards zero); each clamp is flagged per joint.

Everything here is in true joint N·m. The appendix's "gravity scaling in g-hat:
joints 1 to 3 use 1/4, joints 4 to 6 use 1" is not a physical gravity factor:
on PiPER firmware S-V1.8-2 and older the drivers of J1-3 execute 4x the torque
sent in the MIT field (and report a quarter of their effort), and the authors'
code worked in those raw wire units, so its gravity feed-forward had to be sent
as g/4 on J1-3. Here that conversion belongs to the firmware profile
(:mod:`tripilot.shared.hardware.piper.firmware`, ``mit_torque_scale``), applied by
the PiPER driver and by :func:`quantize_mit_torque`, so eq. (1) is written
without it and stays right on every firmware.

When the follower effort is stale (None) or the channel is off, the leader
gets gravity compensation only, ``tau_ff = g(q_lead)``: "stale inputs render
zero cue". The filter restarts from the first fresh sample afterwards.

Two guards of ours (not the paper's) stand between the network and the
operator's hands. An effort sample beyond ``effort_plausible_nm`` on any joint
(the PiPER's rated joint torque, 32 N·m on J1-3 and 8 N·m on J4-6, with a
margin: a sensor glitch or a hostile RobotState, never a real follower) is
rejected, counted, and rendered like a stale one. And the reflected term
``-(tau_r - g(q_fol)) s`` changes by at most ``tau_rate_max_nmps`` per second
(from zero after a stale spell), so no single sample can jerk the leader.
The leader's own gravity compensation is not rate-limited: it follows the
leader's pose, not the network.

The leader's MIT target. The leader is commanded with q* = q_lead (its own
current joints) and dq* = 0, so its MIT law reduces to
``tau = -K_d dq + tau_ff`` plus a spring ``K_p (q_lead(t_cmd) - q)`` that spans
only one loop period: low-gain damping for feel, with the contact cue carried
by eq. (1) alone. Pulling the leader toward the follower's measured pose
(q* = q_fol) would add a second, position-error reflection of the same contact
(already in tau_fol - g(q_fol)), drag the operator's hand with the follower's
free-space tracking lag and close a position-position loop over the network,
which the paper does not claim (it renders bounded cues, no transparency
theorem). And on the PiPER the paper's leader K_p (0.05 / 0.1) is below the MIT
kp field's resolution (12 bits over 0-500, one code = 0.122) and reaches the
joint as 0 anyway (:func:`leader_wire_gains`): the authors' leaders cannot have
had a position spring, whatever target they sent.

The follower's gains are the robot's (``gains.kp`` / ``gains.kd`` of the robot
service); this module only renders the leader side.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from ..config import setting
from ..description import PIPER
from ..hardware.piper.firmware import FirmwareProfile, joint_tau_limits_nm, profile_for, quantize_mit_torque
from ..hardware.piper.protocol import encode_mit_batch
from .passivity import LeaderPassivity, PassivityConfig, delay_scheduled

log = logging.getLogger(__name__)

_J = 6
_SWITCH_LOG_S = 5.0  # at most one stale/reflecting line this often


class GravityModel(Protocol):
    """What reflection needs of :class:`tripilot.shared.dynamics.ArmModel`."""

    def gravity(self, q: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class ReflectionConfig:
    """tab:app_control's arm-reflection parameters (defaults are the paper's values)."""

    leader_kp: tuple[float, float, float, float, float, float] = setting(
        (0.05, 0.1, 0.1, 0.05, 0.1, 0.1), "Leader MIT kp per joint (low: easy to move)", min=0.0, max=500.0
    )
    leader_kd: tuple[float, float, float, float, float, float] = setting(
        (0.1, 0.1, 0.01, 0.1, 0.1, 0.1), "Leader MIT kd per joint", min=-5.0, max=5.0
    )
    alpha_tau: float = setting(
        0.5, "Follower effort filter: tau_r += alpha_tau (tau - tau_r) per sample", min=0.0, max=1.0
    )
    scale: tuple[float, float, float, float, float, float] = setting(
        (0.5, 0.15, 0.6, 0.5, 0.15, 0.6), "Reflection strength s_i per joint", min=0.0, max=1.0
    )
    tau_max_nm: float = setting(18.0, "Leader torque limit: clip the final feed-forward", min=0.0, unit="N·m")
    effort_plausible_nm: tuple[float, float, float, float, float, float] = setting(
        (48.0, 48.0, 48.0, 12.0, 12.0, 12.0),
        "Reject a follower effort sample beyond this on any joint (the PiPER's rated 32 / 8 N·m on J1-3 / J4-6, "
        "x1.5): it is counted and rendered as stale",
        min=0.0,
        unit="N·m",
    )
    tau_rate_max_nmps: float = setting(
        100.0,
        "Rate limit on the reflected torque term (per joint), from zero after a stale spell; 0 = off",
        min=0.0,
        unit="N·m/s",
    )
    firmware: str = setting(
        "S-V1.8-7",
        "Leader arms' firmware (decides the MIT torque field's range and scale) for leaders that do not report "
        "one; PiPER leaders report theirs over 0x4AF and the station uses that, warning on a mismatch",
    )

    def validate(self) -> None:
        profile_for(self.firmware)


@dataclass(frozen=True)
class ReflectionOutput:
    """One leader tick for one arm. Torques in joint N·m, per joint 1-6.

    ``tau_ff_nm`` is what to send (representable on the firmware);
    ``tau_eq1_nm`` eq. (1) as computed, before any limit; ``tau_requested_nm``
    the same after the 18 N·m clip, before the field's limits. ``clipped``: the
    18 N·m clip acted; ``clamped``: the MIT field's range acted (either means
    the operator feels less than eq. (1) asks).
    """

    tau_ff_nm: np.ndarray
    tau_eq1_nm: np.ndarray
    tau_requested_nm: np.ndarray
    tau_residual_nm: np.ndarray
    tau_filtered_nm: np.ndarray
    gravity_leader_nm: np.ndarray
    gravity_follower_nm: np.ndarray
    clipped: np.ndarray
    clamped: np.ndarray
    stale: bool
    enabled: bool
    q_target_rad: np.ndarray
    kp: np.ndarray
    kd: np.ndarray
    passivity_w_j: np.ndarray  # the observed energy balance W (passivity.py), J
    passivity_damping_nms: np.ndarray  # the damping the passivity controller adds this tick

    @property
    def limited(self) -> np.ndarray:
        """Any limit acted on the joint (the ArmCue's ``clamped``)."""
        out: np.ndarray = self.clipped | self.clamped
        return out


class ForceReflection:
    """Eq. (1) for one leader arm, with the effort filter's state. One instance per arm, one thread."""

    def __init__(
        self,
        model: GravityModel,
        cfg: ReflectionConfig | None = None,
        *,
        firmware: str | None = None,
        passivity: PassivityConfig | None = None,
    ) -> None:
        """``firmware``: the version the leader reported (0x4AF); None uses ``cfg.firmware``."""
        self.cfg = cfg or ReflectionConfig()
        self.passivity = LeaderPassivity(passivity)
        self.firmware = firmware or self.cfg.firmware
        self.profile: FirmwareProfile = profile_for(self.firmware)
        self.model = model
        self._s = np.asarray(self.cfg.scale, dtype=np.float64)
        self._kp = np.asarray(self.cfg.leader_kp, dtype=np.float64)
        self._kd = np.asarray(self.cfg.leader_kd, dtype=np.float64)
        self._kd_scale = np.asarray(PIPER.mit_kd_scale, dtype=np.float64)  # joint damping per unit of wire kd
        self._field_limit = joint_tau_limits_nm(self.profile)
        # One code of the MIT torque field, in joint N·m.
        self._code_nm = self._field_limit * 2.0 / float((1 << self.profile.mit_t_bits) - 1)
        self._zeros = np.zeros(_J)
        self._plausible = np.asarray(self.cfg.effort_plausible_nm, dtype=np.float64)
        self._reflected = np.zeros(_J)  # the rate-limited reflected term last rendered
        self._t_last_s: float | None = None
        self.implausible_samples = 0
        self._implausible_logged_s = -1e9
        self._tau_r: np.ndarray | None = None
        self._last_sample: np.ndarray | None = None
        self._last_id: int | None = None
        self._was_stale: bool | None = None
        self._switches = 0
        self._switch_logged_s = -math.inf
        log.info(
            "force reflection on firmware %s (%s): MIT field up to %s N·m per joint",
            self.firmware,
            self.profile.name,
            np.array2string(self._field_limit, precision=1),
        )

    @property
    def field_limit_nm(self) -> np.ndarray:
        """(6,) the largest joint torque the leader's MIT field can express on this firmware."""
        return self._field_limit.copy()

    def reset(self) -> None:
        """Forget the filtered effort (the next fresh sample starts it again); the reflected term ramps from 0."""
        self._tau_r = None
        self._last_sample = None
        self._last_id = None
        self._reflected = np.zeros(_J)

    def _implausible(self, tau_fol: np.ndarray, now_s: float) -> bool:
        """An effort no PiPER joint can produce: count it, say so (at most every 5 s), treat it as stale."""
        over = np.abs(tau_fol) > self._plausible
        if not over.any():
            return False
        self.implausible_samples += 1
        if now_s - self._implausible_logged_s >= 5.0:
            self._implausible_logged_s = now_s
            j = int(np.argmax(np.abs(tau_fol) - self._plausible))
            log.warning(
                "force reflection: rejected a follower effort of %.3g N·m on J%d (plausible up to %.0f N·m): "
                "rendering gravity only (%d such samples so far)",
                tau_fol[j],
                j + 1,
                self._plausible[j],
                self.implausible_samples,
            )
        return True

    def _filter(self, tau_fol: np.ndarray, sample_id: int | None) -> np.ndarray:
        is_new = (
            (sample_id != self._last_id)
            if sample_id is not None
            else (self._last_sample is None or not np.array_equal(tau_fol, self._last_sample))
        )
        if self._tau_r is None:
            self._tau_r = tau_fol.copy()
        elif is_new:
            a = self.cfg.alpha_tau
            self._tau_r = a * tau_fol + (1.0 - a) * self._tau_r
        self._last_sample = tau_fol.copy()
        self._last_id = sample_id
        return self._tau_r

    def step(
        self,
        q_lead: np.ndarray,
        tau_fol: np.ndarray | None,
        q_fol: np.ndarray | None,
        now_s: float,
        *,
        sample_id: int | None = None,
        enabled: bool = True,
        dq_lead: np.ndarray | None = None,
        follower_energy_in_j: np.ndarray | None = None,
        rtt_s: float | None = None,
    ) -> ReflectionOutput:
        """Leader feed-forward for this tick.

        ``tau_fol``/``q_fol`` are the follower's latest measured effort and joint
        positions (one RobotState), or None when stale. ``sample_id`` (e.g. the
        state's header seq) marks a new effort sample for the filter; without it
        a change of value does. ``now_s`` is the caller's monotonic time (the
        filter is per sample; the rate limit and the passivity controller use it).
        ``dq_lead``, ``follower_energy_in_j`` (that state's follower-port input
        energy) and ``rtt_s`` (the measured round trip) feed the passivity
        observer/controller and the delay scheduling (:mod:`.passivity`); without
        them eq. (1) is rendered as it stands.
        """
        q_lead = np.asarray(q_lead, dtype=np.float64)
        g_lead = self.model.gravity(q_lead)
        scale, kd = delay_scheduled(self._s, self._kd, rtt_s, self.passivity.cfg)
        if tau_fol is not None and enabled and self._implausible(np.asarray(tau_fol, dtype=np.float64), now_s):
            tau_fol = None
        dt = None if self._t_last_s is None else max(0.0, now_s - self._t_last_s)
        self._t_last_s = now_s
        stale = tau_fol is None or q_fol is None
        if stale or not enabled:
            self.reset()
            self.passivity.idle(q_lead)
            requested = g_lead
            tau_r = self._zeros
            residual = self._zeros
            g_fol = self._zeros
            w, damping = self.passivity.w_j(), self._zeros
        else:
            assert tau_fol is not None and q_fol is not None
            tau_r = self._filter(np.asarray(tau_fol, dtype=np.float64), sample_id)
            g_fol = self.model.gravity(np.asarray(q_fol, dtype=np.float64))
            residual = tau_r - g_fol
            target = residual * scale
            if dt is not None and self.cfg.tau_rate_max_nmps > 0.0:
                step = self.cfg.tau_rate_max_nmps * dt
                target = self._reflected + np.clip(target - self._reflected, -step, step)
            self._reflected = target
            # The network's torque on the leader is -target; the passivity controller adds damping to it when
            # rendering it would take more energy out of the network than the environment put in.
            self.passivity.remote(follower_energy_in_j, scale)
            pc = self.passivity.step(q_lead, self._zeros if dq_lead is None else dq_lead, -target, dt or 0.0)
            w, damping = pc.w_j, pc.damping_nms
            kd = kd + damping / self._kd_scale  # the joint's driver damps (dq* = 0): tau = -kd dq, at its own rate
            requested = g_lead - target
        if enabled and stale != self._was_stale and self._was_stale is not None:
            # A state stream at the edge of its budget flips this every few ms: one line per _SWITCH_LOG_S, with
            # the count (the freshness monitor reports the flapping itself).
            self._switches += 1
            if now_s - self._switch_logged_s >= _SWITCH_LOG_S:
                more = (
                    f" ({self._switches} switches in {now_s - self._switch_logged_s:.0f} s)"
                    if self._switches > 1
                    else ""
                )
                log.info(
                    "force reflection %s%s", "gravity only: an input is stale" if stale else "reflecting again", more
                )
                self._switches, self._switch_logged_s = 0, now_s
        self._was_stale = stale if enabled else None
        eq1 = np.asarray(requested, dtype=np.float64).copy()
        lim = self.cfg.tau_max_nm
        clipped = np.abs(requested) > lim
        requested = np.clip(requested, -lim, lim)
        tau_ff, clamped = quantize_mit_torque(requested, self.profile)
        over = np.abs(tau_ff) > lim
        if over.any():
            # The field truncates towards -inf, so a clipped negative torque can land one code past the
            # limit: take the next code towards zero instead.
            back, _ = quantize_mit_torque(requested - np.sign(requested) * self._code_nm, self.profile)
            tau_ff = np.where(over, back, tau_ff)
        return ReflectionOutput(
            tau_ff_nm=tau_ff,
            tau_eq1_nm=eq1,
            tau_requested_nm=requested,
            tau_residual_nm=residual.copy(),
            tau_filtered_nm=tau_r.copy(),
            gravity_leader_nm=g_lead,
            gravity_follower_nm=g_fol.copy(),
            clipped=clipped,
            clamped=np.asarray(clamped, dtype=bool),
            stale=bool(stale and enabled),
            enabled=enabled,
            q_target_rad=q_lead.copy(),
            kp=self._kp.copy(),
            kd=np.asarray(kd, dtype=np.float64).copy(),
            passivity_w_j=w,
            passivity_damping_nms=damping,
        )


def leader_wire_gains(cfg: ReflectionConfig, profile: FirmwareProfile | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(kp, kd) per joint as the PiPER MIT frame really carries them (12-bit fields over 0-500 and -5..5).

    The paper's leader kp (0.05, 0.1) lies below one kp code (500 / 4095 = 0.122) and decodes to 0: the
    leader's spring term vanishes on the wire, only its damping and tau_ff reach the joint.
    """
    zeros = np.zeros(_J)
    batch = encode_mit_batch(
        zeros,
        zeros,
        np.asarray(cfg.leader_kp, dtype=np.float64),
        np.asarray(cfg.leader_kd, dtype=np.float64),
        zeros,
        profile or profile_for(cfg.firmware),
    )
    return batch.sent[2].copy(), batch.sent[3].copy()


def lost_gains(cfg: ReflectionConfig) -> list[str]:
    """The configured non-zero leader gains that the wire turns into 0 or into the opposite sign, e.g. ``kp[J1]``."""
    kp, kd = leader_wire_gains(cfg)
    out: list[str] = []
    for name, want, got in (("kp", cfg.leader_kp, kp), ("kd", cfg.leader_kd, kd)):
        for j, (w, g) in enumerate(zip(want, got, strict=True)):
            if w != 0.0 and (g == 0.0 or (g > 0.0) != (w > 0.0)):
                out.append(f"{name}[J{j + 1}] {w:g} -> {g:.4g}")
    return out
