"""Export native episodes to a LeRobotDataset v3.0 folder (parquet through pyarrow, mp4 through PyAV).

Layout (LeRobot v3; one data file and one video file per camera while they fit, which ours do)::

    meta/info.json  meta/stats.json  meta/tasks.parquet  meta/episodes/chunk-000/file-000.parquet
    data/chunk-000/file-000.parquet  videos/observation.images.<cam>/chunk-000/file-000.mp4

Features: ``action`` (17 = base v_x, v_y, omega + left 6 joints + gripper + right 6 joints + gripper),
``observation.state`` (14, qpos), ``observation.effort`` (14), ``observation.base_velocity`` (3),
``observation.images.<cam>`` (video), ``observation.images_valid`` (one flag per camera: False where
the recorder had no frame within its window and the video repeats the previous one),
``timestamp``, ``frame_index``, ``episode_index``, ``index``, ``task_index``, and
``recorded_time_s`` (the tuple's time on the recorder's timeline; ``timestamp`` is
``frame_index / fps`` as LeRobot's video decoding expects). Tuples marked invalid (gaps) are left
out, splitting nothing: an episode keeps its valid tuples in order.

The video of one camera holds every episode back to back; each episode's
``videos/<key>/from_timestamp`` and ``to_timestamp`` locate it.
"""

from __future__ import annotations

import io
import json
import logging
import shutil
import time
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any, cast

import numpy as np

from .episode import read_attrs

log = logging.getLogger(__name__)

CODEBASE_VERSION = "v3.0"
JOINTS = [f"{side}_joint{j}" for side in ("left",) for j in range(1, 7)]
STATE_NAMES = (
    [f"left_joint{j}" for j in range(1, 7)]
    + ["left_gripper"]
    + [f"right_joint{j}" for j in range(1, 7)]
    + ["right_gripper"]
)
ACTION_NAMES = ["base_vx", "base_vy", "base_omega", *STATE_NAMES]
#: Preferred encoders: H.264 first (fast to write, decoded everywhere; LeRobot reads it), then AV1 (LeRobot's default).
CODECS = ("libx264", "libsvtav1", "h264", "mpeg4")


@dataclass(frozen=True)
class ExportResult:
    out: Path
    episodes: int
    frames: int
    seconds: float
    codec: str

    @property
    def fps(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else 0.0


def pick_codec() -> str:
    import av

    for name in CODECS:
        try:
            av.codec.Codec(name, "w")
        except Exception:
            continue
        return name
    raise RuntimeError("PyAV has none of the video encoders " + ", ".join(CODECS))


class _Video:
    def __init__(self, path: Path, fps: int, width: int, height: int, codec: str) -> None:
        import av

        path.parent.mkdir(parents=True, exist_ok=True)
        self.container: Any = av.open(str(path), "w")
        self.stream = cast(Any, self.container.add_stream(codec, rate=fps))
        self.stream.width = width
        self.stream.height = height
        self.stream.pix_fmt = "yuv420p"
        self.stream.time_base = Fraction(1, fps)
        if codec == "libx264":
            self.stream.options = {"preset": "veryfast", "crf": "23", "g": "2"}
        elif codec == "libsvtav1":
            self.stream.options = {"preset": "12", "crf": "30", "g": "2"}
        self.frames = 0

    def add(self, rgb: np.ndarray) -> None:
        import av

        frame = av.VideoFrame.from_ndarray(rgb, format="rgb24")
        frame.pts = self.frames
        for packet in self.stream.encode(frame):
            self.container.mux(packet)
        self.frames += 1

    def close(self) -> None:
        for packet in self.stream.encode():
            self.container.mux(packet)
        self.container.close()


def _decode_jpeg(data: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))


def _stats(arr: np.ndarray) -> dict[str, Any]:
    a = np.asarray(arr, dtype=np.float64)
    return {
        "mean": a.mean(axis=0).tolist(),
        "std": a.std(axis=0).tolist(),
        "min": a.min(axis=0).tolist(),
        "max": a.max(axis=0).tolist(),
        "count": [int(a.shape[0])],
    }


