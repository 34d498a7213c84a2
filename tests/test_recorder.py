"""The recorder: episodes over real Zenoh, clock offsets, alignment, gaps, durability, formats, metrics."""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import Proc, free_port, wait_for, zenoh_cfg
from tripilot.services.recorder import episode as ep_mod
from tripilot.services.recorder.record_cli import Client, channels_for
from tripilot.services.recorder.service import Recorder, RecorderServiceConfig, RecordingConfig, condition_name
from tripilot.services.recorder.synthetic import Rates, SyntheticRobot, SyntheticStation, joint_signal
from tripilot.shared import messages as m
from tripilot.shared.clock import Clock, ClockSample, estimate
from tripilot.shared.transport import Node, ZenohConfig, open_session

h5py = pytest.importorskip("h5py")

ROBOT_OFFSET_NS = 3_700_000_000  # the robot host's clock runs 3.7 s ahead
STATION_OFFSET_NS = -1_250_000_000


@pytest.fixture
def router():
    port = free_port()
    cfg = ZenohConfig(mode="peer", connect=(), listen=(f"tcp/127.0.0.1:{port}",))
    session = open_session(cfg, mode="router")
    yield port
    session.close()


class Rig:
    """Synthetic robot and station (clocks offset on purpose) and an in-process recorder."""

    def __init__(self, port: int, dataset: Path, rid: str = "rec", opener=None, rates: Rates | None = None, **rc):
        self.port = port
        self.robot_node = Node("robot", rid, zenoh_cfg(port), clock=Clock(ROBOT_OFFSET_NS))
        self.station_node = Node("station", rid, zenoh_cfg(port), clock=Clock(STATION_OFFSET_NS))
        self.rec_node = Node("recorder", rid, zenoh_cfg(port))
        self.client_node = Node("record", rid, zenoh_cfg(port))
        rates = rates or Rates(state_hz=100.0, camera_hz=30.0)
        self.robot = SyntheticRobot(self.robot_node, rates)
        self.station = SyntheticStation(self.station_node, rates)
        rc.setdefault("reset_s", 0.0)
        rc.setdefault("clock_every_s", 1.0)
        cfg = RecorderServiceConfig(robot_id=rid, recording=RecordingConfig(dataset=str(dataset), **rc))
        self.recorder = Recorder(cfg, self.rec_node, opener=opener)
        self.client = Client(self.client_node, timeout_s=10.0)
        import threading

        from tripilot.shared.loop import RateLoop

        self._stop = threading.Event()
        loop = RateLoop("recorder.test", 20.0, warn_overruns=False)
        self._thread = threading.Thread(target=loop.run, args=(self.recorder.tick, self._stop), daemon=True)
        self.robot.start()
        self.station.start()
        self._thread.start()
        # Streams flowing and the clocks of both services estimated before anything is recorded.
        wait_for(lambda: {"robot", "station"} <= set(self.recorder.clocks), 20.0, "clock estimates of both services")
        wait_for(lambda: self.recorder.received.get("command", 0) > 20, 10.0, "commands at the recorder")

    def record(self, seconds: float, **start) -> m.EpisodeSummary:
        st = self.client.request("start", **start)
        assert st.ok, st.detail
        time.sleep(seconds)
        return self.stop()

    def stop(self, success: bool | None = None) -> m.EpisodeSummary:
        before = self.client.request("status").episodes_saved
        st = self.client.request("stop", success=success)
        assert st.ok, st.detail
        st = wait_for(
            lambda: (s := self.client.request("status")).episodes_saved > before and s.state != "finalizing" and s,
            30.0,
            "the episode saved",
        )
        assert st.last is not None
        return st.last

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.robot.close()
        self.station.close()
        self.recorder.close()
        for n in (self.client_node, self.rec_node, self.station_node, self.robot_node):
            n.close()


@pytest.fixture
def rig(router, tmp_path):
    r = Rig(router, tmp_path / "ds")
    yield r
    r.close()


# --------------------------------------------------------------------------- clocks


def test_clock_estimate_takes_the_smallest_round_trip():
    # Their clock is 5 s ahead; the second exchange is asymmetric and slow, the first is tight.
    tight = ClockSample(t1_ns=1000, t2_ns=5_000_001_500, t3_ns=5_000_001_600, t4_ns=2100)
    slow = ClockSample(t1_ns=3000, t2_ns=5_000_013_000, t3_ns=5_000_013_100, t4_ns=9100)
    est = estimate([slow, tight])
    assert est.rtt_ns == tight.rtt_ns == 1000
    assert abs(est.offset_ns - 5_000_000_000) <= est.error_bound_ns
    assert est.to_local_ns(5_000_002_000) == 5_000_002_000 - est.offset_ns


