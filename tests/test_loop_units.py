"""The loop's conversions, against hand arithmetic of the DESIGN.md robot conventions."""

import math

import pytest

from protocols import gx1
from twip_hil.config import ImuConfig
from twip_hil.loop import Mounting, motor_currents_mA, wheel_speed_rad_s
from twip_hil.model import TwipParams

P = TwipParams()
POLARITIES = (1, -1)


def test_one_newton_metre_is_half_per_motor_through_the_gear():
    # 0.5 N m per motor / (0.0139 N m/A x 66 x 0.70 = 0.64218 N m/A) = 0.77860 A
    left, right = motor_currents_mA(1.0, P, POLARITIES)
    assert left == 779
    assert right == -779


def test_currents_saturate_at_int16():
    assert motor_currents_mA(1e6, P, POLARITIES) == (32767, -32768)


def test_wheel_speed_averages_both_wheels_with_polarity():
    # 660 rpm at the motor = 10 rpm at the wheel = 1.0472 rad/s; right mirrored.
    assert wheel_speed_rad_s((660, -660), P, POLARITIES) == pytest.approx(2 * math.pi * 10 / 60)
    assert wheel_speed_rad_s((660, 660), P, POLARITIES) == 0.0


def _sample(pitch_rad=0.1, rate=(0.01, 0.2, 0.03)):
    return gx1.EulerAccelRate(0.3, pitch_rad, -0.5, (0.0, 0.0, -9.8), rate, 7)


def test_default_mounting_is_pitch_and_rate_about_y():
    theta, theta_dot = Mounting(ImuConfig())(_sample())
    assert (theta, theta_dot) == (0.1, 0.2)


def test_mounting_axis_sign_and_offset():
    m = Mounting(ImuConfig(angle="roll", rate_axis="x", sign=-1, offset_deg=10.0))
    theta, theta_dot = m(_sample())
    assert theta == pytest.approx(-0.3 - math.radians(10.0))
    assert theta_dot == -0.01
