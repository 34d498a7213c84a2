"""From an episode's raw log to aligned policy tuples (tab:app_timing).

Every stream is first put on the recorder's monotonic timeline: a sender's stamp minus that
service's clock offset (``#clock`` records; :mod:`tripilot.shared.clock`). A stream whose
service never answered a clock query falls back to the recorder's receive times (said so in the
episode's ``clock_offsets``). Then, per tuple:

* tuples sit on the station's command stamps, one every ``1 / rate_hz`` (the newest command at
  or just after each grid point); a grid point with no command for ``gap_ms`` is a gap: the
  tuple is kept, marked invalid, and its values are NaN, never the last command repeated;
* joint state is linearly interpolated to the tuple time between the two states around it
  (invalid if they are more than ``state_gap_ms`` apart: a restarted robot leaves a gap);
* each camera takes the nearest *earlier* frame by capture stamp within ``camera_window_ms``,
  else that camera is missing for the tuple; depth pairs with the colour frame of the same capture;
* lidar and clearance are the newest scan (within ``lidar_gap_ms``); cues the newest cue (within
  ``gap_ms``); discrete state (mode, faults, contacts) the newest state.
"""

from __future__ import annotations

import json
import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec
import numpy as np

from tripilot.shared import keys
from tripilot.shared import messages as m
from tripilot.shared.clock import ClockEstimate
from tripilot.shared.errors import MessageError

from .rawlog import read_log

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class AlignConfig:
    rate_hz: float = 50.0
    camera_window_ms: float = 50.0
    gap_ms: float = 200.0
    state_gap_ms: float = 100.0
    lidar_gap_ms: float = 500.0
    below_rate_fraction: float = 0.9


@dataclass(frozen=True)
class Stream:
    """A recorded stream: which key, which message, and which of its stamps is "when"."""

    name: str
    spec: keys.KeySpec
    cls: type[m.Message]
    group: str  # where its per-tuple fields go in the episode
    stamp: Callable[[Any], int] = lambda msg: int(msg.header.t_mono_ns)


#: Every stream the recorder keeps, besides the cameras. Adding one here records it.
STREAMS: dict[str, Stream] = {
    s.name: s
    for s in (
        Stream("command", keys.COMMAND, m.WholeBodyCommand, "command"),
        Stream("state", keys.ROBOT_STATE, m.RobotState, "state"),
        Stream("pedal_cue", keys.PEDAL_CUE, m.PedalCue, "cues/pedal"),
        Stream("arm_cue", keys.ARM_CUE, m.ArmCue, "cues/arm"),
        Stream("guidance_cue", keys.GUIDANCE_CUE, m.GuidanceCue, "cues/guidance"),
        Stream("cue_status", keys.CUE_STATUS, m.CueStatus, "cues/status"),
        Stream("clearance", keys.CLEARANCE, m.ClearanceProfile, "clearance"),
        Stream("lidar", keys.LIDAR_SCAN, m.LidarScan, "lidar"),
    )
}
CAMERA_PREFIX = "camera/"


def camera_stream(camera: str, stream: str) -> str:
    return f"{CAMERA_PREFIX}{camera}/{stream}"


def frame_key(stream_key: str, capture_ns: int, seq: int, source: str) -> str:
    """A camera record's key in the raw log: ``camera/<cam>/<stream>|capture_ns|seq|source``."""
    return f"{stream_key}|{capture_ns}|{seq}|{source}"


def numeric_fields(msg: Any, prefix: str = "") -> dict[str, np.ndarray]:
    """The fixed-shape numeric fields of a message (arrays, floats, ints, bools, twists, poses)."""
    out: dict[str, np.ndarray] = {}
    for name in msg.__struct_fields__:
        if name == "header":
            continue
        v = getattr(msg, name)
        key = prefix + name
        if isinstance(v, np.ndarray):
            if v.dtype.kind in "fiub":
                out[key] = v
        elif isinstance(v, bool):
            out[key] = np.asarray(v)
        elif isinstance(v, (int, float)):
            out[key] = np.asarray(float(v))
        elif isinstance(v, (m.Twist2D, m.Pose2D)):
            out[key] = np.asarray([float(getattr(v, f)) for f in v.__struct_fields__])
    return out


