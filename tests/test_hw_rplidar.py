"""SLAMTEC C1: protocol bytes against §4 of the protocol notes, the resynchronising parser, and the driver
against the simulated firmware on a pseudo-terminal, with every injected fault."""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tripilot.shared.errors import BusError, DeviceError
from tripilot.shared.hardware.rig import LidarConfig
from tripilot.shared.hardware.rplidar import protocol as p
from tripilot.shared.hardware.rplidar.driver import C1Lidar
from tripilot.shared.hardware.rplidar.sim import SimC1, SimC1Config, box_segments, raycast, room_world

# --------------------------------------------------------------------------- protocol


def test_worked_node_example_decodes_and_encodes() -> None:
    node = p.decode_node(bytes.fromhex("bd012da00f"))
    assert (node.quality, node.start, node.angle_deg, node.distance_mm) == (47, True, 90.0, 1000.0)
    assert p.encode_node(47, True, 90.0, 1000.0) == bytes.fromhex("bd012da00f")


@pytest.mark.parametrize(
    ("length", "mode", "kind", "wire"),
    [
        (5, 1, p.AnsType.MEASUREMENT, "a55a0500004081"),
        (20, 0, p.AnsType.DEVINFO, "a55a1400000004"),
        (3, 0, p.AnsType.DEVHEALTH, "a55a0300000006"),
        (4, 0, p.AnsType.SAMPLE_RATE, "a55a0400000015"),
    ],
)
def test_descriptors_match_the_reference(length: int, mode: int, kind: int, wire: str) -> None:
    assert p.encode_descriptor(length, mode, kind) == bytes.fromhex(wire)
    d = p.decode_descriptor(bytes.fromhex(wire))
    assert (d.length, d.send_mode, d.data_type) == (length, mode, kind)
    assert d.streaming == (mode == 1)


def test_request_checksum_matches_the_express_scan_example() -> None:
    assert p.encode_request(p.Cmd.EXPRESS_SCAN, bytes(5)) == bytes.fromhex("a58205000000000022")
    assert p.encode_request(p.Cmd.SCAN) == bytes.fromhex("a520")
    buf = bytearray(b"\x00\x13" + p.encode_request(p.Cmd.GET_INFO) + p.encode_request(p.Cmd.SET_MOTOR_PWM, b"\x94\x02"))
    reqs = p.decode_requests(buf)
    assert [(r.cmd, r.payload) for r in reqs] == [(p.Cmd.GET_INFO, b""), (p.Cmd.SET_MOTOR_PWM, b"\x94\x02")]
    bad = bytearray(p.encode_request(p.Cmd.SET_MOTOR_PWM, b"\x94\x02"))
    bad[-1] ^= 0xFF
    assert p.decode_requests(bad) == []


def test_payloads_round_trip_and_name_the_c1() -> None:
    info = p.DeviceInfo(0x41, 1, 2, 18, bytes(range(16)))
    back = p.decode_device_info(p.encode_device_info(info))
    assert back == info and back.model_name == "C1M1" and back.is_c_series and back.firmware == "1.02"
    h = p.decode_health(p.encode_health(p.DeviceHealth(2, 0x8001)))
    assert (h.status, h.error_code, h.status_name) == (2, 0x8001, "error")
    assert p.decode_sample_rate(p.encode_sample_rate(p.SampleRate(200, 125))) == p.SampleRate(200, 125)
    with pytest.raises(DeviceError):
        p.decode_health(b"\x00")


@settings(max_examples=200, deadline=None)
@given(
    quality=st.integers(0, 63),
    start=st.booleans(),
    angle_q6=st.integers(0, 360 * 64 - 1),
    dist_q2=st.integers(0, 0xFFFF),
)
def test_node_round_trip(quality: int, start: bool, angle_q6: int, dist_q2: int) -> None:
    data = p.encode_node(quality, start, angle_q6 / 64.0, dist_q2 / 4.0)
    node = p.decode_node(data)
    assert (node.quality, node.start, node.angle_q6, node.distance_q2) == (quality, start, angle_q6, dist_q2)


