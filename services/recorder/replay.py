"""Replay an episode's recorded commands on the MuJoCo robot and report how far the result drifts.

    tripilot replay data/demo/episode_000003.hdf5                  # private router, prints the drift
    tripilot replay DATASET:3 --connect tcp/127.0.0.1:7447 --robot-id replay   # watch: tripilot ui --robot-id replay

The robot is the real robot service (safety filter, watchdog, MuJoCo backend) started in this
process. The replay first leads the arms from wherever the robot stands to the episode's first
command (``--lead-in``), then publishes every recorded tuple's command at its recorded time. A
gap in the recording (no command) is replayed as "hold where you are".

Drift is measured against the recording at the same time since the first tuple: joints (RMS and
max over the 12 arm joints, rad), and the base trajectory, each expressed relative to its own
starting pose (end and max position error in m, yaw error in rad). MuJoCo is deterministic but the
replayed commands arrive on a live clock, so a few millimetres are expected; more says the
recording and the robot disagree (a different scene or start pose, contacts, clamps).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tripilot.shared import description as desc
from tripilot.shared import keys
from tripilot.shared import messages as m
from tripilot.shared.errors import TransportError, TripilotError
from tripilot.shared.transport import Node, ZenohConfig, open_session

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Drift:
    tuples: int
    duration_s: float
    joint_rms_rad: float
    joint_max_rad: float
    base_end_m: float
    base_max_m: float
    yaw_end_rad: float
    yaw_max_rad: float


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("episode", help="episode_NNNNNN.hdf5, or DATASET:N")
    p.add_argument(
        "--connect", metavar="ENDPOINT", help="router to run on (to watch in the dashboard); default: private"
    )
    p.add_argument("--robot-id", default="replay", help="robot id of the replayed robot (default: replay)")
    p.add_argument("--scene", default="room", help="MuJoCo scene (default: room, the demo's)")
    p.add_argument("--lead-in", type=float, default=2.0, metavar="S", help="time to reach the first pose (default 2)")
    p.add_argument("--cameras", action="store_true", help="render the cameras too (for the dashboard)")
    p.add_argument("--json", type=Path, metavar="FILE", help="also write the drift report here")


def _relative(pose: np.ndarray) -> np.ndarray:
    """Poses (N,3) expressed in the frame of the first one."""
    x0, y0, th0 = pose[0]
    c, s = math.cos(th0), math.sin(th0)
    dx, dy = pose[:, 0] - x0, pose[:, 1] - y0
    yaw = np.arctan2(np.sin(pose[:, 2] - th0), np.cos(pose[:, 2] - th0))
    return np.stack([c * dx + s * dy, -s * dx + c * dy, yaw], axis=1)


def drift(
    t_rec: np.ndarray,
    q_rec: np.ndarray,
    pose_rec: np.ndarray,
    t_rep: np.ndarray,
    q_rep: np.ndarray,
    pose_rep: np.ndarray,
) -> Drift:
    """Compare a replay (its own times from its first tuple) with the recording on the recording's times."""
    ok = np.isfinite(q_rec).all(axis=1) & np.isfinite(pose_rec).all(axis=1) & (t_rec <= t_rep[-1]) & (t_rec >= t_rep[0])
    t = t_rec[ok]
    q_i = np.stack([np.interp(t, t_rep, q_rep[:, j]) for j in range(q_rep.shape[1])], axis=1)
    dq = np.abs(q_i - q_rec[ok])
    rel_rec = _relative(pose_rec[ok])
    rep_rel = _relative(pose_rep)
    p_i = np.stack([np.interp(t, t_rep, rep_rel[:, j]) for j in range(3)], axis=1)
    dp = np.hypot(p_i[:, 0] - rel_rec[:, 0], p_i[:, 1] - rel_rec[:, 1])
    dyaw = np.abs(np.arctan2(np.sin(p_i[:, 2] - rel_rec[:, 2]), np.cos(p_i[:, 2] - rel_rec[:, 2])))
    return Drift(
        tuples=int(ok.sum()),
        duration_s=float(t[-1] - t[0]) if t.size else 0.0,
        joint_rms_rad=float(np.sqrt(np.mean(dq**2))) if dq.size else float("nan"),
        joint_max_rad=float(dq.max()) if dq.size else float("nan"),
        base_end_m=float(dp[-1]) if dp.size else float("nan"),
        base_max_m=float(dp.max()) if dp.size else float("nan"),
        yaw_end_rad=float(dyaw[-1]) if dyaw.size else float("nan"),
        yaw_max_rad=float(dyaw.max()) if dyaw.size else float("nan"),
    )


def _command(stamp: m.Stamper, q: np.ndarray, grip: np.ndarray, twist: np.ndarray) -> m.WholeBodyCommand:
    return m.WholeBodyCommand(
        header=stamp(),
        base_twist=m.Twist2D.from_array(twist),
        base_twist_pedal=m.Twist2D.from_array(twist),
        base_twist_intent=m.Twist2D(),
        arm_joint_names=tuple(desc.ARM_JOINT_NAMES),
        arm_q_rad=m.f64(q),
        arm_dq_radps=m.f64(np.zeros(12)),
        gripper_names=tuple(desc.GRIPPER_NAMES),
        gripper_m=m.f64(grip),
    )