# --------------------------------------------------------------------------- loading


@dataclass
class Timed:
    t_ns: int  # on the recorder's timeline
    t_recv_ns: int
    msg: Any


@dataclass
class FrameRef:
    t_ns: int
    capture_ns: int
    seq: int
    source: str
    offset: int
    length: int


@dataclass
class StreamStats:
    received: int = 0
    dropped: int = 0  # sequence numbers that never arrived (per source)
    sources: list[str] = field(default_factory=list)
    last_seq: dict[str, int] = field(default_factory=dict)

    def see(self, source: str, seq: int) -> None:
        self.received += 1
        last = self.last_seq.get(source)
        if last is None:
            self.sources.append(source)
        elif seq > last + 1:
            self.dropped += seq - last - 1
        self.last_seq[source] = max(seq, last or 0)


@dataclass
class LoadedEpisode:
    path: Path
    meta: dict[str, Any]
    stop: dict[str, Any] | None
    clocks: dict[str, ClockEstimate]
    clock_info: dict[str, dict[str, Any]]
    streams: dict[str, list[Timed]]
    frames: dict[tuple[str, str], list[FrameRef]]
    stats: dict[str, StreamStats]
    t_start_ns: int
    t_end_ns: int
    bad_records: int = 0
    recorder_dropped: dict[str, int] = field(default_factory=dict)


def _service_of(source: str) -> str:
    return m.source_service(source)


def _to_local(clocks: dict[str, ClockEstimate], source: str, stamp_ns: int, t_recv_ns: int) -> int:
    """A sender's stamp on the recorder's timeline (its arrival time when that sender's clock is unknown)."""
    est = clocks.get(_service_of(source))
    return est.to_local_ns(stamp_ns) if est is not None else t_recv_ns


@dataclass
class FramesSoFar:
    """One camera's colour frames recorded so far, sorted by time on the recorder's timeline."""

    t_ns: np.ndarray
    offset: np.ndarray
    length: np.ndarray


