"""``tripilot field``: make and inspect the manipulability-field artifact.

    tripilot field train [--samples N] [--out PATH] [--plot PNG]
    tripilot field report [--path PATH] [--plot PNG] [--no-gate] [--r-stretch M] [--m-min M]

``train`` samples m(x) from forward kinematics (see
:mod:`tripilot.shared.feedback.field` for the sampling and normalisation),
fits m-hat with torch, scores it on held-out voxels and writes the artifact
(npz + JSON). Run with the defaults it regenerates the shipped
``shared/feedback/data/manipulability_field.npz`` (about 2-3 minutes on two
cores). ``report`` prints an artifact's metadata and held-out accuracy and can
plot m against m-hat on two slices.

Both also print how often m-hat agrees with m on guidance's gate decision
(active iff the arm is stretched, |x| > r_stretch, and m < m_min) on the
held-out points. ``train`` stores it in the artifact; for an artifact without it
(or other gate parameters), ``report`` rebuilds the training set from the
recorded sampling parameters and seed (the shipped one: 128 M FK samples, about
half a minute), takes the same held-out split, and checks that it reproduced
the stored held-out MAE before it reports.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from tripilot.shared.errors import ConfigError
from tripilot.shared.feedback.field import (
    DEFAULT_ARTIFACT,
    FieldSamplingConfig,
    FieldTrainConfig,
    ManipulabilityField,
    VoxelField,
    accuracy,
    build_metadata,
    gate_agreement,
    holdout_indices,
    kinematics_fingerprint,
    reach_arrays,
    sample_field,
    save_artifact,
    train_mlp,
    training_set,
)
from tripilot.shared.feedback.guidance import GuidanceConfig

log = logging.getLogger(__name__)

_SAMPLING = FieldSamplingConfig()
_TRAIN = FieldTrainConfig()
_GUIDANCE = GuidanceConfig()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register ``train`` and ``report`` under ``tripilot field``."""
    sub = parser.add_subparsers(dest="field_command", metavar="{train,report}", required=True)
    train = sub.add_parser("train", help="sample m(x), fit m-hat, write the artifact")
    train.add_argument(
        "--samples",
        type=int,
        default=_SAMPLING.configurations * _SAMPLING.q1_copies,
        help="forward-kinematics samples in all (configurations x --q1-copies); default %(default)s",
    )
    train.add_argument(
        "--q1-copies",
        type=int,
        default=_SAMPLING.q1_copies,
        help="uniform joint-1 draws per configuration (w does not depend on q1); default %(default)s",
    )
    train.add_argument("--voxel", type=float, default=_SAMPLING.voxel_m, help="voxel edge in m; default %(default)s")
    train.add_argument(
        "--m-exponent",
        type=float,
        default=_SAMPLING.m_exponent,
        help="m = (w / w_max) ** this (2: det(J J^T) scale, see the field module); default %(default)s",
    )
    train.add_argument("--epochs", type=int, default=_TRAIN.epochs, help="training epochs; default %(default)s")
    train.add_argument("--hidden", type=int, default=_TRAIN.hidden, help="hidden width; default %(default)s")
    train.add_argument("--seed", type=int, default=_SAMPLING.seed, help="random seed; default %(default)s")
    train.add_argument("--out", type=Path, default=DEFAULT_ARTIFACT, help="artifact path (.npz); default: shipped")
    train.add_argument("--plot", type=Path, default=None, help="also write a PNG of m vs m-hat on slices")
    train.add_argument("--quiet", action="store_true", help="no progress bars")
    report = sub.add_parser("report", help="print an artifact's metadata and held-out accuracy")
    report.add_argument("--path", type=Path, default=None, help="artifact (.npz); default: the shipped one")
    report.add_argument("--plot", type=Path, default=None, help="write a PNG of m vs m-hat on slices")
    report.add_argument(
        "--samples",
        type=int,
        default=16_000_000,
        help="FK samples for the reference m(x) of the plot; default %(default)s",
    )
    report.add_argument(
        "--no-gate", action="store_true", help="skip the gate agreement when the artifact does not store it"
    )
    for p in (train, report):
        p.add_argument(
            "--r-stretch",
            type=float,
            default=_GUIDANCE.r_stretch_m,
            help="guidance gate: |x| above this (m); default %(default)s",
        )
        p.add_argument(
            "--m-min", type=float, default=_GUIDANCE.m_min, help="guidance gate: m below this; default %(default)s"
        )


def run(args: argparse.Namespace) -> int:
    """Run ``tripilot field <command>``; returns the exit status."""
    commands: dict[str, Callable[[argparse.Namespace], int]] = {"train": _train, "report": _report}
    try:
        return commands[args.field_command](args)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


