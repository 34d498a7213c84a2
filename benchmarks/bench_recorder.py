"""Recorder benchmarks: throughput with three 640x480 colour + depth cameras, closing an episode, LeRobot export.

    python benchmarks/bench_recorder.py                 # 5 minutes of recording (the issue's figure)
    python benchmarks/bench_recorder.py --seconds 30 --close-episodes 3 --close-seconds 15

The recorder runs as its own process (`tripilot recorder`), as in deployment; synthetic publishers
in this process replay pre-encoded frames (so the figure is the recorder's, not MuJoCo's
renderer's): 3 cameras x (colour JPEG + zlib depth) at 30 Hz, robot state at 200 Hz, commands at
100 Hz, the three cues at 50 Hz, cue status 10 Hz, lidar and clearance 10 Hz.

Figures, each beside a same-run baseline:

* throughput: messages the recorder logged per stream against what was published (dropped =
  published - logged), recorder CPU (from /proc), raw-log write rate;
* closing an episode (stop -> HDF5 saved), median and p99, against copying the episode's raw log
  once (the I/O floor of any close); LeRobot's recorder is reported at 30-40 s per 15 s episode;
* LeRobot v3 export frames per second, against decoding the same JPEG frames alone.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import re
import shutil
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tests.conftest import Proc, free_port, zenoh_cfg  # noqa: E402
from tripilot.services.recorder.record_cli import Client  # noqa: E402
from tripilot.services.recorder.synthetic import Rates, SyntheticRobot, SyntheticStation  # noqa: E402
from tripilot.shared.transport import Node, ZenohConfig, open_session  # noqa: E402


def cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        parts = f.read().rsplit(")", 1)[1].split()
    return (int(parts[11]) + int(parts[12])) / os.sysconf("SC_CLK_TCK")


def children_cpu_s(pid: int) -> float:
    """CPU of pid and its direct children (the CLI may run the service in a child)."""
    total = cpu_s(pid)
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, ValueError, IndexError):
                continue
            if ppid == pid:
                total += cpu_s(int(d.name))
    return total


def pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=300.0, help="length of the throughput episode (default 300)")
    ap.add_argument("--close-episodes", type=int, default=5, help="episodes for the close-time figure (default 5)")
    ap.add_argument("--close-seconds", type=float, default=15.0, help="their length (default 15, LeRobot's figure)")
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--depth", choices=("raw_log", "hdf5", "off"), default="raw_log", help="recording.depth")
    ap.add_argument("--dir", type=Path, help="dataset folder (default: a temporary one, removed afterwards)")
    ap.add_argument(
        "--bulk-queue-batches",
        type=int,
        default=ZenohConfig().bulk_queue_batches,
        help="zenoh.bulk_queue_batches for every session (router, publishers, recorder); Zenoh's own default is 2",
    )
    ap.add_argument(
        "--camera-spread",
        type=float,
        default=Rates().camera_spread,
        help="spread each camera frame set over this fraction of its period, as the robot's rates.camera_spread "
        "(default 0.5; 0 = back to back)",
    )
    args = ap.parse_args()

    # A SIGTERM (a timeout, a kill) runs the cleanup below too: the recorder is its own process group.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    work = args.dir or Path(tempfile.mkdtemp(prefix="bench-recorder-"))
    ds = work / "ds"
    port = free_port()
    queue = args.bulk_queue_batches
    router = open_session(
        ZenohConfig(mode="peer", connect=(), listen=(f"tcp/127.0.0.1:{port}",), bulk_queue_batches=queue),
        mode="router",
    )
    rid = "bench"
    rates = Rates(camera_spread=args.camera_spread)  # the defaults are the rates: state 200 Hz, cameras 30
    net = dataclasses.replace(zenoh_cfg(port), bulk_queue_batches=queue)
    robot_node = Node("robot", rid, net)
    station_node = Node("station", rid, net)
    client_node = Node("bench", rid, net)
    robot = SyntheticRobot(robot_node, rates, width=args.width, height=args.height)
    station = SyntheticStation(station_node, rates)
    rec = Proc(
        "bench-recorder",
        [
            "recorder",
            "--connect",
            f"tcp/127.0.0.1:{port}",
            "--robot-id",
            rid,
            "--dataset",
            str(ds),
            "--set",
            "recording.reset_s=0",
            "--set",
            "recording.keep_raw=true",
            "--set",
            f"zenoh.bulk_queue_batches={queue}",
            "--log-level",
            "INFO",
        ],
    )
    client = Client(client_node, timeout_s=10.0)
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                client.request("status")
                break
            except Exception:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.5)
        robot.start()
        station.start()
        time.sleep(2.0)
        print(
            f"frames: colour JPEG {len(robot.jpeg) / 1e3:.0f} kB, depth zlib {len(robot.depth) / 1e3:.0f} kB "
            f"({args.width}x{args.height}); load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores"
        )

        # -- throughput
        sent0 = dict(robot.sent)
        cmd0 = station.sent
        cpu0, t0 = children_cpu_s(rec.p.pid), time.monotonic()
        assert client.request("start").ok
        time.sleep(args.seconds)
        st = client.request("stop")
        wall = time.monotonic() - t0
        cpu = children_cpu_s(rec.p.pid) - cpu0
        sent_at_stop = dict(robot.sent)
        cmd_at_stop = station.sent
        st = _wait_saved(client, 0)
        last = st.last
        assert last is not None, st.error
        sent = {k: sent_at_stop.get(k, 0) - sent0.get(k, 0) for k in sent_at_stop}
        import json

        import h5py

        with h5py.File(last.path, "r") as h:
            received = json.loads(h.attrs["summary"])["received"]
        raw = Path(last.path).with_suffix(".raw")
        raw_mb = raw.stat().st_size / 1e6 if raw.exists() else float("nan")
        print(
            f"\nthroughput: {args.seconds:.0f} s episode, {last.tuples} tuples at {last.achieved_hz:.1f} Hz "
            f"(below rate: {last.below_rate})"
        )
        # "lost" is what the recorder itself counts inside the episode: sequence numbers that never arrived
        # plus its own queue's drops. published - logged adds the edges (messages sent while the start and
        # stop requests were in flight), so it bounds the loss from above.
        print(f"  {'stream':<26}{'published':>10}{'logged':>10}{'pub-log':>9}{'lost':>7}")
        sent["command"] = cmd_at_stop - cmd0
        lost_cam = 0
        for k in sorted(sent):
            got = received.get(k, 0)
            lost = int(last.dropped.get(k, 0))
            if k.startswith("camera/"):
                lost_cam += lost
            print(f"  {k:<26}{sent[k]:>10}{got:>10}{max(0, sent[k] - got):>9}{lost:>7}")
        print(
            f"  camera frames lost inside the episode: {lost_cam} of {sum(v for k, v in sent.items() if 'camera' in k)}"
            f" (zenoh.bulk_queue_batches={queue}, camera spread {args.camera_spread:g})"
        )
        print(
            f"  recorder CPU: {100 * cpu / wall:.0f} % of one core; raw log {raw_mb:.0f} MB = "
            f"{raw_mb / args.seconds:.1f} MB/s written; episode closed in {last.close_ms:.0f} ms "
            f"(HDF5 {Path(last.path).stat().st_size / 1e6:.0f} MB)"
        )

        # -- close time
        closes: list[float] = []
        copies: list[float] = []
        for _i in range(args.close_episodes):
            before = client.request("status").episodes_saved
            assert client.request("start").ok
            time.sleep(args.close_seconds)
            t_stop = time.perf_counter()
            assert client.request("stop").ok
            st = _wait_saved(client, before)
            closes.append((time.perf_counter() - t_stop) * 1e3)
            assert st.last is not None
            log_path = Path(st.last.path).with_suffix(".raw")
            t_c = time.perf_counter()
            shutil.copyfile(log_path, work / "copy.tplog")
            with open(work / "copy.tplog", "rb") as f:
                os.fsync(f.fileno())
            copies.append((time.perf_counter() - t_c) * 1e3)
            (work / "copy.tplog").unlink()
        print(
            f"\nclosing a {args.close_seconds:.0f} s episode ({args.close_episodes} episodes): "
            f"median {pct(closes, 50):.0f} ms, p99 {pct(closes, 99):.0f} ms (stop request -> HDF5 saved)"
        )
        print(
            f"  baseline, copying its raw log once (+fsync): median {pct(copies, 50):.0f} ms, "
            f"p99 {pct(copies, 99):.0f} ms; LeRobot's recorder: reported 30000-40000 ms"
        )
        # Where the close's time went, from the recorder's own log line per episode.
        phases = re.findall(r"closed in \d+ ms \(align (\d+) ms, write (\d+) ms", rec.log_path.read_text())
        if phases:
            al_ms, wr_ms = (float(np.median([float(p[i]) for p in phases[-args.close_episodes :]])) for i in (0, 1))
            print(f"  inside the recorder (median): align {al_ms:.0f} ms, write and complete the HDF5 {wr_ms:.0f} ms")

        # -- export
        from tripilot.services.recorder.lerobot import _decode_jpeg, export

        eps = sorted(ds.glob("*.hdf5"))[1:]  # the short ones
        if not eps:
            return 0
        res = export(eps, work / "lerobot", overwrite=True, progress=False)
        t_d = time.perf_counter()
        n_dec = 0
        for p in eps:
            with h5py.File(p, "r") as h:
                cl = h["compress_len"][:]
                for ci, cam in enumerate(json.loads(h.attrs["camera_names"])):
                    ds_ = h[f"observations/images/{cam}"]
                    for k in range(cl.shape[1]):
                        if cl[ci, k]:
                            _decode_jpeg(bytes(ds_[k, : cl[ci, k]]))
                            n_dec += 1
        dec_s = time.perf_counter() - t_d
        cams = 3
        print(
            f"\nLeRobot v3 export ({res.codec}): {res.frames} frames x {cams} cameras in {res.seconds:.1f} s = "
            f"{res.fps:.1f} frames/s ({res.fps * cams:.0f} camera images/s)"
        )
        print(f"  baseline, decoding the same JPEGs only: {n_dec / dec_s:.0f} camera images/s")
    finally:
        robot.close()
        station.close()
        rec.stop()
        for n in (client_node, station_node, robot_node):
            n.close()
        router.close()
        if args.dir is None:
            shutil.rmtree(work, ignore_errors=True)
    return 0


def _wait_saved(client: Client, before: int):
    deadline = time.monotonic() + 600
    while True:
        st = client.request("status")
        if st.state != "finalizing" and (st.episodes_saved > before or st.error):
            return st
        if time.monotonic() > deadline:
            raise TimeoutError("episode not saved within 600 s")
        time.sleep(0.02)


if __name__ == "__main__":
    threading.current_thread().name = "bench"
    sys.exit(main())
