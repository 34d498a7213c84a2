"""Demonstrations for ACT: the recorder's native HDF5 episodes or a LeRobotDataset v3 folder.

Both readers produce the same :class:`Episode`: per-frame proprioception (qpos 14 + measured base twist 3),
torque (efforts 14) and the 17-D action ``[v_x, v_y, omega, left 6 + gripper, right 6 + gripper]``, plus
each camera's frames as JPEG bytes (decoded, resized to the model's input, on access). The layouts are
pinned in INTERFACES.md; docs/policy.md repeats what this module reads.

A training sample is ACT's: the observation at a frame t and the next ``chunk`` actions a_t..a_{t+chunk-1},
padded past the episode's end with the last action and flagged in ``is_pad`` so the loss ignores them.
Sampling is a pure function of (seed, step, rank), which makes ``--resume`` exact and DDP ranks disjoint.
"""

from __future__ import annotations

import io
import json
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .stats import Stat, Stats

log = logging.getLogger(__name__)

#: An episode with more of its tuples in gaps (no state or no command) than this is refused, not patched.
MAX_GAP_FRACTION = 0.05
NATIVE_FORMAT = "tripilot-episode"
NATIVE_VERSION = 1


class DatasetError(ValueError):
    """A dataset that cannot be read as demonstrations; the message names the file and what is wrong."""


class GappyEpisodeError(DatasetError):
    """An episode with too many tuples lacking state or command (a long network or host stall)."""


@dataclass
class Episode:
    name: str
    proprio: np.ndarray  # (N, 17) float32
    torque: np.ndarray  # (N, 14) float32
    action: np.ndarray  # (N, 17) float32
    frames: dict[str, list[bytes]]  # camera -> N JPEG images (b"" = missing frame)
    success: bool | None = None

    def __len__(self) -> int:
        return int(self.action.shape[0])


# --------------------------------------------------------------------------- native HDF5


def _hold_last(frames: list[bytes]) -> list[bytes]:
    """A tuple the recorder marked as missing a camera (b"") gets that camera's newest earlier frame, as the
    policy service, which uses the newest frame within its skew budget, would see; leading gaps get the first
    frame. Only a camera with no frame at all stays black."""
    first = next((f for f in frames if f), b"")
    out, last = [], first
    for f in frames:
        last = f or last
        out.append(last)
    return out


