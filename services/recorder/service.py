"""The recorder service: synchronized whole-body demonstrations, on any host, over Zenoh.

It subscribes to everything a demonstration is made of (robot state, the station's commands,
every cue and the cue status with the channel switches, lidar scans and clearance profiles,
camera colour and depth) and, while an episode runs, appends each message as it arrived to the
episode's raw log (:mod:`.rawlog`; on disk within ``flush_s``). Closing an episode aligns the
log into the HDF5 episode (:mod:`.align`, :mod:`.episode`) in a thread of its own.

Episodes are driven through the ``recorder/control`` queryable (``tripilot record``, the
dashboard): start, stop, discard, rerecord, status, and a NASA-TLX for a saved episode. Between
episodes there is a reset phase (``reset_s``) with a countdown on ``recorder/status``.

Clocks: every service answers ``clock/<service>``; the recorder asks each one it hears from
(``clock_probes`` exchanges, again every ``clock_every_s``) and logs the estimates, so the
episode is aligned on one timeline even when hosts' clocks differ by seconds.

    tripilot recorder --connect tcp/ROUTER:7447 --robot-id lab1 --set recording.dataset=data/pick
"""

from __future__ import annotations

import dataclasses
import errno
import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import zenoh

from tripilot.shared import description as desc
from tripilot.shared import keys
from tripilot.shared import messages as m
from tripilot.shared.clock import ClockEstimate, ClockSample, estimate
from tripilot.shared.config import section, setting
from tripilot.shared.errors import ConfigError, MessageError
from tripilot.shared.loop import Every, RateLoop
from tripilot.shared.runtime import ServiceBase
from tripilot.shared.transport import Node

from .align import CAMERA_PREFIX, STREAMS, AlignConfig, Collector, camera_stream, frame_key
from .episode import ImagePrewriter, close_log, episode_path, next_index, set_tlx, software_version
from .rawlog import LogWriter, Opener

log = logging.getLogger(__name__)

CHANNEL_NAMES = ("pedal", "force", "guidance")


@dataclass(frozen=True)
class RecordingConfig:
    dataset: str = setting("episodes", "Dataset folder: one episode_NNNNNN.hdf5 per episode (created if missing)")
    task: str = setting("demo", "Task name stored with each episode (record start --task overrides)")
    operator: str = setting("operator", "Operator name stored with each episode")
    condition: str = setting("", "Ablation condition label; empty: named after the channels on (full, no_pedal, ...)")
    rig: str = setting("", "Rig or simulation config to note in each episode (e.g. rig.toml, scene room)")
    rate_hz: float = setting(50.0, "Policy tuple rate, aligned to command stamps (tab:app_timing)", min=1.0, max=200.0)
    cameras: tuple[str, ...] = setting(desc.CAMERA_NAMES, "Cameras to record")
    camera_window_ms: float = setting(
        50.0, "A tuple takes the nearest earlier frame within this, else the camera is missing", min=1.0, unit="ms"
    )
    gap_ms: float = setting(200.0, "Commands or cues older than this at a tuple are a gap", min=10.0, unit="ms")
    state_gap_ms: float = setting(
        100.0, "Joint states further apart than this are not interpolated across (a gap)", min=5.0, unit="ms"
    )
    lidar_gap_ms: float = setting(500.0, "A scan or clearance profile older than this is a gap", min=50.0, unit="ms")
    below_rate_fraction: float = setting(
        0.9, "Flag an episode whose valid tuples came at less than this fraction of rate_hz", min=0.0, max=1.0
    )
    reset_s: float = setting(5.0, "Reset phase between episodes (countdown on recorder/status)", min=0.0, unit="s")
    auto_start: bool = setting(False, "Start the next episode by itself when the reset phase ends")
    max_episode_s: float = setting(900.0, "Stop an episode that runs this long", min=1.0, unit="s")
    flush_s: float = setting(0.25, "Raw log reaches the OS at least this often (SIGKILL loses at most this)", min=0.01)
    fsync_s: float = setting(1.0, "Raw log reaches the disk (fsync) at least this often", min=0.05, max=1.0, unit="s")
    max_queue_mb: float = setting(512.0, "Camera frames are dropped (and counted) beyond this much unwritten", min=8)
    keep_raw: bool = setting(False, "Keep each episode's raw log beside its HDF5 file (as episode_NNNNNN.raw)")
    prewrite_images: bool = setting(
        True,
        "Write the episode's camera rows into its HDF5 file while recording, so that closing it only adds the "
        "last second and the small arrays (false: the close writes them all)",
    )
    depth: Literal["raw_log", "hdf5", "off"] = setting(
        "raw_log",
        "Depth frames: stay in the episode's raw log, kept as episode_NNNNNN.raw and referenced from the HDF5 "
        "(closing copies nothing: fast); copied into the HDF5 (self-contained, slower to close); or not recorded",
    )
    clock_probes: int = setting(8, "Clock exchanges per service per estimate (the smallest round trip wins)", min=1)
    clock_every_s: float = setting(10.0, "Re-estimate clock offsets this often", min=0.5, unit="s")
    status_hz: float = setting(2.0, "recorder/status publish rate", min=0.2, max=50.0, unit="Hz")

    def validate(self) -> None:
        unknown = [c for c in self.cameras if c not in desc.CAMERA_NAMES]
        if unknown:
            raise ConfigError(f"unknown camera(s) {unknown}; cameras: {', '.join(desc.CAMERA_NAMES)}", field="cameras")

    def align_config(self) -> AlignConfig:
        return AlignConfig(
            rate_hz=self.rate_hz,
            camera_window_ms=self.camera_window_ms,
            gap_ms=self.gap_ms,
            state_gap_ms=self.state_gap_ms,
            lidar_gap_ms=self.lidar_gap_ms,
            below_rate_fraction=self.below_rate_fraction,
        )


