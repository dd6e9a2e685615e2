"""Host-side devices over pyserial: the 3DM-GX1 IMU and the EPOS drives.

The codecs in ``protocols`` do the framing; these classes own a port each and move bytes.
Reads never block: every port is opened with ``timeout=0`` and waited on with ``select``,
so one thread can serve the IMU stream and both drives' handshakes at once (``Exchange``).
Nothing here knows whether the far end is hardware or an emulated device.
"""

from __future__ import annotations

import contextlib
import math
import os
import select
import time
import warnings
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import serial

from protocols import BITS_PER_BYTE, epos, gx1
from twip_hil.clock import Clock
from twip_hil.errors import RunFault

READ_CHUNK = 4096
IDLE_MIN_S = 0.0005  # silence ahead on every line that an exchange's idle() may use
STALL_GRACE_S = 0.02  # waking this much later than planned means this process was stalled
QUIET_POLL_S = 0.005  # on a simulated clock, how often a wait asks whether the world is quiet


class DeviceFault(RunFault):
    """A device that cannot be used; the message is one line and starts with its role."""


class NoAnswer(DeviceFault):
    """The device did not answer in its protocol: the line may hold another device."""

    def __init__(self, role: str, message: str) -> None:
        super().__init__(message)
        self.role = role


class DeviceRefused(DeviceFault):
    """The drive answered, with an abort code: the line works, the request does not."""


class LineLost(DeviceFault):
    """The port itself failed (a pulled adapter, a closed pty): nothing more passes it."""


class Port(Protocol):
    """The part of a pyserial port the drivers use (a recorder's tap wraps it the same way)."""

    def read(self, size: int = 1) -> bytes: ...
    def write(self, data: bytes) -> int | None: ...
    def fileno(self) -> int: ...
    def reset_input_buffer(self) -> None: ...
    def close(self) -> None: ...


class LeanSerial(serial.Serial):
    """pyserial's port (opened, configured and locked by pyserial), read and written without
    the ``select`` pyserial adds to every call: the drivers wait on the ports themselves, the
    descriptor is non-blocking, and in a handshake each turn's system calls are its latency.

    A read returns what has arrived (b"" if nothing, as pyserial's does); a write that the
    kernel does not take whole finishes through pyserial's own, with its write timeout.
    """

    def read(self, size: int = 1) -> bytes:
        data = self._read_now(size)
        if data or not select.select([self.fd], [], [], 0)[0]:
            return data
        # Readable, though the read found nothing (a VMIN = 0 read returns b"" when empty):
        # bytes that came between the two, or, if a second read finds nothing either,
        # pyserial's sign of a device gone.
        data = self._read_now(size)
        if not data:
            raise serial.SerialException(
                "device reports readiness to read but returned no data "
                "(device disconnected or multiple access on port?)"
            )
        return data

    def _read_now(self, size: int) -> bytes:
        try:
            return os.read(self.fd, size)
        except BlockingIOError:
            return b""
        except (OSError, TypeError) as exc:  # TypeError: closed (no descriptor)
            raise serial.SerialException(f"read failed: {exc}") from None

    def write(self, data: bytes) -> int:
        try:
            written = os.write(self.fd, data)
        except BlockingIOError:
            written = 0
        except (OSError, TypeError) as exc:
            raise serial.SerialException(f"write failed: {exc}") from None
        if written < len(data):
            super().write(memoryview(data)[written:])
        return len(data)


def open_port(path: str, baud: int, role: str) -> serial.Serial:
    """Open ``path`` raw 8N1 at ``baud``, exclusively, with non-blocking reads."""
    lean = serial.Serial.__module__ == "serial.serialposix"  # a descriptor to read
    try:
        opener = LeanSerial if lean else serial.Serial
        port = opener(path, baud, timeout=0, write_timeout=0.5, exclusive=True)
    except (serial.SerialException, OSError, ValueError) as exc:
        raise DeviceFault(f"{role}: cannot open {path} at {baud} baud: {exc}") from None
    latency_ms = ftdi_latency_timer_ms(path)
    if latency_ms is not None and latency_ms > 1:
        warnings.warn(
            f"{role}: {path} is a USB-serial adapter with a {latency_ms} ms latency timer; each "
            "handshake turn may wait that long. Lower it: echo 1 > "
            f"/sys/bus/usb-serial/devices/{os.path.basename(os.path.realpath(path))}/latency_timer",
            stacklevel=2,
        )
    return port


