"""The ui service against a synthetic robot and station: what the dashboard shows and what its controls send.

:class:`Harness` stands in for the robot and station services: it publishes
every stream the dashboard reads, with the right types and rates, serves the
mode and channel queryables the way those services do (ESTOP latches until
RESET; a channel request answers the state applied), and records what the ui
sends. The browser tests and the ui benchmark reuse it.
"""

from __future__ import annotations

import argparse
import math
import threading
import time
import urllib.request
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest

from tests.conftest import free_port, page_served, wait_for
from tripilot.shared import keys
from tripilot.shared import messages as m
from tripilot.shared.transport import Node, ZenohConfig


def peer_cfg(listen_port: int | None = None, connect_port: int | None = None) -> ZenohConfig:
    return ZenohConfig(
        mode="peer",
        connect=(f"tcp/127.0.0.1:{connect_port}",) if connect_port else (),
        listen=(f"tcp/127.0.0.1:{listen_port}",) if listen_port else (),
        connect_timeout_s=10.0,
    )


@dataclass
class HarnessLog:
    estops: list[m.EStop] = field(default_factory=list)
    mode_requests: list[str] = field(default_factory=list)
    channel_requests: list[m.ChannelsRequest] = field(default_factory=list)
    operator: list[m.OperatorInput] = field(default_factory=list)
    estop_t_ns: list[int] = field(default_factory=list)


class Harness:
    """A synthetic robot and station on the network (two Nodes: 'robot' and 'station').

    The base drives a slow circle unless the mode is ESTOP or HOLD; ESTOP sets
    the base twist to zero at once (as the robot's safe stop does).
    """

    def __init__(
        self,
        zenoh_cfg: ZenohConfig,
        robot_id: str = "robot",
        *,
        cameras: bool = True,
        camera_size: tuple[int, int] = (160, 120),
        camera_hz: float = 15.0,
        rates_scale: float = 1.0,
    ) -> None:
        from tripilot.shared import description as desc

        self.desc = desc
        self.robot = Node("robot", robot_id, zenoh_cfg)
        self.station = Node("station", robot_id, zenoh_cfg)
        self.log = HarnessLog()
        self.mode = "TELEOP"
        self.channels = {"pedal": True, "force": True, "guidance": True}
        self.lock = threading.Lock()
        self.stop_ev = threading.Event()
        self.cameras = cameras
        self.camera_size = camera_size
        self.camera_hz = camera_hz
        self._encoded: dict[tuple[str, int], tuple[bytes, bytes]] = {}
        self.scale = rates_scale
        self.lidar_on = True
        self.t0 = time.monotonic()
        self.rng = np.random.default_rng(0)
        r, s = self.robot, self.station
        self.pub_state = r.publisher(keys.ROBOT_STATE)
        self.pub_lidar = r.publisher(keys.LIDAR_SCAN)
        self.pub_clear = r.publisher(keys.CLEARANCE)
        self.pub_cam = {
            (c, st): r.publisher(keys.CAMERA, camera=c, stream=st)
            for c in desc.CAMERA_NAMES
            for st in ("color", "depth")
        }
        self.pub_cmd = s.publisher(keys.COMMAND)
        self.pub_pedal = s.publisher(keys.PEDAL_CUE)
        self.pub_arm = s.publisher(keys.ARM_CUE)
        self.pub_guide = s.publisher(keys.GUIDANCE_CUE)
        self.pub_status = s.publisher(keys.CUE_STATUS)
        r.latest(keys.ESTOP, m.EStop, on_message=self._on_estop)
        s.latest(keys.OPERATOR_INPUT, m.OperatorInput, on_message=lambda rec: self.log.operator.append(rec.msg))
        r.queryable(keys.MODE.key(robot_id), m.ModeRequest, self._on_mode)
        s.queryable(keys.CHANNELS.key(robot_id), m.ChannelsRequest, self._on_channels)
        self.q = np.zeros(12)
        self.q[[1, 7]] = 0.6
        self.q[[2, 8]] = -0.9
        self.pose = [0.0, 0.0, 0.0]
        self.twist = m.Twist2D()
        self.published = {"state": 0, "lidar": 0, "camera": 0}
        #: The last published robot states by sequence number (tests check plots against the exact state).
        self.sent_states: dict[int, m.RobotState] = {}
        self._threads: list[threading.Thread] = []

    # -- queryables and subscribers (the way the robot and station answer) --------------

    def _on_estop(self, rec: Any) -> None:
        with self.lock:
            self.mode = "ESTOP"
            self.twist = m.Twist2D()
            self.log.estops.append(rec.msg)
            self.log.estop_t_ns.append(time.monotonic_ns())

    def _on_mode(self, req: m.ModeRequest) -> m.ModeReply:
        with self.lock:
            self.log.mode_requests.append(req.mode)
            ok, detail = True, ""
            if req.mode == "ESTOP":
                self.mode = "ESTOP"
                self.twist = m.Twist2D()
            elif req.mode == "RESET":
                if self.mode == "ESTOP":
                    self.mode = "HOLD"
            elif req.mode == "QUERY":
                pass
            elif self.mode == "ESTOP":
                ok, detail = False, "latched in ESTOP: send RESET first"
            else:
                self.mode = req.mode
            mode = self.mode
        return m.ModeReply(header=self.robot.header_stamper(m.ModeReply)(), ok=ok, mode=mode, detail=detail)  # type: ignore[arg-type]

    def _on_channels(self, req: m.ChannelsRequest) -> m.ChannelsReply:
        with self.lock:
            self.log.channel_requests.append(req)
            for name in ("pedal", "force", "guidance"):
                v = getattr(req, name)
                if v is not None:
                    self.channels[name] = v
            c = dict(self.channels)
        return m.ChannelsReply(header=self.station.header_stamper(m.ChannelsReply)(), **c)

    # -- publishers ---------------------------------------------------------------------

    def state_msg(self, t: float) -> m.RobotState:
        d = self.desc
        with self.lock:
            mode = self.mode
            moving = mode == "TELEOP"
            self.twist = m.Twist2D(vx_mps=0.2, wz_radps=0.2) if moving else m.Twist2D()
            tw = self.twist
        q = self.q.copy()
        q[0] = 0.3 * math.sin(0.5 * t)
        q[6] = -0.3 * math.sin(0.5 * t)
        tau = np.sin(np.arange(12) + t)
        return m.RobotState(
            header=self.pub_state.header(),
            backend="synthetic",
            mode=mode,  # type: ignore[arg-type]
            hold_reason="" if moving else "operator",
            watchdog_tripped=False,
            watchdog_events=0,
            watchdog_trip_age_ms=-1.0,
            command_age_ms=4.0,
            last_command_seq=int(t * 100),
            arm_joint_names=d.ARM_JOINT_NAMES,
            arm_q_rad=m.f64(q),
            arm_dq_radps=m.f64(np.zeros(12)),
            arm_tau_nm=m.f64(tau),
            arm_q_target_rad=m.f64(q),
            gripper_names=d.GRIPPER_NAMES,
            gripper_m=m.f64([0.03, 0.05]),
            gripper_effort_nm=m.f64([0.0, 0.0]),
            base_pose=m.Pose2D(x_m=self.pose[0], y_m=self.pose[1], yaw_rad=self.pose[2]),
            base_twist=tw,
            base_twist_applied=tw,
            clamps=m.ClampCounters(joint_velocity=3),
            bad_messages=0,
        )

    def lidar_msg(self) -> m.LidarScan:
        """A square room, 2 m from the lidar each way, and a dead sector (range 0) behind."""
        a = np.linspace(-math.pi, math.pi, 500, endpoint=False)
        r = 2.0 / np.maximum(np.abs(np.cos(a)), np.abs(np.sin(a)))
        r = np.round(r + self.rng.normal(0.0, 0.001, r.shape), 4)  # range noise: no two scans alike
        r[(a > 2.8) | (a < -2.8)] = 0.0
        mount = self.desc.ROBOT.lidar.mount
        return m.LidarScan(
            header=self.pub_lidar.header(),
            angles_rad=m.f64(a),
            ranges_m=m.f64(r),
            quality=np.where(r > 0, 47, 0).astype(np.uint8),
            mount=mount,
            range_min_m=0.05,
            range_max_m=12.0,
        )

    def clearance_msg(self, seq: int) -> m.ClearanceProfile:
        ang = (np.arange(360) + 0.5) * 2 * math.pi / 360 - math.pi
        clear = 0.3 + 0.5 * (1 + np.cos(ang)) / 2 + np.round(self.rng.normal(0.0, 0.002, ang.shape), 3)
        return m.ClearanceProfile(
            header=self.pub_clear.header(),
            scan_seq=seq,
            scan_t_mono_ns=time.monotonic_ns(),
            clearance_m=m.f64(clear),
            max_range_m=12.0,
            footprint=self.desc.ROBOT.base.footprint,
        )

    def camera_msgs(self, name: str) -> list[tuple[tuple[str, str], m.CameraFrame]]:
        from tripilot.services.ui.overlay import encode_color, encode_depth_mm

        w, h = self.camera_size
        fy = 0.5 * h / math.tan(math.radians(42.0) / 2)
        T = self.desc.T_base_camera(
            name, self.q[:6] if name == "left_wrist" else self.q[6:] if name == "right_wrist" else None
        )
        # A moving bar, so every frame differs as a real one does; 24 frames encoded once and cycled, so the
        # harness does not spend a camera's encoding CPU next to the processes it measures.
        k = self.published["camera"] % 24
        if (name, k) not in self._encoded:
            rgb = np.zeros((h, w, 3), np.uint8)
            rgb[..., 0] = np.linspace(0, 255, w, dtype=np.uint8)[None, :]
            rgb[..., 2] = 120
            bar = k * w // 24
            rgb[:, bar : bar + 4] = 255
            depth = np.full((h, w), 700, np.uint16)  # a wall 0.7 m in front
            depth[:, bar : bar + 4] = 650
            self._encoded[(name, k)] = (encode_color(rgb), encode_depth_mm(depth))
        color_data, depth_data = self._encoded[(name, k)]
        out = []
        t_ns = time.monotonic_ns()
        for stream, data, enc in (
            ("color", color_data, "jpeg"),
            ("depth", depth_data, "zlib-u16-mm"),
        ):
            pub = self.pub_cam[(name, stream)]
            hdr = pub.header()
            hdr = m.Header(schema=hdr.schema, source=hdr.source, seq=hdr.seq, t_mono_ns=t_ns, t_wall_ns=hdr.t_wall_ns)
            out.append(
                (
                    (name, stream),
                    m.CameraFrame(
                        header=hdr,
                        camera=name,
                        stream=stream,
                        encoding=enc,
                        width=w,
                        height=h,  # type: ignore[arg-type]
                        fx_px=fy,
                        fy_px=fy,
                        cx_px=(w - 1) / 2,
                        cy_px=(h - 1) / 2,
                        T_base_camera=m.f64(T),
                        data=data,
                    ),
                )
            )
        return out

    def cue_msgs(self, t: float) -> list[tuple[Any, m.Message]]:
        with self.lock:
            ch = dict(self.channels)
        pq = np.array([0.1 * math.sin(t), 0.05, 0.0])
        centre = np.array([-0.1 if ch["pedal"] else 0.0, 0.0, 0.0])
        pedal = m.PedalCue(
            header=self.pub_pedal.header(),
            enabled=ch["pedal"],
            stale=False,
            form="threshold",
            direction_rad=0.0,
            clearance_m=0.45,
            weight_raw=0.5,
            weight_filtered=0.4,
            spring_centre_rad=m.f64(centre),
            resistance_nm=m.f64([-(1.5 + 0.5 * math.sin(3 * t)) if ch["pedal"] else 0.0, 0, 0]),
            guidance_nm=m.f64(np.zeros(3)),
            pedal_q_rad=m.f64(pq),
        )
        arm = m.ArmCue(
            header=self.pub_arm.header(),
            enabled=ch["force"],
            stale=False,
            arm_joint_names=self.desc.ARM_JOINT_NAMES,
            tau_ff_nm=m.f64(0.5 * np.cos(np.arange(12) + t)),
            tau_residual_nm=m.f64(np.zeros(12)),
            gravity_leader_nm=m.f64(np.zeros(12)),
            clamped=np.zeros(12, dtype=bool),
        )
        guide = m.GuidanceCue(
            header=self.pub_guide.header(),
            enabled=ch["guidance"],
            stale=False,
            arms=("left", "right"),
            manipulability=m.f64([0.02, 0.03]),
            m_hat=m.f64([0.3, 0.12]),
            ee_pos_m=m.f64([[0.4, 0.0, 0.2], [0.4, 0.0, 0.2]]),
            stretched=np.array([False, True]),
            active=np.array([False, True]),
            v_guide=m.f64([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]),
            base_twist_intent=m.Twist2D(vx_mps=0.03),
        )
        tw = m.Twist2D(vx_mps=0.2, wz_radps=0.2)
        cmd = m.WholeBodyCommand(
            header=self.pub_cmd.header(),
            base_twist=tw,
            base_twist_pedal=tw,
            base_twist_intent=m.Twist2D(),
            arm_joint_names=self.desc.ARM_JOINT_NAMES,
            arm_q_rad=m.f64(self.q),
            arm_dq_radps=m.f64(np.zeros(12)),
            gripper_names=self.desc.GRIPPER_NAMES,
            gripper_m=m.f64([0.03, 0.05]),
        )
        return [(self.pub_pedal, pedal), (self.pub_arm, arm), (self.pub_guide, guide), (self.pub_cmd, cmd)]

    def status_msg(self) -> m.CueStatus:
        with self.lock:
            on = tuple(n for n, v in self.channels.items() if v)
        ins = ("robot_state", "clearance", "leader")
        return m.CueStatus(
            header=self.pub_status.header(),
            inputs=ins,
            stale=np.array([False, False, True]),
            age_ms=m.f64([5.0, 40.0, 900.0]),
            budget_ms=m.f64([50.0, 300.0, 50.0]),
            stale_events=np.array([0, 0, 2], dtype=np.int64),
            channels_enabled=on,
        )

    def _loop(self, hz: float, body: Any) -> None:
        from tripilot.shared.loop import RateLoop

        RateLoop(f"harness-{hz:g}Hz", hz * self.scale, warn_overruns=False).run(
            lambda now: body(now - self.t0), self.stop_ev
        )

    def _state_body(self, t: float) -> None:
        dt = 0.01 / self.scale
        with self.lock:
            tw = self.twist
        c, s = math.cos(self.pose[2]), math.sin(self.pose[2])
        self.pose[0] += (c * tw.vx_mps - s * tw.vy_mps) * dt
        self.pose[1] += (s * tw.vx_mps + c * tw.vy_mps) * dt
        self.pose[2] += tw.wz_radps * dt
        msg = self.state_msg(t)
        self.pub_state.put(msg)
        self.sent_states[msg.header.seq] = msg
        self.sent_states.pop(msg.header.seq - 2000, None)
        self.published["state"] += 1

    def _lidar_body(self, _t: float) -> None:
        if not self.lidar_on:
            return
        scan = self.lidar_msg()
        self.pub_lidar.put(scan)
        self.pub_clear.put(self.clearance_msg(scan.header.seq))
        self.pub_status.put(self.status_msg())
        self.published["lidar"] += 1

    def _cue_body(self, t: float) -> None:
        for pub, msg in self.cue_msgs(t):
            pub.put(msg)

    def _camera_body(self, _t: float) -> None:
        for name in self.desc.CAMERA_NAMES:
            for key, frame in self.camera_msgs(name):
                self.pub_cam[key].put(frame)
        self.published["camera"] += 1

    def start(self) -> Harness:
        bodies = [(100.0, self._state_body), (10.0, self._lidar_body), (50.0, self._cue_body)]
        if self.cameras:
            bodies.append((self.camera_hz, self._camera_body))
        for hz, body in bodies:
            t = threading.Thread(target=self._loop, args=(hz, body), daemon=True)
            t.start()
            self._threads.append(t)
        return self

    def close(self) -> None:
        self.stop_ev.set()
        for t in self._threads:
            t.join(timeout=2.0)
        self.station.close()
        self.robot.close()


