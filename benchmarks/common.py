"""Helpers for the benchmarks: start services as processes, percentiles, printing."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Service:
    """One `tripilot` service process with its log in a temporary folder."""

    def __init__(self, name: str, args: Sequence[str]) -> None:
        self.name = name
        self.log = Path(tempfile.mkdtemp(prefix="tripilot-bench-")) / f"{name}.log"
        env = dict(os.environ, PYTHONUNBUFFERED="1", MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "tripilot.services.cli", *args],
            stdout=open(self.log, "wb"),  # noqa: SIM115 - the child owns it
            stderr=subprocess.STDOUT,
            env=env,
            start_new_session=True,
        )

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()


def wait_for(pred: Callable[[], object], timeout_s: float, what: str) -> object:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(0.05)
    raise SystemExit(f"benchmark: timed out waiting for {what}")


def pct(values: Sequence[float] | np.ndarray, *qs: float) -> list[float]:
    arr = np.asarray(values, dtype=np.float64)
    return [float(np.percentile(arr, q)) for q in qs]


def row(label: str, values: Sequence[float] | np.ndarray, unit: str = "ms") -> str:
    p50, p99 = pct(values, 50, 99)
    return f"  {label:<44s} p50 {p50:8.3f} {unit}   p99 {p99:8.3f} {unit}   (n={len(values)})"


def verdict(ok: bool) -> str:
    return "PASS" if ok else "MISS"


_BARE_LOOP = """
import json, sys, threading
from tripilot.shared.loop import RateLoop
rate, seconds = float(sys.argv[1]), float(sys.argv[2])
loop = RateLoop("bare", rate, warn_overruns=False, nice=-10)
stop = threading.Event()
threading.Timer(seconds, stop.set).start()
loop.run(lambda now: None, stop)
s = loop.stats()
print(json.dumps({"ticks": s.ticks, "overruns": s.overruns, "hz": s.achieved_hz, "jitter_p99_ms": s.jitter_p99_ms}))
"""


class BareLoop:
    """The host's own floor: an empty `RateLoop` in its own process, run beside a measurement.

    On a shared VM the scheduler alone stalls threads for tens of milliseconds; a loop's overruns mean
    little without the overruns of a loop that does nothing, measured at the same time.
    """

    def __init__(self, rate_hz: float, seconds: float) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-c", _BARE_LOOP, str(rate_hz), str(seconds)], stdout=subprocess.PIPE, text=True
        )

    def result(self) -> dict[str, float]:
        import json

        out, _ = self.proc.communicate(timeout=120)
        return dict(json.loads(out.strip().splitlines()[-1]))


def hold_command(header: Any, q_hold: np.ndarray) -> Any:
    """A TELEOP command that holds the arms at ``q_hold`` and the base still: what every command-path bench sends."""
    from tripilot.shared import description as desc
    from tripilot.shared import messages as m

    return m.WholeBodyCommand(
        header=header,
        base_twist=m.Twist2D(),
        base_twist_pedal=m.Twist2D(),
        base_twist_intent=m.Twist2D(),
        arm_joint_names=desc.ARM_JOINT_NAMES,
        arm_q_rad=m.f64(q_hold),
        arm_dq_radps=m.f64(np.zeros(12)),
        gripper_names=desc.GRIPPER_NAMES,
        gripper_m=m.f64([0.05, 0.05]),
        teleop=True,
    )
