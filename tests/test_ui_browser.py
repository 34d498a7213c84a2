"""The dashboard in a real headless browser (Debian's Chromium, driven by Playwright).

The fast tests run the dashboard in-process against the synthetic robot and
station of test_ui_service; the slow ones start the real services through the
CLI (router, MuJoCo robot, station, ui) and check the e-stop and a feedback
toggle end to end. A screenshot of the dashboard is kept in ``artifacts/``.

:class:`WireLog` decodes viser's websocket frames as the browser receives
them (zstd-compressed msgpack), so tests and the ui benchmark can see which
scene updates reached the page.
"""

from __future__ import annotations

import contextlib
import importlib.util
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import pytest

from tests.conftest import ARTIFACTS, Proc, free_port, page_served, wait_for, zenoh_cfg
from tests.test_ui_service import Harness, peer_cfg, start_ui
from tripilot.shared import keys
from tripilot.shared import messages as m
from tripilot.shared.transport import Node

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
    browser: Any, port: int, wire: WireLog | None = None, size: tuple[int, int] = (1280, 800)
) -> Iterator[Any]:
    """A page with the dashboard loaded (its E-STOP button showing); closed on exit, pass or fail.

    Every open page renders the WebGL scene in software, so pages never outlive their test.
    """
    page = browser.new_page(viewport={"width": size[0], "height": size[1]})
    try:
        if wire is not None:
            wire.attach(page)
        page.goto(f"http://127.0.0.1:{port}/")
        page.get_by_role("button", name="E-STOP").wait_for(timeout=60_000)
        yield page
    finally:
        page.close()


@pytest.fixture(scope="module")
def playwright_browser() -> Iterator[Any]:
    sync_api = pytest.importorskip("playwright.sync_api")
    with sync_api.sync_playwright() as p:
        browser = launch(p)
        yield browser
        browser.close()


# --------------------------------------------------------------------------- real services (slow)


def _need_service(module: str) -> None:
    if importlib.util.find_spec(module) is None:
        pytest.skip(f"{module} is not in this tree yet")


@pytest.fixture
def stack(procs: list[Proc]) -> Iterator[dict[str, Any]]:
    """Router, MuJoCo robot and the ui, started through the `tripilot` CLI."""
    _need_service("tripilot.services.robot.service")
    rport, hport = free_port(), free_port()
    ep = f"tcp/127.0.0.1:{rport}"
    procs.append(Proc("router", ["router", "--listen", ep]))
    procs.append(Proc("robot", ["robot", "--connect", ep, "--scene", "empty"]))
    procs.append(Proc("ui", ["ui", "--connect", ep, "--set", f"ui.port={hport}"]))
    node = Node("test", "robot", zenoh_cfg(rport))

    try:
        try:
            wait_for(lambda: page_served(hport), 60.0, "the dashboard's page")
        except AssertionError:
            raise AssertionError(_dump(procs)) from None
        yield {"router_port": rport, "http_port": hport, "node": node, "endpoint": ep, "procs": procs}
    finally:
        node.close()


def _dump(procs: list[Proc]) -> str:
    return "\n".join(f"--- {p.name}\n{p.output()[-3000:]}" for p in procs)


_RECORD_ESTOP_CLICK = """() => {
  window.__estopClickMs = null;
  document.addEventListener('pointerdown', (e) => {
    const b = e.target.closest('button');
    if (b && b.textContent.includes('E-STOP') && window.__estopClickMs === null) {
      window.__estopClickMs = performance.timeOrigin + performance.now();
    }
  }, true);
}"""


