"""One emulated RS-232 line: a pty pair whose master end a fake device owns.

The host opens ``slave_path`` with pyserial exactly as it would open a USB adapter. A pty
delivers bytes instantly, so bytes to the host are paced at the line rate (10 bits per byte,
8N1), in chunks of about a millisecond of wire time, each released only once its last byte
would have left a real UART: the host never sees them faster than the wire allows. Timing bugs
then show against the fakes, not first on the hardware.

A line is served by a ``fakes.reactor.Reactor`` (its own, or one shared by every line of the
robot): ``serve(on_bytes)`` hands the host's bytes to the device on the reactor's thread as
they come, and ``send(reply, start_s)`` queues the reply's chunks, which the reactor releases
when each is due (a precise call: to the microsecond, not a timer's wake-up later). Bytes from
the host reach the pty at once; ``arrived_s`` says when the last ones read would have arrived
on a real wire, counted from the reactor's wake-up on them, and a device answers them with
``send(reply, start_s=line.arrived_s)``. What a device turn still costs beyond the wire is the
wake-ups of the two processes, the host's and this one's, on each other's bytes.

Faults (``fakes.faults.LineFaults``) are applied here, with a seeded RNG, at times measured on
the injected clock from ``epoch_s`` (the robot's start):

- corruption and drop act per byte on both directions;
- latency delays bytes to the host without lowering the throughput (the reactor holds them
  in flight; real-time clock only: a simulated clock has no real time to wait);
- a latency timer makes the line a USB-serial adapter's (``UsbAdapter``): bytes to the host
  are held until the adapter passes them on, when its timer expires or a USB packet fills
  (real-time clock only, as latency). The host's bytes to the device are not held: the
  adapter sends those on as they come;
- during a stall and after a disconnect every byte either way is lost (the device's writes
  still take their wire time), so the host sees silence on a port that stays open;
- a hang-up releases the pty: the host's next read raises ``serial.SerialException`` ("device
  reports readiness to read but returned no data"), writes fail with EIO, and the slave path
  disappears; the device side sees a silent line.

A full host input buffer (a host that does not read) loses the bytes that do not fit, as a
UART overrun would; they are counted in ``overflowed``.

A pty has no baud rate of its own, so the line reads the speed the host set on its end: a
host at another rate than the line's gets garbage both ways, as from a real UART at the wrong
speed (every byte replaced, counted in ``garbled``).
"""

from __future__ import annotations

import collections
import errno
import math
import os
import random
import select
import termios
import threading
import time
import tty
from collections.abc import Callable
from typing import Any

from fakes.errors import EmulationError
from fakes.faults import LineFaults
from fakes.reactor import Reactor, Timer
from fakes.world import Clock
from protocols import BITS_PER_BYTE

USB_PACKET_BYTES = 62  # an FTDI full-speed packet: 64 bytes, of them 2 modem-status bytes
_CHUNK_WIRE_S = 0.001  # bytes to the host are released in chunks of about this much wire time
_HANGUP_WATCH_S = 0.05  # a served line notices a due hang-up at least this often
_READ_SIZE = 4096


class UsbAdapter:
    """What an FTDI USB-serial adapter does to the bytes it receives from the device: it holds
    them and passes them to the host in one USB packet when its latency timer expires, or at
    once when they fill a packet (62 bytes). The timer counts from the last packet passed on
    and, with nothing to pass, the adapter still sends an empty packet at each expiry, so
    expiries fall every ``timer_s`` after the last packet that filled (FTDI AN232B-04).

    That is why a handshake slows to one turn per timer: the host answers a packet at once,
    the device's reply is in the adapter well before the next expiry, and waits for it.

    Pure: fed the times (any monotonic scale) at which the device's bytes have fully arrived,
    in order, it says when each reaches the host.
    """

    def __init__(self, timer_s: float, anchor_s: float = 0.0) -> None:
        if not timer_s > 0.0:
            raise EmulationError(f"timer_s must be positive, got {timer_s}")
        self.timer_s = timer_s
        self.anchor_s = anchor_s  # the last expiry known, or a packet that filled: timer restart
        self._open_release_s: float | None = None  # when the packet being filled goes
        self._open_bytes = 0

    def receive(self, arrived_s: float) -> tuple[float, float | None]:
        """One byte in at ``arrived_s``: (when it reaches the host, and, if it filled the packet,
        the release time promised to that packet's earlier bytes, which now go with it)."""
        release_s = self._open_release_s
        if release_s is not None and arrived_s > release_s:  # that packet has gone
            self.anchor_s, release_s = release_s, None
        if release_s is None:
            expiries = max(1, math.ceil((arrived_s - self.anchor_s) / self.timer_s))
            release_s = self.anchor_s + expiries * self.timer_s
            self._open_bytes = 0
        self._open_bytes += 1
        if self._open_bytes < USB_PACKET_BYTES:
            self._open_release_s = release_s
            return release_s, None
        self.anchor_s, self._open_release_s = arrived_s, None  # full: it goes now
        return arrived_s, release_s


