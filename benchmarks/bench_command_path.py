"""Command path: station publish -> robot apply, against a raw Zenoh ping between the same processes.

Starts `tripilot router` and `tripilot robot` (MuJoCo, no cameras). This
process plays the station: it publishes WholeBodyCommand at 100 Hz and,
interleaved, raw 64-byte pings to the robot's ping key. Both are measured
one-way on the shared monotonic clock of this host:

* command: robot apply time (in the robot's Zenoh callback, after decode,
  validation, clamping and the backend write) minus the command header's
  t_mono_ns, from the robot's own ``command_apply_ms`` samples;
* baseline: the robot's receive time of a raw ping (echoed back) minus its
  send time, through the same router.

Goal: command p99 within 1.5x of the raw Zenoh p99 (the paper reports 21.8 ms
pedal-to-base on its ROS stack).

    python benchmarks/bench_command_path.py [--seconds 30] [--ui-browsers 0]
"""

from __future__ import annotations

import argparse
import struct
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import Service, free_port, hold_command, pct, row, verdict, wait_for

from tripilot.shared import keys
from tripilot.shared import messages as m
from tripilot.shared.transport import Node, ZenohConfig


def measure(
    seconds: float, rate_hz: float, robot_id: str, endpoint: str, cfg: ZenohConfig | None = None
) -> tuple[list[float], m.ServiceStats]:
    """Play the station for ``seconds``; ``cfg`` overrides the session config (bench_tls.py: certificates)."""
    node = Node("bench-station", robot_id, cfg or ZenohConfig(connect=(endpoint,), connect_timeout_s=30))
    raw_ms: list[float] = []
    lock = threading.Lock()

    def on_echo(sample) -> None:
        data = sample.payload.to_bytes()
        t_recv, t_send = struct.unpack("<qq", data[:16])
        with lock:
            raw_ms.append((t_recv - t_send) * 1e-6)

    node.session.declare_subscriber(keys.PING_ECHO.key(robot_id, service="robot"), on_echo)
    state = node.latest(keys.ROBOT_STATE, m.RobotState)
    wait_for(state.get, 60, "robot state")
    q_hold = np.asarray(state.get().msg.arm_q_rad)
    pub = node.publisher(keys.COMMAND)
    ping_key = keys.PING.key(robot_id, service="robot")
    ping_pub = node.session.declare_publisher(ping_key, express=True)

    def command() -> m.WholeBodyCommand:
        return hold_command(pub.header(), q_hold)

    for _ in range(20):
        pub.put(command())
        time.sleep(0.01)
    reply = node.request(
        keys.MODE.key(robot_id), m.ModeRequest(header=m.Stamper("bench")(), mode="TELEOP"), m.ModeReply
    )
    if reply.mode != "TELEOP":
        raise SystemExit(f"benchmark: robot refused TELEOP: {reply.detail}")
    period = 1.0 / rate_hz
    t_next = time.monotonic()
    n = int(seconds * rate_hz)
    for i in range(n):
        t_next += period
        pub.put(command())
        time.sleep(period / 2)
        ping_pub.put(struct.pack("<qq", time.monotonic_ns(), i) + b"\0" * 48)
        delay = t_next - time.monotonic()
        if delay > 0:
            time.sleep(delay)
    time.sleep(0.3)
    stats = node.request(keys.STATS.key(robot_id, service="robot"), None, m.ServiceStats, timeout_s=10.0)
    node.close()
    with lock:
        raw = list(raw_ms)
    return raw, stats


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--rate", type=float, default=100.0)
    ap.add_argument(
        "--robot-set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="extra robot config override, e.g. rates.control_hz=250 (repeatable)",
    )
    args = ap.parse_args()
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    rid = "bench"
    router = Service("router", ["router", "--listen", endpoint, "--robot-id", rid])
    robot = Service(
        "robot",
        [
            "robot",
            "--connect",
            endpoint,
            "--robot-id",
            rid,
            "--scene",
            "empty",
            "--set",
            "mujoco.cameras_enabled=false",
            *(x for kv in args.robot_set for x in ("--set", kv)),
        ],
    )
    try:
        raw, st = measure(args.seconds, args.rate, rid, endpoint)
    finally:
        robot.stop()
        router.stop()
    p50_c, p99_c, _max_c, n_c = st.latencies_ms["command_apply_ms"]
    _p50_r, p99_r = pct(raw, 50, 99)
    ratio = p99_c / p99_r if p99_r > 0 else float("inf")
    print("Command path, station publish -> robot apply (loopback, client -> Python router -> client)")
    print(row("raw Zenoh one-way (baseline, same processes)", raw))
    print(
        f"  {'WholeBodyCommand publish -> applied':<44s} p50 {p50_c:8.3f} ms   p99 {p99_c:8.3f} ms   (n={n_c}, "
        f"robot-side window of the last 4096)"
    )
    h50, h99, _, _ = st.latencies_ms["command_handling_ms"]
    print(f"  {'  of which decode, validate, clamp, apply':<44s} p50 {h50:8.3f} ms   p99 {h99:8.3f} ms")
    print(f"  p99 ratio command / raw = {ratio:.2f}  (goal <= 1.5)  {verdict(ratio <= 1.5)}")
    print("  the paper reports 21.8 ms pedal-to-base on its ROS stack")
    return 0


if __name__ == "__main__":
    sys.exit(main())