# --------------------------------------------------------------------------- fixtures


@dataclass
class Ev:
    """The parts of viser's GuiEvent the dashboard's callbacks read."""

    client_id: int | None
    target: Any = None
    client: Any = None


@dataclass
class UiUnderTest:
    dash: Any
    server: Any
    node: Node
    harness: Harness
    stop: threading.Event
    thread: threading.Thread
    port: int


def start_ui(
    zenoh_port: int, http_port: int, **ui_overrides: Any
) -> tuple[Any, Any, Node, threading.Event, threading.Thread]:
    import viser

    from tripilot.services.ui.config import UiConfig
    from tripilot.services.ui.dashboard import Dashboard
    from tripilot.shared.config import load

    cfg = load(UiConfig, None, {"port": http_port, **ui_overrides})
    node = Node("ui", "robot", peer_cfg(listen_port=zenoh_port))
    server = viser.ViserServer(host="127.0.0.1", port=http_port, verbose=False)
    stop = threading.Event()
    dash = Dashboard(server, node, cfg, stop)
    thread = threading.Thread(target=dash.run, daemon=True)
    thread.start()
    return dash, server, node, stop, thread


@pytest.fixture(scope="module")
def ui() -> Any:
    zport, hport = free_port(), free_port()
    dash, server, node, stop, thread = start_ui(zport, hport, **{"cameras.overlay_stride": 4})
    harness = Harness(peer_cfg(connect_port=zport)).start()
    u = UiUnderTest(dash, server, node, harness, stop, thread, hport)
    wait_for(lambda: dash.feeds.robot_state.get() is not None, 10.0, "robot state at the ui")
    yield u
    stop.set()
    thread.join(timeout=5)
    harness.close()
    dash.close()
    server.stop()
    node.close()


# --------------------------------------------------------------------------- tests


def test_page_is_served(ui: UiUnderTest) -> None:
    with urllib.request.urlopen(f"http://127.0.0.1:{ui.port}/", timeout=5) as resp:
        assert resp.status == 200
        assert b"<html" in resp.read(2000).lower()