@dataclass(frozen=True)
class RecorderServiceConfig(ServiceBase):
    recording: RecordingConfig = section(RecordingConfig, "Episodes, alignment and durability")


def add_arguments(p: Any) -> None:
    p.add_argument("--dataset", metavar="DIR", help="dataset folder (recording.dataset)")
    p.add_argument("--task", help="task name (recording.task)")
    p.add_argument("--operator", help="operator name (recording.operator)")


def overrides_from_args(args: Any) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name in ("dataset", "task", "operator"):
        v = getattr(args, name, None)
        if v:
            out[f"recording.{name}"] = v
    return out


def condition_name(channels: dict[str, bool]) -> str:
    """The ablation condition a channel set stands for: full, none, or no_<off channels>."""
    off = [c for c in CHANNEL_NAMES if not channels.get(c, False)]
    if not off:
        return "full"
    if len(off) == len(CHANNEL_NAMES):
        return "none"
    return "no_" + "_".join(off)


def _disk_error_text(exc: OSError, where: Path) -> str:
    if exc.errno == errno.ENOSPC:
        why = "disk full (no space left on device)"
    elif exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        why = "folder not writable"
    else:
        why = exc.strerror or str(exc)
    return f"{why}: {where}: {exc}"


@dataclass
class _Episode:
    index: int
    log_path: Path
    writer: LogWriter
    collector: Collector
    t_start_ns: int
    task: str
    condition: str
    channels: dict[str, bool] | None
    received: dict[str, int]
    prewriter: ImagePrewriter | None = None


