"""The command path through an impaired link: what the system adds over the link, how fast the base stops when
the link goes, and how fast control resumes when it comes back.

Starts `tripilot router` and `tripilot robot` (MuJoCo, no cameras); this process plays the station through
``shared/impair.py``'s ImpairedLink in front of the router (Zenoh shared memory is off, so every byte crosses
it). Everything runs on one host, so one-way times are on one monotonic clock.

1. Delay sweep (``--delays``, one-way ms; 0/25/75 = 0/50/150 ms RTT): as bench_command_path.py, WholeBodyCommand
   at 100 Hz with interleaved raw 64-byte pings through the same link. The baseline is the raw Zenoh ping's
   one-way time through the proxy, measured in the same run; "added" is the command's publish -> applied time
   (the robot's own ``command_apply_ms``) minus it. Goal: the system adds <= 1 ms over the link.
2. Link loss and recovery (``--losses`` trials each of a stall and a cut): the station drives the base at
   0.2 m/s; the link then stalls (every byte held for ``--outage-s``, then released in order) or is cut
   (connections closed, new ones refused for ``--outage-s``). From the robot's state stream, read by a monitor
   on the router's side of the link: loss -> base stopped (applied twist zero), against the robot's watchdog
   deadline (goal: <= 100 ms after it; LeKiwi's watchdog is 500 ms), and link back -> base driving again. A
   probe process sleeping the deadline in a loop measures the host's own oversleep in the same run.

    python benchmarks/bench_impaired_link.py [--seconds 15] [--delays 0,25,75] [--losses 5] [--outage-s 2]
"""

from __future__ import annotations

import argparse
import contextlib
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgspec
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_command_path import measure
from bench_watchdog import _PROBE
from common import Service, free_port, hold_command, pct, row, verdict, wait_for

from tripilot.shared import keys
from tripilot.shared import messages as m
from tripilot.shared.impair import ImpairedLink
from tripilot.shared.transport import Node, ZenohConfig

DEADLINE_MS = 100.0


def start(rid: str, port: int) -> tuple[Service, Service]:
    endpoint = f"tcp/127.0.0.1:{port}"
    router = Service(f"router-{rid}", ["router", "--listen", endpoint, "--robot-id", rid])
    args = ["robot", "--connect", endpoint, "--robot-id", rid, "--scene", "empty"]
    args += ["--set", "mujoco.cameras_enabled=false", "--set", f"watchdog.deadline_ms={DEADLINE_MS:g}"]
    robot = Service(f"robot-{rid}", args)
    return router, robot


def sweep(delay_ms: float, seconds: float) -> tuple[list[float], tuple[float, float, float, int]]:
    rid = f"imp{int(delay_ms)}"
    port = free_port()
    router, robot = start(rid, port)
    link = ImpairedLink(port, delay_ms=delay_ms).start()
    try:
        raw, st = measure(seconds, 100.0, rid, link.endpoint)
    finally:
        link.close()
        robot.stop()
        router.stop()
    return raw, st.latencies_ms["command_apply_ms"]


class Driver:
    """A 100 Hz station driving the base forward through the link; a monitor on the router's side."""

    def __init__(self, rid: str, link: ImpairedLink, port: int) -> None:
        self.node = Node("bench-station", rid, ZenohConfig(connect=(link.endpoint,), connect_timeout_s=30))
        self.monitor = Node("bench-monitor", rid, ZenohConfig(connect=(f"tcp/127.0.0.1:{port}",), connect_timeout_s=30))
        self.states: list[tuple[int, str, bool, float]] = []  # robot stamp, mode, tripped, applied vx
        self._lock = threading.Lock()
        self.state = self.monitor.latest(keys.ROBOT_STATE, m.RobotState, on_message=self._on_state)
        wait_for(self.state.get, 60, "robot state")
        self.q = np.asarray(self.state.get().msg.arm_q_rad)
        self.pub = self.node.publisher(keys.COMMAND)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _on_state(self, rec) -> None:  # type: ignore[no-untyped-def]
        s = rec.msg
        with self._lock:
            self.states.append((s.header.t_mono_ns, s.mode, s.watchdog_tripped, s.base_twist_applied.vx_mps))

    def _run(self) -> None:
        while not self.stop.wait(0.01):
            cmd = msgspec.structs.replace(hold_command(self.pub.header(), self.q), base_twist=m.Twist2D(vx_mps=0.2))
            with contextlib.suppress(Exception):  # the session is reconnecting: the next tick tries again
                self.pub.put(cmd)

    def engage(self) -> None:
        def granted() -> bool:
            req = m.ModeRequest(header=self.node.header_stamper(m.ModeRequest)(), mode="TELEOP", reason="bench")
            try:
                return bool(self.node.request(keys.MODE.key(self.node.robot_id), req, m.ModeReply, timeout_s=5.0).ok)
            except Exception:
                return False

        wait_for(granted, 60, "TELEOP")

    def after(self, t_ns: int, pred) -> int | None:  # type: ignore[no-untyped-def]
        """The robot stamp of the first state at or after ``t_ns`` that satisfies ``pred``."""
        with self._lock:
            for s in self.states:
                if s[0] >= t_ns and pred(s):
                    return s[0]
        return None

    def close(self) -> None:
        self.stop.set()
        self.thread.join(timeout=2)
        self.node.close()
        self.monitor.close()


