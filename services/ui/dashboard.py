"""The dashboard: GUI layout, control callbacks, and the fixed-rate loops that feed the browsers.

Threads:

* ``ui-scene`` (``rates.scene_hz``): robot pose, arrows, hands; lidar and
  clearance when a new scan came (at most ``rates.lidar_max_hz``); plot samples and
  redraws; the status panel. It reads only latest values, so its cost does not
  depend on the rates of the streams.
* ``ui-camera`` (``rates.camera_hz``): decode, overlay, push images.
* ``ui-operator`` (``rates.operator_hz``): the virtual operator's OperatorInput,
  only while a browser drives.
* ``ui-stats`` and ``ui-ping``: service stats, and raw pings to the robot and
  the station (the status panel's command latency estimate across hosts).
* viser's callback threads: control requests (blocking queryable round trips
  are fine there; they never hold up the loops). Each one that moves the robot
  asks :func:`~tripilot.services.ui.controls.authorize` first.

Every browser sees the same scene and the same GUI state (server-level
handles), so a second browser costs viser one more websocket, not more work here.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any

import mujoco
import numpy as np
import viser

from tripilot.shared import description as desc
from tripilot.shared import keys
from tripilot.shared import messages as m
from tripilot.shared.dynamics import ArmModel
from tripilot.shared.errors import ConfigError
from tripilot.shared.feedback.field import ManipulabilityField
from tripilot.shared.feedback.pedal import pedal_to_twist
from tripilot.shared.loop import Every, RateLoop
from tripilot.shared.transport import Node

from .config import UiConfig
from .controls import (
    CHANNELS,
    MODE_CHOICES,
    RECORDER_BUTTONS,
    RECORDING_ACTIONS,
    Commander,
    ControlResult,
    NotAuthorizedError,
    RecorderCommander,
    RecorderRefusedError,
    RecordingAction,
    VirtualOperator,
    authorize,
    recorder_markdown,
    require,
)
from .feeds import Feeds, Pinger, Presence, StatsPoller
from .geometry import RobotKinematics
from .overlay import ArmField, FieldFn, FieldGrid, ReachColours
from .panels import CameraPanels, StatusSnapshot, status_html
from .plots import Plots, default_plots
from .scene import DashboardScene, HandState

log = logging.getLogger(__name__)

#: NASA-TLX subscales as the questionnaire names them (the paper's tab:nasa_tlx), with the question asked.
TLX_LABELS = {
    "mental": "Mental demand",
    "physical": "Physical demand",
    "temporal": "Temporal demand",
    "performance": "Performance",
    "effort": "Effort",
    "frustration": "Frustration",
}
TLX_HINTS = {
    "mental": "How mentally demanding was the task? (0 very low, 100 very high)",
    "physical": "How physically demanding was the task?",
    "temporal": "How hurried or rushed was the pace of the task?",
    "performance": "How successful were you? (0 perfect, 100 failure)",
    "effort": "How hard did you have to work to reach your level of performance?",
    "frustration": "How insecure, discouraged, irritated, stressed and annoyed were you?",
}

FIELD_VIEWS = ("off", "slice", "volume")


def batched_field(field: ManipulabilityField) -> FieldFn:
    """m̂ for many points at once (arm base frame), from the field's batched evaluation."""

    def fn(points: np.ndarray) -> np.ndarray:
        return np.asarray(field.value(np.asarray(points, dtype=np.float64)), dtype=np.float64).reshape(-1)

    return fn


def reach_arms(field: ManipulabilityField, cache_step_m: float) -> tuple[ArmField, ...]:
    """Both arms for the reachability views: m̂ cached on a grid over the reach, reach from the artifact's mask.

    What is reachable is the artifact's reached-voxel mask, exactly; m̂ only colours what is reachable (the
    smooth network says nothing trustworthy outside the sampled workspace).
    """
    lo, hi = field.reach_bounds_m()
    t0 = time.perf_counter()
    fn = FieldGrid(batched_field(field), lo, hi, cache_step_m)
    log.info(
        "m̂ cache: %s grid points at %.3f m in %.2f s", "x".join(map(str, fn.shape)), fn.step_m, time.perf_counter() - t0
    )
    return tuple(
        ArmField(side, np.asarray(desc.T_base_armbase(side), dtype=np.float64), fn, field.reachable, lo, hi)
        for side in desc.SIDES
    )


def finger_joint_names() -> list[tuple[str, ...]]:
    return [tuple(desc.prefixed(side, f) for f in desc.FINGER_JOINTS) for side in desc.SIDES]


