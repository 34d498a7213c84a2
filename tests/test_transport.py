"""Zenoh transport: real router and client sessions on loopback."""

from __future__ import annotations

import logging
import struct
import threading
import time

import numpy as np
import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.conftest import free_port, wait_for, zenoh_cfg
from tripilot.shared import keys
from tripilot.shared import messages as m
from tripilot.shared.errors import TransportError
from tripilot.shared.transport import Latest, Node, SenderClock, ZenohConfig, open_session


@pytest.fixture
def router():
    port = free_port()
    cfg = ZenohConfig(mode="peer", connect=(), listen=(f"tcp/127.0.0.1:{port}",))
    session = open_session(cfg, mode="router")
    yield port
    session.close()


def estop(node: Node, reason: str = "t") -> m.EStop:
    return m.EStop(header=node.header_stamper(m.EStop)(), reason=reason)


def test_pub_sub_latest_value_and_stamped_headers(router):
    a = Node("station", "r1", zenoh_cfg(router))
    b = Node("robot", "r1", zenoh_cfg(router))
    try:
        sub = b.latest(keys.ESTOP, m.EStop)
        pub = a.publisher(keys.ESTOP)
        time.sleep(0.3)
        for i in range(5):
            pub.put(m.EStop(header=pub.header(), reason=f"r{i}"))
        rec = wait_for(lambda: (r := sub.get()) is not None and r.msg.reason == "r4" and r, 3.0, "latest message")
        assert rec.msg.header.seq == 5 and rec.msg.header.source.startswith("station@")
        assert sub.received == 5 and rec.age_s() < 2.0
    finally:
        a.close()
        b.close()


def test_old_or_replayed_messages_are_dropped(router):
    a = Node("station", "r1", zenoh_cfg(router))
    b = Node("robot", "r1", zenoh_cfg(router))
    try:
        sub = b.latest(keys.ESTOP, m.EStop)
        pub = a.publisher(keys.ESTOP)
        time.sleep(0.3)
        h_new = pub.header()
        h_old = m.Header(
            schema=1,
            source=h_new.source,
            seq=h_new.seq - 1 if h_new.seq > 1 else 0,
            t_mono_ns=h_new.t_mono_ns,
            t_wall_ns=h_new.t_wall_ns,
            session=h_new.session,
        )
        pub.put(m.EStop(header=h_new, reason="new"))
        wait_for(lambda: sub.get() is not None, 3.0, "first message")
        pub.put(m.EStop(header=h_old, reason="old"))
        wait_for(lambda: sub.dropped_old == 1, 3.0, "replay counted as dropped")
        assert sub.get().msg.reason == "new"
    finally:
        a.close()
        b.close()


def test_bad_payloads_are_counted_and_do_not_reach_the_handler(router):
    b = Node("robot", "r1", zenoh_cfg(router))
    a = Node("rogue", "r1", zenoh_cfg(router))
    seen: list[m.EStop] = []
    try:
        b.latest(keys.ESTOP, m.EStop, on_message=lambda rec: seen.append(rec.msg))
        key = keys.ESTOP.key("r1")
        time.sleep(0.3)
        a.session.put(key, b"\x93garbage")
        a.session.put(key, m.encode(m.ModeRequest(header=m.Stamper("x")(), mode="TELEOP")))
        wait_for(lambda: b.bad_total == 2, 3.0, "two rejections")
        assert b.bad_counts == {"malformed": 1, "unexpected_type": 1}
        assert seen == []
    finally:
        a.close()
        b.close()


def test_queryable_request_reply_and_errors(router):
    b = Node("robot", "r1", zenoh_cfg(router))
    a = Node("ui", "r1", zenoh_cfg(router))
    try:
        key = keys.MODE.key("r1")
        stamp = b.header_stamper(m.ModeReply)
        b.queryable(key, m.ModeRequest, lambda req: m.ModeReply(header=stamp(), ok=True, mode="HOLD", detail=req.mode))
        time.sleep(0.3)
        reply = a.request(key, m.ModeRequest(header=a.header_stamper(m.ModeRequest)(), mode="QUERY"), m.ModeReply)
        assert reply.ok and reply.detail == "QUERY"
        with pytest.raises(TransportError, match="no answer"):
            a.request(keys.MODE.key("nobody"), None, m.ModeReply, timeout_s=0.5)
        stats = a.request(keys.STATS.key("r1", service="robot"), None, m.ServiceStats)
        assert stats.service == "robot" and stats.uptime_s > 0
    finally:
        a.close()
        b.close()


