"""The native episode file (HDF5, the ACT / Mobile ALOHA layout) and the dataset folder around it.

A dataset is a folder of ``episode_NNNNNN.hdf5`` files (one per episode). While an episode is
recorded only its raw log ``episode_NNNNNN.tplog`` exists; closing the episode aligns the log
into ``episode_NNNNNN.hdf5.tmp`` and renames it into place (a crash never leaves a half-written
``.hdf5``), then removes the log. A log without its ``.hdf5`` is a partial episode:
``tripilot episodes recover`` converts it (status ``partial``).

Layout (``/tmp/helpers/INTERFACES.md`` pins the first part; readers written against it work)::

    attrs: format="tripilot-episode", format_version=1, sim, rate_hz, task, operator, robot_id,
           channels (JSON), condition, software_version, start_wall_ns, clock_offsets (JSON),
           status, success (absent: unknown), camera_names, summary (JSON), gaps (JSON),
           nasa_tlx (JSON, once the operator filled it in), rig, note
    /timestamp_s (N,)                       tuple time, s from the episode start
    /valid (N,) bool                         command and joint state both present (gaps are False, NaN)
    /observations/qpos|qvel|effort (N,14)   left j1-6, left gripper, right j1-6, right gripper
    /observations/base_velocity (N,3)        measured v_x, v_y, omega
    /observations/images/<cam> (N,L) uint8   JPEG, zero-padded; /compress_len (n_cams,N)
    /observations/images_valid (N,n_cams)    False: no frame within the camera window
    /observations/images_t_s (N,n_cams)      capture time of the frame used (NaN: missing)
    /observations/depth/<cam> (M,L) uint8    zlib uint16 mm, each capture once; depth_len/<cam> (M,)
    /observations/depth_index (N,n_cams)     row of depth/<cam> for each tuple, -1: none
    /action (N,14), /base_action (N,3)       commanded joints + grippers, fused base twist
    /command/*, /cues/<pedal|arm|guidance|status>/*, /cues/channels (N,3), /clearance/*,
    /lidar/angles_rad (B,), /lidar/ranges_m (S,B), /lidar/t_s (S,), /lidar/index (N,),
    /state/*, /sim/contacts, /sim/collision_events, /sim/reward
"""

from __future__ import annotations

import atexit
import contextlib
import functools
import json
import logging
import os
import re
import subprocess
import threading
import time
import traceback
import weakref
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ParamSpec, TypeVar

import numpy as np

from tripilot.shared import messages as m
from tripilot.shared.errors import MessageError

from .align import AlignConfig, Aligned, Collector, LoadedEpisode, align, colour_choice, load, tuple_times

log = logging.getLogger(__name__)

FORMAT = "tripilot-episode"
FORMAT_VERSION = 1
_NAME = re.compile(r"^episode_(\d{6})\.(hdf5|tplog)$")


_P = ParamSpec("_P")
_R = TypeVar("_R")
_HDF5_LOCAL = threading.local()
_HDF5_POOL: tuple[int, ThreadPoolExecutor] | None = None
_HDF5_POOL_LOCK = threading.Lock()


def _hdf5_pool() -> ThreadPoolExecutor:
    global _HDF5_POOL
    with _HDF5_POOL_LOCK:
        if _HDF5_POOL is None or _HDF5_POOL[0] != os.getpid():  # a forked child gets its own thread
            pool = ThreadPoolExecutor(1, "hdf5", initializer=lambda: setattr(_HDF5_LOCAL, "inside", True))
            _HDF5_POOL = (os.getpid(), pool)
        return _HDF5_POOL[1]