def test_scene_follows_robot_state(ui: UiUnderTest) -> None:
    dash, h = ui.dash, ui.harness
    wait_for(lambda: dash.scene.updates["robot"] > 5 and dash.scene.updates["base"] > 5, 5.0, "scene updates")
    time.sleep(0.2)
    rec = dash.feeds.robot_state.get()
    assert rec is not None
    p = rec.msg.base_pose
    # The base frame is where odometry says (within the one tick of motion since).
    assert np.allclose(dash.scene.base.position[:2], (p.x_m, p.y_m), atol=0.02)
    # The robot geoms are posed by FK of the received joints: the left TCP site matches the shared arm model.
    kin = dash.scene.kin
    tcp = kin.site_pose("left_tcp")
    assert tcp is not None
    hand = dash._hands["left"].pos_m
    assert np.linalg.norm(tcp[0] - hand) < 0.02
    # Batched meshes were sent at the robot's pose: one instance per drawn primitive.
    n = sum(len(g.geom_ids) for g in dash.scene.groups)
    assert sum(len(hd.batched_positions) for hd in dash.scene.robot_handles) == n
    assert h.published["state"] > 0


def test_lidar_points_and_clearance_ring(ui: UiUnderTest) -> None:
    dash = ui.dash
    wait_for(lambda: dash.scene.updates["lidar"] > 0 and dash.scene.updates["clearance"] > 0, 5.0, "lidar drawn")
    pts = np.asarray(dash.scene.lidar.points, dtype=np.float64)
    scan = dash.feeds.lidar.get()
    assert scan is not None
    valid = int(np.count_nonzero(scan.msg.ranges_m > 0))
    assert pts.shape == (valid, 3)
    # The room is a square 2 m from the lidar each way: every point lies on it, in the base frame.
    mount = scan.msg.mount
    rel = pts[:, :2] - (mount.x_m, mount.y_m)
    assert np.allclose(np.max(np.abs(rel), axis=1), 2.0, atol=6e-3)
    ring = np.asarray(dash.scene.ring.points)
    assert ring.shape == (360, 2, 3)
    # Straight ahead the ring is the footprint's front plus the clearance there.
    fp = ui.harness.desc.ROBOT.base.footprint
    front = ring[180, 0]
    assert front[0] == pytest.approx(fp.x_max_m + 0.3 + 0.5 * (1 + math.cos(math.pi / 360)) / 2, abs=0.015)


def test_status_shows_mode_presence_channels_and_counters(ui: UiUnderTest) -> None:
    dash = ui.dash
    wait_for(lambda: "station" in dash.status_html.content and "robot" in dash.status_html.content, 5.0, "status")
    wait_for(lambda: dash.stats.snapshot().get("robot") is not None, 8.0, "stats of the robot")
    time.sleep(1.0)
    html = dash.status_html.content
    assert "TELEOP" in html
    assert "joint_velocity 3" in html  # clamp counter from RobotState.clamps
    assert "pedal on" in html and "guidance on" in html
    assert "leader" in html and "STALE" in html  # CueStatus's stale input, highlighted
    statuses = {s.name: s for s in dash.feeds.status()}
    assert not statuses["robot state"].stale and statuses["robot state"].rate_hz > 50
    # Nobody drives: the optional operator stream is "unused", not an alarm; a missing camera would be one.
    assert not statuses["operator input"].stale and statuses["operator input"].age_ms is None
    assert "unused" in html


def test_stale_stream_is_highlighted(ui: UiUnderTest) -> None:
    dash, h = ui.dash, ui.harness
    h.lidar_on = False
    try:
        wait_for(lambda: {s.name: s for s in dash.feeds.status()}["lidar scan"].stale, 3.0, "lidar goes stale")
        wait_for(
            lambda: 'color:#c62828;font-weight:600;">lidar scan' in dash.status_html.content,
            3.0,
            "stale lidar shown red",
        )
    finally:
        h.lidar_on = True
    wait_for(lambda: not {s.name: s for s in dash.feeds.status()}["lidar scan"].stale, 3.0, "lidar fresh again")


def test_plots_sample_the_streams(ui: UiUnderTest) -> None:
    dash, h = ui.dash, ui.harness
    wait_for(lambda: all(len(b) > 3 for b in dash.plots.buffers), 5.0, "plot samples")
    # Read the newest sample and the message it came from in one scene tick's gap (the loop holds this lock).
    with dash._busy_lock:
        got = dash.plots.buffers[0].last()
        src = dash.plots.sampled(0)
    assert got is not None and src is not None
    t_s, last = got
    assert last.shape == (6,)
    # The sample is exactly the left follower efforts of a state the robot sent, stamped with that state's
    # arrival at the ui (so no tolerance depends on how loaded the host is).
    sent = h.sent_states.get(src.msg.header.seq)
    assert sent is not None and sent.header.source == src.msg.header.source
    assert np.array_equal(last, np.asarray(sent.arm_tau_nm[:6]))
    assert t_s == pytest.approx(src.t_recv_ns * 1e-9, abs=1e-6)
    assert src.t_recv_ns >= sent.header.t_mono_ns  # one host: it arrived after it was sent
    man = dash.plots.latest(6)
    assert man is not None and man[0] == pytest.approx(0.3) and man[2] == pytest.approx(dash.colours.m_min)
    handle = dash.plots.handles[0]
    wait_for(lambda: len(handle.data[0]) > 3, 3.0, "plot redrawn")
    assert handle.data[0].max() <= 0.0 and handle.data[0].min() >= -dash.cfg.plot_window_s


def test_camera_panels_show_frames_with_overlay(ui: UiUnderTest) -> None:
    from tripilot.services.ui import overlay as ov

    dash = ui.dash
    wait_for(lambda: dash.cameras.overlays_done >= 3, 10.0, "camera overlays")
    view = dash.cameras.views["head"]
    shown = wait_for(
        lambda: view.shown if view.shown is not None and view.shown.depth is not None else None,
        5.0,
        "a head frame blended with its depth",
    )
    assert shown.image.shape == (120, 160, 3)
    # The harness publishes a capture's colour and depth together: each colour frame gets its own depth.
    assert shown.pairing == "matched" and shown.depth.header.seq == shown.frame.header.seq
    # The overlay really blends: the wall 0.7 m in front of the head camera is in both arms' reach, so most
    # pixels differ from the decoded colour frame, and exactly as the overlay maths says they should.
    raw = ov.decode_color(shown.frame)
    changed = np.abs(shown.image.astype(np.int16) - raw.astype(np.int16)).max(axis=-1) > 10
    assert changed.mean() > 0.3
    depth_m = ov.decode_depth_mm(shown.depth).astype(np.float32) * np.float32(1e-3)
    want = ov.reach_overlay(
        raw,
        ov.Intrinsics.of(shown.frame),
        np.asarray(shown.frame.T_base_camera),
        depth_m,
        ov.Intrinsics.of(shown.depth),
        np.asarray(shown.depth.T_base_camera),
        dash.arms,
        alpha=dash.cameras.alpha,
        stride=dash.cfg.cameras.overlay_stride,
        colours=dash.colours,
    )
    assert np.array_equal(shown.image, want.image)
    # The caption carries the m̂ readout of that overlay.
    m_max = float(want.m_hat[want.arm >= 0].max())
    assert f"m̂ max {m_max:.2f}" in shown.caption and "head" in shown.caption
    wait_for(lambda: "m̂ max" in view.caption.content, 3.0, "caption with the m̂ readout")


def _colour_frame(seq: int, t_ns: int, w: int = 160, h: int = 120) -> m.CameraFrame:
    from tripilot.services.ui.overlay import encode_color

    rgb = np.full((h, w, 3), 90, np.uint8)
    return _frame("color", "jpeg", encode_color(rgb), seq, t_ns, w, h)


def _depth_frame(seq: int, t_ns: int, mm: int, w: int = 160, h: int = 120) -> m.CameraFrame:
    from tripilot.services.ui.overlay import encode_depth_mm

    return _frame("depth", "zlib-u16-mm", encode_depth_mm(np.full((h, w), mm, np.uint16)), seq, t_ns, w, h)


def _frame(stream: str, enc: str, data: bytes, seq: int, t_ns: int, w: int, h: int) -> m.CameraFrame:
    from tripilot.shared import description as desc

    f = 0.5 * h / math.tan(math.radians(42.0) / 2)
    return m.CameraFrame(
        header=m.Header(schema=1, source="robot@host:1", seq=seq, t_mono_ns=t_ns, t_wall_ns=t_ns),
        camera="head",
        stream=stream,  # type: ignore[arg-type]
        encoding=enc,  # type: ignore[arg-type]
        width=w,
        height=h,
        fx_px=f,
        fy_px=f,
        cx_px=(w - 1) / 2,
        cy_px=(h - 1) / 2,
        T_base_camera=m.f64(desc.T_base_camera("head")),
        data=data,
    )


class _OneLatest:
    """Stands in for a Latest subscriber: the newest received message, set by the test."""

    def __init__(self) -> None:
        self.rec: Any = None

    def get(self) -> Any:
        return self.rec


