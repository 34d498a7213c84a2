"""Robot-side execution of policy chunks at 50 Hz: temporal aggregation aligned on the robot's clock.

The policy service predicts a chunk of actions at 10 Hz, each chunk stamped with the robot-clock time of the
observation it came from (``ActionChunk.obs_t_mono_ns``): row i is meant for ``t_obs + i * dt``. At every
50 Hz tick at robot time ``now`` the executor takes, from each buffered chunk that covers ``now``, the row
``i = round((now - t_obs) / dt)`` and averages those rows with ACT's exponential weights::

    a(now) = sum_j w_j a_j / sum_j w_j,   w_j = exp(-k * j),   j = 0 for the oldest chunk, 1 the next, ...

(ACT's temporal ensembling: the oldest prediction weighs most, which smooths; k = 0 is a plain mean,
large k follows the oldest covering chunk.) Because rows are picked by time, not by arrival order, network
and inference latency never replay stale rows: a chunk that arrives 120 ms after its observation starts
contributing at its row 6.

* A chunk is **late** and dropped (and counted) when it arrives more than ``max_latency_ms`` after its
  observation, or when none of its rows lie in the future any more.
* The policy is **stale** when no accepted chunk arrived within ``freshness_ms`` or no chunk covers ``now``;
  then :meth:`ChunkExecutor.action` returns None and the robot holds.

Pure logic with explicit time (seconds on the robot's monotonic clock), so tests drive it directly.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from tripilot.shared.config import setting


@dataclass(frozen=True)
class PolicyExecConfig:
    rate_hz: float = setting(
        50.0, "Rate at which policy actions are executed (tab:app_timing)", min=1.0, max=500.0, unit="Hz"
    )
    aggregation_k: float = setting(
        0.01, "Temporal-aggregation decay k in w_j = exp(-k j), j = 0 for the oldest covering chunk", min=0.0
    )
    max_latency_ms: float = setting(
        300.0, "Drop a chunk that arrives later than this after its observation", min=1.0, max=5000.0, unit="ms"
    )
    freshness_ms: float = setting(
        300.0,
        "Hold when no chunk was accepted for this long (the policy's freshness budget)",
        min=10.0,
        max=5000.0,
        unit="ms",
    )
    max_chunks: int = setting(32, "Chunks kept for aggregation (older ones are forgotten)", min=1, max=1000)


@dataclass
class _Chunk:
    t_obs_s: float
    dt_s: float
    actions: np.ndarray
    order: int

    def row(self, now_s: float) -> int | None:
        i = math.floor((now_s - self.t_obs_s) / self.dt_s + 0.5)
        return i if 0 <= i < len(self.actions) else None

    @property
    def end_s(self) -> float:
        return self.t_obs_s + (len(self.actions) - 0.5) * self.dt_s


class ChunkExecutor:
    """Buffer of chunks and the aggregated action at a given robot time. Not thread-safe: the robot's lock."""

    def __init__(self, cfg: PolicyExecConfig, action_dim: int = 17) -> None:
        self.cfg = cfg
        self.action_dim = action_dim
        self._chunks: deque[_Chunk] = deque(maxlen=cfg.max_chunks)
        self._last_accept_s: float | None = None
        self._order = 0
        self.accepted = 0
        self.dropped_late = 0
        self.dropped_invalid = 0
        self.ticks = 0
        self.stale_ticks = 0

    def add(self, actions: np.ndarray, t_obs_s: float, dt_s: float, now_s: float) -> bool:
        """Offer a chunk that arrived at ``now_s``; False (and counted) when it is late or malformed."""
        actions = np.asarray(actions, dtype=np.float64)
        if actions.ndim != 2 or actions.shape[1] != self.action_dim or dt_s <= 0 or not np.isfinite(actions).all():
            self.dropped_invalid += 1
            return False
        chunk = _Chunk(t_obs_s, dt_s, actions, self._order)
        if (now_s - t_obs_s) * 1e3 > self.cfg.max_latency_ms or chunk.end_s <= now_s:
            self.dropped_late += 1
            return False
        self._order += 1
        self._chunks.append(chunk)
        self._last_accept_s = now_s
        self.accepted += 1
        return True

    def fresh(self, now_s: float) -> bool:
        return self._last_accept_s is not None and (now_s - self._last_accept_s) * 1e3 <= self.cfg.freshness_ms

    def action(self, now_s: float) -> np.ndarray | None:
        """The aggregated action for robot time ``now_s``, or None (hold) when the policy is stale."""
        self.ticks += 1
        while self._chunks and self._chunks[0].end_s < now_s:
            self._chunks.popleft()
        if not self.fresh(now_s):
            self.stale_ticks += 1
            return None
        rows = []
        for c in sorted(self._chunks, key=lambda c: (c.t_obs_s, c.order)):  # oldest observation first
            i = c.row(now_s)
            if i is not None:
                rows.append(c.actions[i])
        if not rows:
            self.stale_ticks += 1
            return None
        w = np.exp(-self.cfg.aggregation_k * np.arange(len(rows)))
        out: np.ndarray = (w[:, None] * np.stack(rows)).sum(axis=0) / w.sum()
        return out

    def clear(self) -> None:
        """Forget every chunk (on leaving POLICY): a later engage starts from fresh predictions only."""
        self._chunks.clear()
        self._last_accept_s = None

    def counters(self) -> dict[str, float]:
        return {
            "policy_chunks_accepted": float(self.accepted),
            "policy_chunks_dropped_late": float(self.dropped_late),
            "policy_chunks_dropped_invalid": float(self.dropped_invalid),
            "policy_stale_ticks": float(self.stale_ticks),
        }


def split_action(a: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """17-D policy action -> (base twist (3), arm joints (12, left then right), grippers (2, left, right))."""
    a = np.asarray(a, dtype=np.float64)
    return a[0:3], np.concatenate([a[3:9], a[10:16]]), np.array([a[9], a[16]])
