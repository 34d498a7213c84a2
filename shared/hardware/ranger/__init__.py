"""AgileX Ranger Mini V3 base: CAN protocol V2 frames, the driver, and simulated firmware.

* :mod:`.protocol` - encoders/decoders of 0x111, 0x141, 0x211, 0x221, 0x271, 0x281, 0x291, 0x311, 0x421, 0x441,
  and the motion-mode kinematics.
* :mod:`.driver` - :class:`~.driver.RangerBase`: twist in, motion modes and a >= 50 Hz 0x111 stream out.
* :mod:`.sim` - :class:`~.sim.SimRanger`: the base's firmware on a python-can virtual channel.
"""

from .driver import RangerBase, RangerState, TwistPlan, plan_twist
from .protocol import MotionCommand, MotionMode, RangerId
from .sim import SimRanger, SimRangerConfig

__all__ = [
    "MotionCommand",
    "MotionMode",
    "RangerBase",
    "RangerId",
    "RangerState",
    "SimRanger",
    "SimRangerConfig",
    "TwistPlan",
    "plan_twist",
]
