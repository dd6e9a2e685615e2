"""The replies (device to host), one dataclass per layout, in SI units."""

from __future__ import annotations

from dataclasses import dataclass

from protocols.gx1._commands import Command
from protocols.gx1._scaling import Counts3, Vec3


@dataclass(frozen=True, slots=True)
class EulerAngles:
    """0x0D (instantaneous) or 0x0E (gyro-stabilized)."""

    command: Command
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    timer_ticks: int


@dataclass(frozen=True, slots=True)
class EulerAccelRate:
    """0x31: gyro-stabilized Euler angles, acceleration and compensated angular rate."""

    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    accel_mps2: Vec3
    rate_rad_s: Vec3
    timer_ticks: int


@dataclass(frozen=True, slots=True)
class Vectors:
    """0x02 (gyro-stabilized) or 0x03 (instantaneous): magnetic field, accel, angular rate."""

    command: Command
    mag_gauss: Vec3
    accel_mps2: Vec3
    rate_rad_s: Vec3
    timer_ticks: int


@dataclass(frozen=True, slots=True)
class RawSensorBits:
    """0x01: unscaled, unsigned ADC counts."""

    mag: Counts3
    accel: Counts3
    rate: Counts3
    timer_ticks: int


@dataclass(frozen=True, slots=True)
class Quaternion:
    """0x04 (instantaneous) or 0x05 (gyro-stabilized); q = (q0, q1, q2, q3), q0 scalar."""

    command: Command
    q: tuple[float, float, float, float]
    timer_ticks: int


@dataclass(frozen=True, slots=True)
class QuaternionVectors:
    """0x0C (stabilized vectors) or 0x12 (instantaneous vectors) with the stabilized q."""

    command: Command
    q: tuple[float, float, float, float]
    mag_gauss: Vec3
    accel_mps2: Vec3
    rate_rad_s: Vec3
    timer_ticks: int


@dataclass(frozen=True, slots=True)
class OrientationMatrix:
    """0x0A (instantaneous) or 0x0B (gyro-stabilized); ``m[i][j]``, sent column by column."""

    command: Command
    m: tuple[Vec3, Vec3, Vec3]
    timer_ticks: int


@dataclass(frozen=True, slots=True)
class Temperature:
    """0x07."""

    temperature_C: float
    timer_ticks: int


@dataclass(frozen=True, slots=True)
class CommandAck:
    """The 5-byte reply of 0x06, 0x0F, 0x11 and 0x40 (its word taken to be TimerTicks)."""

    command: Command
    timer_ticks: int


@dataclass(frozen=True, slots=True)
class ContinuousAck:
    """0x10: the command now streamed (0 when stopped)."""

    streamed: int
    timer_ticks: int


@dataclass(frozen=True, slots=True)
class EepromValue:
    """0x28, or legacy 0x08 (``timer_ticks`` None: bare word, no checksum).

    ``address`` is what the host asked for; the reply itself does not carry it.
    """

    address: int | None
    value: int
    timer_ticks: int | None


@dataclass(frozen=True, slots=True)
class EepromWritten:
    """0x29 (value echo, TimerTicks), or legacy 0x09 (``timer_ticks`` None: bare echo)."""

    address: int | None
    value: int
    timer_ticks: int | None


@dataclass(frozen=True, slots=True)
class HardIronData:
    """0x41: the magnetic field, and the minimum and maximum collected so far."""

    mag_gauss: Vec3
    mag_min_gauss: Vec3
    mag_max_gauss: Vec3
    timer_ticks: int


@dataclass(frozen=True, slots=True)
class HardIronOffset:
    """0x42: computed offsets, in magnetometer counts (their scaling is not documented)."""

    offset_counts: Counts3
    timer_ticks: int


@dataclass(frozen=True, slots=True)
class FirmwareVersion:
    """0xF0: decimal firmware number, shown as major.minor.build (#.#.##)."""

    number: int

    @property
    def version(self) -> str:
        n = self.number
        return f"{n // 1000}.{(n % 1000) // 100}.{n % 100:02d}"


@dataclass(frozen=True, slots=True)
class SerialNumber:
    """0xF1."""

    number: int


Reply = (
    EulerAngles
    | EulerAccelRate
    | Vectors
    | RawSensorBits
    | Quaternion
    | QuaternionVectors
    | OrientationMatrix
    | Temperature
    | CommandAck
    | ContinuousAck
    | EepromValue
    | EepromWritten
    | HardIronData
    | HardIronOffset
    | FirmwareVersion
    | SerialNumber
)