def on_hdf5_thread(fn: Callable[_P, _R]) -> Callable[_P, _R]:
    """Run ``fn`` on the process's one HDF5 thread (directly when already on it).

    Why: the HDF5 library in h5py's wheels is built without thread safety, and h5py's global lock
    has not kept several threads apart reliably (h5py#1764, #2920); a CI run crashed with the
    prewriter's thread and the recorder's close both inside HDF5. Every episode-file call of the
    recorder goes through here, so only one thread ever touches HDF5.
    """

    @functools.wraps(fn)
    def run(*args: _P.args, **kwargs: _P.kwargs) -> _R:
        if getattr(_HDF5_LOCAL, "inside", False):
            return fn(*args, **kwargs)
        out: _R = _hdf5_pool().submit(_dropping_locals_on_error, fn, *args, **kwargs).result()
        return out

    return run


def _dropping_locals_on_error(fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
    """On the HDF5 thread: a failure's traceback leaves that thread without the failed frames' locals.

    Why: a traceback keeps every frame's locals (h5py files and datasets among them) alive, and an error
    stored where those frames can reach it (a prewriter keeping its own failure) is a reference cycle.
    The garbage collector then frees the h5py objects on whichever thread it happens to run, inside HDF5
    beside this thread: a CI run segfaulted that way, collecting in a Zenoh callback after a disk-full
    test. Clearing the frames here drops those objects on this thread, and breaks the cycle."""
    try:
        return fn(*args, **kwargs)
    except BaseException as exc:
        traceback.clear_frames(exc.__traceback__)
        raise


def episode_path(dataset: Path, index: int, suffix: str = "hdf5") -> Path:
    return dataset / f"episode_{index:06d}.{suffix}"


def episode_index(path: Path) -> int | None:
    mt = _NAME.match(path.name)
    return int(mt.group(1)) if mt else None


def next_index(dataset: Path) -> int:
    """One past the highest index in the folder (saved or partial)."""
    seen = [episode_index(p) for p in dataset.glob("episode_*")]
    nums = [i for i in seen if i is not None]
    return max(nums) + 1 if nums else 0


def list_episodes(dataset: Path) -> list[tuple[int, Path]]:
    """Saved episodes and partial logs (a log whose .hdf5 exists is a leftover of a finished close)."""
    out: dict[int, Path] = {}
    for p in sorted(dataset.glob("episode_*")):
        i = episode_index(p)
        if i is None:
            continue
        if p.suffix == ".hdf5" or i not in out:
            out[i] = p
    return sorted(out.items())


def software_version() -> str:
    """The package version, and the git commit when running from a checkout."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        v = version("tripilot-ff")
    except PackageNotFoundError:
        v = "unknown"
    here = Path(__file__).resolve().parent
    with contextlib.suppress(OSError, subprocess.SubprocessError):
        out = subprocess.run(
            ["git", "-C", str(here), "describe", "--always", "--dirty"], capture_output=True, text=True, timeout=2
        )
        if out.returncode == 0 and out.stdout.strip():
            v += "+" + out.stdout.strip()
    return v


# --------------------------------------------------------------------------- writing


@dataclass(frozen=True)
class CloseResult:
    path: Path
    summary: dict[str, Any]
    close_ms: float


def _padded(blobs: list[bytes]) -> tuple[np.ndarray, np.ndarray]:
    lens = np.asarray([len(b) for b in blobs], dtype=np.int32)
    width = max(1, int(lens.max()) if lens.size else 1)
    out = np.zeros((len(blobs), width), dtype=np.uint8)
    for i, b in enumerate(blobs):
        if b:
            out[i, : len(b)] = np.frombuffer(b, dtype=np.uint8)
    return out, lens


def _frame_data(f: Any, offset: int, length: int) -> bytes:
    """The image bytes of a logged frame (b"" if the record is unreadable: the tuple then misses it)."""
    f.seek(offset)
    payload = f.read(length)
    try:
        frame = m.decode(payload, expect=m.CameraFrame)
    except MessageError:
        return b""
    return frame.data


RAW_SUFFIX = "raw"


@on_hdf5_thread
def read_depth_mm(episode: Path, camera: str, row: int) -> np.ndarray:
    """Depth frame ``row`` of ``/observations/depth_index`` for ``camera`` as (H, W) uint16 mm."""
    import zlib

    import h5py

    with h5py.File(episode, "r") as h:
        obs = h["observations"]
        if f"depth/{camera}" in obs:
            n = int(obs[f"depth_len/{camera}"][row])
            data = bytes(obs[f"depth/{camera}"][row, :n])
            hh, ww = (int(v) for v in obs[f"depth/{camera}"].attrs["shape"])
        else:
            off, n = (int(v) for v in obs[f"depth_ref/{camera}"][row])
            with open(episode.with_name(str(h.attrs["raw_log"])), "rb") as f:
                f.seek(off)
                frame = m.decode(f.read(n), expect=m.CameraFrame)
            data, hh, ww = frame.data, frame.height, frame.width
    return np.frombuffer(zlib.decompress(data), dtype="<u2").reshape(hh, ww)


def tmp_path(out: Path) -> Path:
    """Where an episode file is built before it is renamed into place."""
    return out.with_name(out.name + ".tmp")


class ImagePrewriter:
    """Writes ``/observations/images/<cam>`` into the episode's ``.hdf5.tmp`` while the episode records.

    Why: the per-tuple JPEG rows are almost all of an episode's bytes (140 MB for 15 s of three 640x480
    cameras at 50 Hz), and copying them at the stop made closing an episode take seconds. Every
    ``period_s`` a thread settles the tuples older than ``settle_s`` (the same :func:`tuple_times` and
    :func:`colour_choice` as the close), appends their rows and fsyncs. At the close, :func:`write_hdf5`
    checks each written row against the final alignment, rewrites the few that differ (a frame that
    arrived later than ``settle_s``), appends the rest and writes everything else. The rows are the ones
    a close from scratch writes. A failure here (a full disk) drops the prewritten file and leaves the
    close to do it all; a SIGKILL leaves only a ``.tmp`` that nothing reads (recovery starts afresh).
    """

    def __init__(
        self,
        out: Path,
        log_path: Path,
        collector: Collector,
        cfg: AlignConfig,
        cameras: tuple[str, ...],
        durable_end: Callable[[], int],
        *,
        settle_s: float = 1.0,
        period_s: float = 0.5,
    ) -> None:
        import h5py

        self.path = tmp_path(out)
        self.cameras = cameras
        self._collector = collector
        self._cfg = cfg
        self._durable_end = durable_end
        self._settle_ns = settle_s * 1e9
        self._period_s = period_s
        self.error: Exception | None = None
        self.rows = 0  # tuples written for every camera
        #: per camera, the log offset of the frame each written row holds (-1: none), and its JPEG's length
        self.written: dict[str, list[int]] = {cam: [] for cam in cameras}
        self.jpeg_len: dict[str, list[int]] = {cam: [] for cam in cameras}
        self.h, self.images = self._create(h5py)
        self._logf = open(log_path, "rb")  # noqa: SIM115 - closed in stop()
        self._fd = os.open(self.path, os.O_RDONLY)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._main, name=f"prewrite-{out.name}", daemon=True)
        self._thread.start()
        _LIVE.add(self)

    @on_hdf5_thread
    def _create(self, h5py: Any) -> tuple[Any, dict[str, Any]]:
        h = h5py.File(self.path, "w")
        obs = h.require_group("observations")
        images = {
            cam: obs.create_dataset(
                f"images/{cam}", shape=(0, 1), maxshape=(None, None), dtype=np.uint8, chunks=(1, 1 << 16)
            )
            for cam in self.cameras
        }
        return h, images

    @on_hdf5_thread
    def _settle(self) -> None:
        self._pass(self._collector.t_last - self._settle_ns)
        self.h.flush()
        os.fsync(self._fd)

    @on_hdf5_thread
    def release(self) -> None:
        """Close the file if it is still open and drop every h5py handle, here on the HDF5 thread.

        Why: freeing an h5py object calls into HDF5 (even a closed one's handle is checked). Left to the
        prewriter's last reference, that happened on whichever thread dropped it: a loaded CI run segfaulted in
        ``Thread.run``'s ``del self._target`` on the prewrite thread, after a disk-full failure, while the HDF5
        thread was at work. Idempotent."""
        h, self.h, self.images = self.h, None, {}
        if h is not None:
            with contextlib.suppress(Exception):
                h.close()
        del h

    def _main(self) -> None:
        while not self._stop.wait(self._period_s):
            try:
                self._settle()
            except Exception as exc:  # a full disk, an I/O error: the close writes everything instead
                self.error = exc.with_traceback(None)  # kept without frames: no cycle back to this prewriter
                log.warning("recorder: prewriting %s stopped (%s); the close writes the images", self.path.name, exc)
                return

    @on_hdf5_thread
    def _pass(self, settled_ns: float) -> None:
        t_start, tc, frames = self._collector.preview(self.cameras)
        if tc.size == 0:
            return
        _grid, _cidx, t_q = tuple_times(tc, t_start, tc[-1], self._cfg)
        upto = int(np.searchsorted(t_q, settled_ns, side="left"))
        if upto <= self.rows:
            return
        offsets: dict[str, np.ndarray] = {}
        lengths: dict[str, np.ndarray] = {}
        durable = self._durable_end()
        for cam in self.cameras:
            fs = frames[cam]
            ci = colour_choice(fs.t_ns, t_q[self.rows : upto], self._cfg)
            ok = ci >= 0
            pick = np.clip(ci, 0, None)
            offsets[cam] = np.where(ok, fs.offset[pick] if fs.offset.size else -1, -1)
            lengths[cam] = np.where(ok, fs.length[pick] if fs.length.size else 0, 0)
            late = np.nonzero(ok & (offsets[cam] + lengths[cam] > durable))[0]
            if late.size:  # the frame is not on disk yet: settle only the rows before it
                upto = min(upto, self.rows + int(late[0]))
        n_new = upto - self.rows
        if n_new <= 0:
            return
        for cam in self.cameras:
            offs = offsets[cam][:n_new].tolist()
            lens = lengths[cam][:n_new].tolist()
            blobs = [_frame_data(self._logf, off, n) if off >= 0 else b"" for off, n in zip(offs, lens, strict=True)]
            self.jpeg_len[cam].extend(self.put_rows(cam, self.rows, blobs))
            self.written[cam].extend(offs)
        self.rows = upto

    @on_hdf5_thread
    def put_rows(self, cam: str, first: int, blobs: list[bytes]) -> list[int]:
        """Rows ``first``.. of a camera's image dataset (grown, rows and width, as needed); their lengths."""
        ds = self.images[cam]
        pad, lens = _padded(blobs)
        rows = max(ds.shape[0], first + len(blobs))
        width = max(ds.shape[1], pad.shape[1])
        if (rows, width) != ds.shape:
            ds.resize((rows, width))
        ds[first : first + len(blobs), : pad.shape[1]] = pad
        if pad.shape[1] < width:
            ds[first : first + len(blobs), pad.shape[1] :] = 0
        return [int(v) for v in lens]

    def stop(self) -> None:
        """Stop prewriting (the thread ends after its current pass); the file stays open for the close."""
        self._stop.set()
        self._thread.join()
        _LIVE.discard(self)
        with contextlib.suppress(OSError):
            self._logf.close()
        with contextlib.suppress(OSError):
            os.close(self._fd)

    def abort(self) -> None:
        """Stop and remove the prewritten file (a discarded or failed episode)."""
        self.stop()
        self.release()
        self.path.unlink(missing_ok=True)


#: Prewriters still running; stopped at exit so that no thread is inside HDF5 while the interpreter ends.
_LIVE: weakref.WeakSet[ImagePrewriter] = weakref.WeakSet()


@atexit.register
def _stop_prewriters() -> None:
    for pre in list(_LIVE):
        with contextlib.suppress(Exception):
            pre.stop()


def _images_from_scratch(obs: Any, cam: str, logf: Any, offsets: list[int], lengths: dict[int, int]) -> np.ndarray:
    """A camera's per-tuple JPEG rows, all read from the raw log; their lengths."""
    cache: dict[int, bytes] = {}
    blobs: list[bytes] = []
    for off in offsets:
        if off < 0:
            blobs.append(b"")
            continue
        if off not in cache:
            cache[off] = _frame_data(logf, off, lengths[off])
        blobs.append(cache[off])
    pad, lens = _padded(blobs)
    obs.create_dataset(f"images/{cam}", data=pad, chunks=(1, pad.shape[1]))
    return lens


def _images_from_prewritten(
    pre: ImagePrewriter, cam: str, logf: Any, offsets: list[int], lengths: dict[int, int]
) -> tuple[np.ndarray, int]:
    """Complete a prewritten image dataset to the final rows: their lengths, and how many were rewritten."""
    done = pre.written[cam][: len(offsets)]
    lens = pre.jpeg_len[cam][: len(done)]
    fixed = 0
    for k, (was, want) in enumerate(zip(done, offsets, strict=False)):
        if was != want:
            lens[k] = pre.put_rows(cam, k, [_frame_data(logf, want, lengths[want]) if want >= 0 else b""])[0]
            fixed += 1
    rest = offsets[len(done) :]
    if rest:
        lens += pre.put_rows(
            cam, len(done), [_frame_data(logf, off, lengths[off]) if off >= 0 else b"" for off in rest]
        )
    ds = pre.images[cam]
    if ds.shape[0] != len(offsets):
        ds.resize((len(offsets), ds.shape[1]))
    return np.asarray(lens, dtype=np.int32), fixed


@on_hdf5_thread
def write_hdf5(
    out: Path,
    ep: LoadedEpisode,
    al: Aligned,
    cameras: tuple[str, ...],
    *,
    status: str,
    extra_attrs: dict[str, Any] | None = None,
    depth: str = "raw_log",
    prewritten: ImagePrewriter | None = None,
) -> int:
    """Write the aligned episode to ``out`` (callers write to a temporary name and rename).

    With ``prewritten`` the file is the prewriter's, whose image rows are completed rather than written.
    """
    import h5py

    meta = ep.meta
    stop = ep.stop or {}
    n = al.t_ns.size
    opened = prewritten.h if prewritten is not None else h5py.File(out, "w")
    with opened as h, open(ep.path, "rb") as logf:
        a = h.attrs
        a["format"] = FORMAT
        a["format_version"] = FORMAT_VERSION
        states = ep.streams.get("state", [])
        a["sim"] = states[0].msg.backend == "mujoco" if states else bool(meta.get("sim", False))
        a["backend"] = states[0].msg.backend if states else str(meta.get("backend", ""))
        a["start_mono_ns"] = int(ep.t_start_ns)
        a["rate_hz"] = float(al.summary["rate_hz"])
        for key in ("task", "operator", "robot_id", "condition", "software_version", "rig", "dataset_note"):
            a[key] = str(meta.get(key, ""))
        channels = meta.get("channels") or {}
        if not channels and "cues/channels" in al.arrays and "cues/status/valid" in al.arrays:
            # The recorder had not heard the station's channels when the episode started: take the set the
            # cue status reported during most of it.
            rows = al.arrays["cues/channels"][al.arrays["cues/status/valid"]]
            if rows.size:
                sets, counts = np.unique(rows, axis=0, return_counts=True)
                best = sets[int(np.argmax(counts))]
                channels = {c: bool(v) for c, v in zip(("pedal", "force", "guidance"), best, strict=True)}
                if str(meta.get("condition", "unknown")) == "unknown":
                    from .service import condition_name

                    a["condition"] = condition_name(channels)
        a["channels"] = json.dumps(channels, sort_keys=True)
        a["start_wall_ns"] = int(meta.get("start_wall_ns", 0))
        a["clock_offsets"] = json.dumps(ep.clock_info, sort_keys=True)
        a["status"] = status
        success = stop.get("success")
        if success is not None:
            a["success"] = bool(success)
        a["success_source"] = str(stop.get("success_source", ""))
        a["note"] = str(stop.get("note", ""))
        a["camera_names"] = json.dumps(list(cameras))
        a["summary"] = json.dumps(al.summary, sort_keys=True)
        a["gaps"] = json.dumps(al.gaps)
        a["episode_index"] = int(meta.get("episode", -1))
        a["stop_reason"] = str(stop.get("reason", "" if stop else "recorder killed before the episode closed"))
        for path, arr in al.arrays.items():
            h.create_dataset(path, data=arr)
        # Cameras: per tuple JPEG (ACT layout), depth once per capture.
        obs = h.require_group("observations")
        compress_len = np.zeros((len(cameras), n), dtype=np.int32)
        images_valid = np.zeros((n, len(cameras)), dtype=bool)
        images_t = np.full((n, len(cameras)), np.nan, dtype=np.float64)
        depth_index = np.full((n, len(cameras)), -1, dtype=np.int32)
        rewritten = 0
        for ci, cam in enumerate(cameras):
            refs = ep.frames.get((cam, "color"), [])
            choice = np.asarray(al.frame_choice.get((cam, "color"), np.full(n, -1)), dtype=np.int64)
            ok = choice >= 0
            offsets = [refs[int(i)].offset if i >= 0 else -1 for i in choice]
            lengths = {r.offset: r.length for r in refs}
            if prewritten is not None and cam in prewritten.images:
                lens, fixed = _images_from_prewritten(prewritten, cam, logf, offsets, lengths)
                rewritten += fixed
            else:
                lens = _images_from_scratch(obs, cam, logf, offsets, lengths)
            images_valid[:, ci] = ok
            t_frame = np.asarray([r.t_ns for r in refs], dtype=np.float64)
            if t_frame.size:
                images_t[ok, ci] = (t_frame[choice[ok]] - ep.t_start_ns) * 1e-9
            compress_len[ci] = lens
            drefs = ep.frames.get((cam, "depth"), [])
            dchoice = al.frame_choice.get((cam, "depth"))
            if drefs and dchoice is not None and depth != "off":
                used = sorted({int(i) for i in dchoice if i >= 0})
                row = {i: r for r, i in enumerate(used)}
                if depth == "hdf5":
                    dblobs = [_frame_data(logf, drefs[i].offset, drefs[i].length) for i in used]
                    empty = (np.zeros((0, 1), np.uint8), np.zeros(0, np.int32))
                    dpad, dlens = _padded(dblobs) if dblobs else empty
                    obs.create_dataset(f"depth/{cam}", data=dpad, chunks=(1, dpad.shape[1]) if len(dblobs) else None)
                    obs.create_dataset(f"depth_len/{cam}", data=dlens)
                else:  # the frames stay where they are, in the raw log kept beside the episode
                    where = np.asarray([[drefs[i].offset, drefs[i].length] for i in used], dtype=np.int64)
                    obs.create_dataset(f"depth_ref/{cam}", data=where.reshape(-1, 2))
                depth_index[:, ci] = [row[int(i)] if i >= 0 else -1 for i in dchoice]
        h.create_dataset("compress_len", data=compress_len)
        obs.create_dataset("images_valid", data=images_valid)
        obs.create_dataset("images_t_s", data=images_t)
        obs.create_dataset("depth_index", data=depth_index)
        a["depth"] = depth
        if depth == "raw_log":
            a["raw_log"] = ep.path.with_suffix("." + RAW_SUFFIX).name
        # Depth metadata (size) from any one frame, so a reader can inflate without the log.
        for cam in cameras:
            drefs = ep.frames.get((cam, "depth"), [])
            if drefs and depth == "hdf5" and f"depth/{cam}" in obs:
                logf.seek(drefs[0].offset)
                fr = m.decode(logf.read(drefs[0].length), expect=m.CameraFrame)
                obs[f"depth/{cam}"].attrs["shape"] = (fr.height, fr.width)
                obs[f"depth/{cam}"].attrs["encoding"] = fr.encoding
        # Lidar: every scan used once, indexed per tuple.
        scans = ep.streams["lidar"]
        used = sorted({int(i) for i in al.lidar_choice if i >= 0})
        row = {i: r for r, i in enumerate(used)}
        lid = h.require_group("lidar")
        if used:
            lid.create_dataset("angles_rad", data=np.asarray(scans[used[0]].msg.angles_rad, dtype=np.float32))
            lid.create_dataset(
                "ranges_m",
                data=np.stack([np.asarray(scans[i].msg.ranges_m, dtype=np.float32) for i in used]),
            )
            lid.create_dataset(
                "t_s", data=np.asarray([(scans[i].t_ns - ep.t_start_ns) * 1e-9 for i in used], dtype=np.float64)
            )
        lid.create_dataset("index", data=np.asarray([row[int(i)] if i >= 0 else -1 for i in al.lidar_choice]))
        for name, value in (extra_attrs or {}).items():
            a[name] = value
    return rewritten


def close_log(
    log_path: Path,
    cfg: AlignConfig,
    cameras: tuple[str, ...],
    *,
    status: str | None = None,
    keep_raw: bool = False,
    depth: str = "raw_log",
    loaded: LoadedEpisode | None = None,
    prewritten: ImagePrewriter | None = None,
) -> CloseResult:
    """Align a raw log into its episode file (atomically), then keep it as .raw or remove it.

    ``loaded`` is what the recorder collected live (the log is then only read for the images);
    without it the log is read in full (recovery). ``prewritten`` holds the image rows written while
    recording (stopped; unusable ones are dropped here). Raises ValueError if there is nothing to align.
    """
    t0 = time.perf_counter()
    ep = loaded if loaded is not None else load(log_path)
    al = align(ep, cfg, cameras)
    t_align = time.perf_counter()
    if status is None:
        status = str((ep.stop or {}).get("status", "partial")) if ep.stop else "partial"
    out = log_path.with_suffix(".hdf5")
    tmp = tmp_path(out)
    if prewritten is not None and (prewritten.error is not None or prewritten.path != tmp):
        prewritten.abort()
        prewritten = None
    try:
        rewritten = write_hdf5(tmp, ep, al, cameras, status=status, depth=depth, prewritten=prewritten)
        t_write = time.perf_counter()
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, out)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    finally:
        if prewritten is not None:
            prewritten.release()
    if keep_raw or depth == "raw_log":
        os.replace(log_path, log_path.with_suffix("." + RAW_SUFFIX))
    else:
        log_path.unlink()
    ms = (time.perf_counter() - t0) * 1e3
    what = "load and align" if loaded is None else "align"
    phases = f"{what} {(t_align - t0) * 1e3:.0f} ms, write {(t_write - t_align) * 1e3:.0f} ms"
    log.info(
        "recorder: %s: %d tuples (%.1f s, %.1f Hz%s), status %s, closed in %.0f ms (%s%s)",
        out.name,
        al.summary["tuples"],
        al.summary["duration_s"],
        al.summary["achieved_hz"],
        ", BELOW RATE" if al.summary["below_rate"] else "",
        status,
        ms,
        phases,
        "" if prewritten is None else f"; images prewritten, {rewritten} late rows rewritten",
    )
    return CloseResult(out, al.summary, ms)


