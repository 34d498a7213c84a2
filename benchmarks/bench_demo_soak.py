"""The whole demo, soaked: per-minute holds, loop rates, command p99, camera frame sets and dashboard updates.

Runs `tripilot demo` (router, MuJoCo robot with three RGB-D 320x240 cameras at ``--camera-hz``, station
with the scripted operator looping its route, ui) plus one headless Chromium page on the dashboard, for
``--minutes``. Beside it runs an *idle probe*: a process that only sleeps 1 ms at a time at the control
loops' priority and records every wake-up that came late. Those are the host's own stalls (the scheduler,
other work on the machine), measured in the same run, so a watchdog hold or a slow loop can be told apart
from a host that simply did not run anything.

Every second it asks each service for its stats (``tripilot/<id>/stats/<service>``) and counts the camera
samples on the wire; at the end it prints, per minute:

* watchdog holds, and how many of them a probe stall >= ``--stall-ms`` within 2 s explains;
* every loop's achieved rate against its nominal rate, and its overruns;
* seconds where a control loop ran below 99 % of its rate although the probe saw no stall that second;
* the robot's command publish-to-apply p99 (its rolling window at the minute's end);
* camera frame sets per second (the least-delivered of the six camera streams);
* dashboard updates per second in the page (robot joint updates, as the browser tests count them);
* CPU per process (from /proc), and the probe's stalls (count, longest).

Targets (issue 14): zero holds unexplained by a probe stall; control loops >= 99 % outside host stalls;
>= 29 frame sets per second. This is a benchmark: it reports, it never fails on a figure.

    python benchmarks/bench_demo_soak.py --minutes 10            # the issue's run
    python benchmarks/bench_demo_soak.py --minutes 2 --json out.json
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))
sys.path.insert(0, str(REPO))
from common import free_port, wait_for  # noqa: E402

from tripilot.shared import keys  # noqa: E402
from tripilot.shared import messages as m  # noqa: E402
from tripilot.shared.errors import TransportError  # noqa: E402
from tripilot.shared.transport import Node, ZenohConfig  # noqa: E402

CHROMIUM = Path("/usr/bin/chromium")
CONTROL_LOOPS = ("robot.control", "station.haptics", "station.command")
SERVICES = ("robot", "station", "ui")

# The idle probe: sleeps 1 ms at a time at the control loops' nice value; every wake-up later than
# 1 ms + STALL_FLOOR is a host stall. Prints one JSON line: [[t_mono_s, late_ms], ...].
_PROBE = r"""
import json, os, signal, sys, threading, time
seconds, floor_ms = float(sys.argv[1]), float(sys.argv[2])
try:
    os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), -10)
except OSError:
    pass
stalls, end, prev = [], [time.monotonic() + seconds], time.monotonic()
signal.signal(signal.SIGTERM, lambda *_: end.__setitem__(0, 0.0))
while prev < end[0]:
    time.sleep(0.001)
    now = time.monotonic()
    late = (now - prev - 0.001) * 1e3
    if late > floor_ms:
        stalls.append((prev, late))
    prev = now
