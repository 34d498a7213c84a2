"""Force reflection into a stiff wall over a delayed, lossy link: passivity controller on vs off.

Runs services/reflection_delay.py's closed loop (simulated hand -> MuJoCo leader -> 75 +- 15 ms, 3 % loss ->
MuJoCo follower pressing a stiff wall -> back) twice per seed, once with the passivity observer/controller and
the delay scheduling, once without, and prints the three pass figures for each: the leader's peak-to-peak motion
from 3 s after contact until the hand lets go, the worst energy balance W, and the ringing after release.
``--plot`` draws the before/after figure of docs/feedback.md (needs matplotlib).

``--services`` runs the same push through the real services instead, in real time: ``tripilot router``, ``tripilot
robot --scene reflection_wall`` and ``tripilot station --set operator_source=dashboard`` as processes, the station
reaching the router through ``shared/impair.py``'s ImpairedLink (delay and jitter each way, in order; TCP has no
loss to add), and this script as the operator's hand: it publishes OperatorInput hand targets for the simulated
leaders (ramp, hold), then stops, which lets go. The leader's joint comes from the station's commands as they
reach the router, W from its arm cue.

    python benchmarks/exp_reflection_delay.py [--seeds 3] [--delay-ms 75] [--plot docs/img/reflection_delay.png]
    python benchmarks/exp_reflection_delay.py --services [--delay-ms 75]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import Service, free_port, wait_for

from tripilot.services.reflection_delay import JOINT, WallRun, WallRunConfig, off, run_wall, wall_figures
from tripilot.shared import description as desc
from tripilot.shared import keys
from tripilot.shared import messages as m
from tripilot.shared.impair import ImpairedLink
from tripilot.shared.transport import Node, ZenohConfig

_OFF = ["--set", "passivity.enabled=false", "--set", "passivity.gain_rtt_ms=0"]
_OFF += ["--set", "passivity.kd_per_rtt_s=[0,0,0,0,0,0]"]


def run_services(cfg: WallRunConfig, on: bool) -> WallRun:
    """One push through router, robot and station processes, the station behind an ImpairedLink."""
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    rid = f"wall{port}"
    net = ["--robot-id", rid]
    services = [
        Service("router", ["router", "--listen", ep, *net]),
        Service(
            "robot",
            ["robot", "--connect", ep, *net, "--scene", "reflection_wall", "--set", "mujoco.cameras_enabled=false"],
        ),
    ]
    link = ImpairedLink(port, delay_ms=cfg.delay_ms, jitter_ms=cfg.jitter_ms, seed=cfg.seed)
    link.start()
    station = ["station", "--connect", link.endpoint, *net, "--set", "operator_source=dashboard"]
    services.append(Service("station", station + ([] if on else _OFF)))
    node = Node("bench", rid, ZenohConfig(connect=(ep,), connect_timeout_s=30))
    lead: list[tuple[float, float]] = []
    cue: list[tuple[float, float, float]] = []
    fol: list[tuple[float, float, int]] = []
    t0 = [0.0]

    def on_cmd(rec: object) -> None:
        c = rec.msg  # type: ignore[attr-defined]
        lead.append((c.header.t_mono_ns * 1e-9 - t0[0], float(c.arm_q_rad[JOINT])))

    def on_cue(rec: object) -> None:
        c = rec.msg  # type: ignore[attr-defined]
        if c.passivity_w_j is not None:
            cue.append((c.header.t_mono_ns * 1e-9 - t0[0], float(c.passivity_w_j[JOINT]), float(c.tau_ff_nm[JOINT])))

    def on_state(rec: object) -> None:
        s = rec.msg  # type: ignore[attr-defined]
        fol.append((s.header.t_mono_ns * 1e-9 - t0[0], float(s.arm_q_rad[JOINT]), int(s.contacts)))

    try:
        state = node.latest(keys.ROBOT_STATE, m.RobotState, on_message=on_state)
        node.latest(keys.COMMAND, m.WholeBodyCommand, on_message=on_cmd)
        node.latest(keys.ARM_CUE, m.ArmCue, on_message=on_cue)
        pub = node.publisher(keys.OPERATOR_INPUT)
        stamp = pub.header
        hand = np.zeros(12)

        def send(q: np.ndarray) -> None:
            pub.put(
                m.OperatorInput(
                    header=stamp(),
                    pedal_target_rad=m.f64(np.zeros(3)),
                    arm_joint_names=desc.ARM_JOINT_NAMES,
                    arm_q_target_rad=m.f64(q),
                    gripper_m=m.f64(np.full(2, desc.PIPER.gripper_max_m)),
                )
            )

        deadline = time.monotonic() + 90.0
        while not ((s := state.get()) is not None and s.msg.mode == "TELEOP"):
            if time.monotonic() > deadline:
                raise TimeoutError("the robot never reached TELEOP")
            send(hand)
            time.sleep(0.02)
        t0[0] = time.monotonic()
        for buf in (lead, cue, fol):
            buf.clear()
        t_release = cfg.ramp_s + cfg.hold_s
        while (t := time.monotonic() - t0[0]) < t_release:  # the hand: ramp into the wall, hold
            hand[JOINT] = cfg.push_rad * min(1.0, t / cfg.ramp_s)
            send(hand)
            time.sleep(0.02)
        time.sleep(cfg.release_s)  # no more hand targets: the station's hands let go after 0.5 s
        wait_for(lambda: lead and lead[-1][0] > t_release + cfg.release_s - 0.3, 10.0, "the last commands")
    finally:
        node.close()
        for svc in reversed(services):
            svc.stop()
        link.close()
    a, c, f = np.asarray(lead), np.asarray(cue), np.asarray(fol)
    contact = f[f[:, 2] > 0, 0]
    w = np.interp(a[:, 0], c[:, 0], c[:, 1]) if len(c) else np.zeros(len(a))
    run = WallRun(
        t_s=a[:, 0],
        q_lead_rad=a[:, 1],
        q_fol_rad=np.interp(a[:, 0], f[:, 0], f[:, 1]),
        tau_ff_nm=np.interp(a[:, 0], c[:, 0], c[:, 2]) if len(c) else np.zeros(len(a)),
        w_j=w,
        damping_nms=np.zeros(len(a)),
        contacts=np.interp(a[:, 0], f[:, 0], f[:, 2]),
        t_contact_s=float(contact[0]) if contact.size else None,
        t_release_s=t_release + 0.5,  # the station's hands let go once its operator input is 0.5 s old
    )
    run.figures = wall_figures(run)
    return run


def _row(name: str, seed: int, r: WallRun) -> str:
    f = r.figures
    return (
        f"{name:<4} seed {seed}: contact at {f['contact_s']:.2f} s, held p2p {f['held_p2p_rad'] * 1e3:7.2f} mrad, "
        f"W min {f['w_min_j']:8.3f} J, ringing after release {f['after_release_ring_rad'] * 1e3:6.2f} mrad"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=3, help="link realisations per condition (default 3)")
    ap.add_argument("--delay-ms", type=float, default=75.0, help="one-way delay, each direction (default 75)")
    ap.add_argument("--jitter-ms", type=float, default=15.0, help="uniform jitter (default 15)")
    ap.add_argument("--loss", type=float, default=0.03, help="message loss per direction (default 0.03)")
    ap.add_argument("--plot", type=Path, help="write the before/after plot here (PNG)")
    ap.add_argument("--services", action="store_true", help="through the real services and an ImpairedLink")
    a = ap.parse_args()
    base = WallRunConfig(delay_ms=a.delay_ms, jitter_ms=a.jitter_ms, loss=a.loss)
    first: dict[str, WallRun] = {}
    for seed in range(a.seeds):
        cfg = dataclasses.replace(base, seed=seed)
        for name, c in (("on", cfg), ("off", off(cfg))):
            r = run_services(cfg, name == "on") if a.services else run_wall(c)
            first.setdefault(name, r)
            print(_row(name, seed, r), flush=True)
    if a.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
        for name, r in first.items():
            label = "passivity + delay scheduling" if name == "on" else "eq. (1) only"
            ax[0].plot(r.t_s, r.q_lead_rad, label=f"leader, {label}")
            ax[0].plot(r.t_s, r.q_fol_rad, "--", label=f"follower, {label}")
            ax[1].plot(r.t_s, r.tau_ff_nm, label=label)
            ax[2].plot(r.t_s, r.w_j, label=label)
        for x in ax:
            x.axvline(first["on"].t_release_s, color="grey", lw=0.8)
            x.grid(alpha=0.3)
        ax[0].set_ylabel("right joint 1 [rad]")
        ax[1].set_ylabel("leader torque sent [N m]")
        ax[2].set_ylabel("energy balance W [J]")
        ax[2].set_xlabel(f"time [s] (hand lets go at {first['on'].t_release_s:.0f} s)")
        ax[0].legend(fontsize=7, loc="upper left")
        ax[2].legend(fontsize=7)
        fig.suptitle(f"Stiff wall, {a.delay_ms:.0f} +- {a.jitter_ms:.0f} ms each way, {a.loss * 100:.0f} % loss")
        fig.tight_layout()
        a.plot.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(a.plot, dpi=90)
        print(f"plot: {a.plot}")


if __name__ == "__main__":
    main()
