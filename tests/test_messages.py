"""Messages: round trips, and every way a payload can be bad is rejected with one error type."""

from __future__ import annotations

import math

import msgspec
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tripilot.shared import messages as m
from tripilot.shared.errors import MESSAGE_ERROR_KINDS, MessageError

NAMES = tuple(f"{s}_joint{i}" for s in ("left", "right") for i in range(1, 7))
GRIPPERS = ("left_gripper", "right_gripper")


def command(q=None, **kw) -> m.WholeBodyCommand:
    q = np.zeros(12) if q is None else q
    fields = dict(
        header=m.Stamper("test", m.WholeBodyCommand.VERSION)(),
        base_twist=m.Twist2D(vx_mps=0.3),
        base_twist_pedal=m.Twist2D(vx_mps=0.25),
        base_twist_intent=m.Twist2D(vx_mps=0.05),
        arm_joint_names=NAMES,
        arm_q_rad=m.f64(q),
        arm_dq_radps=m.f64(np.zeros(12)),
        gripper_names=GRIPPERS,
        gripper_m=m.f64([0.05, 0.02]),
    )
    fields.update(kw)
    return m.WholeBodyCommand(**fields)


def test_command_round_trip_keeps_every_field():
    cmd = command(np.linspace(-1, 1, 12))
    out = m.decode(m.encode(cmd), expect=m.WholeBodyCommand)
    assert out.header == cmd.header
    assert out.base_twist == cmd.base_twist
    np.testing.assert_array_equal(out.arm_q_rad, cmd.arm_q_rad)
    assert out.arm_joint_names == NAMES
    assert not out.arm_q_rad.flags.writeable, "decoded arrays must be read-only"


def test_header_carries_schema_source_seq_and_both_clocks():
    stamp = m.Stamper("station@host:1")
    h1, h2 = stamp(), stamp()
    assert (h1.schema, h1.source) == (1, "station@host:1")
    assert h2.seq == h1.seq + 1
    assert h2.t_mono_ns >= h1.t_mono_ns and h1.t_wall_ns > 1_600_000_000 * 10**9


def test_arrays_travel_as_dtype_shape_bytes():
    cmd = command()
    env = msgspec.msgpack.decode(m.encode(cmd))
    arr = env[3]["arm_q_rad"]
    assert set(arr) == {"dtype", "shape", "data"}
    assert arr["dtype"] == "<f8" and arr["shape"] == [12] and len(arr["data"]) == 96


def test_camera_frame_carries_encoded_bytes_not_an_array():
    frame = m.CameraFrame(
        header=m.Stamper("r")(),
        camera="head",
        stream="color",
        encoding="jpeg",
        width=4,
        height=2,
        fx_px=1.0,
        fy_px=1.0,
        cx_px=2.0,
        cy_px=1.0,
        T_base_camera=m.f64(np.eye(4)),
        data=b"\xff\xd8jpegbytes",
    )
    env = msgspec.msgpack.decode(m.encode(frame))
    assert isinstance(env[3]["data"], bytes)
    assert m.decode(m.encode(frame)).data == frame.data


def test_every_registered_type_round_trips_a_minimal_instance():
    # Build one instance per type from the test helpers below; a new type without one fails here.
    built = {type(x).TYPE for x in examples()}
    assert built == set(m.message_types()), f"add an example for {set(m.message_types()) - built}"
    for msg in examples():
        data = m.encode(msg)
        again = m.decode(data)
        assert type(again) is type(msg)
        assert m.encode(again) == data, f"{msg.TYPE} does not survive a round trip unchanged"


