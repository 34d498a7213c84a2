"""Dashboard login: users with scrypt-hashed passwords, expiring sessions, and the websocket's Origin check.

Whenever the dashboard is bound beyond loopback (or ``ui.auth.login_on_loopback``),
the controls that move the robot need a logged-in ``operator``: mode, channels,
recording and the virtual operator ask :func:`controls.authorize`, which asks the
:class:`Gate`. E-stop never asks. Viewing needs no login unless
``ui.auth.view_without_login`` is false.

How a browser logs in: ``/login`` answers with an HTTP Basic challenge (the
browser's own password dialog), checks the password against the users file,
and sets an HttpOnly, SameSite=Strict session cookie; the websocket upgrade that
follows carries the cookie, which ties that viser client to the session.
Sessions expire after ``ui.auth.session_minutes``; ``/logout`` ends one.

viser has no hook for its HTTP handshake, so :func:`gated_viser_server` wraps
the ``process_request`` that viser hands to ``websockets`` while it starts the
server (and only then). Every websocket upgrade whose ``Origin`` is not the
page's own host (or listed in ``ui.auth.allowed_origins``) is refused with 403:
a web page elsewhere in the operator's browser cannot reach the controls.

Users: ``tripilot users add NAME --file FILE`` (docs/deploy.md, "Dashboard").
"""

from __future__ import annotations

import base64
import contextlib
import hashlib
import hmac
import http
import json
import logging
import os
import secrets
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from http.cookies import SimpleCookie
from pathlib import Path
from typing import Any, Literal
from urllib.parse import urlsplit

from tripilot.shared.config import setting
from tripilot.shared.errors import ConfigError

log = logging.getLogger(__name__)

Role = Literal["operator", "viewer"]
ROLES: tuple[Role, ...] = ("operator", "viewer")
COOKIE = "tripilot_session"
LOOPBACK = ("127.0.0.1", "localhost", "::1")

# scrypt at N=2^14, r=8, p=1: about 16 MiB and tens of ms per check (OWASP's minimum is N=2^17 at r=8 for
# fast servers; this is a lab dashboard with a per-address lockout, not a login farm).
_SCRYPT = {"n": 2**14, "r": 8, "p": 1}
_DKLEN = 32


@dataclass(frozen=True)
class AuthConfig:
    """Who may use the dashboard's controls when it is reachable beyond this host."""

    users_file: str = setting("", "Users and scrypt password hashes (JSON, `tripilot users add NAME --file FILE`)")
    session_minutes: float = setting(60.0, "A login lasts this long", min=1.0, max=24 * 60.0, unit="min")
    view_without_login: bool = setting(True, "Anyone who reaches the page may watch (controls still need login)")
    login_on_loopback: bool = setting(False, "Require login even when bound to 127.0.0.1")
    allowed_origins: tuple[str, ...] = setting(
        (), "Extra websocket Origins to accept besides the page's own, e.g. https://teleop.example.org (a proxy)"
    )
    max_failures: int = setting(5, "Failed logins per address before a lockout", min=1, max=100)
    lockout_s: float = setting(60.0, "Lockout after too many failed logins", min=1.0, unit="s")


# --------------------------------------------------------------------------- users file


def hash_password(password: str, *, salt: bytes | None = None) -> dict[str, Any]:
    salt = salt if salt is not None else secrets.token_bytes(16)
    digest = hashlib.scrypt(password.encode(), salt=salt, dklen=_DKLEN, maxmem=64 * 1024 * 1024, **_SCRYPT)
    return {"alg": "scrypt", **_SCRYPT, "salt": salt.hex(), "hash": digest.hex()}


def check_password(password: str, record: dict[str, Any]) -> bool:
    if record.get("alg") != "scrypt":
        return False
    digest = hashlib.scrypt(
        password.encode(),
        salt=bytes.fromhex(record["salt"]),
        n=int(record["n"]),
        r=int(record["r"]),
        p=int(record["p"]),
        dklen=_DKLEN,
        maxmem=64 * 1024 * 1024,
    )
    return hmac.compare_digest(digest.hex(), str(record["hash"]))


