"""Shared test helpers: free loopback ports, service subprocesses, Zenoh configs."""

from __future__ import annotations

import logging
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
ARTIFACTS = REPO / "artifacts"
os.environ.setdefault("MUJOCO_GL", "egl")
# A logging error in a background thread prints a traceback, and Python 3.11's traceback module parses source
# (ast) to underline it; ast's recursion bookkeeping is per interpreter, so that races with pytest parsing a
# failing test's source in the main thread, and pytest dies of "AST constructor recursion depth mismatch".
logging.raiseExceptions = False


def page_served(port: int) -> bool:
    """The dashboard's page answers 200 on 127.0.0.1:port (False while it is not up yet)."""
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=1) as r:
            return bool(r.status == 200)
    except OSError:
        return False


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def zenoh_cfg(port: int, mode: str = "client"):
    from tripilot.shared.transport import ZenohConfig

    return ZenohConfig(mode=mode, connect=(f"tcp/127.0.0.1:{port}",), connect_timeout_s=10.0)


class Proc:
    """A service started through the real CLI, with its output kept for failure messages."""

    def __init__(self, name: str, args: list[str], env: dict[str, str] | None = None, netns: str | None = None) -> None:
        self.name = name
        ARTIFACTS.mkdir(exist_ok=True)
        self.log_path = ARTIFACTS / f"{name}-{os.getpid()}-{int(time.time() * 1000) % 100000}.log"
        self._log = open(self.log_path, "w")  # noqa: SIM115 - lives as long as the process
        cmd = [sys.executable, "-m", "tripilot.services.cli", *args]
        if netns:
            cmd = ["ip", "netns", "exec", netns, *cmd]
        full_env = dict(os.environ, PYTHONUNBUFFERED="1", MUJOCO_GL="egl")
        full_env.update(env or {})
        self.p = subprocess.Popen(
            cmd, stdout=self._log, stderr=subprocess.STDOUT, env=full_env, cwd=REPO, start_new_session=True
        )

    def output(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text()

    def alive(self) -> bool:
        return self.p.poll() is None

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 10.0) -> int:
        if self.p.poll() is None:
            self.p.send_signal(sig)
            try:
                self.p.wait(timeout)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(5)
        self._log.close()
        return int(self.p.returncode)

    def kill(self) -> None:
        self.stop(signal.SIGKILL)


@pytest.fixture
def procs() -> Iterator[list[Proc]]:
    started: list[Proc] = []
    yield started
    for p in reversed(started):
        p.stop()


def wait_for(predicate, timeout: float, what: str, interval: float = 0.05):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout:.1f} s waiting for {what}")
