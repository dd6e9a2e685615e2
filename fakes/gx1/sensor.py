"""What the emulated 3DM-GX1 measures: the plant's orientation as the unit is mounted, with
noise and a gyro bias, made into the data replies that ``protocols.gx1`` scales and quantizes
exactly as the device does.

Mounting (default): pitch = theta, the rate about Y = theta_dot; roll and yaw and their rates
are zero. Sensor frame x forward, y right, z down, so the accelerometer reads the specific
force of gravity (g sin theta, 0, -g cos theta): (0, 0, -1 g) when level. The plant's own
accelerations are not added. Noise and gyro bias come from a seeded RNG (``NO_NOISE`` gives
the quantized truth). Choices where the public sources say nothing (docs/protocols.md): tare
re-references the orientation outputs only, not the vectors; raw sensor bits are modelled as
12-bit ADC counts around 2048.
"""

from __future__ import annotations

import math
import random
import threading
from dataclasses import dataclass

from fakes.world import World
from protocols import gx1
from protocols.gx1 import Command, GainScales

EARTH_FIELD_GAUSS = (0.2, 0.0, 0.45)  # north, east, down: a mid-latitude field
SAMPLES_KEPT = 256  # cycles of samples remembered (catch-up on a simulated clock)


@dataclass(frozen=True)
class Gx1Noise:
    """Standard deviations: white noise per sample, and a gyro bias drawn once per device."""

    angle_rad: float = math.radians(0.05)
    rate_rad_s: float = math.radians(0.2)
    accel_mps2: float = 0.02
    mag_gauss: float = 0.001
    gyro_bias_rad_s: float = math.radians(0.1)


NO_NOISE = Gx1Noise(0.0, 0.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True, slots=True)
class Sample:
    """The device's computation for one cycle: the plant's truth and this cycle's noise."""

    cycle: int
    theta_rad: float
    theta_dot_rad_s: float
    angle_noise: gx1.Vec3
    accel_noise: gx1.Vec3
    rate_noise: gx1.Vec3
    mag_noise: gx1.Vec3