def load_kinematics(scene: str) -> RobotKinematics:
    model = mujoco.MjModel.from_xml_string(desc.robot_mjcf(scene))
    return RobotKinematics(model, desc.ARM_JOINT_NAMES, finger_joint_names(), desc.BASE_JOINT_NAMES)


class CameraFollow:
    """Keeps each browser's camera target at a fixed offset from the base as it drives.

    The target (look-at point) is put back at ``base + offset`` and the camera moves with it, so
    the view's direction and distance (the user's orbit and zoom) are kept; turning the view with
    the robot's yaw would spin the world under the user. The offset is taken from the browser's
    own view when following starts (connect, or the toggle turned on), so nothing jumps; panning
    while following is undone, so pan with following off. Every move is computed from the camera
    state the browser last reported, as an absolute target: a report that crosses one of our
    moves in flight costs one tick, never an accumulating drift.

    The dashboard calls :meth:`update` on viser's event loop: a client's camera setter queues a
    message on that client's buffer, which is not safe from another thread (viser 1.1 pulses an
    asyncio event from the calling thread; from the scene thread that raced the loop and raised
    "deque mutated during iteration").
    """

    def __init__(self, min_step_m: float = 0.005) -> None:
        self.min_step_m = min_step_m
        self._lock = threading.Lock()
        self._offset: dict[int, tuple[float, float]] = {}
        self.moves = 0

    def anchor(self, client_id: int, offset_xy: tuple[float, float]) -> None:
        """Follow this browser with its target ``offset_xy`` from the base."""
        with self._lock:
            self._offset[client_id] = offset_xy

    def reset(self) -> None:
        """Take every browser's offset afresh from its view at the next update."""
        with self._lock:
            self._offset.clear()

    def offsets(self) -> dict[int, tuple[float, float]]:
        with self._lock:
            return dict(self._offset)

    def update(self, base_xy: tuple[float, float], clients: Mapping[int, Any]) -> int:
        """Move every camera whose target is off its place by more than ``min_step_m``; returns how many."""
        with self._lock:
            return self._update(base_xy, clients)

    def _update(self, base_xy: tuple[float, float], clients: Mapping[int, Any]) -> int:
        moved = 0
        for cid, client in clients.items():
            cam = client.camera
            try:
                look = np.array(cam.look_at, dtype=np.float64)
                pos = np.array(cam.position, dtype=np.float64)
            except AssertionError:  # viser: this browser has not reported its camera yet
                continue
            off = self._offset.get(cid)
            if off is None:
                self._offset[cid] = (float(look[0] - base_xy[0]), float(look[1] - base_xy[1]))
                continue
            shift = np.array([base_xy[0] + off[0] - look[0], base_xy[1] + off[1] - look[1], 0.0])
            if math.hypot(shift[0], shift[1]) < self.min_step_m:
                continue
            cam.position = pos + shift  # viser moves look_at with position: the view direction is kept
            moved += 1
        for cid in set(self._offset) - set(clients):
            del self._offset[cid]
        self.moves += moved
        return moved


