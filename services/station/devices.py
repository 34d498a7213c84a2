"""The station's device seam lives in :mod:`tripilot.shared.devices` (drivers implement it there)."""

from tripilot.shared.devices import (
    PEDAL_AXES,
    LeaderArms,
    LeaderCommand,
    LeaderSample,
    OperatorDriven,
    PedalCommand,
    PedalDevice,
    PedalSample,
)

__all__ = [
    "PEDAL_AXES",
    "LeaderArms",
    "LeaderCommand",
    "LeaderSample",
    "OperatorDriven",
    "PedalCommand",
    "PedalDevice",
    "PedalSample",
]