def ftdi_latency_timer_ms(path: str) -> int | None:
    """The FTDI latency timer of a /dev/ttyUSB* adapter, or None where there is none."""
    name = os.path.basename(os.path.realpath(path))
    try:
        with open(f"/sys/bus/usb-serial/devices/{name}/latency_timer") as f:
            return int(f.read().strip())
    except (OSError, ValueError):
        return None


def _wait_readable(fds: list[int], timeout_s: float) -> list[int]:
    if timeout_s <= 0:
        timeout_s = 0.0
    try:
        readable, _, _ = select.select(fds, [], [], timeout_s)
    except (OSError, ValueError) as exc:
        raise DeviceFault(f"serial line failed while waiting: {exc}") from None
    return readable


def drain(port: Port, role: str, *, quiet_s: float, limit_s: float) -> None:
    """Discard input until the line has been quiet for ``quiet_s`` (at most ``limit_s``):
    the tail of a stream being stopped, or a late answer to a transaction given up."""
    end = time.monotonic() + limit_s
    while time.monotonic() < end:
        if not _wait_readable([port.fileno()], quiet_s):
            return
        _read_available(port, role)


def _read_available(port: Port, role: str) -> bytes:
    try:
        return port.read(READ_CHUNK)
    except Exception as exc:  # whatever a port raises, the line is gone
        raise LineLost(f"{role}: line lost ({exc})") from None


def _write(port: Port, data: bytes, role: str) -> None:
    try:
        port.write(data)
    except serial.SerialTimeoutException:
        raise DeviceFault(f"{role}: write timed out (line stalled or unplugged)") from None
    except Exception as exc:  # whatever a port raises, the line is gone
        raise LineLost(f"{role}: line lost ({exc})") from None


# ---------------------------------------------------------------------------------------------
# 3DM-GX1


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
        _write(self.port, data, self.role)

    def _request(
        self, data: bytes, kind: type | tuple[type, ...], what: str, tries: int = 3
    ) -> Any:
        """Send ``data`` and wait (real time, bounded) for a reply of type ``kind``; a reply
        lost or garbled on the line is asked for again, ``tries`` times in all."""
        for _ in range(tries):
            self._send(data)
            deadline = time.monotonic() + self._timeout_s
            while (left := deadline - time.monotonic()) > 0:
                _wait_readable([self.port.fileno()], left)
                for reply in self._parser.feed(_read_available(self.port, self.role)):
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
            _wait_readable([self.port.fileno()], left)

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
        data = _read_available(self.port, self.role)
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
                _write(self.port, gx1.encode_stop_continuous(), self.role)


# ---------------------------------------------------------------------------------------------
# EPOS


class Pending:
    """One request queued on a line; ``outcome`` is set when it is answered or given up.

    It is tried ``retries + 1`` times, or, with ``budget_s``, again and again until that
    long has passed since its first try.
    """

    __slots__ = ("budget_s", "failures", "give_up_s", "outcome", "request", "retries")

    def __init__(self, request: epos.Request, retries: int, budget_s: float | None = None):
        self.request = request
        self.retries = retries
        self.budget_s = budget_s
        self.give_up_s = -math.inf  # monotonic time after which no try begins (budget_s)
        self.outcome: epos.Outcome | None = None
        self.failures: list[str] = []

    @property
    def done(self) -> bool:
        return self.outcome is not None