def test_every_service_answers_its_clock_with_its_own_clock(router):
    a = Node("robot", "clk", zenoh_cfg(router), clock=Clock(ROBOT_OFFSET_NS))
    b = Node("asker", "clk", zenoh_cfg(router))
    try:
        time.sleep(0.3)
        t1 = time.monotonic_ns()
        reply = b.request("tripilot/clk/clock/robot", None, m.ClockReply, timeout_s=5.0)
        t4 = time.monotonic_ns()
        assert reply.service == "robot" and reply.host
        est = estimate([ClockSample(t1, reply.recv_mono_ns, reply.reply_mono_ns, t4)])
        assert abs(est.offset_ns - ROBOT_OFFSET_NS) <= est.error_bound_ns + 1_000_000
    finally:
        a.close()
        b.close()


# --------------------------------------------------------------------------- recording and alignment


def test_episode_aligns_streams_from_offset_clocks_onto_one_timeline(rig, tmp_path):
    last = rig.record(2.5, task="pick", operator="ana")
    path = Path(last.path)
    assert path.exists() and not path.with_suffix(".tplog").exists()
    assert ep_mod.validate(path) == []
    a = ep_mod.read_attrs(path)
    assert a["format"] == "tripilot-episode" and a["format_version"] == 1 and a["status"] == "complete"
    assert a["task"] == "pick" and a["operator"] == "ana" and a["sim"] is True
    assert a["channels"] == {"pedal": True, "force": True, "guidance": True} and a["condition"] == "full"
    offs = a["clock_offsets"]
    # Each estimate is within the error bound it states (half its best round trip).
    bound_s = {svc: offs[svc]["error_bound_ms"] * 1e-3 + 1e-3 for svc in ("robot", "station")}
    assert abs(offs["robot"]["offset_mono_s"] - ROBOT_OFFSET_NS * 1e-9) <= bound_s["robot"]
    assert abs(offs["station"]["offset_mono_s"] - STATION_OFFSET_NS * 1e-9) <= bound_s["station"]
    with h5py.File(path, "r") as h:
        t = h["timestamp_s"][:]
        valid = h["valid"][:]
        assert valid.mean() > 0.5 and 1.5 < t[-1] - t[0] < 3.0
        # A tuple is marked without joint state only where the robot really sent none for state_gap_ms
        # (a loaded host stalls the synthetic publishers; the recorder must not hide that, nor invent it).
        from tripilot.services.recorder.align import load

        raw = load(path.with_suffix(".raw"))
        ts = np.asarray([s.t_ns for s in raw.streams["state"]], dtype=np.float64)
        t_abs = a["start_mono_ns"] + t * 1e9
        for tq in t_abs[h["command/valid"][:] & ~h["state/valid"][:]]:
            j = np.searchsorted(ts, tq)
            around = (ts[j] if j < ts.size else np.inf) - (ts[j - 1] if j > 0 else -np.inf)
            assert around > 100e6, f"tuple at {tq} marked a gap with states {around * 1e-6:.0f} ms apart"
        # 50 Hz tuples on command stamps.
        assert abs(np.median(np.diff(t)) - 0.02) < 0.003
        true_t = a["start_mono_ns"] * 1e-9 + t[valid]
        truth = np.stack([joint_signal(x) for x in true_t])
        # A tuple that repeats a command (none came since the last tuple) holds it: the action in force,
        # as the station sent it at its own stamp.
        cmd_t = a["start_mono_ns"] * 1e-9 + h["command/stamp_s"][:][valid]
        cmd_truth = np.stack([joint_signal(x) for x in cmd_t])
        qpos = h["observations/qpos"][:][valid]
        action = h["action"][:][valid]
        order = [*range(6), *range(7, 13)]
        # Joint state interpolated at the tuple time, commands at their own stamps: both match the truth, to
        # the signal's slope (1.26 rad/s at most) times the clock bound, plus interpolation across 100 ms.
        slope = 0.4 * 2 * np.pi * 0.5
        assert np.max(np.abs(qpos[:, order] - truth)) < 0.01 + slope * bound_s["robot"]
        assert np.max(np.abs(action[:, order] - cmd_truth)) < 0.01 + slope * bound_s["station"]
        assert h["base_action"].shape == (t.size, 3) and h["observations/base_velocity"].shape == (t.size, 3)
        # Cameras: nearest earlier frame within 50 ms, the exact bytes the robot sent.
        cams = a["camera_names"]
        iv = h["observations/images_valid"][:]
        assert iv[valid].mean() > 0.5
        cl = h["compress_len"][:]
        k = int(np.argmax(iv[:, 0]))
        assert bytes(h[f"observations/images/{cams[0]}"][k, : cl[0, k]]) == rig.robot.jpeg
        age = (a["start_mono_ns"] * 1e-9 + t)[:, None] - (a["start_mono_ns"] * 1e-9 + h["observations/images_t_s"][:])
        assert np.all(age[iv] >= -1e-6) and np.all(age[iv] <= 0.05 + 1e-6)
        di = h["observations/depth_index"][:]
        assert np.all((di >= 0) == iv)
        # Cues, clearance, lidar recorded per tuple.
        for g in ("cues/pedal/valid", "cues/arm/valid", "cues/guidance/valid", "clearance/valid", "lidar/valid"):
            assert h[g][:][valid].mean() > 0.5, g
        assert h["cues/guidance/m_hat"].shape == (t.size, 2)
        assert h["lidar/ranges_m"].shape[1] == 360
    # Depth stays in the raw log kept beside the episode; the episode points at each capture.
    import zlib

    depth = ep_mod.read_depth_mm(path, cams[1], int(di[k, 1]))
    assert depth.shape == (rig.robot.height, rig.robot.width) and depth.tobytes() == zlib.decompress(rig.robot.depth)
    s = last
    assert s.tuples == t.size and s.below_rate == (s.achieved_hz < 0.9 * 50)
    assert set(s.dropped) >= {"command", "state"}


