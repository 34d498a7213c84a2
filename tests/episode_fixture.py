"""Tiny synthetic episodes in the recorder's native layout (INTERFACES.md), written with h5py.

Not a second recorder: only enough of the layout for the policy's readers and trainer. The signal is
learnable: the action follows the proprioception and the torque, and the image brightness encodes time,
so a few training steps visibly lower the loss.
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np

CAMS = ("head", "left_wrist", "right_wrist")


def _jpeg(rgb: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="JPEG", quality=85)
    return buf.getvalue()


def episode_arrays(n: int, seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 1.0, n)[:, None]
    phase = rng.uniform(0, 2 * np.pi, size=(1, 14))
    qpos = (0.5 * np.sin(2 * np.pi * t + phase)).astype(np.float32)
    effort = (2.0 * np.cos(2 * np.pi * t + phase)).astype(np.float32)
    base_vel = np.concatenate([0.2 * t, 0.0 * t, 0.1 * np.sin(np.pi * t)], axis=1).astype(np.float32)
    action = (qpos + 0.05 * effort).astype(np.float32)  # the target leads the pose, by the torque
    base_action = (base_vel + 0.01).astype(np.float32)
    return {"qpos": qpos, "effort": effort, "base_velocity": base_vel, "action": action, "base_action": base_action}


def write_episode(path: Path, n: int = 40, seed: int = 0, hw: tuple[int, int] = (48, 64), missing: int = -1) -> Path:
    """One episode file; frame ``missing`` (if >= 0) of the wrist camera is left out, as the recorder does."""
    import h5py

    a = episode_arrays(n, seed)
    h, w = hw
    jpegs: dict[str, list[bytes]] = {}
    for ci, cam in enumerate(CAMS):
        frames = []
        for i in range(n):
            img = np.zeros((h, w, 3), dtype=np.uint8)
            img[..., ci] = int(255 * i / max(n - 1, 1))
            img[: h // 2, : int(w * (0.2 + 0.6 * i / n))] = 200
            frames.append(b"" if (i == missing and cam == "left_wrist") else _jpeg(img))
        jpegs[cam] = frames
    width = max(len(b) for fr in jpegs.values() for b in fr)
    with h5py.File(path, "w") as f:
        f.attrs.update(
            {
                "format": "tripilot-episode",
                "format_version": 1,
                "sim": True,
                "rate_hz": 50.0,
                "task": "synthetic",
                "operator": "fixture",
                "robot_id": "robot",
                "channels": json.dumps({"pedal": True, "force": True, "guidance": True}),
                "condition": "full",
                "software_version": "test",
                "start_wall_ns": 0,
                "clock_offsets": "{}",
                "status": "complete",
                "success": True,
                "camera_names": json.dumps(list(CAMS)),  # as the recorder writes it
            }
        )
        f["timestamp_s"] = np.arange(n) / 50.0
        obs = f.create_group("observations")
        obs["qpos"] = a["qpos"]
        obs["qvel"] = np.gradient(a["qpos"], axis=0).astype(np.float32)
        obs["effort"] = a["effort"]
        obs["base_velocity"] = a["base_velocity"]
        img = obs.create_group("images")
        lengths = np.zeros((len(CAMS), n), dtype=np.int64)
        valid = np.ones((n, len(CAMS)), dtype=bool)
        for ci, cam in enumerate(CAMS):
            padded = np.zeros((n, width), dtype=np.uint8)
            for i, b in enumerate(jpegs[cam]):
                padded[i, : len(b)] = np.frombuffer(b, dtype=np.uint8)
                lengths[ci, i] = len(b)
                valid[i, ci] = bool(b)
            img[cam] = padded
        obs["images_valid"] = valid
        f["compress_len"] = lengths
        f["action"] = a["action"]
        f["base_action"] = a["base_action"]
    return path


def write_dataset(root: Path, episodes: int = 4, n: int = 40, seed: int = 0, **kw: object) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    for i in range(episodes):
        write_episode(root / f"episode_{i:06d}.hdf5", n=n, seed=seed + i, **kw)  # type: ignore[arg-type]
    return root


def write_lerobot(root: Path, episodes: int = 2, n: int = 20, fps: int = 50, hw: tuple[int, int] = (48, 64)) -> Path:
    """A LeRobotDataset v3 folder as the recorder's export writes it (INTERFACES.md): parquet + one mp4 per camera."""
    import av
    import pyarrow as pa
    import pyarrow.parquet as pq

    (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True, exist_ok=True)
    (root / "data" / "chunk-000").mkdir(parents=True, exist_ok=True)
    cols: dict[str, list] = {
        k: []
        for k in (
            "action",
            "observation.state",
            "observation.effort",
            "observation.base_velocity",
            "timestamp",
            "frame_index",
            "episode_index",
            "index",
            "task_index",
        )
    }
    ep_rows: dict[str, list] = {"episode_index": [], "length": []}
    h, w = hw
    for ci, cam in enumerate(CAMS):
        key = f"observation.images.{cam}"
        path = root / "videos" / key / "chunk-000" / "file-000.mp4"
        path.parent.mkdir(parents=True, exist_ok=True)
        with av.open(str(path), "w") as out:
            stream = out.add_stream("mpeg4", rate=fps)
            stream.width, stream.height, stream.pix_fmt = w, h, "yuv420p"
            k = 0
            for _ep in range(episodes):
                for i in range(n):
                    img = np.zeros((h, w, 3), dtype=np.uint8)
                    img[..., ci] = int(255 * i / max(n - 1, 1))
                    frame = av.VideoFrame.from_ndarray(img, format="rgb24")
                    frame.pts = k
                    k += 1
                    for pkt in stream.encode(frame):
                        out.mux(pkt)
            for pkt in stream.encode():
                out.mux(pkt)
        ep_rows[f"videos/{key}/chunk_index"] = [0] * episodes
        ep_rows[f"videos/{key}/file_index"] = [0] * episodes
        ep_rows[f"videos/{key}/from_timestamp"] = [ep * n / fps for ep in range(episodes)]
        ep_rows[f"videos/{key}/to_timestamp"] = [(ep + 1) * n / fps for ep in range(episodes)]
    for ep in range(episodes):
        a = episode_arrays(n, seed=ep)
        for i in range(n):
            cols["action"].append(np.concatenate([a["base_action"][i], a["action"][i]]).tolist())
            cols["observation.state"].append(a["qpos"][i].tolist())
            cols["observation.effort"].append(a["effort"][i].tolist())
            cols["observation.base_velocity"].append(a["base_velocity"][i].tolist())
            cols["timestamp"].append(i / fps)
            cols["frame_index"].append(i)
            cols["episode_index"].append(ep)
            cols["index"].append(ep * n + i)
            cols["task_index"].append(0)
        ep_rows["episode_index"].append(ep)
        ep_rows["length"].append(n)
    pq.write_table(pa.table(cols), root / "data" / "chunk-000" / "file-000.parquet")
    pq.write_table(pa.table(ep_rows), root / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    pq.write_table(pa.table({"task_index": [0], "task": ["synthetic"]}), root / "meta" / "tasks.parquet")
    info = {
        "codebase_version": "v3.0",
        "fps": fps,
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        "total_episodes": episodes,
        "total_frames": episodes * n,
    }
    (root / "meta" / "info.json").write_text(json.dumps(info))
    return root
