"""shared/impair.py's UDP proxy: datagrams really lost at the set rate, delayed, in order, both ways; local only."""

from __future__ import annotations

import socket
import threading
import time

import pytest

from tripilot.shared.impair import ImpairedDatagramLink


def _echo_server() -> tuple[socket.socket, threading.Event]:
    srv = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    srv.bind(("127.0.0.1", 0))
    srv.settimeout(0.1)
    stop = threading.Event()

    def serve() -> None:
        while not stop.is_set():
            try:
                data, addr = srv.recvfrom(65535)
            except TimeoutError:
                continue
            except OSError:
                return
            srv.sendto(data, addr)

    threading.Thread(target=serve, daemon=True).start()
    return srv, stop


def test_datagrams_are_lost_at_the_set_rate_delayed_each_way_and_never_reordered() -> None:
    srv, stop = _echo_server()
    try:
        with ImpairedDatagramLink(srv.getsockname()[1], delay_ms=10.0, jitter_ms=4.0, seed=1) as link:
            assert link.endpoint == f"udp/127.0.0.1:{link.port}"
            cli = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            cli.settimeout(1.0)
            cli.sendto(b"hello", ("127.0.0.1", link.port))
            t0 = time.monotonic()
            assert cli.recv(100) == b"hello"
            assert time.monotonic() - t0 >= 0.012  # 2 x (10 - 4) ms at least: one way each direction
            link.set(loss=0.2)
            n = 1000
            got: list[int] = []
            cli.settimeout(0.5)

            def receive() -> None:  # while sending: the kernel must not drop any for a full receive buffer
                try:
                    while True:
                        got.append(int.from_bytes(cli.recv(100), "big"))
                except TimeoutError:
                    pass

            reader = threading.Thread(target=receive)
            reader.start()
            for k in range(n):
                cli.sendto(k.to_bytes(4, "big"), ("127.0.0.1", link.port))
                if k % 20 == 19:
                    time.sleep(0.002)
            reader.join(10.0)
            st = link.stats()
    finally:
        stop.set()
        srv.close()
    assert got == sorted(got), "jitter must not reorder a direction"
    # Each survives two independent 20 % losses: 64 % arrive (binomial sd about 15 of 1000).
    assert 560 <= len(got) <= 720, len(got)
    assert 140 <= st.lost_up <= 260 and st.lost_up + st.up == n + 1
    assert st.lost_down > 0 and st.down == len(got) + 1 and st.peers == 1


def test_only_local_addresses() -> None:
    with pytest.raises(ValueError, match="loopback only"):
        ImpairedDatagramLink(7447, target_host="8.8.8.8")
    with pytest.raises(ValueError, match="private address only"):
        ImpairedDatagramLink(7447, listen_host="8.8.8.8")
    with pytest.raises(ValueError, match="loss"):
        ImpairedDatagramLink(7447, loss=1.0)