class _At:
    """A clock that reads whatever the test set."""

    t = 0

    def mono_ns(self) -> int:
        return self.t

    def wall_ns(self) -> int:
        return self.t


def test_prewritten_images_equal_a_close_from_scratch_even_for_a_late_frame(tmp_path, caplog, monkeypatch):
    """Image rows written while recording are the rows a close from the raw log writes, late frames included;
    every HDF5 call of the prewriter and the close runs on the one HDF5 thread."""
    import logging
    import shutil
    import threading

    threads: set[str] = set()
    for cls, name in ((h5py.File, "__init__"), (h5py.Dataset, "__setitem__"), (h5py.Dataset, "resize")):
        real = getattr(cls, name)

        def spy(*a, _real=real, **kw):
            threads.add(threading.current_thread().name)
            return _real(*a, **kw)

        monkeypatch.setattr(cls, name, spy)

    from tripilot.services.recorder.align import AlignConfig, Collector, camera_stream, frame_key
    from tripilot.services.recorder.rawlog import LogWriter

    cfg = AlignConfig()
    log_path = tmp_path / "live" / "episode_000000.tplog"
    log_path.parent.mkdir()
    writer = LogWriter(log_path, flush_s=0.01)
    col = Collector(log_path)
    t0 = 10**12
    meta = {"t_start_ns": t0, "episode": 0}
    writer.append_json("#meta", t0, meta)
    col.note("#meta", t0, meta)
    clocks = {svc: {"offset_ns": 0, "rtt_ns": 100_000, "samples": 1} for svc in ("robot", "station")}
    writer.append_json("#clock", t0, clocks)  # frames then sit at their capture time, not their arrival
    col.note("#clock", t0, clocks)
    pre = ep_mod.ImagePrewriter(
        log_path.with_suffix(".hdf5"), log_path, col, cfg, ("head",), writer.durable_end, period_s=3600.0
    )
    clock = _At()
    cmd_stamp = m.Stamper(m.source_name("station"), m.WholeBodyCommand.VERSION, clock)
    cam_stamp = m.Stamper(m.source_name("robot"), m.CameraFrame.VERSION, clock)
    names = tuple(f"{s}_j{i}" for s in ("left", "right") for i in range(1, 7))

    def command(t: int) -> None:
        clock.t = t
        msg = m.WholeBodyCommand(
            header=cmd_stamp(),
            base_twist=m.Twist2D(),
            base_twist_pedal=m.Twist2D(),
            base_twist_intent=m.Twist2D(),
            arm_joint_names=names,
            arm_q_rad=m.f64(np.zeros(12)),
            arm_dq_radps=m.f64(np.zeros(12)),
            gripper_names=("left_gripper", "right_gripper"),
            gripper_m=m.f64([0.0, 0.0]),
        )
        writer.append("command", t, m.encode(msg))
        col.message("command", t, msg)

    def frame(i: int, t_capture: int, t_recv: int) -> None:
        clock.t = t_capture
        msg = m.CameraFrame(
            header=cam_stamp(),
            camera="head",
            stream="color",
            encoding="jpeg",
            width=4,
            height=4,
            fx_px=1.0,
            fy_px=1.0,
            cx_px=2.0,
            cy_px=2.0,
            T_base_camera=np.eye(4),
            data=bytes([i % 256]) * (100 + i),  # each frame its own bytes and length
            capture_t_mono_ns=t_capture,
        )
        key = camera_stream("head", "color")
        payload = m.encode(msg)
        off = writer.append(frame_key(key, t_capture, msg.header.seq, msg.header.source), t_recv, payload)
        col.frame(key, t_recv, t_capture, msg.header.seq, msg.header.source, off, len(payload))

    ms = 1_000_000
    late = 20  # captured at 667 ms, arrives after the prewriter settled its tuples
    commands = [t0 + k * 10 * ms for k in range(300)]
    frames = [(i, t0 + i * 33 * ms + 3 * ms) for i in range(90)]
    for t in commands[:200]:
        command(t)
    for i, tc in frames[:60]:
        if i != late:
            frame(i, tc, tc + 2 * ms)
    wait_for(lambda: writer.durable_end() >= writer._end, 10.0, "the log on disk")
    pre._pass(t0 + 1500 * ms)
    assert pre.rows > 50 and -1 in pre.written["head"]  # rows around the missing frame settled without it
    frame(late, frames[late][1], t0 + 2000 * ms)
    for t in commands[200:]:
        command(t)
    for i, tc in frames[60:]:
        frame(i, tc, tc + 2 * ms)
    writer.close()
    pre.stop()
    caplog.set_level(logging.INFO, logger="tripilot.services.recorder.episode")
    res = ep_mod.close_log(log_path, cfg, ("head",), keep_raw=True, loaded=col.finish(), prewritten=pre)
    assert "late rows rewritten" in caplog.text and ", 0 late rows" not in caplog.text
    assert threads and all(t.startswith("hdf5") for t in threads), threads
    monkeypatch.undo()
    # The same raw log closed from scratch (recovery's path).
    scratch = tmp_path / "scratch" / "episode_000000.tplog"
    scratch.parent.mkdir()
    shutil.copy(log_path.with_suffix(".raw"), scratch)
    res2 = ep_mod.close_log(scratch, cfg, ("head",))
    with h5py.File(res.path, "r") as a, h5py.File(res2.path, "r") as b:
        for name in ("observations/images/head", "compress_len", "observations/images_valid", "timestamp_s"):
            assert np.array_equal(a[name][:], b[name][:], equal_nan=name != "observations/images/head"), name
        assert np.array_equal(a["observations/images_t_s"][:], b["observations/images_t_s"][:], equal_nan=True)
        # The late frame is in the episode, in the rows that wanted it.
        rows = np.nonzero(a["compress_len"][0] == 100 + late)[0]
        assert rows.size >= 1 and bytes(a["observations/images/head"][rows[0], :5]) == bytes([late]) * 5
    assert not ep_mod.tmp_path(res.path).exists()


