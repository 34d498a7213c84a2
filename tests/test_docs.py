"""The README's key table, docs/config.md and `--help` stay true to the code."""

from __future__ import annotations

import json
import subprocess
import sys

from tests.conftest import REPO
from tripilot.services.config_cli import reference
from tripilot.shared import keys


def _between(text: str, begin: str, end: str) -> str:
    return text.split(begin, 1)[1].split(end, 1)[0].strip()


def test_readme_key_table_matches_the_keys_module():
    readme = (REPO / "README.md").read_text()
    assert _between(readme, "<!-- keys:begin -->", "<!-- keys:end -->") == keys.table_markdown(), (
        "regenerate with: python -m tripilot.services.cli keys > /tmp/k && update README.md between the markers"
    )


def test_config_reference_is_current():
    assert (REPO / "docs" / "config.md").read_text().strip() == reference().strip(), (
        "regenerate with: tripilot config --reference > docs/config.md"
    )


def test_keys_json_lists_every_key_with_its_type_publisher_and_rate():
    out = subprocess.run(
        [sys.executable, "-m", "tripilot.services.cli", "keys", "--json"], capture_output=True, text=True, check=True
    )
    rows = json.loads(out.stdout)
    assert {r["name"] for r in rows} == {s.name for s in keys.ALL}
    for r in rows:
        assert r["key"].startswith("tripilot/<robot_id>/") and r["message"] and r["publisher"] and r["rate"]


def test_every_key_names_a_known_message_type():
    for spec in keys.ALL:
        if spec.qos in ("control", "cue", "bulk", "event"):
            assert spec.message_type() is not None, spec.name


def test_help_explains_every_command():
    out = subprocess.run([sys.executable, "-m", "tripilot.services.cli", "--help"], capture_output=True, text=True)
    for cmd in ("router", "robot", "station", "ui", "demo", "keys", "config", "doctor", "field", "calibrate"):
        assert cmd in out.stdout
    robot = subprocess.run(
        [sys.executable, "-m", "tripilot.services.cli", "robot", "--help"], capture_output=True, text=True
    )
    for flag in ("--connect", "--listen", "--robot-id", "--set", "--hardware", "watchdog"):
        assert flag in robot.stdout


def test_a_bad_config_value_fails_cleanly_without_a_traceback():
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "tripilot.services.cli",
            "robot",
            "--set",
            "watchdog.deadline_ms=0",
            "--set",
            "backend=warp",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2
    assert "watchdog.deadline_ms: 0.0 is below the minimum 5.0" in out.stderr
    assert "backend: 'warp' is not one of 'mujoco', 'sim-can', 'hardware'" in out.stderr
    assert "Traceback" not in out.stderr


def test_the_example_service_configs_in_deploy_are_valid():
    import importlib

    from tripilot.services.cli import COMMANDS
    from tripilot.shared import config

    for name in ("router", "robot", "station", "ui"):
        cmd = COMMANDS[name]
        cls = getattr(importlib.import_module(cmd.module), cmd.config_class)
        cfg = config.load(cls, REPO / "deploy" / f"{name}.toml")
        assert cfg.robot_id == "lab1"


def test_every_subcommand_help_is_plain_text_not_docstring_markup(capsys):
    """`tripilot robot --help` prints the module docstring: no reST roles, ``literals`` or `::` blocks in it."""
    import re

    import pytest

    from tripilot.services.cli import COMMANDS, main

    markup = re.compile(r"``|:[a-z]+:`|::\s*$|\*\*", re.M)
    for name in COMMANDS:
        with pytest.raises(SystemExit) as done:
            main([name, "--help"])
        assert done.value.code == 0, name
        text = capsys.readouterr().out
        assert text.startswith(f"usage: tripilot {name}"), name
        found = sorted({m.group(0).strip() for m in markup.finditer(text)})
        assert not found, f"`tripilot {name} --help` shows docstring markup {found}"


def test_readme_and_docs_link_only_to_files_inside_the_repository():
    """A clone has only the repository: every relative link, and every path in backquotes that points up and
    out of it (`../shared/...`), must name a file that exists inside it."""
    import re

    docs = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
    link = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")
    quoted = re.compile(r"`(\.\./[^`\s]+)`")
    for doc in docs:
        text = doc.read_text()
        for target in [m.group(1) for m in link.finditer(text)] + [m.group(1) for m in quoted.finditer(text)]:
            if re.match(r"[a-z]+:", target):  # https:, mailto:
                continue
            path = (doc.parent / target).resolve()
            assert path.is_relative_to(REPO), f"{doc.name} points outside the repository: {target}"
            assert path.exists(), f"{doc.name} links to a missing file: {target}"
