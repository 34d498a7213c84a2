"""Mutual TLS and access control: a rogue on the same network can do none of what the review's outsider did.

Router (TLS + ACL), MuJoCo robot and station run as real processes on loopback, every link over ``tls/``.
A rogue holds a certificate from the same CA with another common name; a second one has no certificate.
The negative controls at the end send the very same forged payloads with the station's identity and see
them work, so what stops the rogue is the access control, not a malformed attack.
"""

from __future__ import annotations

import datetime as dt
import json
import stat
import time
import uuid
from pathlib import Path

import msgspec
import numpy as np
import pytest
import zenoh

from tests.conftest import Proc, free_port, wait_for
from tripilot.services import certs
from tripilot.shared import acl, keys
from tripilot.shared import messages as m
from tripilot.shared.errors import ConfigError, TransportError
from tripilot.shared.transport import Node, TlsConfig, ZenohConfig, open_session

IDENTITIES = ("router", "robot", "station", "ui", "rogue")


@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("pki")
    names = [certs.Identity("router", ("127.0.0.1", "localhost"))] + [certs.Identity(n) for n in IDENTITIES[1:]]
    certs.create(out, names)
    return out


def tls(pki: Path, name: str) -> TlsConfig:
    return TlsConfig(
        root_ca=str(pki / "ca.pem"), certificate=str(pki / f"{name}.pem"), private_key=str(pki / f"{name}.key")
    )


def tls_args(pki: Path, name: str) -> list[str]:
    t = tls(pki, name)
    return [f"--set=zenoh.tls.root_ca={t.root_ca}", f"--set=zenoh.tls.certificate={t.certificate}",
            f"--set=zenoh.tls.private_key={t.private_key}"]  # fmt: skip


def client(pki: Path, name: str, port: int) -> ZenohConfig:
    return ZenohConfig(connect=(f"tls/127.0.0.1:{port}",), tls=tls(pki, name), connect_timeout_s=90.0)


# --------------------------------------------------------------------------- certificates


def test_certs_make_a_ca_and_identities_with_private_keys_and_sane_lifetimes(tmp_path: Path) -> None:
    from cryptography import x509
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    out = tmp_path / "c"
    certs.create(out, [certs.Identity.parse("router=router.lab,10.0.0.2"), certs.Identity.parse("station")])
    for name in ("ca", "router", "station"):
        assert stat.S_IMODE((out / f"{name}.key").stat().st_mode) == 0o600, f"{name}.key must be owner-only"
    ca = x509.load_pem_x509_certificate((out / "ca.pem").read_bytes())
    router = x509.load_pem_x509_certificate((out / "router.pem").read_bytes())
    assert router.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == "router"
    sans = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "router.lab" in sans.get_values_for_type(x509.DNSName)
    assert [str(a) for a in sans.get_values_for_type(x509.IPAddress)] == ["10.0.0.2"]
    router.verify_directly_issued_by(ca)  # raises if the CA did not sign it
    life = router.not_valid_after_utc - router.not_valid_before_utc
    assert dt.timedelta(days=360) < life < dt.timedelta(days=400)
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    assert isinstance(router.public_key(), ec.EllipticCurvePublicKey)
    # Adding an identity later reuses the CA; re-issuing an existing one needs --force.
    certs.create(out, [certs.Identity("ui")])
    ui = x509.load_pem_x509_certificate((out / "ui.pem").read_bytes())
    ui.verify_directly_issued_by(ca)
    with pytest.raises(ConfigError, match="--force"):
        certs.create(out, [certs.Identity("ui")])


def test_a_tls_endpoint_without_certificates_is_a_config_error_and_a_readable_key_is_refused(pki: Path) -> None:
    from tripilot.shared import config as config_mod

    with pytest.raises(ConfigError, match="tripilot certs"):
        config_mod.load(ZenohConfig, overrides={"connect": ["tls/127.0.0.1:7447"]})
    from tripilot.services.router import RouterServiceConfig

    with pytest.raises(ConfigError, match="must be tls/ or quic/"):  # identities come only from certificates
        config_mod.load(RouterServiceConfig, overrides={"access_control.enabled": True})
    loose = pki / "loose.key"
    loose.write_bytes((pki / "ui.key").read_bytes())
    loose.chmod(0o644)
    with pytest.raises(ConfigError, match="chmod 600"):
        config_mod.load(
            ZenohConfig,
            overrides={"tls.root_ca": str(pki / "ca.pem"), "tls.certificate": str(pki / "ui.pem"),
                       "tls.private_key": str(loose)},
        )  # fmt: skip