class EposLine:
    """One RS-232 line to an EPOS, or to the gateway EPOS that reaches the others by node id.

    Runs the queued transactions one after another. A transaction that fails on the line
    (negative ack, rejected frame, bad CRC, timeout) is retried ``retries`` times, then its
    ``outcome`` is the failure. Each failure is reported through ``on_error``. A port that
    raises loses the line (``lost`` says why): everything queued fails at once, and the
    ``on_lost`` callback (the exchange serving the line) stops watching it.
    """

    def __init__(
        self,
        port: Port,
        role: str,
        *,
        retries: int = 2,
        on_error: Any = None,
        pipelined: bool = False,
        baud: int | None = None,
    ):
        self.port = port
        self.role = role
        self.retries = retries
        self.pipelined = pipelined
        self._byte_s = BITS_PER_BYTE / baud if baud else 0.0
        # (time.monotonic) no answer to the bytes last written can be in before then: they
        # take their wire time, and so does the first byte back. 0: unknown baud.
        self.quiet_until = 0.0
        self.on_error = on_error
        self.errors = 0
        self.lost: str | None = None
        self.on_lost: Any = None
        self._queue: deque[Pending] = deque()
        self._current: Pending | None = None
        self._tx: epos.HostTransaction | None = None
        self._timeout_s = epos.DEFAULT_TIMEOUT_S
        # A transaction's end-ack, written with the next one's opcode: on the wire they go
        # back to back either way (the UART is still sending the one when the other comes),
        # and one write less is a system call less here and a wake-up less on the device's side.
        self._end_ack = b""

    def fileno(self) -> int:
        return self.port.fileno()

    @property
    def busy(self) -> bool:
        return self._current is not None or bool(self._queue)

    def __len__(self) -> int:
        """Transactions not yet settled."""
        return len(self._queue) + (self._current is not None)

    @property
    def deadline(self) -> float | None:
        return self._tx.deadline if self._tx is not None else None

    @property
    def step_began_s(self) -> float | None:
        """When the current handshake step began (its deadline less its timeout)."""
        tx = self._tx
        return tx.deadline - tx.timeout_s if tx is not None and tx.deadline is not None else None

    def expire(self, now: float) -> None:
        """End the current handshake step's wait now, as its deadline would have."""
        if self._tx is not None and self._tx.deadline is not None:
            self._tx.deadline = min(self._tx.deadline, now)
            self.feed(b"", now)

    def postpone(self, deadline: float) -> None:
        """Move the current handshake step's deadline to no earlier than ``deadline``."""
        if self._tx is not None and self._tx.deadline is not None:
            self._tx.deadline = max(self._tx.deadline, deadline)

    def submit(
        self, request: epos.Request, retries: int | None = None, *, budget_s: float | None = None
    ) -> Pending:
        """Queue ``request``: tried ``retries + 1`` times (default: the line's), or, with
        ``budget_s``, until that long after its first try."""
        if budget_s is not None:
            retries = 0
        pending = Pending(request, self.retries if retries is None else retries, budget_s)
        self._queue.append(pending)
        return pending

    def start(self, now: float, timeout_s: float) -> None:
        """Begin the next queued transaction if the line is free."""
        self._timeout_s = timeout_s
        if self._current is None and self._queue:
            self._current = self._queue.popleft()
            try:
                self._begin(now)
            except LineLost as exc:
                self._lose(exc)

    def _begin(self, now: float) -> None:
        pending = self._current
        assert pending is not None
        if pending.budget_s is not None and not pending.failures:
            pending.give_up_s = now + pending.budget_s
        self._tx = epos.HostTransaction(
            pending.request, timeout_s=self._timeout_s, pipelined=self.pipelined
        )
        self._send(self._tx.start(now), now)

    def _send(self, data: bytes, now: float) -> None:
        if self._end_ack:
            data, self._end_ack = self._end_ack + data, b""
        _write(self.port, data, self.role)
        self.quiet_until = now + (len(data) + 1) * self._byte_s

    def receive(self, now: float) -> None:
        """The port is readable: read what came and advance the transaction with it."""
        try:
            data = _read_available(self.port, self.role)
        except LineLost as exc:
            self._lose(exc)
            return
        self.feed(data, now)

    def feed(self, data: bytes, now: float) -> None:
        """Bytes arrived (or, with ``b""``, time passed): advance the transaction."""
        tx = self._tx
        if tx is None:
            return  # stray bytes between transactions; the next one resynchronises
        out = tx.receive_data(data, now)
        try:
            settled_ok = tx.done and not isinstance(tx.outcome, epos.TransactionFailure)
            if out and settled_ok and self._queue:
                self._end_ack = out  # the next transaction begins at once: its opcode with it
            elif out:
                self._send(out, now)
            if tx.done:
                self._settle(tx.outcome, now)
        except LineLost as exc:
            self._lose(exc)

    def _settle(self, outcome: epos.Outcome | None, now: float) -> None:
        pending = self._current
        assert pending is not None and outcome is not None
        if isinstance(outcome, epos.TransactionFailure):
            self.errors += 1
            pending.failures.append(str(outcome))
            if self.on_error is not None:
                self.on_error(self.role, f"{describe_request(pending.request)}: {outcome}")
            if len(pending.failures) <= pending.retries or now < pending.give_up_s:
                # A late answer to the try given up must not be read as the retry's.
                drain(self.port, self.role, quiet_s=0.01, limit_s=self._timeout_s)
                self._begin(time.monotonic())
                return
        pending.outcome = outcome
        self._current = None
        self._tx = None
        self.start(now, self._timeout_s)

    def abandon(self, reason: str) -> None:
        """Give up the transaction under way and the queue (the cycle ran out of time)."""
        for pending in ([self._current] if self._current else []) + list(self._queue):
            pending.failures.append(reason)
            pending.outcome = epos.Timeout(self._tx.step if self._tx else epos.HostStep.NOT_STARTED)
        self._queue.clear()
        self._current = None
        self._tx = None

    def _lose(self, exc: LineLost) -> None:
        first = self.lost is None
        self.lost = str(exc)
        if self.busy and self.on_error is not None:
            self.on_error(self.role, self.lost)
        self.abandon(self.lost)
        if first and self.on_lost is not None:
            self.on_lost(self)