def test_restarted_robot_leaves_a_gap_not_stale_values(rig):
    st = rig.client.request("start")
    assert st.ok
    time.sleep(1.0)
    rig.robot.close()  # the robot service goes away ...
    time.sleep(1.0)
    rig.robot = SyntheticRobot(rig.robot_node, Rates(state_hz=100.0, camera_hz=15.0))  # ... and comes back
    rig.robot.start()
    time.sleep(1.0)
    last = rig.stop()
    a = ep_mod.read_attrs(Path(last.path))
    with h5py.File(last.path, "r") as h:
        t = h["timestamp_s"][:]
        sv = h["state/valid"][:]
        q = h["observations/qpos"][:]
        hole = (t > 1.3) & (t < 1.8)
        assert hole.any() and not sv[hole].any()
        assert np.isnan(q[hole]).all()
        assert not h["valid"][:][hole].any()
        assert h["observations/images_valid"][:][hole].sum() == 0
        assert sv[t < 0.8].mean() > 0.9 and sv[t > 2.3].mean() > 0.9
    gaps = [g for g in a["gaps"] if g["stream"] == "state"]
    assert gaps and any(g["end_s"] - g["start_s"] > 0.6 for g in gaps)


def test_control_actions_reset_countdown_and_discard(router, tmp_path):
    rig = Rig(router, tmp_path / "ds", reset_s=1.5)
    try:
        first = rig.record(0.8)
        st = rig.client.request("status")
        assert st.state == "resetting" and 0.0 < st.reset_remaining_s <= 1.5
        refused = rig.client.request("start")
        assert not refused.ok and "reset" in refused.detail
        wait_for(lambda: rig.client.request("status").state == "idle", 10.0, "reset phase over")
        # Discard while recording: nothing saved, log gone.
        assert rig.client.request("start").ok
        time.sleep(0.3)
        d = rig.client.request("discard")
        assert d.ok and "discarded" in d.detail
        assert sorted(p.name for p in (tmp_path / "ds").iterdir()) == [
            Path(first.path).name,
            Path(first.path).with_suffix(".raw").name,  # its raw log, where its depth frames stay
        ]
        wait_for(lambda: rig.client.request("status").state == "idle", 10.0, "reset after discard")
        # Re-record the saved episode: same index, a fresh recording.
        r = rig.client.request("rerecord")
        assert r.ok and r.state == "recording" and r.episode == first.index
        time.sleep(0.5)
        again = rig.stop(success=True)
        assert again.index == first.index and again.success is True
        # NASA-TLX stored with the newest saved episode.
        tlx = dict(zip(m.TLX_SUBSCALES, (40.0, 20.0, 30.0, 15.0, 35.0, 10.0), strict=True))
        assert rig.client.request("tlx", tlx=tlx).ok
        stored = ep_mod.read_attrs(Path(again.path))["nasa_tlx"]
        assert stored["mental"] == 40.0 and abs(stored["raw_tlx"] - 25.0) < 1e-9
    finally:
        rig.close()


