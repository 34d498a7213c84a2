"""The dashboard's settings: the ``ui`` section of the ui service's config."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from tripilot.shared.config import section, setting
from tripilot.shared.feedback.pedal import PedalCueConfig

from .auth import AuthConfig


@dataclass(frozen=True)
class UiRates:
    """How often the dashboard pushes each kind of update to the browsers (one fixed-rate loop each)."""

    scene_hz: float = setting(
        40.0,
        "Robot pose, arrows and end-effector markers (above the 30 Hz goal, so a late tick on a busy host still "
        "leaves 30 updates a second)",
        min=1.0,
        max=60.0,
        unit="Hz",
    )
    lidar_max_hz: float = setting(
        20.0,
        "Lidar points and clearance ring are drawn whenever a new scan came, at most this often (above the "
        "lidar's 10 Hz, so no scan is skipped)",
        min=0.5,
        max=60.0,
        unit="Hz",
    )
    camera_hz: float = setting(10.0, "Camera panels with the reachability overlay", min=0.5, max=30.0, unit="Hz")
    plot_hz: float = setting(4.0, "Time plots (each update resends the plot's window)", min=0.5, max=30.0, unit="Hz")
    plot_sample_hz: float = setting(
        20.0, "Samples per second kept in the plots' rolling windows", min=1.0, max=100.0, unit="Hz"
    )
    status_hz: float = setting(2.0, "Status panel", min=0.2, max=10.0, unit="Hz")
    stats_period_s: float = setting(
        2.0, "How often every live service is asked for its stats", min=0.2, max=60.0, unit="s"
    )
    operator_hz: float = setting(
        30.0, "Virtual operator: OperatorInput publish rate while it drives", min=5.0, max=100.0, unit="Hz"
    )
    ping_hz: float = setting(
        4.0,
        "Raw pings to the robot and the station (their round trip gives the cross-host command latency estimate)",
        min=0.2,
        max=50.0,
        unit="Hz",
    )
    camera_follow_hz: float = setting(
        10.0, "How often the browsers' cameras are moved along with the base (when they follow it)", min=1.0, unit="Hz"
    )


@dataclass(frozen=True)
class StaleLimits:
    """A stream is shown stale (red) when its newest message is older than this on the ui's clock."""

    robot_state_ms: float = setting(100.0, "RobotState (100 Hz)", min=5.0, unit="ms")
    command_ms: float = setting(100.0, "WholeBodyCommand (100 Hz)", min=5.0, unit="ms")
    lidar_ms: float = setting(300.0, "LidarScan (10 Hz)", min=5.0, unit="ms")
    clearance_ms: float = setting(300.0, "ClearanceProfile (10 Hz)", min=5.0, unit="ms")
    cue_ms: float = setting(150.0, "PedalCue, ArmCue, GuidanceCue (50 Hz)", min=5.0, unit="ms")
    cue_status_ms: float = setting(300.0, "CueStatus (10 Hz)", min=5.0, unit="ms")
    camera_ms: float = setting(200.0, "Camera frames (30 Hz)", min=5.0, unit="ms")
    operator_ms: float = setting(150.0, "OperatorInput (30 Hz, simulation only)", min=5.0, unit="ms")


@dataclass(frozen=True)
class CameraPanelConfig:
    names: tuple[str, ...] = setting(("head", "left_wrist", "right_wrist"), "Cameras shown, in this order")
    overlay: bool = setting(True, "Blend the per-pixel reachability overlay over the colour images")
    overlay_alpha: float = setting(0.45, "Overlay opacity", min=0.0, max=1.0)
    overlay_stride: int = setting(
        4, "Evaluate the overlay every this many pixels (cost falls with its square)", min=1, max=32, unit="px"
    )
    pair_window_ms: float = setting(
        50.0,
        "Fallback pairing: a colour frame whose own depth frame never came takes the nearest earlier depth frame "
        "within this time (the robot's header clock; tab:app_timing's camera/depth window)",
        min=1.0,
        unit="ms",
    )
    pair_wait_ms: float = setting(
        60.0,
        "How long a colour frame waits for its own depth frame (same capture) before the fallback is used; "
        "at 10 Hz the next tick retries once",
        min=0.0,
        max=1000.0,
        unit="ms",
    )
    depth_buffer: int = setting(8, "Depth frames kept per camera for pairing", min=2, max=64)
    jpeg_quality: int = setting(70, "JPEG quality of the images sent to the browser", min=10, max=95)


