"""The 3DM-GX1 IMU on its port: set-up (identify, gain scales, stream or poll), then the
samples as they come."""

from __future__ import annotations

import contextlib
import time
import warnings
from dataclasses import dataclass
from typing import Any

from protocols import gx1
from twip_hil.clock import Clock
from twip_hil.host.drivers.errors import DeviceFault, NoAnswer
from twip_hil.host.drivers.ports import Port, drain, read_available, wait_readable, write


@dataclass(frozen=True)
class ImuInfo:
    firmware: str
    serial_number: int
    gains: gx1.GainScales


class Gx1Imu:
    """A 3DM-GX1 streaming (or answering polls for) 0x31: Euler angles, acceleration, rates.

    ``setup`` stops any stream left running, identifies the unit, reads its gain scales from
    EEPROM and starts the stream. Then ``pump`` takes whatever bytes have arrived and returns
    the new samples; ``latest`` and ``latest_rx_s`` hold the newest and when it was read.
    """

    SAMPLE = gx1.Command.EULER_ACCEL_RATE

    def __init__(
        self,
        port: Port,
        clock: Clock,
        *,
        mode: str = "stream",
        timeout_s: float = 0.5,
        calc_cycle: str = "keep",
    ):
        self.port = port
        self._calc_cycle = calc_cycle
        self.role = "imu"
        self._clock = clock
        self._mode = mode
        self._timeout_s = timeout_s
        self._parser = gx1.ReplyParser()
        self.latest: gx1.EulerAccelRate | None = None
        self.latest_rx_s = float("-inf")
        self.polls_outstanding = 0
        self._polled_s = float("-inf")

    @property
    def mode(self) -> str:
        return self._mode

    @property
    def bad_checksums(self) -> int:
        return self._parser.bad_checksums

    @property
    def skipped_bytes(self) -> int:
        return self._parser.skipped_bytes

    def fileno(self) -> int:
        return self.port.fileno()

    def _send(self, data: bytes) -> None:
        self._parser.sent(data)
        write(self.port, data, self.role)

    def _request(
        self, data: bytes, kind: type | tuple[type, ...], what: str, tries: int = 3
    ) -> Any:
        """Send ``data`` and wait (real time, bounded) for a reply of type ``kind``; a reply
        lost or garbled on the line is asked for again, ``tries`` times in all."""
        for _ in range(tries):
            self._send(data)
            deadline = time.monotonic() + self._timeout_s
            while (left := deadline - time.monotonic()) > 0:
                wait_readable([self.port.fileno()], left)
                for reply in self._parser.feed(read_available(self.port, self.role)):
                    if type(reply) is gx1.EulerAccelRate:
                        self.latest, self.latest_rx_s = reply, self._clock.now()
                    if isinstance(reply, kind):
                        return reply
            self._parser.clear_expected()
        garbled = self._parser.bad_checksums or self._parser.skipped_bytes
        hint = "garbled bytes: wrong baud rate?" if garbled else "silent: unplugged?"
        raise NoAnswer(
            self.role,
            f"imu: no answer to {what} within {self._timeout_s:g} s, {tries} tries ({hint})",
        )

    def identify(self, tries: int = 3) -> tuple[str, int]:
        """Stop any stream left running and read the firmware version (0xF0) and serial
        number (0xF1): nothing is written to the unit but the stop and the two queries."""
        self._send(gx1.encode_stop_continuous())
        drain(self.port, self.role, quiet_s=0.03, limit_s=0.5)
        self._parser = gx1.ReplyParser()
        firmware = self._request(
            gx1.encode_command(gx1.Command.FIRMWARE_VERSION),
            gx1.FirmwareVersion,
            "the firmware query (0xF0)",
            tries,
        )
        serial_number = self._request(
            gx1.encode_command(gx1.Command.SERIAL_NUMBER),
            gx1.SerialNumber,
            "the serial number query (0xF1)",
            tries,
        )
        return firmware.version, serial_number.number

    def setup(self) -> ImuInfo:
        firmware, serial_number = self.identify()
        scales = {}
        for name, address in (
            ("accel", gx1.EepromAddress.ACCEL_GAIN_SCALE),
            ("gyro", gx1.EepromAddress.GYRO_GAIN_SCALE),
            ("mag", gx1.EepromAddress.MAG_GAIN_SCALE),
        ):
            reply = self._request(
                gx1.encode_read_eeprom(address),
                gx1.EepromValue,
                f"the EEPROM read of address {int(address)}",
            )
            scales[name] = reply.value
        try:
            gains = gx1.GainScales(**scales)
        except gx1.Gx1Error as exc:
            raise DeviceFault(f"imu: implausible gain scales in EEPROM ({exc})") from None
        self._parser.gains = gains
        if self._calc_cycle != "keep":
            self._write_calc_cycle(gx1.CALC_CYCLES[self._calc_cycle])
        if self._mode == "stream":
            # The 7-byte ack is what the sources show; a unit that streams without it is
            # taken at its first frame.
            self._request(
                gx1.encode_continuous(self.SAMPLE),
                (gx1.ContinuousAck, gx1.EulerAccelRate),
                "the continuous-mode command (0x10)",
            )
        else:
            self.poll()
        self.wait_for_sample()
        return ImuInfo(firmware, serial_number, gains)

    def _write_calc_cycle(self, values: tuple[int, int, int, int]) -> None:
        """Write the calculation-cycle EEPROM where it differs (EEPROM wears: never rewrite)."""
        changed = False
        for address, value in zip(gx1.CALC_CYCLE_ADDRESSES, values, strict=True):
            what = f"the EEPROM read of address {int(address)}"
            if self._request(gx1.encode_read_eeprom(address), gx1.EepromValue, what).value == value:
                continue
            echo = self._request(
                gx1.encode_write_eeprom(address, value),
                gx1.EepromWritten,
                f"the EEPROM write of address {int(address)}",
            )
            if echo.value != value:
                raise DeviceFault(f"imu: EEPROM {int(address)} took {echo.value}, not {value}")
            changed = True
        if changed:
            cycle_ms = gx1.calc_cycle_s(*values) * 1000
            warnings.warn(
                f"imu: calculation cycle set to {cycle_ms:g} ms in EEPROM; it takes effect at "
                "the unit's next power-up",
                stacklevel=2,
            )

    def wait_for_sample(self) -> gx1.EulerAccelRate:
        """Block (real time, bounded) until a sample newer than the current one arrives."""
        deadline = time.monotonic() + self._timeout_s
        while True:
            if self.pump(self._clock.now()):
                assert self.latest is not None
                return self.latest
            left = deadline - time.monotonic()
            if left <= 0:
                raise NoAnswer(self.role, f"imu: no 0x31 sample within {self._timeout_s} s")
            wait_readable([self.port.fileno()], left)

    def poll(self, now_s: float | None = None, *, give_up_s: float = 0.0) -> None:
        """Ask for one 0x31 sample (poll mode); ``pump`` picks up the reply.

        With a poll still unanswered, nothing is sent until it is ``give_up_s`` old; then it
        is taken as lost (a corrupted reply) and asked again.
        """
        now_s = self._clock.now() if now_s is None else now_s
        if self.polls_outstanding:
            if now_s - self._polled_s < give_up_s:
                return
            self._parser.clear_expected()
            self.polls_outstanding = 0
        self._send(gx1.encode_command(self.SAMPLE))
        self.polls_outstanding += 1
        self._polled_s = now_s

    def pump(self, now_s: float) -> list[gx1.EulerAccelRate]:
        """Read what has arrived; return the new samples (oldest first)."""
        data = read_available(self.port, self.role)
        if not data:
            return []
        samples = [r for r in self._parser.feed(data) if type(r) is gx1.EulerAccelRate]
        if samples:
            self.latest = samples[-1]
            self.latest_rx_s = now_s
            if self._mode == "poll":
                self.polls_outstanding = max(0, self.polls_outstanding - len(samples))
        return samples

    def close(self) -> None:
        """Stop the stream (best effort) so the unit is left in polled mode."""
        if self._mode == "stream":
            with contextlib.suppress(DeviceFault):
                write(self.port, gx1.encode_stop_continuous(), self.role)
