"""The dashboard in a real headless browser (Debian's Chromium, driven by Playwright).

These tests run the dashboard in-process against the synthetic robot and
station of test_ui_service; test_ui_browser_stack starts the real services
through the CLI (router, MuJoCo robot, station, ui) and checks the e-stop, a
feedback toggle and the virtual operator end to end. A screenshot of the
dashboard is kept in ``artifacts/``.

:class:`WireLog` decodes viser's websocket frames as the browser receives
them (zstd-compressed msgpack), so tests and the ui benchmark can see which
scene updates reached the page.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import pytest

from tests.conftest import ARTIFACTS, free_port, wait_for
from tests.test_ui_service import Harness, peer_cfg, start_ui

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--enable-unsafe-swiftshader",
    "--use-angle=swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(
        not CHROMIUM.exists(),
        reason="needs Debian's chromium at /usr/bin/chromium (apt-get install chromium); no browser is ever downloaded",
    ),
]


class WireLog:
    """Every viser message a page received: (arrival time, type, scene node name or GUI uuid, updated props)."""

    def __init__(self) -> None:
        import zstandard

        self._dz = zstandard.ZstdDecompressor()
        self.lock = threading.Lock()
        self.events: list[tuple[float, str, str, tuple[str, ...]]] = []
        self.frames = 0
        self.bytes = 0

    def on_frame(self, payload: bytes | str) -> None:
        if isinstance(payload, str):
            return
        t = time.monotonic()
        n = int.from_bytes(payload[0:8], "little")
        c = int.from_bytes(payload[8:16], "little")
        inner = msgspec.msgpack.decode(self._dz.decompress(payload[16 : 16 + c], max_output_size=n))
        rows = []
        for msg in inner["messages"]:
            upd = msg.get("updates")
            props = tuple(upd) if isinstance(upd, dict) else ()
            rows.append((t, str(msg.get("type")), str(msg.get("name") or msg.get("uuid") or ""), props))
        with self.lock:
            self.events.extend(rows)
            self.frames += 1
            self.bytes += len(payload)

    def attach(self, page: Any) -> None:
        page.on("websocket", lambda ws: ws.on("framereceived", self.on_frame))

    def times(self, msg_type: str, name: str, prop: str | None = None, since: float = 0.0) -> np.ndarray:
        with self.lock:
            return np.array(
                [
                    t
                    for t, ty, nm, props in self.events
                    if ty == msg_type and nm == name and t >= since and (prop is None or prop in props)
                ]
            )

    def names(self, msg_type: str) -> set[str]:
        with self.lock:
            return {nm for _, ty, nm, _ in self.events if ty == msg_type}


def launch(p: Any) -> Any:
    return p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)


@contextlib.contextmanager
def dashboard_page(
    browser: Any, port: int, wire: WireLog | None = None, size: tuple[int, int] = (1000, 625)
) -> Iterator[Any]:
    """A page with the dashboard loaded (its E-STOP button showing) and answering; closed on exit, pass or fail.

    Every open page renders the WebGL scene in software, so pages never outlive their test, and they are small:
    software rasterising costs per pixel (1280x800 frames took ~0.5 s on a 2-core host, 800x500 ones 17 ms).
    """
    page = browser.new_page(viewport={"width": size[0], "height": size[1]})
    try:
        if wire is not None:
            wire.attach(page)
        page.set_default_timeout(60_000)
        page.goto(f"http://127.0.0.1:{port}/")
        page.get_by_role("button", name="E-STOP").wait_for()
        # Notifications stay readable but let clicks through: on a small page viser's "WebGL is running in
        # software mode" toast (always shown without a GPU) lies over the panel's tabs and buttons.
        toasts = ".mantine-Notifications-root"
        page.add_style_tag(content=f"{toasts}, {toasts} * {{ pointer-events: none !important; }}")
        settle(page)
        yield page
    finally:
        page.close()


def page_wait(page: Any, cond: Callable[[], bool], what: str, timeout_s: float = 30.0) -> None:
    """:func:`wait_for` for what the page's websocket delivers: Playwright (sync) only hands events over while
    it waits on the page, so this waits there."""
    t_end = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > t_end:
            raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}")
        page.wait_for_timeout(200)


def settle(page: Any, deadline_s: float = 180.0) -> None:
    """Wait until the page answers promptly: software WebGL (no GPU) spends its first seconds, 20 s and more on
    a loaded 2-core host, building the scene, with the page's main thread busy and clicks queued behind it."""
    t_end = time.monotonic() + deadline_s
    fast = 0
    while fast < 3:
        if time.monotonic() > t_end:
            raise AssertionError(f"the dashboard page still answers slowly after {deadline_s:.0f} s")
        t0 = time.monotonic()
        page.evaluate("() => new Promise(r => requestAnimationFrame(() => r(1)))")
        fast = fast + 1 if time.monotonic() - t0 < 2.0 else 0


@pytest.fixture(scope="module")
def playwright_browser() -> Iterator[Any]:
    sync_api = pytest.importorskip("playwright.sync_api")
    with sync_api.sync_playwright() as p:
        browser = launch(p)
        yield browser
        browser.close()


# --------------------------------------------------------------------------- in-process dashboard, synthetic robot
# (after the slow tests: the module-scoped dashboard and page below would otherwise load the host under them)