def read_native(path: Path, cameras: Sequence[str]) -> Episode:
    """One recorder episode file (INTERFACES.md, format_version 1)."""
    import h5py

    with h5py.File(path, "r") as f:
        fmt = f.attrs.get("format")
        if isinstance(fmt, bytes):
            fmt = fmt.decode()
        if fmt != NATIVE_FORMAT:
            raise DatasetError(f"{path}: attr format is {fmt!r}, expected {NATIVE_FORMAT!r}")
        version = int(f.attrs.get("format_version", -1))
        if version != NATIVE_VERSION:
            raise DatasetError(f"{path}: format_version {version}, this reader speaks {NATIVE_VERSION}")
        try:
            obs = f["observations"]
            qpos = np.asarray(obs["qpos"], dtype=np.float32)
            effort = np.asarray(obs["effort"], dtype=np.float32)
            base_vel = np.asarray(obs["base_velocity"], dtype=np.float32)
            arm_action = np.asarray(f["action"], dtype=np.float32)
            base_action = np.asarray(f["base_action"], dtype=np.float32)
        except KeyError as exc:
            raise DatasetError(f"{path}: missing dataset {exc}") from None
        n = qpos.shape[0]
        for label, arr, width in (
            ("qpos", qpos, 14),
            ("effort", effort, 14),
            ("base_velocity", base_vel, 3),
            ("action", arm_action, 14),
            ("base_action", base_action, 3),
        ):
            if arr.shape != (n, width):
                raise DatasetError(f"{path}: {label} has shape {arr.shape}, expected ({n}, {width})")
        raw_names = f.attrs.get("camera_names", "[]")
        if isinstance(raw_names, (bytes, str)):  # the recorder writes a JSON list (INTERFACES.md)
            raw_names = json.loads(raw_names)
        names = [c.decode() if isinstance(c, bytes) else str(c) for c in raw_names]
        images = obs.get("images")
        frames: dict[str, list[bytes]] = {}
        compress_len = np.asarray(f["compress_len"]) if "compress_len" in f else None
        for cam in cameras:
            if images is None or cam not in images:
                raise DatasetError(f"{path}: no images for camera {cam!r} (has {sorted(images or [])})")
            raw = np.asarray(images[cam])
            if raw.ndim != 2 or raw.shape[0] != n:
                raise DatasetError(f"{path}: images/{cam} has shape {raw.shape}, expected ({n}, L) JPEG bytes")
            if compress_len is not None and cam in names:
                lengths = compress_len[names.index(cam)].astype(int)
            else:
                lengths = np.full(n, raw.shape[1])
            frames[cam] = _hold_last([raw[i, : lengths[i]].tobytes() for i in range(n)])
        success = f.attrs.get("success")
    proprio = np.concatenate([qpos, base_vel], axis=1)
    action = np.concatenate([base_action, arm_action], axis=1)
    gaps = np.isnan(proprio).any(axis=1) | np.isnan(effort).any(axis=1) | np.isnan(action).any(axis=1)
    if gaps.all():
        raise DatasetError(f"{path}: no tuple has both state and command (every row is a gap)")
    if gaps.mean() > MAX_GAP_FRACTION:
        raise GappyEpisodeError(
            f"{path}: {gaps.mean():.0%} of the tuples are gaps (no state or no command; more than "
            f"{MAX_GAP_FRACTION:.0%}): re-record it, or move it out of the dataset"
        )
    proprio, effort, action = (_hold_last_row(x, gaps) for x in (proprio, effort, action))
    return Episode(path.stem, proprio, effort, action, frames, None if success is None else bool(success))


def _hold_last_row(x: np.ndarray, gaps: np.ndarray) -> np.ndarray:
    """Rows in a gap (the recorder writes NaN there) take the newest earlier good row; leading ones the first."""
    if not gaps.any():
        return x
    good = np.flatnonzero(~gaps)
    idx = np.maximum.accumulate(np.where(gaps, 0, np.arange(len(x))))
    idx[: good[0]] = good[0]
    out: np.ndarray = x[idx]
    return out


def read_native_dir(root: Path, cameras: Sequence[str]) -> list[Episode]:
    files = sorted(root.glob("episode_*.hdf5"))
    if not files:
        raise DatasetError(f"{root}: no episode_*.hdf5 files")
    out = []
    for p in files:
        import h5py

        with h5py.File(p, "r") as f:
            status = f.attrs.get("status", "complete")
            status = status.decode() if isinstance(status, bytes) else str(status)
        if status != "complete":
            log.info("skipping %s (status %s)", p.name, status)
            continue
        try:
            out.append(read_native(p, cameras))
        except GappyEpisodeError as exc:
            log.warning("skipping %s", exc)
    if not out:
        raise DatasetError(f"{root}: no usable episode (see the warnings above)")
    return out


# --------------------------------------------------------------------------- LeRobot v3


def _decode_video(path: Path) -> tuple[np.ndarray, list[np.ndarray]]:
    """Every frame of an mp4 (PyAV): presentation times (s) and RGB arrays."""
    import av

    times, images = [], []
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        for frame in container.decode(stream):
            times.append(frame.time if frame.time is not None else len(times) / 30.0)
            images.append(frame.to_ndarray(format="rgb24"))
    return np.asarray(times), images


def _jpeg(rgb: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="JPEG", quality=90)
    return buf.getvalue()


