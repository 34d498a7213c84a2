"""The manipulability field: batched kinematics, the shipped artifact, its accuracy, gradient and loading."""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tripilot.services import field_cli
from tripilot.shared.description import PIPER
from tripilot.shared.dynamics import ArmModel
from tripilot.shared.errors import ConfigError
from tripilot.shared.feedback.field import (
    DEFAULT_ARTIFACT,
    FORMAT_VERSION,
    BatchKinematics,
    FieldSamplingConfig,
    ManipulabilityField,
    gate_agreement,
    kinematics_fingerprint,
    metadata_path,
    sample_field,
)


@pytest.fixture(scope="module")
def field() -> ManipulabilityField:
    return ManipulabilityField.load()


@pytest.fixture(scope="module")
def configs() -> np.ndarray:
    return np.random.default_rng(11).uniform(PIPER.q_min_rad, PIPER.q_max_rad, size=(200, 6))


def test_batch_kinematics_matches_the_pinocchio_model(configs: np.ndarray) -> None:
    arm = ArmModel()
    tcp, w = BatchKinematics().tcp_and_manipulability(configs)
    for q, p, wi in zip(configs, tcp, w, strict=True):
        assert p == pytest.approx(arm.fk(q)[0], abs=1e-9)
        assert wi == pytest.approx(arm.manipulability(q, "translational"), abs=1e-9)


def test_w_does_not_depend_on_joint_1(configs: np.ndarray) -> None:
    """The premise of reusing each configuration for many q1 draws."""
    kin = BatchKinematics()
    _, w = kin.tcp_and_manipulability(configs)
    turned = configs.copy()
    turned[:, 0] = np.random.default_rng(2).uniform(PIPER.q_min_rad[0], PIPER.q_max_rad[0], size=len(configs))
    _, w2 = kin.tcp_and_manipulability(turned)
    assert w2 == pytest.approx(w, abs=1e-12)


def test_shipped_artifact_metadata(field: ManipulabilityField) -> None:
    meta = field.metadata
    assert meta["format_version"] == FORMAT_VERSION
    # Computed from the current arm description; if this fails, run `tripilot field train`.
    assert field.matches() and meta["kinematics_fingerprint"] == kinematics_fingerprint()
    assert meta["manipulability_kind"] == "translational"
    assert meta["samples"] >= 10_000_000 and meta["voxel_m"] <= 0.03
    assert meta["normalisation"]["w_max"] == pytest.approx(0.095, abs=0.002)
    assert meta["normalisation"]["exponent"] == FieldSamplingConfig().m_exponent == 2.0
    w_half = 0.5 * meta["normalisation"]["w_max"]
    assert field.normalise_w(w_half) == pytest.approx(0.25) and field.normalise_w(1.0) == 1.0
    acc = meta["accuracy"]["holdout_reached"]
    assert acc["count"] > 5000
    assert acc["r2"] > 0.97 and acc["mae"] < 0.03 and acc["rmse"] < 0.05


def test_m_hat_agrees_with_an_independent_sample(field: ManipulabilityField) -> None:
    ref = sample_field(FieldSamplingConfig(configurations=200_000, q1_copies=32, seed=1234))
    well = np.flatnonzero(ref.counts >= 40)  # voxels whose maximum is reasonably estimated
    assert well.size > 30_000
    m_ref = ref.m_of_voxels()[well]  # (w / w_max)^2, the field's scale
    m_hat = field.value(ref.x_best[well])
    err = m_hat - m_ref
    assert float(np.mean(np.abs(err))) < 0.04
    assert float(np.mean(err)) > -0.03  # the sparse reference can only underestimate the best w
    assert np.corrcoef(m_hat, m_ref)[0, 1] > 0.97


def test_gradient_is_the_derivative(field: ManipulabilityField) -> None:
    rng = np.random.default_rng(4)
    tcp, _ = BatchKinematics().tcp_and_manipulability(rng.uniform(PIPER.q_min_rad, PIPER.q_max_rad, size=(50, 6)))
    h = 1e-6
    for x in tcp:
        m, g = field.value_and_grad(x)
        assert m == pytest.approx(float(field.value(x[None])[0]), abs=1e-12)
        num = np.array(
            [(field.value((x + h * e)[None])[0] - field.value((x - h * e)[None])[0]) / (2 * h) for e in np.eye(3)]
        )
        assert g == pytest.approx(num, rel=1e-5, abs=1e-6)
    mb, gb = field.value_and_grad_batch(tcp)
    assert gb[7] == pytest.approx(field.value_and_grad(tcp[7])[1])
    assert mb[7] == pytest.approx(field.value_and_grad(tcp[7])[0])


def test_shape_of_the_field(field: ManipulabilityField) -> None:
    """High at mid reach, low at full stretch and on the base axis, zero out of reach when masked."""
    pts = np.array([[0.6, 0.0, 0.15], [0.05, 0.0, 0.0], [1.5, 0.0, 0.2], [0.3, 0.45, 0.2]])
    m = field.value(pts)
    assert m[0] > 0.9 and m[3] > 0.8
    assert m[1] < 0.175
    assert field.reachable(pts).tolist() == [True, True, False, True]
    assert field.value_masked(pts)[2] == 0.0
    # Along a horizontal reach m falls below m_min only right at the edge (the last centimetre).
    ray = np.stack([np.linspace(0.55, 0.85, 301), np.zeros(301), np.full(301, 0.123)], axis=1)
    edge = ray[field.reachable(ray)][-1, 0]
    low = ray[(field.value(ray) < 0.175) & (ray[:, 0] > 0.55)][0, 0]
    assert edge - 0.03 < low < edge + 0.02