def test_inconsistent_nodes_are_rejected() -> None:
    good = bytearray(p.encode_node(10, False, 45.0, 500.0))
    for corrupt in (lambda b: b.__setitem__(0, b[0] | 0b11), lambda b: b.__setitem__(1, b[1] & 0xFE)):
        b = bytearray(good)
        corrupt(b)
        with pytest.raises(DeviceError):
            p.decode_node(bytes(b))


def _stream(n: int, seed: int = 0) -> tuple[bytes, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    ang = (np.arange(n) * 0.72) % 360.0
    start = np.r_[True, np.diff(ang) < 0]
    dist = np.round(rng.uniform(100, 8000, n) * 4) / 4
    return p.encode_nodes(np.full(n, 47), start, ang, dist), ang, dist


@pytest.mark.parametrize("chunk", [1, 7, 250, 100_000])
def test_parser_reassembles_any_chunking(chunk: int) -> None:
    data, ang, dist = _stream(1500)
    parser = p.NodeStreamParser()
    out = [parser.feed(data[i : i + chunk]) for i in range(0, len(data), chunk)]
    # The newest node waits for its successor (angle continuity), so it arrives with the next chunk.
    out.append(parser.feed(p.encode_node(47, False, 359.9, 1.0)))
    got_a = np.concatenate([o.angle_deg for o in out])
    got_d = np.concatenate([o.distance_mm for o in out])
    assert len(got_a) == 1500
    np.testing.assert_allclose(got_a, np.round(ang * 64) / 64)
    np.testing.assert_allclose(got_d, dist)
    assert parser.stats.skipped_bytes == 0


def _genuine(ang: np.ndarray, dist: np.ndarray) -> set[tuple[int, int]]:
    return set(zip(np.round(ang * 64).astype(int).tolist(), np.round(dist * 4).astype(int).tolist(), strict=True))


def test_parser_resynchronises_after_drops_and_garbage() -> None:
    data, ang, dist = _stream(3000, seed=3)
    rng = np.random.default_rng(7)
    bad = bytearray(data)
    for pos in (5003, 2001, 777):  # drop a byte inside a node, three times (from the back, offsets stay valid)
        del bad[pos]
    bad[9000:9000] = rng.integers(0, 256, 64, dtype=np.uint8).tobytes()  # a garbage burst between nodes
    parser = p.NodeStreamParser()
    out = parser.feed(bytes(bad))
    genuine = _genuine(ang, dist)
    emitted = list(
        zip(
            np.round(out.angle_deg * 64).astype(int).tolist(),
            np.round(out.distance_mm * 4).astype(int).tolist(),
            strict=True,
        )
    )
    bogus = [e for e in emitted if e not in genuine]
    assert len(out) >= 3000 - 3 * 3  # per drop: the damaged node and its neighbours at most
    assert bogus == []  # the damaged node's distance is caught by its misaligned successor
    assert parser.stats.resyncs >= 1 and parser.stats.skipped_bytes >= 64


def test_parser_emits_nothing_from_pure_noise() -> None:
    rng = np.random.default_rng(11)
    parser = p.NodeStreamParser()
    out = parser.feed(rng.integers(0, 256, 20_000, dtype=np.uint8).tobytes())
    assert len(out) < 40  # lock needs three consistent nodes in a row: about 0.5 % of random windows


def test_assembler_closes_revolutions_and_drops_outliers() -> None:
    data, _ang, _ = _stream(2100)
    batch = p.NodeStreamParser().feed(data)
    # An isolated node at a wild angle (what a misaligned window looks like) must not split or pollute a turn.
    a = batch.angle_deg.copy()
    a[700] = 123.0
    s = batch.start.copy()
    s[700] = True
    batch = p.NodeBatch(s, batch.quality, a, batch.distance_mm)
    asm = p.RevolutionAssembler(min_points=50)
    revs = asm.push(batch, 42)
    assert [len(r.angle_deg) for r in revs] == [500, 499, 500, 500]  # the last 100 nodes wait for the next start
    assert asm.dropped_outliers == 1
    assert all(r.t_mono_ns == 42 for r in revs)
    assert np.all(np.diff(revs[1].angle_deg) > 0)


def test_assembler_splits_on_angle_wrap_when_the_start_node_is_lost() -> None:
    data, _, _ = _stream(1500)
    batch = p.NodeStreamParser().feed(data)
    s = batch.start.copy()
    s[1000] = False  # the start node of the third turn lost its flag
    revs = p.RevolutionAssembler().push(p.NodeBatch(s, batch.quality, batch.angle_deg, batch.distance_mm), 1)
    assert [len(r.angle_deg) for r in revs] == [500, 500]


def test_dense_capsules_round_trip_and_interpolate() -> None:
    dists = [1000 + i for i in range(40)]
    cap = p.decode_dense_capsule(p.encode_dense_capsule(10.0, dists, new_stream=True))
    assert cap.start_angle_deg == 10.0 and cap.new_stream and list(cap.distances_mm) == dists
    bad = bytearray(p.encode_dense_capsule(10.0, dists))
    bad[20] ^= 0x01
    with pytest.raises(DeviceError):
        p.decode_dense_capsule(bytes(bad))
    stream = b"".join(
        p.encode_dense_capsule((350.0 + 4.0 * k) % 360.0, [500 + k] * 40, new_stream=k == 0) for k in range(6)
    )
    parser = p.DenseCapsuleParser()
    out = parser.feed(b"\x13\x37" + stream)
    assert len(out) == 5 * 40  # the last capsule waits for the next start angle
    np.testing.assert_allclose(out.angle_deg[:3], [350.0, 350.1, 350.2])
    assert out.start.sum() == 1 and out.angle_deg[np.flatnonzero(out.start)[0]] < 1.0
    assert parser.stats.skipped_bytes == 2


# --------------------------------------------------------------------------- simulator geometry


def test_raycast_hits_known_walls() -> None:
    world = room_world(5.0, 4.0, boxes=())
    r = raycast(world, 2.5, 2.0, np.array([0.0, math.pi / 2, math.pi, -math.pi / 2]), 12.0)
    np.testing.assert_allclose(r, [2.5, 2.0, 2.5, 2.0])
    r2 = raycast(box_segments(2.0, 0.0, 1.0, 1.0), 0.0, 0.0, np.array([0.0, math.pi]), 12.0)
    assert r2[0] == pytest.approx(1.5) and math.isinf(r2[1])


# --------------------------------------------------------------------------- driver on the simulated C1


def _wait(cond: Callable[[], object], timeout_s: float, what: str) -> None:
    t_end = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > t_end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.01)


