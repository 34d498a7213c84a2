"""Synthetic robot and station publishers, for the recorder's tests and throughput benchmark.

They publish the real message types on the real keys at the real rates, with known signals, so
a test can check what the recorder aligned against the truth, and the benchmark measures the
recorder rather than MuJoCo's renderer (camera frames are encoded once and replayed).

Every signal is a function of the *true* time (this host's monotonic clock) while the headers
are stamped with each node's own clock, which a test may offset on purpose: only a recorder that
corrects the offset gets the signals right.
"""

from __future__ import annotations

import io
import math
import threading
import zlib
from dataclasses import dataclass

import numpy as np

from tripilot.shared import description as desc
from tripilot.shared import keys
from tripilot.shared import messages as m
from tripilot.shared.loop import RateLoop, paced
from tripilot.shared.transport import Node, Publisher

ARM_NAMES = tuple(desc.ARM_JOINT_NAMES)
GRIPPER_NAMES = tuple(desc.GRIPPER_NAMES)


def true_time_s(node: Node, header: m.Header) -> float:
    """The true time (this host's monotonic clock) of a header stamped on ``node``'s possibly offset clock."""
    return (header.t_mono_ns - node.clock.offset_ns) * 1e-9


def joint_signal(t_s: float) -> np.ndarray:
    """The synthetic joints (12) at true time ``t_s``: slow sines, a different phase per joint."""
    j = np.arange(12, dtype=np.float64)
    return 0.1 * j + 0.4 * np.sin(2 * math.pi * 0.5 * t_s + 0.3 * j)


def base_signal(t_s: float) -> np.ndarray:
    return np.asarray([0.2 * math.sin(0.7 * t_s), 0.1 * math.cos(0.5 * t_s), 0.3 * math.sin(0.3 * t_s)])