def examples() -> list[m.Message]:
    h = m.Stamper("t")
    z12, z3 = m.f64(np.zeros(12)), m.f64(np.zeros(3))
    box = m.Box2D(x_min_m=-0.4, x_max_m=0.4, y_min_m=-0.25, y_max_m=0.25)
    return [
        command(),
        command(arm_energy_in_j=m.f64(np.full(12, 0.5)), arm_energy_out_j=m.f64(np.full(12, 0.25))),
        m.RobotState(
            header=m.Stamper("t", m.RobotState.VERSION)(),
            backend="mujoco",
            mode="HOLD",
            hold_reason="startup",
            watchdog_tripped=False,
            watchdog_events=0,
            watchdog_trip_age_ms=-1.0,
            command_age_ms=-1.0,
            last_command_seq=0,
            arm_joint_names=NAMES,
            arm_q_rad=z12,
            arm_dq_radps=z12,
            arm_tau_nm=z12,
            arm_q_target_rad=z12,
            gripper_names=GRIPPERS,
            gripper_m=m.f64([0, 0]),
            gripper_effort_nm=m.f64([0, 0]),
            base_pose=m.Pose2D(),
            base_twist=m.Twist2D(),
            base_twist_applied=m.Twist2D(),
            clamps=m.ClampCounters(),
        ),
        m.LidarScan(
            header=h(),
            angles_rad=np.zeros(5, np.float32),
            ranges_m=np.ones(5, np.float32),
            quality=np.zeros(5, np.uint8),
            mount=m.Pose2D(x_m=0.3),
            range_min_m=0.05,
            range_max_m=12.0,
        ),
        m.ClearanceProfile(
            header=h(),
            scan_seq=1,
            scan_t_mono_ns=5,
            clearance_m=np.ones(360, np.float32),
            max_range_m=4.0,
            footprint=box,
            carried_box=None,
        ),
        m.CameraFrame(
            header=h(),
            camera="head",
            stream="depth",
            encoding="zlib-u16-mm",
            width=2,
            height=2,
            fx_px=1.0,
            fy_px=1.0,
            cx_px=1.0,
            cy_px=1.0,
            T_base_camera=m.f64(np.eye(4)),
            data=b"x",
        ),
        m.PedalCue(
            header=h(),
            enabled=True,
            stale=False,
            form="threshold",
            direction_rad=0.0,
            clearance_m=1.0,
            weight_raw=0.0,
            weight_filtered=0.0,
            spring_centre_rad=z3,
            resistance_nm=z3,
            guidance_nm=z3,
            pedal_q_rad=z3,
        ),
        m.ArmCue(
            header=m.Stamper("t", m.ArmCue.VERSION)(),
            enabled=True,
            stale=False,
            arm_joint_names=NAMES,
            tau_ff_nm=z12,
            tau_residual_nm=z12,
            gravity_leader_nm=z12,
            clamped=np.zeros(12, bool),
        ),
        m.GuidanceCue(
            header=h(),
            enabled=True,
            stale=False,
            arms=("left", "right"),
            manipulability=m.f64([0, 0]),
            m_hat=m.f64([0, 0]),
            ee_pos_m=m.f64(np.zeros((2, 3))),
            stretched=np.zeros(2, bool),
            active=np.zeros(2, bool),
            v_guide=m.f64(np.zeros((2, 3))),
            base_twist_intent=m.Twist2D(),
        ),
        m.CueStatus(
            header=h(),
            inputs=("lidar",),
            stale=np.zeros(1, bool),
            age_ms=m.f64([1]),
            budget_ms=m.f64([300]),
            stale_events=np.zeros(1, np.int32),
            channels_enabled=("pedal",),
        ),
        m.ModeRequest(header=h(), mode="TELEOP"),
        m.ModeReply(header=h(), ok=True, mode="TELEOP"),
        m.EStop(header=h(), reason="test"),
        m.CarryRequest(header=h(), box=box),
        m.TaskRequest(header=h(), action="reset", seed=7),
        m.TaskReply(
            header=h(), ok=True, task="cube_transfer", reward=2, cube_pose=m.Pose2D(x_m=0.6, y_m=-0.2), cube_z_m=0.77
        ),
        m.ChannelsRequest(header=h(), pedal=False),
        m.ChannelsReply(header=h(), pedal=False, force=True, guidance=True),
        m.OperatorInput(
            header=h(), pedal_target_rad=z3, arm_joint_names=NAMES, arm_q_target_rad=z12, gripper_m=m.f64([0.07, 0.07])
        ),
        m.ServiceStats(
            header=h(),
            service="robot",
            uptime_s=1.0,
            loops=(),
            bad_messages={},
            counters={"a": 1.0},
            latencies_ms={"x": (1.0, 2.0, 3.0, 4)},
        ),
        m.ClockReply(header=h(), service="robot", host="h", recv_mono_ns=5, recv_wall_ns=6, reply_mono_ns=7),
        m.ActionChunk(
            header=h(),
            obs_t_mono_ns=1,
            obs_state_seq=1,
            dt_ms=20.0,
            action_names=("vx", "vy", "wz"),
            actions=m.f64(np.zeros((2, 3))),
        ),
        m.RecorderRequest(header=h(), action="tlx", tlx=dict.fromkeys(m.TLX_SUBSCALES, 50.0)),
        m.RecorderStatus(
            header=h(),
            ok=True,
            detail="idle",
            state="idle",
            dataset="d",
            episode=-1,
            elapsed_s=0.0,
            reset_remaining_s=0.0,
            episodes_saved=1,
            task="t",
            condition="full",
            streams={"state": 3},
            last=m.EpisodeSummary(
                index=0,
                path="p",
                status="complete",
                duration_s=1.0,
                tuples=50,
                condition="full",
                success=None,
                below_rate=False,
                achieved_hz=50.0,
                dropped={"state": 0},
                late_tuples=0,
                gaps=0,
                close_ms=10.0,
            ),
        ),
    ]


