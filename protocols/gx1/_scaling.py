"""Units: the device's counts to SI values and back (angles rad, acceleration m/s^2, angular
rate rad/s, magnetic field Gauss, temperature deg C), with the unit's gain scales.

The device reports acceleration in g; 1 g = 9.80665 m/s^2, the standard gravity that
defines the g unit, rather than the rounded 9.81 some drivers use.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from protocols.errors import Gx1Error

STANDARD_GRAVITY_MPS2 = 9.80665
GAIN_DIVISOR = 32_768_000  # vector = int16 * GainScale / 32 768 000 (in g, rad/s, Gauss)
ANGLE_RAD_PER_COUNT = 2.0 * math.pi / 65536.0  # Euler angles: 360 deg / 2^16
UNIT_PER_COUNT = 1.0 / 8192.0  # quaternion and matrix elements: 1.0 = 8192
DEFAULT_TICK_S = 0.0065536  # TimerTicks period and calculation cycle at the EEPROM defaults


@dataclass(frozen=True, slots=True)
class GainScales:
    """The unit's vector gain scales (EEPROM 230 accel, 130 gyro, 232 mag); unit-specific."""

    accel: int = 7000
    gyro: int = 8500
    mag: int = 2000

    def __post_init__(self) -> None:
        for name in ("accel", "gyro", "mag"):
            value = getattr(self, name)
            if not isinstance(value, int) or not 0 < value <= 0xFFFF:
                raise Gx1Error(f"{name} gain scale must be an integer in 1..65535, got {value!r}")

    @property
    def accel_mps2_per_count(self) -> float:
        return self.accel / GAIN_DIVISOR * STANDARD_GRAVITY_MPS2

    @property
    def rate_rad_s_per_count(self) -> float:
        return self.gyro / GAIN_DIVISOR

    @property
    def mag_gauss_per_count(self) -> float:
        return self.mag / GAIN_DIVISOR


DEFAULT_GAINS = GainScales()

Vec3 = tuple[float, float, float]
Counts3 = tuple[int, int, int]


def quantize(value: float, per_count: float) -> int:
    """The int16 word for ``value``: round to nearest, saturate at -32768..32767."""
    x = value / per_count
    if x != x:
        raise Gx1Error(f"cannot quantize {value!r}")
    return round(-32768.0 if x < -32768.0 else 32767.0 if x > 32767.0 else x)


def angle_count(rad: float) -> int:
    """The int16 word of an Euler angle: round to nearest, wrap at +-180 degrees."""
    if not math.isfinite(rad):
        raise Gx1Error(f"cannot quantize angle {rad!r}")
    return (round(rad / ANGLE_RAD_PER_COUNT) + 32768) % 65536 - 32768


def counts3(values: Sequence[float], per_count: float) -> list[int]:
    """The three int16 words of a vector, each ``quantize``d."""
    if len(values) != 3:
        raise Gx1Error(f"expected 3 components, got {len(values)}")
    return [quantize(v, per_count) for v in values]


def temperature_count(temperature_C: float) -> int:
    """Raw temperature word for a temperature: inverse of ((raw * 5/65536) - 0.5) * 100."""
    return quantize(temperature_C / 100.0 + 0.5, 5.0 / 65536.0)


class PerCount:
    """Per-count factors of one GainScales, precomputed for the hot path."""

    __slots__ = ("accel", "gains", "mag", "rate")

    def __init__(self, gains: GainScales) -> None:
        self.gains = gains
        self.accel = gains.accel_mps2_per_count
        self.rate = gains.rate_rad_s_per_count
        self.mag = gains.mag_gauss_per_count
