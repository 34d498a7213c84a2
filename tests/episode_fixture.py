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
                "camera_names": list(CAMS),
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