def _train(args: argparse.Namespace) -> int:
    if args.samples < args.q1_copies or args.q1_copies < 1:
        print("error: --samples must be at least --q1-copies, and --q1-copies at least 1", file=sys.stderr)
        return 2
    sampling = FieldSamplingConfig(
        configurations=args.samples // args.q1_copies,
        q1_copies=args.q1_copies,
        voxel_m=args.voxel,
        m_exponent=args.m_exponent,
        seed=args.seed,
    )
    train_cfg = FieldTrainConfig(epochs=args.epochs, hidden=args.hidden, seed=args.seed)
    progress = not args.quiet
    log.info(
        "sampling m(x): %d configurations x %d q1 draws, %.3f m voxels",
        sampling.configurations,
        sampling.q1_copies,
        sampling.voxel_m,
    )
    field = sample_field(sampling, progress=progress)
    x, m, reached = training_set(field)  # m on the normalised scale
    log.info("field: %d voxels reached, %d training voxels; w_max %.5f", int(reached.sum()), len(m), field.w_max)
    weights, metrics = train_mlp(x, m, reached, train_cfg, progress=progress, log=log.info)
    hold, _ = holdout_indices(len(m), train_cfg.holdout_fraction, train_cfg.seed)
    metrics["holdout_gate"] = _gate(ManipulabilityField(weights, {}), x[hold], m[hold], reached[hold], args)
    extra = (("train_seed", train_cfg.seed), ("holdout_fraction", train_cfg.holdout_fraction))
    meta = build_metadata(field, sampling, train_cfg, metrics, extra=extra)
    out = save_artifact(args.out, {**weights, **reach_arrays(field)}, meta)
    print(f"wrote {out} and {out.with_suffix('.json').name}")
    _print_accuracy(meta)
    _print_gate(metrics["holdout_gate"])
    if args.plot is not None:
        _plot(ManipulabilityField.load(out), field, args.plot)
    return 0


def _gate(
    fld: ManipulabilityField, x: np.ndarray, m: np.ndarray, reached: np.ndarray, args: argparse.Namespace
) -> dict[str, Any]:
    """Gate agreement of m-hat with m on held-out points: reached voxels, and all (with the beyond-reach zeros)."""
    pred = fld.value(x)
    gate = {"r_stretch_m": float(args.r_stretch), "m_min": float(args.m_min)}
    return {
        **gate,
        "reached": gate_agreement(x[reached], m[reached], pred[reached], **gate),
        "all": gate_agreement(x, m, pred, **gate),
    }


def _reproduce_gate(fld: ManipulabilityField, args: argparse.Namespace) -> dict[str, Any] | None:
    """Rebuild the artifact's training set and held-out split from its metadata, then score the gate there."""
    meta = fld.metadata
    acc = meta.get("accuracy", {})
    try:
        sampling = FieldSamplingConfig(
            configurations=int(meta["configurations"]),
            q1_copies=int(meta["q1_copies"]),
            voxel_m=float(meta["voxel_m"]),
            m_exponent=float(meta.get("normalisation", {}).get("exponent", 1.0)),
            seed=int(meta["seed"]),
        )
    except (KeyError, TypeError, ValueError):
        print("  guidance gate: the artifact does not record its sampling parameters; cannot rebuild its split")
        return None
    print(
        f"  guidance gate: rebuilding the held-out split ({sampling.configurations * sampling.q1_copies:,} FK "
        "samples; --no-gate skips this) ..."
    )
    field = sample_field(sampling, progress=False)
    x, m, reached = training_set(field)
    seed = int(meta.get("train_seed", sampling.seed))
    hold, _ = holdout_indices(len(m), float(meta.get("holdout_fraction", _TRAIN.holdout_fraction)), seed)
    stored = acc.get("holdout_reached", {})
    check = accuracy(m[hold][reached[hold]], fld.value(x[hold][reached[hold]]))
    same = len(hold) == acc.get("holdout_count") and abs(check["mae"] - float(stored.get("mae", -1.0))) < 1e-9
    if not same:
        print(
            "  guidance gate: WARNING: the rebuilt held-out set differs from the one the artifact was scored on "
            f"(MAE {check['mae']:.6f} vs stored {stored.get('mae')}); reporting on the rebuilt one"
        )
    out = _gate(fld, x[hold], m[hold], reached[hold], args)
    out["reproduced"] = same
    return out


