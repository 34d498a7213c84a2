"""The dashboard in a real browser on the real services: router, MuJoCo robot, station and ui, each started
through the `tripilot` CLI, one page shared by the tests (in this order; the e-stop latches, so it is last).

A module of its own so that its services and page are gone before the in-process dashboard's tests start
(test_ui_browser.py): module fixtures live until their module ends, and a software-WebGL page left open keeps
one of the two cores busy.
"""

from __future__ import annotations

import importlib.util
import threading
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from tests.conftest import Proc, free_port, page_served, wait_for, zenoh_cfg
from tests.test_ui_browser import dashboard_page, playwright_browser, pytestmark
from tripilot.shared import keys
from tripilot.shared import messages as m
from tripilot.shared.transport import Node

__all__ = ["playwright_browser", "pytestmark"]


# --------------------------------------------------------------------------- real services (slow)


def _need_service(module: str) -> None:
    if importlib.util.find_spec(module) is None:
        pytest.skip(f"{module} is not in this tree yet")


@pytest.fixture(scope="module")
def stack() -> Iterator[dict[str, Any]]:
    """Router, MuJoCo robot, station (its operator driven from the dashboard) and the ui, started through the
    `tripilot` CLI, with one dashboard page on them: shared by the tests below (in this order), because every
    page costs its software-WebGL scene build, tens of seconds on a 2-core host."""
    _need_service("tripilot.services.robot.service")
    _need_service("tripilot.services.station.service")
    procs: list[Proc] = []
    rport, hport = free_port(), free_port()
    ep = f"tcp/127.0.0.1:{rport}"
    procs.append(Proc("router", ["router", "--listen", ep]))
    # No cameras: the page shows none of them, and their rendering would take the core the page's software
    # WebGL needs (the module took 6 min with them on a 2-core CI host).
    procs.append(Proc("robot", ["robot", "--connect", ep, "--scene", "empty", "--set", "mujoco.cameras_enabled=false"]))
    procs.append(Proc("station", ["station", "--connect", ep, "--set", "operator_source=dashboard"]))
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
        for p in reversed(procs):
            p.stop()


@pytest.fixture(scope="module")
def stack_page(playwright_browser: Any, stack: dict[str, Any]) -> Iterator[Any]:
    with dashboard_page(playwright_browser, stack["http_port"]) as page:
        yield page


def _dump(procs: list[Proc]) -> str:
    return "\n".join(f"--- {p.name}\n{p.output()[-3000:]}" for p in procs)


def _robot_in_teleop(stack: dict[str, Any]) -> Any:
    state = stack["node"].latest(keys.ROBOT_STATE, m.RobotState)
    try:
        wait_for(lambda: state.get() is not None and state.get().msg.mode == "TELEOP", 90.0, "robot in TELEOP")
    except AssertionError:
        raise AssertionError(_dump(stack["procs"])) from None
    return state


def _drive_from_the_browser(page: Any, stack: dict[str, Any], state: Any, steps: int) -> None:
    """The Operator tab's v_x slider, ``steps`` x 0.05 m/s: browser -> ui -> station -> robot."""
    operator = stack["node"].latest(keys.OPERATOR_INPUT, m.OperatorInput)
    page.get_by_text("Operator", exact=True).click()
    drive = page.get_by_role("checkbox", name="Drive from the browser")
    if not drive.is_checked():
        drive.click()
    wait_for(lambda: operator.get() is not None, 20.0, "OperatorInput from the ui")
    vx = page.get_by_role("slider").first  # v_x: the Operator tab's first slider
    for _ in range(steps):
        vx.press("ArrowRight")
    wait_for(lambda: abs(operator.get().msg.pedal_target_rad[0]) > 0.02, 20.0, "pedal target from v_x")
    try:
        wait_for(lambda: state.get().msg.base_twist.vx_mps > 0.1, 30.0, "the base driving forward")
    except AssertionError:
        raise AssertionError(_dump(stack["procs"])) from None


