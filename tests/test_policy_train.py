"""Datasets, training, checkpoints: native episodes read right, loss falls, resume is exact, DDP agrees."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("h5py")

from tests.conftest import REPO, free_port  # noqa: E402
from tests.episode_fixture import episode_arrays, write_dataset, write_lerobot  # noqa: E402
from tripilot.services.policy import checkpoint  # noqa: E402
from tripilot.services.policy.data import ChunkSampler, compute_stats, load_dataset  # noqa: E402
from tripilot.services.policy.model import TINY  # noqa: E402
from tripilot.services.policy.train import TrainConfig, Trainer  # noqa: E402

CAMS = ("head", "left_wrist", "right_wrist")
MODEL = replace(TINY, image_hw=(32, 32), chunk=8)


@pytest.fixture(scope="module")
def demos(tmp_path_factory) -> Path:
    return write_dataset(tmp_path_factory.mktemp("demos"), episodes=4, n=30, missing=3)


def _cfg(demos: Path, out: Path, **kw) -> TrainConfig:
    base = dict(
        data=(str(demos),),
        out=str(out),
        model=MODEL,
        steps=4,
        batch=4,
        lr=1e-3,
        backbone_lr=1e-3,
        val_fraction=0.25,
        val_every=2,
        ckpt_every=2,
        device="cpu",
        threads=1,
    )
    base.update(kw)
    return TrainConfig(**base)


def test_native_episode_layout(demos: Path) -> None:
    eps = load_dataset(demos, CAMS)
    assert len(eps) == 4
    e = eps[0]
    a = episode_arrays(30, seed=0)
    assert np.allclose(e.proprio, np.concatenate([a["qpos"], a["base_velocity"]], axis=1))
    assert np.allclose(e.action, np.concatenate([a["base_action"], a["action"]], axis=1)), "action = [base; arms]"
    assert np.allclose(e.torque, a["effort"])
    assert e.frames["left_wrist"][3] == e.frames["left_wrist"][2] != b"", "a missing frame holds the camera's last one"
    assert e.frames["head"][3] != e.frames["head"][2], "other cameras keep their own frames"
    assert all(f.endswith(b"\xff\xd9") for f in e.frames["head"]), "each JPEG cut at its compress_len, no padding"
    stats = compute_stats(eps)
    s = ChunkSampler([eps], [1.0], stats, 8, CAMS, (32, 32), MODEL.latent_dim)
    images, proprio, torque, actions, is_pad = s.sample(e, 25)
    assert images.shape == (3, 3, 32, 32) and proprio.shape == (17,) and torque.shape == (14,)
    assert actions.shape == (8, 17) and is_pad.tolist() == [False] * 5 + [True] * 3
    assert np.allclose(stats.action.denorm(actions[4:]), e.action[29]), "padding repeats the last action"
    assert np.array_equal(s.sample(e, 3)[0][1], s.sample(e, 2)[0][1]), "the policy sees the newest earlier frame"


def test_missing_frames_hold_the_newest_earlier_one_and_a_dark_camera_stays_dark() -> None:
    from tripilot.services.policy.data import _hold_last

    assert _hold_last([b"", b"a", b"", b"", b"b", b""]) == [b"a", b"a", b"a", b"a", b"b", b"b"]
    assert _hold_last([b"", b""]) == [b"", b""]


def test_state_gaps_hold_the_last_good_row_and_a_gappy_episode_is_skipped(tmp_path: Path, caplog) -> None:
    import h5py

    from tests.episode_fixture import write_dataset

    root = write_dataset(tmp_path / "gaps", episodes=2, n=40)
    with h5py.File(root / "episode_000000.hdf5", "r+") as f:  # 1 tuple in 40 without state: patched
        f["observations/qpos"][10] = np.nan
        want = f["observations/qpos"][9]
    with h5py.File(root / "episode_000001.hdf5", "r+") as f:  # 4 in 40 (10 %): refused
        f["observations/effort"][20:24] = np.nan
    eps = load_dataset(root, CAMS)
    assert [e.name for e in eps] == ["episode_000000"], "the gappy episode is skipped"
    assert np.allclose(eps[0].proprio[10, :14], want) and not np.isnan(eps[0].proprio).any()
    assert "episode_000001.hdf5: 10% of the tuples are gaps" in caplog.text


def test_lerobot_v3_folder_reads_like_native_episodes(tmp_path: Path) -> None:
    pytest.importorskip("av")
    pytest.importorskip("pyarrow")
    eps = load_dataset(write_lerobot(tmp_path / "lr", episodes=2, n=20), CAMS)
    assert [len(e) for e in eps] == [20, 20]
    a = episode_arrays(20, seed=1)
    e = eps[1]
    assert np.allclose(e.proprio, np.concatenate([a["qpos"], a["base_velocity"]], axis=1), atol=1e-6)
    assert np.allclose(e.action, np.concatenate([a["base_action"], a["action"]], axis=1), atol=1e-6)
    assert np.allclose(e.torque, a["effort"], atol=1e-6)
    # Frames come from the right episode and time: the fixture's brightness ramps within each episode.
    from tripilot.services.policy.data import decode_jpeg

    first, last = decode_jpeg(e.frames["head"][0], (48, 64)), decode_jpeg(e.frames["head"][19], (48, 64))
    assert first[0].mean() < 0.15 and last[0].mean() > 0.85
    assert decode_jpeg(e.frames["left_wrist"][19], (48, 64))[1].mean() > 0.85, "each camera its own video"


def test_co_training_samples_by_weight(demos: Path, tmp_path: Path) -> None:
    eps = load_dataset(demos, CAMS)
    other = load_dataset(write_dataset(tmp_path / "co", episodes=2, n=30, seed=100), CAMS)
    stats = compute_stats(eps + other)
    s = ChunkSampler([eps, other], [0.25, 0.75], stats, 8, CAMS, (32, 32), MODEL.latent_dim)
    rng_draws = [np.random.default_rng([0, step]).choice(2, p=s.weights) for step in range(400)]
    assert 0.65 < np.mean(rng_draws) < 0.85
    b = s.batch(seed=0, step=0, size=6)
    assert b.images.shape == (6, 3, 3, 32, 32) and b.noise.shape == (6, MODEL.latent_dim)


def test_training_lowers_the_loss_and_writes_safetensors_checkpoints(demos: Path, tmp_path: Path) -> None:
    cfg = _cfg(demos, tmp_path / "run", steps=25, ckpt_every=25, val_every=25, batch=8)
    trainer = Trainer(cfg)
    last = trainer.run()
    assert last is not None and last.name == "step_0000025"
    l1 = [r["l1"] for r in trainer.history]
    assert np.mean(l1[-5:]) < 0.8 * np.mean(l1[:5]), l1
    loss = [r["loss"] for r in trainer.history]
    assert np.mean(loss[-5:]) < 0.2 * np.mean(loss[:5]), loss
    files = sorted(p.name for p in last.iterdir())
    assert files == ["checkpoint.json", "model.safetensors", "optimizer.safetensors"]
    meta = json.loads((last / "checkpoint.json").read_text())
    assert meta["step"] == 25 and meta["model"]["use_torque"] is True
    assert len(meta["stats"]["action"]["mean"]) == 17 and len(meta["stats"]["torque"]["std"]) == 14
    for p in last.iterdir():  # never pickle: no pickle protocol header anywhere
        assert not p.read_bytes().startswith(b"\x80"), p
    assert (tmp_path / "run" / "loss.csv").read_text().startswith("step,loss,l1,kl,val_l1")
    assert (tmp_path / "run" / "loss.png").stat().st_size > 1000


def test_resume_matches_an_uninterrupted_run(demos: Path, tmp_path: Path) -> None:
    model = replace(MODEL, dropout=0.1)  # dropout draws from the torch RNG: its state must be restored too
    full = Trainer(_cfg(demos, tmp_path / "full", model=model))
    full.run()
    first = Trainer(_cfg(demos, tmp_path / "cut", model=model, steps=2))
    first.run()
    del first
    torch.manual_seed(12345)  # whatever the process did meanwhile
    resumed = Trainer(_cfg(demos, tmp_path / "cut", model=model, resume=True))
    assert resumed.step == 2
    resumed.run()
    a, b = full.model.state_dict(), resumed.model.state_dict()
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    sa, sb = full.opt.state_dict()["state"], resumed.opt.state_dict()["state"]
    for i in sa:
        assert torch.equal(sa[i]["exp_avg_sq"], sb[i]["exp_avg_sq"])
    assert [r["loss"] for r in full.history] == [r["loss"] for r in resumed.history]


def test_checkpoint_round_trip(demos: Path, tmp_path: Path) -> None:
    trainer = Trainer(_cfg(demos, tmp_path / "run", steps=2))
    trainer.run()
    ck = checkpoint.load(tmp_path / "run")  # a run directory resolves to its newest checkpoint
    assert ck.step == 2 and ck.model_cfg == MODEL
    assert np.allclose(ck.stats.action.mean, trainer.stats.action.mean)


@pytest.mark.slow
def test_ddp_two_gloo_processes_match_one_process(demos: Path, tmp_path: Path) -> None:
    """torchrun with 2 CPU processes (gloo): the all-reduced gradients equal a single process's."""
    common = [
        "--data",
        str(demos),
        "--preset",
        "tiny",
        "--image-size",
        "32x32",
        "--chunk",
        "8",
        "--batch",
        "4",
        "--dropout",
        "0",
        "--device",
        "cpu",
        "--threads",
        "1",
        "--val-fraction",
        "0.25",
    ]
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    # The single-process reference runs here, through the same CLI parsing as the torchrun processes.
    from tripilot.services.cli import build_parser
    from tripilot.services.policy.train import dump_gradients
    from tripilot.services.policy.train_cli import config_from_args

    single = tmp_path / "single.safetensors"
    args = build_parser(["train"]).parse_args(["train", *common, "--out", str(tmp_path / "s")])
    dump_gradients(Trainer(config_from_args(args)), single)
    dual = tmp_path / "ddp.safetensors"
    torchrun = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nnodes",
        "1",
        "--nproc-per-node",
        "2",
        "--master-addr",
        "127.0.0.1",
        "--master-port",
        str(free_port()),
    ]
    subprocess.run(
        [
            *torchrun,
            "-m",
            "tripilot.services.cli",
            "train",
            *common,
            "--out",
            str(tmp_path / "d"),
            "--dump-grads",
            str(dual),
        ],
        check=True,
        env=env,
        cwd=REPO,
        timeout=240,
    )
    from safetensors.torch import load_file

    g1, g2 = load_file(str(single)), load_file(str(dual))
    assert g1.keys() == g2.keys() and len(g1) > 50
    for k in g1:
        torch.testing.assert_close(g2[k], g1[k], rtol=1e-4, atol=1e-6, msg=k)
    assert any(g.abs().sum() > 0 for g in g1.values())