def test_liveliness_tokens_come_and_go(router):
    watcher = Node("ui", "r1", zenoh_cfg(router))
    events: list[tuple[str, str]] = []
    lock = threading.Lock()

    def on(sample) -> None:
        with lock:
            events.append((str(sample.kind), str(sample.key_expr)))

    watcher.session.liveliness().declare_subscriber(keys.alive_prefix("r1") + "/**", on, history=True)
    try:
        node = Node("station", "r1", zenoh_cfg(router))
        wait_for(lambda: any("PUT" in k and "/alive/station/" in e for k, e in events), 3.0, "station appears")
        node.close()
        wait_for(lambda: any("DELETE" in k and "/alive/station/" in e for k, e in events), 3.0, "station leaves")
    finally:
        watcher.close()


def test_ping_echo_reports_receive_time(router):
    svc = Node("robot", "r1", zenoh_cfg(router))
    bench = Node("bench", "r1", zenoh_cfg(router))
    got: list[bytes] = []
    try:
        bench.session.declare_subscriber(
            keys.PING_ECHO.key("r1", service="robot"), lambda s: got.append(s.payload.to_bytes())
        )
        time.sleep(0.3)
        t_send = time.monotonic_ns()
        bench.session.put(keys.PING.key("r1", service="robot"), struct.pack("<q", t_send))
        wait_for(lambda: got, 3.0, "echo")
        t_recv, t_sent = struct.unpack("<qq", got[0][:16])
        assert t_sent == t_send and 0 < t_recv - t_send < 1_000_000_000
    finally:
        svc.close()
        bench.close()


def test_a_client_may_start_before_its_router():
    port = free_port()
    result: dict[str, object] = {}

    def start() -> None:
        result["node"] = Node("station", "r1", zenoh_cfg(port))

    t = threading.Thread(target=start)
    t.start()
    time.sleep(1.0)
    assert t.is_alive(), "the client should still be waiting for its router"
    session = open_session(ZenohConfig(mode="peer", connect=(), listen=(f"tcp/127.0.0.1:{port}",)), mode="router")
    try:
        t.join(timeout=15)
        assert not t.is_alive() and "node" in result
    finally:
        node = result.get("node")
        if isinstance(node, Node):
            node.close()
        session.close()


def test_connect_timeout_gives_a_clear_error():
    cfg = ZenohConfig(connect=(f"tcp/127.0.0.1:{free_port()}",), connect_timeout_s=0.5)
    with pytest.raises(TransportError, match="tripilot router"):
        open_session(cfg, what="test")


def test_the_bulk_queue_and_reconnect_settings_reach_zenoh_and_a_queue_zenoh_would_panic_on_is_refused():
    """Zenoh's default bulk queue (2 batches) lost 2 % of camera frames in benchmarks/bench_recorder.py; beyond 16
    its transport asserts and the process dies at the first connection, so the config stops it first."""
    import json

    from tripilot.shared.config import load
    from tripilot.shared.errors import ConfigError
    from tripilot.shared.transport import zenoh_config

    assert json.loads(zenoh_config(ZenohConfig()).get_json("transport/link/tx/queue/size/data_low")) == 16
    cfg = load(ZenohConfig, overrides={"bulk_queue_batches": 4})
    assert json.loads(zenoh_config(cfg).get_json("transport/link/tx/queue/size/data_low")) == 4
    with pytest.raises(ConfigError, match="bulk_queue_batches"):
        load(ZenohConfig, overrides={"bulk_queue_batches": 17})
    # A dropped link is retried at a steady period, not Zenoh's 1 s -> 4 s back-off.
    retry = json.loads(zenoh_config(ZenohConfig()).get_json("connect/retry"))
    assert retry["period_init_ms"] == retry["period_max_ms"] == 250


