"""Dashboard login: hashed users, expiring sessions, lockout, and the websocket's Origin check on a real server."""

from __future__ import annotations

import base64
import http.client
import json
import stat
from pathlib import Path

import pytest
import viser
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from tests.conftest import free_port, wait_for
from tripilot.services.ui import controls
from tripilot.services.ui.auth import COOKIE, AuthConfig, Gate, UserStore, gated_viser_server
from tripilot.shared.errors import ConfigError

PASSWORD = "correct horse battery"


@pytest.fixture
def users(tmp_path: Path) -> Path:
    path = tmp_path / "ui-users.json"
    store = UserStore(path)
    store.add("alice", PASSWORD, "operator")
    store.add("victor", PASSWORD, "viewer")
    return path


class Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def test_users_file_holds_only_scrypt_hashes_and_is_owner_only(users: Path) -> None:
    assert stat.S_IMODE(users.stat().st_mode) == 0o600
    text = users.read_text()
    assert PASSWORD not in text and "scrypt" in text
    record = json.loads(text)["users"]["alice"]["password"]
    assert record["n"] >= 2**14 and len(bytes.fromhex(record["salt"])) == 16
    store = UserStore(users)
    assert store.verify("alice", PASSWORD) == "operator"
    assert store.verify("alice", PASSWORD + "x") is None
    assert store.verify("nobody", PASSWORD) is None
    with pytest.raises(ConfigError, match="10 characters"):
        store.add("bob", "short")


def test_sessions_expire_lock_out_guessers_and_end_when_the_user_is_removed(users: Path) -> None:
    clock = Clock()
    gate = Gate(AuthConfig(users_file=str(users), session_minutes=30, max_failures=3), "0.0.0.0", clock=clock)
    assert gate.required
    token = gate.login("alice", PASSWORD, "10.0.0.9")
    assert token and gate.session(token).role == "operator"
    clock.t += 29 * 60
    assert gate.session(token) is not None
    clock.t += 2 * 60
    assert gate.session(token) is None, "a 30 min session is over after 31 min"
    for _ in range(3):
        assert gate.login("alice", "guess-guess", "10.0.0.66") is None
    assert gate.login("alice", PASSWORD, "10.0.0.66") is None, "locked out after 3 failures"
    assert gate.login("alice", PASSWORD, "10.0.0.9") is not None, "other addresses are not"
    clock.t += 61
    token = gate.login("alice", PASSWORD, "10.0.0.66")
    assert token is not None, "the lockout ends"
    UserStore(users).remove("alice")
    assert gate.session(token) is None, "a removed user's session ends at once"
    assert not Gate(AuthConfig(), "127.0.0.1").required


def _ws(port: int, *, origin: str | None, cookie: str | None = None):
    headers = {"Cookie": f"{COOKIE}={cookie}"} if cookie else None
    return connect(
        f"ws://127.0.0.1:{port}/",
        origin=origin,  # type: ignore[arg-type]
        additional_headers=headers,
        subprotocols=[f"viser-v{viser.__version__}"],  # type: ignore[list-item]
        open_timeout=10,
    )


def _clients(server) -> list[int]:
    """Open websocket clients by id (viser lists a client only after its first camera message; the gate and
    this test look at the websocket connections viser keeps by the same id)."""
    return sorted(server._websock_server._live_connections)


def _login(port: int, user: str, password: str) -> http.client.HTTPResponse:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    auth = base64.b64encode(f"{user}:{password}".encode()).decode()
    conn.request("GET", "/login", headers={"Authorization": f"Basic {auth}"})
    return conn.getresponse()


@pytest.fixture
def served(users: Path):
    cfg = AuthConfig(users_file=str(users), login_on_loopback=True)  # loopback only, with the off-host rules
    gate = Gate(cfg, "127.0.0.1")
    port = free_port()
    server = gated_viser_server(gate, host="127.0.0.1", port=port, verbose=False)
    previous = controls.set_authorizer(gate.authorize)
    yield gate, server, server.get_port()
    controls.set_authorizer(previous)
    server.stop()


def test_a_websocket_from_a_foreign_origin_is_refused_and_the_page_own_is_not(served) -> None:
    _, server, port = served
    with pytest.raises(InvalidStatus) as exc:
        _ws(port, origin="http://evil.example")
    assert exc.value.response.status_code == 403
    with pytest.raises(InvalidStatus):
        _ws(port, origin=f"http://evil.example:{port}")
    with _ws(port, origin=f"http://127.0.0.1:{port}"):
        wait_for(lambda: len(_clients(server)) == 1, 10, "the same-origin browser connects")


def test_controls_need_an_operator_login_and_estop_needs_none(served) -> None:
    gate, server, port = served
    # Not logged in: viewing works, controls are refused.
    with _ws(port, origin=f"http://127.0.0.1:{port}"):
        (cid,) = wait_for(lambda: _clients(server), 10, "viewer connected")
        assert not controls.authorize(cid, "mode: TELEOP")
        assert controls.authorize(None, "service itself")
    assert _login(port, "alice", "wrong password!").status == 401
    challenge = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    challenge.request("GET", "/login")
    assert challenge.getresponse().getheader("WWW-Authenticate", "").startswith("Basic")
    resp = _login(port, "alice", PASSWORD)
    assert resp.status == 302
    cookie = resp.getheader("Set-Cookie", "")
    assert "HttpOnly" in cookie and "SameSite=Strict" in cookie
    token = cookie.split(";")[0].split("=", 1)[1]
    with _ws(port, origin=f"http://127.0.0.1:{port}", cookie=token):
        cid = wait_for(lambda: _clients(server), 10, "operator connected")[-1]
        wait_for(lambda: controls.authorize(cid, "mode: TELEOP"), 5, "operator allowed")
        gate.logout(token)
        assert not controls.authorize(cid, "mode: TELEOP"), "logged out: refused again"
    viewer = _login(port, "victor", PASSWORD).getheader("Set-Cookie", "").split(";")[0].split("=", 1)[1]
    with _ws(port, origin=None, cookie=viewer):
        cid = wait_for(lambda: _clients(server), 10, "viewer connected")[-1]
        assert not controls.authorize(cid, "channels"), "a viewer may not use the controls"


def test_view_can_require_login_too(users: Path) -> None:
    gate = Gate(AuthConfig(users_file=str(users), view_without_login=False), "0.0.0.0")
    server = gated_viser_server(gate, host="127.0.0.1", port=free_port(), verbose=False)
    try:
        port = server.get_port()
        page = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
        page.request("GET", "/")
        resp = page.getresponse()
        assert resp.status == 302 and resp.getheader("Location") == "/login"
        with pytest.raises(InvalidStatus) as exc:
            _ws(port, origin=f"http://127.0.0.1:{port}")
        assert exc.value.response.status_code == 401
        token = _login(port, "victor", PASSWORD).getheader("Set-Cookie", "").split(";")[0].split("=", 1)[1]
        page = http.client.HTTPConnection("127.0.0.1", port, timeout=10)  # the server closes after each reply
        page.request("GET", "/", headers={"Cookie": f"{COOKIE}={token}"})
        assert page.getresponse().status == 200
    finally:
        server.stop()
