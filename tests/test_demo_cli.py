"""`tripilot demo`'s own choices: camera rate by host size, its router port, and refusals of bad arguments."""

from __future__ import annotations

import socket
import subprocess

import pytest

from tripilot.services.demo import DEFAULT_PORT, _router_port, camera_rate_hz
from tripilot.shared.errors import ConfigError


def test_camera_rate_is_the_papers_unless_the_host_is_small_or_the_user_says():
    assert camera_rate_hz(None, cores=8) == 30.0
    assert camera_rate_hz(None, cores=2) == 10.0  # software rendering would starve the control loops
    assert camera_rate_hz(30.0, cores=2) == 30.0
    with pytest.raises(ConfigError, match="--camera-hz"):
        camera_rate_hz(0.0, cores=8)


@pytest.mark.parametrize(
    ("args", "message"),
    [(["--duration", "-5"], "--duration must be a positive"), (["--camera-hz", "100"], "--camera-hz must be")],
)
def test_bad_demo_arguments_exit_2_with_a_clear_message(args, message):
    out = subprocess.run(["tripilot", "demo", "--headless", *args], capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and message in out.stderr, out.stderr


def test_the_demo_router_takes_zenohs_usual_port_so_record_and_the_other_tools_reach_it_by_default():
    """`tripilot record --robot-id demo` (no --connect) must reach a running demo; if 7447 is taken, another."""
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # an earlier test's demo may leave a TIME_WAIT
        try:
            s.bind(("127.0.0.1", DEFAULT_PORT))
        except OSError:
            pytest.skip(f"port {DEFAULT_PORT} is in use on this host")
        s.listen()  # as a router would: taken
        assert _router_port() != DEFAULT_PORT
    assert _router_port() == DEFAULT_PORT