def test_array_messages_cross_the_wire_intact(router):
    a = Node("ui", "r1", zenoh_cfg(router))
    b = Node("station", "r1", zenoh_cfg(router))
    try:
        sub = b.latest(keys.OPERATOR_INPUT, m.OperatorInput)
        pub = a.publisher(keys.OPERATOR_INPUT)
        time.sleep(0.3)
        names = tuple(f"j{i}" for i in range(12))
        q = np.linspace(-1, 1, 12)
        pub.put(
            m.OperatorInput(
                header=pub.header(),
                pedal_target_rad=m.f64([0.1, 0, 0]),
                arm_joint_names=names,
                arm_q_target_rad=m.f64(q),
                gripper_m=m.f64([0.01, 0.02]),
            )
        )
        rec = wait_for(sub.get, 3.0, "operator input")
        np.testing.assert_array_equal(rec.msg.arm_q_target_rad, q)
    finally:
        a.close()
        b.close()


def test_a_router_whose_port_is_taken_fails_at_once_and_says_why():
    import socket

    from tripilot.shared.errors import TransportError
    from tripilot.shared.transport import open_session

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        ep = f"tcp/127.0.0.1:{s.getsockname()[1]}"
        t0 = time.monotonic()
        with pytest.raises(TransportError, match="Address already in use"):
            open_session(ZenohConfig(mode="peer", connect=(), listen=(ep,)), mode="router", what="router")
        assert time.monotonic() - t0 < 5.0  # no retry loop for a listener


# --------------------------------------------------------------------------- restarted publishers, sender clocks


def test_a_restarted_publisher_with_the_same_source_name_is_accepted(router):
    """Same host name and PID (as in a container): a new session starts its own sequence."""
    a = Node("station", "r1", zenoh_cfg(router))
    b = Node("robot", "r1", zenoh_cfg(router))
    try:
        sub = b.latest(keys.ESTOP, m.EStop)
        pub = a.publisher(keys.ESTOP)
        time.sleep(0.3)
        old = m.Stamper("station@box:7", m.EStop.VERSION, session=111)
        for _ in range(500):
            old()
        pub.put(m.EStop(header=old(), reason="before restart"))  # seq 501
        wait_for(lambda: sub.received == 1, 3.0, "the old session's message")
        new = m.Stamper("station@box:7", m.EStop.VERSION, session=222)
        pub.put(m.EStop(header=new(), reason="after restart"))  # seq 1, same source name
        wait_for(lambda: (r := sub.get()) is not None and r.msg.reason == "after restart", 3.0, "the new session")
        assert sub.new_sessions == 1 and sub.dropped_old == 0
        # A late message of the replaced session does not win back.
        pub.put(m.EStop(header=old(), reason="late from the old process"))
        wait_for(lambda: sub.dropped_old == 1, 3.0, "the old session's late message dropped")
        assert sub.get().msg.reason == "after restart"
    finally:
        a.close()
        b.close()


def test_every_process_stamps_its_own_session():
    assert m.Stamper("x")().session == m.PROCESS_SESSION != 0
    code = "from tripilot.shared import messages as m; print(m.PROCESS_SESSION)"
    import subprocess
    import sys

    other = int(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout)
    assert other != m.PROCESS_SESSION


def test_sender_clock_excess_is_the_delay_beyond_the_quickest_delivery():
    clock = SenderClock()
    s = ("station@a:1", 5)
    offset = 7_000_000_000_000  # the two clocks differ by hours: never compared directly
    t = 0
    for k in range(100):  # 100 Hz with 1-3 ms of network delay
        t = k * 10_000_000
        assert clock.excess_ns(s, t, t + offset + 1_000_000 + (k % 3) * 1_000_000) <= 2_000_000
    # A 2 s stall: everything sent meanwhile arrives together when it ends.
    arrive = t + 2_010_000_000 + offset
    ages = [clock.excess_ns(s, t + j * 10_000_000, arrive) for j in range(1, 201)]
    assert ages[0] > 1_900_000_000 and ages[-1] < 20_000_000, "the first buffered ones are old, the last fresh"
    # The baseline survives a long silence (it ages by traffic, not by time).
    assert clock.excess_ns(s, t + 60_000_000_000, t + 62_000_000_000 + offset) > 1_900_000_000