def test_each_colour_frame_waits_for_its_own_depth_then_falls_back() -> None:
    """Colour k is shown with depth k; if depth k is late the frame waits a tick, then takes an earlier one."""
    import types

    import viser

    from tripilot.services.ui.config import CameraPanelConfig
    from tripilot.services.ui.feeds import DepthBuffer
    from tripilot.services.ui.overlay import ArmField
    from tripilot.services.ui.panels import CameraPanels
    from tripilot.shared import description as desc
    from tripilot.shared.loop import Samples
    from tripilot.shared.transport import Received

    def everywhere(p: np.ndarray) -> np.ndarray:
        return np.full(p.shape[0], 0.6)

    def within(p: np.ndarray) -> np.ndarray:
        return np.linalg.norm(p, axis=1) <= 1.5

    box = (np.full(3, -1.5), np.full(3, 1.5))
    arms = [ArmField(s, np.asarray(desc.T_base_armbase(s)), everywhere, within, *box) for s in desc.SIDES]
    cfg = CameraPanelConfig(names=("head",), pair_window_ms=50.0, pair_wait_ms=60.0)
    color = _OneLatest()
    depth = DepthBuffer(8)
    feeds = types.SimpleNamespace(cameras={("head", "color"): color}, depth={"head": depth})
    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    try:
        from tripilot.services.ui.overlay import ReachColours

        panels = CameraPanels(server.gui, cfg, feeds, arms, ReachColours(), Samples())  # type: ignore[arg-type]
        view = panels.views["head"]
        ms = 1_000_000
        t0 = 10_000 * ms
        # Capture 4 came complete; capture 5's colour is here, its (larger, later) depth not yet.
        depth.add(Received(_depth_frame(4, t0, 700), t0))
        color.rec = Received(_colour_frame(5, t0 + 33 * ms), t0 + 34 * ms)
        panels.tick(t0 + 40 * ms)
        assert view.shown is None and panels.pairings["waited"] == 1  # not shown, not consumed
        depth.add(Received(_depth_frame(5, t0 + 33 * ms, 650), t0 + 38 * ms))
        panels.tick(t0 + 140 * ms)
        shown = view.shown
        assert shown is not None and shown.pairing == "matched" and shown.depth is not None
        assert shown.depth.header.seq == 5 and "m̂ max 0.60" in shown.caption
        panels.tick(t0 + 240 * ms)
        assert panels.frames_shown == 1  # a frame is shown once
        # Capture 6's depth never comes: one tick of waiting, then the nearest earlier depth (33 ms older).
        color.rec = Received(_colour_frame(6, t0 + 66 * ms), t0 + 250 * ms)
        panels.tick(t0 + 300 * ms)
        assert view.shown is shown
        panels.tick(t0 + 400 * ms)
        assert view.shown is not None and view.shown.pairing == "nearest earlier"
        assert view.shown.depth is not None and view.shown.depth.header.seq == 5
        assert "33 ms older" in view.shown.caption
        # Capture 9's depth never comes either, and every earlier one is more than 50 ms older: shown bare.
        color.rec = Received(_colour_frame(9, t0 + 166 * ms), t0 + 450 * ms)
        panels.tick(t0 + 500 * ms)
        panels.tick(t0 + 600 * ms)
        assert view.shown.pairing == "too old" and view.shown.depth is None
        assert "depth too old for this frame" in view.shown.caption
        assert np.array_equal(view.shown.image, np.asarray(view.image.image))
        assert panels.pairings["matched"] == 1 and panels.pairings["nearest earlier"] == 1
        # A depth frame of the same sequence from another capture (stamps far apart) is no match.
        assert depth.matching(_colour_frame(5, t0 + 500 * ms), 50 * ms) is None
    finally:
        server.stop()


def test_channel_toggle_reaches_the_station_and_shows(ui: UiUnderTest) -> None:
    dash, h = ui.dash, ui.harness
    box = dash.channel_boxes["pedal"]
    # A browser unticks the box: viser sets the value, then runs the callback with that client's id.
    box._impl.value = False
    dash._channel_callback("pedal")(Ev(client_id=7, target=box))
    assert h.log.channel_requests and h.log.channel_requests[-1].pedal is False
    assert h.channels["pedal"] is False
    wait_for(lambda: "pedal off" in dash.status_html.content, 5.0, "pedal off in the status")
    wait_for(lambda: not dash.feeds.pedal_cue.get().msg.enabled, 3.0, "cue stream says pedal off")
    dash.commander.set_channels(None, pedal=True)
    wait_for(lambda: dash.channel_boxes["pedal"].value is True, 5.0, "box follows the station back on")


def test_estop_sends_both_and_shows_reset(ui: UiUnderTest) -> None:
    dash, h = ui.dash, ui.harness
    n0 = len(h.log.estops)
    dash._on_estop(Ev(client_id=3))
    # The EStop is fire-and-forget (event QoS, its own subscriber at the robot): wait for it to land.
    wait_for(lambda: len(h.log.estops) > n0, 3.0, "EStop at the robot")
    assert "client 3" in h.log.estops[-1].reason
    assert h.log.mode_requests[-1] == "ESTOP"
    assert dash.commander.last_mode_reply is not None and dash.commander.last_mode_reply.mode == "ESTOP"
    wait_for(lambda: dash.reset_button.visible, 3.0, "reset button shown in ESTOP")
    wait_for(lambda: "ESTOP" in dash.mode_text.content, 3.0, "mode ESTOP shown")
    # TELEOP is refused while latched; RESET leaves ESTOP.
    res = dash.commander.set_mode(1, "TELEOP")
    assert not res.ok and "ESTOP" in res.text
    assert dash.commander.set_mode(1, "RESET").ok
    assert dash.commander.set_mode(1, "TELEOP").ok
    wait_for(lambda: not dash.reset_button.visible, 3.0, "reset button hidden again")


def test_mode_buttons_come_from_one_registry(ui: UiUnderTest) -> None:
    from tripilot.services.ui.controls import MODE_CHOICES, RECORDING_ACTIONS

    assert tuple(ui.dash.mode_buttons.options) == tuple(c.label for c in MODE_CHOICES.values())
    assert "POLICY" in MODE_CHOICES
    assert not RECORDING_ACTIONS  # no extra recording hooks: the recorder's own buttons only
    from tripilot.services.ui.controls import RECORDER_BUTTONS

    assert list(ui.dash.recording_buttons) == [b.label for b in RECORDER_BUTTONS.values()]


def test_recording_controls_drive_the_recorder_over_zenoh_and_take_a_nasa_tlx(ui: UiUnderTest, tmp_path) -> None:
    from tripilot.services.recorder.episode import read_attrs
    from tripilot.services.recorder.service import Recorder, RecorderServiceConfig, RecordingConfig
    from tripilot.services.recorder.synthetic import SyntheticStation
    from tripilot.services.ui.controls import RECORDER_BUTTONS
    from tripilot.shared.loop import RateLoop

    dash = ui.dash
    # The recorder and a command source share the harness's session (the harness has no commands of its own).
    session = ui.harness.robot.session
    rec_node = Node("recorder", "robot", ZenohConfig(), session=session)
    st_node = Node("commands", "robot", ZenohConfig(), session=session)
    station = SyntheticStation(st_node)
    cfg = RecorderServiceConfig(recording=RecordingConfig(dataset=str(tmp_path / "ds"), reset_s=30.0, cameras=()))
    recorder = Recorder(cfg, rec_node)
    stop = threading.Event()
    loop = RateLoop("recorder.test", 25.0, warn_overruns=False)

    def body(now: float) -> None:
        station.command_tick(now)
        recorder.tick(now)
        recorder.publish_status()

    th = threading.Thread(target=loop.run, args=(body, stop), daemon=True)
    th.start()
    browser = _Browser()
    press = lambda key: dash._recording_callback(dash.recorder.bind(RECORDER_BUTTONS[key]))(  # noqa: E731
        Ev(client_id=4, target=None, client=browser)
    )
    try:
        wait_for(lambda: "Ready" in dash.recording_text.content, 10.0, "recorder status in the dashboard")
        press("start")
        wait_for(lambda: "REC" in dash.recording_text.content, 10.0, "recording shown")
        time.sleep(1.0)
        press("stop_success")
        wait_for(lambda: "Reset" in dash.recording_text.content, 30.0, "reset countdown shown")
        assert "next episode in" in dash.recording_text.content
        press("start")  # refused during the reset phase: the browser is told why
        assert browser.notes and "reset phase" in browser.notes[-1][1]
        for k, slider in dash.tlx_sliders.items():
            slider._impl.value = 30.0 if k == "mental" else 60.0
        dash._on_tlx(Ev(client_id=4, target=None, client=browser))
        saved = sorted((tmp_path / "ds").glob("*.hdf5"))
        assert len(saved) == 1
        a = read_attrs(saved[0])
        assert a["success"] is True and a["nasa_tlx"]["mental"] == 30.0 and a["nasa_tlx"]["effort"] == 60.0
    finally:
        stop.set()
        th.join(5)
        recorder.close()
        st_node.close()
        rec_node.close()


