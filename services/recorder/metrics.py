"""The paper's teleoperation and data-quality metrics (tab:teleop_results, tab:data_quality), from episodes.

    tripilot metrics DATASET                       # table on stdout; DATASET/metrics/{metrics.json,*.png}
    tripilot metrics DATASET --out results --m-min 0.175 --low-clearance-m 0.3

Every metric is defined in docs/metrics.md; the per-episode values are computed on the tuples
marked valid, and each condition (the episode's ``condition``) gets a mean and a 95 % t-interval.
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .episode import list_episodes, read_attrs

#: Two-sided 95 % Student-t quantiles by degrees of freedom (1..30); beyond that, the normal 1.96.
_T95 = (
    12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145, 2.131,
    2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042,
)  # fmt: skip


@dataclass(frozen=True)
class MetricsConfig:
    m_min: float = 0.175  # guidance threshold on m-hat (shared/feedback/guidance.py)
    low_clearance_m: float = 0.30
    collision_clearance_m: float = 0.02  # hardware: clearance at or below this counts as a collision
    moving_mps: float = 0.02
    reversal_min: float = 0.05  # m/s or rad/s on both sides of a sign change
    reversal_window_s: float = 0.5
    contact_torque_nm: float = 1.0  # hardware: a reflected residual above this is contact


def _col(h: Any, key: str, n: int, width: int | None = None) -> np.ndarray | None:
    if key not in h:
        return None
    a = h[key][:]
    return a if a.shape[0] == n else None


def episode_metrics(path: Path, cfg: MetricsConfig) -> dict[str, Any]:
    import h5py

    a = read_attrs(path)
    summary: dict[str, Any] = a["summary"] if isinstance(a.get("summary"), dict) else {}
    with h5py.File(path, "r") as h:
        t = h["timestamp_s"][:]
        n = t.size
        valid = h["valid"][:] if "valid" in h else np.ones(n, dtype=bool)
        dt = 1.0 / float(a.get("rate_hz", 50.0))
        base = h["base_action"][:].astype(np.float64)
        moving = valid & (np.hypot(base[:, 0], base[:, 1]) > cfg.moving_mps)
        along = _col(h, "clearance/along_command_m", n)
        min_clear = _col(h, "clearance/min_m", n)
        sim = bool(a.get("sim", False))
        # Collisions: simulator contact events in simulation, clearance at the footprint on hardware.
        if sim and "sim/collision_events" in h:
            ev = h["sim/collision_events"][:].astype(np.float64)
            ok = valid & (ev >= 0)
            collisions = int(ev[ok].max() - ev[ok].min()) if ok.any() else 0
        elif min_clear is not None:
            hit = valid & (np.nan_to_num(min_clear, nan=np.inf) <= cfg.collision_clearance_m)
            collisions = int(np.count_nonzero(hit[1:] & ~hit[:-1]) + (1 if hit.size and hit[0] else 0))
        else:
            collisions = 0
        low_clear = float("nan")
        if along is not None and moving.any():
            low_clear = float(np.mean(np.nan_to_num(along[moving], nan=np.inf) < cfg.low_clearance_m))
        reversals = _reversals(base, valid, dt, cfg)
        m_hat = _col(h, "cues/guidance/m_hat", n)
        gv = h["cues/guidance/valid"][:] if "cues/guidance/valid" in h else np.zeros(n, dtype=bool)
        low_manip = float("nan")
        if m_hat is not None and (valid & gv).any():
            low_manip = float(np.mean(np.nanmin(m_hat[valid & gv], axis=1) < cfg.m_min))
        # Contact: simulator contacts; on hardware, a reflected residual torque above the threshold.
        contact = np.zeros(n, dtype=bool)
        if sim and "sim/contacts" in h:
            contact = valid & (h["sim/contacts"][:] > 0)
        elif "cues/arm/tau_residual_nm" in h:
            res = np.nan_to_num(h["cues/arm/tau_residual_nm"][:], nan=0.0)
            contact = valid & (np.abs(res).max(axis=1) > cfg.contact_torque_nm)
        joints = [*range(6), *range(7, 13)]
        tau = h["observations/effort"][:][:, joints].astype(np.float64)
        dq = h["observations/qvel"][:][:, joints].astype(np.float64)
        if contact.sum() >= 2:
            torque_std = float(np.mean(np.std(tau[contact], axis=0)))
            energy = float(np.sum(np.abs(tau[contact] * dq[contact])) * dt)
        else:
            torque_std, energy = float("nan"), 0.0
        modes = h["state/mode"][:] if "state/mode" in h else np.zeros(n, dtype=np.int8)
        estop = bool(np.any(modes == 4))
    tlx = a.get("nasa_tlx") if isinstance(a.get("nasa_tlx"), dict) else None
    return {
        "episode": int(a.get("episode_index", -1)),
        "file": path.name,
        "condition": str(a.get("condition", "")),
        "status": a.get("status"),
        "success": a.get("success"),
        "time_s": float(summary.get("duration_s", t[-1] - t[0] if n else 0.0)),
        "start_wall_ns": int(a.get("start_wall_ns", 0)),
        "collisions": collisions,
        "low_clearance_fraction": low_clear,
        "base_reversals": reversals,
        "low_manipulability_fraction": low_manip,
        "contact_fraction": float(np.mean(contact[valid])) if valid.any() else 0.0,
        "torque_std_contact_nm": torque_std,
        "energy_contact_j": energy,
        "estop": estop,
        "unsafe": bool(collisions > 0 or estop),
        "below_rate": bool(summary.get("below_rate", False)),
        "nasa_tlx": tlx,
    }


def _reversals(base: np.ndarray, valid: np.ndarray, dt: float, cfg: MetricsConfig) -> int:
    """Sign changes of a commanded base component, |value| above ``reversal_min`` on both sides, within the window."""
    count = 0
    window = max(1, round(cfg.reversal_window_s / dt))
    for c in range(3):
        last_sign, last_k = 0, -(10**9)
        for k in np.nonzero(valid & (np.abs(np.nan_to_num(base[:, c])) > cfg.reversal_min))[0]:
            s = 1 if base[k, c] > 0 else -1
            if last_sign and s != last_sign and k - last_k <= window:
                count += 1
            last_sign, last_k = s, int(k)
    return count


def mean_ci(values: list[float]) -> dict[str, float]:
    v = np.asarray([x for x in values if x is not None and not (isinstance(x, float) and math.isnan(x))], float)
    if v.size == 0:
        return {"mean": float("nan"), "ci95": float("nan"), "n": 0}
    if v.size == 1:
        return {"mean": float(v[0]), "ci95": float("nan"), "n": 1}
    t = _T95[v.size - 2] if v.size - 1 <= len(_T95) else 1.96
    return {"mean": float(v.mean()), "ci95": float(t * v.std(ddof=1) / math.sqrt(v.size)), "n": int(v.size)}


PER_EPISODE = (
    "time_s",
    "collisions",
    "low_clearance_fraction",
    "base_reversals",
    "low_manipulability_fraction",
    "torque_std_contact_nm",
    "energy_contact_j",
)


def condition_metrics(rows: list[dict[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for cond in sorted({r["condition"] for r in rows}):
        rs = [r for r in rows if r["condition"] == cond]
        known = [bool(r["success"]) for r in rs if r["success"] is not None]
        c: dict[str, Any] = {"episodes": len(rs)}
        c["success_rate"] = float(np.mean(known)) if known else float("nan")
        for k in PER_EPISODE:
            c[k] = mean_ci([r[k] for r in rs])
        starts = [r["start_wall_ns"] * 1e-9 for r in rs if r["start_wall_ns"]]
        if len(starts) >= 1:
            span = max(r["start_wall_ns"] * 1e-9 + r["time_s"] for r in rs if r["start_wall_ns"]) - min(starts)
            c["collection_rate_per_hour"] = len(starts) / span * 3600.0 if span > 0 else float("nan")
        c["unsafe_demo_pct"] = 100.0 * float(np.mean([r["unsafe"] for r in rs]))
        tlx = [r["nasa_tlx"] for r in rs if r["nasa_tlx"]]
        c["nasa_tlx"] = mean_ci([x["raw_tlx"] for x in tlx])
        if tlx:
            from tripilot.shared.messages import TLX_SUBSCALES

            c["nasa_tlx"]["subscales"] = {k: float(np.mean([x[k] for x in tlx])) for k in TLX_SUBSCALES}
        out[cond] = c
    return out


def _fmt(c: dict[str, float], scale: float = 1.0, digits: int = 2) -> str:
    if c["n"] == 0 or math.isnan(c["mean"]):
        return "-"
    ci = "" if math.isnan(c["ci95"]) else f"±{c['ci95'] * scale:.{digits}f}"
    return f"{c['mean'] * scale:.{digits}f}{ci}"


def table(conds: dict[str, Any]) -> str:
    head = (
        f"{'condition':<16}{'n':>3} {'success':>8} {'time s':>12} {'collisions':>11} {'low-clear %':>12} "
        f"{'reversals':>10} {'low-m %':>11} {'tau std':>10} {'energy J':>10} {'traj/h':>7} {'unsafe %':>8} "
        f"{'NASA-TLX':>11}"
    )
    lines = [head, "-" * len(head)]
    for name, c in conds.items():
        sr = "-" if math.isnan(c["success_rate"]) else f"{100 * c['success_rate']:.0f}%"
        rate = c.get("collection_rate_per_hour", float("nan"))
        lines.append(
            f"{name:<16}{c['episodes']:>3} {sr:>8} {_fmt(c['time_s'], digits=1):>12} {_fmt(c['collisions']):>11} "
            f"{_fmt(c['low_clearance_fraction'], 100, 1):>12} {_fmt(c['base_reversals'], digits=1):>10} "
            f"{_fmt(c['low_manipulability_fraction'], 100, 1):>11} {_fmt(c['torque_std_contact_nm']):>10} "
            f"{_fmt(c['energy_contact_j']):>10} {'-' if math.isnan(rate) else f'{rate:.0f}':>7} "
            f"{c['unsafe_demo_pct']:>8.0f} {_fmt(c['nasa_tlx'], digits=1):>11}"
        )
    return "\n".join(lines)


# --------------------------------------------------------------------------- plots


def plot_timeline(path: Path, out: Path, cfg: MetricsConfig) -> None:
    import h5py
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    a = read_attrs(path)
    with h5py.File(path, "r") as h:
        t = h["timestamp_s"][:]

        def get(k: str) -> np.ndarray | None:
            return h[k][:] if k in h else None

        along, mn = get("clearance/along_command_m"), get("clearance/min_m")
        res, w = get("cues/pedal/resistance_nm"), get("cues/pedal/weight_filtered")
        tff, eff = get("cues/arm/tau_ff_nm"), get("observations/effort")
        m_hat = get("cues/guidance/m_hat")
    fig, ax = plt.subplots(4, 1, figsize=(9, 8), sharex=True)
    if mn is not None:
        ax[0].plot(t, mn, label="min clearance")
    if along is not None:
        ax[0].plot(t, along, label="along command")
    ax[0].axhline(cfg.low_clearance_m, color="r", ls="--", lw=0.8, label="low-clearance threshold")
    ax[0].set_ylabel("clearance (m)")
    if res is not None:
        ax[1].plot(t, np.linalg.norm(np.nan_to_num(res), axis=1), label="|pedal resistance| (N·m)")
    if w is not None:
        ax[1].plot(t, w, label="obstacle weight")
    ax[1].set_ylabel("pedal cue")
    if tff is not None:
        ax[2].plot(t, np.linalg.norm(np.nan_to_num(tff), axis=1), label="|reflected τ_ff| (N·m)")
    if eff is not None:
        ax[2].plot(t, np.linalg.norm(np.nan_to_num(eff[:, [*range(6), *range(7, 13)]]), axis=1), label="|follower τ|")
    ax[2].set_ylabel("torque (N·m)")
    if m_hat is not None:
        ax[3].plot(t, m_hat[:, 0], label="m̂ left")
        ax[3].plot(t, m_hat[:, 1], label="m̂ right")
    ax[3].axhline(cfg.m_min, color="r", ls="--", lw=0.8, label="m_min")
    ax[3].set_ylabel("manipulability")
    ax[3].set_xlabel("time in episode (s)")
    for x in ax:
        x.legend(loc="upper right", fontsize=7)
        x.grid(alpha=0.3)
    fig.suptitle(f"{path.name}: condition {a.get('condition')}, success {a.get('success')}")
    fig.tight_layout()
    fig.savefig(out, dpi=90)
    plt.close(fig)


BARS = (
    ("collisions", "collisions / episode", 1.0),
    ("low_clearance_fraction", "low-clearance commands (%)", 100.0),
    ("low_manipulability_fraction", "low manipulability (%)", 100.0),
    ("base_reversals", "abrupt base reversals", 1.0),
    ("time_s", "time (s)", 1.0),
    ("nasa_tlx", "NASA-TLX (raw)", 1.0),
)


def plot_conditions(conds: dict[str, Any], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(conds)
    fig, axes = plt.subplots(2, 3, figsize=(11, 6))
    for ax, (key, label, scale) in zip(axes.ravel(), BARS, strict=True):
        means = np.nan_to_num([conds[c][key]["mean"] * scale for c in names])
        cis = np.asarray([0.0 if math.isnan(conds[c][key]["ci95"]) else conds[c][key]["ci95"] * scale for c in names])
        # Every metric here is >= 0 (and a percentage <= 100): a t-interval of two episodes would otherwise draw
        # "-200 %", so the bars stop at the metric's range.
        top = 100.0 if scale == 100.0 else np.inf
        yerr = np.vstack([np.minimum(cis, means), np.minimum(cis, top - means)])
        labels = [f"{c}\n(n={conds[c][key]['n']})" for c in names]
        ax.bar(labels, means, yerr=yerr, capsize=4, color="tab:blue", alpha=0.8)
        if all(conds[c][key]["n"] == 0 for c in names):
            ax.text(0.5, 0.5, "no data", transform=ax.transAxes, ha="center", va="center", color="gray")
        ax.set_ylim(bottom=0.0, top=100.0 if scale == 100.0 else None)
        ax.set_title(label, fontsize=10)
        ax.tick_params(axis="x", rotation=30, labelsize=8)
        ax.grid(axis="y", alpha=0.3)
    fig.suptitle("Conditions (mean, 95 % CI within the metric's range)")
    fig.tight_layout()
    fig.savefig(out, dpi=90)
    plt.close(fig)


# --------------------------------------------------------------------------- CLI


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("dataset", type=Path, help="dataset folder of episode_NNNNNN.hdf5 files")
    p.add_argument("--out", type=Path, help="where metrics.json and the plots go (default: DATASET/metrics)")
    p.add_argument("--no-plots", action="store_true", help="table and JSON only")
    d = MetricsConfig()
    p.add_argument("--m-min", type=float, default=d.m_min, help=f"low-manipulability threshold (default {d.m_min})")
    p.add_argument("--low-clearance-m", type=float, default=d.low_clearance_m, help=f"default {d.low_clearance_m} m")
    p.add_argument(
        "--collision-clearance-m",
        type=float,
        default=d.collision_clearance_m,
        help=f"hardware collisions: clearance at or below this (default {d.collision_clearance_m} m)",
    )


def run(args: argparse.Namespace) -> int:
    from tripilot.shared.errors import ConfigError

    if not args.dataset.is_dir():
        raise ConfigError(f"{args.dataset} is not a folder")
    cfg = MetricsConfig(
        m_min=args.m_min, low_clearance_m=args.low_clearance_m, collision_clearance_m=args.collision_clearance_m
    )
    paths = [p for _, p in list_episodes(args.dataset) if p.suffix == ".hdf5"]
    if not paths:
        raise ConfigError(f"{args.dataset}: no episodes (episode_NNNNNN.hdf5) to measure")
    rows = [episode_metrics(p, cfg) for p in paths]
    conds = condition_metrics(rows)
    out = args.out or args.dataset / "metrics"
    out.mkdir(parents=True, exist_ok=True)
    (out / "metrics.json").write_text(
        json.dumps({"config": asdict(cfg), "episodes": rows, "conditions": conds}, indent=2, default=str)
    )
    print(table(conds))
    if not args.no_plots:
        for p in paths:
            plot_timeline(p, out / f"timeline_{p.stem}.png", cfg)
        plot_conditions(conds, out / "conditions.png")
    print(f"\n{len(rows)} episodes; metrics.json and plots in {out}")
    return 0