class Collector:
    """Builds a :class:`LoadedEpisode` record by record: from a raw log (:func:`load`), or live.

    Live, the recorder feeds it the messages it has already decoded and validated, with each
    record's payload offset in the log, so closing an episode decodes nothing a second time.
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self.meta: dict[str, Any] = {}
        self.stop: dict[str, Any] | None = None
        self.clocks: dict[str, ClockEstimate] = {}
        self.clock_info: dict[str, dict[str, Any]] = {}
        self.raw: dict[str, list[tuple[int, Any]]] = {name: [] for name in STREAMS}
        self.frames_raw: dict[tuple[str, str], list[tuple[int, int, int, str, int, int]]] = {}
        self.stats: dict[str, StreamStats] = {}
        self.bad = 0
        self.t_first = self.t_last = 0
        self._lock = threading.Lock()
        # preview(): what was already put on the recorder's timeline, valid while the clocks are unchanged.
        self._clock_version = 0
        self._pv_version = -1
        self._pv_cmd: list[float] = []
        self._pv_frames: dict[str, list[tuple[int, int, int]]] = {}

    def _time(self, t_recv_ns: int) -> None:
        self.t_last = max(self.t_last, t_recv_ns)
        if not self.t_first:
            self.t_first = t_recv_ns

    def note(self, key: str, t_recv_ns: int, obj: Any) -> None:
        """One of the recorder's own records (#meta, #clock, #stop)."""
        with self._lock:
            self._time(t_recv_ns)
            if key == "#meta":
                self.meta = obj
            elif key == "#stop":
                self.stop = obj
            elif key == "#clock":
                for svc, est in obj.items():
                    e = ClockEstimate(
                        int(est["offset_ns"]),
                        int(est["rtt_ns"]),
                        int(est["samples"]),
                        int(est.get("wall_offset_ns", 0)),
                    )
                    prev = self.clocks.get(svc)
                    if prev is None or e.rtt_ns <= prev.rtt_ns:
                        if prev != e:
                            self._clock_version += 1
                        self.clocks[svc] = e
                        self.clock_info[svc] = {"host": est.get("host", ""), **e.as_dict()}

    def message(self, name: str, t_recv_ns: int, msg: Any) -> None:
        with self._lock:
            self._time(t_recv_ns)
            self.stats.setdefault(name, StreamStats()).see(msg.header.source, msg.header.seq)
            self.raw[name].append((t_recv_ns, msg))

    def frame(
        self, stream_key: str, t_recv_ns: int, capture_ns: int, seq: int, source: str, offset: int, length: int
    ) -> None:
        cam, stream = stream_key[len(CAMERA_PREFIX) :].split("/", 1)
        with self._lock:
            self._time(t_recv_ns)
            self.stats.setdefault(stream_key, StreamStats()).see(source, seq)
            self.frames_raw.setdefault((cam, stream), []).append((capture_ns, t_recv_ns, seq, source, offset, length))

    def preview(self, cameras: tuple[str, ...]) -> tuple[int, np.ndarray, dict[str, FramesSoFar]]:
        """So far: the episode's start, its sorted command times and each camera's colour frames.

        For the image prewriter, while the episode records; the same timeline as :meth:`finish`. Each call
        converts only what arrived since the last one (all again when a clock estimate changed).
        """
        with self._lock:
            if self._pv_version != self._clock_version:
                self._pv_version = self._clock_version
                self._pv_cmd, self._pv_frames = [], {}
            clocks = self.clocks
            stamp = STREAMS["command"].stamp
            cmds = self.raw["command"]
            self._pv_cmd.extend(_to_local(clocks, x.header.source, stamp(x), t) for t, x in cmds[len(self._pv_cmd) :])
            tc = np.sort(np.asarray(self._pv_cmd, dtype=np.float64))
            frames: dict[str, FramesSoFar] = {}
            for cam in cameras:
                raw = self.frames_raw.get((cam, "color"), [])
                done = self._pv_frames.setdefault(cam, [])
                done.extend((_to_local(clocks, src, cap, t), off, n) for cap, t, _seq, src, off, n in raw[len(done) :])
                arr = np.asarray(done, dtype=np.int64).reshape(-1, 3)
                order = np.argsort(arr[:, 0], kind="stable")
                arr = arr[order]
                frames[cam] = FramesSoFar(arr[:, 0].astype(np.float64), arr[:, 1], arr[:, 2])
            t_start = int(self.meta.get("t_start_ns", self.t_first))
        return t_start, tc[tc >= t_start], frames

    def finish(self, recorder_dropped: dict[str, int] | None = None) -> LoadedEpisode:
        with self._lock:
            clocks = dict(self.clocks)
            clock_info = dict(self.clock_info)

            def to_local(source: str, stamp_ns: int, t_recv_ns: int) -> int:
                return _to_local(clocks, source, stamp_ns, t_recv_ns)

            streams: dict[str, list[Timed]] = {}
            for name, items in self.raw.items():
                spec = STREAMS[name]
                timed = [Timed(to_local(x.header.source, spec.stamp(x), t), t, x) for t, x in items]
                timed.sort(key=lambda x: x.t_ns)
                streams[name] = timed
            frames: dict[tuple[str, str], list[FrameRef]] = {}
            for cs, items2 in self.frames_raw.items():
                refs = []
                for cap, t_recv, seq, src, off, n in items2:
                    t_local = to_local(src, cap, t_recv)
                    refs.append(FrameRef(t_local, t_local, seq, src, off, n))
                refs.sort(key=lambda r: r.t_ns)
                frames[cs] = refs
            for svc in {_service_of(x) for st in self.stats.values() for x in st.sources}:
                if svc not in clocks:
                    clock_info[svc] = {"method": "receive_time", "note": "no clock reply: aligned on arrival times"}
            stop = self.stop
            t_start = int(self.meta.get("t_start_ns", self.t_first))
            t_end = int(stop["t_stop_ns"]) if stop and "t_stop_ns" in stop else self.t_last
            dropped = dict((stop or {}).get("recorder_dropped", {}))
            dropped.update(recorder_dropped or {})
            return LoadedEpisode(
                path=self.path,
                meta=dict(self.meta),
                stop=stop,
                clocks=clocks,
                clock_info=clock_info,
                streams=streams,
                frames=frames,
                stats=dict(self.stats),
                t_start_ns=t_start,
                t_end_ns=t_end,
                bad_records=self.bad,
                recorder_dropped=dropped,
            )


