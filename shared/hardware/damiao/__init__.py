"""Damiao DM-J4310-2EC motors: wire protocol, driver (one motor, the 3-axis pedal) and simulated firmware."""

from .driver import DamiaoMotor, DamiaoPedal, DmMitSent, MotorFeedback
from .protocol import MotorLimits
from .sim import SimDamiaoBus, SimDamiaoMotor, SimDamiaoParams

__all__ = [
    "DamiaoMotor",
    "DamiaoPedal",
    "DmMitSent",
    "MotorFeedback",
    "MotorLimits",
    "SimDamiaoBus",
    "SimDamiaoMotor",
    "SimDamiaoParams",
]
