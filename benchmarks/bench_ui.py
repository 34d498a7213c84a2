"""The dashboard under load: update rates in real browsers, the control path beside it, the ui's CPU.

Processes (all on loopback, started here): `tripilot router`; a source of every
stream the dashboard shows; `tripilot ui`; headless Chromium pages (Debian's
/usr/bin/chromium driven by Playwright); and a probe process that plays the
station's command path: 100 Hz raw pings on the robot's ping key (real-time
priority, express, through the router, as commands go), timed one way on this
host's monotonic clock by the robot's echo.

Sources (``--source``):

* ``harness`` (default): the synthetic robot and station of tests/test_ui_service.py
  at the real rates (state 100 Hz, cues 50 Hz, lidar 10 Hz, three 320x240
  colour+depth cameras at 30 Hz).
* ``sim``: the real services, `tripilot robot` (MuJoCo, room scene, cameras) and
  `tripilot station` (simulated devices, scripted operator); the probe pings the
  real robot, and the robot's own ``command_apply_ms`` is reported too.

Scenarios, each ``--seconds`` long: no ui; ui with no browser; ui with
``--browsers`` pages; ui with no browser again (the noise floor of the p99
comparison). Goals: robot pose updates >= 30 Hz in every page with two pages
open; lidar and cue updates >= 10 Hz; command-path p99 with the pages open
within 5 % of the ui with none. ``--pin browsers`` puts the browsers on
CPU 1 and everything else on CPU 0 (browsers on other machines, the ui beside
the control path); ``--pin control`` puts router, source and probe on CPU 0
and the ui with its browsers on CPU 1 (the ui on a host of its own: what is
left is its load on the router). Unpinned, two software-WebGL browsers share
this host's two cores with the control path.

Also measured in-process: the camera overlay per 320x240 frame against a
same-run baseline (decode and re-encode without the overlay).

    python benchmarks/bench_ui.py [--seconds 15] [--repeats 3] [--browsers 2] [--source harness|sim]
                                  [--pin none|browsers|control]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import struct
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
from common import Service, free_port, pct, verdict, wait_for  # noqa: E402

CHROMIUM = "/usr/bin/chromium"


# --------------------------------------------------------------------------- roles run as child processes


def role_harness(endpoint: str, robot_id: str) -> int:
    """The synthetic robot and station, until stdin closes."""
    from tests.test_ui_service import Harness
    from tripilot.shared.transport import ZenohConfig

    h = Harness(
        ZenohConfig(connect=(endpoint,), connect_timeout_s=30.0), robot_id, camera_size=(320, 240), camera_hz=30.0
    ).start()
    print("harness up", flush=True)
    sys.stdin.read()
    h.close()
    return 0


def role_probe(endpoint: str, robot_id: str, seconds: float, rate_hz: float) -> int:
    """Ping the robot at ``rate_hz`` for ``seconds``; print the one-way times (ms) and source rates as JSON."""
    import zenoh

    from tripilot.shared import keys
    from tripilot.shared.transport import Node, ZenohConfig

    node = Node("bench-probe", robot_id, ZenohConfig(connect=(endpoint,), connect_timeout_s=30.0))
    out: list[float] = []
    lock = threading.Lock()

    pad = b"\0" * 576  # about a WholeBodyCommand

    def on_echo(sample: Any) -> None:
        raw = sample.payload.to_bytes()
        if len(raw) != 8 + 16 + len(pad):
            return  # not ours: the ui pings the robot too (its status panel's latency estimate)
        t_recv, t_send, _ = struct.unpack("<qqq", raw[:24])
        with lock:
            out.append((t_recv - t_send) * 1e-6)

    sub = node.session.declare_subscriber(keys.PING_ECHO.key(robot_id, service="robot"), on_echo)
    counts = {"lidar": 0, "state": 0}

    def counter(name: str) -> Any:
        def cb(_sample: Any) -> None:
            counts[name] += 1

        return cb

    subs = [
        node.session.declare_subscriber(keys.LIDAR_SCAN.key(robot_id), counter("lidar")),
        node.session.declare_subscriber(keys.ROBOT_STATE.key(robot_id), counter("state")),
    ]
    pub = node.session.declare_publisher(
        keys.PING.key(robot_id, service="robot"),
        priority=zenoh.Priority.REAL_TIME,
        express=True,
        congestion_control=zenoh.CongestionControl.DROP,
    )
    period = 1.0 / rate_hz
    for _ in range(20):  # warm the route
        pub.put(struct.pack("<qq", time.monotonic_ns(), -1) + pad)
        time.sleep(period)
    with lock:
        out.clear()
    c0 = dict(counts)
    t_start = t_next = time.monotonic()
    for i in range(int(seconds * rate_hz)):
        pub.put(struct.pack("<qq", time.monotonic_ns(), i) + pad)
        t_next += period
        delay = t_next - time.monotonic()
        if delay > 0:
            time.sleep(delay)
    span = time.monotonic() - t_start
    rates = {k: (counts[k] - c0[k]) / span for k in counts}
    time.sleep(0.3)
    for s in [sub, *subs]:
        s.undeclare()
    node.close()
    with lock:
        print(json.dumps({"oneway_ms": out, "source_hz": rates}), flush=True)
    return 0


# --------------------------------------------------------------------------- orchestration


def taskset(cpus: str | None) -> list[str]:
    return ["taskset", "-c", cpus] if cpus and shutil.which("taskset") else []


class Child:
    """A python child running one of this script's roles."""

    def __init__(self, args: list[str], cpus: str | None) -> None:
        self.proc = subprocess.Popen(
            [*taskset(cpus), sys.executable, str(Path(__file__).resolve()), *args],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
            env=dict(os.environ, PYTHONUNBUFFERED="1"),
            start_new_session=True,
        )

    def stop(self) -> None:
        if self.proc.poll() is None:
            assert self.proc.stdin is not None
            self.proc.stdin.close()
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()