def test_a_lasting_path_change_rebaselines_within_the_window():
    clock = SenderClock(window=3)
    s = ("station@a:1", 1)
    t = 0
    for k in range(100):
        t = k * 10_000_000
        clock.excess_ns(s, t, t + 1_000_000)
    # The route changes: 300 ms more, for good. Late (safe) for at most ~window seconds of traffic.
    excess = [clock.excess_ns(s, t + k * 10_000_000, t + k * 10_000_000 + 301_000_000) for k in range(1, 600)]
    assert excess[0] > 250_000_000 and excess[-1] < 1_000_000


# --------------------------------------------------------------------------- no traceback escapes a callback


_FAILURES = [RecursionError, MemoryError, KeyError, ZeroDivisionError, AssertionError, RuntimeError, OSError]


class _Sample:
    """What Zenoh hands a subscriber callback: a key and a payload."""

    def __init__(self, key: str, data: bytes) -> None:
        self.key_expr = key
        self.payload = zenoh.ZBytes(data)


@pytest.fixture(scope="module")
def fuzz_node():
    port = free_port()
    session = open_session(ZenohConfig(mode="peer", connect=(), listen=(f"tcp/127.0.0.1:{port}",)), mode="router")
    node = Node("robot", "fz", zenoh_cfg(port))
    yield node
    node.close()
    session.close()


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(payload=st.binary(max_size=512), nested=st.integers(0, 3000), failure=st.sampled_from(_FAILURES))
def test_fuzz_subscriber_callbacks_never_raise(fuzz_node, payload, nested, failure):
    """Random bytes, nesting bombs, and handlers that raise any exception: counted, never a traceback per message."""
    node = fuzz_node

    def handler(_rec):
        raise failure("handler bug")

    sub = Latest(node, keys.ESTOP, keys.ESTOP.key("fz"), m.EStop, on_message=handler)
    bomb = b"\x94\xa2TP\xa5EStop\x01" + b"\x91" * nested + b"\xc0"
    good = m.encode(m.EStop(header=m.Stamper("t", session=nested + 1)(), reason="x"))
    for data in (payload, bomb, good):
        sub._handle(_Sample(sub.key, data))  # must not raise
    sub.undeclare()
    assert node.handler_errors.get(sub.key, 0) >= 1


def test_handler_failures_are_logged_once_per_kind_and_counted(router, caplog):
    node = Node("robot", "lg", zenoh_cfg(router))
    try:
        calls = []

        def handler(rec):
            calls.append(rec)
            raise ZeroDivisionError("bug")

        sub = node.latest(keys.ESTOP, m.EStop, on_message=handler)
        stamp = m.Stamper("t")
        with caplog.at_level("DEBUG"):
            for _ in range(200):
                sub._handle(_Sample(sub.key, m.encode(m.EStop(header=stamp(), reason="x"))))
                sub._handle(_Sample(sub.key, b"\x94\xa2TP\xa5EStop\x01" + b"\x91" * 2000 + b"\xc0"))
        tracebacks = [r for r in caplog.records if r.exc_info]
        warnings = [r for r in caplog.records if r.levelname in ("WARNING", "ERROR")]
        assert len(calls) == 200 and node.handler_errors[sub.key] == 200
        assert node.bad_counts == {"malformed": 200}
        assert len(tracebacks) == 1 and len(warnings) == 2, [r.getMessage() for r in warnings]
        assert node.stats().counters["handler_errors"] == 200
    finally:
        node.close()


