"""SLAMTEC RPLIDAR C1: serial protocol, the driver, and simulated firmware on a pseudo-terminal.

* :mod:`.protocol` - requests, descriptors, payloads, the resynchronising node parser, dense capsules.
* :mod:`.driver` - :class:`~.driver.C1Lidar`: connect, scan, revolutions, stall detection and recovery.
* :mod:`.sim` - :class:`~.sim.SimC1`: the C1's firmware on a pty, ray-casting a 2-D world.
"""

from .driver import C1Lidar, LidarStats
from .protocol import NodeStreamParser, RevolutionAssembler
from .sim import Segment, SimC1, SimC1Config, box_segments, room_world

__all__ = [
    "C1Lidar",
    "LidarStats",
    "NodeStreamParser",
    "RevolutionAssembler",
    "Segment",
    "SimC1",
    "SimC1Config",
    "box_segments",
    "room_world",
]
