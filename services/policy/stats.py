"""Normalisation statistics: computed from the training set, saved beside the checkpoint as JSON.

No torch here, so the robot-side code and tools can read a checkpoint's statistics without it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

#: A channel whose spread is below this (a joint that never moved) is only centred, never blown up.
MIN_STD = 1e-2


@dataclass(frozen=True)
class Stat:
    mean: np.ndarray
    std: np.ndarray

    @staticmethod
    def of(x: np.ndarray) -> Stat:
        x = np.asarray(x, dtype=np.float64).reshape(-1, x.shape[-1])
        return Stat(mean=x.mean(axis=0), std=np.maximum(x.std(axis=0), MIN_STD))

    def norm(self, x: np.ndarray) -> np.ndarray:
        out: np.ndarray = ((np.asarray(x, dtype=np.float64) - self.mean) / self.std).astype(np.float32)
        return out

    def denorm(self, x: np.ndarray) -> np.ndarray:
        out: np.ndarray = np.asarray(x, dtype=np.float64) * self.std + self.mean
        return out


@dataclass(frozen=True)
class Stats:
    """Per-channel mean and std of proprioception (17), torque (14) and actions (17)."""

    proprio: Stat
    torque: Stat
    action: Stat
    n_frames: int

    def to_json(self) -> dict[str, Any]:
        return {
            name: {"mean": s.mean.tolist(), "std": s.std.tolist()}
            for name, s in (("proprio", self.proprio), ("torque", self.torque), ("action", self.action))
        } | {"n_frames": self.n_frames}

    @staticmethod
    def from_json(data: dict[str, Any]) -> Stats:
        def stat(key: str) -> Stat:
            d = data[key]
            return Stat(mean=np.asarray(d["mean"], dtype=np.float64), std=np.asarray(d["std"], dtype=np.float64))

        return Stats(proprio=stat("proprio"), torque=stat("torque"), action=stat("action"), n_frames=data["n_frames"])
