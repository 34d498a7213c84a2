"""The Cartesian manipulability field m(x) and its differentiable approximation m-hat(x).

Definition. w(q) = sqrt(det(J_v J_v^T)) is the translational manipulability of
the tool centre point (J_v: the 3x6 position rows of the Jacobian, as
:meth:`tripilot.shared.dynamics.ArmModel.manipulability` computes it with
``kind="translational"``; the full 6x6 form would mix metres and radians). The
field is the best w achievable with the TCP at position x (arm base frame),
normalised by the best w anywhere in the workspace and squared:

    m(x) = ( max_{q : tcp(q) in voxel(x)} w(q) / max_q w(q) )^2   in [0, 1]

Why squared (``m_exponent = 2``). For the PiPER the best achievable w stays
high until the arm is almost straight: one centimetre short of full stretch
the elbow is still bent by ~20 degrees and w is ~0.42 of its maximum, because
near a stretch singularity w grows with the square root of the distance to the
edge of reach. Linearly normalised, m < 0.175 would cover only the last few
millimetres, a cusp no smooth approximation can resolve (the first fit put
m-hat = 0.25 at full stretch, so guidance could never fire). Squared, m is
det(J_v J_v^T) / max (Yoshikawa's measure before the root, a polynomial in q):
near the edge it falls linearly with the distance to it, m-hat follows it, and
m_min = 0.175 (tab:app_control) means "the best w here is below 42 % of the
arm's best": with the shipped artifact, within about 1 cm of full stretch at
shoulder height, 2 cm when reaching up at 45 degrees and 5 cm at 60 degrees
(steep up-reaches are poor). The other region below m_min, around the base
axis, is excluded by the r_stretch gate. Raising m_min widens the band; ``m_exponent = 1`` gives the
linear variant. The field is the same for both arms (each in its own base
frame: the arms are identical and stand upright).

Sampling (offline, ``tripilot field train``). Joint configurations are drawn
uniformly within the PiPER's limits. Joint 1 turns the whole arm about the base
z axis without changing w, so every configuration is reused for
``q1_copies`` independent uniform draws of q1 by rotating its TCP position: the
default 4,000,000 configurations x 32 = 128 million FK samples, binned into 2.5
cm voxels (max per voxel). The reachable workspace is about 1.05e5 such voxels,
so a voxel sees ~1000 samples on average; against a 3x denser run the per-voxel
maximum falls short by 0.005 on average (m in [0, 1]), well below m-hat's own
error. 2.5 cm is well below the scale on which m changes (the arm is
0.75 m long) and a quarter of the 0.1 m r_stretch margin the guidance cares about.
m-hat is fitted to each reached voxel's best sample *at that sample's exact
position*, plus m = 0 just outside the outer edge of reach (see
:func:`training_set`), so the steep fall of m before full stretch sits where it
really is. The artifact also carries the reached-voxel mask, so overlays can
show "out of reach" exactly (:meth:`ManipulabilityField.value_masked`).

Approximation. A 3-64-64-1 tanh MLP (smooth, cheap to differentiate) is fitted
with torch (Adam, cosine schedule) on 90 % of the voxels and scored on the
held-out 10 % (MAE, RMSE,
max error, R^2, stored in the artifact's metadata), and on the same held-out
points for what guidance makes of it: how often m-hat takes the gate decision
(stretched |x| > r_stretch and m < m_min) as m does (:func:`gate_agreement`). At run time it is evaluated
in numpy only (no torch import): about 10-20 us per value + gradient.

Artifact. ``data/manipulability_field.npz`` (weights) beside
``data/manipulability_field.json`` (metadata: format version, kinematics
fingerprint of the description it was computed from, sample counts, voxel size,
normalisation, held-out accuracy). :meth:`ManipulabilityField.load` refuses an
unknown format version with a ConfigError naming the file.
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from ..description.piper import PIPER, PiperSpec
from ..errors import ConfigError

FORMAT_VERSION = 1
DATA_DIR = Path(__file__).resolve().parent / "data"
DEFAULT_ARTIFACT = DATA_DIR / "manipulability_field.npz"


def metadata_path(npz_path: Path) -> Path:
    """The JSON metadata that sits beside an artifact's weights."""
    return npz_path.with_suffix(".json")


