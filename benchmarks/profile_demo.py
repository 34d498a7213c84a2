"""Where the demo's time goes: py-spy on every process of a running demo, and the loops' own stats.

Starts `tripilot demo` (cameras at ``--camera-hz``, by default with one headless Chromium page on the
dashboard) or attaches to one already running (``--demo-pid``), then, for every service process and the
render child at once, records ``--seconds`` of samples twice over with py-spy (``pip install py-spy``):

* all samples (``py-spy record``): where each process spends its CPU and its waits;
* ``--gil`` samples: only stacks that hold the GIL, i.e. what a late control tick was waiting behind.

It prints, per process, the functions that take the largest share of samples (self time, and time inside
each of our own functions), writes the raw collapsed stacks (flamegraph input) to ``--out``, one
``py-spy dump`` of every thread, and the loops' overruns from the services' stats. Rerun it after every
change that is meant to make the demo smoother.

    python benchmarks/profile_demo.py --seconds 30 --out artifacts/profile
    python benchmarks/profile_demo.py --demo-pid 12345 --robot-id demo --router-port 7447
"""

from __future__ import annotations

import argparse
import collections
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))
sys.path.insert(0, str(REPO))
from bench_demo_soak import descendants, poll_stats  # noqa: E402
from common import free_port, wait_for  # noqa: E402

from tripilot.shared.transport import Node, ZenohConfig  # noqa: E402


def summarise(path: Path, top: int) -> list[str]:
    """Top self-time frames and top inclusive frames of our own code, from py-spy's raw collapsed stacks."""
    self_n: collections.Counter[str] = collections.Counter()
    ours: collections.Counter[str] = collections.Counter()
    total = 0
    for line in path.read_text(errors="replace").splitlines():
        stack, _, count = line.rpartition(" ")
        if not count.isdigit():
            continue
        n = int(count)
        total += n
        frames = stack.split(";")
        self_n[_short(frames[-1])] += n
        for f in {_short(f) for f in frames if any(k in f for k in ("tripilot", "services/", "shared/"))}:
            ours[f] += n
    if total == 0:
        return ["    (no samples)"]
    out = [f"    {total} samples; self time:"]
    out += [f"      {100 * n / total:5.1f} %  {f}" for f, n in self_n.most_common(top)]
    out.append("    inside our functions (inclusive):")
    out += [f"      {100 * n / total:5.1f} %  {f}" for f, n in ours.most_common(top)]
    return out