class UserStore:
    """The users file: {"users": {name: {"role": ..., "password": {scrypt record}}}}, mode 0600."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._cache: tuple[int, dict[str, dict[str, Any]]] | None = None

    def load(self) -> dict[str, dict[str, Any]]:
        """The users (re-read when the file changes, so a removed user loses access at once)."""
        try:
            mtime = self.path.stat().st_mtime_ns
        except FileNotFoundError:
            return {}
        if self._cache is not None and self._cache[0] == mtime:
            return dict(self._cache[1])
        try:
            data = json.loads(self.path.read_text())
            users = data["users"]
            assert isinstance(users, dict)
        except (ValueError, KeyError, AssertionError):
            raise ConfigError(f"{self.path} is not a users file (create it with `tripilot users add`)") from None
        self._cache = (mtime, users)
        return dict(users)

    def save(self, users: dict[str, dict[str, Any]]) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_suffix(".tmp")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            os.fchmod(fd, 0o600)
            json.dump({"format": "tripilot-users", "version": 1, "users": users}, f, indent=1, sort_keys=True)
        tmp.replace(self.path)

    def add(self, name: str, password: str, role: Role = "operator") -> None:
        if not name or not all(c.isalnum() or c in "-_.@" for c in name):
            raise ConfigError(f"user name {name!r}: letters, digits, '-', '_', '.', '@' only")
        if len(password) < 10:
            raise ConfigError("a password needs at least 10 characters")
        if role not in ROLES:
            raise ConfigError(f"role {role!r} is not one of {', '.join(ROLES)}")
        users = self.load()
        users[name] = {"role": role, "password": hash_password(password)}
        self.save(users)

    def remove(self, name: str) -> bool:
        users = self.load()
        if users.pop(name, None) is None:
            return False
        self.save(users)
        return True

    def verify(self, name: str, password: str) -> Role | None:
        """The user's role if the password is right, else None (same work either way)."""
        user = self.load().get(name)
        record = user["password"] if user else hash_password("x" * 12, salt=b"\0" * 16)
        ok = check_password(password, record)
        return user["role"] if (ok and user and user.get("role") in ROLES) else None


# --------------------------------------------------------------------------- sessions and the gate


@dataclass
class Session:
    user: str
    role: Role
    expires_s: float  # time.monotonic()


class Gate:
    """Sessions, login/logout pages, the Origin check, and the policy :func:`authorize` asks."""

    def __init__(self, cfg: AuthConfig, host: str, clock: Callable[[], float] = time.monotonic) -> None:
        self.cfg = cfg
        self.required = cfg.login_on_loopback or host not in LOOPBACK
        self.store = UserStore(cfg.users_file) if cfg.users_file else None
        if self.store is not None:
            self.store.load()  # a broken file fails at start, not at the first login
        self._clock = clock
        self._lock = threading.Lock()
        self._sessions: dict[str, Session] = {}
        self._failures: dict[str, list[float]] = {}
        self._connections: Callable[[int], Any] | None = None

    # -- sessions -------------------------------------------------------------------

    def login(self, user: str, password: str, peer: str = "") -> str | None:
        """A new session token, or None (wrong password, unknown user, or the address is locked out)."""
        now = self._clock()
        with self._lock:
            recent = [t for t in self._failures.get(peer, []) if now - t < self.cfg.lockout_s]
            self._failures[peer] = recent
            if len(recent) >= self.cfg.max_failures:
                log.warning("ui: login for %r from %s refused: locked out after %d failures", user, peer, len(recent))
                return None
        role = self.store.verify(user, password) if self.store is not None else None
        with self._lock:
            if role is None:
                self._failures.setdefault(peer, []).append(now)
                log.warning("ui: failed login for %r from %s", user, peer or "?")
                return None
            token = secrets.token_urlsafe(32)
            self._sessions[token] = Session(user, role, now + self.cfg.session_minutes * 60.0)
            self._failures.pop(peer, None)
        log.info("ui: %s logged in as %s from %s (session %.0f min)", user, role, peer or "?", self.cfg.session_minutes)
        return token

    def session(self, token: str | None) -> Session | None:
        if not token:
            return None
        now = self._clock()
        with self._lock:
            s = self._sessions.get(token)
            if s is not None and now >= s.expires_s:
                del self._sessions[token]
                log.info("ui: session of %s expired", s.user)
                return None
        if s is not None and self.store is not None:
            user = self.store.load().get(s.user)
            if user is None or user.get("role") != s.role:  # removed or changed since the login
                self.logout(token)
                return None
        return s

    def logout(self, token: str | None) -> None:
        with self._lock:
            s = self._sessions.pop(token or "", None)
        if s is not None:
            log.info("ui: %s logged out", s.user)

    # -- the policy -----------------------------------------------------------------

    def bind(self, connection_of: Callable[[int], Any]) -> None:
        """How to find a viser client's websocket connection (its upgrade request carries the cookie)."""
        self._connections = connection_of

    def session_of_client(self, client_id: int) -> Session | None:
        conn = self._connections(client_id) if self._connections is not None else None
        request = getattr(conn, "request", None)
        return self.session(_cookie(request.headers) if request is not None else None)

    def authorize(self, client_id: int | None, action: str) -> bool:
        """The access policy for :func:`controls.set_authorizer`: operators only, when login is required."""
        if client_id is None or not self.required:
            return True
        s = self.session_of_client(client_id)
        allowed = s is not None and s.role == "operator"
        if not allowed:
            log.info("ui: refused %r for browser %d (%s)", action, client_id, s.user if s else "not logged in")
        return allowed

    # -- HTTP ------------------------------------------------------------------------

    def origin_ok(self, headers: Any) -> bool:
        """Same host as the page (or an allowed origin); a request with no Origin is no browser's."""
        origin = headers.get("Origin")
        if origin is None:
            return True
        if origin in self.cfg.allowed_origins:
            return True
        return bool(urlsplit(origin).netloc) and urlsplit(origin).netloc == headers.get("Host", "")

    def process_request(self, connection: Any, request: Any, inner: Callable[[Any, Any], Any]) -> Any:
        """Our part of the handshake, then viser's (``inner``)."""
        headers = request.headers
        path = request.path.partition("?")[0]
        peer = _peer(connection)
        if headers.get("Upgrade", "").lower() == "websocket":
            if not self.origin_ok(headers):
                log.warning("ui: refused a websocket from %s with foreign Origin %r", peer, headers.get("Origin"))
                return _response(http.HTTPStatus.FORBIDDEN, "Forbidden: foreign Origin\n")
            if self.required and not self.cfg.view_without_login and self.session(_cookie(headers)) is None:
                return _response(http.HTTPStatus.UNAUTHORIZED, "Log in first: /login\n")
            return inner(connection, request)
        if path == "/login":
            return self._login_page(headers, peer)
        if path == "/logout":
            self.logout(_cookie(headers))
            return _response(
                http.HTTPStatus.FOUND, "", {"Location": "/", "Set-Cookie": f"{COOKIE}=; Path=/; Max-Age=0; HttpOnly"}
            )
        if self.required and not self.cfg.view_without_login and self.session(_cookie(headers)) is None:
            return _response(http.HTTPStatus.FOUND, "", {"Location": "/login"})
        return inner(connection, request)

    def _login_page(self, headers: Any, peer: str) -> Any:
        challenge = {"WWW-Authenticate": 'Basic realm="TriPilot-FF dashboard", charset="UTF-8"'}
        if self.store is None:
            return _response(http.HTTPStatus.SERVICE_UNAVAILABLE, "No users file configured (ui.auth.users_file)\n")
        auth = headers.get("Authorization", "")
        if not auth.startswith("Basic "):
            return _response(http.HTTPStatus.UNAUTHORIZED, "Log in to use the controls\n", challenge)
        try:
            user, _, password = base64.b64decode(auth[6:]).decode().partition(":")
        except (ValueError, UnicodeDecodeError):
            return _response(http.HTTPStatus.BAD_REQUEST, "Bad credentials header\n")
        token = self.login(user, password, peer)
        if token is None:
            return _response(http.HTTPStatus.UNAUTHORIZED, "Wrong user or password\n", challenge)
        max_age = int(self.cfg.session_minutes * 60)
        cookie = f"{COOKIE}={token}; Path=/; Max-Age={max_age}; HttpOnly; SameSite=Strict"
        return _response(http.HTTPStatus.FOUND, "", {"Location": "/", "Set-Cookie": cookie})