def test_conditions_name_channel_sets_both_ways():
    assert condition_name({"pedal": True, "force": True, "guidance": True}) == "full"
    assert condition_name({"pedal": False, "force": True, "guidance": True}) == "no_pedal"
    assert condition_name({}) == "none"
    for c in ("full", "none", "no_pedal", "no_force_guidance"):
        assert condition_name(channels_for(c)) == c
    with pytest.raises(ValueError):
        channels_for("no_brakes")


# --------------------------------------------------------------------------- durability


class _FullDisk:
    """A file that takes ``room`` bytes and then fails the way a full disk does."""

    def __init__(self, path: Path, room: int) -> None:
        self._f = open(path, "xb", buffering=0)  # noqa: SIM115
        self.room = room

    def write(self, data):
        if len(data) > self.room:
            raise OSError(errno.ENOSPC, "No space left on device")
        self.room -= len(data)
        return self._f.write(data)

    def fileno(self):
        return self._f.fileno()

    def close(self):
        self._f.close()


def _disk_full_checks(rig: Rig, ds: Path) -> None:
    assert rig.client.request("start").ok
    st = wait_for(lambda: (s := rig.client.request("status")).state == "error" and s, 20.0, "the disk-full error")
    assert "disk full" in st.error and ".tplog" in st.error
    assert st.episode == -1  # recording stopped
    # The recorder is still up and says so; the partial log is clearly a partial episode.
    logs = list(ds.glob("*.tplog"))
    assert len(logs) == 1
    assert ep_mod.validate(logs[0])[0].startswith("partial episode")


def test_disk_full_stops_recording_with_a_clear_error(router, tmp_path):
    ds = tmp_path / "ds"
    rig = Rig(router, ds, opener=lambda p: _FullDisk(p, 200_000))
    try:
        _disk_full_checks(rig, ds)
    finally:
        rig.close()


@pytest.mark.skipif(os.geteuid() != 0, reason="mounting a tiny tmpfs needs root")
def test_disk_full_on_a_real_full_filesystem(router, tmp_path):
    ds = tmp_path / "tiny"
    ds.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(ds)], capture_output=True).returncode:
        pytest.skip("cannot mount tmpfs here")
    rig = None
    try:
        rig = Rig(router, ds, rates=Rates(state_hz=100.0, camera_hz=30.0))
        _disk_full_checks(rig, ds)
    finally:
        if rig is not None:
            rig.close()
        subprocess.run(["umount", str(ds)], check=False)


def test_unwritable_dataset_refuses_to_start_with_a_clear_error(router, tmp_path):
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("x")
    ro = tmp_path / "ro"
    ro.mkdir()
    mounted = (
        os.geteuid() == 0
        and not subprocess.run(
            ["mount", "-t", "tmpfs", "-o", "ro,size=1m", "tmpfs", str(ro)], capture_output=True
        ).returncode
    )
    if not mounted:
        ro.chmod(0o500)
    rig = Rig(router, ro)
    try:
        st = rig.client.request("start")
        assert not st.ok and "not writable" in st.detail and str(ro) in st.detail
        assert rig.client.request("status").state == "error"
    finally:
        rig.close()
        if mounted:
            subprocess.run(["umount", str(ro)], check=False)