# --------------------------------------------------------------------------- batched kinematics


def _axis_rotations(axis: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotations by angles ``q`` about the unit ``axis`` (Rodrigues)."""
    k = axis / np.linalg.norm(axis)
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    s = np.sin(q)[:, None, None]
    c = np.cos(q)[:, None, None]
    out: np.ndarray = np.eye(3)[None] + s * K[None] + (1.0 - c) * (K @ K)[None]
    return out


@dataclass(frozen=True)
class _ChainLink:
    R: np.ndarray
    p: np.ndarray
    joint: int | None
    axis: np.ndarray


class BatchKinematics:
    """TCP positions and translational manipulability for many configurations at once (numpy).

    Built from the same :class:`PiperSpec` the Pinocchio model is generated
    from; ``tests/test_feedback_field.py`` checks it against
    :class:`tripilot.shared.dynamics.ArmModel` sample by sample. It exists
    because the offline field needs millions of evaluations.
    """

    def __init__(self, spec: PiperSpec = PIPER) -> None:
        self.spec = spec
        joints = {f"joint{i + 1}": i for i in range(6)}
        chain: list[_ChainLink] = []
        for link in spec.links:
            if link.name.startswith("finger"):
                continue
            T = link.T_parent_link
            j = joints.get(link.joint or "") if link.joint_type == "hinge" else None
            chain.append(_ChainLink(T[:3, :3].copy(), T[:3, 3].copy(), j, np.asarray(link.joint_axis, dtype=float)))
            if link.name == "gripper_base":
                break
        else:
            raise ValueError("the PiPER description has no gripper_base link")
        if sorted(c.joint for c in chain if c.joint is not None) != list(range(6)):
            raise ValueError("the PiPER chain must contain hinge joints joint1..joint6")
        self._chain = tuple(chain)
        self._tcp = np.asarray(spec.tcp_offset_m, dtype=np.float64)

    def shoulder_m(self) -> np.ndarray:
        """Joint 2's axis origin (the shoulder) in the arm base frame; reach is measured around it."""
        R = np.eye(3)
        p: np.ndarray = np.zeros(3)
        for link in self._chain:
            p = p + R @ link.p
            R = R @ link.R
            if link.joint == 1:
                return p
        raise AssertionError("chain without joint2")

    def tcp_and_manipulability(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) TCP positions in the arm base frame and (N,) w = sqrt(det(J_v J_v^T))."""
        q = np.atleast_2d(np.asarray(q, dtype=np.float64))
        n = q.shape[0]
        R = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
        p = np.zeros((n, 3))
        axes = np.empty((6, n, 3))
        origins = np.empty((6, n, 3))
        for link in self._chain:
            p = p + R @ link.p
            R = R @ link.R
            if link.joint is not None:
                axes[link.joint] = R @ link.axis
                origins[link.joint] = p
                R = R @ _axis_rotations(link.axis, q[:, link.joint])
        tcp = p + R @ self._tcp
        J = np.cross(axes, tcp[None] - origins)  # (6, N, 3): column i of J_v per sample
        A = np.einsum("jni,jnk->nik", J, J)  # J_v J_v^T, (N, 3, 3)
        det = (
            A[:, 0, 0] * (A[:, 1, 1] * A[:, 2, 2] - A[:, 1, 2] * A[:, 2, 1])
            - A[:, 0, 1] * (A[:, 1, 0] * A[:, 2, 2] - A[:, 1, 2] * A[:, 2, 0])
            + A[:, 0, 2] * (A[:, 1, 0] * A[:, 2, 1] - A[:, 1, 1] * A[:, 2, 0])
        )
        return tcp, np.sqrt(np.maximum(det, 0.0))


def kinematics_fingerprint(spec: PiperSpec = PIPER) -> str:
    """sha256 of everything m(x) depends on: the chain's joint placements and axes, the TCP, the limits."""
    h = hashlib.sha256()
    for link in spec.links:
        if link.name.startswith("finger"):
            continue
        h.update(link.name.encode())
        h.update(link.joint_type.encode())
        h.update(np.round(np.asarray(link.joint_pos_m + link.joint_rpy_rad + link.joint_axis), 9).tobytes())
    h.update(np.round(np.asarray(spec.tcp_offset_m), 9).tobytes())
    h.update(np.round(np.asarray(spec.q_min_rad), 9).tobytes())
    h.update(np.round(np.asarray(spec.q_max_rad), 9).tobytes())
    return h.hexdigest()[:16]


# --------------------------------------------------------------------------- the sampled field


@dataclass(frozen=True)
class FieldSamplingConfig:
    """How m(x) is sampled offline (defaults: the shipped artifact)."""

    configurations: int = 4_000_000
    q1_copies: int = 32
    voxel_m: float = 0.025
    m_exponent: float = 2.0
    seed: int = 0
    chunk: int = 100_000


@dataclass(frozen=True)
class VoxelField:
    """Max w per voxel on a regular grid in the arm base frame (``w_best`` < 0: never reached).

    ``x_best`` is the exact TCP position of the sample that attained each voxel's
    maximum, so the envelope is known at true positions, not blurred to centres.
    """

    origin_m: np.ndarray
    voxel_m: float
    shape: tuple[int, int, int]
    w_best: np.ndarray
    x_best: np.ndarray
    counts: np.ndarray
    samples: int
    w_max: float
    shoulder_m: np.ndarray
    m_exponent: float = 2.0

    def centres(self, flat_index: np.ndarray) -> np.ndarray:
        ijk = np.stack(np.unravel_index(flat_index, self.shape), axis=-1)
        out: np.ndarray = self.origin_m + (ijk + 0.5) * self.voxel_m
        return out

    def m_of_voxels(self) -> np.ndarray:
        """m = (w_best / w_max)^m_exponent per voxel (0 where never reached), flat."""
        ratio = np.clip(self.w_best / self.w_max, 0.0, 1.0)
        out: np.ndarray = np.where(self.counts > 0, ratio**self.m_exponent, 0.0)
        return out

    def lookup(self, x: np.ndarray) -> np.ndarray:
        """m at positions (N, 3) by voxel lookup (0 outside the grid or unreached)."""
        x = np.atleast_2d(x)
        ijk = np.floor((x - self.origin_m) / self.voxel_m).astype(np.int64)
        inside = np.all((ijk >= 0) & (ijk < np.asarray(self.shape)), axis=1)
        out = np.zeros(x.shape[0])
        if inside.any():
            flat = np.ravel_multi_index(tuple(ijk[inside].T), self.shape)
            out[inside] = self.m_of_voxels()[flat]
        return out


def _progress(total: int, desc: str, enabled: bool) -> Any:
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="cfg", unit_scale=True, leave=False)


