"""Drive the recorder from a terminal: one command per action, single keys, or a scripted session.

    tripilot record start --task pick --operator ana     # start an episode
    tripilot record stop --success                       # stop it (mark the outcome), wait until saved
    tripilot record discard | rerecord | status
    tripilot record tlx --mental 40 --physical 20 --temporal 30 --performance 15 --effort 35 --frustration 10
    tripilot record                                      # single keys (also over SSH):
        space start/stop   s stop: success   f stop: failure   d discard   r re-record   t NASA-TLX   q quit
    tripilot record auto --episodes 10 --seconds 12 --conditions full,no_pedal,no_guidance,none

``auto`` is for the scripted operator in simulation: before each episode it switches the
station's feedback channels to the next condition (round robin), waits out the reset phase,
records for ``--seconds``, and marks success as "no collision during the episode" (the robot
state's collision counter), noted as ``auto: no collision`` in the episode.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import select
import sys
import threading
import time
from typing import Any

import msgspec

from tripilot.shared import keys
from tripilot.shared import messages as m
from tripilot.shared.errors import ConfigError, TransportError, TripilotError
from tripilot.shared.transport import Latest, Node, ZenohConfig

from .service import CHANNEL_NAMES

log = logging.getLogger(__name__)


def add_client_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("network")
    g.add_argument(
        "--connect", metavar="ENDPOINT", action="append", help="router endpoint (default tcp/127.0.0.1:7447)"
    )
    g.add_argument("--robot-id", default="robot", help="robot id (default: robot; the demo uses demo)")
    g.add_argument("--mode", choices=("client", "peer"), default="client", help="client (behind a router) or peer")
    g.add_argument("--timeout", type=float, default=10.0, metavar="S", help="wait this long for answers (default 10)")


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_client_arguments(p)
    sub = p.add_subparsers(dest="action", metavar="<action>")
    st = sub.add_parser("start", help="start an episode")
    for name in ("task", "operator", "condition", "note"):
        st.add_argument(f"--{name}", default="", help=f"{name} for this episode (default: the recorder's)")
    sp = sub.add_parser("stop", help="stop the episode and wait until it is saved")
    g = sp.add_mutually_exclusive_group()
    g.add_argument("--success", dest="success", action="store_true", default=None, help="mark the episode a success")
    g.add_argument("--fail", dest="success", action="store_false", help="mark it a failure")
    sub.add_parser("discard", help="drop the episode being recorded, or delete the last one saved")
    sub.add_parser("rerecord", help="discard (as above) and start again under the same index")
    ss = sub.add_parser("status", help="the recorder's state and the last episode's summary")
    ss.add_argument("--json", action="store_true", help="as JSON")
    tl = sub.add_parser("tlx", help="store a NASA-TLX (six ratings, 0-100) with a saved episode")
    tl.add_argument("--episode", type=int, default=-1, help="episode index (default: the newest saved)")
    for k in m.TLX_SUBSCALES:
        tl.add_argument(f"--{k}", type=float, required=True, metavar="0-100")
    au = sub.add_parser("auto", help="record several episodes back to back, cycling ablation conditions")
    au.add_argument("--episodes", type=int, default=10, help="how many (default 10)")
    au.add_argument("--seconds", type=float, default=15.0, help="length of each episode (default 15)")
    au.add_argument(
        "--conditions",
        default="full,no_pedal,no_guidance,none",
        help="comma-separated: full, none, or no_<channel>[_<channel>] (default full,no_pedal,no_guidance,none)",
    )
    au.add_argument("--task", default="", help="task name (default: the recorder's)")
    au.add_argument(
        "--keep-channels",
        action="store_true",
        help="do not switch the station's channels, only label the episodes with --conditions (one `tripilot demo "
        "--channels ...` per condition, for a station too loaded to answer switch requests)",
    )


def channels_for(condition: str) -> dict[str, bool]:
    """full -> all on; none -> all off; no_pedal_force -> those two off."""
    if condition == "full":
        return dict.fromkeys(CHANNEL_NAMES, True)
    if condition == "none":
        return dict.fromkeys(CHANNEL_NAMES, False)
    if condition.startswith("no_"):
        off = condition[3:].split("_")
        bad = [c for c in off if c not in CHANNEL_NAMES]
        if not bad and off:
            return {c: c not in off for c in CHANNEL_NAMES}
    raise ConfigError(
        f"condition {condition!r}: use full, none, or no_<channel>[_<channel>] with channels {', '.join(CHANNEL_NAMES)}"
    )


class Client:
    """The recorder's queryable and status stream, for the CLI and the dashboard alike."""

    def __init__(self, node: Node, timeout_s: float = 10.0) -> None:
        self.node = node
        self.timeout_s = timeout_s
        self._key = keys.RECORDER_CONTROL.key(node.robot_id)
        self._stamp = node.header_stamper(m.RecorderRequest)
        self.status_sub: Latest[m.RecorderStatus] = node.latest(keys.RECORDER_STATUS, m.RecorderStatus)

    def request(self, action: str, **fields: Any) -> m.RecorderStatus:
        req = m.RecorderRequest(header=self._stamp(), action=action, **fields)  # type: ignore[arg-type]
        return self.node.request(self._key, req, m.RecorderStatus, timeout_s=self.timeout_s)

    def wait_state(self, done: Any, timeout_s: float = 120.0) -> m.RecorderStatus:
        """Poll the status until ``done(status)``; raise TransportError when it does not come."""
        deadline = time.monotonic() + timeout_s
        st = self.request("status")
        while not done(st):
            if time.monotonic() > deadline:
                raise TransportError(f"recorder still {st.state} after {timeout_s:.0f} s")
            time.sleep(0.1)
            st = self.request("status")
        return st


