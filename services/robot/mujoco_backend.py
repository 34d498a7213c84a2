"""The MuJoCo robot backend: the simulated robot behind the same seam as the real rig.

Arms. Each follower joint runs the PiPER MIT law ``tau = kp(q* - q) + kd(dq* - dq) + tau_ff``
as a MuJoCo ``general`` actuator (gain 1, affine bias ``(0, -kp, -kd)``, see
:mod:`tripilot.shared.description.mjcf`), so the damping is integrated implicitly
(``implicitfast``) and stays stable at 1 ms. Torque is clamped to the joint limit.

Gains. ``kp``/``kd`` arrive as PiPER MIT *wire* values (tab:app_control: follower Kp 7.0,
Kd 0.8). Read as joint-side N·m/rad they could not hold the arm up (docs/design.md, "What
the appendix's follower gains mean": 12 N·m of gravity on joint 2 / 7 N·m/rad = 1.7 rad of sag),
yet the real follower tracks tightly. The backend maps wire gains to joint gains with a
per-joint scale (``MujocoBackendConfig.kp_scale``/``kd_scale``):

=====  ==========  ============  ===============  ============================================
joint  kp scale    joint kp at   max gravity      steady sag at 7.0 (bound 0.02 rad)
       (kd scale)  wire 7.0      (ArmModel)
=====  ==========  ============  ===============  ============================================
J1     100 (45)    700 N·m/rad   0                0
J2     200 (60)    1400          12.1 N·m         0.009 rad
J3     100 (25)    700           4.7              0.007
J4-J6  15 (2.5)    105           0.87             0.008
=====  ==========  ============  ===============  ============================================

The kd scales put the damping near critical for the stretched arm (J2: 48 N·m·s/rad for
about 0.65 kg·m² with armature). Contact still shows: an obstacle that holds the arm
``e`` rad off target loads the joint with ``kp·e``, which the effort readback carries on
top of gravity, so ``tau_fol - g(q_fol)`` is the interaction torque of eq. (1).

Readback is quantised like the PiPER: joint angles in 0.001 deg (0x2A5-0x2A7), speeds in
0.001 rad/s, efforts as driver current in 0.001 A times 1.18125 (J1-J3) or 0.95844 (J4-J6)
mN·m/mA (0x251-0x256, §1.4), from the actuator torque (so gravity is included).
``effort_report_scale`` can emulate firmware <= S-V1.8-2, which reports a quarter of the
J1-J3 torque (§1.4; tab:app_control scales ĝ on J1-J3 by 1/4 for that reason). The
backend then converts back at its boundary, as the hardware driver does with the
firmware's ``effort_scale`` (``shared/hardware/piper/firmware.py``): :meth:`read` divides
the reported value by the scale, so efforts always leave the backend in joint N·m and
eq. (1) keeps its units; the emulation shows only as the coarser resolution (4x on
J1-J3 at 0.25). A zero scale would lose the torque altogether and is refused.

Grippers: position servos on the stroke (0-0.07 m); effort readback is the finger force
times :data:`~tripilot.shared.description.GRIPPER_EFFORT_LEVER_M`, positive when squeezing.

Base: ``write_base`` takes the twist in the base frame; every physics step the command
passes a first-order lag (the Ranger's own speed loop, ``ROBOT.base.response_tau_s``) and is
rotated by the current yaw onto the world-aligned velocity servos of ``base_x``/``base_y``/
``base_yaw``. Odometry is the planar joints; the twist is measured in the base frame.

Lidar: one revolution of ``n_beams`` every 1/rate s of simulation time, swept as the simulation
advances in batches of :data:`LIDAR_BATCH` beams (5 ms; a moving base smears the scan like the
real one), cast with ``mj_multiRay`` from the ``lidar`` site against the environment geom group only.

Cameras: a child process (:mod:`.render_process`) owns the GL context, renders and encodes
(JPEG, zlib depth) from snapshots of ``qpos`` taken at ``camera_rate_hz`` of simulation time,
handed over through shared memory; the physics loop only copies ``qpos`` and never waits, and
no frame holds this process's GIL. A snapshot that arrives while the child is busy replaces
the pending one (counted in ``frames_dropped``). One ``mjr_render`` per camera gives both
colour and depth.

Stepping: ``step`` advances to the wall clock in chunks of up to ``max_substeps`` physics
steps per ``mj_step`` call (one call, one GIL release), so a 200 Hz service loop takes five
1 ms steps per tick; the base's lag filter and yaw rotation, contacts, lidar beams and camera
snapshots are updated between chunks (a lidar batch of 25 beams is 5 ms anyway).

Threading: ``write_arms``/``write_base`` only store targets under a lock (any thread);
``step``/``step_n``/``read``/``safe_stop`` serialise on the physics lock; ``poll_scan`` and
``poll_images`` may be called from any thread.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass

import mujoco
import numpy as np

from tripilot.shared import description as desc
from tripilot.shared.config import setting
from tripilot.shared.errors import ConfigError, DeviceError
from tripilot.shared.messages import Pose2D, Twist2D

from .backend import (
    ArmTargets,
    BackendFaults,
    CameraImage,
    LidarInfo,
    LidarRevolution,
    RobotSample,
    RobotSpec,
)
from .render_process import RenderProcess, RenderSettings
from .sim_tasks import TASKS, Task, randomise_cube

log = logging.getLogger(__name__)

#: §1.4: effort[0.001 N·m] = current[0.001 A] x this, for joints 1-6.
PIPER_MNM_PER_MA = np.array([1.18125, 1.18125, 1.18125, 0.95844, 0.95844, 0.95844])
#: A contact that breaks for less than this and returns is the same collision (contact chatter).
COLLISION_DEBOUNCE_S = 0.05
#: Lidar beams are cast in batches of this many (5 ms of a 10 Hz, 500-beam sweep): one
#: ``mj_multiRay`` call costs ~10 us plus ~0.7 us a ray, so casting every step would cost more than physics.
LIDAR_BATCH = 25
_DEG_Q = math.radians(0.001)  # joint angle feedback resolution


@dataclass(frozen=True)
class MujocoBackendConfig:
    """The simulated robot: scene, physics rate, sensors, and how wire gains map to joint gains."""

    scene: str = setting(
        "empty",
        "Scene to build: empty, room, corridor, cube_transfer, cube_pick_place or reflection_wall "
        "(tripilot.shared.description.SCENES)",
    )
    physics_dt_s: float = setting(0.001, "Physics time step (at least 500 Hz)", min=0.0001, max=0.002, unit="s")
    cameras_enabled: bool = setting(True, "Render the head and wrist cameras (in a child render process)")
    camera_names: tuple[str, ...] = setting(desc.CAMERA_NAMES, "Which cameras to render")
    camera_width: int = setting(320, "Rendered image width", min=16, max=1920, unit="px")
    camera_height: int = setting(240, "Rendered image height", min=16, max=1080, unit="px")
    camera_rate_hz: float = setting(30.0, "Camera frame rate in simulation time", min=0.5, max=60.0, unit="Hz")
    depth_enabled: bool = setting(True, "Also produce uint16 millimetre depth images")
    llvmpipe_threads: int = setting(
        0,
        "Mesa llvmpipe rasteriser threads (LP_NUM_THREADS, unless already set); 0 rasterises in the render "
        "process's own thread, so software rendering takes at most one core",
        min=0,
        max=64,
    )
    render_nice: int = setting(
        5,
        "Nice value of the render process (absolute): frames wait for CPU, control loops do not",
        min=0,
        max=19,
    )
    max_substeps: int = setting(
        10,
        "Most physics steps one mj_step call takes; base filter, contacts, lidar and camera snapshots update "
        "between calls",
        min=1,
        max=50,
    )
    lidar_noise_m: float = setting(
        0.005, "Gaussian range noise of the simulated lidar (sigma)", min=0.0, max=0.5, unit="m"
    )
    seed: int = setting(0, "Seed of the sensor-noise generator", min=0)
    kp_scale: tuple[float, ...] = setting(
        desc.PIPER.mit_kp_scale, "Joint kp (N·m/rad) per unit of MIT wire kp, joints 1-6"
    )
    kd_scale: tuple[float, ...] = setting(
        desc.PIPER.mit_kd_scale, "Joint kd (N·m·s/rad) per unit of MIT wire kd, joints 1-6"
    )
    effort_report_scale: tuple[float, ...] = setting(
        (1.0, 1.0, 1.0, 1.0, 1.0, 1.0),
        "Reported effort / joint torque, joints 1-6 (0.25 on J1-J3 emulates firmware <= S-V1.8-2); read() "
        "converts back to joint N·m, as the driver does, so only the effort resolution changes",
    )
    hold_kp_wire: float = setting(7.0, "MIT wire kp used to hold the arms before the first command", min=0.0, max=500.0)
    hold_kd_wire: float = setting(0.8, "MIT wire kd used to hold the arms before the first command", min=0.0, max=5.0)
    max_catchup_s: float = setting(
        0.1,
        "If the simulation falls further behind the wall clock than this, skip ahead (sim_lag_events)",
        min=0.001,
        max=10.0,
        unit="s",
    )

    def validate(self) -> None:
        try:
            desc.get_scene(self.scene)
        except (ValueError, ConfigError) as exc:
            raise ConfigError(str(exc), field="scene") from None
        for name in ("kp_scale", "kd_scale", "effort_report_scale"):
            values = getattr(self, name)
            if len(values) != 6 or any(v < 0 or not math.isfinite(v) for v in values):
                raise ConfigError(f"must be 6 finite non-negative numbers (joints 1-6), got {values}", field=name)
        if any(v <= 0.0 for v in self.effort_report_scale):
            raise ConfigError(
                f"must be > 0 on every joint (the reported effort is divided by it to get joint N·m back), got "
                f"{self.effort_report_scale}",
                field="effort_report_scale",
            )
        unknown = [c for c in self.camera_names if c not in desc.CAMERA_NAMES]
        if unknown:
            raise ConfigError(
                f"unknown camera(s) {unknown}; cameras: {', '.join(desc.CAMERA_NAMES)}", field="camera_names"
            )


def robot_spec() -> RobotSpec:
    """What the simulated robot drives, from the description (readable before connecting)."""
    p, b = desc.PIPER, desc.ROBOT.base
    return RobotSpec(
        arm_joint_names=desc.ARM_JOINT_NAMES,
        gripper_names=desc.GRIPPER_NAMES,
        arm_q_min_rad=np.tile(p.q_min_rad, 2),
        arm_q_max_rad=np.tile(p.q_max_rad, 2),
        arm_dq_max_radps=np.tile(p.dq_max_radps, 2),
        arm_tau_max_nm=np.tile(p.tau_max_nm, 2),
        gripper_min_m=p.gripper_min_m,
        gripper_max_m=p.gripper_max_m,
        base_v_max_mps=b.v_max_mps,
        base_w_max_radps=b.w_max_radps,
        base_a_max_mps2=b.a_max_mps2,
        base_alpha_max_radps2=b.alpha_max_radps2,
        footprint=b.footprint,
    )


def quantise_effort(tau_nm: np.ndarray) -> np.ndarray:
    """Joint torques as PiPER reports them: int16 current in mA times the §1.4 coefficient (12 joints)."""
    k = np.tile(PIPER_MNM_PER_MA, tau_nm.shape[0] // 6)
    current_ma = np.clip(np.rint(tau_nm * 1000.0 / k), -32768, 32767)
    out: np.ndarray = current_ma * k / 1000.0
    return out


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


# --------------------------------------------------------------------------- backend


class MujocoBackend:
    """The simulated robot: :class:`RobotBackend`, :class:`LidarSource` and :class:`CameraSource`."""

    name = "mujoco"

    def __init__(self, cfg: MujocoBackendConfig | None = None, *, jpeg_quality: int = 80) -> None:
        self.cfg = cfg if cfg is not None else MujocoBackendConfig()
        self.jpeg_quality = jpeg_quality
        self.cfg.validate()
        self.spec = robot_spec()
        li = desc.ROBOT.lidar
        self.lidar_info = LidarInfo(
            mount=li.mount, range_min_m=li.range_min_m, range_max_m=li.range_max_m, rate_hz=li.rate_hz
        )
        self.camera_names: tuple[str, ...] = self.cfg.camera_names if self.cfg.cameras_enabled else ()
        #: The policy task this scene is (its staged reward goes out with every state), or None.
        self.task: Task | None = TASKS.get(self.cfg.scene)
        self.sim_lag_events = 0
        self.scans_completed = 0
        self.scans_superseded = 0
        self._collision_events = 0
        self._physics_lock = threading.RLock()
        self._targets_lock = threading.Lock()
        self._out_lock = threading.Lock()
        self._faults = BackendFaults()
        self._model: mujoco.MjModel | None = None
        self._data: mujoco.MjData | None = None
        self._renderer: RenderProcess | None = None
        self._t_origin: float | None = None
        self._rng = np.random.default_rng(self.cfg.seed)
        # Pending commands (written by any thread, applied at the next step).
        self._pending_arms: ArmTargets | None = None
        self._base_cmd = (0.0, 0.0, 0.0)
        self._latest_scan: LidarRevolution | None = None

    # -- lifecycle -------------------------------------------------------------------

    def connect(self) -> None:
        """Build the scene, put the base at the scene's start pose, hold the arms where they are."""
        if self._model is not None:
            return
        cfg = self.cfg
        xml = desc.robot_mjcf(cfg.scene, camera_width=cfg.camera_width, camera_height=cfg.camera_height)
        m = mujoco.MjModel.from_xml_string(xml)
        m.opt.timestep = cfg.physics_dt_s
        d = mujoco.MjData(m)
        self._model, self._data = m, d
        self._index(m)
        start = desc.get_scene(cfg.scene).start_pose
        d.qpos[self._base_q] = (start.x_m, start.y_m, start.yaw_rad)
        mujoco.mj_forward(m, d)
        self._setup_lidar(m)
        self._colliding = False
        self._last_contact_t = -math.inf
        self._contacts_now = 0
        self._badqacc_seen = 0
        self._base_f = [0.0, 0.0, 0.0]
        self._base_alpha = 1.0 - math.exp(-cfg.physics_dt_s / desc.ROBOT.base.response_tau_s)
        self._kp_wire = np.zeros(12)
        self._kd_wire = np.zeros(12)
        q = d.qpos[self._arm_q].copy()
        n = 12
        self._apply_arms(
            ArmTargets(
                q_rad=q,
                dq_radps=np.zeros(n),
                kp=np.full(n, cfg.hold_kp_wire),
                kd=np.full(n, cfg.hold_kd_wire),
                tau_ff_nm=np.zeros(n),
                gripper_m=2.0 * d.qpos[self._finger_q],
            )
        )
        self._next_frame_t = 0.0
        if self.camera_names:
            self._renderer = RenderProcess(
                RenderSettings(
                    xml=xml,
                    cameras=self.camera_names,
                    width=cfg.camera_width,
                    height=cfg.camera_height,
                    depth=cfg.depth_enabled,
                    jpeg_quality=self.jpeg_quality,
                    llvmpipe_threads=cfg.llvmpipe_threads,
                    nice=cfg.render_nice,
                ),
                nq=m.nq,
            )
            try:
                self._renderer.start()
            except BaseException:
                self._renderer = None
                self._model = self._data = None
                raise
        log.info(
            "mujoco backend: scene %s, %d dofs, dt %.2f ms, cameras %s, lidar %d beams at %.0f Hz",
            cfg.scene,
            m.nv,
            cfg.physics_dt_s * 1e3,
            ", ".join(self.camera_names) or "off",
            self._lidar.n_beams,
            self._lidar.rate_hz,
        )

    def close(self) -> None:
        """Stop the base, stop the render process, release the simulation."""
        if self._model is None:
            return
        self.write_base(Twist2D())
        with self._physics_lock:  # a physics step in another thread submits to the renderer under this lock
            r, self._renderer = self._renderer, None
        if r is not None:
            r.stop()
        log.info(
            "mujoco backend: closed at sim time %.2f s (%d lag events, %d collisions, %d scans, %s)",
            self.sim_time_s,
            self.sim_lag_events,
            self._collision_events,
            self.scans_completed,
            f"{r.frames_rendered} frame sets rendered, {r.frames_dropped} dropped" if r else "no cameras",
        )
        with self._physics_lock:
            self._model = None
            self._data = None

    def __enter__(self) -> MujocoBackend:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _index(self, m: mujoco.MjModel) -> None:
        """Addresses of everything the backend reads or drives."""
        self._arm_q = np.array([m.joint(n).qposadr[0] for n in desc.ARM_JOINT_NAMES])
        self._arm_v = np.array([m.joint(n).dofadr[0] for n in desc.ARM_JOINT_NAMES])
        self._arm_act = np.array([m.actuator(n).id for n in desc.ARM_JOINT_NAMES])
        fingers = [f"{s}_finger1" for s in desc.SIDES]
        self._finger_q = np.array([m.joint(n).qposadr[0] for n in fingers])
        self._grip_act = np.array([m.actuator(f"{s}_gripper").id for s in desc.SIDES])
        self._base_q = np.array([m.joint(n).qposadr[0] for n in desc.BASE_JOINT_NAMES])
        self._base_v = np.array([m.joint(n).dofadr[0] for n in desc.BASE_JOINT_NAMES])
        self._base_act = [int(m.actuator(n).id) for n in desc.BASE_JOINT_NAMES]
        self._yaw_q = int(self._base_q[2])
        self._kp_scale = np.tile(np.asarray(self.cfg.kp_scale, dtype=np.float64), 2)
        self._kd_scale = np.tile(np.asarray(self.cfg.kd_scale, dtype=np.float64), 2)
        self._effort_scale = np.tile(np.asarray(self.cfg.effort_report_scale, dtype=np.float64), 2)
        self._robot_geom = m.geom_group == desc.ROBOT_GROUP
        pad_bodies = {m.body(f"{s}_{f}").id for s in desc.SIDES for f in desc.FINGER_JOINTS}
        self._pad_geom = np.isin(m.geom_bodyid, list(pad_bodies))
        free_bodies = {int(m.jnt_bodyid[j]) for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE}
        self._loose_geom = np.isin(m.geom_bodyid, list(free_bodies))

    # -- commands ----------------------------------------------------------------------

    def write_arms(self, targets: ArmTargets) -> None:
        """Store MIT targets for both arms (wire gains); applied at the next physics step. Never blocks long."""
        for name in ("q_rad", "dq_radps", "kp", "kd", "tau_ff_nm"):
            if np.shape(getattr(targets, name)) != (12,):
                raise ValueError(f"ArmTargets.{name} must have 12 values (left joints 1-6, then right)")
        if np.shape(targets.gripper_m) != (2,):
            raise ValueError("ArmTargets.gripper_m must have 2 values (left, right)")
        with self._targets_lock:
            self._pending_arms = targets

    def write_base(self, twist: Twist2D) -> None:
        """Store the base twist (base frame), clamped to the base's own limits.

        The planar speed is limited on the norm of (v_x, v_y), as the Ranger driver limits its one
        ``linear_mps`` (``shared/hardware/ranger/driver.py: plan_twist``), so simulation and hardware agree.
        """
        b = desc.ROBOT.base
        vx, vy = twist.vx_mps, twist.vy_mps
        speed = math.hypot(vx, vy)
        if speed > b.v_max_mps:
            vx, vy = vx * b.v_max_mps / speed, vy * b.v_max_mps / speed
        cmd = (vx, vy, max(-b.w_max_radps, min(b.w_max_radps, twist.wz_radps)))
        with self._targets_lock:
            self._base_cmd = cmd

    def _zero_base_servos(self, d: mujoco.MjData) -> None:
        """The base's filtered command and velocity servos to zero (under the physics lock)."""
        self._base_f = [0.0, 0.0, 0.0]
        for a in self._base_act:
            d.ctrl[a] = 0.0

    def safe_stop(self) -> None:
        """Base command and base servo targets to zero at once; arms hold their measured pose."""
        with self._physics_lock:
            with self._targets_lock:
                self._base_cmd = (0.0, 0.0, 0.0)
                self._pending_arms = None
            if self._data is None:
                return
            d = self._data
            self._zero_base_servos(d)
            # Hold with the gains in use; a joint that was limp (kp 0) gets the hold gains.
            kp_wire = np.where(self._kp_wire > 0, self._kp_wire, self.cfg.hold_kp_wire)
            kd_wire = np.where(self._kp_wire > 0, self._kd_wire, self.cfg.hold_kd_wire)
            self._apply_arms(
                ArmTargets(
                    q_rad=d.qpos[self._arm_q].copy(),
                    dq_radps=np.zeros(12),
                    kp=kp_wire,
                    kd=kd_wire,
                    tau_ff_nm=np.zeros(12),
                    gripper_m=2.0 * d.qpos[self._finger_q],
                )
            )
        log.info("mujoco backend: safe stop (base zero, arms holding)")

    def _apply_arms(self, t: ArmTargets) -> None:
        """MIT targets to actuator ctrl and bias: ctrl = kp q* + kd dq* + tau_ff, bias = (0, -kp, -kd)."""
        assert self._model is not None and self._data is not None
        self._kp_wire = np.maximum(np.asarray(t.kp, dtype=np.float64), 0.0)
        self._kd_wire = np.maximum(np.asarray(t.kd, dtype=np.float64), 0.0)
        kp = self._kp_wire * self._kp_scale
        kd = self._kd_wire * self._kd_scale
        self._model.actuator_biasprm[self._arm_act, 1] = -kp
        self._model.actuator_biasprm[self._arm_act, 2] = -kd
        self._data.ctrl[self._arm_act] = (
            kp * np.asarray(t.q_rad, dtype=np.float64) + kd * np.asarray(t.dq_radps, dtype=np.float64) + t.tau_ff_nm
        )
        finger = 0.5 * np.clip(np.asarray(t.gripper_m, dtype=np.float64), 0.0, desc.PIPER.gripper_max_m)
        self._data.ctrl[self._grip_act] = finger

    # -- stepping ----------------------------------------------------------------------

    @property
    def sim_time_s(self) -> float:
        return float(self._data.time) if self._data is not None else 0.0

    @property
    def collision_events(self) -> int:
        """Rising edges of robot-environment contact (grasps of loose objects excluded), cumulative."""
        return self._collision_events

    @property
    def frames_dropped(self) -> int:
        return self._renderer.frames_dropped if self._renderer is not None else 0

    @property
    def frames_rendered(self) -> int:
        return self._renderer.frames_rendered if self._renderer is not None else 0

    def step(self, now_s: float) -> None:
        """Advance the physics to wall-clock time ``now_s`` (monotonic seconds); the first call sets the origin."""
        with self._physics_lock:
            d = self._require()
            if self._t_origin is None:
                self._t_origin = now_s - d.time
                return
            target = now_s - self._t_origin
            lag = target - d.time
            if lag > self.cfg.max_catchup_s:
                self._t_origin += lag
                self.sim_lag_events += 1
                level = logging.WARNING if self.sim_lag_events == 1 or self.sim_lag_events % 100 == 0 else logging.DEBUG
                log.log(
                    level,
                    "mujoco backend: %.0f ms behind the wall clock (> %.0f ms): skipping ahead (%d lag events)",
                    lag * 1e3,
                    self.cfg.max_catchup_s * 1e3,
                    self.sim_lag_events,
                )
                return
            n = int((target - d.time) / self.cfg.physics_dt_s + 1e-6)
            if n > 0:
                self._advance(n)

    def step_n(self, n: int) -> None:
        """Advance ``n`` physics steps as fast as possible (tests, benchmarks); no wall clock involved."""
        with self._physics_lock:
            self._require()
            if n > 0:
                self._advance(int(n))

    def _require(self) -> mujoco.MjData:
        if self._data is None:
            raise DeviceError("mujoco backend is not connected (call connect() first)")
        return self._data

    def _advance(self, n: int) -> None:
        m, d = self._model, self._data
        assert m is not None and d is not None
        with self._targets_lock:
            arms, self._pending_arms = self._pending_arms, None
            cx, cy, cw = self._base_cmd
        if arms is not None:
            self._apply_arms(arms)
        ctrl, qpos = d.ctrl, d.qpos
        ax, ay, aw = self._base_act
        f = self._base_f
        keep = 1.0 - self._base_alpha
        yaw_q = self._yaw_q
        step = mujoco.mj_step
        renderer = self._renderer
        frame_dt = 1.0 / self.cfg.camera_rate_hz
        dt = self.cfg.physics_dt_s
        most = self.cfg.max_substeps
        while n > 0:
            # One mj_step call for up to `most` steps, cut where the next lidar batch or camera frame is due.
            t = d.time
            k = min(n, most, max(1, math.ceil((self._next_beam_t - t) / dt - 1e-6)))
            if renderer is not None:
                k = min(k, max(1, math.ceil((self._next_frame_t - t) / dt - 1e-6)))
            # The base's first-order lag, exact over k steps of a constant command.
            decay = keep**k
            f[0] = cx + decay * (f[0] - cx)
            f[1] = cy + decay * (f[1] - cy)
            f[2] = cw + decay * (f[2] - cw)
            yaw = qpos[yaw_q]
            c, s = math.cos(yaw), math.sin(yaw)
            ctrl[ax] = c * f[0] - s * f[1]
            ctrl[ay] = s * f[0] + c * f[1]
            ctrl[aw] = f[2]
            step(m, d, k)
            n -= k
            t = d.time
            if d.ncon:
                self._contacts(d, t)
            elif self._contacts_now:
                self._contacts_now = 0
                self._colliding = False
            if t >= self._next_beam_t - 1e-9:
                self._sweep(m, d, t)
            if renderer is not None and t >= self._next_frame_t - 1e-9:
                renderer.submit(t, self._mono_ns(t), qpos)
                self._next_frame_t = (math.floor(t / frame_dt + 1e-6) + 1) * frame_dt
        bad = d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number
        if bad > self._badqacc_seen:
            self._badqacc_seen = bad
            if self._faults.set("physics_diverged", True):
                log.error("mujoco backend: physics diverged (bad accelerations, simulation reset by MuJoCo)")

    def _mono_ns(self, t_sim: float) -> int:
        if self._t_origin is None:
            return time.monotonic_ns()
        return int((self._t_origin + t_sim) * 1e9)

    def _contacts(self, d: mujoco.MjData, t: float) -> None:
        g = d.contact.geom
        r = self._robot_geom[g]
        if not r.any():  # the common case: only loose objects resting on the environment
            self._contacts_now = 0
            self._colliding = False
            return
        # Robot geoms never collide with each other (contype/conaffinity bits), so any robot geom
        # in a contact means robot-vs-environment.
        robot_env = r[:, 0] | r[:, 1]
        self._contacts_now = int(np.count_nonzero(robot_env))
        grasp = (self._pad_geom[g[:, 0]] & self._loose_geom[g[:, 1]]) | (
            self._pad_geom[g[:, 1]] & self._loose_geom[g[:, 0]]
        )
        if bool(np.any(robot_env & ~grasp)):
            if not self._colliding and t - self._last_contact_t > COLLISION_DEBOUNCE_S:
                self._collision_events += 1
            self._colliding = True
            self._last_contact_t = t
        else:
            self._colliding = False

    # -- lidar -------------------------------------------------------------------------

    def _setup_lidar(self, m: mujoco.MjModel) -> None:
        li = desc.ROBOT.lidar
        self._lidar = li
        self._lidar_site = m.site("lidar").id
        self._beam_angles = li.beam_angles_rad()
        self._beam_dirs = np.stack([np.cos(self._beam_angles), np.sin(self._beam_angles), np.zeros(li.n_beams)], axis=1)
        self._beam_dist = np.full(li.n_beams, -1.0)
        self._beam_geom = np.full(li.n_beams, -1, dtype=np.int32)
        self._beam_dt = 1.0 / (li.rate_hz * li.n_beams)
        self._rev_t0 = 0.0
        self._next_beam = 0
        self._next_beam_t = (LIDAR_BATCH - 1) * self._beam_dt
        groups = np.zeros(6, dtype=np.uint8)
        groups[desc.ENV_GROUP] = 1
        self._ray_groups = groups

    def _sweep(self, m: mujoco.MjModel, d: mujoco.MjData, t: float) -> None:
        """Cast the beams whose time has come; close the revolution after the last one."""
        li = self._lidar
        due = min(li.n_beams, int((t - self._rev_t0) / self._beam_dt) + 1)
        i0 = self._next_beam
        if due > i0:
            R = d.site_xmat[self._lidar_site].reshape(3, 3)
            vec = (self._beam_dirs[i0:due] @ R.T).ravel()
            mujoco.mj_multiRay(
                m,
                d,
                d.site_xpos[self._lidar_site],
                vec,
                self._ray_groups,
                1,
                -1,
                self._beam_geom[i0:due],
                self._beam_dist[i0:due],
                None,
                due - i0,
                li.range_max_m + 1.0,
            )
            self._next_beam = due
        if self._next_beam >= li.n_beams:
            self._finish_revolution(t)
            self._rev_t0 += 1.0 / li.rate_hz
            self._next_beam = 0
        last_of_batch = min(self._next_beam + LIDAR_BATCH - 1, li.n_beams - 1)
        self._next_beam_t = self._rev_t0 + last_of_batch * self._beam_dt

    def _finish_revolution(self, t: float) -> None:
        li = self._lidar
        r = self._beam_dist.copy()
        hit = self._beam_geom >= 0
        if self.cfg.lidar_noise_m > 0:
            r = r + self._rng.normal(0.0, self.cfg.lidar_noise_m, r.shape)
        r = np.rint(r / li.range_resolution_m) * li.range_resolution_m
        valid = hit & (r >= li.range_min_m) & (r <= li.range_max_m)
        rev = LidarRevolution(
            t_mono_ns=self._mono_ns(t),
            angles_rad=self._beam_angles.copy(),
            ranges_m=np.where(valid, r, 0.0),
            quality=np.where(valid, li.quality_valid, 0).astype(np.uint8),
        )
        self._beam_geom[:] = -1
        self._beam_dist[:] = -1.0
        with self._out_lock:
            if self._latest_scan is not None:
                self.scans_superseded += 1
            self._latest_scan = rev
        self.scans_completed += 1

    def poll_scan(self) -> LidarRevolution | None:
        """The newest revolution completed since the last call, or None (older ones are superseded)."""
        with self._out_lock:
            rev, self._latest_scan = self._latest_scan, None
        return rev

    # -- cameras -----------------------------------------------------------------------

    def poll_images(self) -> list[CameraImage]:
        """Colour (and depth) images rendered since the last call, oldest first."""
        renderer = self._renderer
        if renderer is None:
            return []
        if renderer.error is not None and self._faults.set("camera_render_failed", True):
            log.error("mujoco backend: camera rendering failed: %s", renderer.error)
        return renderer.take()

    # -- readback ----------------------------------------------------------------------

    def read(self) -> RobotSample:
        """Latest measurements, quantised the way the PiPER and the Ranger report them."""
        with self._physics_lock:
            d = self._require()
            q = np.rint(d.qpos[self._arm_q] / _DEG_Q) * _DEG_Q
            dq = np.rint(d.qvel[self._arm_v] * 1000.0) / 1000.0
            # Reported as the emulated firmware would, converted back to joint N·m as the driver would.
            tau = quantise_effort(d.actuator_force[self._arm_act] * self._effort_scale) / self._effort_scale
            stroke = np.clip(np.rint(2e6 * d.qpos[self._finger_q]) / 1e6, 0.0, desc.PIPER.gripper_max_m)
            grip = -d.actuator_force[self._grip_act] * desc.GRIPPER_EFFORT_LEVER_M
            grip = np.rint(grip * 1000.0) / 1000.0
            x, y, yaw = (float(v) for v in d.qpos[self._base_q])
            vx_w, vy_w, wz = (float(v) for v in d.qvel[self._base_v])
            c, s = math.cos(yaw), math.sin(yaw)
            return RobotSample(
                t_mono_ns=self._mono_ns(float(d.time)),
                arm_q_rad=q,
                arm_dq_radps=dq,
                arm_tau_nm=tau,
                gripper_m=stroke,
                gripper_effort_nm=grip,
                base_pose=Pose2D(x_m=x, y_m=y, yaw_rad=_wrap(yaw)),
                base_twist=Twist2D(vx_mps=c * vx_w + s * vy_w, vy_mps=-s * vx_w + c * vy_w, wz_radps=wz),
                faults=self._faults.snapshot(),
                contacts=self._contacts_now,
                task_reward=self.task.reward(self._model, d)
                if self.task is not None and self._model is not None
                else -1,
            )

    # -- simulated policy task (scenes cube_transfer, cube_pick_place) ----------------

    def task_reset(self, seed: int) -> None:
        """Put the task's cube at a fresh random pose drawn from ``seed``, at rest, and the base back at the
        scene's start pose, stopped (an episode may end with the base anywhere; the arms are left as they are)."""
        if self.task is None:
            raise ConfigError(f"scene {self.cfg.scene!r} is not a policy task scene; tasks: {', '.join(TASKS)}")
        with self._physics_lock:
            d = self._require()
            assert self._model is not None
            start = desc.get_scene(self.cfg.scene).start_pose
            with self._targets_lock:
                self._base_cmd = (0.0, 0.0, 0.0)
            self._zero_base_servos(d)
            d.qpos[self._base_q] = (start.x_m, start.y_m, start.yaw_rad)
            d.qvel[self._base_v] = 0.0
            randomise_cube(self._model, d, np.random.default_rng(seed))
        log.info("mujoco backend: task %s reset (seed %d)", self.task.name, seed)

    def cube_pose(self) -> tuple[float, float, float, float]:
        """The task cube's (x, y, z, yaw) in the world frame."""
        with self._physics_lock:
            d = self._require()
            assert self._model is not None
            adr = int(self._model.jnt_qposadr[self._model.joint("cube").id])
            x, y, z, qw, _, _, qz = (float(v) for v in d.qpos[adr : adr + 7])
        return x, y, z, 2.0 * math.atan2(qz, qw)

    def stats(self) -> dict[str, float]:
        """Counters for the service's stats and for benchmarks."""
        r = self._renderer
        render = sorted(r.render_ms) if r is not None and r.render_ms else [0.0]
        encode = sorted(r.encode_ms) if r is not None and r.encode_ms else [0.0]
        return {
            "sim_time_s": self.sim_time_s,
            "sim_lag_events": float(self.sim_lag_events),
            "collision_events": float(self._collision_events),
            "scans_completed": float(self.scans_completed),
            "frames_rendered": float(self.frames_rendered),
            "frames_dropped": float(self.frames_dropped),
            "render_ms_p50": render[len(render) // 2],
            "encode_ms_p50": encode[len(encode) // 2],
        }
