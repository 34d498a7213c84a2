"""Watchdog hold latency: how long after the station's last command the robot holds, on this host as it is.

Starts `tripilot router` and `tripilot robot` (MuJoCo, no cameras unless ``--cameras``). This process
plays the station: it sends WholeBodyCommand at 100 Hz for ``--burst`` seconds, stops dead, and waits
for the robot's RobotState to say HOLD (watchdog); the robot publishes that state at once when it
trips. Then it sends again (the robot resumes TELEOP on fresh commands) and repeats. Per trial:

* hold latency = arrival of the first HOLD state here - t_mono_ns of the last command sent (one host,
  one monotonic clock): the watchdog's deadline, plus the watchdog thread's wake-up lateness, plus one
  state delivery (sub-millisecond on loopback);
* the robot's own ``watchdog_trip_age_ms`` (the newest command's age when it tripped, on its clock).

Same-run baseline: a probe thread in a separate process sleeping exactly the deadline in a loop; its
oversleep is what this host's scheduler alone costs a sleeping thread right now. ``--load N`` adds N
busy-loop processes for the measurement (the promise is about a loaded host).

    python benchmarks/bench_watchdog.py [--trials 40] [--load 0] [--cameras]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import Service, free_port, hold_command, row, wait_for

from tripilot.shared import keys
from tripilot.shared import messages as m
from tripilot.shared.transport import Node, ZenohConfig

_PROBE = """
import sys, time
deadline_s, seconds = float(sys.argv[1]), float(sys.argv[2])
t_end = time.monotonic() + seconds
while time.monotonic() < t_end:
    t0 = time.monotonic()
    time.sleep(deadline_s)
    print((time.monotonic() - t0 - deadline_s) * 1e3, flush=True)
"""

_BUSY = "import time\nt = time.monotonic() + float(__import__('sys').argv[1])\nwhile time.monotonic() < t: pass\n"


def trials(node: Node, robot_id: str, n: int, burst_s: float) -> tuple[list[float], list[float]]:
    state = node.latest(keys.ROBOT_STATE, m.RobotState)
    wait_for(state.get, 60, "robot state")
    q_hold = np.asarray(state.get().msg.arm_q_rad)
    pub = node.publisher(keys.COMMAND)

    def send() -> m.Header:
        h = pub.header()
        pub.put(hold_command(h, q_hold))
        return h

    for _ in range(30):
        send()
        time.sleep(0.01)
    req = m.ModeRequest(header=m.Stamper("bench")(), mode="TELEOP")
    reply = node.request(keys.MODE.key(robot_id), req, m.ModeReply)
    if reply.mode != "TELEOP":
        raise SystemExit(f"benchmark: robot refused TELEOP: {reply.detail}")
    hold_ms: list[float] = []
    trip_age_ms: list[float] = []
    skipped = 0
    for _ in range(n):
        t_end = time.monotonic() + burst_s
        last = send()
        while time.monotonic() < t_end:
            time.sleep(0.01)
            last = send()
        if state.get().msg.mode != "TELEOP":
            skipped += 1  # it held during the burst itself (this host stalled us): the next burst resumes it
            continue
        events = state.get().msg.watchdog_events
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            rec = state.get()
            if rec.msg.watchdog_events > events:
                hold_ms.append((rec.t_recv_ns - last.t_mono_ns) * 1e-6)
                trip_age_ms.append(rec.msg.watchdog_trip_age_ms)
                break
            time.sleep(0.0005)
    print(f"{len(hold_ms)} clean trials, {skipped} skipped (the robot held during the burst: this host stalled us)")
    return hold_ms, trip_age_ms


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=40)
    ap.add_argument("--burst", type=float, default=0.4, help="seconds of commands before each silence")
    ap.add_argument("--load", type=int, default=0, help="busy-loop processes to add during the measurement")
    ap.add_argument("--cameras", action="store_true", help="render the robot's cameras too (more load)")
    args = ap.parse_args()
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    rid = "benchwd"
    router = Service("router", ["router", "--listen", endpoint, "--robot-id", rid])
    robot_args = ["robot", "--connect", endpoint, "--robot-id", rid, "--scene", "room"]
    if not args.cameras:
        robot_args += ["--set", "mujoco.cameras_enabled=false"]
    robot = Service("robot", robot_args)
    busy: list[subprocess.Popen[bytes]] = []
    probe: subprocess.Popen[str] | None = None
    node: Node | None = None
    try:
        node = Node("bench-station", rid, ZenohConfig(connect=(endpoint,), connect_timeout_s=30))
        deadline_ms = 100.0
        seconds = args.trials * (args.burst + 0.3) + 30
        busy = [subprocess.Popen([sys.executable, "-c", _BUSY, str(seconds)]) for _ in range(args.load)]
        probe = subprocess.Popen(
            [sys.executable, "-c", _PROBE, str(deadline_ms * 1e-3), str(seconds)], stdout=subprocess.PIPE, text=True
        )
        hold, trip_age = trials(node, rid, args.trials, args.burst)
    finally:
        if node is not None:
            node.close()
        for b in busy:
            b.kill()
        robot.stop()
        router.stop()
    assert probe is not None
    probe.kill()
    out, _ = probe.communicate(timeout=10)
    oversleep = [float(x) for x in out.split()]
    with open("/proc/loadavg") as f:
        load = f.read().split()[0]
    print(f"Watchdog hold after the last command (deadline {deadline_ms:.0f} ms; load {load}, +{args.load} busy)")
    print(row("hold latency: last command sent -> HOLD state here", hold))
    print(f"  {'':<44s} max {max(hold):8.3f} ms" if hold else "  no clean trial")
    print(row("robot's own trip age (newest command's age)", trip_age))
    print(row("baseline: a thread's oversleep of the deadline", oversleep))
    late = [h - deadline_ms for h in hold]
    print(row("hold latency past the deadline", late))
    return 0


if __name__ == "__main__":
    sys.exit(main())