def test_virtual_operator_publishes_ik_targets_and_pedal(ui: UiUnderTest) -> None:
    from tripilot.shared.feedback.pedal import PedalCueConfig, twist_to_pedal

    dash, h = ui.dash, ui.harness
    dash.drive_box._impl.value = True
    dash._on_drive(Ev(client_id=5, target=dash.drive_box))
    try:
        assert dash.operator.enabled
        wait_for(lambda: len(h.log.operator) > 3, 3.0, "operator input")
        first = h.log.operator[-1]
        rec = dash.feeds.robot_state.get()
        assert rec is not None
        # Seeded from the robot's joints: the targets start where the arms are (IK of FK is the identity here).
        assert np.allclose(first.arm_q_target_rad, h.log.operator[-1].arm_q_target_rad)
        assert np.abs(first.arm_q_target_rad - rec.msg.arm_q_rad).max() < 0.35  # q[0] moves slowly meanwhile
        # Drag the left hand 4 cm forward: IK puts the left arm's FK there; the right arm is unchanged.
        giz = dash.gizmos["left"]
        target = np.asarray(giz.position, dtype=np.float64) + np.array([0.04, 0.0, 0.0])
        giz.position = target
        dash._gizmo_callback("left")(Ev(client_id=5))
        t = dash.operator.target("left")
        assert t is not None and t.reachable
        pos, _ = dash.operator.ee_of("left", t.q_rad)
        assert np.linalg.norm(pos - target) < 2e-3
        n = len(h.log.operator)
        wait_for(lambda: len(h.log.operator) > n + 2, 3.0, "more operator input")
        assert np.allclose(h.log.operator[-1].arm_q_target_rad[:6], t.q_rad)
        # Base sliders become pedal targets through the inverse pedal map.
        dash.vx.value = 0.5
        dash.wz.value = -0.3
        wait_for(lambda: abs(h.log.operator[-1].pedal_target_rad[0]) > 0, 3.0, "pedal target")
        want = twist_to_pedal(m.Twist2D(vx_mps=0.5, wz_radps=-0.3), PedalCueConfig())
        time.sleep(0.1)
        assert np.allclose(h.log.operator[-1].pedal_target_rad, want)
        # E-stop zeroes the sliders too.
        dash._on_estop(Ev(client_id=5))
        assert dash.vx.value == 0.0 and dash.wz.value == 0.0
    finally:
        dash.drive_box._impl.value = False
        dash._on_drive(Ev(client_id=5, target=dash.drive_box))
        dash.commander.set_mode(None, "RESET")
        dash.commander.set_mode(None, "TELEOP")
    n = len(h.log.operator)
    time.sleep(0.3)
    assert len(h.log.operator) <= n + 1  # stopped publishing


def test_command_resistance_and_guidance_arrows(ui: UiUnderTest) -> None:
    """The arrows are the harness's command, pedal cue and guidance cue, and follow the channel toggles."""
    dash = ui.dash
    sc, k = dash.scene, dash.cfg.scene.arrow_scale_s
    shown = ("twist", "pedal", "yaw", "resistance", "guide_right")
    wait_for(lambda: all(sc.arrows[n].visible for n in shown), 5.0, "arrows drawn")
    with dash._busy_lock:  # one scene tick's state
        pts = {n: np.asarray(h.points, dtype=np.float64)[0] for n, h in sc.arrows.items()}
        vis = {n: bool(h.visible) for n, h in sc.arrows.items()}
        hand_right = dash._hands["right"].pos_m.copy()
    # Commanded twist (0.2 m/s, 0, 0.2 rad/s): forward from 0.35 m above the base centre, k metres per m/s.
    assert pts["twist"][0] == pytest.approx([0.0, 0.0, 0.35], abs=1e-6)
    assert pts["twist"][1] - pts["twist"][0] == pytest.approx([0.2 * k, 0.0, 0.0], abs=1e-6)
    assert pts["pedal"][1] - pts["pedal"][0] == pytest.approx([0.2 * k, 0.0, 0.0], abs=1e-6)
    assert pts["yaw"][1] - pts["yaw"][0] == pytest.approx([0.0, 0.45 * 0.2 * k, 0.0], abs=1e-6)
    assert not vis["intent"] and not vis["guide_left"]  # zero intent, zero guidance for the left arm
    # Pedal resistance: the cue's -(1.5 +- 0.5) N·m on x, drawn backwards at 0.2 m per N·m.
    res = pts["resistance"][1] - pts["resistance"][0]
    scale = dash.cfg.scene.torque_arrow_scale_m_per_nm
    assert -2.0 * scale - 1e-6 <= res[0] <= -1.0 * scale + 1e-6 and res[1:] == pytest.approx([0.0, 0.0], abs=1e-6)
    # Guidance for the right arm: a unit vector (+x, base frame) from the right hand, guidance_arrow_m long.
    assert pts["guide_right"][0] == pytest.approx(hand_right, abs=0.02)  # the hand moves slowly meanwhile
    g = pts["guide_right"][1] - pts["guide_right"][0]
    assert g == pytest.approx([dash.cfg.scene.guidance_arrow_m, 0.0, 0.0], abs=1e-6)
    # Switching a channel off on the station removes its arrow; back on, it returns.
    try:
        assert dash.commander.set_channels(None, pedal=False, guidance=False).ok
        wait_for(lambda: not sc.arrows["resistance"].visible, 3.0, "resistance arrow gone with pedal off")
        wait_for(lambda: not sc.arrows["guide_right"].visible, 3.0, "guidance arrow gone with guidance off")
    finally:
        dash.commander.set_channels(None, pedal=True, guidance=True)
    wait_for(lambda: sc.arrows["resistance"].visible and sc.arrows["guide_right"].visible, 3.0, "arrows back")
    # The View toggle hides every arrow.
    dash.show_arrows.value = False
    try:
        wait_for(lambda: not any(h.visible for h in sc.arrows.values()), 3.0, "arrows hidden")
    finally:
        dash.show_arrows.value = True


def test_odometry_trail_is_the_reported_base_path(ui: UiUnderTest) -> None:
    dash, h = ui.dash, ui.harness
    sc = dash.scene
    step = dash.cfg.scene.trail_step_m
    wait_for(lambda: sc.trail.visible and len(sc._trail_pts) >= 10, 10.0, "a trail of 10 points")
    with dash._busy_lock:
        segs = np.asarray(sc.trail.points, dtype=np.float64)
        base = np.asarray(sc.base.position, dtype=np.float64)
    assert segs.ndim == 3 and segs.shape[1:] == (2, 3)
    assert np.allclose(segs[1:, 0], segs[:-1, 1])  # one polyline: each segment starts where the last ended
    pts = np.concatenate([segs[:, 0], segs[-1:, 1]])
    assert np.linalg.norm(np.diff(pts[:, :2], axis=0), axis=1).min() >= step - 1e-6
    # Every recent trail point is a base pose the robot reported (float32 on the wire to the browser).
    sent = np.array([(s.base_pose.x_m, s.base_pose.y_m) for s in list(h.sent_states.values())])
    for p in pts[-10:]:
        assert np.min(np.linalg.norm(sent - p[:2], axis=1)) < 1e-5
    assert np.linalg.norm(pts[-1, :2] - base[:2]) < step + 0.01  # the newest point is at the base
    # The harness base turns (0.2 m/s, 0.2 rad/s): the trail bends, it is not a straight line.
    d = np.diff(pts[-10:, :2], axis=0)
    heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    assert heading[-1] - heading[0] > 0.01
    dash.show_trail.value = False
    try:
        assert not sc.trail.visible
    finally:
        dash.show_trail.value = True
    assert sc.trail.visible


def test_reachability_3d_view_toggle(ui: UiUnderTest) -> None:
    from tripilot.services.ui.overlay import colour_m_hat

    dash = ui.dash
    assert dash.arms, "the shipped manipulability field did not load"
    clouds = dash.scene.field_clouds
    assert all(not c[3].visible for c in clouds.values())  # off by default
    step = dash.cfg.scene.field_step_m
    try:
        dash.field_view.value = "volume"
        for arm in dash.arms:
            frame, pts, vals, cloud = clouds[arm.name]
            assert cloud.visible and len(pts) > 500
            assert np.asarray(cloud.points).shape == (len(pts), 3)
            assert np.array_equal(np.asarray(cloud.colors), colour_m_hat(vals, dash.colours))
            assert np.allclose(frame.position, arm.T_base_armbase[:3, 3])  # drawn at the arm's base
            assert vals.min() >= dash.cfg.scene.field_min
        dash.field_view.value = "slice"
        with dash._busy_lock:
            hands = dict(dash._hands)
        for arm in dash.arms:
            _, pts, vals, cloud = clouds[arm.name]
            z_hand = float(hands[arm.name].pos_m[2] - arm.T_base_armbase[2, 3])
            sl = np.asarray(cloud.points, dtype=np.float64)
            assert cloud.visible and 0 < len(sl) < len(pts)
            assert np.abs(sl[:, 2] - z_hand).max() <= step / 2 + 1e-6  # the layer at hand height
        dash.field_view.value = "off"
        assert all(not c[3].visible for c in clouds.values())
    finally:
        dash.field_view.value = "off"