def describe_request(request: epos.Request) -> str:
    entry = epos.OBJECTS.get((getattr(request, "index", -1), getattr(request, "subindex", -1)))
    name = f" {entry.name}" if entry else ""
    kind = type(request).__name__
    if hasattr(request, "index"):
        return f"{kind} 0x{request.index:04X}-{request.subindex:02X}{name}"
    return kind


class Exchange:
    """Serves several EPOS lines at once: one thread, one ``select`` over every port, so the
    drives' handshakes overlap and a cycle costs the slowest line's time, not the sum.

    The IMU stream is not read here: the kernel buffers it (a pty or UART holds seconds of
    it) and the loop takes it all at the start of each cycle, rather than waking for every
    millisecond's chunk. Only a poll reply that must arrive before a simulated clock moves
    on is waited for. Handshake timeouts run on real monotonic time even under a simulated
    clock: they are about the wire.
    """

    def __init__(self, clock: Clock, lines: list[EposLine], imu: Gx1Imu | None = None):
        self._clock = clock
        self.lines = lines
        self.imu = imu
        self.imu_samples: list[gx1.EulerAccelRate] = []
        self._by_fd = {line.fileno(): line for line in lines}
        self._line_fds = list(self._by_fd)
        for line in lines:
            line.on_lost = self._forget

    def _forget(self, line: EposLine) -> None:
        """Stop watching a lost line: a hung-up port stays readable, and would spin select."""
        self._line_fds = [fd for fd in self._line_fds if self._by_fd[fd] is not line]

    def take_imu_samples(self) -> list[gx1.EulerAccelRate]:
        """Samples that came with awaited poll replies since the last call."""
        samples, self.imu_samples = self.imu_samples, []
        return samples

    def run(
        self,
        step_timeout_s: float,
        *,
        imu_reply_within_s: float | None = None,
        within_s: float | None = None,
        idle: Callable[[], None] | None = None,
        quiet_after_s: float | None = None,
    ) -> None:
        """Run every queued transaction to its end, each handshake step bounded by
        ``step_timeout_s`` (real time), each transaction tried ``retries + 1`` times.

        ``imu_reply_within_s`` also waits that long at most for the IMU's outstanding poll
        replies (on a simulated clock the answer must come before time moves on).
        ``within_s`` bounds the whole (default: every step of every try of the longest
        queue); what is still unsettled then is given up. ``idle()`` is called once, the
        first time every busy line has IDLE_MIN_S of silence ahead (``quiet_until``): work
        done there costs the cycle nothing, where after the exchange it would lengthen it.

        ``quiet_after_s``, on a simulated clock whose world says it is quiet (nothing in
        flight: no answer can come), ends a step's wait that long after it began instead
        of at its deadline: past the drive's frame timeout, so that a retry finds the drive
        has dropped a broken frame, as it would have at the deadline.
        """
        # Only a simulated clock (its world) can tell that nothing is in flight.
        quiet = getattr(self._clock, "quiet", None) if quiet_after_s is not None else None
        after_s = quiet_after_s or 0.0
        now = time.monotonic()
        imu_began, imu_end = now, now + (imu_reply_within_s or 0.0)
        if within_s is None:
            tries = 1 + max(line.retries for line in self.lines)
            queued = max(len(line) for line in self.lines)
            timeout_s = step_timeout_s * 4 * tries * max(queued, 1)
        else:
            timeout_s = within_s
        end = now + timeout_s
        step_timeout = step_timeout_s
        for line in self.lines:
            line.start(now, step_timeout)
        imu, lines, by_fd = self.imu, self.lines, self._by_fd
        while True:
            # One pass over the lines a turn: which are busy, and the earliest deadline.
            waiting_imu = imu is not None and imu.polls_outstanding > 0 and now < imu_end
            wake = imu_end if waiting_imu and imu_end < end else end
            busy = []
            for line in lines:
                if line.busy:
                    busy.append(line)
                    deadline = line.deadline
                    if deadline is not None and deadline < wake:
                        wake = deadline
            if not busy and not waiting_imu:
                return
            if idle is not None and busy and min(ln.quiet_until for ln in busy) - now >= IDLE_MIN_S:
                idle()
                idle = None
            fds = [*self._line_fds, imu.fileno()] if waiting_imu else self._line_fds
            wait_s = wake - time.monotonic()
            if quiet is not None:
                wait_s = min(wait_s, QUIET_POLL_S)
            readable = _wait_readable(fds, wait_s)
            now = time.monotonic()
            if quiet is not None and not readable and now < wake:
                # Only a wait old enough asks; then the world must be quiet and nothing
                # arrived meanwhile: what it waits for was lost.
                old = [
                    ln for ln in busy if (t := ln.step_began_s) is not None and now - t >= after_s
                ]
                imu_lost = waiting_imu and now - imu_began >= after_s
                if (old or imu_lost) and quiet() and not _wait_readable(fds, 0.0):
                    for line in old:
                        line.expire(now)
                    if imu_lost:
                        imu_end = now
                continue
            if now - wake > STALL_GRACE_S and not readable:
                # This process woke well after it meant to: the machine stalled it, and the
                # device may have been stalled with it. A deadline that passed unseen is no
                # evidence against the device: look once more, briefly, before judging.
                end += now - wake
                readable = _wait_readable(fds, STALL_GRACE_S)
                now = time.monotonic()
                if not readable:
                    for line in busy:
                        line.postpone(now + STALL_GRACE_S)
                    continue
            for fd in readable:
                line = by_fd.get(fd)
                if line is not None:
                    line.receive(now)
                elif imu is not None:
                    self.imu_samples += imu.pump(self._clock.now())
            for line in busy:
                deadline = line.deadline
                if deadline is not None and now >= deadline:
                    line.feed(b"", now)
            if now >= end:
                for line in self.lines:
                    if line.busy:
                        line.abandon(f"no answer within {timeout_s * 1000:.0f} ms")
                return

    def call(
        self, line: EposLine, request: epos.Request, timeout_s: float, retries: int | None = None
    ) -> epos.Response:
        """One blocking transaction; a line failure or an abort code is a ``DeviceFault``."""
        pending = line.submit(request, retries)
        self.run(timeout_s)
        outcome = pending.outcome
        if isinstance(outcome, epos.TransactionFailure) or outcome is None:
            tries = len(pending.failures)
            raise NoAnswer(
                line.role,
                f"{line.role}: {describe_request(request)} failed after {tries} tries: "
                f"{pending.failures[-1] if pending.failures else outcome}",
            )
        if isinstance(outcome, epos.Acknowledged):
            return epos.WriteObjectResponse(0)
        if not outcome.ok:
            raise DeviceRefused(
                f"{line.role}: {describe_request(request)} refused: 0x{outcome.error_code:08X} "
                f"{epos.abort_message(outcome.error_code)}"
            )
        return outcome


