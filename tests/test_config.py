"""Config loading: defaults, files, overrides, and errors that name the field and what is allowed."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import pytest

from tripilot.shared import config
from tripilot.shared.config import section, setting
from tripilot.shared.errors import ConfigError


@dataclass(frozen=True)
class Inner:
    rate_hz: float = setting(100.0, "rate", min=1.0, max=200.0, unit="Hz")
    mode: Literal["a", "b"] = setting("a", "mode")
    ids: tuple[int, ...] = setting((1, 2), "ids")


@dataclass(frozen=True)
class Outer:
    name: str = setting("x", "name")
    enabled: bool = setting(True, "enabled")
    box: tuple[float, float] | None = setting(None, "optional pair")
    inner: Inner = section(Inner, "inner section")


def test_defaults_without_a_file():
    cfg = config.load(Outer)
    assert cfg == Outer() and cfg.inner.rate_hz == 100.0


def test_file_and_overrides(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text('name = "y"\n[inner]\nrate_hz = 150\nmode = "b"\n')
    cfg = config.load(Outer, f, {"inner.ids": [3], "box": [1, 2]})
    assert (cfg.name, cfg.inner.rate_hz, cfg.inner.mode, cfg.inner.ids, cfg.box) == ("y", 150.0, "b", (3,), (1.0, 2.0))


def test_every_problem_is_reported_with_its_field_and_allowed_values(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text('enabld = true\nenabled = "yes"\n[inner]\nrate_hz = 500\nmode = "c"\n')
    with pytest.raises(ConfigError) as info:
        config.load(Outer, f)
    text = str(info.value)
    assert "4 problems" in text
    assert "enabld: unknown field; did you mean 'enabled'?" in text
    assert "enabled: expected true or false, got 'yes'" in text
    assert "inner.rate_hz: 500.0 is above the maximum 200.0" in text
    assert "inner.mode: 'c' is not one of 'a', 'b'" in text


def test_missing_file_and_bad_toml_are_clear(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        config.load(Outer, tmp_path / "nope.toml")
    f = tmp_path / "broken.toml"
    f.write_text("name = \n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        config.load(Outer, f)


def test_override_parsing():
    assert config.parse_override("inner.rate_hz=150") == ("inner.rate_hz", 150)
    assert config.parse_override("name=hello") == ("name", "hello")
    assert config.parse_override("inner.ids=[1, 2]") == ("inner.ids", [1, 2])
    with pytest.raises(ConfigError):
        config.parse_override("novalue")


def test_reference_lists_every_leaf_field():
    ref = config.reference_markdown(Outer, "Outer")
    for key in ("`name`", "`enabled`", "`box`", "`inner.rate_hz`", "`inner.mode`", "`inner.ids`"):
        assert key in ref
    assert "≤ 200.0" in ref and "[Hz]" in ref


def test_service_configs_name_the_field_that_is_wrong():
    from tripilot.services.robot.service import RobotServiceConfig

    cases = {
        "mujoco.scene": {"mujoco.scene": "moon"},
        "mujoco.camera_names": {"mujoco.camera_names": ["nose"]},
        "robot_id": {"robot_id": "a/b"},
        "zenoh.connect": {"zenoh.connect": ["tcp/127.0.0.1"]},
        "zenoh.listen": {"zenoh.listen": ["foo/bar:1"]},
        "rates.state_hz": {"rates.state_hz": 200.0, "rates.control_hz": 100.0},
    }
    for field, overrides in cases.items():
        with pytest.raises(ConfigError, match=rf"- {field}: "):
            config.load(RobotServiceConfig, overrides=overrides)


def test_one_value_for_a_list_field_is_a_list_of_one():
    from tripilot.services.robot.service import RobotServiceConfig

    cfg = config.load(RobotServiceConfig, overrides={"zenoh.connect": "tcp/10.0.0.2:7447"})
    assert cfg.zenoh.connect == ("tcp/10.0.0.2:7447",)


def test_an_endpoint_with_a_slash_for_a_colon_is_rejected():
    """`tcp//127.0.0.1:7447` (a typo) must not pass as a host named "/127.0.0.1" and be retried forever."""
    from tripilot.services.robot.service import RobotServiceConfig

    for bad in ("tcp//127.0.0.1:7447", "tcp/127.0.0.1/x:7447", "tcp/a..b:7447", "tcp/ lab:7447"):
        with pytest.raises(ConfigError, match=r"- zenoh.connect: .* is not a host name or address"):
            config.load(RobotServiceConfig, overrides={"zenoh.connect": [bad]})
    for good in ("tcp/127.0.0.1:7447", "tcp/router.lab:7447", "tcp/[::1]:7447", "udp/localhost:7447"):
        assert config.load(RobotServiceConfig, overrides={"zenoh.connect": [good]}).zenoh.connect == (good,)


def test_service_options_are_one_table_of_flags_and_the_fields_they_override():
    """services/options.py: a value flag sets its field, a switch applies its overrides, absent flags nothing."""
    import argparse

    from tripilot.services.options import Option, wire

    add, overrides = wire(
        (
            Option("--scene", "scene", "mujoco.scene", choices=("room", "empty")),
            Option("--port", "port", "ui.port", type=int),
            Option("--peer", "peer endpoints", "zenoh.connect", repeat=True),
            Option("--no-feedback", "all off", {"channels.pedal": False, "channels.force": False}),
        ),
        group="test",
    )
    p = argparse.ArgumentParser()
    add(p)
    assert overrides(p.parse_args([])) == {}
    args = p.parse_args(
        ["--scene", "room", "--port", "9000", "--peer", "tcp/a:1", "--peer", "tcp/b:1", "--no-feedback"]
    )
    assert overrides(args) == {
        "mujoco.scene": "room",
        "ui.port": 9000,
        "zenoh.connect": ["tcp/a:1", "tcp/b:1"],
        "channels.pedal": False,
        "channels.force": False,
    }
    with pytest.raises(SystemExit):
        p.parse_args(["--scene", "moon"])


def test_the_services_declare_their_options_in_the_one_table_form():
    """The robot, station and ui take their flags from an OPTIONS table (no argparse code of their own)."""
    import importlib

    from tripilot.services.cli import COMMANDS
    from tripilot.services.options import Option

    for name in ("robot", "station", "ui"):
        module = importlib.import_module(COMMANDS[name].module)
        assert module.OPTIONS and all(isinstance(o, Option) for o in module.OPTIONS), name