@dataclass(frozen=True)
class SceneConfig:
    environment: str = setting(
        "",
        "Draw this simulation scene's static geometry (e.g. room, corridor; empty: "
        "none, as on the real robot, where only the lidar shows the world)",
    )
    lighting: Literal["lights", "environment"] = setting(
        "lights",
        "Scene lighting: viser's default lights without shadows (cheap, also in software WebGL), or its HDR "
        "environment map (nicer with a GPU; its prefiltering took tens of seconds of a page's load in software WebGL)",
    )
    follow_robot: bool = setting(
        True,
        "Browsers' view targets stay on the base as it drives (orbit and zoom stay the user's; the view does not "
        "turn with the robot); a View toggle",
    )
    trail_s: float = setting(20.0, "Length of the odometry trail", min=0.0, max=600.0, unit="s")
    trail_step_m: float = setting(0.02, "Add a trail point after the base moved this far", min=0.001, unit="m")
    arrow_scale_s: float = setting(1.0, "Velocity arrows: metres drawn per m/s", min=0.05, max=10.0, unit="s")
    torque_arrow_scale_m_per_nm: float = setting(
        0.2, "Pedal resistance arrow: metres drawn per N·m", min=0.001, unit="m/N·m"
    )
    guidance_arrow_m: float = setting(0.15, "Length of the unit guidance vector arrows", min=0.01, unit="m")
    field_step_m: float = setting(0.05, "Grid step of the 3D reachability view", min=0.01, max=0.2, unit="m")
    field_min: float = setting(
        0.02, "Hide 3D reachability points below this m̂ (points out of reach are never drawn)", min=0.0, max=1.0
    )
    field_cache_m: float = setting(
        0.025,
        "Grid step of the m̂ cache the overlays interpolate in (start-up cost grows with its inverse cube)",
        min=0.005,
        max=0.1,
        unit="m",
    )


@dataclass(frozen=True)
class OperatorConfig:
    """The virtual operator: drive the simulated station from the browser."""

    ik_iters: int = setting(60, "IK iterations per gizmo update", min=5, max=500)
    joint_margin_rad: float = setting(
        0.03,
        "Hand targets keep the joints this far inside the description's limits (more than the robot's "
        "safety.joint_margin_rad, so the robot never has to clamp what the browser asked for)",
        min=0.0,
        max=0.3,
        unit="rad",
    )
    reach_tol_m: float = setting(
        0.005, "A hand target is reported out of reach when IK misses it by more than this", min=0.0001, unit="m"
    )
    reach_tol_deg: float = setting(
        3.0,
        "A hand target is reported out of reach when IK misses its orientation by more than this",
        min=0.01,
        max=180.0,
        unit="deg",
    )
    gripper_open_m: float = setting(0.07, "Gripper slider maximum (PiPER stroke)", min=0.0, max=0.1, unit="m")


@dataclass(frozen=True)
class UiConfig:
    host: str = setting(
        "127.0.0.1",
        "Address the dashboard listens on. Beyond loopback its controls need a login (ui.auth); e-stop never does",
    )
    port: int = setting(8080, "HTTP/websocket port of the dashboard", min=1, max=65535)
    title: str = setting("TriPilot-FF", "Page title")
    expected_services: tuple[str, ...] = setting(
        ("robot", "station"), "Services whose absence is shown as an alarm (others are listed when seen)"
    )
    request_timeout_s: float = setting(1.0, "Timeout of mode/channel/stats requests", min=0.05, max=10.0, unit="s")
    field_path: str = setting(
        "", "Manipulability field artifact (.npz) for the reachability views (empty: the one shipped with tripilot)"
    )
    plot_window_s: float = setting(10.0, "Time plots show this much history", min=1.0, max=120.0, unit="s")
    engage_max_deviation_rad: float = setting(
        0.8,
        "Leader-follower deviation per joint above which the robot refuses TELEOP: the status panel marks those "
        "joints (keep equal to the robot's safety.start_max_deviation_rad)",
        min=0.01,
        unit="rad",
    )
    rates: UiRates = section(UiRates, "Update rates")
    stale: StaleLimits = section(StaleLimits, "Stale-stream thresholds")
    cameras: CameraPanelConfig = section(CameraPanelConfig, "Camera panels")
    scene: SceneConfig = section(SceneConfig, "3D scene")
    operator: OperatorConfig = section(OperatorConfig, "Virtual operator (simulation)")
    auth: AuthConfig = section(AuthConfig, "Login for the controls, sessions, websocket Origin check")
    m_min: float = setting(
        0.175, "Colour ramp: m̂ below this is red (keep equal to the station's guidance.m_min)", min=0.0, max=1.0
    )
    pedal: PedalCueConfig = section(
        PedalCueConfig,
        "The station's pedal map, for the virtual operator's base sliders and the clearance colours (keep equal to "
        "the station's pedal section)",
    )