def set_frame_timeout(exchange: Exchange, line: EposLine, ms: int, timeout_s: float) -> int | None:
    """Set the RS-232 frame timeout (0x2005) of the EPOS on ``line``; returns the old value,
    or None (with a warning) if the drive refuses: it then keeps its own."""
    entry = epos.RS232_FRAME_TIMEOUT
    try:
        response = exchange.call(line, entry.read(0), timeout_s)
        assert isinstance(response, epos.ReadObjectResponse)
        exchange.call(line, entry.write(ms, 0), timeout_s)
    except DeviceRefused as exc:
        warnings.warn(f"{exc}; retries after a broken frame may wait for its own", stacklevel=2)
        return None
    return entry.decode(response.data)


def restore_frame_timeout(exchange: Exchange, line: EposLine, ms: int, timeout_s: float) -> None:
    """Put back a frame timeout ``set_frame_timeout`` changed (one try: shutting down)."""
    exchange.call(line, epos.RS232_FRAME_TIMEOUT.write(ms, 0), timeout_s, retries=0)


@dataclass(frozen=True)
class DriveInfo:
    hardware_version: int
    software_version: int
    statusword: int


EPOS_24_5 = 0x6210
HARDWARE_VERSION_MASK = 0xFFF0


class EposDrive:
    """One EPOS in current mode, addressed by node id on its line (0: the drive on the port)."""

    def __init__(self, line: EposLine, role: str, *, node_id: int, timeout_s: float = 0.5):
        self.line = line
        self.role = role
        self.node_id = node_id
        self.timeout_s = timeout_s
        self.enabled = False
        # Set before the enable request goes out (its answer may be lost with the drive on),
        # or when a statusword read shows the drive on: this drive may drive its motor.
        self.ever_enabled = False
        # The last current setpoint the drive acknowledged: what it holds; None: not known.
        self.setpoint_mA: int | None = None
        self._last_write: tuple[Pending, int] | None = None  # the last setpoint queued, its value

    def _read(self, exchange: Exchange, entry: epos.ObjectEntry) -> int:
        response = exchange.call(self.line, entry.read(self.node_id), self.timeout_s)
        assert isinstance(response, epos.ReadObjectResponse)
        return entry.decode(response.data)

    def _write(self, exchange: Exchange, entry: epos.ObjectEntry, value: int) -> None:
        exchange.call(self.line, entry.write(value, self.node_id), self.timeout_s)

    def _expect_state(self, exchange: Exchange, wanted: epos.DriveState, after: str) -> int:
        statusword = self._read(exchange, epos.STATUSWORD)
        state = epos.decode_statusword(statusword)
        if state is not wanted:
            raise DeviceFault(
                f"{self.role}: after {after} the drive is {state.name.lower()} "
                f"(statusword 0x{statusword:04X}), expected {wanted.name.lower()}"
            )
        return statusword

    def setup(self, exchange: Exchange, *, enable: bool) -> DriveInfo:
        """Identify the drive, clear a fault, and (``enable``) ``enable`` it."""
        hardware = self._read(exchange, epos.HARDWARE_VERSION)
        software = self._read(exchange, epos.SOFTWARE_VERSION)
        if hardware & HARDWARE_VERSION_MASK != EPOS_24_5:
            warnings.warn(
                f"{self.role}: hardware version 0x{hardware:04X} is not an EPOS 24/5 (0x6210)",
                stacklevel=2,
            )
        statusword = self._read(exchange, epos.STATUSWORD)
        if epos.decode_statusword(statusword) is epos.DriveState.OPERATION_ENABLED:
            self.ever_enabled = True  # left on by whatever ran before
        if epos.decode_statusword(statusword) is epos.DriveState.FAULT:
            self._write(exchange, epos.CONTROLWORD, epos.Controlword.DISABLE_VOLTAGE)
            self._write(exchange, epos.CONTROLWORD, epos.Controlword.FAULT_RESET)
            statusword = self._read(exchange, epos.STATUSWORD)
            if statusword & epos.StatuswordBit.FAULT:
                raise DeviceFault(f"{self.role}: {self.fault_reason(exchange)}; reset failed")
        if enable:
            statusword = self.enable(exchange)
        return DriveInfo(hardware, software, statusword)

    def enable(self, exchange: Exchange) -> int:
        """The current-mode enable sequence at a 0 mA setpoint, checking the statusword at
        each step; returns the last statusword read (operation enabled)."""
        self._write(exchange, epos.CURRENT_SETTING, 0)
        self.setpoint_mA = 0
        self._write(exchange, epos.MODES_OF_OPERATION, epos.OperationMode.CURRENT)
        self._check_current_mode(exchange)
        self._write(exchange, epos.CONTROLWORD, epos.Controlword.SHUTDOWN)
        self._expect_state(exchange, epos.DriveState.READY_TO_SWITCH_ON, "shutdown")
        self._write(exchange, epos.CONTROLWORD, epos.Controlword.SWITCH_ON)
        self._expect_state(exchange, epos.DriveState.SWITCHED_ON, "switch on")
        self.ever_enabled = True
        self._write(exchange, epos.CONTROLWORD, epos.Controlword.ENABLE_OPERATION)
        self.enabled = True
        return self._expect_state(exchange, epos.DriveState.OPERATION_ENABLED, "enable operation")

    def _check_current_mode(self, exchange: Exchange) -> None:
        """The mode display (0x6061) must say current mode; a drive without that object is
        taken at its word, since it accepted the write of 0x6060."""
        try:
            mode = self._read(exchange, epos.MODES_OF_OPERATION_DISPLAY)
        except DeviceRefused as exc:
            warnings.warn(f"{self.role}: cannot check the mode ({exc})", stacklevel=2)
            return
        if mode != epos.OperationMode.CURRENT:
            raise DeviceFault(f"{self.role}: refused current mode (mode display {mode})")

    def fault_reason(self, exchange: Exchange) -> str:
        """What the drive's error history says (best effort)."""
        try:
            code = self._read(exchange, epos.ERROR_HISTORY[0])
        except DeviceFault:
            return "drive fault"
        return f"drive fault 0x{code & 0xFFFF:04X} {epos.device_error_message(code & 0xFFFF)}"

    def queue_cycle(
        self, current_mA: int | None, read_status: bool, read_current: bool = False
    ) -> tuple[Pending | None, ...]:
        """Queue this cycle's two transactions: the setpoint, then the velocity, or, when
        ``read_status`` (``read_current``), the statusword (the actual current, 0x6078) in its
        place: a third would not fit a 100 Hz cycle at 115200 baud. Returns (write, velocity,
        status, current) with None for what is not queued."""
        line, node = self.line, self.node_id
        write = None
        if current_mA is not None:
            self.settle_setpoint()
            write = line.submit(epos.CURRENT_SETTING.write(current_mA, node))
            self._last_write = (write, current_mA)
        if read_status:
            return write, None, line.submit(epos.STATUSWORD.read(node)), None
        if read_current:
            return write, None, None, line.submit(epos.CURRENT_ACTUAL.read(node))
        return write, line.submit(epos.VELOCITY_ACTUAL.read(node)), None, None

    def settle_setpoint(self) -> None:
        """Take the last setpoint queued as held once the drive has acknowledged it."""
        if self._last_write is not None and acknowledged(self._last_write[0].outcome):
            self.setpoint_mA, self._last_write = self._last_write[1], None

    def held(self, current_mA: int) -> None:
        """The drive acknowledged ``current_mA`` outside the cycle (the shutdown's zero)."""
        self.setpoint_mA, self._last_write = current_mA, None

    @property
    def unconfirmed_mA(self) -> int | None:
        """A setpoint asked after the last acknowledged one and never acknowledged (it may
        or may not have reached the drive); None if there is none."""
        self.settle_setpoint()
        return None if self._last_write is None else self._last_write[1]


def acknowledged(outcome: epos.Outcome | None) -> bool:
    """The drive took the request: an answer without an abort code."""
    if outcome is None or isinstance(outcome, epos.TransactionFailure):
        return False
    return isinstance(outcome, epos.Acknowledged) or outcome.ok
