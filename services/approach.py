"""The pedal-feedback experiment: the same operator drives at a wall it cannot see, with the cue off or on.

The paper's ablation of the collision-aware pedal cue, measured one way for both places that run it:
the system test (``tests/test_feedback_system.py``) asserts on it, the benchmark
(``benchmarks/exp_pedal_feedback.py``) prints and plots it. Each starts ``tripilot router``,
``tripilot robot --scene corridor`` and ``tripilot station --script approach`` as processes with
:func:`service_args` (its own process helper keeps the logs), then :func:`watch_approach` watches the
base approach the corridor's end wall and keep pushing there, however slowly a loaded host gets it
there, and reads the robot's collision and watchdog counters.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

from tripilot.shared import description as desc
from tripilot.shared import keys
from tripilot.shared import messages as m
from tripilot.shared.transport import Node

#: The gap band where the cue (r_far 0.5 m -> r_min 0.4 m) has had its effect: the base should be slowing there.
NEAR_BAND_M = (0.25, 0.30)
#: Closer than this, the base counts as "at the wall" and the watch runs on for ``near_s``.
AT_WALL_M = 0.35


def service_args(
    endpoint: str, robot_id: str, scene: str, script: str, *station_extra: str
) -> list[tuple[str, list[str]]]:
    """(name, `tripilot` arguments) of the router, the MuJoCo robot (no cameras) and the scripted station."""
    net = ["--robot-id", robot_id]
    return [
        ("router", ["router", "--listen", endpoint, *net]),
        ("robot", ["robot", "--connect", endpoint, *net, "--scene", scene, "--set", "mujoco.cameras_enabled=false"]),
        ("station", ["station", "--connect", endpoint, *net, "--set", f"operator.script={script}", *station_extra]),
    ]


def approach_args(endpoint: str, robot_id: str, pedal_on: bool) -> list[tuple[str, list[str]]]:
    """The experiment's three services: scene corridor, script approach, pedal feedback off or on."""
    pedal = "true" if pedal_on else "false"
    return service_args(endpoint, robot_id, "corridor", "approach", "--set", f"channels.pedal={pedal}")


@dataclass
class Approach:
    """What one run measured: the base's speed against its gap to the end wall, and the robot's counters."""

    gaps_m: list[float] = field(default_factory=list)
    speeds_mps: list[float] = field(default_factory=list)
    final_gap_m: float = float("nan")
    collisions: int = 0
    watchdog_holds: int = 0

    @property
    def near_speeds_mps(self) -> list[float]:
        lo, hi = NEAR_BAND_M
        return [v for g, v in zip(self.gaps_m, self.speeds_mps, strict=True) if lo <= g < hi]

    @property
    def speed_near_max_mps(self) -> float:
        """The fastest approach inside :data:`NEAR_BAND_M` (0 if the base never got there)."""
        return max(self.near_speeds_mps, default=0.0)

    @property
    def speed_near_median_mps(self) -> float:
        """The typical approach speed inside :data:`NEAR_BAND_M` (0 if the base never got there).

        What the comparison uses: a loaded host can let one clearance profile go stale as the base crosses the
        band, and a stale input zeroes the cue for that moment, which moves the maximum but not the median.
        """
        v = self.near_speeds_mps
        return float(sorted(v)[len(v) // 2]) if v else 0.0

    @property
    def closest_gap_m(self) -> float:
        return min(self.gaps_m, default=float("nan"))


def watch_approach(node: Node, *, near_s: float, teleop_timeout_s: float, timeout_s: float) -> Approach:
    """Sample the robot's state at 50 Hz once it is in TELEOP until the base has been at the wall for ``near_s``
    (or ``timeout_s`` passed), then ask the robot for its counters. Raises TimeoutError without TELEOP."""
    state = node.latest(keys.ROBOT_STATE, m.RobotState)
    deadline = time.monotonic() + teleop_timeout_s
    while not ((rec := state.get()) is not None and rec.msg.mode == "TELEOP"):
        if time.monotonic() > deadline:
            raise TimeoutError(f"the robot did not reach TELEOP within {teleop_timeout_s:.0f} s")
        time.sleep(0.05)
    front = desc.ROBOT.base.footprint.x_max_m
    wall = desc.CORRIDOR["end_wall_x_m"]
    out = Approach()
    t_end = time.monotonic() + timeout_s
    t_near: float | None = None
    while time.monotonic() < t_end and (t_near is None or time.monotonic() - t_near < near_s):
        s = state.get().msg  # type: ignore[union-attr]
        out.gaps_m.append(wall - (s.base_pose.x_m + front))
        out.speeds_mps.append(s.base_twist.vx_mps)
        if out.gaps_m[-1] < AT_WALL_M:
            t_near = t_near or time.monotonic()
        time.sleep(0.02)
    stats = node.request(keys.STATS.key(node.robot_id, service="robot"), None, m.ServiceStats)
    out.final_gap_m = wall - (state.get().msg.base_pose.x_m + front)  # type: ignore[union-attr]
    out.collisions = int(stats.counters.get("collision_events", 0))
    out.watchdog_holds = int(stats.counters.get("watchdog_events", 0))
    return out
