"""The emulated 3DM-GX1's device logic: its commands, its EEPROM, its modes (polled and
continuous, a bias capture, tare, hard-iron collection), served on a pty line.

Choices where the public sources say nothing (docs/protocols.md): the stop command
``10 00 00`` gets no reply (``ack_stop=True`` sends ``10 00 00 TT CS``); EEPROM writes are
stored and echoed but, like the real unit's calculation-cycle settings, take effect only at
the next power-up (a new device built with ``eeprom=``); a capture of the gyro bias takes
``bias_capture_s`` during which the device streams nothing and answers nothing, then replies
and works through what came in meanwhile; the hard-iron offsets are computed and reported
but not applied.
"""

from __future__ import annotations

from collections.abc import Mapping

from fakes.errors import EmulationError
from fakes.faults import DeviceFaults
from fakes.gx1.schedule import ContinuousStream, Cycles, Gx1Service
from fakes.gx1.sensor import NO_NOISE, Gx1Noise, SensorModel
from fakes.ports import Line
from fakes.world import Clock, World
from protocols import BITS_PER_BYTE, gx1
from protocols.gx1 import Command, EepromAddress, GainScales

FIRMWARE_NUMBER = 3105  # shown as 3.1.05; unit-specific values, chosen for the emulator
SERIAL_NUMBER = 1234
MODEL_NUMBER = 1  # read at EEPROM 234; clients only check that it is positive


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


