"""`tripilot up`: profiles are checked before anything starts; children are supervised and stopped cleanly."""

from __future__ import annotations

import dataclasses
import os
import re
import shutil
import signal
import uuid
from pathlib import Path

import pytest

from tests.conftest import REPO, Proc, free_port, wait_for, zenoh_cfg
from tripilot.services import certs, cli, up
from tripilot.shared import keys
from tripilot.shared.errors import ConfigError
from tripilot.shared.transport import Node


def test_an_unknown_profile_is_a_clear_error_naming_the_known_ones(capsys) -> None:
    rc = cli.main(["up", "--profile", "lan/robto", "--deploy-dir", str(REPO / "deploy")])
    err = capsys.readouterr().err
    assert rc == cli.EXIT_CONFIG
    assert "unknown profile 'lan/robto'" in err and "lan/robot" in err and "wan/relay" in err


def test_every_shipped_profile_loads_its_services_configs(tmp_path: Path) -> None:
    deploy = tmp_path / "deploy"
    shutil.copytree(REPO / "deploy", deploy)
    names = {
        m.group(1)
        for p in (deploy / "profiles").rglob("*.toml")
        for m in re.finditer(r"certs/([\w-]+)\.pem", p.read_text())
    }
    certs.create(deploy / "certs", [certs.Identity(n) for n in sorted(names)])
    profiles = up.list_profiles(deploy)
    assert {"lan/router", "lan/robot", "lan/station", "lan/policy", "lan/recorder", "lan/ui"} <= set(profiles)
    assert {"wan/robot-router", "wan/operator-router", "wan/relay", "wan/robot", "wan/station", "wan/ui"} <= set(
        profiles
    )
    for name in profiles:
        text = (deploy / "profiles" / f"{name}.toml").read_text()
        services = re.search(r"services = \[(.*)\]", text).group(1).replace('"', "").split(", ")
        if all(s in cli.COMMANDS for s in services):
            up.check_configs(up.load_profile(deploy, name), deploy)
        else:  # a service this installation lacks (the policy or recorder issue not merged here)
            with pytest.raises(ConfigError, match="is not a service of this installation"):
                up.load_profile(deploy, name)


@pytest.mark.slow
def test_up_starts_restarts_and_stops_the_profile_services(tmp_path: Path, procs) -> None:
    rid = f"u{uuid.uuid4().hex[:8]}"
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    (tmp_path / "profiles" / "t").mkdir(parents=True)
    (tmp_path / "profiles" / "t" / "pair.toml").write_text(
        f'[profile]\ndescription = "test pair"\nservices = ["router", "station"]\n\n'
        f'[router]\nrobot_id = "{rid}"\n[router.zenoh]\nlisten = ["{ep}"]\n\n'
        f'[station]\nrobot_id = "{rid}"\noperator_source = "none"\n[station.zenoh]\nconnect = ["{ep}"]\n'
    )
    sup = Proc("up", ["up", "--profile", "t/pair", "--deploy-dir", str(tmp_path), "--grace", "15"])
    procs.append(sup)
    node = Node("test", rid, dataclasses.replace(zenoh_cfg(port), connect_timeout_s=90.0))
    try:

        def alive(service: str) -> bool:
            replies = node.session.liveliness().get(f"{keys.alive_prefix(rid)}/{service}/**", timeout=1.0)
            return any(r.ok is not None for r in replies)

        wait_for(lambda: alive("router") and alive("station"), 90, "router and station up")
        pids = {s: int(p) for s, p in re.findall(r"started (\w+) \(pid (\d+)\)", sup.output())}
        os.kill(pids["station"], signal.SIGKILL)
        wait_for(lambda: "station exited with status -9; restart 1" in sup.output(), 30, "restart logged")
        wait_for(lambda: len(re.findall(r"started station", sup.output())) == 2, 30, "station restarted")
        wait_for(lambda: alive("station"), 90, "restarted station up")
        children = [int(p) for s, p in re.findall(r"started (\w+) \(pid (\d+)\)", sup.output()) if p]
        assert sup.stop(signal.SIGTERM, timeout=30) == 0
        out = sup.output()
        assert "station stopped" in out and "router stopped" in out
        for pid in children:
            with pytest.raises(ProcessLookupError):
                os.kill(pid, 0)
    finally:
        node.close()