def _report(args: argparse.Namespace) -> int:
    fld = ManipulabilityField.load(args.path)
    meta = fld.metadata
    print(f"artifact: {fld.path}")
    for key in ("format_version", "description", "manipulability_kind", "samples", "configurations", "q1_copies"):
        print(f"  {key}: {meta.get(key)}")
    print(f"  voxel_m: {meta.get('voxel_m')}  grid {meta.get('grid_shape')}, {meta.get('reached_voxels')} reached")
    norm = meta.get("normalisation", {})
    print(f"  normalisation: m = (w / {norm.get('w_max')}) ** {norm.get('exponent', 1.0)}")
    net = meta.get("network", {})
    print(f"  network: {net.get('layers')} {net.get('activation')}, {net.get('epochs')} epochs")
    same = fld.matches()
    print(
        f"  kinematics fingerprint: {meta.get('kinematics_fingerprint')} "
        f"({'matches' if same else 'DOES NOT MATCH'} the current description {kinematics_fingerprint()})"
    )
    _print_accuracy(meta)
    gate = meta.get("accuracy", {}).get("holdout_gate")
    if not (gate and gate.get("r_stretch_m") == args.r_stretch and gate.get("m_min") == args.m_min):
        gate = None if args.no_gate else _reproduce_gate(fld, args)
    if gate is not None:
        _print_gate(gate)
    if args.plot is not None:
        q1 = int(meta.get("q1_copies", _SAMPLING.q1_copies))
        exponent = float(meta.get("normalisation", {}).get("exponent", 1.0))
        ref = sample_field(
            FieldSamplingConfig(
                configurations=max(1, args.samples // q1),
                q1_copies=q1,
                voxel_m=float(meta["voxel_m"]),
                m_exponent=exponent,
            ),
            progress=True,
        )
        _plot(fld, ref, args.plot)
    return 0 if same else 1


def _print_accuracy(meta: dict[str, Any]) -> None:
    acc = meta.get("accuracy", {})
    print("  held-out accuracy of m-hat against m:")
    for label, key in (("reached voxels", "holdout_reached"), ("all held-out", "holdout_all")):
        a = acc.get(key)
        if a:
            print(
                f"    {label:16s} MAE {a['mae']:.4f}  RMSE {a['rmse']:.4f}  max {a['max_error']:.3f}  "
                f"R2 {a['r2']:.4f}  ({a['count']} voxels)"
            )


def _print_gate(gate: dict[str, Any]) -> None:
    print(
        f"  guidance gate (active iff |x| > {gate['r_stretch_m']:g} m and m < {gate['m_min']:g}), "
        "m-hat against m on held-out points:"
    )
    for label, key in (("reached voxels", "reached"), ("all held-out", "all")):
        g = gate.get(key)
        if g:
            print(
                f"    {label:16s} agree {100 * g['agreement']:.2f} % of {g['count']}; "
                f"of {g['stretched']} stretched {100 * g['agreement_stretched']:.2f} %  "
                f"(active: m {g['active_m']}, m-hat {g['active_m_hat']}; missed {g['missed']}, "
                f"false {g['false_active']})"
            )


def _plot(fld: ManipulabilityField, ref: VoxelField, png: Path) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("error: --plot needs matplotlib (pip install 'tripilot-ff[plots]')", file=sys.stderr)
        return
    v = ref.voxel_m
    xs = ref.origin_m[0] + (np.arange(ref.shape[0]) + 0.5) * v
    zs = ref.origin_m[2] + (np.arange(ref.shape[2]) + 0.5) * v
    fig, axes = plt.subplots(2, 3, figsize=(15, 9))

    def side(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return a, 0.0 * a, b

    def top(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return a, b, 0.0 * a + 0.2

    slices = (("y = 0 (side view)", "x", "z", xs, zs, side), ("z = 0.20 m (top view)", "x", "y", xs, xs, top))
    for row, (title, la, lb, ga, gb, make) in enumerate(slices):
        A, B = np.meshgrid(ga, gb, indexing="ij")
        pts = np.stack(make(A.ravel(), B.ravel()), axis=1)
        m_true = ref.lookup(pts).reshape(A.shape)
        m_pred = fld.value_masked(pts).reshape(A.shape)
        reached = m_true > 0
        err = np.where(reached, m_pred - m_true, np.nan)
        for col, (data, name, cmap, lim) in enumerate(
            (
                (m_true, "m (sampled)", "viridis", (0, 1)),
                (m_pred, "m-hat", "viridis", (0, 1)),
                (err, "m-hat - m", "coolwarm", (-0.2, 0.2)),
            )
        ):
            ax = axes[row, col]
            im = ax.imshow(
                data.T, origin="lower", extent=(ga[0], ga[-1], gb[0], gb[-1]), cmap=cmap, vmin=lim[0], vmax=lim[1]
            )
            if col == 1:
                ax.contour(A, B, m_pred, levels=[0.175], colors="w", linewidths=1.0)
            ax.set_title(f"{name}, {title}")
            ax.set_xlabel(f"{la} (m)")
            ax.set_ylabel(f"{lb} (m)")
            fig.colorbar(im, ax=ax, shrink=0.8)
        acc = accuracy(m_true[reached], m_pred[reached])
        axes[row, 2].set_title(f"m-hat - m, {title}: MAE {acc['mae']:.3f}")
    fig.suptitle(
        "Manipulability field: sampled m(x) (best sample per voxel, drawn at voxel centres) vs m-hat(x); "
        "white: m-hat = m_min (0.175)"
    )
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=90)
    plt.close(fig)
    print(f"wrote {png}")


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry (``python -m tripilot.services.field_cli``) until the CLI registers it."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)-7s %(name)s: %(message)s")
    parser = argparse.ArgumentParser(prog="tripilot field", description=__doc__.split("\n\n")[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
