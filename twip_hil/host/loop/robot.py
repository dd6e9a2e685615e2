"""The host side of the robot: what the loop drives."""

from __future__ import annotations

from dataclasses import dataclass

from twip_hil.host.drivers import EposDrive, Exchange, Gx1Imu


@dataclass
class HostRobot:
    """The opened devices: the IMU, both drives, and the exchange that serves their lines."""

    imu: Gx1Imu
    left: EposDrive
    right: EposDrive
    exchange: Exchange