def test_hands_show_their_m_hat(ui: UiUnderTest) -> None:
    from tripilot.services.ui.overlay import colour_m_hat
    from tripilot.shared import description as desc

    dash = ui.dash
    sc = dash.scene
    wait_for(lambda: all(sc.hands[s].visible and "m̂" in sc.hand_labels[s].text for s in desc.SIDES), 5.0, "labels")
    with dash._busy_lock:
        hands = dict(dash._hands)
        labels = {s: sc.hand_labels[s].text for s in desc.SIDES}
        colours = {s: tuple(int(c) for c in sc.hands[s].color) for s in desc.SIDES}
        # A copy: viser updates a node's position array in place at the next tick, after the lock is released.
        positions = {s: np.array(sc.hands[s].position, dtype=np.float64) for s in desc.SIDES}
    assert dash.field is not None
    for side in desc.SIDES:
        hand = hands[side]
        # m̂ of the field at the follower's TCP, in that arm's base frame.
        local = hand.pos_m - np.asarray(desc.T_base_armbase(side))[:3, 3]
        m_hat = float(dash.field.value(local.reshape(1, 3))[0])
        assert hand.m_hat == pytest.approx(m_hat, abs=1e-9)
        assert labels[side] == f"{side} m̂ {m_hat:.2f}"
        assert colours[side] == tuple(int(c) for c in colour_m_hat(np.array([m_hat]), dash.colours)[0])
        assert positions[side] == pytest.approx(hand.pos_m, abs=1e-6)


class _Browser:
    """The part of viser's ClientHandle the dashboard's refusals use: notifications."""

    def __init__(self) -> None:
        self.notes: list[tuple[str, str]] = []

    def add_notification(self, title: str, body: str, **_kw: Any) -> None:
        self.notes.append((title, body))


def test_a_denying_authorize_blocks_every_control_that_moves_the_robot(ui: UiUnderTest) -> None:
    from tripilot.services.ui import controls
    from tripilot.services.ui.controls import RecordingAction

    dash, h = ui.dash, ui.harness
    asked: list[tuple[int | None, str]] = []

    def deny_browsers(client_id: int | None, action: str) -> bool:
        asked.append((client_id, action))
        return client_id is None  # the service itself may act; no browser may

    browser = _Browser()
    ev = lambda target=None: Ev(client_id=9, target=target, client=browser)  # noqa: E731
    assert dash._seed_operator()  # hand targets exist (the service's own seeding)
    before = {side: dash.operator.target(side) for side in ("left", "right")}
    n_op, n_mode, n_chan = len(h.log.operator), len(h.log.mode_requests), len(h.log.channel_requests)
    previous = controls.set_authorizer(deny_browsers)
    try:
        # Drive from the browser: the box goes back off, nothing is published.
        dash.drive_box._impl.value = True
        dash._on_drive(ev(dash.drive_box))
        assert not dash.operator.enabled and dash.drive_box.value is False
        # A hand gizmo: the target does not move, the gizmo snaps back.
        giz = dash.gizmos["left"]
        giz.position = before["left"].pos_m + np.array([0.05, 0.0, 0.0])
        dash._gizmo_callback("left")(ev())
        assert dash.operator.target("left") is before["left"]
        assert np.allclose(giz.position, before["left"].pos_m)
        # The base sliders: the twist stays zero, the slider goes back.
        dash.vx._impl.value = 0.5
        dash._on_twist_slider(ev(dash.vx))
        assert dash.operator.twist.vx_mps == 0.0 and dash.vx.value == 0.0
        # A gripper slider.
        g0 = dash.operator.gripper(0)
        dash.grip[0]._impl.value = 0.06
        dash._gripper_callback(0)(ev(dash.grip[0]))
        assert dash.operator.gripper(0) == g0 and dash.grip[0].value == pytest.approx(g0)
        # "Hands to the robot's pose" leaves the targets alone.
        dash._on_reseed(ev())
        assert dash.operator.target("right") is before["right"]
        # Recording actions do not run.
        ran: list[int | None] = []
        action = RecordingAction("Start", lambda cid: ran.append(cid) or "recording")
        dash._recording_callback(action)(ev())
        assert not ran
        # Mode and channel requests never reach the robot or the station.
        dash._on_mode(ev(types_ns(value="Hold")))
        dash._channel_callback("pedal")(ev(types_ns(value=False)))
        assert len(h.log.mode_requests) == n_mode and len(h.log.channel_requests) == n_chan
        # Each refusal told the browser, and each went through authorize().
        assert len(browser.notes) == 8 and all(t == "Not done" for t, _ in browser.notes)
        assert all("not allowed" in b for _, b in browser.notes)
        assert {a for cid, a in asked if cid == 9} >= {
            "drive from the browser",
            "move the left hand target",
            "drive the base",
            "move gripper left_gripper",
            "put the hands to the robot's pose",
            "recording: Start",
            "mode HOLD",
        }
        time.sleep(0.2)
        assert len(h.log.operator) == n_op  # the virtual operator never published
        # E-stop is never refused.
        n_estop = len(h.log.estops)
        dash._on_estop(ev())
        wait_for(lambda: len(h.log.estops) > n_estop, 3.0, "EStop despite the policy")
    finally:
        controls.set_authorizer(previous)
        dash.commander.set_mode(None, "RESET")
        dash.commander.set_mode(None, "TELEOP")
    assert controls.authorize(9, "drive from the browser")  # the default allows again


def types_ns(**kw: Any) -> Any:
    import types

    return types.SimpleNamespace(**kw)


def test_status_shows_command_latency_measured_or_estimated() -> None:
    """Same host: the robot's publish-to-apply figures. Across hosts: half the ping round trip, labelled."""
    from tripilot.services.ui.panels import StatusSnapshot, status_html

    def stats(lat: dict[str, tuple[float, float, float, int]]) -> m.ServiceStats:
        return m.ServiceStats(
            header=m.Header(schema=1, source="robot@a:1", seq=1, t_mono_ns=0, t_wall_ns=0),
            service="robot",
            uptime_s=1.0,
            loops=(),
            bad_messages={},
            counters={},
            latencies_ms=lat,
        )

    def snap(lat: dict[str, tuple[float, float, float, int]], ping: dict[str, Any]) -> str:
        return status_html(
            StatusSnapshot(
                robot=None,
                robot_stale=True,
                streams=(),
                presence=(),
                stats={"robot": (0.0, stats(lat))},
                cue_status=None,
                cue_status_stale=True,
                ui_bad_messages={},
                expected=("robot", "station"),
                now_s=0.0,
                ping_one_way_ms=ping,
            )
        )

    same = snap({"command_apply_ms": (1.25, 3.5, 4.0, 900)}, {"robot": (0.11, 0.2, 40), "station": None})
    assert "command latency" in same and "p50 1.25 / p99 3.50 ms" in same and "measured" in same
    assert "robot ≈ 0.11 ms (p99 0.20)" in same and "station no echo yet" in same
    cross = snap({"command_handling_ms": (0.1, 0.2, 0.3, 50)}, {"robot": (2.4, 3.1, 40), "station": (1.6, 2.0, 40)})
    assert "not measured" in cross and "one-way estimate, half the ui's ping round trip" in cross
    assert "robot ≈ 2.40 ms (p99 3.10)" in cross and "station ≈ 1.60 ms (p99 2.00)" in cross


def test_pinger_measures_round_trips_to_robot_and_station(ui: UiUnderTest) -> None:
    dash = ui.dash
    p = dash.pinger
    assert set(p.services) == {"robot", "station"}
    wait_for(lambda: p.one_way_ms("robot") and p.one_way_ms("station"), 5.0, "ping echoes")
    for service in p.services:
        one_way = p.one_way_ms(service)
        assert one_way is not None
        p50_rtt = p.rtt_ms[service].percentiles(50)[0]
        assert one_way[0] == pytest.approx(p50_rtt / 2) and 0.0 < one_way[0] < 1000.0
    # Another pinger's echo (a benchmark's, sent at t = 1 ns) is not ours: it would read as a 3-hour round trip.
    foreign = types_ns(payload=types_ns(to_bytes=lambda: (0).to_bytes(8, "little") + p._REQUEST.pack(1, 1, 2)))
    p._echo_handler("robot")(foreign)
    assert p.rtt_ms["robot"].percentiles(100)[0] < 1e4
    wait_for(lambda: "robot ≈" in dash.status_html.content, 5.0, "estimate in the status panel")
    assert "command latency" in dash.status_html.content


class _Camera:
    def __init__(self, position: tuple[float, float, float], look_at: tuple[float, float, float]) -> None:
        self._p = np.asarray(position, dtype=np.float64)
        self.look_at = np.asarray(look_at, dtype=np.float64)

    @property
    def position(self) -> np.ndarray:
        return self._p

    @position.setter
    def position(self, value: np.ndarray) -> None:  # viser moves look_at with position
        value = np.asarray(value, dtype=np.float64)
        self.look_at = self.look_at + (value - self._p)
        self._p = value