print(json.dumps(stalls))
"""


def cpu_seconds(pid: int) -> float:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return float("nan")
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def descendants(pid: int) -> dict[int, str]:
    """pid -> a short name for every process below ``pid`` (the demo's services and the render child)."""
    out: dict[int, str] = {}
    todo = [pid]
    while todo:
        p = todo.pop()
        try:
            kids = Path(f"/proc/{p}/task/{p}/children").read_text().split()
        except OSError:
            continue
        for k in map(int, kids):
            try:
                argv = Path(f"/proc/{k}/cmdline").read_bytes().split(b"\0")
            except OSError:
                continue
            words = [a.decode(errors="replace") for a in argv if a]
            name = next((w for w in words if w in ("router", "robot", "station", "ui")), None)
            if name is None:
                code = " ".join(words)
                name = "render" if "spawn_main" in code else "tracker" if "resource_tracker" in code else "other"
            out[k] = name
            todo.append(k)
    return out


class CameraCounter:
    """Counts camera samples per stream on the wire (no decoding: the count is all we need)."""

    def __init__(self, node: Node, robot_id: str) -> None:
        self.lock = threading.Lock()
        self.times: dict[str, list[float]] = {}
        key = keys.CAMERA.key(robot_id, camera="*", stream="*")
        self._sub = node.session.declare_subscriber(key, self._on)

    def _on(self, sample: Any) -> None:
        t = time.monotonic()
        k = str(sample.key_expr).split("/camera/", 1)[-1]
        with self.lock:
            self.times.setdefault(k, []).append(t)

    def frame_sets(self, t0: float, t1: float) -> tuple[float, dict[str, float]]:
        with self.lock:
            per = {k: sum(1 for t in v if t0 <= t < t1) / (t1 - t0) for k, v in self.times.items()}
        return (min(per.values()) if len(per) >= 6 else 0.0), per


def poll_stats(node: Node, robot_id: str) -> dict[str, m.ServiceStats]:
    out: dict[str, m.ServiceStats] = {}
    for name in SERVICES:
        try:
            out[name] = node.request(keys.STATS.key(robot_id, service=name), None, m.ServiceStats, timeout_s=2.0)
        except TransportError:
            continue
    return out


def loops_of(st: dict[str, m.ServiceStats]) -> dict[str, m.LoopStats]:
    return {lp.name: lp for s in st.values() for lp in s.loops}


def counter(st: dict[str, m.ServiceStats], service: str, name: str) -> float:
    s = st.get(service)
    return float(s.counters.get(name, 0.0)) if s else 0.0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=10.0, help="soak length (default 10)")
    ap.add_argument("--camera-hz", type=float, default=30.0, help="camera rate (default: the paper's 30 Hz)")
    ap.add_argument("--no-browser", action="store_true", help="no Chromium page on the dashboard")
    ap.add_argument("--stall-ms", type=float, default=20.0, help="a probe wake-up this late is a host stall")
    ap.add_argument("--json", type=Path, help="also write every per-second sample and the per-minute table here")
    ap.add_argument("--label", default="", help="a name for this run in the output")
    args = ap.parse_args()
    if args.minutes <= 0:
        raise SystemExit("--minutes must be > 0")
    seconds = args.minutes * 60.0
    rid = f"soak{os.getpid()}"
    port, ui_port = free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    log_dir = Path(tempfile.mkdtemp(prefix="tripilot-soak-"))
    warmup_s = 90.0  # starting four services on a busy 2-core host takes a while
    probe = subprocess.Popen(
        [sys.executable, "-c", _PROBE, str(seconds + warmup_s + 30.0), str(args.stall_ms / 4)],
        stdout=subprocess.PIPE,
        text=True,
    )
    demo_cmd = [
        sys.executable,
        "-m",
        "tripilot.services.cli",
        "demo",
        "--camera-hz",
        f"{args.camera_hz:g}",
        "--router-port",
        str(port),
        "--ui-port",
        str(ui_port),
        "--robot-id",
        rid,
        "--duration",
        f"{seconds + warmup_s:.0f}",
        "--log-dir",
        str(log_dir),
    ]
    env = dict(os.environ, PYTHONUNBUFFERED="1", MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    demo = subprocess.Popen(
        demo_cmd,
        stdout=open(log_dir / "demo.log", "wb"),  # noqa: SIM115 - the child owns it
        stderr=subprocess.STDOUT,
        env=env,
        start_new_session=True,
    )
    print(f"soak {args.label or ''}: demo pid {demo.pid}, logs in {log_dir}", flush=True)
    node: Node | None = None
    samples: list[tuple[float, dict[str, m.ServiceStats], dict[int, float]]] = []
    names: dict[int, str] = {}
    browser_ctx: Any = None
    wire: Any = None
    try:
        node = Node("bench-soak", rid, ZenohConfig(connect=(endpoint,), connect_timeout_s=60.0))
        cams = CameraCounter(node, rid)
        wait_for(lambda: len(poll_stats(node, rid)) == 3, warmup_s, "robot, station and ui stats")
        page = None
        if not args.no_browser:
            if not CHROMIUM.exists():
                raise SystemExit(f"benchmark: needs {CHROMIUM} (apt-get install chromium), or --no-browser")
            from playwright.sync_api import sync_playwright

            from tests.test_ui_browser import CHROMIUM_ARGS, WireLog

            browser_ctx = sync_playwright().start()
            browser = browser_ctx.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            wire = WireLog()
            wire.attach(page)
            page.goto(f"http://127.0.0.1:{ui_port}/")
            page.get_by_role("button", name="E-STOP").wait_for(timeout=120_000)
        t_start = time.monotonic()
        t_end = t_start + seconds
        next_poll = t_start
        while time.monotonic() < t_end:
            if demo.poll() is not None:
                raise SystemExit(f"benchmark: the demo exited early (code {demo.returncode}); logs in {log_dir}")
            now = time.monotonic()
            if now >= next_poll:
                names.update(descendants(demo.pid))
                samples.append((now, poll_stats(node, rid), {p: cpu_seconds(p) for p in names}))
                next_poll += 1.0
                if len(samples) % 60 == 0:
                    print(f"  {len(samples) // 60} min", flush=True)
            if page is not None:
                page.wait_for_timeout(100)  # the page's websocket events are delivered while Playwright waits
            else:
                time.sleep(0.1)
        t_stop = time.monotonic()
    finally:
        if browser_ctx is not None:
            browser_ctx.stop()
        if node is not None:
            node.close()
        if demo.poll() is None:
            demo.send_signal(signal.SIGINT)
            try:
                demo.wait(60)
            except subprocess.TimeoutExpired:
                os.killpg(demo.pid, signal.SIGKILL)
        if probe.poll() is None:
            probe.send_signal(signal.SIGTERM)
    stalls_out, _ = probe.communicate(timeout=seconds + 200)
    stalls = [(t, ms) for t, ms in json.loads(stalls_out.strip() or "[]") if ms >= args.stall_ms]
    report(args, samples, stalls, cams, wire, names, t_start, t_stop)
    return 0


def report(
    args: argparse.Namespace,
    samples: list[tuple[float, dict[str, m.ServiceStats], dict[int, float]]],
    stalls: list[tuple[float, float]],
    cams: CameraCounter,
    wire: Any,
    names: dict[int, str],
    t_start: float,
    t_stop: float,
) -> None:
    stall_t = np.array([t for t, _ in stalls]) if stalls else np.zeros(0)

    def stalled(t0: float, t1: float) -> bool:
        return bool(np.any((stall_t >= t0) & (stall_t < t1)))

    # Per second: loop ticks and watchdog increments between consecutive stats samples.
    holds: list[tuple[float, bool]] = []  # (time, explained by a probe stall)
    slow_seconds: dict[str, int] = {n: 0 for n in CONTROL_LOOPS}
    slow_seconds_stalled: dict[str, int] = {n: 0 for n in CONTROL_LOOPS}
    with_robot = [(t, st) for t, st, _ in samples if "robot" in st]  # a stats query may time out
    for (ta, sa), (tb, sb) in itertools.pairwise(with_robot):
        dw = counter(sb, "robot", "watchdog_events") - counter(sa, "robot", "watchdog_events")
        for _ in range(max(0, round(dw))):
            holds.append((tb, stalled(ta - 2.0, tb + 1.0)))
    for (ta, sa, _), (tb, sb, _) in itertools.pairwise(samples):
        la, lb = loops_of(sa), loops_of(sb)
        for name in CONTROL_LOOPS:
            if name in la and name in lb:
                hz = (lb[name].ticks - la[name].ticks) / (tb - ta)
                if hz < 0.99 * lb[name].rate_hz:
                    if stalled(ta, tb):
                        slow_seconds_stalled[name] += 1
                    else:
                        slow_seconds[name] += 1
    minutes = []
    n_min = max(1, round((t_stop - t_start) / 60.0))
    for i in range(n_min):
        t0, t1 = t_start + 60.0 * i, min(t_stop, t_start + 60.0 * (i + 1))
        win = [s for s in samples if t0 <= s[0] <= t1 + 0.5]
        if len(win) < 2:
            continue
        (ta, sa, ca), (tb, sb, cb) = win[0], win[-1]
        loops = {}
        for n in {lp for s in win for lp in loops_of(s[1])}:
            have = [(t, loops_of(st)[n]) for t, st, _ in win if n in loops_of(st)]  # a stats query may time out
            if len(have) >= 2 and have[-1][0] > have[0][0]:
                (t0_, a), (t1_, b) = have[0], have[-1]
                loops[n] = {
                    "hz": (b.ticks - a.ticks) / (t1_ - t0_),
                    "nominal_hz": b.rate_hz,
                    "overruns": b.overruns - a.overruns,
                }
        robot_st = next((st["robot"] for _, st, _ in reversed(win) if "robot" in st), None)
        lat = robot_st.latencies_ms.get("command_apply_ms") if robot_st else None
        wd = [
            (t, counter(st, "robot", "watchdog_events"), counter(st, "robot", "own_stalls"))
            for t, st, _ in win
            if "robot" in st
        ]
        sets, _per = cams.frame_sets(ta, tb)
        dash = float("nan")
        if wire is not None:
            t = wire.times("SceneNodeUpdateMessage", "/base/robot/box", "batched_positions", since=ta)
            dash = float(np.count_nonzero(t < tb)) / (tb - ta)
        cpu = {}
        for pid, name in names.items():
            if pid in ca and pid in cb:
                cpu[f"{name}:{pid}"] = 100.0 * (cb[pid] - ca[pid]) / (tb - ta)
        st = [ms for t, ms in stalls if ta <= t < tb]
        minutes.append(
            {
                "minute": i + 1,
                "holds": sum(1 for t, _ in holds if ta < t <= tb),
                "holds_unexplained": sum(1 for t, ok in holds if ta < t <= tb and not ok),
                "own_stalls": wd[-1][2] - wd[0][2] if wd else float("nan"),
                "loops": loops,
                "command_p99_ms": lat[1] if lat else float("nan"),
                "command_p50_ms": lat[0] if lat else float("nan"),
                "frame_sets_per_s": sets,
                "dashboard_updates_per_s": dash,
                "cpu_percent": cpu,
                "probe_stalls": len(st),
                "probe_longest_ms": max(st) if st else 0.0,
            }
        )
    print()
    print(
        f"Demo soak {args.label}: {len(minutes)} min, cameras {args.camera_hz:g} Hz, "
        f"{'no browser' if args.no_browser else 'one Chromium page'}, {os.cpu_count()} cores, "
        f"load average at the end {os.getloadavg()[0]:.1f}"
    )
    hdr = (
        f"  {'min':>3} {'holds':>5} {'unexpl':>6} {'probe stalls':>12} {'longest':>8} {'ctl Hz':>7} "
        f"{'hapt Hz':>7} {'cmd Hz':>7} {'overruns':>8} {'cmd p99':>8} {'sets/s':>6} {'dash/s':>6}"
    )
    print(hdr)
    for r in minutes:
        lp = r["loops"]

        def hz(n: str, lp: dict[str, Any] = lp) -> str:
            return f"{lp[n]['hz']:7.1f}" if n in lp else "      -"

        ovr = sum(int(lp[n]["overruns"]) for n in CONTROL_LOOPS if n in lp)
        print(
            f"  {r['minute']:>3} {r['holds']:>5} {r['holds_unexplained']:>6} {r['probe_stalls']:>12} "
            f"{r['probe_longest_ms']:>6.0f}ms {hz('robot.control')} {hz('station.haptics')} {hz('station.command')} "
            f"{ovr:>8} {r['command_p99_ms']:>6.2f}ms {r['frame_sets_per_s']:>6.1f} {r['dashboard_updates_per_s']:>6.1f}"
        )
    if minutes:
        total_holds = sum(r["holds"] for r in minutes)
        unexplained = sum(r["holds_unexplained"] for r in minutes)
        n_stalls = len(stalls)
        print(
            f"  watchdog holds: {total_holds} ({unexplained} not explained by a probe stall)"
            f"; probe stalls >= {args.stall_ms:g} ms: {n_stalls}"
            f" (holds per probe stall: {total_holds / n_stalls if n_stalls else float('nan'):.2f})"
        )
        for n in CONTROL_LOOPS:
            print(
                f"  {n}: seconds below 99 % of its rate: {slow_seconds[n]} with no probe stall, "
                f"{slow_seconds_stalled[n]} during one"
            )
        sets = [r["frame_sets_per_s"] for r in minutes]
        print(
            f"  camera frame sets per second: median {np.median(sets):.1f}, worst minute {min(sets):.1f} (goal >= 29)"
        )
        cpu_tot: dict[str, list[float]] = {}
        for r in minutes:
            for k, v in r["cpu_percent"].items():
                cpu_tot.setdefault(k.split(":")[0], []).append(v)
        print(
            "  CPU, median minute (% of one core): "
            + ", ".join(f"{k} {np.median(v):.0f}" for k, v in sorted(cpu_tot.items()))
        )
    if args.json:
        args.json.write_text(
            json.dumps(
                {
                    "label": args.label,
                    "minutes": minutes,
                    "stalls": stalls,
                    "slow_seconds": slow_seconds,
                    "slow_seconds_stalled": slow_seconds_stalled,
                },
                indent=1,
            )
        )
        print(f"  wrote {args.json}")


if __name__ == "__main__":
    raise SystemExit(main())
