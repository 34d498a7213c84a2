"""Real hardware drivers, each with simulated firmware that speaks the same bytes.

Every CAN driver sits on :mod:`.canbus` (bus opening, a receive thread with
dispatch by arbitration id, fault detection and reconnection). The simulated
devices (``piper.sim``, ``damiao.sim``, ...) attach to python-can's in-process
``virtual`` interface, so hardware-free runs and tests exercise the exact frames
a real rig would see.
"""
