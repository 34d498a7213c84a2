"""State stream at 200 Hz: achieved rate and arrival jitter, against a raw Zenoh publisher at the same rate.

Starts `tripilot router` and `tripilot robot --set rates.state_hz=200` (MuJoCo, no
cameras) and, as the baseline, a bare publisher process that puts 600-byte
payloads at 200 Hz with the same loop helper through the same router. This
process subscribes to both and measures inter-arrival intervals on its clock.

    python benchmarks/bench_state_stream.py [--seconds 20]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import Service, free_port, pct, verdict, wait_for

from tripilot.shared import keys
from tripilot.shared import messages as m
from tripilot.shared.transport import Node, ZenohConfig

RAW_PUBLISHER = """
import sys, threading, zenoh
from tripilot.shared.loop import RateLoop
from tripilot.shared.transport import ZenohConfig, open_session
s = open_session(ZenohConfig(connect=(sys.argv[1],)))
pub = s.declare_publisher(sys.argv[2], priority=zenoh.Priority.REAL_TIME, express=True)
stop = threading.Event(); threading.Timer(float(sys.argv[3]), stop.set).start()
RateLoop("raw", 200.0).run(lambda now: pub.put(b"x" * 600), stop)
s.close()
"""


def summarize(label: str, stamps: list[float], rate: float) -> tuple[float, float]:
    t = np.asarray(stamps)
    dt = np.diff(t) * 1e3
    achieved = (len(t) - 1) / (t[-1] - t[0])
    jitter = np.abs(dt - 1e3 / rate)
    j50, j99 = pct(jitter, 50, 99)
    print(
        f"  {label:<28s} {achieved:7.1f} Hz   interval p50 {np.median(dt):6.2f} ms   jitter p50 {j50:6.3f} ms   "
        f"p99 {j99:6.3f} ms   (n={len(t)})"
    )
    return achieved, j99


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=20.0)
    args = ap.parse_args()
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    rid = "bench"
    router = Service("router", ["router", "--listen", ep, "--robot-id", rid])
    robot = Service(
        "robot",
        [
            "robot",
            "--connect",
            ep,
            "--robot-id",
            rid,
            "--scene",
            "empty",
            "--set",
            "mujoco.cameras_enabled=false",
            "--set",
            "rates.state_hz=200",
        ],
    )
    node = Node("bench", rid, ZenohConfig(connect=(ep,), connect_timeout_s=30))
    state_t: list[float] = []
    raw_t: list[float] = []
    lock = threading.Lock()
    recording = threading.Event()

    def on_state(rec) -> None:
        if recording.is_set():
            with lock:
                state_t.append(rec.t_recv_ns * 1e-9)

    def on_raw(_sample) -> None:
        if recording.is_set():
            with lock:
                raw_t.append(time.monotonic())

    try:
        sub = node.latest(keys.ROBOT_STATE, m.RobotState, on_message=on_state)
        raw_key = f"tripilot/{rid}/bench/raw"
        node.session.declare_subscriber(raw_key, on_raw)
        wait_for(sub.get, 60, "robot state")
        raw = subprocess.Popen([sys.executable, "-c", RAW_PUBLISHER, ep, raw_key, str(args.seconds + 3)])
        time.sleep(2.0)
        recording.set()
        time.sleep(args.seconds)
        recording.clear()
        raw.wait(10)
        stats = node.request(keys.STATS.key(rid, service="robot"), None, m.ServiceStats)
    finally:
        node.close()
        robot.stop()
        router.stop()
    print("State stream at 200 Hz (loopback, through the Python router), arrival at a subscriber")
    rate_s, j99_s = summarize("robot/state (RobotState)", state_t, 200.0)
    _, j99_r = summarize("raw 600 B publisher (baseline)", raw_t, 200.0)
    loop = next(lp for lp in stats.loops if lp.name == "robot.control")
    print(
        f"  robot control loop: {loop.achieved_hz:.1f}/{loop.rate_hz:.0f} Hz, {loop.overruns} overruns, "
        f"jitter p99 {loop.jitter_p99_ms:.3f} ms"
    )
    print(
        f"  achieved rate {rate_s:.1f} Hz (goal 200)  {verdict(rate_s >= 195.0)};  "
        f"jitter p99 ratio state/raw = {j99_s / j99_r if j99_r else float('inf'):.2f}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