def _collect(lidar: C1Lidar, n: int, timeout_s: float = 3.0) -> list:
    revs: list = []

    def got() -> bool:
        r = lidar.poll_scan()
        if r is not None:
            revs.append(r)
        return len(revs) >= n

    _wait(got, timeout_s, f"{n} revolutions")
    return revs


def _nearest(rev, angle_rad: float) -> float:
    i = int(np.argmin(np.abs(np.angle(np.exp(1j * (rev.angles_rad - angle_rad))))))
    return float(rev.ranges_m[i])


@pytest.fixture
def sim():
    # Asymmetric world: walls at x = 0 and 5, y = 0 and 4, one box to the front-left.
    world = room_world(5.0, 4.0, boxes=((3.5, 3.0, 0.4, 0.4),))
    with SimC1(world, pose=(2.5, 2.0, 0.0), config=SimC1Config(noise_m=0.0)) as s:
        yield s


@pytest.mark.parametrize("direction", ["cw", "ccw"])
def test_scans_arrive_at_10hz_with_the_right_geometry(direction: str) -> None:
    world = room_world(5.0, 4.0, boxes=((3.5, 3.0, 0.4, 0.4),))
    with SimC1(world, pose=(2.5, 2.0, 0.0), config=SimC1Config(noise_m=0.0, angle_direction=direction)) as s:
        lidar = C1Lidar(LidarConfig(port=s.port, angle_direction=direction))
        lidar.connect()
        try:
            assert lidar.device_info is not None and lidar.device_info.model_name == "C1M1"
            assert lidar.motor_control == "pwm" and s.motor_pwm == 660
            revs = _collect(lidar, 6)
            stamps = np.array([r.t_mono_ns for r in revs]) * 1e-9
            assert 0.07 < float(np.median(np.diff(stamps))) < 0.13
            rev = revs[-1]
            assert 480 <= len(rev.angles_rad) <= 520
            assert np.all((rev.angles_rad >= -math.pi) & (rev.angles_rad < math.pi))
            assert _nearest(rev, 0.0) == pytest.approx(2.5, abs=0.03)  # front wall
            assert _nearest(rev, math.pi) == pytest.approx(2.5, abs=0.03)  # back wall
            # The box at (3.5, 3.0) is front-LEFT: 45 degrees counter-clockwise, whatever the device direction.
            left_diag = _nearest(rev, math.atan2(1.0, 1.0))
            right_diag = _nearest(rev, -math.atan2(1.0, 1.0))
            assert left_diag < 1.3 < right_diag
            assert rev.quality.dtype == np.uint8 and int(rev.quality.max()) == 47
            assert lidar.healthy and lidar.faults == ()
        finally:
            lidar.close()
        _wait(lambda: s.scanning == "" and s.motor_pwm == 0, 1.0, "STOP and the motor off after close()")


