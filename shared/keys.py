"""Every Zenoh key expression TriPilot-FF uses, in one table.

All keys live under ``tripilot/<robot_id>/``, so several robots share one
network without crosstalk. ``tripilot keys`` prints this table; the README
carries the same table and a test keeps the two equal.

QoS classes:

* ``control`` - commands and state: real-time priority, express, DROP congestion
  control (a late command is worthless; latest value wins).
* ``cue`` - station cues: interactive priority, express, DROP.
* ``bulk`` - cameras and lidar: data-low priority, DROP, rate-limited at the source
  so they can never crowd out control traffic.
* ``event`` - rare, must-arrive messages (e-stop): real-time priority, BLOCK.
* ``query`` - queryables (request/reply).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Literal

from . import messages as m

QosClass = Literal["control", "cue", "bulk", "event", "query", "liveliness", "raw"]

_ID_RE = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


@dataclass(frozen=True)
class KeySpec:
    """One key expression: its template, payload type, who publishes it and how often."""

    name: str
    template: str
    message: str
    publisher: str
    rate: str
    qos: QosClass
    doc: str
    callers: tuple[str, ...] = ()  # queryables: the roles that may ask (empty: every known identity; shared/acl.py)

    def key(self, robot_id: str, **params: str) -> str:
        """The concrete key expression for one robot (``params`` fill ``{camera}`` etc.)."""
        check_robot_id(robot_id)
        return self.template.format(robot_id=robot_id, **params)

    def message_type(self) -> type[m.Message] | None:
        return m.message_types().get(self.message)


def check_robot_id(robot_id: str) -> str:
    """Robot ids become key-expression chunks, so keep them to a safe alphabet."""
    if not _ID_RE.match(robot_id):
        raise ValueError(f"robot id {robot_id!r} must be 1-64 characters of A-Z, a-z, 0-9, _ or -")
    return robot_id


_P = "tripilot/{robot_id}"

COMMAND = KeySpec(
    "command",
    f"{_P}/station/command",
    "WholeBodyCommand",
    "station",
    "100 Hz",
    "control",
    "Whole-body command a_t = [u_b; q^L; q^R; grippers].",
)
ROBOT_STATE = KeySpec(
    "robot_state",
    f"{_P}/robot/state",
    "RobotState",
    "robot",
    "100 Hz (up to 200)",
    "control",
    "Joint positions, velocities, efforts; base odometry; mode, watchdog, clamps.",
)
LIDAR_SCAN = KeySpec(
    "lidar_scan",
    f"{_P}/robot/lidar/scan",
    "LidarScan",
    "robot",
    "10 Hz",
    "bulk",
    "One 360-degree lidar revolution (about 500 beams).",
)
CLEARANCE = KeySpec(
    "clearance",
    f"{_P}/robot/lidar/clearance",
    "ClearanceProfile",
    "robot",
    "10 Hz",
    "cue",
    "Free distance r(d) from the footprint/carried box along every planar direction.",
)
CAMERA = KeySpec(
    "camera",
    f"{_P}/robot/camera/{{camera}}/{{stream}}",
    "CameraFrame",
    "robot",
    "30 Hz",
    "bulk",
    "Camera image: stream `color` (JPEG) or `depth` (zlib uint16 mm).",
)
PEDAL_CUE = KeySpec(
    "pedal_cue",
    f"{_P}/station/cue/pedal",
    "PedalCue",
    "station",
    "50 Hz",
    "cue",
    "Pedal spring centre, obstacle weight, resistance and guidance torques.",
)
ARM_CUE = KeySpec(
    "arm_cue",
    f"{_P}/station/cue/arm",
    "ArmCue",
    "station",
    "50 Hz (loop runs at 200 Hz+)",
    "cue",
    "Reflected leader feed-forward torques of eq. (1) and their parts.",
)
GUIDANCE_CUE = KeySpec(
    "guidance_cue",
    f"{_P}/station/cue/guidance",
    "GuidanceCue",
    "station",
    "50 Hz",
    "cue",
    "Manipulability m-hat, guidance vector of eq. (2), base-intent velocity.",
)
CUE_STATUS = KeySpec(
    "cue_status",
    f"{_P}/station/cue/status",
    "CueStatus",
    "station",
    "10 Hz",
    "cue",
    "Staleness flags and ages of every cue input.",
)
OPERATOR_INPUT = KeySpec(
    "operator_input",
    f"{_P}/station/operator",
    "OperatorInput",
    "ui",
    "30-50 Hz",
    "control",
    "Virtual operator's pedal and hand targets (simulated station only): the dashboard, or `tripilot collect`.",
)
ESTOP = KeySpec(
    "estop",
    f"{_P}/robot/estop",
    "EStop",
    "any",
    "on event",
    "event",
    "Fire-and-forget emergency stop; latched until a RESET mode request.",
)
MODE = KeySpec(
    "mode",
    f"{_P}/robot/mode",
    "ModeRequest -> ModeReply",
    "robot (queryable)",
    "on request",
    "query",
    "Mode change: HOLD, TELEOP, POLICY, ESTOP, RESET, QUERY. Answers the mode applied.",
    ("station", "ui"),
)
TASK = KeySpec(
    "task",
    f"{_P}/robot/task",
    "TaskRequest -> TaskReply",
    "robot (queryable, simulated task scenes)",
    "on request",
    "query",
    "Simulated policy task: reset (re-randomise the cube, seeded) or query its pose and staged reward.",
    ("ui",),  # the dashboard's role; `tripilot collect` and `tripilot eval` run with it
)
CARRY = KeySpec(
    "carry",
    f"{_P}/robot/carry",
    "CarryRequest -> CarryRequest",
    "robot (queryable)",
    "on request",
    "query",
    "Set or clear the carried-object box used by the clearance profile.",
    ("ui",),
)
CHANNELS = KeySpec(
    "channels",
    f"{_P}/station/channels",
    "ChannelsRequest -> ChannelsReply",
    "station (queryable)",
    "on request",
    "query",
    "Switch feedback channels (pedal, force, guidance) for ablations.",
    ("ui",),
)
STATS = KeySpec(
    "stats",
    f"{_P}/stats/{{service}}",
    "ServiceStats",
    "every service (queryable)",
    "on request",
    "query",
    "Loop rates, overruns, jitter, bad-message counters and latencies of a service.",
)
PING = KeySpec(
    "ping",
    f"{_P}/ping/{{service}}",
    "raw bytes",
    "benchmarks",
    "on request",
    "raw",
    "Raw echo: the service answers on ping/<service>/echo with its receive time (baseline).",
)
PING_ECHO = KeySpec(
    "ping_echo",
    f"{_P}/ping/{{service}}/echo",
    "raw bytes",
    "every service",
    "on request",
    "raw",
    "Echo of a ping: 8-byte receive time (monotonic ns, little-endian) + the request.",
)
CLOCK = KeySpec(
    "clock",
    f"{_P}/clock/{{service}}",
    "ClockReply",
    "every service (queryable)",
    "on request",
    "query",
    "The service's monotonic and wall clocks at the query, for the recorder's NTP-style offset estimate.",
)
RECORDER_CONTROL = KeySpec(
    "recorder_control",
    f"{_P}/recorder/control",
    "RecorderRequest -> RecorderStatus",
    "recorder (queryable)",
    "on request",
    "query",
    "Episodes: start, stop, discard, rerecord, status; attach a NASA-TLX to a saved episode.",
    callers=("ui", "recorder"),  # the dashboard, and `tripilot record` run with the recorder's identity
)
RECORDER_STATUS = KeySpec(
    "recorder_status",
    f"{_P}/recorder/status",
    "RecorderStatus",
    "recorder",
    "2 Hz",
    "cue",
    "Recorder state, current episode, reset countdown and the last episode's summary.",
)
ALIVE = KeySpec(
    "alive",
    f"{_P}/alive/{{service}}/{{instance}}",
    "liveliness token",
    "every service",
    "while up",
    "liveliness",
    "Presence of each running service, seen come and go by the dashboard.",
)

POLICY_CHUNK = KeySpec(
    "policy_chunk",
    f"{_P}/policy/chunk",
    "ActionChunk",
    "policy",
    "10 Hz",
    "control",
    "Predicted action chunk, stamped with the robot-clock time of the observation it came from.",
)

ALL: tuple[KeySpec, ...] = (
    COMMAND,
    ROBOT_STATE,
    LIDAR_SCAN,
    CLEARANCE,
    CAMERA,
    PEDAL_CUE,
    ARM_CUE,
    GUIDANCE_CUE,
    CUE_STATUS,
    OPERATOR_INPUT,
    POLICY_CHUNK,
    ESTOP,
    MODE,
    CARRY,
    TASK,
    CHANNELS,
    STATS,
    PING,
    PING_ECHO,
    CLOCK,
    RECORDER_CONTROL,
    RECORDER_STATUS,
    ALIVE,
)


def alive_prefix(robot_id: str) -> str:
    return f"tripilot/{check_robot_id(robot_id)}/alive"


def table_markdown() -> str:
    """The key table as Markdown, exactly as the README carries it."""
    lines = [
        "| Key expression | Message | Publisher | Rate | QoS | Meaning |",
        "|---|---|---|---|---|---|",
    ]
    for spec in ALL:
        lines.append(
            f"| `{spec.template.replace('{robot_id}', '<robot_id>')}` | {spec.message} | {spec.publisher} "
            f"| {spec.rate} | {spec.qos} | {spec.doc} |"
        )
    return "\n".join(lines)


def table_rows() -> list[dict[str, str]]:
    """The key table as plain rows, for ``tripilot keys --json``."""
    return [
        {
            "name": s.name,
            "key": s.template.replace("{robot_id}", "<robot_id>"),
            "message": s.message,
            "publisher": s.publisher,
            "rate": s.rate,
            "qos": s.qos,
            "doc": s.doc,
        }
        for s in ALL
    ]
