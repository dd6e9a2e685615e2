"""The port layer: pyserial ports opened for the drivers, and the few calls they make on them.

Reads never block: every port is opened with ``timeout=0`` and waited on with ``select``, so
one thread can serve the IMU stream and both drives' handshakes at once. A port that raises
is a lost line (``LineLost``), whatever it raised.
"""

from __future__ import annotations

import os
import select
import time
import warnings
from typing import Protocol

import serial

from twip_hil.host.drivers.errors import DeviceFault, LineLost

READ_CHUNK = 4096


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


def wait_readable(fds: list[int], timeout_s: float) -> list[int]:
    """The descriptors of ``fds`` readable within ``timeout_s`` (none: the time passed)."""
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
        if not wait_readable([port.fileno()], quiet_s):
            return
        read_available(port, role)


def read_available(port: Port, role: str) -> bytes:
    """What has arrived on ``port`` (b"" if nothing)."""
    try:
        return port.read(READ_CHUNK)
    except Exception as exc:  # whatever a port raises, the line is gone
        raise LineLost(f"{role}: line lost ({exc})") from None


def write(port: Port, data: bytes, role: str) -> None:
    """Write ``data`` whole; a stalled line is a ``DeviceFault``, a failing one ``LineLost``."""
    try:
        port.write(data)
    except serial.SerialTimeoutException:
        raise DeviceFault(f"{role}: write timed out (line stalled or unplugged)") from None
    except Exception as exc:  # whatever a port raises, the line is gone
        raise LineLost(f"{role}: line lost ({exc})") from None