def format_status(st: m.RecorderStatus) -> str:
    parts = [f"recorder {st.state}"]
    if st.state == "recording":
        parts.append(f"episode {st.episode} {st.elapsed_s:5.1f} s ({st.condition or 'condition from channels'})")
    if st.state == "resetting":
        parts.append(f"reset: next episode in {st.reset_remaining_s:.1f} s")
    parts.append(f"{st.episodes_saved} saved to {st.dataset}")
    if st.error:
        parts.append(f"ERROR: {st.error}")
    return " | ".join(parts)


def format_summary(s: m.EpisodeSummary) -> str:
    dropped = {k: v for k, v in s.dropped.items() if v}
    return (
        f"episode {s.index}: {s.tuples} tuples, {s.duration_s:.1f} s at {s.achieved_hz:.1f} Hz"
        f"{' (BELOW RATE)' if s.below_rate else ''}, condition {s.condition}, success {s.success}, "
        f"dropped {dropped or 'none'}, late tuples {s.late_tuples}, gaps {s.gaps}, saved in {s.close_ms:.0f} ms "
        f"-> {s.path}"
    )


def _saved_after(before: int) -> Any:
    return lambda st: st.state in ("resetting", "idle", "error") and (st.episodes_saved > before or st.error)


def _stop(client: Client, success: bool | None, note: str = "") -> m.RecorderStatus:
    before = client.request("status").episodes_saved
    st = client.request("stop", success=success, note=note)
    if not st.ok:
        raise TripilotError(st.detail)
    return client.wait_state(_saved_after(before))


def _interactive(client: Client) -> int:
    """Single keys; stdin in cbreak mode when it is a terminal (also over SSH), else one key per line."""
    help_line = "keys: space start/stop  s stop:success  f stop:failure  d discard  r re-record  t NASA-TLX  q quit"
    print(help_line, flush=True)
    tty = sys.stdin.isatty()
    saved_attrs = None
    if tty:
        import termios
        import tty as ttymod

        saved_attrs = termios.tcgetattr(sys.stdin.fileno())
        ttymod.setcbreak(sys.stdin.fileno())
    try:
        last_line = ""
        while True:
            st = client.status_sub.get()
            line = format_status(st.msg) if st is not None else "waiting for the recorder's status..."
            if line != last_line:
                print(("\r" if tty else "") + line.ljust(100), end="" if tty else "\n", flush=True)
                last_line = line
            ready, _, _ = select.select([sys.stdin], [], [], 0.2)
            if not ready:
                continue
            key = sys.stdin.read(1)
            if key == "":
                return 0
            if key in ("q", "\x04"):
                print()
                return 0
            try:
                out = _key_action(client, key, tty)
            except TripilotError as exc:
                out = f"error: {exc}"
            if out:
                print(("\n" if tty else "") + out, flush=True)
                last_line = ""
    finally:
        if saved_attrs is not None:
            import termios

            termios.tcsetattr(sys.stdin.fileno(), termios.TCSADRAIN, saved_attrs)


def _key_action(client: Client, key: str, tty: bool) -> str:
    if key == " ":
        st = client.request("status")
        if st.state == "recording":
            return format_summary(_require_last(_stop(client, None)))
        r = client.request("start")
        return r.detail
    if key in ("s", "f"):
        return format_summary(_require_last(_stop(client, key == "s")))
    if key == "d":
        return client.request("discard").detail
    if key == "r":
        return client.request("rerecord").detail
    if key == "t":
        return _tlx_prompt(client, tty)
    return "" if key in ("\n", "\r") else f"unknown key {key!r}"


