"""The loop's conversions against hand arithmetic (conventions: docs/configuration.md)."""

import math

import pytest

from protocols import gx1
from twip_hil.control.model import TwipParams
from twip_hil.host.config import ImuConfig
from twip_hil.host.conventions import Mounting, motor_currents_mA, wheel_speed_rad_s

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


def _tilt(**loop):
    import dataclasses

    from twip_hil.host.config import LoopConfig
    from twip_hil.host.loop.monitor import TiltWatch

    return TiltWatch(dataclasses.replace(LoopConfig(), **loop))


def test_a_robot_lying_at_the_tilt_limit_faults_despite_a_noisy_reading():
    from twip_hil.host.loop import Fault

    tilt = _tilt(tilt_limit_deg=100.0, tilt_grace_s=0.5)
    readings = [100.05, 99.9, 100.1, 99.8, 100.0, 99.95]  # noise around the ground angle
    with pytest.raises(Fault, match=r"beyond the 100 deg limit for 0\.5 s"):
        for k in range(100):
            tilt.check(math.radians(readings[k % len(readings)]), 0.01 * k)


def test_a_tilt_that_comes_back_inside_the_limit_restarts_the_grace():
    tilt = _tilt(tilt_limit_deg=30.0, tilt_grace_s=0.5)
    for k in range(100):  # 0.4 s out, 0.2 s well inside, again and again: never 0.5 s out
        theta_deg = 35.0 if (k % 60) < 40 else 20.0
        tilt.check(math.radians(theta_deg), 0.01 * k)


@pytest.mark.parametrize(("count", "faults"), [(18204, True), (18203, True), (18202, False)])
def test_a_limit_at_the_ground_faults_a_reading_a_count_short_of_it(count: int, faults: bool):
    # 100 deg is 18204.4 counts of 360/65536 deg: a robot lying there reads 18204 (99.9976).
    from twip_hil.host.loop import Fault

    tilt = _tilt(tilt_limit_deg=100.0, tilt_grace_s=0.5)
    theta = count * gx1.ANGLE_RAD_PER_COUNT
    try:
        for k in range(100):  # a steady reading for a second
            tilt.check(theta, 0.01 * k)
    except Fault as exc:
        assert faults and "beyond the 100 deg limit for 0.5 s" in str(exc)
    else:
        assert not faults