def load(path: Path) -> LoadedEpisode:
    """Read a raw log (complete or torn) into timed streams; camera payloads stay on disk."""
    c = Collector(path)
    header_only = msgspec.msgpack.Decoder(tuple[str, str, int, msgspec.Raw])
    cam_head = msgspec.msgpack.Decoder(_CameraHead)
    for rec in read_log(path, with_payload=lambda k: not (k.startswith(CAMERA_PREFIX) and "|" in k)):
        if rec.key.startswith("#"):
            c.note(rec.key, rec.t_recv_ns, json.loads(rec.payload))
            continue
        if rec.key.startswith(CAMERA_PREFIX):
            stream_key, *index = rec.key.split("|", 3)
            if len(index) == 3:  # the index travels in the key: the image itself is not read
                cap, seq, source = int(index[0]), int(index[1]), index[2]
            else:
                try:
                    _magic, type_name, _v, body = header_only.decode(rec.payload)
                    if type_name != "CameraFrame":
                        raise MessageError("unexpected_type", type_name)
                    head = cam_head.decode(body)
                except (msgspec.DecodeError, MessageError):
                    c.bad += 1
                    continue
                cap = head.capture_t_mono_ns or head.header.t_mono_ns
                seq, source = head.header.seq, head.header.source
            c.frame(stream_key, rec.t_recv_ns, cap, seq, source, rec.offset, rec.length)
            continue
        spec = STREAMS.get(rec.key)
        if spec is None:
            continue
        try:
            msg = m.decode(rec.payload, expect=spec.cls)
        except MessageError:
            c.bad += 1
            continue
        c.message(rec.key, rec.t_recv_ns, msg)
    return c.finish()


class _CameraHead(msgspec.Struct, frozen=True, kw_only=True):
    """The parts of a CameraFrame the index needs (the image bytes are skipped, not copied)."""

    header: m.Header
    camera: str
    stream: str
    capture_t_mono_ns: int = 0


# --------------------------------------------------------------------------- aligning


@dataclass
class Aligned:
    """Per-tuple arrays keyed by their HDF5 path, plus the summary."""

    t_ns: np.ndarray  # (N,) recorder timeline
    arrays: dict[str, np.ndarray]
    frame_choice: dict[tuple[str, str], np.ndarray]  # (N,) index into loaded.frames[...] or -1
    lidar_choice: np.ndarray
    summary: dict[str, Any]
    gaps: list[dict[str, Any]]


def _newest_index(t_src: np.ndarray, t_q: np.ndarray, max_age_ns: float, max_ahead_ns: float = 0.0) -> np.ndarray:
    """For each query time, the newest source index with t_src <= t_q + ahead and age <= max_age; else -1."""
    if t_src.size == 0:
        return np.full(t_q.shape, -1, dtype=np.int64)
    idx = np.searchsorted(t_src, t_q + max_ahead_ns, side="right") - 1
    ok = idx >= 0
    age = np.where(ok, t_q - t_src[np.clip(idx, 0, None)], np.inf)
    ok &= age <= max_age_ns
    return np.where(ok, idx, -1)