def kind_of(payload: bytes, expect=None) -> str:
    with pytest.raises(MessageError) as info:
        m.decode(payload, expect=expect)
    assert info.value.kind in MESSAGE_ERROR_KINDS
    return info.value.kind


def test_truncated_payload_is_malformed():
    data = m.encode(command())
    for cut in (1, 5, len(data) // 2, len(data) - 1):
        assert kind_of(data[:cut]) == "malformed"


def test_unknown_type_and_wrong_version_and_bad_magic():
    body = msgspec.msgpack.decode(m.encode(command()))[3]
    assert kind_of(msgspec.msgpack.encode(["TP", "Teleport", 1, body])) == "unknown_type"
    assert kind_of(msgspec.msgpack.encode(["TP", "WholeBodyCommand", 99, body])) == "wrong_version"
    assert kind_of(msgspec.msgpack.encode(["XX", "WholeBodyCommand", 1, body])) == "malformed"


def test_oversized_payloads_are_rejected_before_decoding():
    assert kind_of(b"\x00" * (m.MAX_PAYLOAD_BYTES + 1)) == "oversized"
    body = msgspec.msgpack.decode(m.encode(command()))[3]
    body["arm_joint_names"] = ["x" * 400] * 12
    assert kind_of(msgspec.msgpack.encode(["TP", "WholeBodyCommand", 1, body])) == "oversized"


def test_wrong_type_for_key_is_unexpected():
    assert kind_of(m.encode(command()), expect=m.RobotState) == "unexpected_type"


@pytest.mark.parametrize(
    "mutate",
    [
        lambda b: b["base_twist"].__setitem__("vx_mps", math.nan),
        lambda b: b["base_twist"].__setitem__("vx_mps", math.inf),
        lambda b: b["arm_q_rad"].__setitem__("data", np.full(12, np.nan).tobytes()),
        lambda b: b["arm_q_rad"].__setitem__("shape", [11]),
        lambda b: b["arm_q_rad"].__setitem__("dtype", "O"),
        lambda b: b["arm_q_rad"].__setitem__("dtype", ">f8"),
        lambda b: b.__setitem__("arm_joint_names", ["a"] * 11),
        lambda b: b.__setitem__("teleop", "yes"),
        lambda b: b.__setitem__("extra_field", 1),
        lambda b: b.pop("gripper_m"),
        lambda b: b["header"].__setitem__("schema", 7),
        lambda b: b["header"].__setitem__("seq", -5),
        lambda b: b["header"].__setitem__("t_mono_ns", -1),
        lambda b: b["header"].__setitem__("source", "x" * 300),
    ],
    ids=[
        "nan",
        "inf",
        "nan-array",
        "shape-mismatch",
        "object-dtype",
        "big-endian",
        "names-mismatch",
        "bad-bool",
        "unknown-field",
        "missing-field",
        "header-schema",
        "negative-seq",
        "negative-clock",
        "huge-source",
    ],
)
def test_invalid_fields_are_rejected(mutate):
    body = msgspec.msgpack.decode(m.encode(command()))[3]
    mutate(body)
    assert kind_of(msgspec.msgpack.encode(["TP", "WholeBodyCommand", 1, body])) in ("invalid", "wrong_version")


def test_non_finite_values_cannot_even_be_constructed():
    with pytest.raises(ValueError):
        m.Twist2D(vx_mps=float("nan"))


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=2048))
def test_fuzz_random_bytes_never_escape_as_another_exception(data):
    try:
        m.decode(data)
    except MessageError as exc:
        assert exc.kind in MESSAGE_ERROR_KINDS