def test_dense_mode_is_found_through_lidar_conf(sim: SimC1) -> None:
    lidar = C1Lidar(LidarConfig(port=sim.port, scan_mode="dense"))
    lidar.connect()
    try:
        assert sim.scanning == "dense"
        rev = _collect(lidar, 2)[-1]
        assert 480 <= len(rev.angles_rad) <= 520
        assert _nearest(rev, 0.0) == pytest.approx(2.5, abs=0.05)
    finally:
        lidar.close()


def test_dense_mode_missing_is_a_clear_error() -> None:
    with (
        SimC1(config=SimC1Config(offer_dense_mode=False)) as s,
        pytest.raises(DeviceError, match="scan_mode = 'standard'"),
    ):
        C1Lidar(LidarConfig(port=s.port, scan_mode="dense")).connect()


def test_health_error_refuses_to_start_and_warning_is_logged(sim: SimC1, caplog: pytest.LogCaptureFixture) -> None:
    sim.set_health(2, 0x8002)
    with pytest.raises(DeviceError, match=r"health error \(code 0x8002\)"):
        C1Lidar(LidarConfig(port=sim.port)).connect()
    sim.set_health(1, 0x0001)
    lidar = C1Lidar(LidarConfig(port=sim.port))
    lidar.connect()
    try:
        assert "health warning" in caplog.text
        assert lidar.health is not None and lidar.health.status == 1
        _collect(lidar, 1)
    finally:
        lidar.close()


def test_missing_port_and_silent_device_are_clear_errors(tmp_path) -> None:
    with pytest.raises(BusError, match="does not exist"):
        C1Lidar(LidarConfig(port=str(tmp_path / "nope"))).connect()
    import os
    import tty

    master, slave = os.openpty()
    tty.setraw(slave)
    try:
        lidar = C1Lidar(LidarConfig(port=os.ttyname(slave), connect_timeout_s=0.2))
        with pytest.raises(DeviceError, match="no answer to GET_INFO"):
            lidar.connect()
    finally:
        os.close(master)
        os.close(slave)


def test_bad_checkbits_dropped_bytes_and_garbage_are_survived(sim: SimC1) -> None:
    lidar = C1Lidar(LidarConfig(port=sim.port))
    lidar.connect()
    try:
        _collect(lidar, 1)
        before = lidar.stats()
        sim.inject_bad_checkbits(30)
        sim.inject_dropped_bytes(5)
        sim.inject_garbage(300)
        time.sleep(0.35)
        revs = _collect(lidar, 3)
        after = lidar.stats()
        assert after.skipped_bytes - before.skipped_bytes >= 250
        assert after.resyncs > before.resyncs
        rev = revs[-1]
        assert len(rev.angles_rad) >= 450
        assert _nearest(rev, 0.0) == pytest.approx(2.5, abs=0.03)
        assert lidar.healthy
    finally:
        lidar.close()