class Line:
    """A pty pair with baud pacing and fault injection; the device reads and writes the master.

    Without ``reactor`` the line makes its own (started when first needed, stopped by
    ``close()``). ``close()`` must come after the device has stopped using the line.
    """

    def __init__(
        self,
        *,
        baud: int,
        clock: Clock,
        pace: bool = True,
        faults: LineFaults | None = None,
        seed: int = 0,
        epoch_s: float | None = None,
        reactor: Reactor | None = None,
    ) -> None:
        if baud <= 0:
            raise EmulationError(f"baud must be positive, got {baud}")
        self.baud = baud
        self.faults = faults or LineFaults()
        self._clock = clock
        self._pace = pace
        self._epoch_s = clock.now() if epoch_s is None else epoch_s
        self._byte_s = BITS_PER_BYTE / baud
        self._chunk_bytes = max(1, round(_CHUNK_WIRE_S / self._byte_s))
        self._rx_rng = random.Random(2 * seed)
        self._tx_rng = random.Random(2 * seed + 1)
        self.dropped = 0  # bytes lost to drop faults, stalls and disconnects (both directions)
        self.corrupted = 0  # bytes with flipped bits (both directions)
        self.overflowed = 0  # bytes to the host lost because its input buffer was full
        self.garbled = 0  # bytes replaced because the host's speed is not the line's

        master, slave = os.openpty()
        for fd in (master, slave):
            tty.setraw(fd)
        speed = self._speed = getattr(termios, f"B{baud}", None)
        if speed is not None:  # what a client sees before it sets its own speed
            attrs = termios.tcgetattr(slave)
            attrs[4] = attrs[5] = speed
            termios.tcsetattr(slave, termios.TCSANOW, attrs)
        os.set_blocking(master, False)
        self._master = master
        self._spare_slave = slave  # held open: a client may close and reopen without EIO
        self.slave_path = os.ttyname(slave)

        self.reactor = reactor or Reactor("twip-line")
        self._own_reactor = reactor is None
        # Never held while calling the reactor: its thread takes this lock inside its own.
        self._lock = threading.Lock()
        self._closed = False
        self._hung_up = False
        self._wire_free_s = 0.0  # monotonic time at which the transmitter is next idle
        self.arrived_s = 0.0  # when the bytes last read would have arrived on a real wire
        self._pending: collections.deque[tuple[float, bytes]] = collections.deque()
        self._release_armed = False  # a reactor call is due for the first pending chunk
        self._release_timer: Timer | None = None
        timer_s = self.faults.latency_timer_s
        self.adapter = UsbAdapter(timer_s, time.monotonic()) if timer_s > 0 and pace else None
        self._on_bytes: Callable[[bytes], None] | None = None
        self._hangup_watch: Timer | None = None

    def host_has_unread(self) -> bool:
        """Bytes sent to the host wait in its input unread. The poll of the pty's slave end
        takes in what the kernel still carries to it, so bytes just sent count."""
        with self._lock:
            if self._closed or self._hung_up:
                return False
            return bool(select.select([self._spare_slave], [], [], 0)[0])

    @property
    def wire_free_s(self) -> float:
        """When (time.monotonic) the bytes sent so far have all left the wire."""
        return self._wire_free_s

    def serve(self, on_bytes: Callable[[bytes], None]) -> None:
        """From now on, hand the host's bytes (faults applied) to ``on_bytes`` on the
        reactor's thread as they come."""
        if self._closed or self._hung_up:
            return
        self._on_bytes = on_bytes
        self.reactor.add_reader(self._master, self._on_readable)
        if self.faults.hangup_at_s is not None:
            self._watch_hangup()
        self._start_own_reactor()

    def unserve(self) -> None:
        """Stop handing bytes over; once it returns, ``on_bytes`` is not running."""
        self._on_bytes = None
        self.reactor.remove_reader(self._master)
        if self._hangup_watch is not None:
            self._hangup_watch.cancel()

    def send(self, data: bytes, start_s: float | None = None) -> float:
        """Queue bytes for the host, the first starting on the wire no earlier than
        ``start_s`` (monotonic; a reply cannot start before its request has arrived, see
        ``arrived_s``); each chunk reaches the host when its last byte has left the wire (with
        added latency, that much later). Returns when the last byte leaves the wire: now
        for no bytes, or on a line that is not paced (its bytes are with the host at once)."""
        if not data:
            return time.monotonic()
        t_s = self._fault_time()
        self._hang_up_if_due(t_s)
        if self.faults.silenced(t_s):
            self.dropped += len(data)
            payload = b""
        else:
            payload = bytes(data)
        if not self._pace:
            with self._lock:
                self._deliver(self._mangle(payload, self._tx_rng))
            return time.monotonic()
        with self._lock:
            if self._closed or self._hung_up:
                return time.monotonic()
            begin_s = max(time.monotonic(), self._wire_free_s, start_s or 0.0)
            self._wire_free_s = wire_free_s = begin_s + len(data) * self._byte_s
            latency_s = self.faults.latency_s
            pending = self._pending
            head_due_s = pending[0][0] if pending else None
            if self.adapter is not None:
                self._queue_through_adapter(payload, len(data), begin_s)
            else:
                for first in range(0, len(data), self._chunk_bytes):
                    chunk = self._mangle(payload[first : first + self._chunk_bytes], self._tx_rng)
                    last = min(first + self._chunk_bytes, len(data))
                    pending.append((begin_s + last * self._byte_s + latency_s, chunk))
            arm = not self._release_armed or pending[0][0] != head_due_s  # new, or sooner
            self._release_armed = True
            first_due_s = pending[0][0]
            if arm and self._release_timer is not None:
                self._release_timer.cancel()
        if arm:
            self._release_timer = self.reactor.call_at(first_due_s, self._release, precise=True)
            self._start_own_reactor()
        return wire_free_s

    def _queue_through_adapter(self, payload: bytes, sent: int, begin_s: float) -> None:
        """Queue ``sent`` bytes starting on the wire at ``begin_s`` as the adapter passes
        them on (lock held): one chunk per packet. A packet that fills takes along the bytes
        of it queued earlier (moved up to its new time). ``payload`` is what is left of the
        bytes after the line's faults (empty on a silenced line: they still take the wire)."""
        assert self.adapter is not None
        pending, latency_s, byte_s = self._pending, self.faults.latency_s, self._byte_s
        groups: list[list[Any]] = []  # [release_s, first, last]
        for i in range(sent):
            release_s, moved_s = self.adapter.receive(begin_s + (i + 1) * byte_s)
            if moved_s is not None:
                _move_up(pending, moved_s + latency_s, release_s + latency_s)
                for group in groups:
                    if group[0] == moved_s:
                        group[0] = release_s
            if groups and groups[-1][0] == release_s:
                groups[-1][2] = i + 1
            else:
                groups.append([release_s, i, i + 1])
        for release_s, first, last in groups:
            chunk = self._mangle(payload[first:last], self._tx_rng)
            pending.append((release_s + latency_s, chunk))

    def close(self) -> None:
        """Release the pty; idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._pending.clear()
        self.unserve()
        if self._own_reactor:
            self.reactor.stop()
        with self._lock:
            os.close(self._master)
            if not self._hung_up:
                os.close(self._spare_slave)

    def __enter__(self) -> Line:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def _start_own_reactor(self) -> None:
        if self._own_reactor:
            self.reactor.start()

    def _on_readable(self) -> None:
        self._hang_up_if_due(self._fault_time())
        data = self._receive() if not self._hung_up else b""
        on_bytes = self._on_bytes
        if data and on_bytes is not None:
            on_bytes(data)

    def _receive(self) -> bytes:
        """What the host has written (faults applied), without waiting."""
        data = self._read_master()
        if data:  # the host's UART sends them from when the reactor saw them (not from now,
            # after the lines served before this one), behind any it is still sending
            sent_s = max(self.reactor.woke_s, self.arrived_s)
            self.arrived_s = sent_s + len(data) * self._byte_s
            if self.faults.silenced(self._fault_time()):
                self.dropped += len(data)
                return b""
        return self._mangle(data, self._rx_rng)

    def _release(self) -> None:
        """Reactor call: hand the host every chunk now due, and ask again for the next."""
        now_s = time.monotonic()
        with self._lock:
            pending = self._pending
            while pending and pending[0][0] <= now_s:
                self._deliver(pending.popleft()[1])
            next_due_s = pending[0][0] if pending else None
            self._release_armed = next_due_s is not None
        if next_due_s is not None:
            timer = self.reactor.call_at(next_due_s, self._release, precise=True)
            with self._lock:
                self._release_timer = timer

    def _watch_hangup(self) -> None:
        """Reactor call while served: a hang-up comes on time even on a silent line."""
        self._hang_up_if_due(self._fault_time())
        if not (self._hung_up or self._closed or self._on_bytes is None):
            due_s = time.monotonic() + _HANGUP_WATCH_S
            self._hangup_watch = self.reactor.call_at(due_s, self._watch_hangup)

    def _fault_time(self) -> float:
        return self._clock.now() - self._epoch_s

    def _hang_up_if_due(self, t_s: float) -> None:
        at_s = self.faults.hangup_at_s
        if at_s is None or t_s < at_s or self._hung_up:
            return
        with self._lock:
            if self._closed or self._hung_up:
                return
            self._hung_up = True
            self._pending.clear()
            # Point the master's fd number at /dev/null rather than closing it, so a read
            # blocked in select() elsewhere never meets a reused descriptor.
            null = os.open(os.devnull, os.O_RDWR)
            os.dup2(null, self._master)
            os.close(null)
            os.close(self._spare_slave)
        self.reactor.remove_reader(self._master)  # /dev/null is always readable

    def _read_master(self) -> bytes:
        try:
            return os.read(self._master, _READ_SIZE)
        except BlockingIOError:
            return b""
        except OSError as exc:  # EIO: no slave open at all (cannot happen with the spare held)
            if exc.errno != errno.EIO:
                raise
            return b""

    def _host_speed_wrong(self) -> bool:
        if self._speed is None or self._hung_up or self._closed:
            return False
        try:
            attrs = termios.tcgetattr(self._spare_slave)
        except termios.error:
            return False
        return attrs[4] != self._speed or attrs[5] != self._speed

    def _mangle(self, data: bytes, rng: random.Random) -> bytes:
        if data and self._host_speed_wrong():
            self.garbled += len(data)
            return bytes(rng.randrange(256) for _ in data)
        drop_p, corrupt_p = self.faults.drop_p, self.faults.corrupt_p
        if not data or (drop_p == 0.0 and corrupt_p == 0.0):
            return data
        out = bytearray()
        for byte in data:
            if drop_p and rng.random() < drop_p:
                self.dropped += 1
                continue
            if corrupt_p and rng.random() < corrupt_p:
                byte ^= rng.randrange(1, 256)
                self.corrupted += 1
            out.append(byte)
        return bytes(out)

    def _deliver(self, chunk: bytes) -> None:
        """Hand bytes to the host (lock held); what its full buffer cannot take is lost."""
        if not chunk or self._closed or self._hung_up:
            return
        try:
            written = os.write(self._master, chunk)
        except OSError:  # EAGAIN: the host's buffer is full
            written = 0
        self.overflowed += len(chunk) - written


def _move_up(pending: collections.deque[tuple[float, bytes]], due_s: float, now_s: float) -> None:
    """Give the chunks at the end of ``pending`` due at ``due_s`` the sooner time ``now_s``."""
    i = len(pending)
    while i and pending[i - 1][0] == due_s:
        i -= 1
        pending[i] = (now_s, pending[i][1])
