"""The demo keeps going: the scripted route loops by default (`--once` plays it once), and the dashboard says
which step of the route is running."""

from __future__ import annotations

import argparse

import numpy as np

from tripilot.services import demo as demo_mod
from tripilot.services.station.operator import OperatorConfig, ScriptedOperator, load_script
from tripilot.services.ui.panels import operator_html
from tripilot.shared import messages as m
from tripilot.shared.feedback.pedal import PedalCueConfig


def _play(loop: bool, seconds: float) -> tuple[ScriptedOperator, list[tuple[int, int, str, int]]]:
    op = ScriptedOperator(load_script("demo"), OperatorConfig(loop=loop), PedalCueConfig())
    seen = []
    for k in range(int(seconds / 0.05)):
        out = op.step(0.05 * k)
        seen.append(op.progress)
        assert out.step == op.progress[2]
    return op, seen


def test_a_looping_route_starts_again_and_counts_its_laps() -> None:
    length = load_script("demo").duration_s
    op, seen = _play(loop=True, seconds=2.5 * length)
    assert not op.done
    laps = [lap for _, _, _, lap in seen]
    assert laps[0] == 1 and max(laps) == 3
    first_of_lap2 = laps.index(2)
    assert seen[first_of_lap2][0] == 0 and seen[first_of_lap2 - 1][0] == seen[0][1] - 1  # last step, then step 1
    assert np.all(np.diff(laps) >= 0)


def test_a_route_played_once_stands_still_at_its_end() -> None:
    length = load_script("demo").duration_s
    op, _ = _play(loop=False, seconds=length + 3.0)
    assert op.done and op.progress[3] == 1
    out = op.step(length + 10.0)
    assert out.done and np.all(out.pedal_target_rad == 0.0)  # the foot comes off the pedal


def _status(**kw: object) -> m.CueStatus:
    z = np.zeros(0)
    return m.CueStatus(
        header=m.Stamper("station")(),
        inputs=(),
        stale=z.astype(bool),
        age_ms=z,
        budget_ms=z,
        stale_events=z.astype(np.int64),
        channels_enabled=(),
        **kw,  # type: ignore[arg-type]
    )


def test_the_dashboard_shows_the_running_route_step() -> None:
    html = operator_html(
        _status(operator_step="drive past the table", operator_step_index=5, operator_steps=14, operator_lap=2)
    )
    assert "step 6/14" in html and "drive past the table" in html and "lap 2" in html
    done = operator_html(_status(operator_step="park", operator_step_index=13, operator_steps=14, operator_done=True))
    assert "finished" in done and "standing still" in done
    assert operator_html(_status()) == ""  # no scripted operator (dashboard driving, or a real station)
    # The fields survive the wire.
    back = m.decode(m.encode(_status(operator_step="settle", operator_step_index=0, operator_steps=14, operator_lap=1)))
    assert isinstance(back, m.CueStatus) and back.operator_step == "settle" and back.operator_lap == 1


def _station_argv(monkeypatch, *extra: str) -> list[str]:
    p = argparse.ArgumentParser()
    demo_mod.add_arguments(p)
    args = p.parse_args(["--headless", "--no-cameras", *extra])
    d = demo_mod.Demo(args)
    spawned: dict[str, list[str]] = {}
    monkeypatch.setattr(d, "_spawn", lambda name, argv: spawned.__setitem__(name, argv))
    d.start()
    return spawned["station"]


def test_the_demo_loops_the_route_unless_asked_once(monkeypatch) -> None:
    assert "operator.loop=true" in _station_argv(monkeypatch)
    assert "operator.loop=false" in _station_argv(monkeypatch, "--once")