@pytest.fixture(scope="module")
def dash_env() -> Iterator[tuple[Any, Harness, int]]:
    zport, hport = free_port(), free_port()
    dash, server, node, stop, thread = start_ui(zport, hport)
    harness = Harness(peer_cfg(connect_port=zport)).start()
    wait_for(lambda: dash.feeds.robot_state.get() is not None, 10.0, "robot state at the ui")
    yield dash, harness, hport
    stop.set()
    thread.join(timeout=5)
    harness.close()
    dash.close()
    server.stop()
    node.close()


@pytest.fixture(scope="module")
def dash_page(playwright_browser: Any, dash_env: tuple[Any, Harness, int]) -> Iterator[tuple[Any, WireLog]]:
    """One page on the in-process dashboard, shared by the fast tests (loading a page costs seconds)."""
    wire = WireLog()
    with dashboard_page(playwright_browser, dash_env[2], wire) as page:
        yield page, wire


def test_page_shows_robot_and_panels(dash_page: tuple[Any, WireLog], dash_env: tuple[Any, Harness, int]) -> None:
    page, wire = dash_page
    dash = dash_env[0]
    for text in ("Cameras", "Plots", "Feedback channels", "Mode", "Left follower effort τ_fol [N·m]"):
        page.get_by_text(text, exact=True).first.wait_for(timeout=30_000)
    # The robot reached the page as batched primitives, and keeps moving there.
    created = wire.names("BatchedMeshesMessage")
    assert {"/base/robot/box", "/base/robot/cylinder"} <= created
    t0 = time.monotonic()
    page_wait(
        page,
        lambda: (
            len(wire.times("SceneNodeUpdateMessage", "/base/robot/cylinder", "batched_positions", since=t0)) > 5
            and len(wire.times("SetPositionMessage", "/base", since=t0)) > 5
            and len(wire.times("SceneNodeUpdateMessage", "/base/lidar", "points", since=t0)) >= 1
        ),
        "robot, base and lidar updates on the page",
    )
    # The view follows the driving base (on by default): the page's camera is moved, and it keeps its offset
    # from the base (the harness base drives 0.2 m/s, so it would drift 0.3 m in 1.5 s otherwise).
    assert dash.follow_box.value is True
    page_wait(page, lambda: len(wire.times("SetCameraPositionMessage", "", since=t0)) >= 3, "camera follow")

    def offset() -> np.ndarray:
        client = next(iter(dash.server.get_clients().values()))
        return np.asarray(client.camera.look_at)[:2] - np.asarray(dash.scene.base.position)[:2]

    o1 = offset()
    page.wait_for_timeout(1500)
    assert np.linalg.norm(offset() - o1) < 0.08
    # The status tab lists the services and streams.
    page.get_by_text("Status", exact=True).click()
    page.get_by_text("robot state", exact=True).wait_for(timeout=30_000)
    page.get_by_text("Control", exact=True).click()
    page.wait_for_timeout(1500)
    ARTIFACTS.mkdir(exist_ok=True)
    shot = ARTIFACTS / "ui_dashboard.png"
    page.screenshot(path=str(shot))
    assert shot.stat().st_size > 50_000  # a rendered scene and panels, not a blank page


def test_estop_click_reaches_the_robot_and_reset_appears(
    dash_page: tuple[Any, WireLog], dash_env: tuple[Any, Harness, int]
) -> None:
    _, h, _ = dash_env
    page, _ = dash_page
    n0 = len(h.log.estops)
    page.get_by_role("button", name="E-STOP").click()
    wait_for(lambda: len(h.log.estops) > n0, 20.0, "EStop at the robot")
    wait_for(lambda: "ESTOP" in h.log.mode_requests, 20.0, "ESTOP mode request")
    page.get_by_text("ESTOP", exact=True).first.wait_for(timeout=30_000)
    reset = page.get_by_role("button", name="Reset e-stop")
    reset.wait_for(timeout=30_000)
    reset.click()
    wait_for(lambda: h.mode == "HOLD", 20.0, "reset to HOLD")
    page.get_by_role("button", name="Teleop").click()
    wait_for(lambda: h.mode == "TELEOP", 20.0, "teleop again")


def test_pedal_toggle_shows_in_the_cue_stream(
    dash_page: tuple[Any, WireLog], dash_env: tuple[Any, Harness, int]
) -> None:
    dash, h, _ = dash_env
    page, _ = dash_page
    box = page.get_by_role("checkbox", name="Pedal")
    box.wait_for(timeout=30_000)
    assert box.is_checked()
    box.click()
    wait_for(lambda: h.channels["pedal"] is False, 20.0, "station got pedal off")
    wait_for(lambda: "pedal" not in dash.feeds.cue_status.get().msg.channels_enabled, 20.0, "CueStatus without pedal")
    wait_for(lambda: not dash.feeds.pedal_cue.get().msg.enabled, 20.0, "PedalCue disabled")
    page.get_by_text("Station: pedal off", exact=False).wait_for(timeout=30_000)
    box.click()
    wait_for(lambda: h.channels["pedal"] is True, 20.0, "station got pedal on")


def test_two_browsers_both_follow_the_robot(
    playwright_browser: Any, dash_page: tuple[Any, WireLog], dash_env: tuple[Any, Harness, int]
) -> None:
    first, wire0 = dash_page
    wire1 = WireLog()
    # The second page only has to receive the robot: a small one, so two software-rendered scenes fit 2 cores.
    with dashboard_page(playwright_browser, dash_env[2], wire1, size=(480, 300)):
        t0 = time.monotonic()

        def updates(w: WireLog) -> int:
            return len(w.times("SceneNodeUpdateMessage", "/base/robot/box", "batched_positions", since=t0))

        page_wait(first, lambda: updates(wire0) > 5 and updates(wire1) > 5, "robot updates on both pages")