def test_sigkill_mid_episode_loses_at_most_a_second_and_is_recoverable(router, tmp_path):
    ds = tmp_path / "ds"
    rid = "kill"
    rates = Rates(state_hz=100.0, camera_hz=15.0)
    robot_node = Node("robot", rid, zenoh_cfg(router))
    station_node = Node("station", rid, zenoh_cfg(router))
    client_node = Node("record", rid, zenoh_cfg(router))
    robot, station = SyntheticRobot(robot_node, rates), SyntheticStation(station_node, rates)
    robot.start()
    station.start()
    rec = Proc(
        "recorder-kill",
        [
            "recorder",
            "--connect",
            f"tcp/127.0.0.1:{router}",
            "--robot-id",
            rid,
            "--dataset",
            str(ds),
            "--set",
            "recording.reset_s=0",
        ],
    )
    try:
        client = Client(client_node, timeout_s=5.0)
        wait_for(lambda: _answers(client), 60.0, "the recorder service")
        # One complete episode first: the kill must not touch it.
        assert client.request("start").ok
        time.sleep(1.0)
        assert client.request("stop").ok
        wait_for(lambda: client.request("status").episodes_saved == 1, 30.0, "first episode saved")
        wait_for(lambda: client.request("status").state == "idle", 10.0, "idle")
        st = client.request("start")
        assert st.ok
        time.sleep(2.5)
        t_kill = time.monotonic_ns()
        os.killpg(rec.p.pid, signal.SIGKILL)
        rec.p.wait(10)
        logs = list(ds.glob("*.tplog"))
        assert len(logs) == 1
        assert ep_mod.validate(ds / "episode_000000.hdf5") == []
        out = subprocess.run(
            ["python", "-m", "tripilot.services.cli", "episodes", "recover", str(ds)],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert out.returncode == 0, out.stdout + out.stderr
        ep = ds / "episode_000001.hdf5"
        assert ep.exists() and not logs[0].exists()
        a = ep_mod.read_attrs(ep)
        assert a["status"] == "partial" and "killed" in a["stop_reason"]
        assert ep_mod.validate(ep) == []
        with h5py.File(ep, "r") as h:
            t_last_ns = a["start_mono_ns"] + h["timestamp_s"][-1] * 1e9
        assert (t_kill - t_last_ns) * 1e-9 <= 1.0
        assert ep_mod.validate(ds / "episode_000000.hdf5") == []
    finally:
        rec.stop()
        robot.close()
        station.close()
        for n in (client_node, station_node, robot_node):
            n.close()


def _answers(client: Client) -> bool:
    try:
        client.request("status")
    except Exception:
        return False
    return True


# --------------------------------------------------------------------------- formats and metrics


def test_episodes_cli_and_lerobot_export_read_back_with_pyarrow_and_pyav(rig, tmp_path, capsys):
    pa = pytest.importorskip("pyarrow.parquet")
    av = pytest.importorskip("av")
    from tripilot.services.cli import main

    eps = [rig.record(1.2), rig.record(0.8, condition="no_pedal")]
    ds = Path(eps[0].path).parent
    assert main(["episodes", "list", str(ds)]) == 0
    assert "no_pedal" in capsys.readouterr().out
    assert main(["episodes", "validate", str(ds)]) == 0
    assert main(["episodes", "show", f"{ds}:0"]) == 0
    assert "/observations/qpos" in capsys.readouterr().out
    out = tmp_path / "lerobot"
    assert main(["episodes", "export-lerobot", str(ds), str(out)]) == 0
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["total_episodes"] == 2 and info["fps"] == 50
    table = pa.read_table(out / "data" / "chunk-000" / "file-000.parquet")
    episodes = pa.read_table(out / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    n_valid = []
    for e in eps:
        with h5py.File(e.path, "r") as h:
            n_valid.append(int(h["valid"][:].sum()))
            first_action = np.concatenate([h["base_action"][:], h["action"][:]], axis=1)[h["valid"][:]][0]
    assert table.num_rows == sum(n_valid) == info["total_frames"]
    assert [e["length"] for e in episodes] == n_valid
    assert np.asarray(table.column("action")[0].as_py()).shape == (17,)
    last_ep = table.filter(pa_compute_equal(table, "episode_index", 1))
    np.testing.assert_allclose(np.asarray(last_ep.column("action")[0].as_py()), first_action, rtol=1e-6)
    ts = np.asarray(table.column("timestamp"))
    fi = np.asarray(table.column("frame_index"))
    np.testing.assert_allclose(ts, fi / 50.0, atol=1e-5)
    tasks = pa.read_table(out / "meta" / "tasks.parquet").to_pylist()
    assert tasks[0]["task"] == "demo"
    stats = json.loads((out / "meta" / "stats.json").read_text())
    assert len(stats["action"]["mean"]) == 17
    for cam in ("head", "left_wrist", "right_wrist"):
        key = f"observation.images.{cam}"
        video = out / "videos" / key / "chunk-000" / "file-000.mp4"
        with av.open(str(video)) as c:
            frames = list(c.decode(video=0))
        assert len(frames) == info["total_frames"]
        times = np.asarray([float(f.pts * f.time_base) for f in frames])
        e1 = episodes[1]
        # The second episode's frames start at its from_timestamp and end before its to_timestamp.
        assert abs(times[n_valid[0]] - e1[f"videos/{key}/from_timestamp"]) < 1e-6
        assert abs(e1[f"videos/{key}/to_timestamp"] - (times[-1] + 1 / 50)) < 1e-6
    assert main(["episodes", "delete", "--yes", f"{ds}:1"]) == 0
    assert [i for i, _ in ep_mod.list_episodes(ds)] == [0]


def pa_compute_equal(table, column, value):
    import pyarrow.compute as pc

    return pc.equal(table.column(column), value)


def test_metrics_table_json_and_plots(rig, tmp_path, capsys):
    pytest.importorskip("matplotlib")
    from tripilot.services.cli import main

    rig.record(1.0, condition="full")
    rig.station.m_hat = 0.05  # below m_min: the whole next episode is low-manipulability
    rig.robot.contacts = 2
    assert rig.client.request("start", condition="no_guidance").ok
    time.sleep(0.5)
    rig.robot.collisions = 1  # a collision in the middle of it
    time.sleep(0.5)
    rig.stop()
    rig.station.m_hat = 0.5
    rig.robot.contacts = 0
    rig.record(1.0, condition="full")
    ds = Path(rig.recorder.dataset)
    tlx = dict(zip(m.TLX_SUBSCALES, (50.0,) * 6, strict=True))
    assert rig.client.request("tlx", tlx=tlx).ok
    out = tmp_path / "metrics"
    assert main(["metrics", str(ds), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "full" in text and "no_guidance" in text
    data = json.loads((out / "metrics.json").read_text())
    per = {e["episode"]: e for e in data["episodes"]}
    assert per[1]["low_manipulability_fraction"] > 0.9 and per[0]["low_manipulability_fraction"] < 0.1
    assert per[1]["collisions"] >= 1 and per[0]["collisions"] == 0
    assert per[1]["contact_fraction"] > 0.9 and per[1]["energy_contact_j"] >= 0.0
    cond = data["conditions"]
    assert cond["full"]["episodes"] == 2 and cond["no_guidance"]["unsafe_demo_pct"] == 100.0
    assert cond["full"]["nasa_tlx"]["n"] == 1 and cond["full"]["nasa_tlx"]["mean"] == 50.0
    assert (out / "conditions.png").stat().st_size > 1000
    assert len(list(out.glob("timeline_*.png"))) == 3


# --------------------------------------------------------------------------- replay


def test_drift_is_zero_for_an_identical_trajectory_and_measures_offsets():
    from tripilot.services.recorder.replay import drift

    t = np.linspace(0, 2, 101)
    q = np.stack([np.sin(t + j) for j in range(12)], axis=1)
    pose = np.stack([0.3 * t, 0.1 * t, 0.2 * t], axis=1)
    same = drift(t, q, pose, t, q, pose + np.array([5.0, -2.0, 0.0]))  # another start pose: same relative path
    assert same.joint_max_rad < 1e-9 and same.base_max_m < 1e-9
    off = drift(t, q, pose, t, q + 0.01, pose * [1.1, 1.0, 1.0])
    assert abs(off.joint_rms_rad - 0.01) < 1e-9 and abs(off.base_end_m - 0.06) < 1e-6


@pytest.mark.slow
def test_replay_drives_the_mujoco_robot_along_the_recorded_commands(tmp_path):
    import argparse

    from tripilot.services.recorder.replay import replay
    from tripilot.services.station.operator import POSES

    n = 150  # 3 s at 50 Hz: hold the ready pose, drive forward at 0.2 m/s for 2 s, stop
    t = np.arange(n) / 50.0
    ready = np.asarray(POSES["ready"])
    grip = np.asarray([0.05, 0.05])
    act = np.concatenate([ready[:6], grip[:1], ready[6:], grip[1:]])
    base = np.zeros((n, 3))
    base[(t >= 0.5) & (t < 2.5), 0] = 0.2
    x = np.concatenate([[0.0], np.cumsum(base[:-1, 0]) / 50.0])
    path = tmp_path / "episode_000000.hdf5"
    with h5py.File(path, "w") as h:
        h["timestamp_s"] = t
        h["valid"] = np.ones(n, dtype=bool)
        h["action"] = np.tile(act, (n, 1)).astype(np.float32)
        h["base_action"] = base.astype(np.float32)
        h["observations/qpos"] = np.tile(act, (n, 1)).astype(np.float32)
        h["state/base_pose"] = np.stack([x, np.zeros(n), np.zeros(n)], axis=1).astype(np.float32)
    args = argparse.Namespace(connect=None, robot_id="replaytest", scene="empty", lead_in=1.5, cameras=False, json=None)
    d = replay(path, args)
    assert d.tuples > 100
    assert d.joint_rms_rad < 0.1
    # The recording drives 0.4 m: a robot that did not follow would end 0.4 m off. A loaded host delays
    # replayed commands (the robot's watchdog may hold it for a moment), which the drift reports as such.
    assert d.base_end_m < 0.2 and d.base_max_m < 0.25


# --------------------------------------------------------------------------- capture stamps and the CLI


def test_camera_frames_carry_their_capture_time():
    from tripilot.services.robot.service import encode_image
    from tripilot.shared.devices import CameraImage

    img = CameraImage(
        camera="head",
        stream="color",
        t_mono_ns=123_456_789,
        pixels=np.zeros((8, 8, 3), dtype=np.uint8),
        fx_px=1.0,
        fy_px=1.0,
        cx_px=4.0,
        cy_px=4.0,
        T_base_camera=np.eye(4),
    )
    header = m.Stamper("robot@h:1", m.CameraFrame.VERSION)()
    frame = m.decode(m.encode(encode_image(header, img, 80)), expect=m.CameraFrame)
    assert frame.capture_t_mono_ns == 123_456_789 and frame.header.t_mono_ns != 123_456_789


def test_realsense_capture_stamp_from_the_host_clock_domain_else_arrival():
    from tripilot.shared.hardware.realsense import capture_mono_ns

    class Frames:
        def __init__(self, domain: str, ts_ms: float) -> None:
            self.domain, self.ts_ms = domain, ts_ms

        def get_frame_timestamp_domain(self):
            return f"timestamp_domain.{self.domain}"

        def get_timestamp(self):
            return self.ts_ms

    mono, wall = 50_000_000_000, 1_700_000_000_000_000_000
    # Captured 30 ms ago on the host's clock: the stamp is 30 ms before now on the monotonic clock.
    got = capture_mono_ns(Frames("global_time", (wall - 30_000_000) / 1e6), mono, wall)
    assert abs(got - (mono - 30_000_000)) < 1_000  # librealsense's stamps are float milliseconds
    assert capture_mono_ns(Frames("hardware_clock", 12345.0), mono, wall) == mono  # the camera's own clock
    assert capture_mono_ns(Frames("system_time", (wall - 5_000_000_000) / 1e6), mono, wall) == mono  # implausible


def test_record_cli_actions_and_single_keys(rig, capsys):
    from tripilot.services.cli import main

    net = ["--connect", f"tcp/127.0.0.1:{rig.port}", "--robot-id", "rec"]
    assert main(["record", *net, "start", "--task", "wipe"]) == 0
    assert "recording" in capsys.readouterr().out
    time.sleep(0.5)
    assert main(["record", *net, "stop", "--fail"]) == 0
    out = capsys.readouterr().out
    assert "success False" in out and "saved in" in out
    assert main(["record", *net, "status"]) == 0
    assert "1 saved" in capsys.readouterr().out
    # Single keys from a pipe (a terminal gets cbreak mode; the keys are the same).
    p = subprocess.Popen(
        ["python", "-m", "tripilot.services.cli", "record", *net],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        p.stdin.write(" ")
        p.stdin.flush()
        wait_for(lambda: rig.recorder.state == "recording", 30.0, "space started an episode")
        time.sleep(0.5)
        p.stdin.write("s")
        p.stdin.flush()
        wait_for(lambda: rig.recorder.saved == 2, 30.0, "s stopped it as a success")
        p.stdin.write("q")
        p.stdin.flush()
        out, _ = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0 and "success True" in out, out
