"""An emulated 3DM-GX1 IMU on a pty line, reading its orientation from the running plant.

Mounting (default): pitch = theta, the rate about Y = theta_dot; roll and yaw and their rates
are zero. Sensor frame x forward, y right, z down, so the accelerometer reads the specific
force of gravity (g sin theta, 0, -g cos theta): (0, 0, -1 g) when level. The plant's own
accelerations are not added. Every reply is quantized by ``protocols.gx1`` exactly as the
device scales; noise and gyro bias come from a seeded RNG, and ``noise=False`` gives the
quantized truth.

Time: the device counts internal calculation cycles from power-up (construction); the timer
ticks once per cycle and every reply carries the sample of the latest cycle at or before the
time it is answered. Continuous mode sends the ack, then one frame per cycle, never two for
the same cycle, one after the other on the line (so never faster than the wire either). On
a real-time clock a late device skips the cycles it missed; on a simulated clock it samples
the plant at each cycle as the clock advances and, when it wakes, sends the frames of every
cycle that has passed (spaced by at least their wire time in simulated time). The plant is
sampled exactly at each cycle when the IMU is started before the world (its clock subscription
then runs first and advances the world to each cycle's time); started after, the cycles passed
in one clock advance all see the plant as at the end of that advance.

Choices where the public sources say nothing (docs/protocols.md): the stop command
``10 00 00`` gets no reply (``ack_stop=True`` sends ``10 00 00 TT CS``); EEPROM writes are
stored and echoed but, like the real unit's calculation-cycle settings, take effect only at
the next power-up (a new device built with ``eeprom=``); tare re-references the orientation
outputs only, not the vectors; a capture of the gyro bias takes ``bias_capture_s`` during
which the device streams nothing and answers nothing, then replies and works through what
came in meanwhile; raw sensor bits are modelled as 12-bit ADC counts around 2048; the
hard-iron offsets are computed and reported but not applied.
"""

from __future__ import annotations

import math
import random
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass

from fakes.errors import EmulationError
from fakes.faults import DeviceFaults
from fakes.ports import Line
from fakes.reactor import Timer
from fakes.world import Clock, World
from protocols import BITS_PER_BYTE, gx1
from protocols.gx1 import Command, EepromAddress, GainScales

FIRMWARE_NUMBER = 3105  # shown as 3.1.05; unit-specific values, chosen for the emulator
SERIAL_NUMBER = 1234
MODEL_NUMBER = 1  # read at EEPROM 234; clients only check that it is positive
EARTH_FIELD_GAUSS = (0.2, 0.0, 0.45)  # north, east, down: a mid-latitude field
_SAMPLES_KEPT = 256  # cycles of samples remembered (catch-up on a simulated clock)
_SIM_POLL_S = 0.001  # real seconds between looks at a simulated clock


