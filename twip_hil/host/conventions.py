"""The robot's conventions (docs/configuration.md, the defaults): torque to the two motor currents,
wheel velocities to phi_dot, an IMU sample to theta and theta_dot as the IMU is mounted."""

from __future__ import annotations

import math

from protocols import gx1
from twip_hil.control.model import TwipParams
from twip_hil.host.config import ImuConfig

RPM_TO_RAD_S = 2.0 * math.pi / 60.0
INT16_MIN, INT16_MAX = -0x8000, 0x7FFF


def motor_currents_mA(tau_Nm: float, p: TwipParams, polarities: tuple[int, int]) -> tuple[int, int]:
    """The two setpoints for a pair torque: half each, through Kt x gear x efficiency."""
    amps = 0.5 * tau_Nm / p.wheel_torque_per_A
    return tuple(  # type: ignore[return-value]
        max(INT16_MIN, min(INT16_MAX, round(1000.0 * amps * polarity))) for polarity in polarities
    )


def wheel_speed_rad_s(rpms: tuple[int, int], p: TwipParams, polarities: tuple[int, int]) -> float:
    """phi_dot: the mean of both wheels, motor rpm through the gear, each with its polarity."""
    left, right = rpms
    pl, pr = polarities
    return 0.5 * (left * pl + right * pr) / p.gear * RPM_TO_RAD_S


class Mounting:
    """theta and theta_dot from an IMU sample: which angle and rate axis, sign, offset."""

    def __init__(self, imu: ImuConfig) -> None:
        self._angle = f"{imu.angle}_rad"
        self._axis = "xyz".index(imu.rate_axis)
        self._sign = float(imu.sign)
        self._offset_rad = math.radians(imu.offset_deg)

    def __call__(self, sample: gx1.EulerAccelRate) -> tuple[float, float]:
        theta = self._sign * getattr(sample, self._angle) - self._offset_rad
        return theta, self._sign * sample.rate_rad_s[self._axis]