def _stack(values: list[np.ndarray], idx: np.ndarray) -> np.ndarray:
    """values[idx] per tuple, NaN (or False / -1) where idx is -1; shapes must agree."""
    first = np.asarray(values[0])
    kind = first.dtype.kind
    fill: Any = np.nan if kind == "f" else (False if kind == "b" else -1)
    dtype = np.float32 if kind == "f" else (bool if kind == "b" else np.int64)
    rows = [np.asarray(v) for v in values]
    if any(r.shape != first.shape for r in rows):  # a sender changed a shape mid-episode: keep the first's
        rows = [r if r.shape == first.shape else np.full(first.shape, fill) for r in rows]
    out: np.ndarray = np.stack(rows)[np.clip(idx, 0, None)].astype(dtype)
    out[idx < 0] = fill
    return out


def _used(idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The distinct indices a tuple picks (at least one, for the shape) and each tuple's place among them."""
    used = np.unique(idx[idx >= 0])
    if used.size == 0:
        used = np.zeros(1, dtype=np.int64)
    return used, np.where(idx >= 0, np.searchsorted(used, idx), -1)


def _pick(items: list[Any], idx: np.ndarray, get: Callable[[Any], Any]) -> np.ndarray:
    """``get(items[i])`` per tuple, as :func:`_stack`; evaluated only for the items some tuple uses.

    Why: a close spends its time in per-message Python, and a 200 Hz state stream aligned at 50 Hz
    uses one message in four.
    """
    used, sub = _used(idx)
    return _stack([get(items[int(i)]) for i in used], sub)


def _gaps(valid: np.ndarray, t_rel_s: np.ndarray, stream: str) -> list[dict[str, Any]]:
    out = []
    k = 0
    n = valid.size
    while k < n:
        if not valid[k]:
            j = k
            while j < n and not valid[j]:
                j += 1
            out.append(
                {"stream": stream, "start_s": float(t_rel_s[k]), "end_s": float(t_rel_s[j - 1]), "tuples": j - k}
            )
            k = j
        else:
            k += 1
    return out


def tuple_times(
    tc: np.ndarray, t_start_ns: float, t_end_ns: float, cfg: AlignConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The policy tuples of an episode from its sorted command times: (grid, command index, tuple time).

    A grid at ``cfg.rate_hz`` from the first command; each grid point takes the newest command up to
    half a period ahead and within ``gap_ms`` (index -1: none). The tuple sits on its command's stamp;
    one that repeats the previous tuple's command (none came in between) sits on its grid time, so tuple
    times always increase. Only commands up to a grid point's half period ahead decide it, which is why
    the image prewriter can settle early tuples while the episode still records.
    """
    period_ns = 1e9 / cfg.rate_hz
    t0 = max(float(t_start_ns), float(tc[0]))
    n = int((min(float(t_end_ns), float(tc[-1])) - t0) // period_ns) + 1
    grid = t0 + np.arange(max(n, 1)) * period_ns
    cidx = _newest_index(tc, grid, cfg.gap_ms * 1e6, max_ahead_ns=0.5 * period_ns)
    valid = cidx >= 0
    repeated = np.zeros_like(valid)
    repeated[1:] = (cidx[1:] == cidx[:-1]) & valid[1:]
    t_q = np.where(valid & ~repeated, tc[np.clip(cidx, 0, None)], grid)
    return grid, cidx, t_q


def colour_choice(t_frames: np.ndarray, t_q: np.ndarray, cfg: AlignConfig) -> np.ndarray:
    """Per tuple, the index of the nearest earlier colour frame within the camera window (-1: missing)."""
    return _newest_index(t_frames, t_q, cfg.camera_window_ms * 1e6)


def align(ep: LoadedEpisode, cfg: AlignConfig, cameras: tuple[str, ...]) -> Aligned:
    period_ns = 1e9 / cfg.rate_hz
    gap_ns = cfg.gap_ms * 1e6
    cmds = [x for x in ep.streams["command"] if ep.t_start_ns <= x.t_ns <= ep.t_end_ns + gap_ns]
    if not cmds:
        raise ValueError(f"{ep.path.name}: no station commands during the episode: nothing to align on")
    tc = np.asarray([c.t_ns for c in cmds], dtype=np.float64)
    grid, cidx, t_q = tuple_times(tc, ep.t_start_ns, ep.t_end_ns, cfg)
    cmd_valid = cidx >= 0
    repeated = np.zeros_like(cmd_valid)
    repeated[1:] = (cidx[1:] == cidx[:-1]) & cmd_valid[1:]
    # A tuple is late when its command is older than one tuple period or repeats the previous one.
    age_ns = grid - tc[np.clip(cidx, 0, None)]
    late = cmd_valid & ((age_ns > period_ns) | repeated)
    t_rel = (t_q - float(ep.t_start_ns)) * 1e-9
    arrays: dict[str, np.ndarray] = {}
    gaps: list[dict[str, Any]] = _gaps(cmd_valid, t_rel, "command")

    # -- commands: action (14) and base action (3), the parts of the fused twist, the teleop flag.
    cm = [c.msg for c in cmds]
    arrays["action"] = _pick(
        cm, cidx, lambda x: np.concatenate([x.arm_q_rad[:6], x.gripper_m[:1], x.arm_q_rad[6:12], x.gripper_m[1:2]])
    )
    arrays["base_action"] = _pick(cm, cidx, lambda x: x.base_twist.as_array())
    arrays["command/base_twist_pedal"] = _pick(cm, cidx, lambda x: x.base_twist_pedal.as_array())
    arrays["command/base_twist_intent"] = _pick(cm, cidx, lambda x: x.base_twist_intent.as_array())
    arrays["command/teleop"] = _pick(cm, cidx, lambda x: np.asarray(bool(x.teleop)))
    arrays["command/valid"] = cmd_valid
    arrays["command/age_ms"] = np.where(cmd_valid, age_ns * 1e-6, np.nan).astype(np.float32)
    # When the station sent the tuple's command (a tuple that repeats one sits on its grid time instead).
    stamp = (tc[np.clip(cidx, 0, None)] - float(ep.t_start_ns)) * 1e-9
    arrays["command/stamp_s"] = np.where(cmd_valid, stamp, np.nan)

    # -- joint state, linearly interpolated; discrete fields from the newest state.
    states = ep.streams["state"]
    ts = np.asarray([s.t_ns for s in states], dtype=np.float64)
    st_gap = cfg.state_gap_ms * 1e6
    if ts.size >= 1:
        j = np.searchsorted(ts, t_q, side="right")
        lo = np.clip(j - 1, 0, ts.size - 1)
        hi = np.clip(j, 0, ts.size - 1)
        span = ts[hi] - ts[lo]
        inside = (j > 0) & (j < ts.size) & (span <= st_gap)
        # Before the first or after the last state only a state at the very instant counts: holding the
        # last value would be a stale fill.
        at_end = (np.abs(t_q - ts[lo]) <= 2e6) | (np.abs(ts[hi] - t_q) <= 2e6)
        edge = ((j == 0) | (j == ts.size)) & at_end
        st_valid = (inside | edge) & cmd_valid
        w = np.where(span > 0, (t_q - ts[lo]) / np.where(span > 0, span, 1.0), 0.0)
        w = np.clip(np.where(inside, w, np.where(j == 0, 1.0, 0.0)), 0.0, 1.0)[:, None]
        sm = [s.msg for s in states]

        rows = np.unique(np.concatenate([lo, hi]))  # the states an interpolation touches
        lo_r, hi_r = np.searchsorted(rows, lo), np.searchsorted(rows, hi)

        def interp(get: Callable[[Any], np.ndarray]) -> np.ndarray:
            a = np.stack([np.asarray(get(sm[int(i)]), dtype=np.float64) for i in rows])
            v = a[lo_r] * (1 - w) + a[hi_r] * w
            v[~st_valid] = np.nan
            out: np.ndarray = v.astype(np.float32)
            return out

        def qorder(q: np.ndarray, g: np.ndarray) -> np.ndarray:
            return np.concatenate([q[:6], g[:1], q[6:12], g[1:2]])

        arrays["observations/qpos"] = interp(lambda x: qorder(x.arm_q_rad, x.gripper_m))
        arrays["observations/qvel"] = interp(lambda x: qorder(x.arm_dq_radps, np.zeros(2)))
        arrays["observations/effort"] = interp(lambda x: qorder(x.arm_tau_nm, x.gripper_effort_nm))
        arrays["observations/base_velocity"] = interp(lambda x: x.base_twist.as_array())
        arrays["state/base_pose"] = interp(
            lambda x: np.asarray([x.base_pose.x_m, x.base_pose.y_m, x.base_pose.yaw_rad])
        )
        arrays["state/arm_q_target_rad"] = interp(lambda x: x.arm_q_target_rad)
        arrays["state/base_twist_applied"] = interp(lambda x: x.base_twist_applied.as_array())
        newest = np.where(st_valid, _newest_index(ts, t_q, st_gap + period_ns, period_ns), -1)
        arrays["state/mode"] = np.asarray([m.MODES.index(sm[i].mode) if i >= 0 else -1 for i in newest], dtype=np.int8)
        arrays["state/watchdog_tripped"] = _pick(sm, newest, lambda x: np.asarray(x.watchdog_tripped))
        arrays["state/command_age_ms"] = _pick(sm, newest, lambda x: np.asarray(x.command_age_ms))
        arrays["state/fault_active"] = _pick(sm, newest, lambda x: np.asarray(bool(x.faults)))
        arrays["sim/contacts"] = _pick(sm, newest, lambda x: np.asarray(int(x.contacts)))
        arrays["sim/collision_events"] = _pick(sm, newest, lambda x: np.asarray(int(x.collision_events)))
        arrays["sim/reward"] = _pick(sm, newest, lambda x: np.asarray(int(x.task_reward), dtype=np.int8))
        arrays["state/valid"] = st_valid
        faults = sorted({f for x in sm for f in x.faults})
    else:
        st_valid = np.zeros(t_q.shape, dtype=bool)
        arrays["state/valid"] = st_valid
        faults = []
        for k, width in (
            ("observations/qpos", 14),
            ("observations/qvel", 14),
            ("observations/effort", 14),
            ("observations/base_velocity", 3),
            ("state/base_pose", 3),
        ):
            arrays[k] = np.full((t_q.size, width), np.nan, dtype=np.float32)
    gaps += _gaps(st_valid | ~cmd_valid, t_rel, "state")

    # -- cues, status, clearance: the newest message within its budget; every fixed-shape numeric field.
    for name, budget_ns in (
        ("pedal_cue", gap_ns),
        ("arm_cue", gap_ns),
        ("guidance_cue", gap_ns),
        ("cue_status", 3 * gap_ns),
        ("clearance", cfg.lidar_gap_ms * 1e6),
    ):
        spec = STREAMS[name]
        items = ep.streams[name]
        tt = np.asarray([x.t_ns for x in items], dtype=np.float64)
        idx = _newest_index(tt, t_q, budget_ns)
        valid = idx >= 0
        arrays[f"{spec.group}/valid"] = valid
        if items:
            used, sub = _used(idx)
            fields = [numeric_fields(items[int(i)].msg) for i in used]
            for fname in fields[0]:
                if all(fname in f and f[fname].shape == fields[0][fname].shape for f in fields):
                    arrays[f"{spec.group}/{fname}"] = _stack([f[fname] for f in fields], sub)
        if name == "cue_status" and items:
            arrays["cues/channels"] = _pick(
                items, idx, lambda x: np.asarray([c in x.msg.channels_enabled for c in ("pedal", "force", "guidance")])
            )
        gaps += _gaps(valid | ~cmd_valid, t_rel, name)
    if "clearance/clearance_m" in arrays:
        prof = arrays["clearance/clearance_m"].astype(np.float64)
        arrays["clearance/min_m"] = np.nanmin(np.where(np.isnan(prof), np.inf, prof), axis=1).astype(np.float32)
        arrays["clearance/min_m"][~arrays["clearance/valid"]] = np.nan
        arrays["clearance/along_command_m"] = along_direction(prof, arrays["base_action"].astype(np.float64))

    # -- lidar: the newest scan (stored once per scan, indexed per tuple).
    scans = ep.streams["lidar"]
    tl = np.asarray([x.t_ns for x in scans], dtype=np.float64)
    lidar_idx = _newest_index(tl, t_q, cfg.lidar_gap_ms * 1e6)
    arrays["lidar/valid"] = lidar_idx >= 0

    # -- cameras: nearest earlier colour frame within the window; depth of the same capture.
    choice: dict[tuple[str, str], np.ndarray] = {}
    missing: dict[str, int] = {}
    for cam in cameras:
        col = ep.frames.get((cam, "color"), [])
        tcol = np.asarray([f.t_ns for f in col], dtype=np.float64)
        ci = colour_choice(tcol, t_q, cfg)
        choice[(cam, "color")] = ci
        missing[cam] = int(np.count_nonzero((ci < 0) & cmd_valid))
        dep = ep.frames.get((cam, "depth"), [])
        if dep:
            tdep = np.asarray([f.t_ns for f in dep], dtype=np.float64)
            di = np.full(ci.shape, -1, dtype=np.int64)
            ok = ci >= 0
            if ok.any():
                want = tcol[ci[ok]]
                k = np.clip(np.searchsorted(tdep, want), 0, tdep.size - 1)
                k2 = np.clip(k - 1, 0, tdep.size - 1)
                best = np.where(np.abs(tdep[k] - want) <= np.abs(tdep[k2] - want), k, k2)
                close = np.abs(tdep[best] - want) <= 5e6  # same capture: same stamp, give or take a rounding
                di[np.nonzero(ok)[0][close]] = best[close]
            choice[(cam, "depth")] = di
    valid = cmd_valid & st_valid
    duration_s = (ep.t_end_ns - ep.t_start_ns) * 1e-9
    n_valid = int(np.count_nonzero(valid))
    achieved = n_valid / duration_s if duration_s > 0 else 0.0
    dropped = {k: v.dropped for k, v in ep.stats.items()}
    for k, v in ep.recorder_dropped.items():
        dropped[k] = dropped.get(k, 0) + int(v)
    summary = {
        "tuples": int(t_q.size),
        "valid_tuples": n_valid,
        "duration_s": duration_s,
        "achieved_hz": achieved,
        "rate_hz": cfg.rate_hz,
        "below_rate": bool(achieved < cfg.below_rate_fraction * cfg.rate_hz),
        "late_tuples": int(np.count_nonzero(late)),
        "received": {k: v.received for k, v in ep.stats.items()},
        "dropped": dropped,
        "camera_missing": missing,
        "gaps": len(gaps),
        "bad_records": ep.bad_records,
        "sources": {k: v.sources for k, v in ep.stats.items()},
        "faults_seen": faults,
    }
    arrays["timestamp_s"] = t_rel.astype(np.float64)
    arrays["valid"] = valid
    return Aligned(t_ns=t_q, arrays=arrays, frame_choice=choice, lidar_choice=lidar_idx, summary=summary, gaps=gaps)


def along_direction(profile: np.ndarray, twist: np.ndarray, min_speed: float = 1e-3) -> np.ndarray:
    """Clearance along each tuple's commanded planar direction (NaN when the base is not asked to move)."""
    n_bins = profile.shape[1]
    ang = np.arctan2(twist[:, 1], twist[:, 0])
    b = np.floor((ang + np.pi) / (2 * np.pi / n_bins)).astype(np.int64) % n_bins
    out = profile[np.arange(profile.shape[0]), b]
    moving = np.hypot(twist[:, 0], twist[:, 1]) > min_speed
    return np.where(moving, out, np.nan).astype(np.float32)