def _short(frame: str) -> str:
    # py-spy frames look like "function (path/to/file.py:123)"
    name, _, where = frame.partition(" (")
    where = where.rstrip(")")
    file, _, lineno = where.rpartition(":")
    return f"{name} ({'/'.join(Path(file).parts[-2:])}:{lineno})" if file else frame


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=30.0, help="sampling time per pass (default 30)")
    ap.add_argument("--rate", type=int, default=200, help="py-spy samples per second (default 200)")
    ap.add_argument("--camera-hz", type=float, default=30.0, help="camera rate of the demo started here")
    ap.add_argument("--no-browser", action="store_true", help="no Chromium page on the dashboard")
    ap.add_argument("--demo-pid", type=int, help="profile this running `tripilot demo` instead of starting one")
    ap.add_argument("--robot-id", default=None, help="its --robot-id (with --demo-pid)")
    ap.add_argument("--router-port", type=int, help="its --router-port (with --demo-pid)")
    ap.add_argument("--top", type=int, default=12, help="rows per table")
    ap.add_argument("--out", type=Path, default=Path(tempfile.mkdtemp(prefix="tripilot-profile-")))
    args = ap.parse_args()
    spy = shutil.which("py-spy")
    if spy is None:
        raise SystemExit("profile_demo: needs py-spy (pip install py-spy)")
    args.out.mkdir(parents=True, exist_ok=True)
    demo = None
    browser_ctx = None
    if args.demo_pid:
        if args.router_port is None or args.robot_id is None:
            raise SystemExit("--demo-pid needs --robot-id and --router-port")
        pid, rid, port = args.demo_pid, args.robot_id, args.router_port
    else:
        rid, port, ui_port = f"prof{os.getpid()}", free_port(), free_port()
        cmd = [sys.executable, "-m", "tripilot.services.cli", "demo", "--camera-hz", f"{args.camera_hz:g}"]
        cmd += ["--router-port", str(port), "--ui-port", str(ui_port), "--robot-id", rid]
        cmd += ["--duration", f"{2 * args.seconds + 300:.0f}", "--log-dir", str(args.out / "logs")]
        env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
        demo = subprocess.Popen(
            cmd, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT, env=env, start_new_session=True
        )
        pid = demo.pid
    node = Node("bench-profile", rid, ZenohConfig(connect=(f"tcp/127.0.0.1:{port}",), connect_timeout_s=60.0))
    try:
        wait_for(lambda: len(poll_stats(node, rid)) == 3, 120, "robot, station and ui stats")
        if demo is not None and not args.no_browser:
            from playwright.sync_api import sync_playwright

            from tests.test_ui_browser import CHROMIUM, CHROMIUM_ARGS

            browser_ctx = sync_playwright().start()
            page = browser_ctx.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS).new_page()
            page.goto(f"http://127.0.0.1:{ui_port}/")
            page.get_by_role("button", name="E-STOP").wait_for(timeout=120_000)
        time.sleep(5.0)
        procs = {p: n for p, n in descendants(pid).items() if n in ("router", "robot", "station", "ui", "render")}
        print(f"profiling {len(procs)} processes: " + ", ".join(f"{n} ({p})" for p, n in procs.items()), flush=True)
        before = poll_stats(node, rid)
        for gil in (False, True):
            tag = "gil" if gil else "all"
            running = []
            for p, n in procs.items():
                out = args.out / f"{n}-{p}-{tag}.txt"
                cmd = [spy, "record", "--pid", str(p), "--duration", f"{args.seconds:.0f}", "--rate", str(args.rate)]
                cmd += ["--format", "raw", "--output", str(out), "--threads", "--nonblocking"]
                running.append(
                    (
                        n,
                        p,
                        out,
                        subprocess.Popen(
                            cmd + (["--gil"] if gil else []), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
                        ),
                    )
                )
            for n, p, out, proc in running:
                _, err = proc.communicate(timeout=args.seconds + 120)
                print(f"\n== {n} (pid {p}), {'samples holding the GIL' if gil else 'all samples'}: {out.name}")
                if proc.returncode != 0 or not out.exists():
                    print(f"    py-spy failed: {err.decode(errors='replace').strip()[-300:]}")
                    continue
                print("\n".join(summarise(out, args.top)))
        for p, n in procs.items():
            dump = subprocess.run([spy, "dump", "--pid", str(p)], capture_output=True, text=True, timeout=60)
            (args.out / f"{n}-{p}-dump.txt").write_text(dump.stdout + dump.stderr)
        after = poll_stats(node, rid)
        print("\n== loops over the profiled span (ticks, overruns; from the services' stats)")
        for svc, st in after.items():
            prev = {lp.name: lp for lp in before[svc].loops} if svc in before else {}
            for lp in st.loops:
                b = prev.get(lp.name)
                dt = st.uptime_s - before[svc].uptime_s if svc in before else st.uptime_s
                ticks = lp.ticks - (b.ticks if b else 0)
                print(
                    f"  {lp.name:<18s} {ticks / dt if dt > 0 else 0:7.1f}/{lp.rate_hz:.0f} Hz, "
                    f"{lp.overruns - (b.overruns if b else 0)} overruns, jitter p99 {lp.jitter_p99_ms:.2f} ms, "
                    f"busy p99 {lp.busy_p99_ms:.2f} ms"
                )
        print(f"\nraw stacks and thread dumps in {args.out}")
    finally:
        if browser_ctx is not None:
            browser_ctx.stop()
        node.close()
        if demo is not None and demo.poll() is None:
            demo.send_signal(signal.SIGINT)
            try:
                demo.wait(60)
            except subprocess.TimeoutExpired:
                os.killpg(demo.pid, signal.SIGKILL)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