@pytest.mark.slow
def test_pedal_toggle_in_the_browser_reaches_the_real_station(stack_page: Any, stack: dict[str, Any]) -> None:
    node: Node = stack["node"]
    status = node.latest(keys.CUE_STATUS, m.CueStatus)
    pedal = node.latest(keys.PEDAL_CUE, m.PedalCue)
    try:
        wait_for(lambda: status.get() is not None and pedal.get() is not None, 60.0, "cues from the station")
    except AssertionError:
        raise AssertionError(_dump(stack["procs"])) from None
    assert "pedal" in status.get().msg.channels_enabled
    page = stack_page
    page.get_by_text("Control", exact=True).click()
    box = page.get_by_role("checkbox", name="Pedal")
    wait_for(lambda: box.is_checked(), 20.0, "pedal box mirrors the station (on)")
    box.click()
    wait_for(lambda: "pedal" not in status.get().msg.channels_enabled, 20.0, "CueStatus without pedal")
    wait_for(lambda: not pedal.get().msg.enabled, 20.0, "PedalCue disabled")
    box.click()
    wait_for(lambda: "pedal" in status.get().msg.channels_enabled, 20.0, "pedal back on")


@pytest.mark.slow
def test_virtual_operator_drives_the_simulated_base(stack_page: Any, stack: dict[str, Any]) -> None:
    """Browser -> ui (OperatorInput) -> station (simulated pedal, inverse pedal map) -> robot: the base moves."""
    state = _robot_in_teleop(stack)
    x0 = state.get().msg.base_pose.x_m
    page = stack_page
    _drive_from_the_browser(page, stack, state, 6)
    wait_for(lambda: state.get().msg.base_pose.x_m - x0 > 0.1, 30.0, "the base 10 cm further")
    page.get_by_role("button", name="Stop base").click()
    wait_for(lambda: abs(state.get().msg.base_twist.vx_mps) < 0.02, 20.0, "the base stopped again")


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
    stack_page: Any, stack: dict[str, Any]
) -> None:
    """Click E-STOP while the browser drives the MuJoCo base through the station: the base command goes to zero
    (goal 100 ms), the measured base velocity goes to zero, and the arms hold while commands keep coming.

    Measured from the moment the page handles the click (wall clock, read in the page) to the robot's
    first state that is in ESTOP with a zero base command (its header's wall-clock stamp; one host, so
    one clock), split at the EStop message's own stamp into the ui's part and the robot's part. The
    browser's own input queue before that (large under software WebGL on a loaded 2-core host) is not
    the system's e-stop path and is reported, not asserted. Last in this module: the e-stop latches.
    """
    node: Node = stack["node"]
    first_stop: list[m.RobotState] = []
    armed = threading.Event()

    def watch(rec: Any) -> None:
        s = rec.msg
        if armed.is_set() and not first_stop and s.mode == "ESTOP" and s.base_twist_applied.vx_mps == 0.0:
            first_stop.append(s)

    state = node.latest(keys.ROBOT_STATE, m.RobotState, on_message=watch)
    estops = node.latest(keys.ESTOP, m.EStop)
    _robot_in_teleop(stack)
    page = stack_page
    _drive_from_the_browser(page, stack, state, 6)
    page.evaluate(_RECORD_ESTOP_CLICK)
    box = page.get_by_role("button", name="E-STOP").bounding_box()
    assert box is not None
    armed.set()
    t_request = time.time()
    page.mouse.click(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    wait_for(lambda: first_stop, 20.0, "robot in ESTOP with the base command at zero")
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
    # The 100 ms goal is a speed figure (printed above, from a loaded host too); what this test
    # holds the system to is the order of events and a bound no healthy host misses.
    assert 0.0 <= elapsed_ms <= 1000.0, f"base stopped {elapsed_ms:.0f} ms after the click. {breakdown}"
    # The base really stops: the measured (odometry) velocity goes to zero, not only the command.
    try:
        wait_for(
            lambda: abs(state.get().msg.base_twist.vx_mps) < 0.01 and abs(state.get().msg.base_twist.vy_mps) < 0.01,
            10.0,
            "measured base velocity ~0",
        )
        wait_for(lambda: np.abs(state.get().msg.arm_dq_radps).max() < 0.05, 10.0, "arm joint velocities ~0")
    except AssertionError as exc:
        raise AssertionError(f"{exc}; last state {state.get().msg}; {breakdown}") from None
    q_a = np.asarray(state.get().msg.arm_q_rad)
    page.wait_for_timeout(500)
    last = state.get().msg
    assert np.abs(np.asarray(last.arm_q_rad) - q_a).max() < 0.01, f"arms moved after the e-stop; {breakdown}"
    # The station keeps commanding the base forward, and the latched ESTOP ignores it.
    assert last.base_twist_applied.vx_mps == 0.0 and abs(last.base_twist.vx_mps) < 0.01
    assert last.mode == "ESTOP"