def _cookie(headers: Any) -> str | None:
    raw = headers.get("Cookie")
    if not raw:
        return None
    jar: SimpleCookie = SimpleCookie()
    with contextlib.suppress(Exception):
        jar.load(raw)
    morsel = jar.get(COOKIE)
    return morsel.value if morsel is not None else None


def _peer(connection: Any) -> str:
    addr = getattr(connection, "remote_address", None)
    return str(addr[0]) if addr else "?"


def _response(status: http.HTTPStatus, body: str, headers: dict[str, str] | None = None) -> Any:
    from websockets.datastructures import Headers
    from websockets.http11 import Response

    data = body.encode()
    h = Headers({"Content-Type": "text/plain; charset=utf-8", "Content-Length": str(len(data)), **(headers or {})})
    h["Cache-Control"] = "no-store"
    return Response(status.value, status.phrase, h, data)


@contextlib.contextmanager
def _wrapped_serve(gate: Gate) -> Iterator[None]:
    """While viser starts its server: put the gate in front of viser's own ``process_request``."""
    import websockets.asyncio.server as ws_server

    original = ws_server.serve

    def serve(*args: Any, **kwargs: Any) -> Any:
        inner = kwargs.get("process_request")

        def process_request(connection: Any, request: Any) -> Any:
            return gate.process_request(connection, request, inner or (lambda _c, _r: None))

        kwargs["process_request"] = process_request
        return original(*args, **kwargs)

    ws_server.serve = serve  # type: ignore[assignment,misc]
    try:
        yield
    finally:
        ws_server.serve = original  # type: ignore[misc]


def gated_viser_server(gate: Gate, **kwargs: Any) -> Any:
    """A ``viser.ViserServer`` whose handshake passes ``gate`` first; the gate learns its clients' connections."""
    import viser

    with _wrapped_serve(gate):
        server = viser.ViserServer(**kwargs)
    live = getattr(server._websock_server, "_live_connections", None)  # viser keeps them by client id
    if live is None:
        raise RuntimeError("this viser version hides its connections: the dashboard login cannot work with it")
    gate.bind(live.get)
    return server
