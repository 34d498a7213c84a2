"""CAN encode + decode cost per control cycle: four PiPER arms and three DM-J4310 pedal motors at 500 Hz.

One cycle is what the station and the robot together put through the CAN seam:

* out: per arm 0x151 + six MIT frames (7), per pedal motor one MIT frame (3): 31 frames;
* in: per arm one full feedback set, 0x2A1 + 0x2A5-0x2A7 + 0x2A8 + 0x251-0x256 + 0x261-0x266 (17),
  per pedal motor one feedback frame (3): 71 frames (conservative: the arms' feedback runs at 200 Hz).

Three timings per cycle, in the same run:

* ``protocol``: pure encode + decode (firmware-scaled MIT batch, clamping, every feedback decoder);
* ``driver path``: ``PiperArm.send_mit`` / ``DamiaoMotor.send_mit`` through a CanEndpoint onto a python-can
  virtual bus, plus the endpoint's dispatch of the feedback frames to the drivers' handlers;
* ``baseline``: raw python-can virtual-bus send + receive of the same 102 frames, no encoding.

Goal: the protocol work <= 10 % of one core at 500 Hz.

    python benchmarks/bench_can.py [--cycles 4000]
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import row, verdict

from tripilot.shared.hardware.canbus import CanEndpoint, open_device_side
from tripilot.shared.hardware.damiao import DamiaoMotor
from tripilot.shared.hardware.damiao import protocol as dp
from tripilot.shared.hardware.piper import PiperArm, profile_for
from tripilot.shared.hardware.piper import protocol as pp
from tripilot.shared.hardware.piper.driver import ArmState

RATE_HZ = 500.0
GOAL_SHARE = 0.10
N_ARMS = 4
N_PEDAL = 3


@dataclass(frozen=True)
class Feedback:
    arm: list[tuple[int, bytes]]
    pedal: list[tuple[int, bytes]]


def feedback_frames(rng: np.random.Generator) -> Feedback:
    """A realistic feedback set for one arm and for the three pedal motors."""
    q = rng.uniform(-1, 1, 6)
    arm: list[tuple[int, bytes]] = [(pp.ARM_STATUS, pp.encode_arm_status(pp.ArmStatus(1, 0, 4, 0, 0, 0, 0)))]
    for k in range(3):
        arm.append((pp.JOINT_FEEDBACK_12 + k, pp.encode_joint_pair(pp.JointPair(q[2 * k], q[2 * k + 1]))))
    arm.append((pp.GRIPPER_FEEDBACK, pp.encode_gripper_feedback(pp.GripperFeedback(0.03, 0.1, 0xC0))))
    for j in range(6):
        arm.append((pp.HIGH_SPEED_1 + j, pp.encode_high_speed(pp.HighSpeedFeedback(0.1, 0.5, q[j]))))
        arm.append((pp.LOW_SPEED_1 + j, pp.encode_low_speed(pp.LowSpeedFeedback(48.0, 30, 30, 0x40, 0.0))))
    pedal = [
        (0x11 + i, dp.encode_feedback(dp.DmFeedback(i + 1, 1, 0.05 * i, 0.0, 0.2, 35, 35))) for i in range(N_PEDAL)
    ]
    return Feedback(arm, pedal)


def protocol_cycle(fb: Feedback, q: np.ndarray, tau: np.ndarray) -> None:
    profile = LEGACY
    scale = SCALE
    for _ in range(N_ARMS):
        pp.encode_motion_ctrl_2(MIT_MODE)  # the driver sends a cached copy; encoding it is the cost here
        pp.encode_mit_batch(q, ZERO6, KP6, KD6, tau / scale, profile)
        for aid, data in fb.arm:
            DECODERS[aid](data)
    for i in range(N_PEDAL):
        dp.encode_mit(dp.DmMitCommand(0.05 * i, 0.0, 20.0, 2.0, 0.1))
        dp.decode_feedback(fb.pedal[i][1])


LEGACY = profile_for("S-V1.8-2")
MIT_MODE = pp.mit_mode_ctrl()
SCALE = np.asarray(LEGACY.mit_torque_scale)
ZERO6 = np.zeros(6)
KP6 = np.full(6, 7.0)
KD6 = np.full(6, 0.8)
DECODERS = {
    pp.ARM_STATUS: pp.decode_arm_status,
    pp.GRIPPER_FEEDBACK: pp.decode_gripper_feedback,
    **{pp.JOINT_FEEDBACK_12 + k: pp.decode_joint_pair for k in range(3)},
    **{pp.HIGH_SPEED_1 + j: pp.decode_high_speed for j in range(6)},
    **{pp.LOW_SPEED_1 + j: pp.decode_low_speed for j in range(6)},
}


def time_cycles(fn: object, cycles: int) -> np.ndarray:
    assert callable(fn)
    out = np.empty(cycles)
    for i in range(cycles):
        t0 = time.perf_counter()
        fn()
        out[i] = time.perf_counter() - t0
    return out * 1e3


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cycles", type=int, default=4000)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    fb = feedback_frames(rng)
    q = rng.uniform(-1, 1, 6)
    tau = rng.uniform(-10, 10, 6)
    n_frames = N_ARMS * (7 + len(fb.arm)) + N_PEDAL * 2

    # --- protocol only
    proto = time_cycles(lambda: protocol_cycle(fb, q, tau), args.cycles)

    # --- driver path: real drivers on endpoints over virtual buses (receive threads not started)
    sinks = []
    endpoints = []
    arms = []
    for k in range(N_ARMS):
        ch = f"bench-can-arm{k}"
        sinks.append(open_device_side(ch))
        ep = CanEndpoint.open("virtual", ch, 1_000_000, name=f"arm{k}")
        endpoints.append(ep)
        arm = PiperArm(ep, name=f"arm{k}", role="follower", firmware_override="S-V1.8-2")
        arm.state = ArmState.READY  # benchmark only: skip the handshake, no firmware on the other side
        arms.append(arm)
    ch = "bench-can-pedal"
    sinks.append(open_device_side(ch))
    pedal_ep = CanEndpoint.open("virtual", ch, 1_000_000, name="pedal")
    endpoints.append(pedal_ep)
    motors = [DamiaoMotor(pedal_ep, name=f"m{i}", motor_id=i + 1, feedback_id=0x11 + i) for i in range(N_PEDAL)]
    arm_msgs = [can.Message(arbitration_id=a, data=d, is_extended_id=False) for a, d in fb.arm]
    pedal_msgs = [can.Message(arbitration_id=a, data=d, is_extended_id=False) for a, d in fb.pedal]

    def driver_cycle() -> None:
        now = time.monotonic()
        for arm, ep in zip(arms, endpoints, strict=False):
            arm.send_mit(q, ZERO6, 7.0, 0.8, tau)
            for m in arm_msgs:
                ep._dispatch(m, now)
        for i, mot in enumerate(motors):
            mot.send_mit(0.05 * i, 0.0, 20.0, 2.0, 0.1)
            pedal_ep._dispatch(pedal_msgs[i], now)

    def drain() -> None:
        for s in sinks:
            while s.recv(0.0) is not None:
                pass

    driver = np.empty(args.cycles)
    for i in range(args.cycles):
        t0 = time.perf_counter()
        driver_cycle()
        driver[i] = (time.perf_counter() - t0) * 1e3
        drain()

    # --- baseline: raw python-can virtual send + receive of the same number of frames
    tx = can.Bus(interface="virtual", channel="bench-can-raw")
    rx = can.Bus(interface="virtual", channel="bench-can-raw")
    raw = can.Message(arbitration_id=0x2A5, data=bytes(8), is_extended_id=False)

    def baseline_cycle() -> None:
        for _ in range(n_frames):
            tx.send(raw)
            rx.recv(0.0)

    base = time_cycles(baseline_cycle, args.cycles)

    for ep in endpoints:
        ep.close()
    for s in (*sinks, tx, rx):
        s.shutdown()

    period_ms = 1e3 / RATE_HZ
    p50_proto = float(np.median(proto))
    p50_driver = float(np.median(driver))
    p50_base = float(np.median(base))
    print(
        f"CAN cycle at {RATE_HZ:.0f} Hz: {N_ARMS} arms (0x151 + 6 MIT out, 17 feedback in) + {N_PEDAL} pedal motors;"
        f" {n_frames} frames per cycle"
    )
    print(row("protocol encode + decode", proto))
    print(row("driver path (send_mit + dispatch to handlers)", driver))
    print(row("baseline: python-can virtual send + recv", base))
    print(
        f"  CPU share of one core at {RATE_HZ:.0f} Hz: protocol {p50_proto / period_ms:6.1%}, "
        f"driver path {p50_driver / period_ms:6.1%}, baseline {p50_base / period_ms:6.1%}"
    )
    print(f"  ratio to baseline (p50): protocol {p50_proto / p50_base:.2f}x, driver path {p50_driver / p50_base:.2f}x")
    ok = p50_proto / period_ms <= GOAL_SHARE
    print(f"  goal: protocol <= {GOAL_SHARE:.0%} of one core -> {verdict(ok)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