def test_tcp_positions_are_reachable(configs: np.ndarray, field: ManipulabilityField) -> None:
    tcp, _ = BatchKinematics().tcp_and_manipulability(configs)
    assert field.reachable(tcp).mean() > 0.99


def test_unknown_format_version_and_missing_files_are_clear_errors(tmp_path: Path) -> None:
    npz = tmp_path / "f.npz"
    shutil.copy(DEFAULT_ARTIFACT, npz)
    meta = json.loads(metadata_path(DEFAULT_ARTIFACT).read_text())
    meta["format_version"] = 99
    metadata_path(npz).write_text(json.dumps(meta))
    with pytest.raises(ConfigError, match="format_version 99"):
        ManipulabilityField.load(npz)
    with pytest.raises(ConfigError, match="not found"):
        ManipulabilityField.load(tmp_path / "missing.npz")


def test_runtime_never_imports_torch() -> None:
    code = (
        "import sys, numpy as np\n"
        "from tripilot.shared.feedback.field import ManipulabilityField\n"
        "from tripilot.shared.feedback import guidance\n"
        "f = ManipulabilityField.load(); f.value_and_grad(np.array([0.5, 0.0, 0.2]))\n"
        "print('torch' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.strip() == "False"


def test_train_and_report_commands(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    parser = argparse.ArgumentParser()
    field_cli.add_arguments(parser)
    out = tmp_path / "small.npz"
    args = parser.parse_args(["train", "--samples", "320000", "--epochs", "3", "--out", str(out), "--quiet"])
    assert field_cli.run(args) == 0
    small = ManipulabilityField.load(out)
    assert small.metadata["samples"] == 320_000 and small.metadata["configurations"] == 10_000
    assert small.matches()
    assert field_cli.run(parser.parse_args(["report", "--path", str(out)])) == 0
    text = capsys.readouterr().out
    assert "MAE" in text and "R2" in text and "matches the current description" in text
    assert field_cli.run(parser.parse_args(["report", "--path", str(tmp_path / "nope.npz")])) == 2


def test_gate_agreement_by_hand() -> None:
    x = np.array([[0.7, 0.0, 0.0], [0.7, 0.0, 0.0], [0.7, 0.0, 0.0], [0.3, 0.0, 0.0]])  # 3 stretched, 1 not
    m_true = np.array([0.1, 0.3, 0.1, 0.1])
    m_pred = np.array([0.1, 0.1, 0.3, 0.3])
    g = gate_agreement(x, m_true, m_pred, r_stretch_m=0.6, m_min=0.175)
    assert (g["count"], g["stretched"], g["active_m"], g["active_m_hat"]) == (4, 3, 2, 2)
    assert (g["missed"], g["false_active"]) == (1, 1)
    assert g["agreement"] == pytest.approx(0.5) and g["agreement_stretched"] == pytest.approx(1 / 3)


def test_report_prints_the_gate_agreement_and_rebuilds_it_when_missing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    parser = argparse.ArgumentParser()
    field_cli.add_arguments(parser)
    out = tmp_path / "small.npz"
    train = ["train", "--samples", "320000", "--epochs", "3", "--out", str(out), "--quiet"]
    assert field_cli.run(parser.parse_args(train)) == 0
    meta = json.loads(metadata_path(out).read_text())
    stored = meta["accuracy"]["holdout_gate"]
    assert stored["r_stretch_m"] == 0.6 and stored["m_min"] == 0.175
    assert stored["reached"]["count"] == meta["accuracy"]["holdout_reached"]["count"]
    capsys.readouterr()
    assert field_cli.run(parser.parse_args(["report", "--path", str(out)])) == 0
    text = capsys.readouterr().out
    assert "guidance gate (active iff |x| > 0.6 m and m < 0.175)" in text and "rebuilding" not in text
    printed = [line for line in text.splitlines() if "agree" in line]
    # An artifact without the stored figure (like the shipped one): the split is rebuilt from the seed, exactly.
    del meta["accuracy"]["holdout_gate"]
    metadata_path(out).write_text(json.dumps(meta))
    assert field_cli.run(parser.parse_args(["report", "--path", str(out)])) == 0
    text = capsys.readouterr().out
    assert "rebuilding the held-out split" in text and "WARNING" not in text
    assert [line for line in text.splitlines() if "agree" in line] == printed
    assert field_cli.run(parser.parse_args(["report", "--path", str(out), "--no-gate"])) == 0
    assert "guidance gate" not in capsys.readouterr().out
    # Other gate parameters are scored on the rebuilt split too.
    assert field_cli.run(parser.parse_args(["report", "--path", str(out), "--m-min", "0.3"])) == 0
    assert "m < 0.3)" in capsys.readouterr().out