def sample_field(cfg: FieldSamplingConfig, spec: PiperSpec = PIPER, *, progress: bool = False) -> VoxelField:
    """Sample m(x): uniform joint configurations, q1 replicated by rotation, max w per voxel."""
    kin = BatchKinematics(spec)
    rng = np.random.default_rng(cfg.seed)
    q_lo = np.asarray(spec.q_min_rad, dtype=np.float64)
    q_hi = np.asarray(spec.q_max_rad, dtype=np.float64)
    # Grid bounds: the reach of a fixed pilot sample, padded by 5 cm and snapped to the voxel
    # lattice, so fields of any sample count share one grid.
    pilot, _ = kin.tcp_and_manipulability(np.random.default_rng(12345).uniform(q_lo, q_hi, size=(50_000, 6)))
    v = cfg.voxel_m
    radius = math.ceil((float(np.max(np.linalg.norm(pilot[:, :2], axis=1))) + 0.05) / v) * v
    z_lo = math.floor((float(pilot[:, 2].min()) - 0.05) / v) * v
    z_hi = math.ceil((float(pilot[:, 2].max()) + 0.05) / v) * v
    origin = np.array([-radius, -radius, z_lo])
    n_xy = round(2 * radius / v)
    shape = (n_xy, n_xy, round((z_hi - z_lo) / v))
    size = shape[0] * shape[1] * shape[2]
    w_best = np.full(size, -1.0)
    x_best = np.zeros((size, 3))
    counts = np.zeros(size, dtype=np.int64)
    bar = _progress(cfg.configurations, "sampling m(x)", progress)
    done = 0
    while done < cfg.configurations:
        n = min(cfg.chunk, cfg.configurations - done)
        q = rng.uniform(q_lo, q_hi, size=(n, 6))
        tcp, w = kin.tcp_and_manipulability(q)
        for _ in range(cfg.q1_copies):
            dq1 = rng.uniform(q_lo[0], q_hi[0], size=n) - q[:, 0]
            c, s = np.cos(dq1), np.sin(dq1)
            x = c * tcp[:, 0] - s * tcp[:, 1]
            y = s * tcp[:, 0] + c * tcp[:, 1]
            i = np.floor((x - origin[0]) / v).astype(np.int64)
            j = np.floor((y - origin[1]) / v).astype(np.int64)
            k = np.floor((tcp[:, 2] - origin[2]) / v).astype(np.int64)
            ok = (i >= 0) & (i < shape[0]) & (j >= 0) & (j < shape[1]) & (k >= 0) & (k < shape[2])
            flat = (i[ok] * shape[1] + j[ok]) * shape[2] + k[ok]
            w_ok = w[ok]
            np.maximum.at(w_best, flat, w_ok)
            # Remember where each new maximum was attained (ties are measure-zero).
            top = w_ok >= w_best[flat]
            x_best[flat[top]] = np.stack((x[ok][top], y[ok][top], tcp[ok, 2][top]), axis=1)
            counts += np.bincount(flat, minlength=size)
        done += n
        if bar is not None:
            bar.update(n)
    if bar is not None:
        bar.close()
    reached = counts > 0
    return VoxelField(
        origin_m=origin,
        voxel_m=v,
        shape=shape,
        w_best=w_best,
        x_best=x_best,
        counts=counts,
        samples=cfg.configurations * cfg.q1_copies,
        w_max=float(w_best[reached].max()),
        shoulder_m=kin.shoulder_m(),
        m_exponent=cfg.m_exponent,
    )