def test_camera_follows_the_base(ui: UiUnderTest) -> None:
    from tripilot.services.ui.dashboard import CameraFollow

    assert ui.dash.follow_box.value is True  # on by default
    follow = CameraFollow(min_step_m=0.005)
    a = types_ns(camera=_Camera((-2.2, -1.6, 1.8), (0.3, 0.0, 0.6)))
    clients: dict[int, Any] = {1: a}
    assert follow.update((0.0, 0.0), clients) == 0  # first sight: its offset is taken, nothing moves
    assert follow.update((0.002, 0.0), clients) == 0  # below the step
    assert follow.update((1.0, 0.5), clients) == 1
    # The target keeps its offset from the base; the camera moved with it (same view direction and distance).
    assert a.camera.look_at == pytest.approx([1.3, 0.5, 0.6]) and a.camera.position == pytest.approx([-1.2, -1.1, 1.8])
    # The browser orbits (position moves, target stays) and its report crosses our next move: the target is
    # still put at base + offset, from whatever the browser last reported, and the orbit is kept.
    a.camera = _Camera((1.3, -2.5, 2.0), (1.3, 0.5, 0.6))
    stale = _Camera((1.3, -2.5, 2.0), (1.3, 0.5, 0.6))
    follow.update((2.0, 0.5), clients)
    a.camera = stale  # the report sent before our move arrived after it
    follow.update((2.1, 0.5), clients)
    assert a.camera.look_at == pytest.approx([2.4, 0.5, 0.6]) and a.camera.position == pytest.approx([2.4, -2.5, 2.0])
    # A second browser that joins later keeps its own view as its offset: nothing jumps.
    b = types_ns(camera=_Camera((0.0, -3.0, 2.0), (1.0, 0.5, 0.5)))
    clients[2] = b
    follow.update((2.1, 0.5), clients)
    assert b.camera.look_at == pytest.approx([1.0, 0.5, 0.5])
    follow.update((2.6, 0.5), clients)
    assert b.camera.look_at == pytest.approx([1.5, 0.5, 0.5]) and a.camera.look_at == pytest.approx([2.9, 0.5, 0.6])
    # Following off and on again: the offsets are the views as they are then (a pan made meanwhile is kept).
    a.camera.position = a.camera.position + np.array([0.0, 1.0, 0.0])  # the user pans 1 m
    follow.reset()
    follow.update((2.6, 0.5), clients)
    follow.update((3.6, 0.5), clients)
    assert a.camera.look_at == pytest.approx([3.9, 1.5, 0.6])
    del clients[1]
    follow.update((3.6, 0.5), clients)
    assert set(follow.offsets()) == {2}


def test_virtual_operator_targets_stay_where_the_robot_does_not_clamp() -> None:
    """From the folded rest pose (J2 and J3 on their limits) and with targets out of reach, what the virtual
    operator sends is inside the robot's clamp range, and "out of reach" says by how much."""
    from tripilot.services.robot.mujoco_backend import robot_spec
    from tripilot.services.robot.safety import CommandFilter, SafetyConfig
    from tripilot.services.ui.controls import VirtualOperator
    from tripilot.shared import description as desc

    vo = VirtualOperator(ik_iters=60, joint_margin_rad=0.03)
    hdr = m.Header(schema=1, source="ui@h:1", seq=1, t_mono_ns=0, t_wall_ns=0)
    robot = CommandFilter(robot_spec(), SafetyConfig())
    # A simulated follower at rest reads a few mrad past its J2/J3 limits.
    rest = np.tile([0.0, -0.0005, 0.0003, 0.0, 0.0, 0.0], 2)
    seeded = vo.seed_from_joints(rest, np.array([0.03, 0.09]))
    assert seeded["left"].at_limit == ("left_joint2", "left_joint3") and seeded["left"].reachable
    assert vo.gripper(1) == pytest.approx(desc.PIPER.gripper_max_m)
    sent = [np.asarray(vo.input(hdr).arm_q_target_rad)]
    p0 = {s: vo.target(s).pos_m.copy() for s in desc.SIDES}  # type: ignore[union-attr]
    R0 = {s: vo.target(s).R.copy() for s in desc.SIDES}  # type: ignore[union-attr]
    for k in range(40):  # a user dragging both hands about, well beyond what the folded arm can do
        t = k / 10
        off_l = np.array([0.3 * math.sin(t), 0.0, 0.2 * math.sin(1.7 * t)])
        off_r = np.array([0.0, 0.25 * math.sin(1.3 * t), -0.3 * math.sin(t)])
        vo.set_ee_target("left", p0["left"] + off_l, R0["left"])
        vo.set_ee_target("right", p0["right"] + off_r, R0["right"])
        sent.append(np.asarray(vo.input(hdr).arm_q_target_rad))
    q = np.array(sent)
    lo, hi = np.tile(desc.PIPER.q_min_rad, 2), np.tile(desc.PIPER.q_max_rad, 2)
    assert np.all(q >= lo + 0.03 - 1e-12) and np.all(q <= hi - 0.03 + 1e-12)
    for i, qi in enumerate(q):
        robot.arm(qi, 0.01 * i)
    assert robot.tally.joint_position == 0  # the robot never had to clamp a joint position
    # "Out of reach" is honest: it names the miss that forward kinematics of the sent joints really has.
    far = vo.set_ee_target("left", p0["left"] + np.array([1.0, 0.0, 0.0]), R0["left"])
    pos, _ = vo.ee_of("left", far.q_rad)
    assert not far.reachable and far.pos_err_m == pytest.approx(float(np.linalg.norm(pos - far.pos_m)), abs=1e-9)
    assert far.pos_err_m > 0.3 and f"out of reach** by {far.pos_err_m * 1e3:.0f} mm" in far.describe()
    # A target a few centimetres from the ready pose is reached, within the tolerance.
    vo.seed_from_joints(np.tile(desc.PIPER.q_ready_rad, 2))
    ready = vo.target("left")
    assert ready is not None
    near = vo.set_ee_target("left", ready.pos_m + np.array([0.04, 0.02, -0.03]), ready.R)
    assert near.reachable and near.pos_err_m < vo.reach_tol_m and near.describe() == "ok"
    pos, _ = vo.ee_of("left", near.q_rad)
    assert np.linalg.norm(pos - near.pos_m) < vo.reach_tol_m


def test_bad_payload_is_counted_and_shown(ui: UiUnderTest) -> None:
    dash, h = ui.dash, ui.harness
    raw = h.robot.session.declare_publisher(keys.ROBOT_STATE.key("robot"))
    try:
        raw.put(b"\x93not a message")
        wait_for(lambda: dash.node.bad_total > 0, 3.0, "bad message counted")
        wait_for(
            lambda: "ui bad messages</td><td" in dash.status_html.content and ">1</span>" in dash.status_html.content,
            3.0,
            "bad message shown",
        )
    finally:
        raw.undeclare()


def test_run_serves_and_stops_cleanly() -> None:
    """The service entry point the CLI calls: comes up, serves the page, returns 0 when stopped."""
    from tripilot.services.ui.service import UiServiceConfig, run
    from tripilot.shared.config import load

    zport, hport = free_port(), free_port()
    cfg = load(
        UiServiceConfig,
        None,
        {"zenoh.mode": "peer", "zenoh.connect": [], "zenoh.listen": [f"tcp/127.0.0.1:{zport}"], "ui.port": hport},
    )
    stop = threading.Event()
    result: list[int] = []
    t = threading.Thread(target=lambda: result.append(run(cfg, stop)), daemon=True)
    t.start()

    wait_for(lambda: page_served(hport), 20.0, "dashboard page")
    stop.set()
    t.join(timeout=10)
    assert result == [0]


def test_config_defaults_bind_loopback_and_cli_flags() -> None:
    import argparse

    from tripilot.services.ui.service import UiServiceConfig, add_arguments, overrides_from_args

    cfg = UiServiceConfig()
    assert cfg.ui.host == "127.0.0.1"
    p = argparse.ArgumentParser()
    add_arguments(p)
    args = p.parse_args(["--port", "9001", "--host", "0.0.0.0"])
    assert overrides_from_args(args) == {"ui.port": 9001, "ui.host": "0.0.0.0"}
    assert overrides_from_args(p.parse_args([])) == {}


def test_every_fires_at_its_rate_inside_a_faster_loop() -> None:
    from tripilot.shared.loop import Every  # the one sub-rate helper, as the dashboard uses it

    every = Every(10.0, slack_s=0.5 / 30.0)
    ticks = [k / 30.0 for k in range(300)]  # 10 s of a 30 Hz loop
    fired = sum(every.due(t) for t in ticks)
    assert fired == 100  # 10 Hz, not every fourth tick (7.5 Hz)


def test_page_is_up_while_the_router_is_not() -> None:
    """No router yet: the page already says what it waits for, and a stop still ends the service cleanly."""
    from tripilot.services.ui.service import UiServiceConfig, run
    from tripilot.shared.config import load

    hport = free_port()
    cfg = load(UiServiceConfig, None, {"zenoh.connect": [f"tcp/127.0.0.1:{free_port()}"], "ui.port": hport})
    stop = threading.Event()
    result: list[int] = []
    t = threading.Thread(target=lambda: result.append(run(cfg, stop)), daemon=True)
    t.start()

    try:
        wait_for(lambda: page_served(hport), 20.0, "dashboard page without a router")
    finally:
        stop.set()
        t.join(timeout=10)
    assert result == [0]


