"""Rolling-window time plots (viser's uPlot): efforts, reflected torques, pedal, clearance, manipulability.

Samples are taken by the dashboard's loop from the latest messages, at most
``plot_sample_hz`` and only when the source message is new, into fixed-size
ring buffers (no allocation per sample). Each redraw sends the plot's window
with times relative to now (seconds, <= 0); gaps (stale streams) show as NaN
breaks instead of a line drawn across them.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import viser
from viser import uplot

from tripilot.shared.transport import Received

from .feeds import Feeds

JOINT_COLOURS = ("#e6194b", "#3cb44b", "#4363d8", "#f58231", "#911eb4", "#42d4f4")
AXIS_COLOURS = ("#e6194b", "#3cb44b", "#4363d8")


class RollingBuffer:
    """The last ``capacity`` samples of ``n`` channels with their times (seconds)."""

    def __init__(self, n: int, capacity: int) -> None:
        self.n = n
        self.capacity = capacity
        self._t = np.full(capacity, np.nan)
        self._v = np.full((capacity, n), np.nan)
        self._i = 0
        self._count = 0

    def add(self, t_s: float, values: Sequence[float] | np.ndarray) -> None:
        v = np.asarray(values, dtype=np.float64).reshape(-1)
        if v.shape[0] != self.n:
            raise ValueError(f"expected {self.n} values, got {v.shape[0]}")
        self._t[self._i] = t_s
        self._v[self._i] = v
        self._i = (self._i + 1) % self.capacity
        self._count = min(self._count + 1, self.capacity)

    def gap(self, t_s: float) -> None:
        """Break the lines: a NaN sample (uPlot draws no segment through it)."""
        self.add(t_s, np.full(self.n, np.nan))

    def __len__(self) -> int:
        return self._count

    def last(self) -> tuple[float, np.ndarray] | None:
        """The newest sample (time, values), or None when empty."""
        if self._count == 0:
            return None
        j = (self._i - 1) % self.capacity
        return float(self._t[j]), self._v[j].copy()

    def window(self, now_s: float, span_s: float) -> tuple[np.ndarray, np.ndarray]:
        """(times relative to now, values (k, n)) of the samples in the last ``span_s``, oldest first."""
        if self._count == 0:
            return np.zeros(0), np.zeros((0, self.n))
        idx = (self._i - self._count + np.arange(self._count)) % self.capacity
        t = self._t[idx]
        keep = t >= now_s - span_s
        return t[keep] - now_s, self._v[idx][keep]


@dataclass(frozen=True)
class PlotSpec:
    """One plot: its title, series labels/colours, unit, and how to sample it from the feeds."""

    title: str
    labels: tuple[str, ...]
    colours: tuple[str, ...]
    unit: str
    sample: Callable[[Feeds], tuple[Received[Any], np.ndarray] | None]
    dashed: tuple[bool, ...] = ()


def _state_tau(side: int) -> Callable[[Feeds], tuple[Received[Any], np.ndarray] | None]:
    def sample(feeds: Feeds) -> tuple[Received[Any], np.ndarray] | None:
        rec = feeds.robot_state.get()
        if rec is None:
            return None
        return rec, rec.msg.arm_tau_nm[6 * side : 6 * side + 6]

    return sample


def _cue_tau(side: int) -> Callable[[Feeds], tuple[Received[Any], np.ndarray] | None]:
    def sample(feeds: Feeds) -> tuple[Received[Any], np.ndarray] | None:
        rec = feeds.arm_cue.get()
        if rec is None:
            return None
        return rec, rec.msg.tau_ff_nm[6 * side : 6 * side + 6]

    return sample


def _pedal(feeds: Feeds) -> tuple[Received[Any], np.ndarray] | None:
    rec = feeds.pedal_cue.get()
    if rec is None:
        return None
    c = rec.msg
    return rec, np.concatenate([c.pedal_q_rad[:3], c.spring_centre_rad[:3]])


def _clearance(feeds: Feeds) -> tuple[Received[Any], np.ndarray] | None:
    rec = feeds.pedal_cue.get()
    if rec is None:
        return None
    return rec, np.array([rec.msg.clearance_m, rec.msg.weight_filtered])


def _manip(m_min: float) -> Callable[[Feeds], tuple[Received[Any], np.ndarray] | None]:
    def sample(feeds: Feeds) -> tuple[Received[Any], np.ndarray] | None:
        rec = feeds.guidance_cue.get()
        if rec is None:
            return None
        mh = np.asarray(rec.msg.m_hat, dtype=np.float64).reshape(-1)[:2]
        if mh.size < 2:
            mh = np.pad(mh, (0, 2 - mh.size), constant_values=np.nan)
        return rec, np.array([mh[0], mh[1], m_min])

    return sample


def default_plots(m_min: float) -> tuple[PlotSpec, ...]:
    """The dashboard's plots (tab:app_control names in the labels)."""
    joints = tuple(f"J{i}" for i in range(1, 7))
    axes = ("x", "y", "yaw")
    return (
        PlotSpec("Left follower effort τ_fol [N·m]", joints, JOINT_COLOURS, "N·m", _state_tau(0)),
        PlotSpec("Left leader feed-forward τ_ff [N·m]", joints, JOINT_COLOURS, "N·m", _cue_tau(0)),
        PlotSpec("Right follower effort τ_fol [N·m]", joints, JOINT_COLOURS, "N·m", _state_tau(1)),
        PlotSpec("Right leader feed-forward τ_ff [N·m]", joints, JOINT_COLOURS, "N·m", _cue_tau(1)),
        PlotSpec(
            "Pedal q (solid) and spring centre (dashed) [rad]",
            tuple(f"q {a}" for a in axes) + tuple(f"centre {a}" for a in axes),
            AXIS_COLOURS + AXIS_COLOURS,
            "rad",
            _pedal,
            dashed=(False, False, False, True, True, True),
        ),
        PlotSpec(
            "Clearance along the commanded direction [m], weight w",
            ("r(d) [m]", "w filtered"),
            ("#4363d8", "#e6194b"),
            "m",
            _clearance,
        ),
        PlotSpec(
            "Manipulability m̂",
            ("left", "right", "m_min"),
            ("#4363d8", "#f58231", "#888888"),
            "",
            _manip(m_min),
            dashed=(False, False, True),
        ),
    )