ShellMode = Literal["outer", "none", "all"]


def training_set(field: VoxelField, *, shell: ShellMode = "outer") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(positions (N, 3), m (N,), reached (N,)): every reached voxel's best sample, plus edge zeros.

    Reached voxels contribute the exact position of their best sample
    (``x_best``) with its m, so the steep fall of m over the last centimetres
    before full stretch is learnt where it happens instead of being blurred over
    a voxel. ``shell`` adds m = 0 at the centres of empty voxels beside reached
    ones: ``"outer"`` (default) only where the empty voxel lies radially outside
    the reach as seen from the shoulder, i.e. at full stretch, where the best w
    really goes to zero; ``"all"`` also at the inner edges (the base, the joint-1
    limit sector), which are not a dexterity feature (m is high right up to
    them) and only cost the MLP accuracy; ``"none"`` leaves m-hat unconstrained
    beyond reach. Sampling holes (four or more reached neighbours) never count
    as edges. Reach itself is answered exactly by the artifact's voxel mask
    (:meth:`ManipulabilityField.reachable`).
    """
    reached = (field.counts > 0).reshape(field.shape)
    flat_reached = reached.reshape(-1)
    idx = np.flatnonzero(flat_reached)
    x = field.x_best[idx]
    m = field.m_of_voxels()[idx]
    if shell == "none":
        return x, m, np.ones(idx.shape[0], dtype=bool)
    padded = np.pad(reached, 1)
    neighbours = np.zeros(field.shape, dtype=np.int64)
    for axis in range(3):
        for shift in (-1, 1):
            neighbours += np.roll(padded, shift, axis=axis)[1:-1, 1:-1, 1:-1]
    edge = np.flatnonzero((~reached & (neighbours >= 1) & (neighbours < 4)).reshape(-1))
    centres = field.centres(edge)
    if shell == "outer":
        radial = centres - field.shoulder_m
        radial /= np.maximum(np.linalg.norm(radial, axis=1, keepdims=True), 1e-9)
        inward = centres - 1.5 * field.voxel_m * radial
        ijk = np.floor((inward - field.origin_m) / field.voxel_m).astype(np.int64)
        inside = np.all((ijk >= 0) & (ijk < np.asarray(field.shape)), axis=1)
        outer = np.zeros(edge.shape[0], dtype=bool)
        outer[inside] = flat_reached[np.ravel_multi_index(tuple(ijk[inside].T), field.shape)]
        centres = centres[outer]
    x = np.concatenate([x, centres])
    m = np.concatenate([m, np.zeros(centres.shape[0])])
    is_reached = np.concatenate([np.ones(idx.shape[0], dtype=bool), np.zeros(centres.shape[0], dtype=bool)])
    return x, m, is_reached


def reach_arrays(field: VoxelField) -> dict[str, np.ndarray]:
    """The reached-voxel mask as artifact arrays (bit-packed)."""
    return {
        "reach_bits": np.packbits((field.counts > 0).astype(np.uint8)),
        "reach_origin_m": np.asarray(field.origin_m, dtype=np.float64),
        "reach_shape": np.asarray(field.shape, dtype=np.int64),
        "reach_voxel_m": np.asarray([field.voxel_m], dtype=np.float64),
    }


# --------------------------------------------------------------------------- accuracy


def accuracy(m_true: np.ndarray, m_pred: np.ndarray) -> dict[str, float]:
    """MAE, RMSE, max |error| and R^2 of a prediction."""
    err = np.asarray(m_pred, dtype=np.float64) - np.asarray(m_true, dtype=np.float64)
    ss_res = float(np.sum(err * err))
    ss_tot = float(np.sum((m_true - np.mean(m_true)) ** 2))
    return {
        "mae": float(np.mean(np.abs(err))),
        "rmse": float(math.sqrt(np.mean(err * err))),
        "max_error": float(np.max(np.abs(err))),
        "r2": 1.0 - ss_res / ss_tot if ss_tot > 0 else float("nan"),
        "count": int(err.shape[0]),
    }


def gate_agreement(
    x_m: np.ndarray, m_true: np.ndarray, m_pred: np.ndarray, *, r_stretch_m: float, m_min: float
) -> dict[str, float]:
    """How often m-hat takes guidance's gate decision as m would: active iff |x| > r_stretch and m < m_min.

    ``x_m`` (N, 3) in the arm base frame, as guidance measures |x|. ``agreement`` is over all N points,
    ``agreement_stretched`` over the stretched ones (the only ones where m matters); ``missed``: m says
    active, m-hat not; ``false_active``: m-hat says active, m not.
    """
    stretched = np.linalg.norm(np.atleast_2d(x_m), axis=1) > r_stretch_m
    on_true = stretched & (np.asarray(m_true) < m_min)
    on_pred = stretched & (np.asarray(m_pred) < m_min)
    same = on_true == on_pred
    n_st = int(stretched.sum())
    return {
        "r_stretch_m": float(r_stretch_m),
        "m_min": float(m_min),
        "count": int(same.shape[0]),
        "stretched": n_st,
        "agreement": float(same.mean()) if same.size else float("nan"),
        "agreement_stretched": float(same[stretched].mean()) if n_st else float("nan"),
        "active_m": int(on_true.sum()),
        "active_m_hat": int(on_pred.sum()),
        "missed": int((on_true & ~on_pred).sum()),
        "false_active": int((on_pred & ~on_true).sum()),
    }


# --------------------------------------------------------------------------- training (torch, offline only)


def holdout_indices(n: int, fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(held-out, train) indices of :func:`train_mlp`'s split; the same seed gives the same split again."""
    perm = np.random.default_rng(seed).permutation(n)
    n_hold = max(1, round(fraction * n))
    return perm[:n_hold], perm[n_hold:]