def test_each_service_names_its_link_security_and_flags_plain_tcp_leaving_the_host(pki: Path) -> None:
    local = ZenohConfig(connect=("tcp/127.0.0.1:7447",))
    assert local.security().startswith("plain TCP") and not local.exposed_plain()
    lan = ZenohConfig(connect=("tcp/10.0.0.2:7447",))
    assert lan.exposed_plain() == ["tcp/10.0.0.2:7447"]
    secure = ZenohConfig(connect=("tls/router.lab:7447",), tls=tls(pki, "robot"))
    assert secure.security().startswith("TLS with mutual authentication") and not secure.exposed_plain()
    mixed = ZenohConfig(connect=("tls/router.lab:7447",), listen=("tcp/0.0.0.0:7448",), tls=tls(pki, "robot"))
    assert mixed.security().startswith("mixed") and mixed.exposed_plain() == ["tcp/0.0.0.0:7448"]


# --------------------------------------------------------------------------- the rules


def test_every_key_has_an_owner_and_only_the_owner_may_write_it() -> None:
    rules = acl.acl_json(acl.AccessControlConfig(enabled=True), "lab1")
    assert rules["default_permission"] == "deny"
    for spec in keys.ALL:
        _kind, roles, _ = acl.writer_roles(spec)
        assert roles, f"key {spec.name}: publisher {spec.publisher!r} names no role of {acl.ROLES}"
    by_id = {r["id"]: r for r in rules["rules"]}
    assert by_id["station-put"]["key_exprs"].count("tripilot/lab1/station/command") == 1
    for role in ("robot", "ui", "recorder", "policy"):
        assert "tripilot/lab1/station/command" not in by_id.get(f"{role}-put", {"key_exprs": []})["key_exprs"]
    assert "tripilot/lab1/robot/state" in by_id["robot-put"]["key_exprs"]
    assert "tripilot/lab1/robot/mode" in by_id["station-query"]["key_exprs"]
    assert "tripilot/lab1/robot/mode" not in by_id.get("recorder-query", {"key_exprs": []})["key_exprs"]
    assert "tripilot/lab1/station/channels" not in by_id["station-query"]["key_exprs"]
    json.dumps(rules)  # it goes into the Zenoh config as JSON


# --------------------------------------------------------------------------- the attack, on a running system


def _forged_command(source: str, seq: int, vx: float, arm_q: np.ndarray | None = None) -> m.WholeBodyCommand:
    from tripilot.shared import description as desc

    q = m.f64(np.zeros(12) if arm_q is None else arm_q)
    return m.WholeBodyCommand(
        header=m.Header(
            schema=m.WholeBodyCommand.VERSION,
            source=source,
            seq=seq,
            t_mono_ns=time.monotonic_ns(),
            t_wall_ns=time.time_ns(),
        ),
        base_twist=m.Twist2D(vx_mps=vx),
        base_twist_pedal=m.Twist2D(vx_mps=vx),
        base_twist_intent=m.Twist2D(),
        arm_joint_names=desc.ARM_JOINT_NAMES,
        arm_q_rad=q,
        arm_dq_radps=m.f64(np.zeros(12)),
        gripper_names=desc.GRIPPER_NAMES,
        gripper_m=m.f64([0.03, 0.03]),
        teleop=vx != 0.0,
    )