def export(episodes: list[Path], out: Path, *, overwrite: bool = False, progress: bool = True) -> ExportResult:
    """Write ``episodes`` (native HDF5, same rate and cameras) as one LeRobot v3 dataset in ``out``."""
    import h5py
    import pyarrow as pa
    import pyarrow.parquet as pq
    from tqdm import tqdm

    if not episodes:
        raise ValueError("nothing to export: no episodes given")
    if out.exists():
        if not overwrite:
            raise FileExistsError(f"{out} exists (use --overwrite to replace it)")
        shutil.rmtree(out)
    t0 = time.perf_counter()
    attrs = [read_attrs(p) for p in episodes]
    fps_f = float(attrs[0]["rate_hz"])
    fps = round(fps_f)
    cams = list(attrs[0]["camera_names"])
    for p, a in zip(episodes, attrs, strict=True):
        if float(a["rate_hz"]) != fps_f or list(a["camera_names"]) != cams:
            raise ValueError(f"{p.name}: rate or cameras differ from {episodes[0].name}; export them separately")
    codec = pick_codec()
    tasks: dict[str, int] = {}
    cols: dict[str, list[Any]] = {
        k: []
        for k in (
            "action",
            "observation.state",
            "observation.effort",
            "observation.base_velocity",
            "observation.images_valid",
            "timestamp",
            "recorded_time_s",
            "frame_index",
            "episode_index",
            "index",
            "task_index",
        )
    }
    ep_rows: list[dict[str, Any]] = []
    videos: dict[str, _Video] = {}
    image_samples: dict[str, list[np.ndarray]] = {c: [] for c in cams}
    shape: dict[str, tuple[int, int]] = {}
    total = 0
    bar = tqdm(total=len(episodes), unit="episode", desc="export", disable=not progress)
    for ei, (path, a) in enumerate(zip(episodes, attrs, strict=True)):
        with h5py.File(path, "r") as h:
            valid = h["valid"][:] if "valid" in h else np.ones(h["timestamp_s"].shape[0], dtype=bool)
            rows = np.nonzero(valid)[0]
            n = int(rows.size)
            task = str(a.get("task", "")) or "task"
            ti = tasks.setdefault(task, len(tasks))
            cols["action"] += list(
                np.concatenate([h["base_action"][:], h["action"][:]], axis=1)[rows].astype(np.float32)
            )
            cols["observation.state"] += list(h["observations/qpos"][:][rows].astype(np.float32))
            cols["observation.effort"] += list(h["observations/effort"][:][rows].astype(np.float32))
            cols["observation.base_velocity"] += list(h["observations/base_velocity"][:][rows].astype(np.float32))
            img_valid = h["observations/images_valid"][:][rows]
            cols["observation.images_valid"] += list(img_valid)
            cols["timestamp"] += list((np.arange(n) / fps).astype(np.float32))
            cols["recorded_time_s"] += list(h["timestamp_s"][:][rows].astype(np.float64))
            cols["frame_index"] += list(range(n))
            cols["episode_index"] += [ei] * n
            cols["index"] += list(range(total, total + n))
            cols["task_index"] += [ti] * n
            row: dict[str, Any] = {
                "episode_index": ei,
                "tasks": [task],
                "length": n,
                "data/chunk_index": 0,
                "data/file_index": 0,
                "dataset_from_index": total,
                "dataset_to_index": total + n,
                "meta/episodes/chunk_index": 0,
                "meta/episodes/file_index": 0,
                "source_file": path.name,
                "condition": str(a.get("condition", "")),
                "success": a.get("success"),
            }
            cl = h["compress_len"][:]
            for ci, cam in enumerate(cams):
                key = f"observation.images.{cam}"
                ds = h[f"observations/images/{cam}"]
                first_valid = np.nonzero(cl[ci] > 0)[0]
                if key not in videos:
                    if first_valid.size == 0:
                        raise ValueError(f"{path.name}: camera {cam} has no frame at all; cannot start its video")
                    k = int(first_valid[0])
                    img0 = _decode_jpeg(bytes(ds[k, : cl[ci, k]]))
                    shape[cam] = (img0.shape[0], img0.shape[1])
                    videos[key] = _Video(
                        out / "videos" / key / "chunk-000" / "file-000.mp4", fps, img0.shape[1], img0.shape[0], codec
                    )
                vid = videos[key]
                row[f"videos/{key}/chunk_index"] = 0
                row[f"videos/{key}/file_index"] = 0
                row[f"videos/{key}/from_timestamp"] = vid.frames / fps
                last: np.ndarray | None = None
                for j, r in enumerate(rows):
                    length = int(cl[ci, r])
                    if length > 0:
                        last = _decode_jpeg(bytes(ds[r, :length]))
                        if last.shape[:2] != shape[cam]:
                            raise ValueError(f"{path.name}: camera {cam} changes size mid-dataset")
                    elif last is None:
                        last = np.zeros((*shape[cam], 3), dtype=np.uint8)
                    vid.add(last)
                    if j % 25 == 0 and len(image_samples[cam]) < 200:
                        image_samples[cam].append(last[::8, ::8].reshape(-1, 3) / 255.0)
                row[f"videos/{key}/to_timestamp"] = vid.frames / fps
            ep_rows.append(row)
            total += n
        bar.update(1)
    bar.close()
    for v in videos.values():
        v.close()

    # -- tables
    def fixed(name: str, width: int, dtype: Any) -> pa.Array:
        flat = np.asarray(cols[name], dtype=dtype).reshape(-1)
        return pa.FixedSizeListArray.from_arrays(pa.array(flat), width)

    table = pa.table(
        {
            "action": fixed("action", 17, np.float32),
            "observation.state": fixed("observation.state", 14, np.float32),
            "observation.effort": fixed("observation.effort", 14, np.float32),
            "observation.base_velocity": fixed("observation.base_velocity", 3, np.float32),
            "observation.images_valid": fixed("observation.images_valid", len(cams), np.bool_),
            "timestamp": pa.array(np.asarray(cols["timestamp"], dtype=np.float32)),
            "recorded_time_s": pa.array(np.asarray(cols["recorded_time_s"], dtype=np.float64)),
            "frame_index": pa.array(np.asarray(cols["frame_index"], dtype=np.int64)),
            "episode_index": pa.array(np.asarray(cols["episode_index"], dtype=np.int64)),
            "index": pa.array(np.asarray(cols["index"], dtype=np.int64)),
            "task_index": pa.array(np.asarray(cols["task_index"], dtype=np.int64)),
        }
    )
    (out / "data" / "chunk-000").mkdir(parents=True, exist_ok=True)
    pq.write_table(table, out / "data" / "chunk-000" / "file-000.parquet")
    (out / "meta" / "episodes" / "chunk-000").mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(ep_rows), out / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    pq.write_table(pa.table({"task_index": list(tasks.values()), "task": list(tasks)}), out / "meta" / "tasks.parquet")
    stats: dict[str, Any] = {
        k: _stats(np.asarray(cols[k]))
        for k in ("action", "observation.state", "observation.effort", "observation.base_velocity")
    }
    for name in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        stats[name] = _stats(np.asarray(cols[name], dtype=np.float64)[:, None])
    for cam, samples in image_samples.items():
        px = np.concatenate(samples) if samples else np.zeros((1, 3))
        s = _stats(px)
        stats[f"observation.images.{cam}"] = {
            k: [[[v]] for v in vals] if k != "count" else vals for k, vals in s.items()
        }
    (out / "meta" / "stats.json").write_text(json.dumps(stats, indent=2))
    features: dict[str, Any] = {
        "action": {"dtype": "float32", "shape": [17], "names": ACTION_NAMES},
        "observation.state": {"dtype": "float32", "shape": [14], "names": STATE_NAMES},
        "observation.effort": {"dtype": "float32", "shape": [14], "names": STATE_NAMES},
        "observation.base_velocity": {"dtype": "float32", "shape": [3], "names": ["vx", "vy", "omega"]},
        "observation.images_valid": {"dtype": "bool", "shape": [len(cams)], "names": cams},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "recorded_time_s": {"dtype": "float64", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
    }
    for cam in cams:
        h_px, w_px = shape.get(cam, (0, 0))
        features[f"observation.images.{cam}"] = {
            "dtype": "video",
            "shape": [h_px, w_px, 3],
            "names": ["height", "width", "channels"],
            "info": {
                "video.height": h_px,
                "video.width": w_px,
                "video.codec": {"libsvtav1": "av1", "libx264": "h264"}.get(codec, codec),
                "video.pix_fmt": "yuv420p",
                "video.is_depth_map": False,
                "video.fps": fps,
                "video.channels": 3,
                "has_audio": False,
            },
        }
    info = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": "tripilot_ff_bimanual_mobile",
        "total_episodes": len(episodes),
        "total_frames": total,
        "total_tasks": len(tasks),
        "chunks_size": 1000,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 500,
        "fps": fps,
        "splits": {"train": f"0:{len(episodes)}"},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        "features": features,
    }
    (out / "meta" / "info.json").write_text(json.dumps(info, indent=2))
    secs = time.perf_counter() - t0
    log.info("export: %d episodes, %d frames to %s in %.1f s (%s)", len(episodes), total, out, secs, codec)
    return ExportResult(out, len(episodes), total, secs, codec)