class SensorModel:
    """The plant sampled once per calculation cycle, and the outputs computed from a sample.

    A cycle's noise depends on the seed and the cycle only, so that a sample taken late (the
    frames a simulated clock catches up on) is the one the cycle would have had. Samples are
    asked for from the reactor's thread and, on a simulated clock, from the clock's.
    """

    def __init__(self, world: World, gains: GainScales, noise: Gx1Noise, seed: int) -> None:
        self.gains = gains
        self._world = world
        self._noise = noise
        self._seed = seed
        bias_rng = random.Random(seed)
        bias_std = noise.gyro_bias_rad_s
        self.gyro_bias_rad_s: gx1.Vec3 = (
            bias_rng.gauss(0.0, bias_std),
            bias_rng.gauss(0.0, bias_std),
            bias_rng.gauss(0.0, bias_std),
        )
        self._tare_pitch_rad: float | None = None
        self._captured_bias_rad_s: gx1.Vec3 = (0.0, 0.0, 0.0)
        self._samples: dict[int, Sample] = {}
        self._lock = threading.Lock()

    def sample(self, k: int) -> Sample:
        """Cycle ``k``'s sample, taken from the plant the first time it is asked for."""
        with self._lock:
            sample = self._samples.get(k)
            if sample is not None:
                return sample
            snap = self._world.snapshot()
            rng = random.Random(self._seed * 0x1_0000_0000 + k)
            n = self._noise

            def draw(std: float) -> gx1.Vec3:
                if std == 0.0:
                    return (0.0, 0.0, 0.0)
                return (rng.gauss(0.0, std), rng.gauss(0.0, std), rng.gauss(0.0, std))

            sample = Sample(
                k,
                snap.theta_rad,
                snap.theta_dot_rad_s,
                draw(n.angle_rad),
                draw(n.accel_mps2),
                draw(n.rate_rad_s),
                draw(n.mag_gauss),
            )
            self._samples[k] = sample
            if len(self._samples) > SAMPLES_KEPT:
                for old in [c for c in self._samples if c <= k - SAMPLES_KEPT]:
                    del self._samples[old]
            return sample

    # --- what the commands change -----------------------------------------------------------

    def tare(self, s: Sample) -> None:
        """Re-reference the pitch output to the one measured in ``s``."""
        self._tare_pitch_rad = s.theta_rad + s.angle_noise[1]

    def remove_tare(self) -> None:
        self._tare_pitch_rad = None

    def capture_bias(self, s: Sample) -> None:
        """Take the gyro's reading at ``s`` as its bias: a moving unit captures its motion too."""
        b = self.gyro_bias_rad_s
        self._captured_bias_rad_s = (b[0], b[1] + s.theta_dot_rad_s, b[2])

    # --- the outputs ------------------------------------------------------------------------

    def euler(self, s: Sample) -> gx1.Vec3:
        pitch = s.theta_rad - (self._tare_pitch_rad or 0.0)
        n = s.angle_noise
        return (n[0], pitch + n[1], n[2])

    @staticmethod
    def accel(s: Sample) -> gx1.Vec3:
        g = gx1.STANDARD_GRAVITY_MPS2
        n = s.accel_noise
        return (g * math.sin(s.theta_rad) + n[0], n[1], -g * math.cos(s.theta_rad) + n[2])

    def rate(self, s: Sample, *, compensated: bool) -> gx1.Vec3:
        b, n = self.gyro_bias_rad_s, s.rate_noise
        c = self._captured_bias_rad_s if compensated else (0.0, 0.0, 0.0)
        return (b[0] - c[0] + n[0], s.theta_dot_rad_s + b[1] - c[1] + n[1], b[2] - c[2] + n[2])

    @staticmethod
    def mag(s: Sample) -> gx1.Vec3:
        c, sn = math.cos(s.theta_rad), math.sin(s.theta_rad)
        north, east, down = EARTH_FIELD_GAUSS
        n = s.mag_noise
        return (c * north - sn * down + n[0], east + n[1], sn * north + c * down + n[2])

    def mag_counts(self, s: Sample) -> list[int]:
        per = self.gains.mag_gauss_per_count
        return [gx1.quantize(v, per) for v in self.mag(s)]

    def reply(self, command: Command, s: Sample) -> bytes:
        """The frame of a data command for one sample (b"" for a command that is none)."""
        ticks = s.cycle & 0xFFFF
        g = self.gains
        if command == Command.EULER_ACCEL_RATE:
            roll, pitch, yaw = self.euler(s)
            rate = self.rate(s, compensated=True)
            return gx1.encode_reply(
                gx1.EulerAccelRate(roll, pitch, yaw, self.accel(s), rate, ticks), g
            )
        if command in (Command.INST_EULER, Command.GYRO_STAB_EULER):
            return gx1.encode_reply(gx1.EulerAngles(command, *self.euler(s), ticks), g)
        if command in (Command.GYRO_STAB_VECTORS, Command.INST_VECTORS):
            rate = self.rate(s, compensated=command == Command.GYRO_STAB_VECTORS)
            reply = gx1.Vectors(command, self.mag(s), self.accel(s), rate, ticks)
            return gx1.encode_reply(reply, g)
        if command in (Command.INST_QUATERNION, Command.GYRO_STAB_QUATERNION):
            return gx1.encode_reply(gx1.Quaternion(command, _quaternion(*self.euler(s)), ticks))
        if command in (Command.GYRO_STAB_QUAT_VECTORS, Command.GYRO_STAB_QUAT_INST_VECTORS):
            compensated = command == Command.GYRO_STAB_QUAT_VECTORS
            reply = gx1.QuaternionVectors(
                command,
                _quaternion(*self.euler(s)),
                self.mag(s),
                self.accel(s),
                self.rate(s, compensated=compensated),
                ticks,
            )
            return gx1.encode_reply(reply, g)
        if command in (Command.INST_MATRIX, Command.GYRO_STAB_MATRIX):
            return gx1.encode_reply(gx1.OrientationMatrix(command, _matrix(*self.euler(s)), ticks))
        if command == Command.RAW_SENSOR_BITS:
            rate = self.rate(s, compensated=False)
            mag = _adc(self.mag(s), g.mag_gauss_per_count)
            accel = _adc(self.accel(s), g.accel_mps2_per_count)
            reply = gx1.RawSensorBits(mag, accel, _adc(rate, g.rate_rad_s_per_count), ticks)
            return gx1.encode_reply(reply)
        return b""


def _adc(values: gx1.Vec3, per_count: float) -> tuple[int, int, int]:
    """12-bit counts around mid-scale 2048, spanning the scaled output's range (a model)."""
    a, b, c = (2048 + (gx1.quantize(v, per_count) >> 4) for v in values)
    return (min(a, 4095), min(b, 4095), min(c, 4095))


def _quaternion(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """Sensor-to-earth rotation (scalar first) of the Z-Y-X Euler angles."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


def _matrix(roll: float, pitch: float, yaw: float) -> tuple[gx1.Vec3, gx1.Vec3, gx1.Vec3]:
    """Earth-to-sensor rotation of the Z-Y-X Euler angles: v_sensor = M v_earth."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    return (
        (cp * cy, cp * sy, -sp),
        (sr * sp * cy - cr * sy, sr * sp * sy + cr * cy, sr * cp),
        (cr * sp * cy + sr * sy, cr * sp * sy - sr * cy, cr * cp),
    )