def _drive(session: zenoh.Session, key: str, seconds: float, state, source: str = "rogue@x:1") -> float:
    """Full-speed forward commands at 400 Hz, each with the next sequence number (as a real sender would),
    arms at their measured pose (so a watchdog hold on a loaded host resumes); returns the largest base
    speed the robot reported applying meanwhile."""
    t_end = time.monotonic() + seconds
    seq = int(time.monotonic_ns() // 1000)  # above any earlier run of this source
    arm_q = state.get().msg.arm_q_rad
    applied = 0.0
    while time.monotonic() < t_end:
        seq += 1
        session.put(key, m.encode(_forged_command(source, seq, 1.0, arm_q)))
        applied = max(applied, abs(state.get().msg.base_twist_applied.vx_mps))
        time.sleep(0.0025)
    return applied


@pytest.mark.slow
def test_a_rogue_with_another_identity_or_none_can_neither_drive_reset_lock_nor_forge(pki: Path, procs) -> None:
    rid = f"s{uuid.uuid4().hex[:8]}"
    port = free_port()
    ep = f"tls/127.0.0.1:{port}"
    common = ["--robot-id", rid, "--connect", ep]
    router = Proc(
        "router-acl",
        ["router", "--robot-id", rid, "--listen", ep, "--set=access_control.enabled=true",
         "--set=access_control.router=[]", *tls_args(pki, "router")],
    )  # fmt: skip
    procs.append(router)
    procs.append(
        Proc("robot-acl", ["robot", *common, "--scene", "empty", "--set=mujoco.cameras_enabled=false",
                           *tls_args(pki, "robot")])
    )  # fmt: skip
    station = Proc("station-acl", ["station", *common, "--set=operator_source=none", *tls_args(pki, "station")])
    procs.append(station)

    ui = Node("ui", rid, client(pki, "ui", port))  # an authorised observer (and the dashboard's identity)
    rogue = open_session(client(pki, "rogue", port), what="rogue")
    ear = open_session(client(pki, "rogue", port), what="rogue listener")
    try:
        state = ui.latest(keys.ROBOT_STATE, m.RobotState)
        command = ui.latest(keys.COMMAND, m.WholeBodyCommand)
        arm_cue = ui.latest(keys.ARM_CUE, m.ArmCue)
        wait_for(lambda: (s := state.get()) and s.msg.mode == "TELEOP" and command.get(), 120, "station engaged")
        wait_for(arm_cue.get, 30, "the station's arm cues")
        assert "link security: TLS with mutual authentication" in router.output()
        assert "access control on (default deny)" in router.output()

        # The rogue sees nothing: no presence, no stats, no samples (a second rogue session listens, so
        # the rogue's own puts, which Zenoh delivers inside the publishing session, do not count).
        seen: list[str] = []
        ear.declare_subscriber(f"tripilot/{rid}/**", lambda s: seen.append(str(s.key_expr)))
        assert not [r for r in rogue.liveliness().get(f"tripilot/{rid}/alive/**", timeout=1.0) if r.ok]
        assert not [r for r in rogue.get(keys.STATS.key(rid, service="robot"), timeout=1.0) if r.ok]
        assert [r for r in ui.session.liveliness().get(f"tripilot/{rid}/alive/**", timeout=2.0) if r.ok]
        assert ui.request(keys.STATS.key(rid, service="robot"), None, m.ServiceStats).service == "robot"

        # 1. Drive: a stream of full-speed commands (its own source name) while the station commands rest.
        x0 = state.get().msg.base_pose.x_m
        applied = _drive(rogue, keys.COMMAND.key(rid), 2.0, state)
        time.sleep(0.3)
        assert applied < 1e-3, f"the robot applied the rogue's commands ({applied:.3f} m/s)"
        assert abs(state.get().msg.base_pose.x_m - x0) < 0.01, "the rogue's commands moved the base"

        # 2. Lock in HOLD: the station's own source name with a huge sequence number, once.
        station_src = command.get().msg.header.source
        lock = m.encode(_forged_command(station_src, 2**62, 0.0))
        rogue.put(keys.COMMAND.key(rid), lock)
        seq_before = state.get().msg.last_command_seq
        time.sleep(1.0)
        st = state.get().msg
        # (the mode may show a watchdog HOLD on a loaded host; what the attack would stop is the counting)
        assert seq_before < st.last_command_seq < 2**62, "the station's commands stopped counting"

        # 3. Forge a RobotState whose efforts would be rendered into the operator's leader arms.
        genuine = state.get().msg

        def forge_states(session: zenoh.Session, seconds: float, until: float = float("inf")) -> list[float]:
            """Forged states at 100 Hz (the robot's own source name, ever higher sequence numbers, 40 N·m on
            every joint); returns the reflected torques the station published meanwhile."""
            seen_nm: list[float] = []
            t_end = time.monotonic() + seconds
            k = 2**62 + int(time.monotonic_ns() // 1000)
            while time.monotonic() < t_end and not (seen_nm and max(seen_nm) > until):
                k += 1
                header = msgspec.structs.replace(genuine.header, seq=k, t_mono_ns=time.monotonic_ns())
                fake = msgspec.structs.replace(
                    genuine, header=header, arm_tau_nm=m.f64(np.full(12, 40.0)), mode="TELEOP",
                    hold_reason="", watchdog_tripped=False,
                )  # fmt: skip
                session.put(keys.ROBOT_STATE.key(rid), m.encode(fake))
                if (c := arm_cue.get()) is not None:
                    seen_nm.append(float(np.max(np.abs(c.msg.tau_residual_nm))))
                time.sleep(0.01)
            return seen_nm

        # What the station's subscription receives: a second session with the station's identity listens
        # (load-independent; the station's own cues go stale on a starved host and would then show nothing).
        forged_seen: list[int] = []

        def on_state(sample: zenoh.Sample) -> None:
            st = m.decode(sample.payload.to_bytes(), expect=m.RobotState)
            if float(np.max(st.arm_tau_nm)) >= 39.0:
                forged_seen.append(st.header.seq)

        listener = open_session(client(pki, "station", port), what="station listener")
        listener.declare_subscriber(keys.ROBOT_STATE.key(rid), on_state)
        time.sleep(1.0)
        cues = forge_states(rogue, 1.5)
        assert not forged_seen, "forged states reached the station's subscription"
        assert cues and max(cues) < 2.0, f"the station rendered forged efforts: {max(cues):.1f} N·m"
        assert state.get().msg.last_command_seq < 2**62
        # Its negative control: the same forgery with the robot's identity reaches the station.
        as_robot = open_session(client(pki, "robot", port), what="robot identity")
        try:
            time.sleep(1.0)  # a fresh session's routes take a moment (see the lock packet below)
            forge_states(as_robot, 1.5)
        finally:
            as_robot.close()  # type: ignore[no-untyped-call]
        assert forged_seen, "the forged state is not a real attack: fix the test"
        listener.close()  # type: ignore[no-untyped-call]
        # The forged states poisoned our own state subscriber too (that is the attack): a fresh one.
        state = ui.latest(keys.ROBOT_STATE, m.RobotState)
        wait_for(state.get, 10, "genuine robot state")

        # 4. E-stop, then the rogue asks for RESET and TELEOP: no answer, the e-stop stays latched.
        ui.session.put(keys.ESTOP.key(rid), m.encode(m.EStop(header=m.Stamper("ui@t:1")(), reason="test")))
        wait_for(lambda: state.get().msg.mode == "ESTOP", 10, "e-stop latched")
        for mode in ("RESET", "TELEOP"):
            req = m.encode(m.ModeRequest(header=m.Stamper("rogue@x:1")(), mode=mode, reason="rogue"))
            assert not [r for r in rogue.get(keys.MODE.key(rid), payload=req, timeout=1.0) if r.ok]
        time.sleep(0.3)
        assert state.get().msg.mode == "ESTOP"
        assert not seen, f"the rogue received {seen[:3]}"

        # No certificate at all: the TLS handshake fails, so there is no session to send anything on;
        # plain TCP to the TLS port does not get one either.
        nocert = zenoh.Config()
        nocert.insert_json5("mode", '"client"')
        nocert.insert_json5("connect/endpoints", json.dumps([ep]))
        nocert.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(pki / "ca.pem")))
        with pytest.raises(zenoh.ZError):
            zenoh.open(nocert)
        with pytest.raises(TransportError):
            open_session(ZenohConfig(connect=(f"tcp/127.0.0.1:{port}",), connect_timeout_s=2.0), what="plain")

        # Negative controls: the very same payloads, sent with the identities that own those keys, do work.
        ok = ui.request(keys.MODE.key(rid), m.ModeRequest(header=m.Stamper("ui@t:1")(), mode="RESET"), m.ModeReply)
        assert ok.ok and ok.mode != "ESTOP"
        as_station = open_session(client(pki, "station", port), what="station identity")
        try:
            teleop = m.ModeRequest(header=m.Stamper("ui@t:1")(), mode="TELEOP", reason="negative control")
            # Granted once the real station's commands are fresh again after the reset (a loaded host may need
            # a moment): the owner identity can do what the rogue could not.
            wait_for(
                lambda: ui.request(keys.MODE.key(rid), teleop, m.ModeReply).mode == "TELEOP",
                30.0,
                "TELEOP for the ui identity",
                interval=0.5,
            )
            x0 = state.get().msg.base_pose.x_m
            applied = _drive(as_station, keys.COMMAND.key(rid), 2.0, state)
            moved = abs(state.get().msg.base_pose.x_m - x0)
            assert applied > 0.05 and moved > 0.02, f"not a real attack ({applied:.3f} m/s, {moved:.3f} m): fix it"
            # (the same packet, repeated until this fresh session's route is up: one copy is all it takes)
            wait_for(
                lambda: (
                    as_station.put(keys.COMMAND.key(rid), lock)
                    or ((s := state.get()) is not None and s.msg.last_command_seq == 2**62)
                ),
                10,
                "the lock packet applied",
            )
            time.sleep(0.5)
            assert state.get().msg.last_command_seq == 2**62, "the station's later commands were dropped as old"
        finally:
            as_station.close()  # type: ignore[no-untyped-call]
    finally:
        ear.close()  # type: ignore[no-untyped-call]
        rogue.close()  # type: ignore[no-untyped-call]
        ui.close()