@settings(max_examples=300, deadline=None)
@given(st.integers(min_value=0, max_value=10_000), st.integers(min_value=0, max_value=255))
def test_fuzz_single_byte_corruption_of_a_valid_command(pos, value):
    data = bytearray(m.encode(command(np.linspace(0, 1, 12))))
    data[pos % len(data)] = value
    try:
        out = m.decode(bytes(data))
    except MessageError as exc:
        assert exc.kind in MESSAGE_ERROR_KINDS
    else:
        # A corruption that still decodes must still be a fully valid message.
        assert isinstance(out, m.Message)
        for name in out.__struct_fields__:
            v = getattr(out, name)
            if isinstance(v, np.ndarray) and v.dtype.kind == "f":
                assert np.isfinite(v).all()


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(allow_nan=False, allow_infinity=False, width=64), min_size=12, max_size=12))
def test_fuzz_round_trip_of_arbitrary_finite_joint_vectors(values):
    cmd = command(np.array(values))
    np.testing.assert_array_equal(m.decode(m.encode(cmd)).arm_q_rad, cmd.arm_q_rad)


# --------------------------------------------------------------------------- hostile nesting and every exception type


def _envelope(type_name: str, body: object) -> bytes:
    return msgspec.msgpack.encode(["TP", type_name, m.message_types()[type_name].VERSION, body])


def _nest(depth: int, inner: object = None) -> object:
    x = inner
    for _ in range(depth):
        x = [x]
    return x


@pytest.mark.parametrize("depth", [20, 1_000, 5_000])
def test_a_nesting_bomb_is_a_counted_malformed_message_not_a_recursion_error(depth):
    # About 1 KB of nested arrays: msgspec gives up at the interpreter's recursion limit.
    bomb = b"\x94\xa2TP\xb0WholeBodyCommand\x01" + b"\x91" * depth + b"\xc0"
    assert kind_of(bomb) in ("malformed", "invalid")
    body = msgspec.msgpack.decode(m.encode(command()))[3]
    body["arm_q_rad"] = {"dtype": "<f8", "shape": _nest(min(depth, 400)), "data": b""}
    assert kind_of(_envelope("WholeBodyCommand", body)) in ("malformed", "invalid")


_msgpack_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(min_value=-(1 << 63), max_value=(1 << 64) - 1)
    | st.floats()
    | st.text(max_size=20)
    | st.binary(max_size=64),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=12), children, max_size=4),
    max_leaves=30,
)