def replay(path: Path, args: argparse.Namespace) -> Drift:
    import h5py

    from tripilot.services.robot import service as robot_service
    from tripilot.shared import config as config_mod

    with h5py.File(path, "r") as h:
        t_rec = h["timestamp_s"][:]
        action = h["action"][:].astype(np.float64)
        base = h["base_action"][:].astype(np.float64)
        valid = h["valid"][:] if "valid" in h else np.isfinite(action).all(axis=1)
        q_rec = h["observations/qpos"][:][:, [*range(6), *range(7, 13)]].astype(np.float64)
        pose_rec = h["state/base_pose"][:].astype(np.float64)
    if not valid.any():
        raise TripilotError(f"{path.name}: no valid tuples to replay")
    router = None
    if args.connect:
        endpoint = args.connect
    else:
        import socket

        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        endpoint = f"tcp/127.0.0.1:{port}"
        router = open_session(ZenohConfig(mode="peer", connect=(), listen=(endpoint,)), mode="router", what="replay")
    zc = ZenohConfig(connect=(endpoint,), connect_timeout_s=20.0)
    overrides: dict[str, Any] = {
        "robot_id": args.robot_id,
        "zenoh.connect": [endpoint],
        "mujoco.scene": args.scene,
        "mujoco.cameras_enabled": bool(args.cameras),
        "log_level": "WARNING",
    }
    cfg = config_mod.load(robot_service.RobotServiceConfig, None, overrides, label="replay robot")
    stop = threading.Event()
    robot = threading.Thread(target=robot_service.run, args=(cfg, stop), name="replay-robot", daemon=True)
    robot.start()
    node = Node("replay", args.robot_id, zc, stop=stop)
    try:
        pub = node.publisher(keys.COMMAND)
        states: list[tuple[float, m.RobotState]] = []
        lock = threading.Lock()
        recording = threading.Event()

        def on_state(rec: Any) -> None:
            if recording.is_set():
                with lock:
                    states.append((rec.t_recv_ns * 1e-9, rec.msg))

        sub = node.latest(keys.ROBOT_STATE, m.RobotState, on_message=on_state)
        deadline = time.monotonic() + 60.0
        while sub.get() is None:
            if time.monotonic() > deadline or not robot.is_alive():
                raise TransportError("the replay robot did not come up within 60 s")
            time.sleep(0.1)
        first = sub.get()
        assert first is not None
        q0 = np.asarray(first.msg.arm_q_rad, dtype=np.float64)
        g0 = np.asarray(first.msg.gripper_m, dtype=np.float64)
        k0 = int(np.argmax(valid))
        q_first = np.concatenate([action[k0, :6], action[k0, 7:13]])
        g_first = action[k0, [6, 13]]
        stamp = node.header_stamper(m.WholeBodyCommand)
        zero = np.zeros(3)
        for _ in range(10):
            pub.put(_command(stamp, q0, g0, zero))
            time.sleep(0.02)
        reply = node.request(
            keys.MODE.key(args.robot_id),
            m.ModeRequest(header=node.header_stamper(m.ModeRequest)(), mode="TELEOP", reason="replay"),
            m.ModeReply,
            timeout_s=5.0,
        )
        if not reply.ok:
            raise TripilotError(f"the replay robot refused TELEOP: {reply.detail}")
        n_lead = max(1, round(args.lead_in * 50))
        for i in range(n_lead):
            s = (i + 1) / n_lead
            pub.put(_command(stamp, q0 + (q_first - q0) * s, g0 + (g_first - g0) * s, zero))
            time.sleep(0.02)
        time.sleep(0.5)  # let the arms settle on the first pose
        recording.set()
        t0 = time.monotonic()
        q_last, g_last = q_first, g_first
        for k in range(k0, t_rec.size):
            due = t0 + (t_rec[k] - t_rec[k0])
            while (wait := due - time.monotonic()) > 0:
                time.sleep(min(wait, 0.01))
            if valid[k]:
                q_last = np.concatenate([action[k, :6], action[k, 7:13]])
                g_last = action[k, [6, 13]]
                pub.put(_command(stamp, q_last, g_last, base[k]))
            else:
                pub.put(_command(stamp, q_last, g_last, zero))
        time.sleep(0.1)
        recording.clear()
        with lock:
            got = list(states)
        if len(got) < 2:
            raise TripilotError("no robot state arrived during the replay")
        t_rep = np.asarray([t for t, _ in got]) - t0
        q_rep = np.stack([np.asarray(s.arm_q_rad) for _, s in got])
        pose_rep = np.asarray([[s.base_pose.x_m, s.base_pose.y_m, s.base_pose.yaw_rad] for _, s in got])
        return drift(t_rec[k0:] - t_rec[k0], q_rec[k0:], pose_rec[k0:], t_rep, q_rep, pose_rep)
    finally:
        stop.set()
        robot.join(15.0)
        node.close()
        if router is not None:
            router.close()  # type: ignore[no-untyped-call]


def run(args: argparse.Namespace) -> int:
    from tripilot.shared.runtime import setup_logging

    from .episodes_cli import resolve

    setup_logging("WARNING")
    path = resolve(args.episode)
    d = replay(path, args)
    print(
        f"{path.name}: replayed {d.tuples} tuples ({d.duration_s:.1f} s) on MuJoCo\n"
        f"  joints: RMS drift {d.joint_rms_rad:.4f} rad, max {d.joint_max_rad:.4f} rad\n"
        f"  base:   position drift at the end {d.base_end_m:.3f} m, max {d.base_max_m:.3f} m; "
        f"yaw at the end {d.yaw_end_rad:.3f} rad, max {d.yaw_max_rad:.3f} rad"
    )
    if args.json:
        args.json.write_text(json.dumps(asdict(d), indent=2))
    return 0
