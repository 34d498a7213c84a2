"""Follower tracking lag behind a moving leader, with the robot service's default gains and without feed-forward.

The MuJoCo followers get their MIT targets the way the robot service builds them from a leader's command
(``follower_dq`` and the ``gains`` section). The leader sweeps every joint of both arms at a constant speed
(a smooth start, then constant velocity); the lag is |q_leader - q_follower| per joint once the speed is
steady, reported as the median and the worst over the steady part, for each speed, with the velocity
feed-forward on (the default) and off (dq* = 0, the setting before it became the default).

    python benchmarks/exp_follower_lag.py            # prints a table
    python benchmarks/exp_follower_lag.py --plot artifacts/follower_lag.png
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

from tripilot.services.robot.backend import ArmTargets
from tripilot.services.robot.mujoco_backend import MujocoBackend, MujocoBackendConfig
from tripilot.services.robot.service import FollowerGains, follower_dq
from tripilot.shared import description as desc


def sweep(speed_radps: float, gains: FollowerGains) -> np.ndarray:
    """Steady-state |leader - follower| (N, 12) while every joint moves at ``speed_radps``."""
    b = MujocoBackend(MujocoBackendConfig(scene="empty", cameras_enabled=False))
    b.connect()
    try:
        dt = b.cfg.physics_dt_s
        start = np.tile(desc.PIPER.q_ready_rad, 2)
        # Each joint moves towards its farther limit, and the sweep stops 0.1 rad short of the nearest one.
        q_min, q_max = np.tile(desc.PIPER.q_min_rad, 2), np.tile(desc.PIPER.q_max_rad, 2)
        direction = np.where(q_max - start >= start - q_min, 1.0, -1.0)
        travel = float(np.min(np.where(direction > 0, q_max - start, start - q_min))) - 0.1
        kp, kd = np.full(12, gains.kp), np.full(12, gains.kd)
        hold = ArmTargets(start, np.zeros(12), kp, kd, np.zeros(12), np.zeros(2))
        b.write_arms(hold)
        b.step_n(round(1.0 / dt))
        ramp_s = 0.3
        lags = []
        dq_max = np.tile(desc.PIPER.dq_max_radps, 2)
        seconds = ramp_s + (travel - 0.5 * speed_radps * ramp_s) / speed_radps
        n = round(seconds / dt)
        for k in range(n):
            t = (k + 1) * dt
            # Constant acceleration to the speed over ramp_s, then constant speed.
            if t < ramp_s:
                v, s = speed_radps * t / ramp_s, 0.5 * speed_radps * t * t / ramp_s
            else:
                v, s = speed_radps, 0.5 * speed_radps * ramp_s + speed_radps * (t - ramp_s)
            q = start + direction * s
            dq = direction * v
            b.write_arms(
                ArmTargets(q, follower_dq(dq, gains, dq_max, ramping=False), kp, kd, np.zeros(12), np.zeros(2))
            )
            b.step_n(1)
            if t > ramp_s + 0.2:
                lags.append(np.abs(b.read().arm_q_rad - q))
        return np.asarray(lags)
    finally:
        b.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--speeds", type=float, nargs="+", default=[0.5, 1.0, 2.0], help="leader joint speeds, rad/s")
    ap.add_argument("--plot", metavar="PNG", help="also plot the lag per joint")
    a = ap.parse_args()
    on = FollowerGains()
    off = dataclasses.replace(on, velocity_feedforward=False)
    rows = []
    print("leader speed | dq* feed-forward | lag median (rad) | lag max (rad) | worst joint")
    for speed in a.speeds:
        for label, gains in (("on (default)", on), ("off", off)):
            lag = sweep(speed, gains)
            worst = int(np.argmax(lag.max(axis=0)))
            rows.append((speed, label, lag))
            print(
                f"{speed:8.2f} rad/s | {label:16s} | {float(np.median(lag.max(axis=1))):16.4f} | "
                f"{float(lag.max()):13.4f} | {desc.ARM_JOINT_NAMES[worst]}"
            )
    if a.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(8, 4))
        x = np.arange(6)
        width = 0.8 / len(rows)
        for i, (speed, label, lag) in enumerate(rows):
            ax.bar(x + i * width, lag.max(axis=0)[:6], width, label=f"{speed:g} rad/s, feed-forward {label}")
        ax.set_xticks(x + 0.4 - width / 2, [f"J{j + 1}" for j in range(6)])
        ax.set_ylabel("max lag behind the leader (rad), left arm")
        ax.set_yscale("log")
        ax.axhline(0.02, color="k", lw=0.8, ls="--")
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(a.plot, dpi=120)
        print(f"wrote {a.plot}")


if __name__ == "__main__":
    main()
