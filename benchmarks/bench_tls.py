"""Cost of mutual TLS + access control against plain TCP on the command path, as ratios from the same run.

For each transport in turn (plain, TLS, plain, TLS, ... ``--rounds`` times, so slow drift on a shared
host hits both alike), starts `tripilot router` and `tripilot robot` (MuJoCo, no cameras) and plays the
station exactly as bench_command_path.py does: WholeBodyCommand at 100 Hz plus interleaved raw pings.

* plain: ``tcp/`` endpoints, no access control;
* tls:   ``tls/`` endpoints with mutual authentication (certificates from ``tripilot certs``, made in a
  temporary folder) and the router's default-deny access control (shared/acl.py) on.

It prints, per transport, the command publish -> robot apply latency (robot-side, same host clock) and
the raw Zenoh one-way baseline, and the ratio TLS / plain of their medians and p99s.

    python benchmarks/bench_tls.py [--seconds 15] [--rounds 2]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_command_path import measure
from common import Service, free_port, pct

from tripilot.services import certs
from tripilot.shared.transport import TlsConfig, ZenohConfig

NAMES = ("router", "robot", "station")


def tls_args(pki: Path, name: str) -> list[str]:
    return [
        f"--set=zenoh.tls.root_ca={pki / 'ca.pem'}",
        f"--set=zenoh.tls.certificate={pki / f'{name}.pem'}",
        f"--set=zenoh.tls.private_key={pki / f'{name}.key'}",
    ]


def one_run(kind: str, pki: Path, seconds: float, rate: float) -> tuple[list[float], list[float]]:
    """(command apply ms samples' summary as [p50, p99], raw one-way ms samples)."""
    port = free_port()
    rid = f"tls{kind}"
    if kind == "plain":
        ep = f"tcp/127.0.0.1:{port}"
        extra_router: list[str] = []
        extra_robot: list[str] = []
        cfg = ZenohConfig(connect=(ep,), connect_timeout_s=30)
    else:
        ep = f"tls/127.0.0.1:{port}"
        extra_router = ["--set=access_control.enabled=true", "--set=access_control.router=[]", *tls_args(pki, "router")]
        extra_robot = tls_args(pki, "robot")
        t = TlsConfig(str(pki / "ca.pem"), str(pki / "station.pem"), str(pki / "station.key"))
        cfg = ZenohConfig(connect=(ep,), connect_timeout_s=30, tls=t)
    router = Service(f"router-{kind}", ["router", "--listen", ep, "--robot-id", rid, *extra_router])
    robot = Service(
        f"robot-{kind}",
        ["robot", "--connect", ep, "--robot-id", rid, "--scene", "empty", "--set", "mujoco.cameras_enabled=false",
         *extra_robot],
    )  # fmt: skip
    try:
        raw, st = measure(seconds, rate, rid, ep, cfg)
    finally:
        robot.stop()
        router.stop()
    p50, p99, _mx, _n = st.latencies_ms["command_apply_ms"]
    return [p50, p99], raw


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=15.0, help="measuring time per run")
    ap.add_argument("--rounds", type=int, default=2, help="plain/TLS pairs, alternated")
    ap.add_argument("--rate", type=float, default=100.0)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="tripilot-bench-pki-") as tmp:
        pki = Path(tmp)
        certs.create(
            pki, [certs.Identity("router", ("127.0.0.1",)), certs.Identity("robot"), certs.Identity("station")]
        )
        cmd: dict[str, list[list[float]]] = {"plain": [], "tls": []}
        raw: dict[str, list[float]] = {"plain": [], "tls": []}
        for r in range(args.rounds):
            for kind in ("plain", "tls"):
                print(f"round {r + 1}/{args.rounds}: {kind} ...", flush=True)
                c, w = one_run(kind, pki, args.seconds, args.rate)
                cmd[kind].append(c)
                raw[kind].extend(w)
    print("\nCommand path over plain TCP vs mutual TLS + access control (loopback, client -> router -> client)")
    summary: dict[str, tuple[float, float, float, float]] = {}
    for kind in ("plain", "tls"):
        c50 = float(np.median([c[0] for c in cmd[kind]]))
        c99 = float(np.median([c[1] for c in cmd[kind]]))
        r50, r99 = pct(raw[kind], 50, 99)
        summary[kind] = (c50, c99, r50, r99)
        print(
            f"  {kind:<5s} command publish -> applied  p50 {c50:7.3f} ms  p99 {c99:7.3f} ms   "
            f"raw one-way p50 {r50:7.3f} ms  p99 {r99:7.3f} ms  (n={len(raw[kind])})"
        )
    p, t = summary["plain"], summary["tls"]
    print(f"  ratio TLS / plain: command p50 {t[0] / p[0]:.2f}  p99 {t[1] / p[1]:.2f}   raw p50 {t[2] / p[2]:.2f}  "
          f"p99 {t[3] / p[3]:.2f}")  # fmt: skip
    print("  (command figures: median over rounds of each run's robot-side p50/p99)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