def _tlx_prompt(client: Client, tty: bool) -> str:
    import termios

    ratings: dict[str, float] = {}
    saved = termios.tcgetattr(sys.stdin.fileno()) if tty else None
    if saved is not None:
        attrs = list(saved)
        attrs[3] |= termios.ICANON | termios.ECHO
        termios.tcsetattr(sys.stdin.fileno(), termios.TCSADRAIN, attrs)
    try:
        for k in m.TLX_SUBSCALES:
            while True:
                print(f"\nNASA-TLX {k} (0-100): ", end="", flush=True)
                text = sys.stdin.readline().strip()
                try:
                    v = float(text)
                except ValueError:
                    continue
                if 0 <= v <= 100:
                    ratings[k] = v
                    break
    finally:
        if saved is not None:
            termios.tcsetattr(sys.stdin.fileno(), termios.TCSADRAIN, saved)
    return client.request("tlx", tlx=ratings).detail


def _require_last(st: m.RecorderStatus) -> m.EpisodeSummary:
    if st.error:
        raise TripilotError(st.error)
    if st.last is None:
        raise TripilotError("the recorder saved nothing")
    return st.last


def _set_channels(node: Node, channels: dict[str, bool], timeout_s: float, tries: int = 5) -> m.ChannelsReply:
    """Switch the station's channels; a starved or still starting station may miss a request: ask again."""
    for attempt in range(1, tries + 1):
        if attempt > 1:
            time.sleep(2.0)
        req = m.ChannelsRequest(header=node.header_stamper(m.ChannelsRequest)(), **channels)
        try:
            return node.request(keys.CHANNELS.key(node.robot_id), req, m.ChannelsReply, timeout_s=timeout_s)
        except TransportError:
            if attempt == tries:
                raise
            log.warning("station did not answer the channel switch (try %d of %d); asking again", attempt, tries)
    raise AssertionError("unreachable")


def _auto(client: Client, args: argparse.Namespace) -> int:
    conditions = [c.strip() for c in args.conditions.split(",") if c.strip()]
    for c in conditions:
        channels_for(c)  # a typo fails before anything is recorded
    plan = [(c, None if args.keep_channels else channels_for(c)) for c in conditions]
    if args.episodes < 1 or args.seconds <= 0:
        raise ConfigError("--episodes must be >= 1 and --seconds > 0")
    state: Latest[m.RobotState] = client.node.latest(keys.ROBOT_STATE, m.RobotState)
    from tqdm import tqdm

    bar = tqdm(total=args.episodes, unit="episode", desc="recording", disable=not sys.stderr.isatty())
    try:
        for i in range(args.episodes):
            cond, chans = plan[i % len(plan)]
            client.wait_state(lambda st: st.state in ("idle", "error"), timeout_s=300.0)
            if chans is not None:
                _set_channels(client.node, chans, client.timeout_s)
                time.sleep(0.5)  # the station's cue status carries the new channels within 0.1 s
            before = state.get()
            c0 = before.msg.collision_events if before is not None else 0
            st = client.request("start", condition=cond, task=args.task)
            if not st.ok:
                raise TripilotError(st.detail)
            t_end = time.monotonic() + args.seconds
            while time.monotonic() < t_end:
                time.sleep(0.1)
            after = state.get()
            collided = after is not None and after.msg.collision_events > c0
            st = _stop(client, not collided, note="auto: no collision")
            print(format_summary(_require_last(st)), flush=True)
            bar.update(1)
    finally:
        bar.close()
        if not args.keep_channels:
            with contextlib.suppress(TripilotError):
                _set_channels(client.node, dict.fromkeys(CHANNEL_NAMES, True), client.timeout_s, tries=1)
    return 0


def run(args: argparse.Namespace) -> int:
    from tripilot.shared.runtime import setup_logging

    setup_logging("WARNING")
    cfg = ZenohConfig(
        mode=args.mode,
        connect=tuple(args.connect) if args.connect else ZenohConfig().connect,
        connect_timeout_s=max(1.0, args.timeout),
    )
    node = Node("record", args.robot_id, cfg, stop=threading.Event())
    try:
        client = Client(node, args.timeout)
        action = args.action
        if action is None:
            return _interactive(client)
        if action == "auto":
            return _auto(client, args)
        if action == "stop":
            print(format_summary(_require_last(_stop(client, args.success))))
            return 0
        if action == "status":
            st = client.request("status")
            if args.json:
                print(json.dumps(msgspec.to_builtins(st), indent=2, default=str))
            else:
                print(format_status(st))
                if st.last is not None:
                    print(format_summary(st.last))
            return 0
        fields: dict[str, Any] = {}
        if action == "start":
            fields = {k: getattr(args, k) for k in ("task", "operator", "condition", "note")}
        elif action == "tlx":
            fields = {"episode": args.episode, "tlx": {k: getattr(args, k) for k in m.TLX_SUBSCALES}}
        st = client.request(action, **fields)
        print(st.detail)
        return 0 if st.ok else 3
    finally:
        node.close()