@settings(max_examples=400, deadline=None)
@given(
    name=st.sampled_from(sorted(m.message_types())),
    field_index=st.integers(min_value=0, max_value=64),
    value=_msgpack_values,
    depth=st.integers(min_value=0, max_value=1500),
)
def test_fuzz_every_registered_type_with_arbitrary_field_values(name, field_index, value, depth):
    """Any value (deeply nested or not) in any field of any type: a valid message or a MessageError, nothing else."""
    example = next(x for x in examples() if name == x.TYPE)
    body = msgspec.msgpack.decode(m.encode(example))[3]
    fields = sorted(body)
    body[fields[field_index % len(fields)]] = _nest(depth % 50 if depth < 1400 else depth, value)
    try:
        out = m.decode(_envelope(name, body))
    except MessageError as exc:
        assert exc.kind in MESSAGE_ERROR_KINDS
    else:
        assert name == type(out).TYPE


_EXCEPTIONS = [
    RecursionError,
    MemoryError,
    OverflowError,
    KeyError,
    IndexError,
    AttributeError,
    UnicodeDecodeError("utf-8", b"\xff", 0, 1, "bad"),
    ZeroDivisionError,
    AssertionError,
    RuntimeError,
    msgspec.DecodeError,
    msgspec.ValidationError,
    TypeError,
    ValueError,
]


@pytest.mark.parametrize(
    "exc", _EXCEPTIONS, ids=lambda e: type(e).__name__ if isinstance(e, BaseException) else e.__name__
)
def test_any_exception_inside_the_decoder_becomes_a_message_error(monkeypatch, exc):
    def explode(_payload, _expect):
        raise exc

    monkeypatch.setattr(m, "_decode", explode)
    with pytest.raises(MessageError) as info:
        m.decode(m.encode(command()))
    assert info.value.kind in MESSAGE_ERROR_KINDS


def test_a_nasa_tlx_needs_all_six_ratings_in_range():
    h = m.Stamper("t")
    with pytest.raises(ValueError, match="subscales"):
        m.RecorderRequest(header=h(), action="tlx", tlx={"mental": 10.0})
    with pytest.raises(ValueError, match="between 0 and 100"):
        m.RecorderRequest(header=h(), action="tlx", tlx=dict.fromkeys(m.TLX_SUBSCALES, 101.0))


def test_a_build_reads_the_older_versions_it_lists_and_refuses_newer_ones():
    """WholeBodyCommand v2 added only fields with defaults: a v1 payload (a station not yet updated) still decodes."""
    body = msgspec.msgpack.decode(m.encode(command()))[3]
    body["header"]["schema"] = 1
    for k in ("arm_energy_in_j", "arm_energy_out_j"):
        body.pop(k, None)
    old = msgspec.msgpack.encode(["TP", "WholeBodyCommand", 1, body])
    got = m.decode(old, expect=m.WholeBodyCommand)
    assert got.header.schema == 1 and got.arm_energy_in_j is None
    body["header"]["schema"] = 3
    with pytest.raises(MessageError, match="speaks v1, v2") as exc:
        m.decode(msgspec.msgpack.encode(["TP", "WholeBodyCommand", 3, body]))
    assert exc.value.kind == "wrong_version"


def test_a_port_energy_is_per_joint_cumulative_and_comes_in_pairs():
    e = m.f64(np.zeros(12))
    with pytest.raises(ValueError, match="come together"):
        command(arm_energy_in_j=e)
    with pytest.raises(ValueError, match="negative"):
        command(arm_energy_in_j=m.f64(np.full(12, -1.0)), arm_energy_out_j=e)
    with pytest.raises(ValueError, match="shape"):
        command(arm_energy_in_j=m.f64(np.zeros(6)), arm_energy_out_j=m.f64(np.zeros(6)))
