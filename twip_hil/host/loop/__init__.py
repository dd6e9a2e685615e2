"""The fixed-rate loop with its safety and timing, against the host side of the robot.

By concern: ``runner`` (set up, arm, loop, shut down), ``setup`` (the devices' set-up and
safe stop), ``arming`` (the wait to arm), ``cycles`` (a cycle: read, control, write, log),
``deadlines`` (the cycles' clock), ``monitor`` (IMU staleness and tilt), ``drives`` (both
drives' transactions of a cycle); the names below are the package's face.
"""

from twip_hil.host.loop.faults import Fault
from twip_hil.host.loop.robot import HostRobot
from twip_hil.host.loop.runner import Runner

__all__ = ["Fault", "HostRobot", "Runner"]
