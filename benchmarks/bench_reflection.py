"""Force-reflection path: follower effort sample -> leader torque command, and the leader loop's rate.

Starts `tripilot router`, `tripilot robot` (MuJoCo, no cameras) and `tripilot
station` (simulated devices). The station reflects every new RobotState in
its subscriber callback (eq. 1, both arms) and writes the leaders' MIT
feed-forward; it records robot publish -> leader write per sample
(``effort_to_leader_ms``, one host, one monotonic clock). The baseline is a
raw Zenoh one-way ping to the same station process through the same router.

Goals: effort -> leader p99 <= 2x the raw one-way p99; the leader loop at
>= 200 Hz with < 1 % overruns.

    python benchmarks/bench_reflection.py [--seconds 20]
"""

from __future__ import annotations

import argparse
import struct
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import BareLoop, Service, free_port, pct, row, verdict, wait_for

from tripilot.shared import keys
from tripilot.shared import messages as m
from tripilot.shared.transport import Node, ZenohConfig


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=20.0)
    args = ap.parse_args()
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    rid = "bench"
    services = [
        Service("router", ["router", "--listen", ep, "--robot-id", rid]),
        Service(
            "robot",
            ["robot", "--connect", ep, "--robot-id", rid, "--scene", "empty", "--set", "mujoco.cameras_enabled=false"],
        ),
        Service("station", ["station", "--connect", ep, "--robot-id", rid, "--set", "operator.script=cruise"]),
    ]
    node = Node("bench", rid, ZenohConfig(connect=(ep,), connect_timeout_s=30))
    raw: list[float] = []
    lock = threading.Lock()

    def on_echo(sample) -> None:
        t_recv, t_send = struct.unpack("<qq", sample.payload.to_bytes()[:16])
        with lock:
            raw.append((t_recv - t_send) * 1e-6)

    try:
        node.session.declare_subscriber(keys.PING_ECHO.key(rid, service="station"), on_echo)
        arm = node.latest(keys.ARM_CUE, m.ArmCue)
        wait_for(lambda: arm.get() is not None and not arm.get().msg.stale, 90, "reflection running")
        before = node.request(keys.STATS.key(rid, service="station"), None, m.ServiceStats)
        ping = node.session.declare_publisher(keys.PING.key(rid, service="station"), express=True)
        bare = BareLoop(250.0, args.seconds)
        t_end = time.monotonic() + args.seconds
        i = 0
        while time.monotonic() < t_end:
            ping.put(struct.pack("<qq", time.monotonic_ns(), i) + b"\0" * 48)
            i += 1
            time.sleep(0.01)
        time.sleep(0.3)
        after = node.request(keys.STATS.key(rid, service="station"), None, m.ServiceStats)
    finally:
        node.close()
        for s in reversed(services):
            s.stop()
    floor = bare.result()
    p50_e, p99_e, _max_e, n_e = after.latencies_ms["effort_to_leader_ms"]
    _, p99_r = pct(raw, 50, 99)
    loop = next(lp for lp in after.loops if lp.name == "station.haptics")
    loop0 = next(lp for lp in before.loops if lp.name == "station.haptics")
    ticks = loop.ticks - loop0.ticks
    overruns = loop.overruns - loop0.overruns
    share = overruns / ticks if ticks else 1.0
    ratio = p99_e / p99_r if p99_r else float("inf")
    print("Force reflection: robot publishes effort -> station writes the leader torque (loopback, via router)")
    print(row("raw Zenoh one-way to the station (baseline)", raw))
    print(f"  {'RobotState publish -> leader MIT write':<44s} p50 {p50_e:8.3f} ms   p99 {p99_e:8.3f} ms   (n={n_e})")
    print(f"  p99 ratio reflection / raw = {ratio:.2f}  (goal <= 2)  {verdict(ratio <= 2.0)}")
    print(
        f"  leader loop: {loop.achieved_hz:.1f}/{loop.rate_hz:.0f} Hz, {overruns} overruns in {ticks} ticks "
        f"({100 * share:.2f} %; goal >= 200 Hz, < 1 %)  {verdict(loop.achieved_hz >= 200 and share < 0.01)}"
    )
    bare_share = floor["overruns"] / floor["ticks"] if floor["ticks"] else 1.0
    print(
        f"  same-run floor, an empty 250 Hz loop in its own process: {floor['hz']:.1f} Hz, "
        f"{100 * bare_share:.2f} % overruns (what the host's scheduler alone costs)"
    )
    print(
        f"  leader loop jitter p50 {loop.jitter_p50_ms:.3f} ms, p99 {loop.jitter_p99_ms:.3f} ms, "
        f"busy p99 {loop.busy_p99_ms:.3f} ms"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
