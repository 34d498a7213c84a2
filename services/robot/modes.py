"""The robot's mode state machine: DISABLED -> HOLD -> TELEOP (or POLICY), ESTOP latched.

Every transition goes through :meth:`ModeMachine.request` (the robot-side
``mode`` queryable calls it) or one of the safety entry points (watchdog,
e-stop, fault), and every transition is logged once. The machine itself only
decides; the robot service carries out what a transition means for the
hardware (hold the pose, zero the base).

* ESTOP is latched from any state; only a RESET request leaves it (to HOLD).
* The watchdog drops TELEOP to HOLD; fresh commands resume TELEOP only if the
  operator still requests it (``teleop`` in the command) and no HOLD was asked
  for since.
* POLICY executes the policy service's chunks; the robot service only asks for it once fresh chunks are
  there (and holds, through :meth:`ModeMachine.watchdog_trip`, when they stop).
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass

log = logging.getLogger(__name__)

TRANSITIONS: dict[str, frozenset[str]] = {
    "DISABLED": frozenset({"HOLD", "ESTOP"}),
    "HOLD": frozenset({"TELEOP", "POLICY", "ESTOP", "HOLD"}),
    "TELEOP": frozenset({"HOLD", "POLICY", "ESTOP", "TELEOP"}),
    "POLICY": frozenset({"HOLD", "ESTOP", "TELEOP", "POLICY"}),
    "ESTOP": frozenset({"ESTOP"}),
}


@dataclass(frozen=True)
class Decision:
    ok: bool
    mode: str
    detail: str
    changed: bool


class ModeMachine:
    """Thread-safe: requests arrive from Zenoh threads, safety events from the control loop."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.mode = "DISABLED"
        self.hold_reason = "startup"
        self.resume_teleop = False  # set when the watchdog (not the operator) took TELEOP away
        self.transitions = 0

    def _go(self, mode: str, reason: str) -> bool:
        if mode == self.mode and reason == self.hold_reason:
            return False
        log.info("mode %s -> %s (%s)", self.mode, mode, reason)
        self.mode = mode
        self.hold_reason = reason if mode == "HOLD" or mode == "ESTOP" else ""
        self.transitions += 1
        return True

    def enable(self) -> Decision:
        with self._lock:
            if self.mode != "DISABLED":
                return Decision(True, self.mode, "already enabled", False)
            changed = self._go("HOLD", "startup")
            return Decision(True, self.mode, "enabled", changed)

    def request(self, mode: str, reason: str = "request") -> Decision:
        """Validate and apply a requested mode (or RESET); QUERY only reports."""
        with self._lock:
            if mode == "QUERY":
                return Decision(True, self.mode, self.hold_reason, False)
            if mode == "ESTOP":
                return Decision(True, "ESTOP", reason, self._go("ESTOP", reason or "request"))
            if mode == "RESET":
                if self.mode != "ESTOP":
                    return Decision(True, self.mode, "not in ESTOP; nothing to reset", False)
                self.resume_teleop = False
                return Decision(True, "HOLD", "reset from ESTOP", self._go("HOLD", "reset"))
            if mode not in TRANSITIONS[self.mode]:
                hint = " (send RESET first)" if self.mode == "ESTOP" else ""
                return Decision(False, self.mode, f"cannot go from {self.mode} to {mode}{hint}", False)
            if mode == "HOLD":
                self.resume_teleop = False
                return Decision(True, "HOLD", "holding", self._go("HOLD", reason or "request"))
            self.resume_teleop = False
            return Decision(True, mode, "", self._go(mode, reason))

    def watchdog_trip(self, reason: str = "watchdog") -> bool:
        """Commands (or policy chunks) went stale: TELEOP/POLICY -> HOLD; only TELEOP remembers to resume."""
        with self._lock:
            if self.mode not in ("TELEOP", "POLICY"):
                return False
            self.resume_teleop = self.mode == "TELEOP"
            return self._go("HOLD", reason)

    def resume_pending(self) -> bool:
        """A watchdog hold that fresh commands may end (the operator never asked to stop)."""
        with self._lock:
            return self.mode == "HOLD" and self.resume_teleop

    def defer_resume(self, reason: str) -> bool:
        """Stay in HOLD, still ready to resume, and say why (e.g. leader too far from follower)."""
        with self._lock:
            if self.mode != "HOLD" or not self.resume_teleop or self.hold_reason == reason:
                return False
            return self._go("HOLD", reason)

    def fresh_command(self, teleop_requested: bool) -> bool:
        """Fresh commands after a watchdog hold resume TELEOP if the operator still asks for it."""
        with self._lock:
            if self.mode == "HOLD" and self.resume_teleop and teleop_requested:
                self.resume_teleop = False
                return self._go("TELEOP", "fresh commands")
            return False

    def fault(self, reason: str) -> bool:
        with self._lock:
            if self.mode in ("ESTOP", "DISABLED"):
                return False
            self.resume_teleop = False
            return self._go("HOLD", f"fault: {reason}")

    def snapshot(self) -> tuple[str, str]:
        with self._lock:
            return self.mode, self.hold_reason