def test_a_busy_port_is_refused_with_a_clear_message_not_moved() -> None:
    """The README says open 8080: a dashboard that quietly took 8081 instead would be one nobody finds."""
    import socket

    from tripilot.services.ui.service import UiServiceConfig, run
    from tripilot.shared.config import load
    from tripilot.shared.errors import ConfigError

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        hport = taken.getsockname()[1]
        net = {"zenoh.connect": [f"tcp/127.0.0.1:{free_port()}"], "zenoh.connect_timeout_s": 2.0}
        cfg = load(UiServiceConfig, None, {**net, "ui.port": hport})
        with pytest.raises(ConfigError, match=rf"port {hport} on 127.0.0.1 is already in use.*--port {hport + 1}"):
            run(cfg, threading.Event())
        assert not page_served(hport + 1)  # nothing was started on the next port either


def test_the_router_shows_whatever_robot_id_it_announced_under() -> None:
    """`tripilot router` as the README starts it announces itself as robot id `robot`; it serves every robot, so
    a dashboard on `lab1` shows it up, with its stats, and a robot on another id is still not shown."""
    from tripilot.services.ui.feeds import Presence, StatsPoller
    from tripilot.shared.transport import open_session

    port = free_port()
    rcfg = ZenohConfig(mode="peer", connect=(), listen=(f"tcp/127.0.0.1:{port}",))
    session = open_session(rcfg, mode="router")
    router = Node("router", "robot", rcfg, session=session)  # what services/router.py runs
    client = ZenohConfig(connect=(f"tcp/127.0.0.1:{port}",), connect_timeout_s=10.0)
    ui = Node("ui", "lab1", client)
    other = Node("robot", "lab7", client)
    presence = Presence(ui, ("robot", "station"))
    poller = StatsPoller(ui, presence, 0.2, 1.0)
    try:
        poller.start()
        wait_for(lambda: "router" in presence.live_services(), 5.0, "the router shown up")
        rows = {e.service: e for e in presence.snapshot()}
        assert rows["router"].up and rows["router"].robot_id == "robot"
        assert not rows["robot"].up and not rows["station"].up  # lab7's robot is not ours
        wait_for(lambda: "router" in poller.snapshot(), 5.0, "the router's stats, asked under its own id")
        assert poller.snapshot()["router"][1].service == "router"
    finally:
        poller.close()
        for n in (other, ui, router):
            n.close()
        session.close()


def test_geometry_turns_geoms_into_posed_primitive_instances() -> None:
    """Box, cylinder, sphere, capsule (a cylinder and two end spheres) and mesh, posed from MuJoCo's kinematics."""
    import mujoco

    from tripilot.services.ui.geometry import RobotKinematics, build_groups, instance_poses

    xml = """
    <mujoco>
      <asset><mesh name="tet" vertex="0 0 0  1 0 0  0 1 0  0 0 1"/></asset>
      <worldbody>
        <geom name="floor" type="plane" size="5 5 0.1"/>
        <geom name="wall" type="box" pos="3 0 1" size="0.1 2 1"/>
        <body name="base" pos="0 0 0">
          <joint name="bx" type="slide" axis="1 0 0"/><joint name="by" type="slide" axis="0 1 0"/>
          <joint name="byaw" type="hinge" axis="0 0 1"/>
          <geom type="box" size="0.3 0.2 0.1" pos="0 0 0.1" rgba="1 0 0 1"/>
          <body name="link" pos="0 0 0.2">
            <joint name="j1" type="hinge" axis="0 0 1"/>
            <geom type="capsule" fromto="0 0 0 0.4 0 0" size="0.05" rgba="0 1 0 0.5"/>
            <geom type="cylinder" size="0.04 0.1" pos="0 0 0.1"/>
            <geom type="sphere" size="0.06" pos="0.4 0 0"/>
            <geom type="mesh" mesh="tet" pos="0.2 0 0"/>
            <body name="finger" pos="0.4 0 0"><joint name="f1" type="slide" axis="0 1 0" range="0 0.035"/>
              <geom type="box" size="0.01 0.01 0.02"/></body>
          </body>
        </body>
      </worldbody>
    </mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    kin = RobotKinematics(model, ["j1"], [["f1"]], ["bx", "by", "byaw"])
    assert len(kin.env_geoms) == 1  # the wall; the floor plane is drawn as a grid instead
    groups, meshes = build_groups(model, kin.robot_geoms)
    kinds = {g.kind: g for g in groups}
    assert len(kinds["box"].geom_ids) == 2 and len(kinds["cylinder"].geom_ids) == 2
    assert len(kinds["sphere"].geom_ids) == 3  # the sphere and the capsule's two ends
    assert len(meshes.geom_ids) == 1 and meshes.vertices[0].shape == (4, 3)
    kin.set_joints(np.array([math.pi / 2]), np.array([0.07]))
    # The capsule (from 0 to 0.4 m along the link's x) now points along base +y: its ends are at y = 0 and 0.4.
    pos, wxyz = instance_poses(kinds["sphere"], kin.xpos, kin.xmat)
    ends = sorted(pos[:, 1].round(3).tolist())
    assert ends[0] == pytest.approx(0.0, abs=1e-3) and ends[-1] == pytest.approx(0.4, abs=1e-3)
    assert np.allclose(np.linalg.norm(wxyz, axis=1), 1.0, atol=1e-6)
    # Unit primitives scale to the geoms: capsule shaft radius 0.05 and length 0.4, cylinder 0.04 and 0.2.
    scales = sorted(kinds["cylinder"].scales.astype(np.float64).round(4).tolist())
    assert scales == [[0.04, 0.04, 0.2], [0.05, 0.05, 0.4]]
    cap = int(np.argmin(np.abs(kinds["cylinder"].opacities - 0.5)))
    assert kinds["cylinder"].opacities[cap] == pytest.approx(0.5)
    # A 0.07 m stroke opens the finger by half of it (one finger per side), within its range.
    assert kin.data.qpos[kin.fingers[0][0].qpos_adr] == pytest.approx(0.035)
    # The base joints stay at zero: the robot is drawn in its base frame.
    assert np.allclose(kin.data.qpos[kin.base_qadr], 0.0)


def test_the_simulation_scene_is_drawn_static_geometry_only() -> None:
    """scene.environment (the ui's --scene, set by the demo) draws the room's walls and table, not loose objects."""
    import viser

    from tripilot.services.ui.config import SceneConfig
    from tripilot.services.ui.dashboard import load_kinematics
    from tripilot.services.ui.geometry import instance_poses
    from tripilot.services.ui.overlay import ReachColours
    from tripilot.services.ui.scene import DashboardScene
    from tripilot.services.ui.service import overrides_from_args
    from tripilot.shared import description as desc

    env = load_kinematics("room")
    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    try:
        sc = DashboardScene(
            server,
            SceneConfig(environment="room"),
            load_kinematics("empty"),
            env,
            (),
            desc.SIDES,
            lidar_z_m=0.3,
            footprint=desc.ROBOT.base.footprint,
            r_min_m=0.4,
            r_far_m=0.5,
            colours=ReachColours(),
        )
        boxes = next(g for g in sc.env_groups if g.kind == "box")
        handle = sc.env_handles[sc.env_groups.index(boxes)]
        pos, _ = instance_poses(boxes, env.xpos, env.xmat)
        assert np.allclose(np.asarray(handle.batched_positions), pos)
        r = desc.ROOM
        names = {env.model.geom(int(g)).name: i for i, g in enumerate(boxes.geom_ids)}
        top = pos[names["table_top"]]
        assert top == pytest.approx([0.5 * (r["table_x_min_m"] + r["table_x_max_m"]), 0.0, r["table_top_z_m"] - 0.015])
        assert {"room_wall_back", "room_wall_front", "room_wall_left", "room_wall_right", "box_a"} <= set(names)
        assert not {"cube", "block"} & set(names)  # loose objects move: not drawn where they started
    finally:
        server.stop()
    assert overrides_from_args(argparse.Namespace(scene="corridor"))["ui.scene.environment"] == "corridor"


def test_status_shows_the_leader_follower_deviation_and_what_to_do() -> None:
    import types

    from tripilot.services.ui.panels import deviation_html
    from tripilot.shared import description as desc

    def _robot_state(mode: str, arm_q_rad: np.ndarray) -> Any:
        return types.SimpleNamespace(mode=mode, arm_joint_names=desc.ARM_JOINT_NAMES, arm_q_rad=arm_q_rad)

    def _command(arm_q_rad: np.ndarray) -> Any:
        return types.SimpleNamespace(arm_joint_names=desc.ARM_JOINT_NAMES, arm_q_rad=arm_q_rad)

    q_fol = np.zeros(12)
    q_lead = np.zeros(12)
    q_lead[1] = 1.42  # left J2 at 'ready', the follower still at rest
    q_lead[7] = 0.3
    state = _robot_state(mode="HOLD", arm_q_rad=q_fol)
    cmd = _command(arm_q_rad=q_lead)
    out = deviation_html(state, cmd, 0.8)
    assert "J2 1.42" in out and "J2 0.30" in out
    assert out.count("#c62828") == 2  # left J2 in red, and the hint
    assert "move the leader arms to the follower" in out and "Hands to the robot" in out
    engaged = deviation_html(_robot_state(mode="TELEOP", arm_q_rad=q_fol), _command(arm_q_rad=q_fol), 0.8)
    assert "move the leader" not in engaged and "#c62828" not in engaged
    assert "no fresh leader command" in deviation_html(state, None, 0.8)
