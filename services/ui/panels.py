"""GUI panels: the status table (presence, streams, safety, counters) and the camera views.

:func:`status_html` is a pure function of a :class:`StatusSnapshot`, so tests
check what the operator would read without a browser. :class:`CameraPanels`
decodes the newest frames, blends the reachability overlay and pushes the
images, in the camera loop's thread.
"""

from __future__ import annotations

import html
import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import viser

from tripilot.shared import messages as m
from tripilot.shared.loop import Samples
from tripilot.shared.transport import Received

from .config import CameraPanelConfig
from .feeds import Feeds, PresenceEntry, StreamStatus
from .overlay import ArmField, Intrinsics, ReachColours, decode_color, decode_depth_mm, reach_overlay

log = logging.getLogger(__name__)

_RED = "#c62828"
_GREEN = "#2e7d32"
_AMBER = "#ef6c00"
_GREY = "#757575"


@dataclass(frozen=True)
class StatusSnapshot:
    """Everything the status panel shows, read at one instant."""

    robot: Received[m.RobotState] | None
    robot_stale: bool
    streams: Sequence[StreamStatus]
    presence: Sequence[PresenceEntry]
    stats: dict[str, tuple[float, m.ServiceStats]]
    cue_status: m.CueStatus | None
    cue_status_stale: bool
    ui_bad_messages: dict[str, int]
    expected: tuple[str, ...]
    now_s: float
    notes: tuple[str, ...] = field(default=())
    #: Half the ping round trip to each service: (p50, p99, round trips), None before the first echo.
    ping_one_way_ms: dict[str, tuple[float, float, int] | None] = field(default_factory=dict)
    #: The station's newest fresh command (the leaders' joints), None when there is none.
    command: m.WholeBodyCommand | None = None
    #: The robot refuses TELEOP while any joint's leader-follower deviation exceeds this.
    engage_max_deviation_rad: float = 0.8


def _span(text: str, colour: str, bold: bool = False) -> str:
    w = "font-weight:600;" if bold else ""
    return f'<span style="color:{colour};{w}">{html.escape(text)}</span>'


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    th = "".join(f'<th style="text-align:left;padding:1px 6px 1px 0">{html.escape(h)}</th>' for h in header)
    body = "".join(
        "<tr>" + "".join(f'<td style="padding:1px 6px 1px 0">{c}</td>' for c in row) + "</tr>" for row in rows
    )
    return f'<table style="font-size:0.78em;border-collapse:collapse;width:100%"><tr>{th}</tr>{body}</table>'


def _section(title: str) -> str:
    return f'<div style="font-weight:600;margin:6px 0 2px 0;font-size:0.85em">{html.escape(title)}</div>'


def command_latency_html(s: StatusSnapshot) -> str:
    """The "command latency" row: the robot's own measurement when it has one, and the ping estimate.

    The robot times station publish -> command applied only when the station runs on its host
    (one monotonic clock; ``command_apply_ms``). Across hosts the ui's own ping round trips to the
    robot and the station stand in: half of one is a one-way estimate, and is labelled so.
    """
    parts = []
    robot = s.stats.get("robot")
    measured = robot[1].latencies_ms.get("command_apply_ms") if robot is not None else None
    if measured is not None and measured[3] > 0:
        p50, p99, _mx, n = measured
        parts.append(
            _span(f"p50 {p50:.2f} / p99 {p99:.2f} ms", _GREEN, True)
            + f" station publish → robot applied (measured on the robot's clock, {n} commands)"
        )
    else:
        parts.append(_span("not measured", _GREY, True) + " (the robot times it only with the station on its host)")
    est = []
    for service, one_way in sorted(s.ping_one_way_ms.items()):
        if one_way is None:
            est.append(f"{html.escape(service)} no echo yet")
        else:
            est.append(f"{html.escape(service)} ≈ {one_way[0]:.2f} ms (p99 {one_way[1]:.2f})")
    if est:
        parts.append("one-way estimate, half the ui's ping round trip: " + ", ".join(est))
    return "<br>".join(parts)


#: What to do when TELEOP is refused for the deviation, where the operator reads it.
ALIGN_HINT = (
    "TELEOP is refused while a leader joint is farther than {limit:.2f} rad from its follower: move the leader arms "
    "to the follower's pose (red joints), then engage. In simulation: the scripted operator does this itself; "
    "driving from the browser, press \u201cHands to the robot's pose\u201d."
)