def baud_code_guess(baud: int) -> int:
    """EEPROM 44 for ``baud``. Only 21 = 115200 is known; other codes are guessed as a clock
    divisor (2 419 200 / baud), which reproduces it. Unconfirmed."""
    return gx1.BAUD_CODE.get(baud, 2_419_200 // baud)


def default_eeprom(baud: int) -> dict[int, int]:
    """Factory EEPROM values the emulator serves (gain scales, calculation cycle, baud)."""
    a = EepromAddress
    return {
        a.BAUD_RATE: baud_code_guess(baud),
        a.GYRO_STABILIZATION: 1,
        a.GYRO_GAIN_SCALE: 8500,
        a.ACCEL_GAIN_SCALE: 7000,
        a.MAG_GAIN_SCALE: 2000,
        a.MODEL_NUMBER: MODEL_NUMBER,
        a.CALC_CYCLE_1: 16,
        a.CALC_CYCLE_2: 16,
        a.CALC_CYCLE_3: 256,
        a.CALC_CYCLE_4: 1,
    }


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
class _Sample:
    """The device's computation for one cycle: the plant's truth and this cycle's noise."""

    cycle: int
    theta_rad: float
    theta_dot_rad_s: float
    angle_noise: gx1.Vec3
    accel_noise: gx1.Vec3
    rate_noise: gx1.Vec3
    mag_noise: gx1.Vec3


class EmulatedGx1:
    """The IMU. ``start()`` serves ``line`` on the line's reactor; ``handle`` and ``poll`` are
    the device logic, usable without it: bytes from the host in, bytes to the host out."""

    def __init__(
        self,
        line: Line,
        world: World,
        clock: Clock,
        *,
        faults: DeviceFaults | None = None,
        seed: int = 0,
        noise: bool | Gx1Noise = True,
        eeprom: Mapping[int, int] | None = None,
        temperature_C: float = 25.0,
        bias_capture_s: float = 3.0,
        ack_stop: bool = False,
        firmware_number: int = FIRMWARE_NUMBER,
        serial_number: int = SERIAL_NUMBER,
        epoch_s: float | None = None,
    ) -> None:
        self._line = line
        self._world = world
        self._clock = clock
        self._faults = faults or DeviceFaults()
        self._t0_s = clock.now()  # power-up
        self._epoch_s = self._t0_s if epoch_s is None else epoch_s  # fault times count from here
        self._eeprom = default_eeprom(line.baud)
        for address, value in (eeprom or {}).items():
            self._eeprom[address] = value
        e, a = self._eeprom, EepromAddress
        self.cycle_s = gx1.calc_cycle_s(
            e[a.CALC_CYCLE_1], e[a.CALC_CYCLE_2], e[a.CALC_CYCLE_3], e[a.CALC_CYCLE_4]
        )
        if not self.cycle_s > 0.0:
            raise EmulationError("the calculation-cycle EEPROM values give a zero cycle")
        self.gains = GainScales(
            accel=e[a.ACCEL_GAIN_SCALE], gyro=e[a.GYRO_GAIN_SCALE], mag=e[a.MAG_GAIN_SCALE]
        )
        self._byte_s = BITS_PER_BYTE / line.baud
        self._noise = Gx1Noise() if noise is True else NO_NOISE if noise is False else noise
        self._seed = seed
        bias_rng = random.Random(seed)
        bias_std = self._noise.gyro_bias_rad_s
        self.gyro_bias_rad_s: gx1.Vec3 = (
            bias_rng.gauss(0.0, bias_std),
            bias_rng.gauss(0.0, bias_std),
            bias_rng.gauss(0.0, bias_std),
        )
        self._temperature_C = temperature_C
        self._respond_s = self._faults.respond_s
        self._bias_capture_s = bias_capture_s
        self._ack_stop = ack_stop
        self._firmware = firmware_number
        self._serial = serial_number

        self._commands = gx1.CommandParser()
        self._samples: dict[int, _Sample] = {}
        self._samples_lock = threading.Lock()
        self._streamed: Command | None = None
        self._last_frame_cycle = -1
        self._wire_free_s = -math.inf  # simulated time at which the last catch-up frame ends
        self._tare_pitch_rad: float | None = None
        self._captured_bias: gx1.Vec3 = (0.0, 0.0, 0.0)
        self._capture_done_s: float | None = None
        self._deferred: list[gx1.CommandEvent] = []  # commands that came during a bias capture
        self._mag_min: list[int] | None = None
        self._mag_max: list[int] | None = None
        self.hard_iron_offset_counts: tuple[int, int, int] = (0, 0, 0)

        self._sim_now_s = self._t0_s
        self._running = False
        self._poll_timer: Timer | None = None
        self.error: BaseException | None = None  # what ended the service, if anything

    # --- public state ------------------------------------------------------------------------

    @property
    def eeprom(self) -> dict[int, int]:
        return dict(self._eeprom)

    @property
    def streaming(self) -> Command | None:
        return self._streamed

    @property
    def unknown_bytes(self) -> int:
        """Host bytes that started no known command, plus commands with bad arguments."""
        return self._commands.unknown_bytes + self._commands.bad_arguments

    def cycle_at(self, t_s: float) -> int:
        """Index of the latest internal cycle at or before ``t_s``."""
        return max(0, math.floor((t_s - self._t0_s) / self.cycle_s + 1e-9))

    # --- service on the line's reactor ------------------------------------------------------

    def start(self) -> None:
        if self._running:
            return
        self._running = True
        if self._clock.simulated:
            self._sim_now_s = self._clock.now()
            self._sample(self.cycle_at(self._sim_now_s))
            self._clock.subscribe(self._on_advance)
        self._line.serve(self._on_bytes)
        self._schedule_poll()

    def stop(self) -> None:
        """Stop serving; idempotent. Once it returns, nothing more is sent."""
        self._running = False
        self._line.unserve()
        if self._poll_timer is not None:
            self._line.reactor.cancel(self._poll_timer)

    def _now(self) -> float:
        return self._sim_now_s if self._clock.simulated else self._clock.now()

    def _schedule_poll(self) -> None:
        """Look again when ``poll`` has something due and the line has sent what it had (a
        late device then skips the cycles it missed); on a simulated clock, every
        ``_SIM_POLL_S`` while something is due."""
        if self._poll_timer is not None:
            self._poll_timer.cancel()
            self._poll_timer = None
        due_s = self.next_due_s()
        if not self._running or due_s == math.inf:
            return
        if self._clock.simulated:
            at_s = time.monotonic() + _SIM_POLL_S
        else:
            at_s = max(time.monotonic() + due_s - self._now(), self._line.wire_free_s)
        self._poll_timer = self._line.reactor.call_at(at_s, self._on_poll)

    def _on_poll(self) -> None:
        self._poll_timer = None
        if not self._running:
            return
        try:
            out = self.poll(self._now())
            if out:
                self._line.send(out)
        except Exception as exc:  # a broken line ends the device; the owner reads .error
            self._fail(exc)
            return
        self._schedule_poll()

    def _on_bytes(self, data: bytes) -> None:
        if not self._running:
            return
        try:
            out = self.handle(data, self._now())
            if out:  # once the command has arrived, and a slow device has thought
                start_s = self._line.arrived_s
                if self._respond_s > 0.0 and not self._clock.simulated:
                    start_s = max(start_s, time.monotonic() + self._respond_s)
                self._line.send(out, start_s)
        except Exception as exc:  # a broken line ends the device; the owner reads .error
            self._fail(exc)
            return
        self._schedule_poll()

    def _fail(self, exc: Exception) -> None:
        self.error = exc
        self._running = False
        self._line.unserve()

    def _on_advance(self, t_s: float) -> None:
        """Simulated clock: sample the plant at every cycle the clock has just passed."""
        if not self._running:
            return
        last = self.cycle_at(self._sim_now_s)
        now = self.cycle_at(t_s)
        for k in range(max(last + 1, now - _SAMPLES_KEPT + 1), now + 1):
            self._world.advance_to(self._t0_s + k * self.cycle_s)
            self._sample(k)
        self._sim_now_s = t_s

    # --- device logic (no threads) -----------------------------------------------------------

    def next_due_s(self) -> float:
        """When ``poll`` next has something to send: the next cycle, or the capture's end."""
        if self._capture_done_s is not None:
            return self._capture_done_s
        if self._streamed is not None:
            return self._t0_s + (self._last_frame_cycle + 1) * self.cycle_s
        return math.inf

    def handle(self, data: bytes, now: float) -> bytes:
        """Host bytes received at ``now``; returns the replies to send."""
        return self._process(self._commands.feed(data), now)

    def poll(self, now: float) -> bytes:
        """What is due at ``now`` without new input: a finished capture, stream frames."""
        out = bytearray()
        if self._capture_done_s is not None:
            if now < self._capture_done_s:
                return b""
            out += self._finish_capture(now)
            deferred, self._deferred = self._deferred, []
            out += self._process(deferred, now)
        if self._streamed is not None and self._capture_done_s is None:
            out += self._frames_due(now)
        return b"" if self._silent(now) else bytes(out)

    def _process(self, events: list[gx1.CommandEvent], now: float) -> bytes:
        out = bytearray()
        for i, event in enumerate(events):
            if self._capture_done_s is not None:  # busy capturing: the rest waits
                self._deferred.extend(events[i:])
                break
            out += self._answer(event, now)
        return b"" if self._silent(now) else bytes(out)

    def _silent(self, now: float) -> bool:
        at_s = self._faults.silent_at_s
        return at_s is not None and now - self._epoch_s >= at_s

    def _frames_due(self, now: float) -> bytes:
        current = self.cycle_at(now)
        if current <= self._last_frame_cycle:
            return b""
        frame_s = gx1.REPLY_LENGTH[self._streamed] * self._byte_s
        if not self._clock.simulated:  # real time: the latest cycle only; the line paces it
            self._last_frame_cycle = current
            return self._reply(self._streamed, self._sample(current))
        out = bytearray()
        first = max(self._last_frame_cycle + 1, current - _SAMPLES_KEPT + 1)
        for k in range(first, current + 1):
            t_k = self._t0_s + k * self.cycle_s
            if t_k >= self._wire_free_s:
                out += self._reply(self._streamed, self._sample(k))
                self._wire_free_s = t_k + frame_s
        self._last_frame_cycle = current
        return bytes(out)

    def _answer(self, event: gx1.CommandEvent, now: float) -> bytes:
        k = self.cycle_at(now)
        ticks = k & 0xFFFF
        match event:
            case gx1.Poll(Command.NULL):
                return b""
            case gx1.Poll(Command.CAPTURE_GYRO_BIAS):
                self._capture_done_s = now + self._bias_capture_s
                return b""
            case gx1.Poll(Command.FIRMWARE_VERSION):
                return gx1.encode_reply(gx1.FirmwareVersion(self._firmware))
            case gx1.Poll(Command.SERIAL_NUMBER):
                return gx1.encode_reply(gx1.SerialNumber(self._serial))
            case gx1.Poll(Command.TEMPERATURE):
                return gx1.encode_reply(gx1.Temperature(self._temperature_C, ticks))
            case gx1.Poll(Command.COLLECT_HARD_IRON):
                return self._collect_hard_iron(self._sample(k), ticks)
            case gx1.Poll(command):
                return self._reply(command, self._sample(k))
            case gx1.Tare():
                sample = self._sample(k)
                self._tare_pitch_rad = sample.theta_rad + sample.angle_noise[1]
                return gx1.encode_reply(gx1.CommandAck(Command.TARE, ticks))
            case gx1.RemoveTare():
                self._tare_pitch_rad = None
                return gx1.encode_reply(gx1.CommandAck(Command.REMOVE_TARE, ticks))
            case gx1.ReadEeprom(address, legacy):
                value = self._eeprom.get(address, 0)
                return gx1.encode_reply(gx1.EepromValue(address, value, None if legacy else ticks))
            case gx1.WriteEeprom(address, value, legacy):
                self._eeprom[address] = value
                reply = gx1.EepromWritten(address, value, None if legacy else ticks)
                return gx1.encode_reply(reply)
            case gx1.SetContinuous(0):
                self._streamed = None
                if self._ack_stop:
                    return gx1.encode_reply(gx1.ContinuousAck(0, ticks))
                return b""
            case gx1.SetContinuous(streamed):
                self._streamed = Command(streamed)
                self._last_frame_cycle = k  # the first frame comes with the next cycle
                self._wire_free_s = now + gx1.REPLY_LENGTH[Command.CONTINUOUS] * self._byte_s
                return gx1.encode_reply(gx1.ContinuousAck(streamed, ticks))
            case gx1.InitHardIron():
                counts = self._mag_counts(self._sample(k))
                self._mag_min, self._mag_max = list(counts), list(counts)
                return gx1.encode_reply(gx1.CommandAck(Command.INIT_HARD_IRON, ticks))
            case gx1.ComputeHardIron(two_d):
                lo, hi = self._mag_min or [0, 0, 0], self._mag_max or [0, 0, 0]
                offset = [round((a + b) / 2) for a, b in zip(lo, hi, strict=True)]
                if two_d:
                    offset[2] = 0
                self.hard_iron_offset_counts = (offset[0], offset[1], offset[2])
                return gx1.encode_reply(gx1.HardIronOffset(self.hard_iron_offset_counts, ticks))
        return b""  # unknown bytes and bad arguments get no answer

    def _finish_capture(self, now: float) -> bytes:
        self._capture_done_s = None
        k = self.cycle_at(now)
        self._last_frame_cycle = k  # no frames for the cycles spent capturing
        rate = self._sample(k).theta_dot_rad_s
        b = self.gyro_bias_rad_s
        self._captured_bias = (b[0], b[1] + rate, b[2])  # a moving unit captures its motion too
        ticks = k & 0xFFFF
        return gx1.encode_reply(gx1.CommandAck(Command.CAPTURE_GYRO_BIAS, ticks))

    # --- the sensor model --------------------------------------------------------------------

    def _sample(self, k: int) -> _Sample:
        """This cycle's sample, taken from the plant the first time it is asked for."""
        with self._samples_lock:
            sample = self._samples.get(k)
            if sample is not None:
                return sample
            snap = self._world.snapshot()
            rng = random.Random(self._seed * 0x1_0000_0000 + k)  # noise depends on the cycle only
            n = self._noise

            def draw(std: float) -> gx1.Vec3:
                if std == 0.0:
                    return (0.0, 0.0, 0.0)
                return (rng.gauss(0.0, std), rng.gauss(0.0, std), rng.gauss(0.0, std))

            sample = _Sample(
                k,
                snap.theta_rad,
                snap.theta_dot_rad_s,
                draw(n.angle_rad),
                draw(n.accel_mps2),
                draw(n.rate_rad_s),
                draw(n.mag_gauss),
            )
            self._samples[k] = sample
            if len(self._samples) > _SAMPLES_KEPT:
                for old in [c for c in self._samples if c <= k - _SAMPLES_KEPT]:
                    del self._samples[old]
            return sample

    def _euler(self, s: _Sample) -> gx1.Vec3:
        pitch = s.theta_rad - (self._tare_pitch_rad or 0.0)
        n = s.angle_noise
        return (n[0], pitch + n[1], n[2])

    @staticmethod
    def _accel(s: _Sample) -> gx1.Vec3:
        g = gx1.STANDARD_GRAVITY_MPS2
        n = s.accel_noise
        return (g * math.sin(s.theta_rad) + n[0], n[1], -g * math.cos(s.theta_rad) + n[2])

    def _rate(self, s: _Sample, *, compensated: bool) -> gx1.Vec3:
        b, n = self.gyro_bias_rad_s, s.rate_noise
        c = self._captured_bias if compensated else (0.0, 0.0, 0.0)
        return (b[0] - c[0] + n[0], s.theta_dot_rad_s + b[1] - c[1] + n[1], b[2] - c[2] + n[2])

    @staticmethod
    def _mag(s: _Sample) -> gx1.Vec3:
        c, sn = math.cos(s.theta_rad), math.sin(s.theta_rad)
        north, east, down = EARTH_FIELD_GAUSS
        n = s.mag_noise
        return (c * north - sn * down + n[0], east + n[1], sn * north + c * down + n[2])

    def _mag_counts(self, s: _Sample) -> list[int]:
        per = self.gains.mag_gauss_per_count
        return [gx1.quantize(v, per) for v in self._mag(s)]

    def _reply(self, command: Command, s: _Sample) -> bytes:
        """The frame of a data command for one sample."""
        ticks = s.cycle & 0xFFFF
        g = self.gains
        if command == Command.EULER_ACCEL_RATE:
            roll, pitch, yaw = self._euler(s)
            rate = self._rate(s, compensated=True)
            return gx1.encode_reply(
                gx1.EulerAccelRate(roll, pitch, yaw, self._accel(s), rate, ticks), g
            )
        if command in (Command.INST_EULER, Command.GYRO_STAB_EULER):
            return gx1.encode_reply(gx1.EulerAngles(command, *self._euler(s), ticks), g)
        if command in (Command.GYRO_STAB_VECTORS, Command.INST_VECTORS):
            rate = self._rate(s, compensated=command == Command.GYRO_STAB_VECTORS)
            reply = gx1.Vectors(command, self._mag(s), self._accel(s), rate, ticks)
            return gx1.encode_reply(reply, g)
        if command in (Command.INST_QUATERNION, Command.GYRO_STAB_QUATERNION):
            return gx1.encode_reply(gx1.Quaternion(command, _quaternion(*self._euler(s)), ticks))
        if command in (Command.GYRO_STAB_QUAT_VECTORS, Command.GYRO_STAB_QUAT_INST_VECTORS):
            compensated = command == Command.GYRO_STAB_QUAT_VECTORS
            reply = gx1.QuaternionVectors(
                command,
                _quaternion(*self._euler(s)),
                self._mag(s),
                self._accel(s),
                self._rate(s, compensated=compensated),
                ticks,
            )
            return gx1.encode_reply(reply, g)
        if command in (Command.INST_MATRIX, Command.GYRO_STAB_MATRIX):
            return gx1.encode_reply(gx1.OrientationMatrix(command, _matrix(*self._euler(s)), ticks))
        if command == Command.RAW_SENSOR_BITS:
            rate = self._rate(s, compensated=False)
            mag = _adc(self._mag(s), g.mag_gauss_per_count)
            accel = _adc(self._accel(s), g.accel_mps2_per_count)
            reply = gx1.RawSensorBits(mag, accel, _adc(rate, g.rate_rad_s_per_count), ticks)
            return gx1.encode_reply(reply)
        return b""

    def _collect_hard_iron(self, s: _Sample, ticks: int) -> bytes:
        counts = self._mag_counts(s)
        if self._mag_min is None or self._mag_max is None:
            self._mag_min, self._mag_max = list(counts), list(counts)
        self._mag_min = [min(a, b) for a, b in zip(self._mag_min, counts, strict=True)]
        self._mag_max = [max(a, b) for a, b in zip(self._mag_max, counts, strict=True)]
        per = self.gains.mag_gauss_per_count
        reply = gx1.HardIronData(
            self._mag(s),
            (self._mag_min[0] * per, self._mag_min[1] * per, self._mag_min[2] * per),
            (self._mag_max[0] * per, self._mag_max[1] * per, self._mag_max[2] * per),
            ticks,
        )
        return gx1.encode_reply(reply, self.gains)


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