def _power_up(eeprom: Mapping[int, int]) -> tuple[float, GainScales]:
    """The calculation cycle (s) and the gain scales that the EEPROM sets at power-up."""
    e, a = eeprom, EepromAddress
    cycle_s = gx1.calc_cycle_s(
        e[a.CALC_CYCLE_1], e[a.CALC_CYCLE_2], e[a.CALC_CYCLE_3], e[a.CALC_CYCLE_4]
    )
    if not cycle_s > 0.0:
        raise EmulationError("the calculation-cycle EEPROM values give a zero cycle")
    gains = GainScales(
        accel=e[a.ACCEL_GAIN_SCALE], gyro=e[a.GYRO_GAIN_SCALE], mag=e[a.MAG_GAIN_SCALE]
    )
    return cycle_s, gains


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
        faults = faults or DeviceFaults()
        t0_s = clock.now()  # power-up
        self._epoch_s = t0_s if epoch_s is None else epoch_s  # fault times count from here
        self._silent_at_s = faults.silent_at_s
        self._eeprom = default_eeprom(line.baud) | dict(eeprom or {})
        self.cycle_s, gains = _power_up(self._eeprom)
        noise = Gx1Noise() if noise is True else NO_NOISE if noise is False else noise
        self._sensor = SensorModel(world, gains, noise, seed)
        self._cycles = Cycles(t0_s, self.cycle_s)
        byte_s = BITS_PER_BYTE / line.baud
        self._stream = ContinuousStream(self._cycles, byte_s, simulated=clock.simulated)
        self._temperature_C = temperature_C
        self._bias_capture_s = bias_capture_s
        self._ack_stop = ack_stop
        self._firmware = firmware_number
        self._serial = serial_number

        self._commands = gx1.CommandParser()
        self._capture_done_s: float | None = None
        self._deferred: list[gx1.CommandEvent] = []  # commands that came during a bias capture
        self._hard_iron = HardIron()
        self._service = Gx1Service(
            self,
            line,
            clock,
            cycles=self._cycles,
            sensor=self._sensor,
            world=world,
            respond_s=faults.respond_s,
        )

    # --- public state ------------------------------------------------------------------------

    @property
    def eeprom(self) -> dict[int, int]:
        return dict(self._eeprom)

    @property
    def gains(self) -> GainScales:
        return self._sensor.gains

    @property
    def gyro_bias_rad_s(self) -> gx1.Vec3:
        return self._sensor.gyro_bias_rad_s

    @property
    def streaming(self) -> Command | None:
        return self._stream.command

    @property
    def hard_iron_offset_counts(self) -> tuple[int, int, int]:
        return self._hard_iron.offset_counts

    @property
    def unknown_bytes(self) -> int:
        """Host bytes that started no known command, plus commands with bad arguments."""
        return self._commands.unknown_bytes + self._commands.bad_arguments

    @property
    def error(self) -> BaseException | None:
        """What ended the service, if anything."""
        return self._service.error

    def cycle_at(self, t_s: float) -> int:
        """Index of the latest internal cycle at or before ``t_s``."""
        return self._cycles.at(t_s)

    def start(self) -> None:
        """Serve the line on its reactor (``fakes.gx1.schedule.Gx1Service``)."""
        self._service.start()

    def stop(self) -> None:
        """Stop serving; idempotent. Once it returns, nothing more is sent."""
        self._service.stop()

    # --- device logic (no threads) -----------------------------------------------------------

    def next_due_s(self) -> float:
        """When ``poll`` next has something to send: the next cycle, or the capture's end."""
        if self._capture_done_s is not None:
            return self._capture_done_s
        return self._stream.next_due_s()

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
        command = self._stream.command
        if command is not None and self._capture_done_s is None:
            sensor = self._sensor
            for k in self._stream.due(now):
                out += sensor.reply(command, sensor.sample(k))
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
        at_s = self._silent_at_s
        return at_s is not None and now - self._epoch_s >= at_s

    def _answer(self, event: gx1.CommandEvent, now: float) -> bytes:
        k = self.cycle_at(now)
        ticks = k & 0xFFFF
        sensor = self._sensor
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
                return self._collect_hard_iron(k)
            case gx1.Poll(command):
                return sensor.reply(command, sensor.sample(k))
            case gx1.Tare():
                sensor.tare(sensor.sample(k))
                return gx1.encode_reply(gx1.CommandAck(Command.TARE, ticks))
            case gx1.RemoveTare():
                sensor.remove_tare()
                return gx1.encode_reply(gx1.CommandAck(Command.REMOVE_TARE, ticks))
            case gx1.ReadEeprom(address, legacy):
                value = self._eeprom.get(address, 0)
                return gx1.encode_reply(gx1.EepromValue(address, value, None if legacy else ticks))
            case gx1.WriteEeprom(address, value, legacy):
                self._eeprom[address] = value
                reply = gx1.EepromWritten(address, value, None if legacy else ticks)
                return gx1.encode_reply(reply)
            case gx1.SetContinuous(0):
                self._stream.stop()
                if self._ack_stop:
                    return gx1.encode_reply(gx1.ContinuousAck(0, ticks))
                return b""
            case gx1.SetContinuous(streamed):
                self._stream.start(Command(streamed), now)
                return gx1.encode_reply(gx1.ContinuousAck(streamed, ticks))
            case gx1.InitHardIron():
                self._hard_iron.start(sensor.mag_counts(sensor.sample(k)))
                return gx1.encode_reply(gx1.CommandAck(Command.INIT_HARD_IRON, ticks))
            case gx1.ComputeHardIron(two_d):
                offset = self._hard_iron.compute(two_d)
                return gx1.encode_reply(gx1.HardIronOffset(offset, ticks))
        return b""  # unknown bytes and bad arguments get no answer

    def _finish_capture(self, now: float) -> bytes:
        self._capture_done_s = None
        k = self.cycle_at(now)
        self._stream.skip_to(k)  # no frames for the cycles spent capturing
        self._sensor.capture_bias(self._sensor.sample(k))
        return gx1.encode_reply(gx1.CommandAck(Command.CAPTURE_GYRO_BIAS, k & 0xFFFF))

    def _collect_hard_iron(self, k: int) -> bytes:
        sensor = self._sensor
        sample = sensor.sample(k)
        low, high = self._hard_iron.collect(sensor.mag_counts(sample))
        per = sensor.gains.mag_gauss_per_count
        reply = gx1.HardIronData(
            sensor.mag(sample),
            (low[0] * per, low[1] * per, low[2] * per),
            (high[0] * per, high[1] * per, high[2] * per),
            k & 0xFFFF,
        )
        return gx1.encode_reply(reply, sensor.gains)


class HardIron:
    """The hard-iron calibration: the extremes of the magnetometer's counts collected since
    its start, and the offsets computed from them (reported, not applied)."""

    def __init__(self) -> None:
        self._low: list[int] | None = None
        self._high: list[int] | None = None
        self.offset_counts: tuple[int, int, int] = (0, 0, 0)

    def start(self, counts: list[int]) -> None:
        self._low, self._high = list(counts), list(counts)

    def collect(self, counts: list[int]) -> tuple[list[int], list[int]]:
        """Widen the extremes by ``counts`` (the first collection starts them); the lowest
        and highest counts so far."""
        low = counts if self._low is None else self._low
        high = counts if self._high is None else self._high
        self._low = [min(a, b) for a, b in zip(low, counts, strict=True)]
        self._high = [max(a, b) for a, b in zip(high, counts, strict=True)]
        return self._low, self._high

    def compute(self, two_d: bool) -> tuple[int, int, int]:
        """The offsets: the middle of the extremes (z zero for a 2-D calibration)."""
        low, high = self._low or [0, 0, 0], self._high or [0, 0, 0]
        offset = [round((a + b) / 2) for a, b in zip(low, high, strict=True)]
        if two_d:
            offset[2] = 0
        self.offset_counts = (offset[0], offset[1], offset[2])
        return self.offset_counts