def deviation_html(state: m.RobotState, cmd: m.WholeBodyCommand | None, limit_rad: float) -> str:
    """Per-joint |leader - follower| (rad) of each arm, joints over the engage limit in red, and what to do."""
    if cmd is None or cmd.arm_joint_names != state.arm_joint_names:
        return _span("no fresh leader command", _GREY)
    dev = np.abs(np.asarray(cmd.arm_q_rad, dtype=np.float64) - np.asarray(state.arm_q_rad, dtype=np.float64))
    lines = []
    n_arm = 6
    for a in range(dev.size // n_arm):
        name = html.escape(state.arm_joint_names[a * n_arm].rsplit("_", 1)[0])
        cells = []
        for j in range(n_arm):
            d = float(dev[a * n_arm + j])
            text = f"J{j + 1} {d:.2f}"
            cells.append(_span(text, _RED, True) if d > limit_rad else html.escape(text))
        lines.append(f"{name}: " + " ".join(cells))
    out = "<br>".join(lines)
    if float(dev.max(initial=0.0)) > limit_rad and state.mode not in ("TELEOP", "POLICY"):
        out += "<br>" + _span(ALIGN_HINT.format(limit=limit_rad), _RED)
    return out


def status_html(s: StatusSnapshot) -> str:
    """The status panel's HTML: stale streams and missing services in red."""
    parts: list[str] = ['<div style="font-family:sans-serif">']
    # -- robot -----------------------------------------------------------------------
    parts.append(_section("Robot"))
    if s.robot is None:
        parts.append(_span("no robot state received", _RED, True))
        parts.append(_table(("", ""), [["command latency", command_latency_html(s)]]))
    else:
        st = s.robot.msg
        mode_col = {"TELEOP": _GREEN, "POLICY": _GREEN, "HOLD": _AMBER, "ESTOP": _RED, "DISABLED": _GREY}
        rows = [
            [
                "mode",
                _span(st.mode, mode_col.get(st.mode, _GREY), True)
                + (f" ({html.escape(st.hold_reason)})" if st.hold_reason else ""),
            ],
            [
                "watchdog",
                (_span("TRIPPED", _RED, True) if st.watchdog_tripped else _span("ok", _GREEN))
                + f" ({st.watchdog_events} events"
                + (
                    f", last at a {st.watchdog_trip_age_ms:.0f} ms old command)"
                    if st.watchdog_trip_age_ms >= 0
                    else ")"
                ),
            ],
            [
                "command age",
                _span(f"{st.command_age_ms:.1f} ms", _RED if st.watchdog_tripped else _GREEN)
                + f" (seq {st.last_command_seq})",
            ],
            ["command latency", command_latency_html(s)],
            ["leader − follower [rad]", deviation_html(st, s.command, s.engage_max_deviation_rad)],
            ["backend", html.escape(st.backend)],
        ]
        if st.faults:
            rows.append(["faults", _span(", ".join(st.faults), _RED, True)])
        if s.robot_stale:
            rows.append(["state", _span("STALE", _RED, True)])
        parts.append(_table(("", ""), rows))
    # -- feedback channels ----------------------------------------------------------
    parts.append(_section("Feedback channels"))
    if s.cue_status is None:
        parts.append(_span("no cue status (is the station up?)", _RED))
    else:
        cs = s.cue_status
        on = set(cs.channels_enabled)
        chans = " · ".join(
            _span(f"{c} {'on' if c in on else 'off'}", _GREEN if c in on else _GREY, True)
            for c in ("pedal", "force", "guidance")
        )
        parts.append(
            f'<div style="font-size:0.8em">{chans}'
            + (" " + _span("(stale)", _RED) if s.cue_status_stale else "")
            + "</div>"
        )
        rows = []
        for i, name in enumerate(cs.inputs):
            stale = bool(cs.stale[i]) if i < cs.stale.size else False
            age = float(cs.age_ms[i]) if i < cs.age_ms.size else float("nan")
            budget = float(cs.budget_ms[i]) if i < cs.budget_ms.size else float("nan")
            events = int(cs.stale_events[i]) if i < cs.stale_events.size else 0
            rows.append(
                [
                    html.escape(name),
                    _span("STALE" if stale else "fresh", _RED if stale else _GREEN),
                    f"{age:.0f} / {budget:.0f} ms",
                    str(events),
                ]
            )
        if rows:
            parts.append(_table(("cue input", "", "age / budget", "stale events"), rows))
        parts.append(operator_html(cs))
    # -- services ---------------------------------------------------------------------
    parts.append(_section("Services"))
    rows = []
    seen = {p.service: p for p in s.presence}
    for name in sorted(set(s.expected) | set(seen)):
        p = seen.get(name)
        up = p is not None and p.up
        state = _span("up", _GREEN, True) if up else _span("DOWN" if name in s.expected else "gone", _RED, True)
        st_info = s.stats.get(name)
        loops = lat = bad = ""
        if st_info is not None and up:
            stats = st_info[1]
            texts = []
            for lp in stats.loops:
                t = f"{lp.name} {lp.achieved_hz:.0f}/{lp.rate_hz:.0f} Hz"
                texts.append(_span(f"{t} ({lp.overruns} overruns)", _AMBER) if lp.overruns else html.escape(t))
            loops = ", ".join(texts)
            lat = ", ".join(f"{html.escape(k)} {v[0]:.2f}/{v[1]:.2f}" for k, v in sorted(stats.latencies_ms.items()))
            nbad = sum(stats.bad_messages.values())
            bad = _span(str(nbad), _RED, True) if nbad else "0"
        rows.append([html.escape(name), state, loops, lat, bad])
    parts.append(_table(("service", "", "loops (achieved/target)", "latency p50/p99 ms", "bad msgs"), rows))
    # -- streams ----------------------------------------------------------------------
    parts.append(_section("Streams"))
    rows = []
    for x in s.streams:
        if x.age_ms is None:
            age_txt = "unused" if x.optional else "never"
        elif x.age_ms < 10_000:
            age_txt = f"{x.age_ms:.0f} ms"
        else:
            age_txt = f"{x.age_ms / 1e3:.0f} s"
        col = _RED if x.stale else (_GREY if x.age_ms is None else _GREEN)
        rows.append([_span(x.name, col, x.stale), f"{x.rate_hz:.1f} Hz", _span(age_txt, col), str(x.gaps)])
    parts.append(_table(("stream", "rate", "age", "lost"), rows))
    # -- counters ---------------------------------------------------------------------
    parts.append(_section("Counters"))
    rows = []
    if s.robot is not None:
        st = s.robot.msg
        clamps = ", ".join(f"{k} {v}" for k, v in m.iter_fields(st.clamps))
        rows.append(["robot clamps", html.escape(clamps)])
        if st.clamped_now:
            rows.append(["clamping now", _span(", ".join(st.clamped_now), _AMBER, True)])
        rows.append(["robot bad messages", _span(str(st.bad_messages), _RED, True) if st.bad_messages else "0"])
    nbad_ui = sum(s.ui_bad_messages.values())
    rows.append(["ui bad messages", _span(str(nbad_ui), _RED, True) if nbad_ui else "0"])
    parts.append(_table(("", ""), rows))
    for note in s.notes:
        parts.append(f'<div style="font-size:0.78em;color:{_AMBER}">{html.escape(note)}</div>')
    parts.append("</div>")
    return "".join(parts)


# --------------------------------------------------------------------------- cameras


#: How a colour frame found its depth: the same capture's, the nearest earlier one (fallback), or none.
PAIRINGS = ("matched", "nearest earlier", "too old", "no depth", "overlay off", "waited")


@dataclass(frozen=True)
class ShownFrame:
    """What a camera panel shows now: the colour frame, the depth frame blended over it, how they were paired."""

    frame: m.CameraFrame
    depth: m.CameraFrame | None
    pairing: str
    image: np.ndarray
    caption: str


@dataclass
class _CameraView:
    name: str
    image: viser.GuiImageHandle
    caption: viser.GuiMarkdownHandle
    last_key: tuple[str, int] | None = None
    last_caption: str = ""
    #: When the newest colour frame first had to wait for its depth (ui clock); None while nothing waits.
    waiting_since_ns: int | None = None
    #: Replaced as a whole after each new image, so a reader in another thread sees one consistent frame.
    shown: ShownFrame | None = None


class CameraPanels:
    """Head and wrist images with the per-pixel reachability overlay.

    Each colour frame is blended with the depth frame of its own capture (same source and
    sequence, see :class:`~tripilot.services.ui.feeds.DepthBuffer`). That depth frame is larger
    and published after the colour frame, so a tick can fall between the two: the colour frame
    then stays unconsumed and the next tick tries again, for up to ``pair_wait_ms``; after that
    it takes the nearest earlier depth frame within ``pair_window_ms``, and only without one is
    it shown bare ("depth too old for this frame").
    """

    def __init__(
        self,
        gui: viser.GuiApi,
        cfg: CameraPanelConfig,
        feeds: Feeds,
        arms: Sequence[ArmField],
        colours: ReachColours,
        timing: Samples,
    ) -> None:
        self.cfg = cfg
        self.feeds = feeds
        self.arms = tuple(arms)
        self.colours = colours
        self.timing = timing
        self.overlay_on = cfg.overlay
        self.alpha = cfg.overlay_alpha
        self.frames_shown = 0
        self.overlays_done = 0
        self.pairings = dict.fromkeys(PAIRINGS, 0)
        blank = np.full((120, 160, 3), 40, dtype=np.uint8)
        self.views: dict[str, _CameraView] = {}
        for name in cfg.names:
            img = gui.add_image(blank, label=name, format="jpeg", jpeg_quality=cfg.jpeg_quality)
            cap = gui.add_markdown(f"*{name}: no frames yet*")
            self.views[name] = _CameraView(name, img, cap)

    def tick(self, now_ns: int) -> None:
        for name, view in self.views.items():
            rec = self.feeds.cameras[(name, "color")].get()
            if rec is None:
                continue
            frame = rec.msg
            key = (frame.header.source, frame.header.seq)
            if key == view.last_key:
                continue
            depth, pairing = self._pair(view, frame, now_ns)
            if pairing == "waited":
                self.pairings["waited"] += 1
                continue  # not consumed: the next tick looks again
            view.last_key = key
            view.waiting_since_ns = None
            self.pairings[pairing] += 1
            try:
                self._show(view, frame, depth, pairing, now_ns, rec.t_recv_ns)
            except ValueError as exc:  # a frame that decodes badly is skipped, never fatal
                log.warning("camera %s: frame %d not shown: %s", name, frame.header.seq, exc)

    def _pair(self, view: _CameraView, frame: m.CameraFrame, now_ns: int) -> tuple[m.CameraFrame | None, str]:
        """The depth frame to blend ``frame`` with, and how it was found ("waited": try again next tick)."""
        if not (self.overlay_on and self.arms):
            return None, "overlay off"
        buf = self.feeds.depth[view.name]
        window_ns = int(self.cfg.pair_window_ms * 1e6)
        own = buf.matching(frame, window_ns)
        if own is not None:
            return own.msg, "matched"
        if buf.received == 0:
            return None, "no depth"  # this camera sends no depth at all: nothing to wait for
        if view.waiting_since_ns is None:
            view.waiting_since_ns = now_ns
        if now_ns - view.waiting_since_ns < self.cfg.pair_wait_ms * 1e6:
            return None, "waited"
        earlier = buf.nearest_earlier(frame, window_ns)
        if earlier is not None:
            return earlier.msg, "nearest earlier"
        return None, "too old"

    def _show(
        self,
        view: _CameraView,
        frame: m.CameraFrame,
        depth: m.CameraFrame | None,
        pairing: str,
        now_ns: int,
        t_recv_ns: int,
    ) -> None:
        rgb = decode_color(frame)
        notes = {"too old": "depth too old for this frame", "no depth": "no depth"}
        note = notes.get(pairing, "")
        if depth is not None:
            t0 = time.perf_counter()
            depth_m = decode_depth_mm(depth).astype(np.float32) * np.float32(1e-3)
            res = reach_overlay(
                rgb,
                Intrinsics.of(frame),
                np.asarray(frame.T_base_camera),
                depth_m,
                Intrinsics.of(depth),
                np.asarray(depth.T_base_camera),
                self.arms,
                alpha=self.alpha,
                stride=self.cfg.overlay_stride,
                colours=self.colours,
            )
            rgb = res.image
            self.timing.add((time.perf_counter() - t0) * 1e3)
            self.overlays_done += 1
            reach = res.arm >= 0
            note = f"m̂ max {float(res.m_hat[reach].max()):.2f}" if reach.any() else "nothing in reach"
            if pairing == "nearest earlier":
                lag_ms = (frame.header.t_mono_ns - depth.header.t_mono_ns) * 1e-6
                note += f" (depth {lag_ms:.0f} ms older)"
        view.image.image = rgb
        self.frames_shown += 1
        age_ms = (now_ns - t_recv_ns) * 1e-6
        caption = f"**{view.name}** {frame.width}x{frame.height}" + (f" · {note}" if note else "")
        if caption != view.last_caption:
            view.caption.content = caption
            view.last_caption = caption
        view.shown = ShownFrame(frame, depth, pairing, rgb, caption)
        log.debug("camera %s frame %d shown (%s, %.0f ms old)", view.name, frame.header.seq, pairing, age_ms)


def operator_html(cs: m.CueStatus) -> str:
    """Which step of its route the station's scripted operator is running (empty without a script)."""
    if not cs.operator_step and cs.operator_steps == 0:
        return ""
    if cs.operator_done:
        text = _span(f"route finished after lap {cs.operator_lap}: standing still", _GREY, True)
    else:
        text = (
            f"step {cs.operator_step_index + 1}/{cs.operator_steps}: "
            + _span(html.escape(cs.operator_step), _GREEN, True)
            + f" (lap {cs.operator_lap})"
        )
    return f'<div style="font-size:0.8em" id="route-step">route: {text}</div>'