def test_linked_routers_trust_each_other_and_each_polices_its_own_clients(tmp_path: Path) -> None:
    """The WAN layout: robot-site and operator-site routers linked over TLS, both with access control."""
    from tripilot.shared.transport import zenoh_config

    names = [certs.Identity("router-robot", ("127.0.0.1",)), certs.Identity("router-ops", ("127.0.0.1",))]
    certs.create(tmp_path, [*names, certs.Identity("robot"), certs.Identity("station"), certs.Identity("rogue")])
    rules = acl.acl_json(acl.AccessControlConfig(enabled=True, router=("router-robot", "router-ops")), "lab1")
    p1, p2 = free_port(), free_port()

    def router(name: str, listen: int, connect: tuple[str, ...]) -> zenoh.Session:
        cfg = ZenohConfig(mode="peer", connect=connect, listen=(f"tls/127.0.0.1:{listen}",), tls=tls(tmp_path, name))
        return zenoh.open(zenoh_config(cfg, "router", rules))

    site = router("router-robot", p1, ())
    ops = router("router-ops", p2, (f"tls/127.0.0.1:{p1}",))  # the operator site dials out to the robot site
    robot = open_session(client(tmp_path, "robot", p1), what="robot")
    station = open_session(client(tmp_path, "station", p2), what="station")
    rogue = open_session(client(tmp_path, "rogue", p2), what="rogue")
    try:
        commands: list[bytes] = []
        states: list[bytes] = []
        robot.declare_subscriber("tripilot/lab1/station/command", lambda s: commands.append(s.payload.to_bytes()))
        station.declare_subscriber("tripilot/lab1/robot/state", lambda s: states.append(s.payload.to_bytes()))
        robot.declare_queryable("tripilot/lab1/robot/mode", lambda q: q.reply(q.key_expr, b"mode"))

        def across() -> bool:
            for who, s in (("station", station), ("rogue", rogue)):
                s.put("tripilot/lab1/station/command", who.encode())
            robot.put("tripilot/lab1/robot/state", b"robot")
            return bool(commands and states)

        wait_for(across, 30, "traffic across the linked routers")
        time.sleep(0.3)
        assert set(commands) == {b"station"} and set(states) == {b"robot"}
        assert [r.ok.payload.to_bytes() for r in station.get("tripilot/lab1/robot/mode", timeout=5) if r.ok] == [
            b"mode"
        ]
        assert not [r for r in rogue.get("tripilot/lab1/robot/mode", timeout=1) if r.ok]
    finally:
        for s in (rogue, station, robot, ops, site):
            s.close()