class Plots:
    """The plot widgets and their buffers. :meth:`sample` and :meth:`redraw` run in the ui loop."""

    def __init__(self, gui: viser.GuiApi, specs: Sequence[PlotSpec], window_s: float, sample_hz: float) -> None:
        self.specs = tuple(specs)
        self.window_s = window_s
        self._min_dt_ns = int(1e9 / sample_hz)
        cap = int(window_s * sample_hz * 1.5) + 8
        self.buffers = [RollingBuffer(len(s.labels), cap) for s in self.specs]
        self._last_src_ns = [0 for _ in self.specs]
        self._last_src: list[Received[Any] | None] = [None for _ in self.specs]
        self.handles: list[viser.GuiUplotHandle] = []
        for spec in self.specs:
            series: list[uplot.Series] = [{"label": "t [s]"}]
            for i, (label, colour) in enumerate(zip(spec.labels, spec.colours, strict=True)):
                s: dict[str, Any] = {"label": label, "stroke": colour, "width": 1.5, "spanGaps": False}
                if spec.dashed and spec.dashed[i]:
                    s["dash"] = [6, 4]
                series.append(s)  # type: ignore[arg-type]
            empty = tuple(np.zeros(0) for _ in range(len(spec.labels) + 1))
            self.handles.append(
                gui.add_uplot(
                    empty,
                    tuple(series),
                    title=spec.title,
                    scales={"x": {"time": False, "range": (-window_s, 0.0)}},
                    aspect=2.2,
                )
            )

    def sample(self, feeds: Feeds, now_ns: int) -> None:
        """Add one sample per plot whose source has a message newer than the last sampled one."""
        for i, spec in enumerate(self.specs):
            got = spec.sample(feeds)
            if got is None:
                continue
            rec, values = got
            t_ns = rec.t_recv_ns
            if t_ns == self._last_src_ns[i] or now_ns - self._last_src_ns[i] < self._min_dt_ns:
                continue
            if self._last_src_ns[i] and t_ns - self._last_src_ns[i] > 4 * self._min_dt_ns + 200_000_000:
                self.buffers[i].gap(self._last_src_ns[i] * 1e-9 + 1e-3)
            self._last_src_ns[i] = t_ns
            self._last_src[i] = rec
            self.buffers[i].add(t_ns * 1e-9, values)

    def redraw(self, now_ns: int) -> None:
        for buf, handle in zip(self.buffers, self.handles, strict=True):
            newest = buf.last()
            if newest is None:
                continue
            # A message that arrived after the tick began is "now", not in the future (x stays <= 0).
            now_s = max(now_ns * 1e-9, newest[0])
            t, v = buf.window(now_s, self.window_s)
            handle.data = (t, *(v[:, j] for j in range(v.shape[1])))

    def sampled(self, index: int) -> Received[Any] | None:
        """The message the newest sample of one plot was taken from (its time is that message's arrival)."""
        return self._last_src[index]

    def latest(self, index: int) -> np.ndarray | None:
        """The newest sample of one plot (for tests and the status line)."""
        got = self.buffers[index].last()
        return None if got is None else got[1]