def test_a_queryable_answers_hostile_requests_with_an_error_not_a_traceback(router, caplog):
    b = Node("robot", "qz", zenoh_cfg(router))
    a = Node("rogue", "qz", zenoh_cfg(router))
    try:
        key = keys.MODE.key("qz")
        stamp = b.header_stamper(m.ModeReply)
        b.queryable(key, m.ModeRequest, lambda req: m.ModeReply(header=stamp(), ok=True, mode="HOLD", detail=""))
        time.sleep(0.3)
        with caplog.at_level("WARNING"):
            for data in (b"\x94\xa2TP\xabModeRequest\x01" + b"\x91" * 3000 + b"\xc0", b"\xc1\xc1", b""):
                replies = list(a.session.get(key, payload=data, timeout=2.0))
                assert replies and all(r.err is not None for r in replies)
        assert b.bad_total == 3
        assert not [r for r in caplog.records if r.exc_info]
    finally:
        a.close()
        b.close()


def _lines(caplog: pytest.LogCaptureFixture, text: str) -> list[str]:
    return [r.getMessage() for r in caplog.records if text in r.getMessage()]


def test_a_robot_id_mismatch_is_said_within_seconds_naming_the_ids_seen(router, caplog):
    """`--robot-id lab2` on the station against a robot on lab1: both say so, with the ids they do see."""
    caplog.set_level(logging.INFO, logger="tripilot.shared.presence")
    t0 = time.monotonic()
    station = Node("station", "lab2", zenoh_cfg(router))
    robot = Node("robot", "lab1", zenoh_cfg(router))
    try:
        wait_for(lambda: _lines(caplog, "station: no robot under robot id 'lab2'"), 15.0, "the station's warning")
        wait_for(lambda: _lines(caplog, "robot: no station under robot id 'lab1'"), 15.0, "the robot's warning")
        assert time.monotonic() - t0 < 15.0
        (said,) = _lines(caplog, "station: no robot under robot id 'lab2'")
        assert "robot id 'lab1' (robot)" in said and "check --robot-id" in said
        assert "robot id 'lab2' (station)" in _lines(caplog, "robot: no station under robot id 'lab1'")[0]
        assert station.presence.missing() == ("robot",) and robot.presence.missing() == ("station",)
        # A station on the right id is seen at once, and nothing more is said about it.
        match = Node("station", "lab1", zenoh_cfg(router))
        try:
            wait_for(lambda: not robot.presence.missing(), 5.0, "the robot sees its station")
            assert _lines(caplog, "robot: station (robot id lab1) up")
        finally:
            match.close()
        wait_for(lambda: _lines(caplog, "robot: station (robot id lab1) gone"), 5.0, "the station leaving")
    finally:
        robot.close()
        station.close()


def test_losing_and_regaining_the_router_is_one_line_each(caplog):
    """The robot and the station each say when the router goes and when it is back, once per transition."""
    caplog.set_level(logging.INFO, logger="tripilot.shared.presence")
    port = free_port()
    rcfg = ZenohConfig(mode="peer", connect=(), listen=(f"tcp/127.0.0.1:{port}",))
    router_session = open_session(rcfg, mode="router")
    nodes = [Node(name, "lab1", zenoh_cfg(port)) for name in ("robot", "station")]
    try:
        assert all(n.presence.router_up for n in nodes)
        router_session.close()
        wait_for(lambda: not any(n.presence.router_up for n in nodes), 10.0, "both notice the router is gone")
        for name in ("robot", "station"):
            wait_for(lambda name=name: _lines(caplog, f"{name}: lost the router"), 5.0, f"{name} says so")
        router_session = open_session(rcfg, mode="router")
        wait_for(lambda: all(n.presence.router_up for n in nodes), 30.0, "both reach the new router")
        for name in ("robot", "station"):
            wait_for(lambda name=name: _lines(caplog, f"{name}: router back after"), 5.0, f"{name} says it is back")
            assert len(_lines(caplog, f"{name}: lost the router")) == 1
            assert len(_lines(caplog, f"{name}: router back after")) == 1
        assert [n.presence.router_losses for n in nodes] == [1, 1]
    finally:
        for n in nodes:
            n.close()
        router_session.close()