def driving(s: tuple[int, str, bool, float]) -> bool:
    return s[1] == "TELEOP" and not s[2] and s[3] > 0.15


def losses(n: int, outage_s: float) -> dict[str, tuple[list[float], list[float]]]:
    """Per kind (stall, cut): loss -> base stopped, and link back -> driving again, in ms."""
    rid = "implost"
    port = free_port()
    router, robot = start(rid, port)
    link = ImpairedLink(port).start()
    out: dict[str, tuple[list[float], list[float]]] = {"stall": ([], []), "cut": ([], [])}
    drv = Driver(rid, link, port)
    try:
        drv.engage()
        for i in range(2 * n):
            kind = "stall" if i % 2 == 0 else "cut"
            wait_for(lambda: drv.after(time.monotonic_ns() - 300_000_000, driving), 60, "the base driving")
            time.sleep(1.0)
            t_loss = time.monotonic_ns()
            if kind == "stall":
                link.stall(outage_s)
            else:
                link.flap(outage_s)
            t_back = t_loss + int(outage_s * 1e9)
            stopped = wait_for(lambda t=t_loss: drv.after(t, lambda s: s[3] == 0.0), 30, "the base to stop")
            resumed = wait_for(lambda t=t_back: drv.after(t, driving), 60, "the base driving again")
            out[kind][0].append((int(stopped) - t_loss) * 1e-6)  # type: ignore[call-overload]
            out[kind][1].append((int(resumed) - t_back) * 1e-6)  # type: ignore[call-overload]
            print(f"  {kind} {i // 2 + 1}: stopped after {out[kind][0][-1]:.0f} ms, resumed {out[kind][1][-1]:.0f} ms")
    finally:
        drv.close()
        link.close()
        robot.stop()
        router.stop()
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=15.0, help="commands per delay (default 15 s at 100 Hz)")
    ap.add_argument("--delays", default="0,25,75", help="one-way delays to sweep, ms (default 0,25,75)")
    ap.add_argument("--losses", type=int, default=5, help="trials of each outage kind (default 5; 0: skip)")
    ap.add_argument("--outage-s", type=float, default=2.0, help="how long each outage lasts (default 2 s)")
    args = ap.parse_args()

    print("Command path through the impairment proxy (station -> proxy -> Python router -> robot, one host)")
    print(f"  {'one-way delay':<16}{'raw p50':>9}{'raw p99':>9}{'cmd p50':>9}{'cmd p99':>9}{'added p50':>11}{'p99':>7}")
    worst = 0.0
    for d in (float(x) for x in args.delays.split(",") if x):
        raw, (c50, c99, _mx, n) = sweep(d, args.seconds)
        r50, r99 = pct(raw, 50, 99)
        worst = max(worst, c50 - r50)
        print(
            f"  {d:>6.0f} ms       {r50:9.2f}{r99:9.2f}{c50:9.2f}{c99:9.2f}{c50 - r50:11.2f}{c99 - r99:7.2f}  (n={n})"
        )
    print(f"  the system adds at most {worst:.2f} ms (median) over the link  (goal <= 1 ms)  {verdict(worst <= 1.0)}")

    if args.losses <= 0:
        return 0
    seconds = args.losses * 2 * (args.outage_s + 6.0) + 60
    probe = subprocess.Popen(
        [sys.executable, "-c", _PROBE, str(DEADLINE_MS * 1e-3), str(seconds)], stdout=subprocess.PIPE, text=True
    )
    print(f"\nLink loss and recovery ({args.outage_s:g} s outages; watchdog deadline {DEADLINE_MS:.0f} ms)")
    try:
        res = losses(args.losses, args.outage_s)
    finally:
        probe.kill()
    oversleep = [float(x) for x in probe.communicate(timeout=10)[0].split()]
    print(row("baseline: a process's oversleep of the deadline", oversleep))
    for kind, (stop, resume) in res.items():
        print(row(f"{kind}: loss -> base stopped", stop))
        s50 = pct(stop, 50)[0]
        ok = verdict(s50 <= DEADLINE_MS + 100)
        print(f"    {s50 - DEADLINE_MS:+.0f} ms after the deadline (median; goal <= 100)  {ok}")
        print(row(f"{kind}: link back -> driving again", resume))
    return 0


if __name__ == "__main__":
    sys.exit(main())