def test_stall_is_detected_and_the_scan_restarted(sim: SimC1) -> None:
    lidar = C1Lidar(LidarConfig(port=sim.port, stall_timeout_s=0.3))
    lidar.connect()
    try:
        _collect(lidar, 1)
        scans_before = sim.requests[p.Cmd.SCAN]
        sim.stall(True)  # clears on the next SCAN request, like a firmware hiccup a restart fixes
        _wait(lambda: lidar.stats().stalls >= 1, 1.5, "stall detection")
        _wait(lambda: sim.requests[p.Cmd.SCAN] > scans_before, 1.0, "the scan restart")
        _collect(lidar, 2)
        _wait(lambda: lidar.faults == (), 1.0, "stall fault to clear")
    finally:
        lidar.close()


def test_persistent_stall_stays_a_fault(sim: SimC1) -> None:
    lidar = C1Lidar(LidarConfig(port=sim.port, stall_timeout_s=0.2))
    lidar.connect()
    try:
        _collect(lidar, 1)
        sim.stall(True, clears_on_scan=False)
        _wait(lambda: any("stalled" in f for f in lidar.faults), 1.0, "stall fault")
        assert not lidar.healthy
        sim.stall(False)
        _wait(lambda: lidar.faults == (), 2.0, "recovery")
    finally:
        lidar.close()


def test_unplug_mid_stream_reconnects_after_replug(sim: SimC1) -> None:
    lidar = C1Lidar(LidarConfig(port=sim.port))
    lidar.connect()
    try:
        _collect(lidar, 1)
        sim.unplug()
        _wait(lambda: any("port" in f for f in lidar.faults), 1.0, "unplug fault")
        lidar.poll_scan()  # a revolution completed just before the unplug may still be queued
        time.sleep(0.3)
        assert lidar.poll_scan() is None
        sim.replug()
        _wait(lambda: lidar.stats().reconnects == 1, 4.0, "reconnect")
        _collect(lidar, 2)
        assert lidar.faults == ()
    finally:
        lidar.close()


def test_dtr_motor_control_on_a_port_without_modem_lines(caplog: pytest.LogCaptureFixture) -> None:
    # No motor-control bit in GET_ACC_BOARD_FLAG: the SDK drives the motor with DTR. A pty has no DTR line,
    # so the driver must say so and carry on (the simulated motor then spins by itself).
    with SimC1(config=SimC1Config(pwm_motor_control=False)) as s:
        lidar = C1Lidar(LidarConfig(port=s.port))
        lidar.connect()
        try:
            assert lidar.motor_control == "dtr"
            assert "DTR line" in caplog.text
            assert s.requests[p.Cmd.SET_MOTOR_PWM] == 0
            _collect(lidar, 2)
        finally:
            lidar.close()


def test_simulated_reset_stops_everything_and_prints_a_banner(sim: SimC1) -> None:
    import serial

    port = serial.Serial(sim.port, 460_800, timeout=0.2)
    try:
        port.write(p.encode_request(p.Cmd.SET_MOTOR_PWM, b"\x94\x02") + p.encode_request(p.Cmd.SCAN))
        _wait(lambda: sim.scanning == "standard" and sim.motor_pwm == 660, 1.0, "scan start")
        port.write(p.encode_request(p.Cmd.RESET))
        _wait(lambda: sim.scanning == "" and sim.motor_pwm == 0, 1.0, "reset")
        tail = b""
        t_end = time.monotonic() + 0.5
        while b"Ready" not in tail and time.monotonic() < t_end:
            tail += port.read(max(1, port.in_waiting))
        assert b"RP LIDAR" in tail  # the text a lidar prints after a reset; drivers must flush it
        port.reset_input_buffer()
        port.write(p.encode_request(p.Cmd.GET_HEALTH))
        time.sleep(0.05)
        answer = port.read(10)
        assert answer == p.encode_descriptor(3, 0, p.AnsType.DEVHEALTH) + p.encode_health(p.DeviceHealth(0, 0))
    finally:
        port.close()
