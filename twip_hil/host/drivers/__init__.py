"""Host-side devices over pyserial: the 3DM-GX1 IMU and the EPOS drives.

The codecs in ``protocols`` do the framing; these classes own a port each and move bytes.
Nothing here knows whether the far end is hardware or an emulated device. By concern:
``ports`` (opening, reading, writing, waiting), ``imu`` (the 3DM-GX1), ``line`` (one EPOS
line's transactions), ``exchange`` (every line served at once), ``drive`` (an EPOS in
current mode); the names below are the package's face.
"""

from twip_hil.host.drivers.drive import (
    DriveInfo,
    EposDrive,
    acknowledged,
    restore_frame_timeout,
    set_frame_timeout,
)
from twip_hil.host.drivers.errors import DeviceFault, DeviceRefused, LineLost, NoAnswer
from twip_hil.host.drivers.exchange import Exchange
from twip_hil.host.drivers.imu import Gx1Imu, ImuInfo
from twip_hil.host.drivers.line import EposLine, Pending, describe_request
from twip_hil.host.drivers.ports import LeanSerial, Port, drain, ftdi_latency_timer_ms, open_port

__all__ = [
    "DeviceFault",
    "DeviceRefused",
    "DriveInfo",
    "EposDrive",
    "EposLine",
    "Exchange",
    "Gx1Imu",
    "ImuInfo",
    "LeanSerial",
    "LineLost",
    "NoAnswer",
    "Pending",
    "Port",
    "acknowledged",
    "describe_request",
    "drain",
    "ftdi_latency_timer_ms",
    "open_port",
    "restore_frame_timeout",
    "set_frame_timeout",
]
