"""Lidar parse throughput: the C1 node stream parser (and revolution assembly) against the C1's 5 kHz point rate.

    python benchmarks/bench_lidar.py [--runs 40] [--revolutions 40]

The input is what the simulated C1 sends: ``--revolutions`` turns of 500 nodes
ray-cast in the default room, encoded as standard 5-byte nodes. Each run parses
the whole buffer in serial-read-sized chunks (250 bytes is 10 ms of C1 data;
4096 is a full read buffer) through :class:`NodeStreamParser` alone and through
parser + :class:`RevolutionAssembler` (what the driver's reader thread does).
Baseline, same chunks in the same run: a plain ``bytes.count`` scan, i.e. the
cost of touching every byte once in C.

Prints, per chunk size: the median and p99 of the per-run time, throughput in
nodes/s at the median and at p99, the ratio to the C1's 5000 nodes/s (how many
lidars one core could parse), and the ratio to the baseline scan.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from tripilot.shared.hardware.rplidar import protocol as p
from tripilot.shared.hardware.rplidar.sim import raycast, room_world

C1_POINTS_PER_S = 5000.0


def make_stream(revolutions: int, seed: int = 0) -> tuple[bytes, int]:
    rng = np.random.default_rng(seed)
    world = room_world()
    n = 500
    chunks = []
    for _ in range(revolutions):
        deg = rng.uniform(0, 0.72) + 0.72 * np.arange(n)
        r = raycast(world, 2.5, 2.0, -np.radians(deg), 12.0)
        dist = np.where(np.isfinite(r), r * 1000.0, 0.0)
        start = np.zeros(n, dtype=bool)
        start[0] = True
        chunks.append(p.encode_nodes(np.where(dist > 0, 47, 0), start, deg, dist))
    return b"".join(chunks), revolutions * n


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q))


def bench(data: bytes, nodes: int, chunk: int, runs: int) -> None:
    pieces = [data[i : i + chunk] for i in range(0, len(data), chunk)]
    t_parse: list[float] = []
    t_full: list[float] = []
    t_base: list[float] = []
    got = 0
    revs = 0
    for _ in range(runs):
        t0 = time.perf_counter()
        total = 0
        for piece in pieces:
            total += piece.count(b"\x01")
        t_base.append(time.perf_counter() - t0)

        parser = p.NodeStreamParser()
        t0 = time.perf_counter()
        got = 0
        for piece in pieces:
            got += len(parser.feed(piece))
        t_parse.append(time.perf_counter() - t0)

        parser = p.NodeStreamParser()
        asm = p.RevolutionAssembler()
        t0 = time.perf_counter()
        revs = 0
        for piece in pieces:
            revs += len(asm.push(parser.feed(piece), 0))
        t_full.append(time.perf_counter() - t0)
    assert got >= nodes - 1, f"parser lost nodes: {got} of {nodes}"
    print(f"\nchunk {chunk} bytes ({len(pieces)} reads per run, {nodes} nodes, {revs} revolutions), {runs} runs")
    print(
        f"{'':24s} {'median ms':>10s} {'p99 ms':>9s} {'nodes/s median':>15s} {'nodes/s p99':>12s} "
        f"{'x C1 5 kHz':>11s} {'x baseline':>11s}"
    )
    base_med = statistics.median(t_base)
    for label, ts in (
        ("bytes.count (baseline)", t_base),
        ("NodeStreamParser", t_parse),
        ("parser + assembler", t_full),
    ):
        med, p99 = statistics.median(ts), _pct(ts, 99)
        rate_med, rate_p99 = nodes / med, nodes / p99
        print(
            f"{label:24s} {med * 1e3:10.3f} {p99 * 1e3:9.3f} {rate_med:15,.0f} {rate_p99:12,.0f} "
            f"{rate_med / C1_POINTS_PER_S:11.1f} {med / base_med:11.1f}"
        )
    cpu = C1_POINTS_PER_S / (nodes / statistics.median(t_full))
    print(
        f"one C1 at 5 kHz costs {cpu * 100:.2f} % of one core (parser + assembler, median); "
        f"worst run {C1_POINTS_PER_S / (nodes / _pct(t_full, 99)) * 100:.2f} %"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=40)
    ap.add_argument("--revolutions", type=int, default=40)
    args = ap.parse_args()
    data, nodes = make_stream(args.revolutions)
    print(f"C1 node stream: {len(data)} bytes = {nodes} nodes = {nodes / C1_POINTS_PER_S:.1f} s of C1 data")
    for chunk in (250, 4096):
        bench(data, nodes, chunk, args.runs)


if __name__ == "__main__":
    main()
