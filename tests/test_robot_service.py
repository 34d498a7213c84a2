"""The robot service as a process: camera streams, the carried-object box, mode requests, clean shutdown."""

from __future__ import annotations

import signal
import uuid

import numpy as np
import pytest

from tests.conftest import Proc, free_port, wait_for, zenoh_cfg
from tripilot.services.robot.service import decode_image
from tripilot.shared import description as desc
from tripilot.shared import keys
from tripilot.shared import messages as m
from tripilot.shared.transport import Node

pytestmark = pytest.mark.slow


@pytest.fixture
def robot(procs):
    rid = f"r{uuid.uuid4().hex[:8]}"
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    procs.append(Proc("router", ["router", "--listen", ep, "--robot-id", rid]))
    proc = Proc(
        "robot",
        [
            "robot",
            "--connect",
            ep,
            "--robot-id",
            rid,
            "--scene",
            "corridor",
            "--set",
            "mujoco.camera_width=160",
            "--set",
            "mujoco.camera_height=120",
            "--set",
            "rates.camera_hz=10",
        ],
    )
    procs.append(proc)
    node = Node("test", rid, zenoh_cfg(port))
    yield rid, node, proc
    node.close()


def test_camera_frames_arrive_as_jpeg_and_lossless_depth(robot):
    _, node, _ = robot
    color = node.latest(keys.CAMERA, m.CameraFrame, camera="head", stream="color")
    depth = node.latest(keys.CAMERA, m.CameraFrame, camera="head", stream="depth")
    wrist = node.latest(keys.CAMERA, m.CameraFrame, camera="left_wrist", stream="depth")
    wait_for(lambda: color.get() and depth.get() and wrist.get(), 60, "camera frames")
    c, d = color.get().msg, depth.get().msg
    assert c.encoding == "jpeg" and c.data[:2] == b"\xff\xd8"
    img = decode_image(c)
    assert img.shape == (120, 160, 3) and img.dtype == np.uint8
    dm = decode_image(d)
    assert d.encoding == "zlib-u16-mm" and dm.shape == (120, 160) and dm.dtype == np.uint16
    valid = dm[dm > 0]
    assert valid.size > 0.5 * dm.size and 100 < np.median(valid) < 12000, "depth in millimetres"
    assert np.allclose(c.T_base_camera[3], [0, 0, 0, 1]) and c.fx_px > 0


def test_the_carried_box_blocks_the_clearance_ahead_and_can_be_cleared(robot):
    rid, node, _ = robot
    prof = node.latest(keys.CLEARANCE, m.ClearanceProfile)
    wait_for(prof.get, 60, "clearance profile")
    # Toward the left side wall (y = 1 m): the footprint's left edge is 0.75 m from it.
    left = int(np.argmin(np.abs(prof.get().msg.bin_angles_rad() - np.pi / 2)))
    before = float(prof.get().msg.clearance_m[left])
    fp = desc.ROBOT.base.footprint
    assert before == pytest.approx(desc.CORRIDOR["side_wall_y_m"] - fp.y_max_m, abs=0.05)
    # A carried bar sticking out 0.3 m past the left edge (NarrowTransport).
    box = m.Box2D(x_min_m=0.0, x_max_m=fp.x_max_m, y_min_m=-0.3, y_max_m=fp.y_max_m + 0.3)
    reply = node.request(keys.CARRY.key(rid), m.CarryRequest(header=m.Stamper("t")(), box=box), m.CarryRequest)
    assert reply.box == box
    wait_for(lambda: prof.get().msg.carried_box == box, 5, "profile made with the box")
    after = float(prof.get().msg.clearance_m[left])
    assert after == pytest.approx(before - 0.3, abs=0.05)
    node.request(keys.CARRY.key(rid), m.CarryRequest(header=m.Stamper("t")(), box=None), m.CarryRequest)
    wait_for(lambda: prof.get().msg.carried_box is None, 5, "box cleared")


def test_mode_requests_estop_latches_and_reset(robot):
    rid, node, _ = robot
    state = node.latest(keys.ROBOT_STATE, m.RobotState)
    wait_for(state.get, 60, "state")

    def ask(mode: str) -> m.ModeReply:
        return node.request(keys.MODE.key(rid), m.ModeRequest(header=m.Stamper("t")(), mode=mode), m.ModeReply)

    assert ask("QUERY").mode == "HOLD"
    refused = ask("POLICY")
    assert not refused.ok and "no fresh policy chunks" in refused.detail and refused.mode == "HOLD"
    assert ask("ESTOP").mode == "ESTOP"
    refused = ask("TELEOP")
    assert not refused.ok and "RESET" in refused.detail
    wait_for(lambda: state.get().msg.mode == "ESTOP", 5, "state shows ESTOP")
    assert ask("RESET").mode == "HOLD"
    # A fire-and-forget EStop message from any process latches too.
    pub = node.publisher(keys.ESTOP)
    pub.put(m.EStop(header=pub.header(), reason="test button"))
    wait_for(lambda: state.get().msg.mode == "ESTOP", 5, "EStop message latches")


def test_sigterm_shuts_down_cleanly(robot):
    _, node, proc = robot
    state = node.latest(keys.ROBOT_STATE, m.RobotState)
    wait_for(state.get, 60, "state")
    assert proc.stop(signal.SIGTERM) == 0
    out = proc.output()
    assert "robot: stopped" in out and "Traceback" not in out
    # Once at start-up (HOLD), once more on the way out, before the summary: base zero, arms holding.
    safe = "safe stop (base zero, arms holding)"
    assert out.count(safe) >= 2 and out.rindex(safe) < out.rindex("commands received"), out[-2000:]