def encoded_frames(width: int, height: int, quality: int = 80) -> tuple[bytes, bytes]:
    """One JPEG colour frame and one zlib depth frame of the given size (a textured test pattern)."""
    from PIL import Image

    yy, xx = np.mgrid[0:height, 0:width]
    rgb = np.stack(
        [(xx * 255 // max(1, width - 1)), (yy * 255 // max(1, height - 1)), ((xx ^ yy) & 0xFF)], axis=-1
    ).astype(np.uint8)
    rng = np.random.default_rng(0)
    rgb = np.clip(rgb.astype(np.int16) + rng.integers(-20, 20, rgb.shape), 0, 255).astype(np.uint8)
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="JPEG", quality=quality)
    depth = (800 + 400 * np.sin(xx / 40.0) * np.cos(yy / 30.0) + rng.integers(0, 8, xx.shape)).astype("<u2")
    return buf.getvalue(), zlib.compress(depth.tobytes(), 1)


@dataclass
class Rates:
    state_hz: float = 200.0
    command_hz: float = 100.0
    cue_hz: float = 50.0
    status_hz: float = 10.0
    lidar_hz: float = 10.0
    camera_hz: float = 30.0
    camera_spread: float = 0.5  # as the robot's rates.camera_spread: each frame set over half its period


class SyntheticRobot:
    """RobotState, LidarScan, ClearanceProfile and camera frames, stamped on ``node``'s clock."""

    def __init__(
        self,
        node: Node,
        rates: Rates | None = None,
        *,
        cameras: tuple[str, ...] = desc.CAMERA_NAMES,
        width: int = 64,
        height: int = 48,
        backend: str = "mujoco",
    ) -> None:
        self.node = node
        self.rates = rates or Rates()
        self.cameras = cameras
        self.backend = backend
        self.width, self.height = width, height
        self.jpeg, self.depth = encoded_frames(width, height)
        self.contacts = 0
        self.collisions = 0
        self.sent: dict[str, int] = {}
        self._state: Publisher[m.RobotState] = node.publisher(keys.ROBOT_STATE)
        self._scan: Publisher[m.LidarScan] = node.publisher(keys.LIDAR_SCAN)
        self._clear: Publisher[m.ClearanceProfile] = node.publisher(keys.CLEARANCE)
        self._cams = {
            (c, s): node.publisher(keys.CAMERA, camera=c, stream=s) for c in cameras for s in ("color", "depth")
        }
        self.stop = threading.Event()
        self._threads: list[threading.Thread] = []

    def _count(self, name: str) -> None:
        self.sent[name] = self.sent.get(name, 0) + 1

    def state_tick(self, _now: float) -> None:
        h = self._state.header()
        t = true_time_s(self.node, h)  # the signal at the stamp's instant, however late this thread runs
        q = joint_signal(t)
        b = base_signal(t)
        n = len(ARM_NAMES)
        self._state.put(
            m.RobotState(
                header=h,
                backend=self.backend,
                mode="TELEOP",
                hold_reason="",
                watchdog_tripped=False,
                watchdog_events=0,
                watchdog_trip_age_ms=-1.0,
                command_age_ms=5.0,
                last_command_seq=0,
                arm_joint_names=ARM_NAMES,
                arm_q_rad=m.f64(q),
                arm_dq_radps=m.f64(np.zeros(n)),
                arm_tau_nm=m.f64(np.full(n, 1.0) + 0.1 * q),
                arm_q_target_rad=m.f64(q),
                gripper_names=GRIPPER_NAMES,
                gripper_m=m.f64([0.05, 0.06]),
                gripper_effort_nm=m.f64([0.1, 0.2]),
                base_pose=m.Pose2D(x_m=0.1 * t, y_m=0.0, yaw_rad=0.0),
                base_twist=m.Twist2D.from_array(b),
                base_twist_applied=m.Twist2D.from_array(b),
                clamps=m.ClampCounters(),
                contacts=self.contacts,
                collision_events=self.collisions,
            )
        )
        self._count("state")

    def lidar_tick(self, _now: float) -> None:
        n = 360
        ang = np.linspace(-math.pi, math.pi, n, endpoint=False)
        h = self._scan.header()
        self._scan.put(
            m.LidarScan(
                header=h,
                angles_rad=ang.astype(np.float32),
                ranges_m=np.full(n, 2.0, dtype=np.float32),
                quality=np.full(n, 47, dtype=np.uint8),
                mount=m.Pose2D(),
                range_min_m=0.05,
                range_max_m=12.0,
            )
        )
        self._clear.put(
            m.ClearanceProfile(
                header=self._clear.header(),
                scan_seq=h.seq,
                scan_t_mono_ns=h.t_mono_ns,
                clearance_m=np.full(72, 1.5, dtype=np.float32),
                max_range_m=5.0,
                footprint=m.Box2D(x_min_m=-0.4, x_max_m=0.4, y_min_m=-0.3, y_max_m=0.3),
            )
        )
        self._count("lidar")

    def camera_tick(self, _now: float) -> None:
        cap = self.node.clock.mono_ns()
        T = np.eye(4)
        spread_s = self.rates.camera_spread / self.rates.camera_hz
        for (cam, stream), pub in paced(list(self._cams.items()), spread_s, self.stop):
            depth = stream == "depth"
            pub.put(
                m.CameraFrame(
                    header=pub.header(),
                    camera=cam,
                    stream=stream,  # type: ignore[arg-type]
                    encoding="zlib-u16-mm" if depth else "jpeg",
                    width=self.width,
                    height=self.height,
                    fx_px=100.0,
                    fy_px=100.0,
                    cx_px=self.width / 2,
                    cy_px=self.height / 2,
                    T_base_camera=T,
                    data=self.depth if depth else self.jpeg,
                    capture_t_mono_ns=cap,
                )
            )
            self._count(f"camera/{cam}/{stream}")

    def start(self) -> None:
        r = self.rates
        for name, hz, body in (
            ("state", r.state_hz, self.state_tick),
            ("lidar", r.lidar_hz, self.lidar_tick),
            ("camera", r.camera_hz, self.camera_tick),
        ):
            if hz > 0 and (name != "camera" or self.cameras):
                loop = RateLoop(f"synthetic.{name}", hz, warn_overruns=False)
                th = threading.Thread(target=loop.run, args=(body, self.stop), name=f"syn-{name}", daemon=True)
                th.start()
                self._threads.append(th)

    def close(self) -> None:
        self.stop.set()
        for th in self._threads:
            th.join(2.0)


class SyntheticStation:
    """WholeBodyCommand (the same joint signal as the robot's state), cues and cue status."""

    def __init__(
        self, node: Node, rates: Rates | None = None, channels: tuple[str, ...] = ("pedal", "force", "guidance")
    ) -> None:
        self.node = node
        self.rates = rates or Rates()
        self.channels = channels
        self._cmd: Publisher[m.WholeBodyCommand] = node.publisher(keys.COMMAND)
        self._pedal: Publisher[m.PedalCue] = node.publisher(keys.PEDAL_CUE)
        self._arm: Publisher[m.ArmCue] = node.publisher(keys.ARM_CUE)
        self._guide: Publisher[m.GuidanceCue] = node.publisher(keys.GUIDANCE_CUE)
        self._status: Publisher[m.CueStatus] = node.publisher(keys.CUE_STATUS)
        self.m_hat = 0.5
        self.stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.sent = 0

    def command_tick(self, _now: float) -> None:
        h = self._cmd.header()
        t = true_time_s(self.node, h)
        q = joint_signal(t)
        b = base_signal(t)
        self._cmd.put(
            m.WholeBodyCommand(
                header=h,
                base_twist=m.Twist2D.from_array(b),
                base_twist_pedal=m.Twist2D.from_array(b),
                base_twist_intent=m.Twist2D(),
                arm_joint_names=ARM_NAMES,
                arm_q_rad=m.f64(q),
                arm_dq_radps=m.f64(np.zeros(12)),
                gripper_names=GRIPPER_NAMES,
                gripper_m=m.f64([0.05, 0.06]),
            )
        )
        self.sent += 1

    def cue_tick(self, _now: float) -> None:
        z3 = m.f64(np.zeros(3))
        self._pedal.put(
            m.PedalCue(
                header=self._pedal.header(),
                enabled="pedal" in self.channels,
                stale=False,
                form="spring",
                direction_rad=0.0,
                clearance_m=1.5,
                weight_raw=0.1,
                weight_filtered=0.1,
                spring_centre_rad=z3,
                resistance_nm=z3,
                guidance_nm=z3,
                pedal_q_rad=z3,
            )
        )
        z12 = m.f64(np.zeros(12))
        self._arm.put(
            m.ArmCue(
                header=self._arm.header(),
                enabled="force" in self.channels,
                stale=False,
                arm_joint_names=ARM_NAMES,
                tau_ff_nm=z12,
                tau_residual_nm=z12,
                gravity_leader_nm=z12,
                clamped=np.zeros(12, dtype=bool),
            )
        )
        self._guide.put(
            m.GuidanceCue(
                header=self._guide.header(),
                enabled="guidance" in self.channels,
                stale=False,
                arms=desc.SIDES,
                manipulability=m.f64([self.m_hat, self.m_hat]),
                m_hat=m.f64([self.m_hat, self.m_hat]),
                ee_pos_m=m.f64(np.zeros((2, 3))),
                stretched=np.zeros(2, dtype=bool),
                active=np.zeros(2, dtype=bool),
                v_guide=m.f64(np.zeros((2, 3))),
                base_twist_intent=m.Twist2D(),
            )
        )

    def status_tick(self, _now: float) -> None:
        k = 3
        self._status.put(
            m.CueStatus(
                header=self._status.header(),
                inputs=("clearance", "effort", "joints"),
                stale=np.zeros(k, dtype=bool),
                age_ms=m.f64(np.full(k, 5.0)),
                budget_ms=m.f64([300.0, 50.0, 50.0]),
                stale_events=np.zeros(k, dtype=np.int64),
                channels_enabled=self.channels,
            )
        )

    def start(self) -> None:
        r = self.rates
        for name, hz, body in (
            ("command", r.command_hz, self.command_tick),
            ("cue", r.cue_hz, self.cue_tick),
            ("status", r.status_hz, self.status_tick),
        ):
            loop = RateLoop(f"synthetic.{name}", hz, warn_overruns=False)
            th = threading.Thread(target=loop.run, args=(body, self.stop), name=f"syn-{name}", daemon=True)
            th.start()
            self._threads.append(th)

    def close(self) -> None:
        self.stop.set()
        for th in self._threads:
            th.join(2.0)