def service(name: str, args: list[str], cpus: str | None) -> Service:
    svc = Service(name, args)
    if cpus and shutil.which("taskset"):
        subprocess.run(["taskset", "-a", "-p", "-c", cpus, str(svc.proc.pid)], capture_output=True, check=False)
    return svc


def cpu_seconds(pid: int) -> float:
    """User + system CPU of a process and its threads so far."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


SOURCE_HZ: dict[str, dict[str, float]] = {}


def probe(endpoint: str, robot_id: str, seconds: float, cpus: str | None, label: str = "") -> np.ndarray:
    p = subprocess.run(
        [
            *taskset(cpus),
            sys.executable,
            str(Path(__file__).resolve()),
            "--role",
            "probe",
            "--endpoint",
            endpoint,
            "--robot-id",
            robot_id,
            "--seconds",
            str(seconds),
        ],
        capture_output=True,
        text=True,
        timeout=seconds + 60,
        check=False,
    )
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("{")]
    if p.returncode != 0 or not lines:
        raise SystemExit(f"benchmark: probe failed: {p.stderr[-2000:]}")
    got = json.loads(lines[-1])
    SOURCE_HZ[label] = got["source_hz"]
    return np.asarray(got["oneway_ms"], dtype=np.float64)


def chromium_wrapper(cpus: str | None) -> str:
    """Chromium, pinned to ``cpus`` (a wrapper script, so every Chromium process inherits the mask)."""
    if not cpus or not shutil.which("taskset"):
        return CHROMIUM
    path = Path(tempfile.mkdtemp(prefix="tripilot-chromium-")) / "chromium"
    path.write_text(f'#!/bin/sh\nexec taskset -c {cpus} {CHROMIUM} "$@"\n')
    path.chmod(0o755)
    return str(path)


def browser_rates(wires: list[Any], t0: float, t1: float) -> list[dict[str, float]]:
    """Per page: updates per second of robot joints, base pose, lidar, and cues (arrows, hands)."""
    span = t1 - t0
    out = []
    for w in wires:

        def rate(kind: str, name: str, prop: str | None = None, w: Any = w) -> float:
            t = w.times(kind, name, prop, since=t0)
            return float(np.count_nonzero(t <= t1)) / span

        out.append(
            {
                "robot joints": rate("SceneNodeUpdateMessage", "/base/robot/box", "batched_positions"),
                "base pose": rate("SetPositionMessage", "/base"),
                "lidar": rate("SceneNodeUpdateMessage", "/base/lidar", "points"),
                "clearance": rate("SceneNodeUpdateMessage", "/base/clearance", "points"),
                "pedal cue arrow": rate("SceneNodeUpdateMessage", "/base/arrow/resistance", "points"),
                "hands": rate("SetPositionMessage", "/base/hand_left"),
                "MB/s": w.bytes / span / 1e6,
            }
        )
    return out


def overlay_timing(n: int) -> tuple[np.ndarray, np.ndarray]:
    """ms per 320x240 frame: decode + overlay + JPEG re-encode, against decode + re-encode alone."""
    from viser._image_encoding import cv2_imencode_with_fallback

    from tripilot.services.ui import overlay as ov
    from tripilot.services.ui.dashboard import reach_arms
    from tripilot.shared import description as desc
    from tripilot.shared import messages as m
    from tripilot.shared.feedback.field import ManipulabilityField

    field = ManipulabilityField.load()
    arms = list(reach_arms(field, 0.025))  # the dashboard's m̂ cache and reach mask
    T = desc.T_base_camera("head")
    fx, fy, cx, cy = desc.intrinsics_from_fovy(42.0, 320, 240)
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (240, 320, 3), dtype=np.uint8)
    depth = np.full((240, 320), 900, np.uint16)
    hdr = m.Header(schema=1, source="b", seq=1, t_mono_ns=0, t_wall_ns=0)
    kw: dict[str, Any] = dict(width=320, height=240, fx_px=fx, fy_px=fy, cx_px=cx, cy_px=cy, T_base_camera=m.f64(T))
    cf = m.CameraFrame(header=hdr, camera="head", stream="color", encoding="jpeg", data=ov.encode_color(rgb), **kw)
    df = m.CameraFrame(
        header=hdr, camera="head", stream="depth", encoding="zlib-u16-mm", data=ov.encode_depth_mm(depth), **kw
    )
    intr = ov.Intrinsics.of(cf)
    base, full = [], []
    for i in range(n):
        t0 = time.perf_counter()
        img = ov.decode_color(cf)
        cv2_imencode_with_fallback("jpeg", img, 70, "rgb")
        t1 = time.perf_counter()
        img = ov.decode_color(cf)
        d = ov.decode_depth_mm(df).astype(np.float32) * np.float32(1e-3)
        res = ov.reach_overlay(img, intr, T, d, intr, T, arms, alpha=0.45, stride=4)
        cv2_imencode_with_fallback("jpeg", res.image, 70, "rgb")
        t2 = time.perf_counter()
        if i >= 5:
            base.append((t1 - t0) * 1e3)
            full.append((t2 - t1) * 1e3)
    return np.asarray(base), np.asarray(full)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--role", choices=("harness", "probe"), help=argparse.SUPPRESS)
    ap.add_argument("--endpoint", help=argparse.SUPPRESS)
    ap.add_argument("--robot-id", default="bench", help=argparse.SUPPRESS)
    ap.add_argument("--seconds", type=float, default=15.0, help="length of each measurement window")
    ap.add_argument("--repeats", type=int, default=3, help="alternations of no-browser / browsers windows")
    ap.add_argument("--browsers", type=int, default=2)
    ap.add_argument("--source", choices=("harness", "sim"), default="harness")
    ap.add_argument(
        "--pin",
        choices=("none", "browsers", "control"),
        default="none",
        help="browsers: browsers on CPU 1, the rest on CPU 0 (ui on the robot host, browsers elsewhere); "
        "control: router, source and probe on CPU 0, ui and browsers on CPU 1 (ui on a host of its own)",
    )
    args = ap.parse_args()
    if args.role == "harness":
        return role_harness(args.endpoint, args.robot_id)
    if args.role == "probe":
        return role_probe(args.endpoint, args.robot_id, args.seconds, 100.0)
    if not Path(CHROMIUM).exists():
        raise SystemExit(f"benchmark: needs {CHROMIUM} (apt-get install chromium)")
    from playwright.sync_api import sync_playwright

    from tests.test_ui_browser import CHROMIUM_ARGS, WireLog

    pins: dict[str, tuple[str | None, str | None, str | None]] = {
        "none": (None, None, None),
        "browsers": ("0", "0", "1"),
        "control": ("0", "1", "1"),
    }
    ctl_cpus, ui_cpus, browser_cpus = pins[args.pin]
    rid = args.robot_id
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    http_port = free_port()
    started: list[Any] = []
    windows: dict[str, list[np.ndarray]] = {"no ui": [], "ui, no browser": [], "ui, browsers": []}
    cpu: dict[str, list[float]] = {"ui, no browser": [], "ui, browsers": []}
    rates: list[dict[str, float]] = []
    src_hz: list[dict[str, float]] = []
    robot_apply: dict[str, tuple[float, ...]] = {}

    ui_side: list[dict[str, float]] = []

    def ui_counters() -> dict[str, float]:
        """The ui's own counts of what it pushed (scene updates, scans received), from its stats."""
        from tripilot.shared import keys
        from tripilot.shared import messages as m
        from tripilot.shared.transport import Node, ZenohConfig

        node = Node("bench-ui-stats", rid, ZenohConfig(connect=(endpoint,), connect_timeout_s=10.0))
        try:
            return dict(node.request(keys.STATS.key(rid, service="ui"), None, m.ServiceStats).counters)
        finally:
            node.close()

    def robot_stats(label: str) -> None:
        if args.source != "sim":
            return
        from tripilot.shared import keys
        from tripilot.shared import messages as m
        from tripilot.shared.transport import Node, ZenohConfig

        node = Node("bench-stats", rid, ZenohConfig(connect=(endpoint,), connect_timeout_s=10.0))
        try:
            st = node.request(keys.STATS.key(rid, service="robot"), None, m.ServiceStats)
            robot_apply[label] = st.latencies_ms.get("command_apply_ms", (0.0, 0.0, 0.0, 0))
        finally:
            node.close()

    try:
        started.append(service("router", ["router", "--listen", endpoint, "--robot-id", rid], ctl_cpus))
        if args.source == "harness":
            h = Child(["--role", "harness", "--endpoint", endpoint, "--robot-id", rid], ctl_cpus)
            started.append(h)
            assert h.proc.stdout is not None
            if "harness up" not in h.proc.stdout.readline():
                raise SystemExit("benchmark: harness did not start")
        else:
            robot_args = ["robot", "--connect", endpoint, "--robot-id", rid, "--scene", "room"]
            started.append(service("robot", robot_args, ctl_cpus))
            started.append(service("station", ["station", "--connect", endpoint, "--robot-id", rid], ctl_cpus))
            time.sleep(8.0)
        print(f"source {args.source}, {args.repeats} x {args.seconds:.0f} s windows, pinned: {args.pin}", flush=True)
        windows["no ui"].append(probe(endpoint, rid, args.seconds, ctl_cpus, "no ui"))
        robot_stats("no ui")
        ui_args = ["ui", "--connect", endpoint, "--robot-id", rid, "--set", f"ui.port={http_port}"]
        ui = service("ui", ui_args, ui_cpus)
        started.append(ui)

        def served() -> bool:
            import urllib.request

            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{http_port}/", timeout=1) as r:
                    return r.status == 200
            except OSError:
                return False

        wait_for(served, 60, "the dashboard")
        time.sleep(3.0)
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=chromium_wrapper(browser_cpus), args=CHROMIUM_ARGS)
            for rep in range(args.repeats):
                c0, t0 = cpu_seconds(ui.proc.pid), time.monotonic()
                windows["ui, no browser"].append(probe(endpoint, rid, args.seconds, ctl_cpus, "ui, no browser"))
                cpu["ui, no browser"].append((cpu_seconds(ui.proc.pid) - c0) / (time.monotonic() - t0))
                robot_stats("ui, no browser")
                wires = [WireLog() for _ in range(args.browsers)]
                pages = []
                for w in wires:
                    page = browser.new_page(viewport={"width": 1280, "height": 800})
                    w.attach(page)
                    page.goto(f"http://127.0.0.1:{http_port}/")
                    page.get_by_role("button", name="E-STOP").wait_for(timeout=60_000)
                    pages.append(page)
                pages[0].wait_for_timeout(3000)
                got: list[np.ndarray] = []
                ui_c0 = ui_counters()
                c0, t0 = cpu_seconds(ui.proc.pid), time.monotonic()
                prober = threading.Thread(
                    target=lambda out=got: out.append(probe(endpoint, rid, args.seconds, ctl_cpus, "ui, browsers"))
                )
                prober.start()
                while prober.is_alive():  # the pages' websocket events are delivered while Playwright waits
                    pages[0].wait_for_timeout(200)
                t1 = time.monotonic()
                ui_c1 = ui_counters()
                ui_side.append({k: (ui_c1.get(k, 0.0) - ui_c0.get(k, 0.0)) / (t1 - t0) for k in ui_c1})
                windows["ui, browsers"].append(got[0])
                cpu["ui, browsers"].append((cpu_seconds(ui.proc.pid) - c0) / (t1 - t0))
                rates += browser_rates(wires, t0 + 1.5, t1 - 0.5)
                src_hz.append(SOURCE_HZ["ui, browsers"])
                robot_stats("ui, browsers")
                for page in pages:
                    page.close()
                print(f"  window pair {rep + 1}/{args.repeats} done", flush=True)
                time.sleep(2.0)
            browser.close()
    finally:
        for s in reversed(started):
            s.stop()

    print()
    print("Command path one way, probe -> router -> robot (100 Hz, ~600 B, real-time express)")
    pooled = {k: np.concatenate(v) for k, v in windows.items()}
    for label, v in pooled.items():
        p50, p99 = pct(v, 50, 99)
        per = ", ".join(f"{pct(w, 99)[0]:.2f}" for w in windows[label])
        extra = f"   ui CPU {100 * float(np.mean(cpu[label])):5.1f} % of a core" if label in cpu else ""
        print(f"  {label:<16s} pooled p50 {p50:7.3f} ms  p99 {p99:7.3f} ms  (n={v.size}; window p99s {per}){extra}")
        if label in robot_apply:
            a = robot_apply[label]
            print(f"  {'':<16s} robot command_apply_ms (its rolling window): p50 {a[0]:.3f}  p99 {a[1]:.3f}")
    p99_0 = pct(pooled["ui, no browser"], 99)[0]
    p99_b = pct(pooled["ui, browsers"], 99)[0]
    ratio = p99_b / p99_0
    spread = [pct(w, 99)[0] for w in windows["ui, no browser"]]
    noise = (max(spread) - min(spread)) / float(np.median(spread)) if len(spread) > 1 else float("nan")
    print(
        f"  p99 ratio {args.browsers} browsers / none = {ratio:.3f}  (goal <= 1.05)  {verdict(ratio <= 1.05)}"
        f"   spread of p99 over the no-browser windows {100 * noise:.0f} % (the noise floor)"
    )
    print(f"  ui vs no ui: p99 ratio {p99_0 / pct(pooled['no ui'], 99)[0]:.3f}")
    print()
    print(f"Updates received per page ({args.browsers} pages open), per second, every window")
    for i, r in enumerate(rates):
        print(f"  page {i}: " + ", ".join(f"{k} {v:.1f}" for k, v in r.items()))
    if rates:
        joints = min(r["robot joints"] for r in rates)
        base = min(r["base pose"] for r in rates)
        lidar = min(r["lidar"] for r in rates)
        cue = min(r["pedal cue arrow"] for r in rates)
        print(
            f"  robot pose (joints, base) min over pages and windows {joints:.1f}, {base:.1f} Hz (goal >= 30)  "
            f"{verdict(min(joints, base) >= 30.0)}"
        )
        for i, u in enumerate(ui_side):
            print(
                f"  ui side, window {i}: pushed robot joints {u.get('scene_robot_updates', 0):.1f}/s, lidar "
                f"{u.get('scene_lidar_updates', 0):.1f}/s of {u.get('lidar_scans_received', 0):.1f} scans/s received"
            )
        src_lidar = min(x.get("lidar", float("nan")) for x in src_hz)
        print(
            f"  source (min over windows): robot state {min(x.get('state', 0.0) for x in src_hz):.1f} Hz, lidar "
            f"{src_lidar:.1f} Hz"
        )
        shown = lidar / src_lidar if src_lidar > 0 else float("nan")
        ok = min(lidar, cue) >= 10.0 or (shown >= 0.98 and cue >= 10.0)
        print(
            f"  lidar {lidar:.1f} Hz ({100 * shown:.0f} % of the scans that came), pedal cue {cue:.1f} Hz "
            f"(goal >= 10)  {verdict(ok)}"
        )
    print()
    base_ms, full_ms = overlay_timing(60)
    b50, b99 = pct(base_ms, 50, 99)
    f50, f99 = pct(full_ms, 50, 99)
    print("Camera panel per 320x240 frame (in-process, stride 4, both arms)")
    print(f"  decode + JPEG re-encode (baseline)  p50 {b50:6.2f} ms  p99 {b99:6.2f} ms")
    print(
        f"  + depth, back-projection, m̂, blend   p50 {f50:6.2f} ms  p99 {f99:6.2f} ms  (ratio p50 {f50 / b50:.2f}); "
        f"three cameras at 10 Hz need {3 * 10 * f50 / 10:.0f} % of a core"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