class Recorder:
    """Episodes, subscriptions and the control queryable of one recorder (see the module docstring)."""

    def __init__(self, cfg: RecorderServiceConfig, node: Node, *, opener: Opener | None = None) -> None:
        self.cfg = cfg
        self.rc = cfg.recording
        self.node = node
        self.dataset = Path(self.rc.dataset).expanduser()
        self._opener = opener
        self._lock = threading.RLock()
        self.state: m.RecorderState = "idle"
        self.error = ""
        self.episode: _Episode | None = None
        self._reset_until = 0.0
        self._closing: threading.Thread | None = None
        self.last: m.EpisodeSummary | None = None
        self._last_saved: Path | None = None
        self._pending_tlx: dict[str, float] | None = None
        self.saved = 0
        self.clocks: dict[str, ClockEstimate] = {}
        self._clock_hosts: dict[str, str] = {}
        self._services_seen: set[str] = set()
        self._probe_now = threading.Event()
        self._next_probe = 0.0
        self._channels: dict[str, bool] | None = None
        self._backend = ""
        self.received: dict[str, int] = {}
        #: The newest message of every stream: an episode starts with them, so its first tuple already has
        #: the scan, cues and the state before it (to interpolate from) instead of a gap.
        self._newest: dict[str, tuple[int, bytes, str, Any]] = {}
        self._status_stamp = node.header_stamper(m.RecorderStatus)
        self._status_pub = node.publisher(keys.RECORDER_STATUS)
        self._pending_start: m.RecorderRequest | None = None
        try:
            self.dataset.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            self.error = _disk_error_text(exc, self.dataset)
            self.state = "error"
            log.error("recorder: dataset folder unusable: %s", self.error)
        self._subs: list[Any] = []
        for name, spec in STREAMS.items():
            key = spec.spec.key(node.robot_id)
            self._subs.append(node.session.declare_subscriber(key, self._handler(name, spec.cls)))
        cam_key = keys.CAMERA.key(node.robot_id, camera="*", stream="*")
        self._subs.append(node.session.declare_subscriber(cam_key, self._on_camera))
        node.queryable(keys.RECORDER_CONTROL.key(node.robot_id), m.RecorderRequest, self._on_request)
        log.info(
            "recorder: dataset %s, tuples at %.0f Hz, reset phase %.1f s",
            self.dataset,
            self.rc.rate_hz,
            self.rc.reset_s,
        )

    # -- streams ---------------------------------------------------------------------

    def _handler(self, name: str, cls: type[m.Message]) -> Any:
        def on_sample(sample: zenoh.Sample) -> None:
            t_ns = self.node.clock.mono_ns()
            payload = sample.payload.to_bytes()
            try:
                msg = m.decode(payload, expect=cls)
            except MessageError as exc:
                self.node.bad_message(str(sample.key_expr), exc)
                return
            self._seen(name, msg)
            if isinstance(msg, m.CueStatus):
                self._channels = {c: c in msg.channels_enabled for c in CHANNEL_NAMES}
            elif isinstance(msg, m.RobotState):
                self._backend = msg.backend
            self._newest[name] = (t_ns, payload, name, msg)
            ep = self.episode
            if ep is not None and ep.writer.append(name, t_ns, payload) >= 0:
                ep.collector.message(name, t_ns, msg)
                ep.received[name] = ep.received.get(name, 0) + 1

        return on_sample

    def _on_camera(self, sample: zenoh.Sample) -> None:
        t_ns = self.node.clock.mono_ns()
        parts = str(sample.key_expr).split("/")
        if len(parts) < 6:
            return
        cam, stream = parts[-2], parts[-1]
        if (
            cam not in self.rc.cameras
            or stream not in ("color", "depth")
            or (stream == "depth" and self.rc.depth == "off")
        ):
            return
        payload = sample.payload.to_bytes()
        try:
            msg = m.decode(payload, expect=m.CameraFrame)
        except MessageError as exc:
            self.node.bad_message(str(sample.key_expr), exc)
            return
        key = camera_stream(cam, stream)
        self._seen(key, msg)
        # The record's key carries the frame's index (capture stamp, sequence, sender), so closing an
        # episode never reads the images it does not copy.
        h = msg.header
        rec_key = frame_key(key, msg.capture_t_mono_ns or h.t_mono_ns, h.seq, h.source)
        self._newest[key] = (t_ns, payload, rec_key, msg)
        ep = self.episode
        if ep is not None:
            self._log_frame(ep, key, rec_key, t_ns, payload, msg)

    def _log_frame(self, ep: _Episode, key: str, rec_key: str, t_ns: int, payload: bytes, msg: m.CameraFrame) -> None:
        off = ep.writer.append(rec_key, t_ns, payload, droppable=True, tally=key)
        if off >= 0:
            h = msg.header
            ep.collector.frame(key, t_ns, msg.capture_t_mono_ns or h.t_mono_ns, h.seq, h.source, off, len(payload))
            ep.received[key] = ep.received.get(key, 0) + 1

    def _seen(self, name: str, msg: m.Message) -> None:
        self.received[name] = self.received.get(name, 0) + 1
        svc = m.source_service(msg.header.source)
        if svc not in self._services_seen:
            self._services_seen.add(svc)
            self._clock_hosts[svc] = m.source_host(msg.header.source)
            self._probe_now.set()

    # -- clocks ----------------------------------------------------------------------

    def probe_clocks(self) -> dict[str, ClockEstimate]:
        """Estimate every heard-from service's clock offset (blocking; never from a Zenoh callback)."""
        out: dict[str, ClockEstimate] = {}
        for svc in sorted(self._services_seen):
            samples: list[ClockSample] = []
            key = keys.CLOCK.key(self.node.robot_id, service=svc)
            for _ in range(self.rc.clock_probes):
                t1 = self.node.clock.mono_ns()
                w1 = self.node.clock.wall_ns()
                for reply in self.node.session.get(key, timeout=0.5):
                    t4 = self.node.clock.mono_ns()
                    if reply.ok is None:
                        continue
                    try:
                        r = m.decode(reply.ok.payload.to_bytes(), expect=m.ClockReply)
                    except MessageError as exc:
                        self.node.bad_message(key, exc)
                        continue
                    samples.append(ClockSample(t1, r.recv_mono_ns, r.reply_mono_ns, t4, r.recv_wall_ns, w1))
                    self._clock_hosts[svc] = r.host
                    break
            if samples:
                out[svc] = estimate(samples)
        with self._lock:
            self.clocks.update(out)
            ep = self.episode
        if ep is not None and out:
            t_ns, record = self.node.clock.mono_ns(), self._clock_record(out)
            if ep.writer.append_json("#clock", t_ns, record) >= 0:
                ep.collector.note("#clock", t_ns, record)
        for svc, e in out.items():
            log.debug("recorder: clock of %s: offset %+.3f ms, rtt %.3f ms", svc, e.offset_ns * 1e-6, e.rtt_ns * 1e-6)
        return out

    def _clock_record(self, ests: dict[str, ClockEstimate]) -> dict[str, Any]:
        return {
            svc: {
                "offset_ns": e.offset_ns,
                "rtt_ns": e.rtt_ns,
                "samples": e.samples,
                "wall_offset_ns": e.wall_offset_ns,
                "host": self._clock_hosts.get(svc, ""),
            }
            for svc, e in ests.items()
        }

    # -- episodes --------------------------------------------------------------------

    def _on_request(self, req: m.RecorderRequest) -> m.RecorderStatus:
        handler = _ACTIONS[req.action]
        ok, detail = handler(self, req)
        if req.action == "status":
            log.debug("recorder: status: %s", detail)
        elif ok:
            log.info("recorder: %s: %s", req.action, detail)
        else:
            log.warning("recorder: %s refused: %s", req.action, detail)
        return self.status(ok, detail)

    def start(self, req: m.RecorderRequest) -> tuple[bool, str]:
        with self._lock:
            if self.state in ("recording", "finalizing"):
                return False, f"cannot start while {self.state}"
            left = self._reset_until - time.monotonic()
            if self.state == "resetting" and left > 0:
                return False, f"reset phase: {left:.1f} s left before the next episode"
            return self._start_locked(req)

    def _start_locked(self, req: m.RecorderRequest, index: int | None = None) -> tuple[bool, str]:
        try:
            self.dataset.mkdir(parents=True, exist_ok=True)
            idx = next_index(self.dataset) if index is None else index
            path = episode_path(self.dataset, idx, "tplog")
            writer = LogWriter(
                path,
                flush_s=self.rc.flush_s,
                fsync_s=self.rc.fsync_s,
                max_queue_bytes=int(self.rc.max_queue_mb * 1024 * 1024),
                opener=self._opener,
                on_error=self._on_write_error,
            )
        except OSError as exc:
            self.error = _disk_error_text(exc, self.dataset)
            self.state = "error"
            log.error("recorder: cannot start an episode: %s", self.error)
            return False, f"cannot start: {self.error}"
        t0 = self.node.clock.mono_ns()
        channels = dict(self._channels) if self._channels is not None else None
        condition = req.condition or self.rc.condition or (condition_name(channels) if channels else "unknown")
        task = req.task or self.rc.task
        meta = {
            "episode": idx,
            "task": task,
            "operator": req.operator or self.rc.operator,
            "condition": condition,
            "channels": channels or {},
            "robot_id": self.node.robot_id,
            "sim": self._backend == "mujoco",
            "backend": self._backend,
            "rig": self.rc.rig or (f"simulation ({self._backend})" if self._backend == "mujoco" else self._backend),
            "software_version": _VERSION[0],
            "start_wall_ns": self.node.clock.wall_ns(),
            "t_start_ns": t0,
            "rate_hz": self.rc.rate_hz,
            "cameras": list(self.rc.cameras),
            "depth": self.rc.depth,
            "align": dataclasses.asdict(self.rc.align_config()),
            "recorder": self.node.source,
            "note": req.note,
        }
        ep = _Episode(idx, path, writer, Collector(path), t0, task, condition, channels, {})
        writer.append_json("#meta", t0, meta)
        ep.collector.note("#meta", t0, meta)
        if self.rc.prewrite_images and self.rc.cameras:
            try:
                ep.prewriter = ImagePrewriter(
                    path.with_suffix(".hdf5"),
                    path,
                    ep.collector,
                    self.rc.align_config(),
                    tuple(self.rc.cameras),
                    writer.durable_end,
                )
            except OSError as exc:
                log.warning("recorder: not prewriting episode %d's images (%s); its close writes them", idx, exc)
        if self.clocks:
            record = self._clock_record(self.clocks)
            writer.append_json("#clock", t0, record)
            ep.collector.note("#clock", t0, record)
        for key, (t_ns, payload, rec_key, msg) in sorted(self._newest.items(), key=lambda kv: kv[1][0]):
            if key.startswith(CAMERA_PREFIX):
                self._log_frame(ep, key, rec_key, t_ns, payload, msg)
            elif writer.append(key, t_ns, payload) >= 0:
                ep.collector.message(key, t_ns, msg)
        self.episode = ep
        self.state = "recording"
        self.error = ""
        self._probe_now.set()
        return True, f"episode {idx} recording to {path.name} (task {task}, condition {condition})"

    def _on_write_error(self, exc: OSError) -> None:
        with self._lock:
            ep = self.episode
            where = ep.log_path if ep is not None else self.dataset
            self.error = _disk_error_text(exc, where)

    def stop(self, req: m.RecorderRequest, *, reason: str = "stop request") -> tuple[bool, str]:
        with self._lock:
            ep = self.episode
            if ep is None or self.state != "recording":
                return False, f"no episode is recording (state {self.state})"
            self.episode = None
            self.state = "finalizing"
            t_stop = self.node.clock.mono_ns()
            source = "" if req.success is None else ("auto" if req.note.startswith("auto") else "operator")
            record = {
                "t_stop_ns": t_stop,
                "status": "complete",
                "success": req.success,
                "success_source": source,
                "reason": reason,
                "note": req.note,
                "recorder_dropped": dict(ep.writer.dropped),
            }
            ep.writer.append_json("#stop", t_stop, record)
            ep.collector.note("#stop", t_stop, record)
            self._closing = threading.Thread(target=self._close, args=(ep,), name="recorder-close", daemon=True)
            self._closing.start()
        return True, f"episode {ep.index} stopped; saving {ep.log_path.with_suffix('.hdf5').name}"

    def _close(self, ep: _Episode) -> None:
        try:
            self._close_episode(ep)
        finally:
            if ep.prewriter is not None:  # its h5py handles go on the HDF5 thread, whatever happened
                ep.prewriter.release()

    def _close_episode(self, ep: _Episode) -> None:
        t0 = time.perf_counter()
        ep.writer.close()
        if ep.prewriter is not None:
            ep.prewriter.stop()
        if ep.writer.error is not None:
            if ep.prewriter is not None:
                ep.prewriter.abort()
            self._fail_episode(ep, ep.writer.error)
            return
        try:
            loaded = ep.collector.finish(dict(ep.writer.dropped))
            drain_ms = (time.perf_counter() - t0) * 1e3
            log.debug("recorder: episode %d: log closed and collected in %.0f ms", ep.index, drain_ms)
            res = close_log(
                ep.log_path,
                self.rc.align_config(),
                tuple(self.rc.cameras),
                keep_raw=self.rc.keep_raw,
                depth=self.rc.depth,
                loaded=loaded,
                prewritten=ep.prewriter,
            )
        except (OSError, ValueError) as exc:
            with self._lock:
                self.error = f"saving episode {ep.index} failed: {exc}; its raw log stays at {ep.log_path}"
                self.state = "error"
            log.error("recorder: %s", self.error)
            return
        s = res.summary
        summary = m.EpisodeSummary(
            index=ep.index,
            path=str(res.path),
            status="complete",
            duration_s=float(s["duration_s"]),
            tuples=int(s["tuples"]),
            condition=ep.condition,
            success=None,
            below_rate=bool(s["below_rate"]),
            achieved_hz=float(s["achieved_hz"]),
            dropped={k: int(v) for k, v in s["dropped"].items()},
            late_tuples=int(s["late_tuples"]),
            gaps=int(s["gaps"]),
            close_ms=res.close_ms + drain_ms,  # the whole close: log, collect, align, write
        )
        from .episode import read_attrs

        attrs = read_attrs(res.path)
        if "success" in attrs:
            summary = m.EpisodeSummary(**{**_fields(summary), "success": bool(attrs["success"])})
        with self._lock:
            self.last = summary
            self._last_saved = res.path
            self.saved += 1
            if self._pending_tlx is not None:
                set_tlx(res.path, self._pending_tlx)
                self._pending_tlx = None
            self.state = "resetting"
            self._reset_until = time.monotonic() + self.rc.reset_s

    def _fail_episode(self, ep: _Episode, exc: OSError) -> None:
        with self._lock:
            self.error = (
                _disk_error_text(exc, ep.log_path) + f"; recording stopped, the partial episode stays in {ep.log_path} "
                "(free space, then `tripilot episodes recover`)"
            )
            self.state = "error"
        log.error("recorder: %s", self.error)

    def discard(self, req: m.RecorderRequest) -> tuple[bool, str]:
        with self._lock:
            ep = self.episode
            if ep is not None and self.state == "recording":
                self.episode = None
                ep.writer.close()
                if ep.prewriter is not None:
                    ep.prewriter.abort()
                ep.log_path.unlink(missing_ok=True)
                self.state = "resetting"
                self._reset_until = time.monotonic() + self.rc.reset_s
                return True, f"episode {ep.index} discarded"
            if self.state == "finalizing":
                return False, "the episode is still being saved; discard it once saved"
            if self._last_saved is not None and self._last_saved.exists():
                path, self._last_saved = self._last_saved, None
                path.unlink()
                path.with_suffix(".raw").unlink(missing_ok=True)
                self.saved = max(0, self.saved - 1)
                self.last = None
                return True, f"{path.name} deleted"
        return False, "nothing to discard (no episode recording, none saved by this recorder)"

    def rerecord(self, req: m.RecorderRequest) -> tuple[bool, str]:
        with self._lock:
            index: int | None = None
            if self.episode is not None and self.state == "recording":
                index = self.episode.index
            elif self._last_saved is not None:
                from .episode import episode_index

                index = episode_index(self._last_saved)
            ok, detail = self.discard(req)
            if not ok:
                return False, detail
            self.state = "idle"
            ok2, detail2 = self._start_locked(req, index)
            return ok2, f"{detail}; {detail2}"

    def tlx(self, req: m.RecorderRequest) -> tuple[bool, str]:
        if req.tlx is None:
            return False, "tlx action needs the six ratings"
        with self._lock:
            if req.episode < 0 and self.state == "finalizing":
                self._pending_tlx = dict(req.tlx)
                return True, "NASA-TLX kept; stored once the episode is saved"
            path = self._last_saved if req.episode < 0 else episode_path(self.dataset, req.episode)
        if path is None or not path.exists():
            return False, f"no saved episode {req.episode if req.episode >= 0 else '(none yet)'}"
        set_tlx(path, req.tlx)
        return True, f"NASA-TLX stored with {path.name}"

    def query(self, req: m.RecorderRequest) -> tuple[bool, str]:
        return True, self.state

    # -- the loop ----------------------------------------------------------------------

    def tick(self, now_s: float) -> None:
        with self._lock:
            ep = self.episode
            if ep is not None and self.error and ep.writer.error is not None:
                self.episode = None
                threading.Thread(target=self._close, args=(ep,), name="recorder-close", daemon=True).start()
            elif ep is not None and (self.node.clock.mono_ns() - ep.t_start_ns) * 1e-9 >= self.rc.max_episode_s:
                self.stop(m.RecorderRequest(header=self._status_stamp(), action="stop"), reason="max_episode_s")
            if self.state == "resetting" and now_s >= self._reset_until:
                self.state = "idle"
                if self.rc.auto_start:
                    self._start_locked(m.RecorderRequest(header=self._status_stamp(), action="start"))
        if self._probe_now.is_set() or now_s >= self._next_probe:
            self._probe_now.clear()
            self._next_probe = now_s + self.rc.clock_every_s
            self.probe_clocks()

    def status(self, ok: bool = True, detail: str = "") -> m.RecorderStatus:
        with self._lock:
            ep = self.episode
            elapsed = (self.node.clock.mono_ns() - ep.t_start_ns) * 1e-9 if ep is not None else 0.0
            reset_left = max(0.0, self._reset_until - time.monotonic()) if self.state == "resetting" else 0.0
            return m.RecorderStatus(
                header=self._status_stamp(),
                ok=ok,
                detail=detail or self.state,
                state=self.state,
                dataset=str(self.dataset),
                episode=ep.index if ep is not None else -1,
                elapsed_s=elapsed,
                reset_remaining_s=reset_left,
                episodes_saved=self.saved,
                task=ep.task if ep is not None else self.rc.task,
                condition=ep.condition if ep is not None else self.rc.condition,
                streams=dict(ep.received) if ep is not None else {},
                error=self.error,
                last=self.last,
            )

    def publish_status(self) -> None:
        self._status_pub.put(self.status())

    def close(self) -> None:
        with self._lock:
            ep = self.episode
        if ep is not None:
            log.warning("recorder: shutting down mid-episode: saving episode %d", ep.index)
            self.stop(m.RecorderRequest(header=self._status_stamp(), action="stop"), reason="recorder shut down")
        t = self._closing
        if t is not None:
            t.join(60.0)
        for s in self._subs:
            s.undeclare()


def _fields(s: Any) -> dict[str, Any]:
    return {f: getattr(s, f) for f in s.__struct_fields__}


#: What each control action does (a registry, not an if/elif chain).
_ACTIONS: dict[str, Any] = {
    "start": Recorder.start,
    "stop": Recorder.stop,
    "discard": Recorder.discard,
    "rerecord": Recorder.rerecord,
    "tlx": Recorder.tlx,
    "status": Recorder.query,
}

_VERSION = [software_version()]


def run(cfg: RecorderServiceConfig, stop: threading.Event) -> int:
    node = Node("recorder", cfg.robot_id, cfg.zenoh, stop=stop)
    rec = Recorder(cfg, node)
    loop = RateLoop("recorder.control", 20.0, warn_overruns=False)
    node.loops.append(loop)
    status_due = Every(cfg.recording.status_hz)

    def body(now: float) -> None:
        rec.tick(now)
        if status_due.due(now):
            rec.publish_status()

    try:
        loop.run(body, stop)
    finally:
        rec.close()
        node.close()
    return 0


__all__ = ["CAMERA_PREFIX", "Recorder", "RecorderServiceConfig", "RecordingConfig", "condition_name", "run"]