@pytest.mark.slow
def test_estop_click_stops_the_simulated_base_within_the_watchdog_deadline(
    playwright_browser: Any, stack: dict[str, Any]
) -> None:
    """Click E-STOP while the MuJoCo base drives and the arms move: the base command is zero within 100 ms,
    then the measured base velocity goes to zero and the arms hold still while commands keep coming.

    Measured from the moment the page handles the click (wall clock, read in the page) to the robot's
    first state that is in ESTOP with a zero base command (its header's wall-clock stamp; one host, so
    one clock), split at the EStop message's own stamp into the ui's part and the robot's part. The
    browser's own input queue before that (large under software WebGL on a loaded 2-core host) is not
    the system's e-stop path and is reported, not asserted.
    """
    node: Node = stack["node"]
    rid = "robot"
    first_stop: list[m.RobotState] = []
    armed = threading.Event()

    def watch(rec: Any) -> None:
        s = rec.msg
        if armed.is_set() and not first_stop and s.mode == "ESTOP" and s.base_twist_applied.vx_mps == 0.0:
            first_stop.append(s)

    state = node.latest(keys.ROBOT_STATE, m.RobotState, on_message=watch)
    estops = node.latest(keys.ESTOP, m.EStop)
    try:
        wait_for(lambda: state.get() is not None, 60.0, "robot state from the MuJoCo robot")
    except AssertionError:
        raise AssertionError(_dump(stack["procs"])) from None
    # Drive like a station would: 100 Hz commands, base forward, both arms' J1 swinging (0.25 rad, 0.5 Hz).
    cmd_pub = node.publisher(keys.COMMAND)
    st0 = state.get()
    assert st0 is not None
    names, q0 = st0.msg.arm_joint_names, np.asarray(st0.msg.arm_q_rad)
    swing = np.zeros(len(names))
    swing[[0, 6]] = 0.25
    stop_cmd = threading.Event()

    def commands() -> None:
        tw = m.Twist2D(vx_mps=0.3)
        t0 = time.monotonic()
        while not stop_cmd.wait(0.01):
            q = q0 + swing * np.sin(2 * np.pi * 0.5 * (time.monotonic() - t0))
            cmd_pub.put(
                m.WholeBodyCommand(
                    header=cmd_pub.header(),
                    base_twist=tw,
                    base_twist_pedal=tw,
                    base_twist_intent=m.Twist2D(),
                    arm_joint_names=names,
                    arm_q_rad=m.f64(q),
                    arm_dq_radps=m.f64(np.zeros(len(names))),
                    gripper_names=st0.msg.gripper_names,
                    gripper_m=m.f64(st0.msg.gripper_m),
                )
            )

    threading.Thread(target=commands, daemon=True).start()
    try:
        req = m.ModeRequest(header=node.header_stamper(m.ModeRequest)(), mode="TELEOP")
        wait_for(lambda: node.request(keys.MODE.key(rid), req, m.ModeReply).mode == "TELEOP", 10.0, "TELEOP")
        wait_for(lambda: state.get().msg.base_twist.vx_mps > 0.1, 10.0, "base moving")
        wait_for(lambda: np.abs(state.get().msg.arm_dq_radps[[0, 6]]).max() > 0.1, 10.0, "arms moving")
        with dashboard_page(playwright_browser, stack["http_port"]) as page:
            page.wait_for_timeout(3000)  # let the first scene load settle
            page.evaluate(_RECORD_ESTOP_CLICK)
            box = page.get_by_role("button", name="E-STOP").bounding_box()
            assert box is not None
            armed.set()
            t_request = time.time()
            page.mouse.click(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
            wait_for(lambda: first_stop, 10.0, "robot in ESTOP with the base command at zero")
            click_ms = page.evaluate("() => window.__estopClickMs")
            assert click_ms is not None, "the page never saw the click"
            stop_ms = first_stop[0].header.t_wall_ns * 1e-6
            elapsed_ms = stop_ms - click_ms
            sent = estops.get()
            sent_ms = sent.msg.header.t_wall_ns * 1e-6 if sent is not None else float("nan")
            breakdown = (
                f"e-stop: page input delay {click_ms - t_request * 1e3:.0f} ms; click to EStop sent by the ui "
                f"{sent_ms - click_ms:.1f} ms (ui); EStop sent to the robot's stopped state {stop_ms - sent_ms:.1f} ms "
                f"(robot); click to base stop {elapsed_ms:.1f} ms"
            )
            print(breakdown)
            assert 0.0 <= elapsed_ms <= 100.0, (
                f"base stopped {elapsed_ms:.0f} ms after the click (deadline 100 ms). {breakdown}"
            )
            # The base really stops: the measured (odometry) velocity goes to zero, not only the command.
            try:
                wait_for(
                    lambda: (
                        abs(state.get().msg.base_twist.vx_mps) < 0.01 and abs(state.get().msg.base_twist.vy_mps) < 0.01
                    ),
                    2.0,
                    "measured base velocity ~0",
                )
                # The arms hold: joint velocities settle near zero, and the pose stays put although the
                # commands keep swinging J1 (0.25 rad in 0.5 s if they were followed).
                wait_for(lambda: np.abs(state.get().msg.arm_dq_radps).max() < 0.05, 2.0, "arm joint velocities ~0")
            except AssertionError as exc:
                raise AssertionError(f"{exc}; last state {state.get().msg}; {breakdown}") from None
            q_a = np.asarray(state.get().msg.arm_q_rad)
            page.wait_for_timeout(500)
            last = state.get().msg
            assert np.abs(np.asarray(last.arm_q_rad) - q_a).max() < 0.01, f"arms moved after the e-stop; {breakdown}"
            assert np.abs(last.arm_dq_radps).max() < 0.05 and abs(last.base_twist.vx_mps) < 0.01
            # Commands keep coming, and the latched ESTOP ignores them.
            assert last.base_twist_applied.vx_mps == 0.0
            assert last.mode == "ESTOP"
    finally:
        stop_cmd.set()


@pytest.mark.slow
def test_pedal_toggle_in_the_browser_reaches_the_real_station(playwright_browser: Any, stack: dict[str, Any]) -> None:
    _need_service("tripilot.services.station.service")
    procs: list[Proc] = stack["procs"]
    procs.append(Proc("station", ["station", "--connect", stack["endpoint"]]))
    node: Node = stack["node"]
    status = node.latest(keys.CUE_STATUS, m.CueStatus)
    pedal = node.latest(keys.PEDAL_CUE, m.PedalCue)
    try:
        wait_for(lambda: status.get() is not None and pedal.get() is not None, 60.0, "cues from the station")
    except AssertionError:
        raise AssertionError(_dump(procs)) from None
    assert "pedal" in status.get().msg.channels_enabled
    with dashboard_page(playwright_browser, stack["http_port"]) as page:
        box = page.get_by_role("checkbox", name="Pedal")
        wait_for(lambda: box.is_checked(), 10.0, "pedal box mirrors the station (on)")
        box.click()
        wait_for(lambda: "pedal" not in status.get().msg.channels_enabled, 5.0, "CueStatus without pedal")
        wait_for(lambda: not pedal.get().msg.enabled, 5.0, "PedalCue disabled")
        box.click()
        wait_for(lambda: "pedal" in status.get().msg.channels_enabled, 5.0, "pedal back on")


@pytest.mark.slow
def test_virtual_operator_drives_the_simulated_base(playwright_browser: Any, stack: dict[str, Any]) -> None:
    """Browser -> ui (OperatorInput) -> station (simulated pedal, inverse pedal map) -> robot: the base moves."""
    _need_service("tripilot.services.station.service")
    procs: list[Proc] = stack["procs"]
    procs.append(Proc("station", ["station", "--connect", stack["endpoint"], "--set", "operator_source=dashboard"]))
    node: Node = stack["node"]
    state = node.latest(keys.ROBOT_STATE, m.RobotState)
    operator = node.latest(keys.OPERATOR_INPUT, m.OperatorInput)
    try:
        wait_for(lambda: state.get() is not None and state.get().msg.mode == "TELEOP", 60.0, "robot in TELEOP")
    except AssertionError:
        raise AssertionError(_dump(procs)) from None
    x0 = state.get().msg.base_pose.x_m
    with dashboard_page(playwright_browser, stack["http_port"]) as page:
        page.get_by_text("Operator", exact=True).click()
        page.get_by_role("checkbox", name="Drive from the browser").click()
        wait_for(lambda: operator.get() is not None, 10.0, "OperatorInput from the ui")
        vx = page.get_by_role("slider").first  # v_x: the Operator tab's first slider
        for _ in range(6):  # 6 steps of 0.05 m/s
            vx.press("ArrowRight")
        wait_for(lambda: abs(operator.get().msg.pedal_target_rad[0]) > 0.02, 10.0, "pedal target from v_x")
        try:
            wait_for(lambda: state.get().msg.base_twist.vx_mps > 0.1, 20.0, "the base driving forward")
            wait_for(lambda: state.get().msg.base_pose.x_m - x0 > 0.1, 20.0, "the base 10 cm further")
        except AssertionError:
            raise AssertionError(_dump(procs)) from None
        page.get_by_role("button", name="Stop base").click()
        wait_for(lambda: abs(state.get().msg.base_twist.vx_mps) < 0.02, 10.0, "the base stopped again")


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
    with dashboard_page(playwright_browser, dash_env[2], wire, size=(1600, 1000)) as page:
        yield page, wire


def test_page_shows_robot_and_panels(dash_page: tuple[Any, WireLog], dash_env: tuple[Any, Harness, int]) -> None:
    page, wire = dash_page
    dash = dash_env[0]
    for text in ("Cameras", "Plots", "Feedback channels", "Mode", "Left follower effort τ_fol [N·m]"):
        page.get_by_text(text, exact=True).first.wait_for(timeout=10_000)
    # The robot reached the page as batched primitives, and keeps moving there.
    created = wire.names("BatchedMeshesMessage")
    assert {"/base/robot/box", "/base/robot/cylinder"} <= created
    t0 = time.monotonic()
    page.wait_for_timeout(1500)
    assert len(wire.times("SceneNodeUpdateMessage", "/base/robot/cylinder", "batched_positions", since=t0)) > 5
    assert len(wire.times("SetPositionMessage", "/base", since=t0)) > 5
    assert len(wire.times("SceneNodeUpdateMessage", "/base/lidar", "points", since=t0)) >= 1
    # The view follows the driving base (on by default): the page's camera is moved, and it keeps its offset
    # from the base (the harness base drives 0.2 m/s, so it would drift 0.3 m in 1.5 s otherwise).
    assert dash.follow_box.value is True
    assert len(wire.times("SetCameraPositionMessage", "", since=t0)) >= 3

    def offset() -> np.ndarray:
        client = next(iter(dash.server.get_clients().values()))
        return np.asarray(client.camera.look_at)[:2] - np.asarray(dash.scene.base.position)[:2]

    o1 = offset()
    page.wait_for_timeout(1500)
    assert np.linalg.norm(offset() - o1) < 0.08
    # The status tab lists the services and streams.
    page.get_by_text("Status", exact=True).click()
    page.get_by_text("robot state", exact=True).wait_for(timeout=5_000)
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
    wait_for(lambda: len(h.log.estops) > n0, 3.0, "EStop at the robot")
    wait_for(lambda: "ESTOP" in h.log.mode_requests, 3.0, "ESTOP mode request")
    page.get_by_text("ESTOP", exact=True).first.wait_for(timeout=5_000)
    reset = page.get_by_role("button", name="Reset e-stop")
    reset.wait_for(timeout=5_000)
    reset.click()
    wait_for(lambda: h.mode == "HOLD", 3.0, "reset to HOLD")
    page.get_by_role("button", name="Teleop").click()
    wait_for(lambda: h.mode == "TELEOP", 3.0, "teleop again")


def test_pedal_toggle_shows_in_the_cue_stream(
    dash_page: tuple[Any, WireLog], dash_env: tuple[Any, Harness, int]
) -> None:
    dash, h, _ = dash_env
    page, _ = dash_page
    box = page.get_by_role("checkbox", name="Pedal")
    box.wait_for(timeout=5_000)
    assert box.is_checked()
    box.click()
    wait_for(lambda: h.channels["pedal"] is False, 3.0, "station got pedal off")
    wait_for(lambda: "pedal" not in dash.feeds.cue_status.get().msg.channels_enabled, 3.0, "CueStatus without pedal")
    wait_for(lambda: not dash.feeds.pedal_cue.get().msg.enabled, 3.0, "PedalCue disabled")
    page.get_by_text("Station: pedal off", exact=False).wait_for(timeout=5_000)
    box.click()
    wait_for(lambda: h.channels["pedal"] is True, 3.0, "station got pedal on")


def test_two_browsers_both_follow_the_robot(
    playwright_browser: Any, dash_page: tuple[Any, WireLog], dash_env: tuple[Any, Harness, int]
) -> None:
    first, wire0 = dash_page
    wire1 = WireLog()
    with dashboard_page(playwright_browser, dash_env[2], wire1):
        t0 = time.monotonic()
        first.wait_for_timeout(1500)
        for w in (wire0, wire1):
            assert len(w.times("SceneNodeUpdateMessage", "/base/robot/box", "batched_positions", since=t0)) > 5