def read_lerobot(root: Path, cameras: Sequence[str]) -> list[Episode]:
    """A LeRobotDataset v3 folder (meta/info.json, data/*.parquet, videos/<key>/*.mp4; INTERFACES.md)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    info_path = root / "meta" / "info.json"
    if not info_path.is_file():
        raise DatasetError(f"{root}: no meta/info.json (not a LeRobot v3 dataset)")
    info = json.loads(info_path.read_text())
    version = str(info.get("codebase_version", ""))
    if not version.startswith("v3"):
        raise DatasetError(f"{root}: codebase_version {version!r}, this reader speaks v3.x")
    data_files = sorted((root / "data").glob("chunk-*/file-*.parquet"))
    ep_files = sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    if not data_files or not ep_files:
        raise DatasetError(f"{root}: no data/chunk-*/file-*.parquet or meta/episodes/chunk-*/file-*.parquet")
    data = pa.concat_tables([pq.read_table(p) for p in data_files])
    for col in ("action", "observation.state", "observation.effort", "observation.base_velocity", "episode_index"):
        if col not in data.column_names:
            raise DatasetError(f"{root}: data has no column {col!r}")
    meta = pa.concat_tables([pq.read_table(p) for p in ep_files]).to_pydict()
    meta_row = {int(e): i for i, e in enumerate(meta["episode_index"])}
    video_tpl = info.get("video_path", "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4")
    ep_index = np.asarray(data.column("episode_index").to_numpy())
    order = np.argsort(np.asarray(data.column("index").to_numpy()), kind="stable")

    def column(name: str, rows: np.ndarray) -> np.ndarray:
        return np.asarray(data.column(name).take(pa.array(rows)).to_pylist(), dtype=np.float32)

    cache: dict[Path, tuple[np.ndarray, list[np.ndarray]]] = {}
    out = []
    for ep in sorted(set(ep_index.tolist())):
        rows = order[ep_index[order] == ep]
        proprio = np.concatenate([column("observation.state", rows), column("observation.base_velocity", rows)], 1)
        ts = np.asarray(data.column("timestamp").take(pa.array(rows)).to_pylist(), dtype=np.float64)
        frames: dict[str, list[bytes]] = {}
        if ep not in meta_row:
            raise DatasetError(f"{root}: episode {ep} is not in meta/episodes")
        r = meta_row[ep]
        for cam in cameras:
            key = f"observation.images.{cam}"
            try:
                chunk, file = int(meta[f"videos/{key}/chunk_index"][r]), int(meta[f"videos/{key}/file_index"][r])
                t0 = float(meta[f"videos/{key}/from_timestamp"][r])
            except KeyError:
                raise DatasetError(f"{root}: meta/episodes has no video entry for {key!r}") from None
            path = root / video_tpl.format(video_key=key, chunk_index=chunk, file_index=file)
            if path not in cache:
                cache[path] = _decode_video(path)
            times, images = cache[path]
            idx = np.clip(np.searchsorted(times, t0 + ts - 1e-4), 0, len(images) - 1)
            frames[cam] = [_jpeg(images[i]) for i in idx]
        effort, action = column("observation.effort", rows), column("action", rows)
        out.append(Episode(f"episode_{int(ep):06d}", proprio, effort, action, frames))
    return out


def load_dataset(root: str | Path, cameras: Sequence[str]) -> list[Episode]:
    """Native episodes or LeRobot v3, told apart by what the folder holds."""
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"{root}: not a directory")
    if (root / "meta" / "info.json").is_file():
        episodes = read_lerobot(root, cameras)
    else:
        episodes = read_native_dir(root, cameras)
    if not episodes:
        raise DatasetError(f"{root}: no complete episodes")
    log.info("dataset %s: %d episodes, %d frames", root, len(episodes), sum(len(e) for e in episodes))
    return episodes


def compute_stats(episodes: Sequence[Episode]) -> Stats:
    return Stats(
        proprio=Stat.of(np.concatenate([e.proprio for e in episodes])),
        torque=Stat.of(np.concatenate([e.torque for e in episodes])),
        action=Stat.of(np.concatenate([e.action for e in episodes])),
        n_frames=sum(len(e) for e in episodes),
    )


def split(episodes: Sequence[Episode], val_fraction: float, seed: int) -> tuple[list[Episode], list[Episode]]:
    """Whole episodes go to validation (frames of one episode are too alike to test generalisation)."""
    order = np.random.default_rng(seed).permutation(len(episodes))
    n_val = round(val_fraction * len(episodes))
    if len(episodes) > 1:
        n_val = min(max(n_val, 1 if val_fraction > 0 else 0), len(episodes) - 1)
    else:
        n_val = 0
    val = [episodes[i] for i in sorted(order[:n_val])]
    train = [episodes[i] for i in sorted(order[n_val:])]
    return train, val


def decode_jpeg(data: bytes, hw: tuple[int, int]) -> np.ndarray:
    """(3, H, W) float32 in [0, 1]; a missing frame is black."""
    from PIL import Image

    h, w = hw
    if not data:
        return np.zeros((3, h, w), dtype=np.float32)
    img = Image.open(io.BytesIO(data)).convert("RGB")
    if img.size != (w, h):
        img = img.resize((w, h), Image.Resampling.BILINEAR)
    return np.asarray(img, dtype=np.float32).transpose(2, 0, 1) / 255.0


@dataclass
class Batch:
    images: np.ndarray  # (B, n_cams, 3, H, W) float32
    proprio: np.ndarray  # (B, 17) normalised
    torque: np.ndarray  # (B, 14) normalised
    actions: np.ndarray  # (B, chunk, 17) normalised
    is_pad: np.ndarray  # (B, chunk) bool
    noise: np.ndarray  # (B, latent) standard normal: the CVAE's reparameterisation noise, drawn with the sample


class ChunkSampler:
    """Draws ACT samples from one or more datasets (co-training by sampling weight)."""

    def __init__(
        self,
        datasets: Sequence[Sequence[Episode]],
        weights: Sequence[float],
        stats: Stats,
        chunk: int,
        cameras: Sequence[str],
        image_hw: tuple[int, int],
        latent_dim: int,
    ) -> None:
        if len(datasets) != len(weights) or not datasets or any(len(d) == 0 for d in datasets):
            raise DatasetError("every dataset needs episodes and a sampling weight")
        w = np.asarray(weights, dtype=np.float64)
        if (w < 0).any() or w.sum() <= 0:
            raise DatasetError(f"sampling weights {list(weights)} must be >= 0 and not all zero")
        self.datasets, self.weights = datasets, w / w.sum()
        self.stats, self.chunk, self.cameras, self.image_hw = stats, chunk, tuple(cameras), image_hw
        self.latent_dim = latent_dim

    def sample(self, ep: Episode, t: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        n = len(ep)
        end = min(t + self.chunk, n)
        actions = np.empty((self.chunk, ep.action.shape[1]), dtype=np.float32)
        actions[: end - t] = ep.action[t:end]
        actions[end - t :] = ep.action[n - 1]
        is_pad = np.zeros(self.chunk, dtype=bool)
        is_pad[end - t :] = True
        images = np.stack([decode_jpeg(ep.frames[c][t], self.image_hw) for c in self.cameras])
        s = self.stats
        return images, s.proprio.norm(ep.proprio[t]), s.torque.norm(ep.torque[t]), s.action.norm(actions), is_pad

    def batch(self, seed: int, step: int, size: int, part: slice = slice(None)) -> Batch:
        """The global batch of ``step`` (a pure function of seed and step), or the ``part`` a DDP rank takes."""
        rng = np.random.default_rng([seed, step])
        picks = []
        for _ in range(size):
            ds = self.datasets[int(rng.choice(len(self.datasets), p=self.weights))]
            ep = ds[int(rng.integers(len(ds)))]
            picks.append((ep, int(rng.integers(len(ep))), rng.standard_normal(self.latent_dim).astype(np.float32)))
        parts = [(*self.sample(ep, t), noise) for ep, t, noise in picks[part]]
        cols = list(zip(*parts, strict=True))
        return Batch(*(np.stack(c) for c in cols))

    def fixed(self, count: int, seed: int = 0) -> list[Batch]:
        """A fixed set of batches (validation): the same samples every time it is evaluated."""
        return [self.batch(seed, (1 << 40) + i, 8) for i in range(max(1, count // 8))]