# --------------------------------------------------------------------------- reading


@on_hdf5_thread
def read_attrs(path: Path) -> dict[str, Any]:
    """The root attributes of an episode, JSON ones decoded."""
    import h5py

    with h5py.File(path, "r") as h:
        return _attrs(h)


def _attrs(h: Any) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in h.attrs.items():
        if isinstance(v, bytes):
            v = v.decode()
        if isinstance(v, np.generic):
            v = v.item()
        if k in ("channels", "clock_offsets", "summary", "gaps", "camera_names", "nasa_tlx") and isinstance(v, str):
            with contextlib.suppress(json.JSONDecodeError):
                v = json.loads(v)
        out[k] = v
    return out


@on_hdf5_thread
def set_tlx(path: Path, tlx: dict[str, float]) -> None:
    """Store a NASA-TLX with the episode (raw TLX = mean of the six subscales)."""
    import h5py

    ratings = {k: float(tlx[k]) for k in m.TLX_SUBSCALES}
    ratings["raw_tlx"] = float(np.mean([ratings[k] for k in m.TLX_SUBSCALES]))
    with h5py.File(path, "a") as h:
        h.attrs["nasa_tlx"] = json.dumps(ratings, sort_keys=True)


REQUIRED = (
    "timestamp_s",
    "observations/qpos",
    "observations/qvel",
    "observations/effort",
    "observations/base_velocity",
    "action",
    "base_action",
    "compress_len",
    "observations/images_valid",
)