class Dashboard:
    """Builds the GUI on a viser server and runs the loops until ``stop`` is set."""

    def __init__(self, server: viser.ViserServer, node: Node, cfg: UiConfig, stop: threading.Event) -> None:
        self.server = server
        self.node = node
        self.cfg = cfg
        self.stop = stop
        self.feeds = Feeds(node, cfg)
        self.presence = Presence(node, cfg.expected_services)
        self.stats = StatsPoller(node, self.presence, cfg.rates.stats_period_s, cfg.request_timeout_s)
        self.commander = Commander(node, cfg.request_timeout_s)
        self.recorder = RecorderCommander(node, cfg.request_timeout_s)
        self.pinger = Pinger(node, cfg.expected_services, cfg.rates.ping_hz)
        self.pedal_cfg = cfg.pedal
        op = cfg.operator
        self.operator = VirtualOperator(
            self.pedal_cfg,
            op.ik_iters,
            joint_margin_rad=op.joint_margin_rad,
            reach_tol_m=op.reach_tol_m,
            reach_tol_rad=math.radians(op.reach_tol_deg),
        )
        self.follow = CameraFollow()
        self._follow_due = Every(cfg.rates.camera_follow_hz, 0.5 / cfg.rates.scene_hz)
        self._base_xy = (0.0, 0.0)
        self._operator_pub = node.publisher(keys.OPERATOR_INPUT)
        self._arm_model = ArmModel()  # scene thread only (not thread-safe)
        self._T_base_arm = {side: np.asarray(desc.T_base_armbase(side), dtype=np.float64) for side in desc.SIDES}
        self.notes: list[str] = []
        self.field: ManipulabilityField | None = None
        try:
            self.field = ManipulabilityField.load(cfg.field_path or None)
        except ConfigError as exc:
            # The dashboard stays useful without it; say so where the operator looks.
            log.error("reachability views off: %s", exc)
            self.notes.append(f"Reachability views off: {exc}")
        self.colours = ReachColours(m_min=cfg.m_min)
        self.arms: tuple[ArmField, ...] = ()
        if self.field is not None and not self.field.has_reach_mask:
            msg = f"{self.field.path}: no reach mask in this artifact; regenerate it with `tripilot field train`"
            log.error("reachability views off: %s", msg)
            self.notes.append(f"Reachability views off: {msg}")
        elif self.field is not None:
            self.arms = reach_arms(self.field, cfg.scene.field_cache_m)
        self._busy_lock = threading.Lock()
        self._client_count = 0
        slack = 0.5 / cfg.rates.scene_hz
        self._lidar_due = Every(cfg.rates.lidar_max_hz, slack)
        self._clearance_due = Every(cfg.rates.lidar_max_hz, slack)
        self._plot_due = Every(cfg.rates.plot_hz, slack)
        self._status_due = Every(cfg.rates.status_hz, slack)
        self._field_layer: tuple[int, ...] = ()
        self._channels_hold_until = 0.0
        self._hands: dict[str, HandState] = {}
        self._build_gui()
        server.on_client_connect(self._on_connect)
        server.on_client_disconnect(self._on_disconnect)

    # ------------------------------------------------------------------ layout

    def _build_gui(self) -> None:
        gui = self.server.gui
        cfg = self.cfg
        gui.configure_theme(dark_mode=False, control_width="large", show_logo=False)
        self.estop_button = gui.add_button(
            "E-STOP",
            color="red",
            icon=viser.Icon.HAND_STOP,
            hint="Stop everything now: base twist zero, arms hold (latched)",
        )
        self.estop_button.on_click(self._on_estop)
        self.reset_button = gui.add_button(
            "Reset e-stop",
            color="orange",
            visible=False,
            hint="Leave ESTOP (to HOLD); the robot decides whether it may",
        )
        self.reset_button.on_click(self._on_reset)
        self.mode_text = gui.add_markdown("Mode: *waiting for the robot*")
        tabs = gui.add_tab_group()
        with tabs.add_tab("Control", viser.Icon.ADJUSTMENTS):
            with gui.add_folder("Mode"):
                self.mode_buttons = gui.add_button_group("Request", tuple(c.label for c in MODE_CHOICES.values()))
                self.mode_buttons.on_click(self._on_mode)
            with gui.add_folder("Feedback channels"):
                self.channel_boxes = {
                    name: gui.add_checkbox(name.capitalize(), True, hint=f"{name} feedback on the station")
                    for name in CHANNELS
                }
                for name, box in self.channel_boxes.items():
                    box.on_update(self._channel_callback(name))
                self.channels_text = gui.add_markdown("*station not heard yet*")
            with gui.add_folder("Recording"):
                self.recording_text = gui.add_markdown(recorder_markdown(None, 0.0))
                actions = [self.recorder.bind(b) for b in RECORDER_BUTTONS.values()] + list(RECORDING_ACTIONS.values())
                self.recording_buttons = {}
                for action in actions:
                    button = gui.add_button(action.label, hint=action.hint)
                    button.on_click(self._recording_callback(action))
                    self.recording_buttons[action.label] = button
                with gui.add_folder("NASA-TLX (after an episode)", expand_by_default=False):
                    self.tlx_sliders = {
                        k: gui.add_slider(TLX_LABELS[k], 0.0, 100.0, 5.0, 50.0, hint=TLX_HINTS[k])
                        for k in m.TLX_SUBSCALES
                    }
                    self.tlx_button = gui.add_button("Submit NASA-TLX", hint="Store the ratings with the last episode")
                    self.tlx_button.on_click(self._on_tlx)
            with gui.add_folder("View"):
                self.show_lidar = gui.add_checkbox("Lidar points", True)
                self.show_clearance = gui.add_checkbox("Clearance ring", True)
                self.show_arrows = gui.add_checkbox("Command and cue arrows", True)
                self.show_trail = gui.add_checkbox("Odometry trail", True)
                self.follow_box = gui.add_checkbox(
                    "Follow the robot",
                    cfg.scene.follow_robot,
                    hint="Keep the view's target on the base (orbit and zoom stay yours; pan with this off)",
                )
                self.follow_box.on_update(lambda _e: self.follow.reset())
                self.field_view = gui.add_dropdown(
                    "Reachability 3D",
                    FIELD_VIEWS,
                    initial_value="off",
                    hint="m̂ around each arm: a slice at hand height or the volume",
                )
                self.field_view.on_update(lambda _e: self._set_field_view())
                self.overlay_box = gui.add_checkbox("Camera reachability overlay", cfg.cameras.overlay)
                self.overlay_alpha = gui.add_slider("Overlay opacity", 0.0, 1.0, 0.05, cfg.cameras.overlay_alpha)
                self.overlay_box.on_update(lambda _e: self._sync_overlay())
                self.overlay_alpha.on_update(lambda _e: self._sync_overlay())
                for box, path in (
                    (self.show_lidar, "lidar"),
                    (self.show_clearance, "clearance"),
                    (self.show_trail, "trail"),
                ):
                    box.on_update(self._visibility_callback(path))
        with tabs.add_tab("Operator", viser.Icon.STEERING_WHEEL):
            self._build_operator(gui)
        with tabs.add_tab("Status", viser.Icon.HEART_RATE_MONITOR):
            self.status_html = gui.add_html("<i>starting</i>")
        self.scene = DashboardScene(
            self.server,
            cfg.scene,
            load_kinematics("empty"),
            load_kinematics(cfg.scene.environment) if cfg.scene.environment else None,
            self.arms,
            desc.SIDES,
            lidar_z_m=float(desc.ROBOT.lidar.z_m),
            footprint=desc.ROBOT.base.footprint,
            r_min_m=float(self.pedal_cfg.r_min_m),
            r_far_m=float(self.pedal_cfg.r_far_m),
            colours=self.colours,
        )
        self.gizmos = {
            side: self.server.scene.add_transform_controls(
                f"/base/target_{side}", scale=0.15, visible=False, depth_test=False
            )
            for side in desc.SIDES
        }
        for side, giz in self.gizmos.items():
            giz.on_update(self._gizmo_callback(side))
        cams = gui.add_panel()
        with cams.add_tab("Cameras", viser.Icon.CAMERA):
            self.cameras = CameraPanels(
                gui, cfg.cameras, self.feeds, self.arms, self.colours, self.node.latency("overlay_ms")
            )
        cams.dock_left()
        cams.set_width(340)
        plots = gui.add_panel()
        with plots.add_tab("Plots", viser.Icon.CHART_LINE):
            self.plots = Plots(gui, default_plots(self.colours.m_min), cfg.plot_window_s, cfg.rates.plot_sample_hz)
        plots.dock_below(cams)
        if not self.arms:  # no field artifact: these views have nothing to show
            for handle in (self.field_view, self.overlay_box, self.overlay_alpha):
                handle.disabled = True
            self.overlay_box.value = False  # type: ignore[misc]  # viser's generic setter is invisible to mypy
        self._sync_overlay()

    def _build_operator(self, gui: viser.GuiApi) -> None:
        self.drive_box = gui.add_checkbox(
            "Drive from the browser",
            False,
            hint="Simulation only: the station's simulated operator follows these targets",
        )
        self.drive_box.on_update(self._on_drive)
        lim = self.pedal_cfg
        self.vx = gui.add_slider("v_x [m/s]", -float(lim.v_max[0]), float(lim.v_max[0]), 0.05, 0.0)
        self.vy = gui.add_slider("v_y [m/s]", -float(lim.v_max[1]), float(lim.v_max[1]), 0.05, 0.0)
        self.wz = gui.add_slider("ω [rad/s]", -float(lim.v_max[2]), float(lim.v_max[2]), 0.05, 0.0)
        for s in (self.vx, self.vy, self.wz):
            s.on_update(self._on_twist_slider)
        stop = gui.add_button("Stop base", icon=viser.Icon.PLAYER_STOP)
        stop.on_click(lambda _e: self._zero_twist())
        self.grip = [
            gui.add_slider(f"{g} [m]", 0.0, self.cfg.operator.gripper_open_m, 0.005, 0.0) for g in desc.GRIPPER_NAMES
        ]
        for i, s in enumerate(self.grip):
            s.on_update(self._gripper_callback(i))
        self.reseed_button = gui.add_button(
            "Hands to the robot's pose", hint="Put the hand targets where the arms are now"
        )
        self.reseed_button.on_click(self._on_reseed)
        self.operator_text = gui.add_markdown("*not driving*")

    # ------------------------------------------------------------------ callbacks (viser threads)

    @staticmethod
    def _notify(event: Any, ok: bool, text: str) -> None:
        client = getattr(event, "client", None)
        if client is not None:
            client.add_notification(
                "Done" if ok else "Not done", text, auto_close_seconds=4.0, color="green" if ok else "red"
            )

    def _run_control(self, event: Any, action: Callable[[int | None], ControlResult]) -> ControlResult:
        cid = event.client_id if event is not None else None
        try:
            result = action(cid)
        except NotAuthorizedError as exc:
            result = ControlResult(False, str(exc))
        self._notify(event, result.ok, result.text)
        return result

    def _allowed(self, event: Any, action: str) -> bool:
        """Ask :func:`authorize` for a browser's operator input; tell that browser when it is refused.

        Events without a client are the dashboard's own updates (a refused value put back, e-stop
        zeroing the sliders, seeding the hands) and are not asked again.
        """
        cid = getattr(event, "client_id", None)
        if cid is None or authorize(cid, action):
            return True
        log.warning("refused %s for client %s", action, cid)
        self._notify(event, False, f"{action}: not allowed for this browser")
        return False

    def _on_estop(self, event: Any) -> None:
        cid = event.client_id if event is not None else None
        self.commander.send_estop(cid)  # before anything else in this callback
        self._zero_twist()
        self._run_control(event, lambda c: self.commander.set_mode_after_estop(c))

    def _on_reset(self, event: Any) -> None:
        self._run_control(event, lambda cid: self.commander.set_mode(cid, "RESET"))

    def _on_mode(self, event: Any) -> None:
        label = event.target.value
        choice = next(c for c in MODE_CHOICES.values() if c.label == label)
        self._run_control(event, lambda cid: self.commander.set_mode(cid, choice.request))

    def _recording_callback(self, action: RecordingAction) -> Callable[[Any], None]:
        def run(cid: int | None) -> ControlResult:
            require(cid, f"recording: {action.label}")
            try:
                return ControlResult(True, action.run(cid))
            except RecorderRefusedError as exc:
                return ControlResult(False, str(exc))

        def cb(event: Any) -> None:
            self._run_control(event, run)

        return cb

    def _on_tlx(self, event: Any) -> None:
        ratings = {k: float(s.value) for k, s in self.tlx_sliders.items()}
        self._run_control(event, lambda cid: self.recorder.submit_tlx(cid, ratings))

    def _channel_callback(self, name: str) -> Callable[[Any], None]:
        def cb(event: Any) -> None:
            if event.client_id is None:  # our own sync from the station's state
                return
            # Let the station's CueStatus catch up before it is mirrored back into the boxes.
            self._channels_hold_until = time.monotonic() + 1.0
            self._run_control(event, lambda cid: self.commander.set_channels(cid, **{name: bool(event.target.value)}))

        return cb

    def _visibility_callback(self, what: str) -> Callable[[Any], None]:
        """View toggles: lidar and ring hide now and reappear with the next scan; the trail at once."""
        setters: dict[str, Callable[[bool], None]] = {
            "lidar": lambda on: setattr(self.scene.lidar, "visible", on and self.scene.lidar.visible),
            "clearance": lambda on: setattr(self.scene.ring, "visible", on and self.scene.ring.visible),
            "trail": lambda on: self.scene.set_trail_visible(on),
        }
        setter = setters[what]

        def cb(event: Any) -> None:
            setter(bool(event.target.value))

        return cb

    def _sync_overlay(self) -> None:
        self.cameras.overlay_on = bool(self.overlay_box.value)
        self.cameras.alpha = float(self.overlay_alpha.value)

    def _set_field_view(self) -> None:
        with self._busy_lock:
            self.scene.set_field_mode(str(self.field_view.value), self._hands)
            self._field_layer = self.scene.field_slice_layer(self._hands)

    def _gizmo_callback(self, side: str) -> Callable[[Any], None]:
        def cb(event: Any) -> None:
            giz = self.gizmos[side]
            if not self._allowed(event, f"move the {side} hand target"):
                prev = self.operator.target(side)
                if prev is not None:  # put the gizmo back where the hand target is
                    giz.position = prev.pos_m
                    giz.wxyz = _mat_to_wxyz(prev.R)
                return
            R = _wxyz_to_mat(np.asarray(giz.wxyz, dtype=np.float64))
            target = self.operator.set_ee_target(side, np.asarray(giz.position, dtype=np.float64), R)
            self._operator_note()
            if not target.reachable:
                log.debug("%s hand target %s", side, target.describe())

        return cb

    def _on_drive(self, event: Any) -> None:
        on = bool(event.target.value)
        if on and not self._allowed(event, "drive from the browser"):
            self.drive_box.value = False  # type: ignore[misc]  # viser's generic setter is invisible to mypy
            return
        if on and event.client_id is not None and not self._seed_operator():
            self.drive_box.value = False  # type: ignore[misc]  # viser's generic setter is invisible to mypy
            self._notify(event, False, "Cannot drive: no robot state yet, the hands need a start pose.")
            return
        if not on:
            self._zero_twist()
        self.operator.enabled = on and self.operator.ready()
        for giz in self.gizmos.values():
            giz.visible = self.operator.enabled
        log.info("virtual operator %s (client %s)", "driving" if self.operator.enabled else "off", event.client_id)
        self._operator_note()

    def _on_twist_slider(self, event: Any) -> None:
        if not self._allowed(event, "drive the base"):
            tw = self.operator.twist  # put the sliders back to what the operator does
            for s, v in ((self.vx, tw.vx_mps), (self.vy, tw.vy_mps), (self.wz, tw.wz_radps)):
                s.value = v  # type: ignore[misc]  # viser's generic setter is invisible to mypy
            return
        self._sync_twist()

    def _gripper_callback(self, index: int) -> Callable[[Any], None]:
        def cb(event: Any) -> None:
            if not self._allowed(event, f"move gripper {desc.GRIPPER_NAMES[index]}"):
                self.grip[index].value = self.operator.gripper(index)  # type: ignore[misc]  # viser's generic setter
                return
            self.operator.set_gripper(index, float(event.target.value))

        return cb

    def _on_reseed(self, event: Any) -> None:
        if not self._allowed(event, "put the hands to the robot's pose"):
            return
        self._seed_operator()
        self._operator_note()

    def _seed_operator(self) -> bool:
        rec = self.feeds.robot_state.get()
        if rec is None:
            return False
        targets = self.operator.seed_from_joints(np.asarray(rec.msg.arm_q_rad), np.asarray(rec.msg.gripper_m))
        for side, t in targets.items():
            self.gizmos[side].position = t.pos_m
            self.gizmos[side].wxyz = _mat_to_wxyz(t.R)
        for i, s in enumerate(self.grip):
            s.value = float(np.clip(rec.msg.gripper_m[i], s.min, s.max))  # type: ignore[misc]  # viser's generic setter is invisible to mypy
        return True

    def _sync_twist(self) -> None:
        self.operator.set_twist(
            m.Twist2D(vx_mps=float(self.vx.value), vy_mps=float(self.vy.value), wz_radps=float(self.wz.value))
        )
        self._operator_note()

    def _zero_twist(self) -> None:
        self.operator.set_twist(m.Twist2D())  # at once, whatever the sliders' own updates below do
        for s in (self.vx, self.vy, self.wz):
            s.value = 0.0  # type: ignore[misc]  # viser's generic setter is invisible to mypy
        self.operator.set_twist(m.Twist2D())

    def _operator_note(self) -> None:
        if not self.operator.enabled:
            self.operator_text.content = "*not driving*"
            return
        parts = []
        for side in desc.SIDES:
            t = self.operator.target(side)
            if t is not None:
                parts.append(f"{side}: {t.describe()}")
        pedal = self.operator.pedal_target()
        tw = pedal_to_twist(pedal, self.pedal_cfg)
        parts.append(
            f"pedal ({pedal[0]:+.2f}, {pedal[1]:+.2f}, {pedal[2]:+.2f}) rad → "
            f"({tw.vx_mps:+.2f} m/s, {tw.vy_mps:+.2f} m/s, {tw.wz_radps:+.2f} rad/s)"
        )
        self.operator_text.content = "Driving · " + " · ".join(parts)

    def _in_viser_loop(self, fn: Callable[[], None]) -> None:
        """Run ``fn`` on viser's event loop: where a client's own messages (its camera) may be queued safely."""

        def guarded() -> None:
            try:
                fn()
            except Exception:  # a view update must never take the dashboard down
                log.exception("camera update failed")

        self.server.get_event_loop().call_soon_threadsafe(guarded)

    def _follow_now(self) -> None:
        self.follow.update(self._base_xy, self.server.get_clients())

    def _on_connect(self, client: viser.ClientHandle) -> None:
        with self._busy_lock:
            self._client_count += 1
            bx, by = self._base_xy
        self.follow.anchor(client.client_id, (0.3, 0.0))

        def initial_view() -> None:
            # Behind and to the right of where the base is now (the odometry frame's origin before any state).
            cam = client.camera
            cam.position = (bx - 2.2, by - 1.6, 1.8)
            cam.look_at = (bx + 0.3, by, 0.6)

        self._in_viser_loop(initial_view)
        log.info("browser %d connected (%d open)", client.client_id, self._client_count)

    def _on_disconnect(self, client: viser.ClientHandle) -> None:
        with self._busy_lock:
            self._client_count -= 1
            last = self._client_count == 0
        log.info("browser %d disconnected (%d open)", client.client_id, self._client_count)
        if last and self.operator.enabled:
            # Nobody is watching: a virtual operator must not keep driving on a slider left open.
            self._zero_twist()
            self.drive_box.value = False  # type: ignore[misc]  # viser's generic setter is invisible to mypy
            self.operator.enabled = False
            for giz in self.gizmos.values():
                giz.visible = False
            log.warning("last browser left: virtual operator stopped")

    # ------------------------------------------------------------------ loops

    def scene_tick(self, now_s: float) -> None:
        now_ns = int(now_s * 1e9)
        f = self.feeds
        rs = f.robot_state.get()
        with self._busy_lock, self.server.atomic():
            if rs is not None:
                self.scene.update_robot(rs.msg, now_s)
                self._base_xy = (rs.msg.base_pose.x_m, rs.msg.base_pose.y_m)
                if self.follow_box.value and self._follow_due.due(now_s):
                    self._in_viser_loop(self._follow_now)
                self._hands = self._hand_states(rs.msg)
                self.scene.update_hands(self._hands)
                if self.field_view.value == "slice":
                    layer = self.scene.field_slice_layer(self._hands)
                    if layer != self._field_layer:
                        self.scene.set_field_mode("slice", self._hands)
                        self._field_layer = layer
            cue_age = self.cfg.stale.cue_ms * 1e-3
            if self.show_arrows.value:
                cmd = f.command.fresh(self.cfg.stale.command_ms * 1e-3)
                pedal = f.pedal_cue.fresh(cue_age)
                guide = f.guidance_cue.fresh(cue_age)
                self.scene.update_arrows(
                    cmd.msg if cmd else None, pedal.msg if pedal else None, guide.msg if guide else None, self._hands
                )
            else:
                self.scene.update_arrows(None, None, None, {})
            # A new scan is drawn at the first tick after it came (at most lidar_max_hz); an old one is hidden.
            if self.show_lidar.value:
                scan = f.lidar.fresh(self.cfg.stale.lidar_ms * 1e-3 * 10)
                if scan is None or (self.scene.new_scan(scan.msg) and self._lidar_due.due(now_s)):
                    self.scene.update_lidar(scan.msg if scan else None)
            if self.show_clearance.value:
                prof = f.clearance.fresh(self.cfg.stale.clearance_ms * 1e-3 * 10)
                if prof is None or (self.scene.new_clearance(prof.msg) and self._clearance_due.due(now_s)):
                    self.scene.update_clearance(prof.msg if prof else None)
            self.plots.sample(f, now_ns)
            if self._plot_due.due(now_s):
                self.plots.redraw(now_ns)
        if self._status_due.due(now_s):
            self._update_status(time.monotonic_ns())

    def _hand_states(self, st: m.RobotState) -> dict[str, HandState]:
        """Hands from the follower joints (FK on the shared model) and m̂ there.

        m̂ comes from the field at the follower's TCP (what the drawn hand shows);
        without a field, from the guidance cue (the station's, at the leader's TCP).
        """
        q = np.asarray(st.arm_q_rad, dtype=np.float64).reshape(len(desc.SIDES), -1)
        guide = self.feeds.guidance_cue.fresh(self.cfg.stale.cue_ms * 1e-3)
        out = {}
        for i, side in enumerate(desc.SIDES):
            pos_a, _ = self._arm_model.fk(q[i])
            T = self._T_base_arm[side]
            m_hat: float | None = None
            if self.field is not None:
                m_hat = float(self.field.value(np.asarray(pos_a).reshape(1, 3))[0])
            elif guide is not None and guide.msg.m_hat.size > i:
                m_hat = float(np.asarray(guide.msg.m_hat).reshape(-1)[i])
            out[side] = HandState(T[:3, :3] @ pos_a + T[:3, 3], m_hat)
        return out

    def _update_status(self, now_ns: int) -> None:
        c = self.node.counters  # what the ui pushed, for `stats` (the benchmark tells ui drops from browser drops)
        for name, n in self.scene.updates.items():
            c[f"scene_{name}_updates"] = float(n)
        c["lidar_scans_received"] = float(self.feeds.lidar.received)
        c["camera_frames_shown"] = float(self.cameras.frames_shown)
        for how, n in self.cameras.pairings.items():  # how colour frames found their depth
            c[f"camera_pairing_{how.replace(' ', '_')}"] = float(n)
        c["browsers"] = float(self._client_count)
        rs = self.feeds.robot_state.get()
        cs = self.feeds.cue_status.get()
        cmd = self.feeds.command.fresh(self.cfg.stale.command_ms * 1e-3)
        snap = StatusSnapshot(
            robot=rs,
            robot_stale=rs is None or rs.age_s(now_ns) * 1e3 > self.cfg.stale.robot_state_ms,
            streams=self.feeds.status(now_ns),
            presence=self.presence.snapshot(),
            stats=self.stats.snapshot(),
            cue_status=cs.msg if cs else None,
            cue_status_stale=cs is None or cs.age_s(now_ns) * 1e3 > self.cfg.stale.cue_status_ms,
            ui_bad_messages=dict(self.node.bad_counts),
            expected=self.cfg.expected_services,
            now_s=now_ns * 1e-9,
            notes=tuple(self.notes),
            ping_one_way_ms={s: self.pinger.one_way_ms(s) for s in self.pinger.services},
            command=cmd.msg if cmd is not None else None,
            engage_max_deviation_rad=self.cfg.engage_max_deviation_rad,
        )
        self.status_html.content = status_html(snap)
        rec = self.recorder.status.get()
        self.recording_text.content = recorder_markdown(rec.msg if rec else None, rec.age_s(now_ns) if rec else 0.0)
        if rs is not None:
            mode = rs.msg.mode
            self.mode_text.content = f"Mode: **{mode}**" + (f" ({rs.msg.hold_reason})" if rs.msg.hold_reason else "")
            self.reset_button.visible = mode == "ESTOP"
        if cs is not None and time.monotonic() >= self._channels_hold_until:
            on = set(cs.msg.channels_enabled)
            for name, box in self.channel_boxes.items():
                box.value = name in on  # type: ignore[misc]  # viser's generic setter is invisible to mypy
            self.channels_text.content = "Station: " + ", ".join(f"{n} {'on' if n in on else 'off'}" for n in CHANNELS)

    def camera_tick(self, now_s: float) -> None:
        self.cameras.tick(int(now_s * 1e9))

    def operator_tick(self, _now_s: float) -> None:
        if not self.operator.enabled or not self.operator.ready():
            return
        self._operator_pub.put(self.operator.input(self._operator_pub.header()))

    def run(self) -> None:
        """Start the loops and the stats poller; return when ``stop`` is set."""
        rates = self.cfg.rates
        loops = (
            (RateLoop("ui-scene", rates.scene_hz), self.scene_tick),
            (RateLoop("ui-camera", rates.camera_hz), self.camera_tick),
            (RateLoop("ui-operator", rates.operator_hz), self.operator_tick),
        )
        threads = []
        for loop, body in loops:
            self.node.loops.append(loop)
            t = threading.Thread(target=self._guarded, args=(loop, body), name=loop.name, daemon=True)
            threads.append(t)
            t.start()
        self.stats.start()
        self.pinger.start()
        self.stop.wait()
        for t in threads:
            t.join(timeout=2.0)

    def _guarded(self, loop: RateLoop, body: Callable[[float], None]) -> None:
        """A failing loop is a bug: log it and stop the service rather than show a frozen dashboard."""
        try:
            loop.run(body, self.stop)
        except Exception:
            log.exception("%s failed; stopping the ui", loop.name)
            self.stop.set()

    def close(self) -> None:
        self.pinger.close()
        self.stats.close()
        self.presence.close()
        self.commander.close()
        self._operator_pub.undeclare()


def _wxyz_to_mat(q: np.ndarray) -> np.ndarray:
    out = np.empty(9)
    mujoco.mju_quat2Mat(out, q / np.linalg.norm(q))
    return out.reshape(3, 3)


def _mat_to_wxyz(R: np.ndarray) -> np.ndarray:
    out = np.empty(4)
    mujoco.mju_mat2Quat(out, np.asarray(R, dtype=np.float64).reshape(9))
    return out


def wait_clients(server: viser.ViserServer, n: int, timeout_s: float) -> bool:
    """Wait until ``n`` browsers are connected (tests, benchmarks)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if len(server.get_clients()) >= n:
            return True
        time.sleep(0.05)
    return False