@dataclass(frozen=True)
class FieldTrainConfig:
    """How m-hat is fitted (defaults: the shipped artifact)."""

    hidden: int = 64
    epochs: int = 600
    batch: int = 2048
    lr: float = 1e-2
    lr_final: float = 5e-5
    holdout_fraction: float = 0.1
    seed: int = 0
    #: One thread: the tiny network gains little from more, and torch's thread pool
    #: crawls (10x slower measured) on a busy two-core host.
    threads: int = 1


def train_mlp(
    x: np.ndarray,
    m: np.ndarray,
    reached: np.ndarray,
    cfg: FieldTrainConfig,
    *,
    progress: bool = False,
    log: Callable[[str], None] | None = None,
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Fit the 3-H-H-1 tanh MLP on a train split; return numpy weights and held-out metrics."""
    import torch  # offline only: run time never imports torch

    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.threads)
    n = x.shape[0]
    hold, train = holdout_indices(n, cfg.holdout_fraction, cfg.seed)
    lo, hi = x.min(axis=0), x.max(axis=0)
    centre = 0.5 * (lo + hi)
    scale = 0.5 * (hi - lo)
    z = ((x - centre) / scale).astype(np.float32)
    zt = torch.from_numpy(z[train])
    mt = torch.from_numpy(m[train].astype(np.float32))[:, None]
    h = cfg.hidden
    net = torch.nn.Sequential(
        torch.nn.Linear(3, h), torch.nn.Tanh(), torch.nn.Linear(h, h), torch.nn.Tanh(), torch.nn.Linear(h, 1)
    )
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    steps_per_epoch = max(1, math.ceil(train.shape[0] / cfg.batch))
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=cfg.epochs * steps_per_epoch, eta_min=cfg.lr_final)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.epochs, desc="training m-hat", unit="epoch", leave=False)
    t0 = time.monotonic()
    loss_val = float("nan")
    for epoch in range(cfg.epochs):
        order = torch.randperm(zt.shape[0])
        for b in range(steps_per_epoch):
            sel = order[b * cfg.batch : (b + 1) * cfg.batch]
            opt.zero_grad()
            loss = torch.mean((net(zt[sel]) - mt[sel]) ** 2)
            loss.backward()
            opt.step()
            sched.step()
            loss_val = float(loss.detach())
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{loss_val:.2e}")
        elif log is not None and (epoch + 1) % max(1, cfg.epochs // 5) == 0:
            log(f"epoch {epoch + 1}/{cfg.epochs}: train mse {loss_val:.3e}")
    if bar is not None:
        bar.close()
    layers = [mod for mod in net if isinstance(mod, torch.nn.Linear)]
    weights: dict[str, np.ndarray] = {"x_centre": centre.astype(np.float64), "x_scale": scale.astype(np.float64)}
    for i, layer in enumerate(layers, start=1):
        weights[f"W{i}"] = layer.weight.detach().numpy().astype(np.float64)
        weights[f"b{i}"] = layer.bias.detach().numpy().astype(np.float64)
    model = _Mlp(weights)
    pred = model.value(x[hold])
    metrics = {
        "holdout_reached": accuracy(m[hold][reached[hold]], pred[reached[hold]]),
        "holdout_all": accuracy(m[hold], pred),
        "train_seconds": round(time.monotonic() - t0, 1),
        "train_count": int(train.shape[0]),
        "holdout_count": int(hold.shape[0]),
    }
    return weights, metrics


# --------------------------------------------------------------------------- run-time field (numpy only)


class _Mlp:
    """3-H-H-1 tanh MLP on normalised inputs; value and analytic input gradient."""

    def __init__(self, weights: dict[str, np.ndarray]) -> None:
        self.W1 = np.ascontiguousarray(weights["W1"], dtype=np.float64)
        self.b1 = np.ascontiguousarray(weights["b1"], dtype=np.float64)
        self.W2 = np.ascontiguousarray(weights["W2"], dtype=np.float64)
        self.b2 = np.ascontiguousarray(weights["b2"], dtype=np.float64)
        self.w3 = np.ascontiguousarray(weights["W3"], dtype=np.float64).reshape(-1)
        self.b3 = float(np.asarray(weights["b3"]).reshape(-1)[0])
        self.centre = np.asarray(weights["x_centre"], dtype=np.float64)
        self.inv_scale = 1.0 / np.asarray(weights["x_scale"], dtype=np.float64)
        h = self.W1.shape[0]
        if self.W1.shape != (h, 3) or self.W2.shape != (h, h) or self.w3.shape != (h,) or self.b1.shape != (h,):
            raise ConfigError(f"manipulability field weights have inconsistent shapes (hidden {h})")
        # Gradient w.r.t. x: fold the input scaling into the first layer once.
        self.W1x = self.W1 * self.inv_scale[None, :]
        self.b1x = self.b1 - self.W1x @ self.centre

    def value_and_grad(self, x: np.ndarray) -> tuple[float, np.ndarray]:
        h1 = np.tanh(self.W1x @ x + self.b1x)
        h2 = np.tanh(self.W2 @ h1 + self.b2)
        m = float(self.w3 @ h2) + self.b3
        g2 = self.w3 * (1.0 - h2 * h2)
        g1 = (g2 @ self.W2) * (1.0 - h1 * h1)
        grad: np.ndarray = g1 @ self.W1x
        return m, grad

    def value(self, x: np.ndarray) -> np.ndarray:
        h1 = np.tanh(np.atleast_2d(x) @ self.W1x.T + self.b1x)
        h2 = np.tanh(h1 @ self.W2.T + self.b2)
        out: np.ndarray = h2 @ self.w3 + self.b3
        return out

    def value_and_grad_batch(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        h1 = np.tanh(np.atleast_2d(x) @ self.W1x.T + self.b1x)
        h2 = np.tanh(h1 @ self.W2.T + self.b2)
        m: np.ndarray = h2 @ self.w3 + self.b3
        g2 = self.w3[None, :] * (1.0 - h2 * h2)
        g1 = (g2 @ self.W2) * (1.0 - h1 * h1)
        grad: np.ndarray = g1 @ self.W1x
        return m, grad


class ManipulabilityField:
    """m-hat(x) for one arm, in its base frame: numpy inference and analytic gradient."""

    def __init__(self, weights: dict[str, np.ndarray], metadata: dict[str, Any], path: Path | None = None) -> None:
        self._mlp = _Mlp(weights)
        self.metadata = metadata
        self.path = path
        self._reach: np.ndarray | None = None
        if "reach_bits" in weights:
            shape = tuple(int(v) for v in weights["reach_shape"])
            size = shape[0] * shape[1] * shape[2]
            self._reach = np.unpackbits(weights["reach_bits"], count=size).astype(bool)
            self._reach_shape = shape
            self._reach_origin = np.asarray(weights["reach_origin_m"], dtype=np.float64)
            self._reach_voxel = float(np.asarray(weights["reach_voxel_m"]).reshape(-1)[0])

    @classmethod
    def load(cls, path: str | Path | None = None) -> ManipulabilityField:
        """Load an artifact (None: the one shipped in ``shared/feedback/data``)."""
        npz = Path(path) if path is not None else DEFAULT_ARTIFACT
        if npz.suffix == ".json":
            npz = npz.with_suffix(".npz")
        meta_file = metadata_path(npz)
        if not npz.is_file() or not meta_file.is_file():
            raise ConfigError(
                f"manipulability field artifact {npz} (and its {meta_file.name}) not found; "
                "make one with `tripilot field train`"
            )
        try:
            metadata = json.loads(meta_file.read_text())
        except json.JSONDecodeError as exc:
            raise ConfigError(f"{meta_file}: not valid JSON: {exc}") from None
        version = metadata.get("format_version")
        if version != FORMAT_VERSION:
            raise ConfigError(
                f"{meta_file}: manipulability field format_version {version!r} is not known to this build "
                f"(it reads version {FORMAT_VERSION}); regenerate it with `tripilot field train`"
            )
        with np.load(npz, allow_pickle=False) as data:
            weights = {k: np.array(data[k]) for k in data.files}
        missing = {"W1", "b1", "W2", "b2", "W3", "b3", "x_centre", "x_scale"} - set(weights)
        if missing:
            raise ConfigError(f"{npz}: missing arrays {', '.join(sorted(missing))}")
        return cls(weights, metadata, npz)

    @property
    def m_min_default(self) -> float:
        return 0.175

    def normalise_w(self, w: float) -> float:
        """A configuration's own w on the field's scale: (w / w_max)^exponent."""
        norm = self.metadata.get("normalisation", {})
        ratio = min(1.0, max(0.0, w / float(norm.get("w_max", 1.0))))
        return float(ratio ** float(norm.get("exponent", 1.0)))

    def matches(self, spec: PiperSpec = PIPER) -> bool:
        """Whether the artifact was computed from this arm description."""
        return bool(self.metadata.get("kinematics_fingerprint") == kinematics_fingerprint(spec))

    def value_and_grad(self, x_m: np.ndarray) -> tuple[float, np.ndarray]:
        """m-hat and its gradient (1/m) at one TCP position (3,) in the arm base frame."""
        return self._mlp.value_and_grad(np.asarray(x_m, dtype=np.float64))

    def value(self, x_m: np.ndarray) -> np.ndarray:
        """m-hat at many positions (N, 3)."""
        return self._mlp.value(np.asarray(x_m, dtype=np.float64))

    def value_and_grad_batch(self, x_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """m-hat (N,) and gradients (N, 3) at many positions (for overlays and plots)."""
        return self._mlp.value_and_grad_batch(np.asarray(x_m, dtype=np.float64))

    def reachable(self, x_m: np.ndarray) -> np.ndarray:
        """Whether the sampled workspace reached each position's voxel (N,); all True without a mask."""
        x = np.atleast_2d(np.asarray(x_m, dtype=np.float64))
        if self._reach is None:
            return np.ones(x.shape[0], dtype=bool)
        ijk = np.floor((x - self._reach_origin) / self._reach_voxel).astype(np.int64)
        inside = np.all((ijk >= 0) & (ijk < np.asarray(self._reach_shape)), axis=1)
        out = np.zeros(x.shape[0], dtype=bool)
        if inside.any():
            out[inside] = self._reach[np.ravel_multi_index(tuple(ijk[inside].T), self._reach_shape)]
        return out

    @property
    def has_reach_mask(self) -> bool:
        """Whether the artifact carries the reached-voxel mask (artifacts made by ``tripilot field train`` do)."""
        return self._reach is not None

    def reach_bounds_m(self) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper corners (3,) of the box around every reached voxel, in the arm base frame.

        Raises ValueError without a mask (nothing bounds the reach then).
        """
        if self._reach is None:
            raise ValueError(
                "this manipulability field artifact has no reach mask; regenerate it with `tripilot field train`"
            )
        ijk = np.argwhere(self._reach.reshape(self._reach_shape))
        lo: np.ndarray = self._reach_origin + ijk.min(axis=0) * self._reach_voxel
        hi: np.ndarray = self._reach_origin + (ijk.max(axis=0) + 1) * self._reach_voxel
        return lo, hi

    def value_masked(self, x_m: np.ndarray) -> np.ndarray:
        """m-hat at many positions, 0 where the arm cannot reach (the per-pixel reachability overlay)."""
        x = np.atleast_2d(np.asarray(x_m, dtype=np.float64))
        out: np.ndarray = np.where(self.reachable(x), np.clip(self._mlp.value(x), 0.0, 1.0), 0.0)
        return out


def save_artifact(path: str | Path, weights: dict[str, np.ndarray], metadata: dict[str, Any]) -> Path:
    """Write weights (npz) and metadata (JSON) side by side; returns the npz path."""
    npz = Path(path)
    if npz.suffix != ".npz":
        npz = npz.with_suffix(".npz")
    npz.parent.mkdir(parents=True, exist_ok=True)
    arrays: dict[str, Any] = {k: np.asarray(v) for k, v in weights.items()}
    np.savez(npz, **arrays)
    meta = dict(metadata)
    meta["format_version"] = FORMAT_VERSION
    metadata_path(npz).write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
    return npz


def build_metadata(
    field: VoxelField,
    sampling: FieldSamplingConfig,
    train: FieldTrainConfig,
    metrics: dict[str, Any],
    spec: PiperSpec = PIPER,
    extra: Iterable[tuple[str, Any]] = (),
) -> dict[str, Any]:
    """The artifact's metadata: provenance, normalisation and accuracy."""
    meta: dict[str, Any] = {
        "format_version": FORMAT_VERSION,
        "description": (
            "m(x) = (best translational manipulability with the TCP at x / its workspace max) ** exponent; "
            "PiPER arm base frame"
        ),
        "kinematics_fingerprint": kinematics_fingerprint(spec),
        "manipulability_kind": "translational",
        "normalisation": {
            "w_max": field.w_max,
            "exponent": field.m_exponent,
            "meaning": "m = (w_best(voxel) / w_max) ** exponent, in [0, 1]",
        },
        "samples": field.samples,
        "configurations": sampling.configurations,
        "q1_copies": sampling.q1_copies,
        "seed": sampling.seed,
        "voxel_m": field.voxel_m,
        "grid_origin_m": [float(v) for v in field.origin_m],
        "grid_shape": list(field.shape),
        "reached_voxels": int((field.counts > 0).sum()),
        "network": {"layers": [3, train.hidden, train.hidden, 1], "activation": "tanh", "epochs": train.epochs},
        "accuracy": metrics,
        "created_unix_s": int(time.time()),
    }
    meta.update(dict(extra))
    return meta
