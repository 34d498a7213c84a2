"""Force reflection into a stiff wall over a delayed, lossy link: passivity controller on vs off.

Runs services/reflection_delay.py's closed loop (simulated hand -> MuJoCo leader -> 75 +- 15 ms, 3 % loss ->
MuJoCo follower pressing a stiff wall -> back) twice per seed, once with the passivity observer/controller and
the delay scheduling, once without, and prints the three pass figures for each: the leader's peak-to-peak motion
from 3 s after contact until the hand lets go, the worst energy balance W, and the ringing after release.
``--plot`` draws the before/after figure of docs/feedback.md (needs matplotlib).

``--services`` runs the same push through the real services instead, in real time: ``tripilot router``, ``tripilot
robot --scene reflection_wall`` and ``tripilot station --set operator_source=dashboard`` as processes, the station
reaching the router through ``shared/impair.py``'s ImpairedDatagramLink (a Zenoh ``udp/`` link: delay and jitter
each way, in order, and ``--loss`` of the datagrams really dropped once the robot is in TELEOP; ``--loss 0`` uses
the TCP proxy), and this
script as the operator's hand (services/reflection_delay.py: push_through_services): it publishes OperatorInput
hand targets for the simulated leaders (ramp, hold), then stops, which lets go. The leader's joint comes from the
station's commands as they reach the router, W from its arm cue.

    python benchmarks/exp_reflection_delay.py [--seeds 3] [--delay-ms 75] [--plot docs/img/reflection_delay.png]
    python benchmarks/exp_reflection_delay.py --services [--delay-ms 75]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import Service, free_port

from tripilot.services.reflection_delay import (
    STATION_OFF,
    WallRun,
    WallRunConfig,
    off,
    push_through_services,
    run_wall,
)
from tripilot.shared.impair import ImpairedDatagramLink, ImpairedLink
from tripilot.shared.transport import Node, ZenohConfig


def run_services(cfg: WallRunConfig, on: bool) -> WallRun:
    """One push through router, robot and station processes, the station behind an impaired link: UDP with
    ``cfg.loss`` dropped datagrams each way, or (loss 0) TCP."""
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    rid = f"wall{port}"
    net = ["--robot-id", rid]
    services = [
        Service("router", ["router", "--listen", ep, "--listen", f"udp/127.0.0.1:{port}", *net]),
        Service(
            "robot",
            ["robot", "--connect", ep, *net, "--scene", "reflection_wall", "--set", "mujoco.cameras_enabled=false"],
        ),
    ]
    impair = dict(delay_ms=cfg.delay_ms, jitter_ms=cfg.jitter_ms, seed=cfg.seed)
    link = (ImpairedDatagramLink(port, **impair) if cfg.loss else ImpairedLink(port, **impair)).start()
    station = ["station", "--connect", link.endpoint, *net, "--set", "operator_source=dashboard"]
    services.append(Service("station", station + ([] if on else list(STATION_OFF))))
    node = Node("bench", rid, ZenohConfig(connect=(ep,), connect_timeout_s=30))
    try:
        lossy = (lambda: link.set(loss=cfg.loss)) if cfg.loss else None  # once engaged: see push_through_services
        return push_through_services(node, cfg, on_engaged=lossy)
    finally:
        node.close()
        for svc in reversed(services):
            svc.stop()
        link.close()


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
    ap.add_argument("--services", action="store_true", help="through the real services and an impaired UDP link")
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
