"""Pedal feedback on vs off: the same operator script drives at a wall it cannot see.

Runs `tripilot router`, `tripilot robot --scene corridor` and `tripilot station
--script approach` twice - pedal feedback off, then on - and records the base's
speed against its gap to the corridor's end wall. The scripted operator is the
same both times; it only *feels* the pedal (it eases off when the pedal pushes
back), as a person whose camera view is blocked by a carried box would.

Prints approach speed, closest gap and collision events for both runs, and
writes a plot of speed against gap (``--plot``, needs matplotlib).

    python benchmarks/exp_pedal_feedback.py [--plot artifacts/pedal_feedback.png]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import Service, free_port

from tripilot.services.approach import approach_args, watch_approach
from tripilot.shared.transport import Node, ZenohConfig


def run(pedal_on: bool, seconds: float) -> dict[str, object]:
    """One run; the measurement is services/approach.py's, the same the system test asserts on."""
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    rid = "exp"
    services = [Service(name, args) for name, args in approach_args(ep, rid, pedal_on)]
    node = Node("exp", rid, ZenohConfig(connect=(ep,), connect_timeout_s=30))
    try:
        # Watch until the base has pushed at the wall for `seconds`, however slowly a loaded host gets it there.
        r = watch_approach(node, near_s=seconds, teleop_timeout_s=90.0, timeout_s=120.0)
    finally:
        node.close()
        for s in reversed(services):
            s.stop()
    return {
        "gaps": r.gaps_m,
        "speeds": r.speeds_mps,
        "approach_speed": r.speed_near_max_mps,
        "closest_gap": r.closest_gap_m,
        "collisions": r.collisions,
        "watchdog": r.watchdog_holds,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=6.0, help="how long to watch it push at the wall, per run")
    ap.add_argument("--plot", type=Path, help="write a PNG of speed against gap")
    args = ap.parse_args()
    results = {"off": run(False, args.seconds), "on": run(True, args.seconds)}
    print("Pedal feedback, scene corridor, script 'approach' (drive at the end wall at 0.4 m/s and keep pushing)")
    head = ("feedback", "speed at 0.25-0.30 m", "closest gap", "collision events", "watchdog holds")
    print("  {:<9s} {:>20s} {:>12s} {:>17s} {:>15s}".format(*head))
    for name, r in results.items():
        speed, gap = r["approach_speed"], r["closest_gap"]
        print(f"  {name:<9s} {speed:17.3f} m/s {gap:10.3f} m {r['collisions']:17d} {r['watchdog']:15d}")
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(7, 4))
        for name, r in results.items():
            ax.plot(r["gaps"], r["speeds"], label=f"pedal feedback {name}")
        ax.axvspan(0.40, 0.50, color="orange", alpha=0.15, label="cue ramps in (r_far 0.5 -> r_min 0.4 m)")
        ax.set_xlim(1.5, -0.05)
        ax.set_xlabel("gap between the base's front and the wall [m]")
        ax.set_ylabel("base speed v_x [m/s]")
        ax.set_title("Same operator script, pedal feedback off vs on")
        ax.legend()
        ax.grid(alpha=0.3)
        args.plot.parent.mkdir(parents=True, exist_ok=True)
        fig.tight_layout()
        fig.savefig(args.plot, dpi=120)
        print(f"  plot: {args.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