@on_hdf5_thread
def validate(path: Path) -> list[str]:
    """Problems with an episode file (empty: it is well-formed)."""
    import h5py

    if path.suffix == ".tplog":
        return ["partial episode (raw log only): run `tripilot episodes recover` to convert it"]
    problems: list[str] = []
    try:
        h = h5py.File(path, "r")
    except OSError as exc:
        return [f"cannot open as HDF5: {exc}"]
    with h:
        a = _attrs(h)
        if a.get("format") != FORMAT:
            problems.append(f"format is {a.get('format')!r}, expected {FORMAT!r}")
        if a.get("format_version") != FORMAT_VERSION:
            problems.append(f"format_version {a.get('format_version')!r}, expected {FORMAT_VERSION}")
        for k in REQUIRED:
            if k not in h:
                problems.append(f"missing dataset /{k}")
        if problems:
            return problems
        n = h["timestamp_s"].shape[0]
        for k, width in (
            ("observations/qpos", 14),
            ("observations/qvel", 14),
            ("observations/effort", 14),
            ("action", 14),
            ("observations/base_velocity", 3),
            ("base_action", 3),
        ):
            if h[k].shape != (n, width):
                problems.append(f"/{k} has shape {h[k].shape}, expected ({n}, {width})")
        t = h["timestamp_s"][:]
        if n and np.any(np.diff(t) <= 0):
            problems.append("/timestamp_s is not strictly increasing")
        cams = a.get("camera_names", [])
        if h["compress_len"].shape != (len(cams), n):
            problems.append(f"/compress_len has shape {h['compress_len'].shape}, expected ({len(cams)}, {n})")
        else:
            cl = h["compress_len"][:]
            valid = h["observations/images_valid"][:]
            for ci, cam in enumerate(cams):
                key = f"observations/images/{cam}"
                if key not in h:
                    problems.append(f"missing /{key}")
                    continue
                if h[key].shape[0] != n:
                    problems.append(f"/{key} has {h[key].shape[0]} rows, expected {n}")
                if np.any((cl[ci] > 0) != valid[:, ci]):
                    problems.append(f"{cam}: compress_len and images_valid disagree")
                if np.any(cl[ci] > h[key].shape[1]):
                    problems.append(f"{cam}: compress_len exceeds the padded width")
                first = int(np.argmax(cl[ci] > 0)) if np.any(cl[ci] > 0) else -1
                if first >= 0 and bytes(h[key][first, :2]) != b"\xff\xd8":
                    problems.append(f"{cam}: frame {first} is not a JPEG")
        if a.get("depth") == "raw_log" and not path.with_name(str(a.get("raw_log", ""))).exists():
            problems.append(f"depth frames are in {a.get('raw_log')}, which is missing")
        valid_rows = h["valid"][:] if "valid" in h else np.ones(n, dtype=bool)
        q = h["observations/qpos"][:]
        if np.any(~np.isfinite(q[valid_rows])):
            problems.append("non-finite qpos in tuples marked valid")
        if a.get("status") not in ("complete", "partial", "stopped_on_error"):
            problems.append(f"status {a.get('status')!r} unknown")
    return problems
