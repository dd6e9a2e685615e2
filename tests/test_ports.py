import os
import queue
import select
import termios
import time

import pytest
import serial

from fakes.faults import LineFaults
from fakes.ports import BITS_PER_BYTE, USB_PACKET_BYTES, Line, UsbAdapter
from fakes.reactor import Reactor
from twip_hil.clock import RealClock, SimClock

pytestmark = pytest.mark.timeout(20)

ALL_BYTES = bytes(range(256))


class Device:
    """The device end of a line as the emulated devices use it: the host's bytes as ``serve``
    hands them over on the reactor's thread, replies queued with ``send``."""

    def __init__(self, line: Line) -> None:
        self.line = line
        self._received: queue.SimpleQueue[bytes] = queue.SimpleQueue()
        line.serve(self._received.put)

    def send(self, data: bytes) -> float:
        return self.line.send(data)

    def read(self, timeout_s: float) -> bytes:
        """What the host has written, waiting up to ``timeout_s`` for the first of it."""
        try:
            chunks = [self._received.get(timeout=timeout_s)]
        except queue.Empty:
            return b""
        while True:
            try:
                chunks.append(self._received.get_nowait())
            except queue.Empty:
                return b"".join(chunks)


@pytest.fixture
def open_line():
    """Make served lines and pyserial clients; close them all at the end."""
    made = []

    def make(*, host_baud=None, **kwargs):
        kwargs.setdefault("clock", RealClock())
        kwargs.setdefault("baud", 38400)
        line = Line(**kwargs)
        host = serial.Serial(line.slave_path, host_baud or line.baud, timeout=1.0)
        made.append((line, host))
        return Device(line), host

    yield make
    for line, host in made:
        host.close()
        line.close()


def read_exactly(device, n, timeout_s=5.0):
    data = b""
    deadline = time.monotonic() + timeout_s
    while len(data) < n and time.monotonic() < deadline:
        data += device.read(0.05)
    return data


def wait_for(condition, timeout_s=5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.005)
    return True


def test_raw_bytes_pass_both_ways(open_line):
    device, host = open_line()
    device.send(ALL_BYTES)
    assert host.read(256) == ALL_BYTES
    host.write(ALL_BYTES)
    assert read_exactly(device, 256) == ALL_BYTES


def test_slave_shows_the_nominal_baud_and_stays_raw():
    with Line(baud=115200, clock=RealClock()) as line:
        device = Device(line)
        fd = os.open(line.slave_path, os.O_RDWR | os.O_NOCTTY)  # no set-up by the client
        try:
            attrs = termios.tcgetattr(fd)
            assert attrs[4] == attrs[5] == termios.B115200
            os.write(fd, b"a\nb\r\x03\x11")  # no newline translation, no signals, no flow control
            assert read_exactly(device, 6) == b"a\nb\r\x03\x11"
        finally:
            os.close(fd)


def test_a_silent_host_hands_the_device_nothing(open_line):
    device, _ = open_line()
    assert device.read(0.02) == b""


def test_pacing_never_faster_than_the_wire(open_line):
    device, host = open_line(baud=38400)
    n = 1920  # 500 ms at 38400 baud: long enough that one scheduling stall cannot hide pacing
    wire_s = n * BITS_PER_BYTE / 38400
    host.timeout = 0.005
    arrivals = []
    start = time.monotonic()
    device.send(b"\x55" * n)
    received = 0
    while received < n and time.monotonic() - start < 5.0:
        received += len(host.read(n - received))
        arrivals.append((time.monotonic() - start, received))
    done_s = arrivals[-1][0]
    assert received == n
    assert done_s >= 0.95 * wire_s
    for elapsed_s, count in arrivals:  # progressive: never ahead of the line rate
        assert count <= elapsed_s / (BITS_PER_BYTE / 38400) + device.line._chunk_bytes
    assert sum(1 for _, count in arrivals if 0 < count < n) >= 3


def test_send_tells_when_the_wire_is_free_and_the_last_byte_comes_no_sooner(open_line):
    device, host = open_line(baud=115200)
    start = time.monotonic()
    free_s = device.send(b"\xaa" * 230)  # 20 ms at 115200
    assert free_s - start >= 230 * BITS_PER_BYTE / 115200
    assert host.read(230) == b"\xaa" * 230
    assert time.monotonic() >= free_s


def test_host_bytes_written_while_its_earlier_ones_are_on_the_wire_arrive_behind_them(open_line):
    device, host = open_line(baud=9600)  # 1.04 ms a byte
    byte_s = BITS_PER_BYTE / 9600
    start = time.monotonic()
    host.write(b"\x10" * 10)
    assert read_exactly(device, 10) == b"\x10" * 10  # the device has it, its UART still busy
    host.write(b"\x20" * 10)
    assert read_exactly(device, 10) == b"\x20" * 10
    assert device.line.arrived_s >= start + 20 * byte_s


def test_bytes_read_in_one_wake_up_arrive_from_it_not_after_the_lines_served_before():
    """Two lines of one reactor, both readable when it first looks: each device takes 50 ms
    over the bytes, yet each line's byte arrives its wire time after the reactor's wake-up
    that saw it (the one served second used to count from the first one's end, 50 ms
    later). Checked against the reactor's own wake-up, not a clock the machine's speed
    moves."""
    reactor = Reactor()
    lines = [Line(baud=115200, clock=RealClock(), reactor=reactor) for _ in range(2)]
    hosts = [serial.Serial(line.slave_path, 115200, timeout=1.0) for line in lines]
    served = queue.SimpleQueue()
    try:
        for host in hosts:
            host.write(b"\x10")
        masters = {line._master for line in lines}
        deadline_s = time.monotonic() + 5.0  # a pty hands bytes over asynchronously
        while set(select.select(list(masters), [], [], 0.01)[0]) != masters:
            assert time.monotonic() < deadline_s, "the host's bytes never reached the lines"

        def on_bytes(data: bytes, line: Line) -> None:
            served.put((reactor.woke_s, line.arrived_s))
            time.sleep(0.05)

        for line in lines:
            line.serve(lambda data, line=line: on_bytes(data, line))
        reactor.start()
        (woke_s, first_s), (again_s, second_s) = (served.get(timeout=5.0) for _ in lines)
        assert woke_s == again_s  # one wake-up saw both
        assert first_s == second_s == pytest.approx(woke_s + BITS_PER_BYTE / 115200)
    finally:
        for host in hosts:
            host.close()
        for line in lines:
            line.close()
        reactor.stop()


def test_latency_delays_bytes_to_the_host(open_line):
    device, host = open_line(faults=LineFaults(latency_s=0.08))
    start = time.monotonic()
    device.send(b"x")
    assert host.read(1) == b"x"
    assert time.monotonic() - start >= 0.08


def test_client_can_close_and_reopen_without_eio(open_line):
    device, host = open_line()
    host.write(b"one")
    assert read_exactly(device, 3) == b"one"
    host.close()
    assert device.read(0.02) == b""  # no client: silence, not EIO
    free_s = device.send(b"lost?")  # goes nowhere useful, must not fail
    time.sleep(free_s - time.monotonic() + 0.2)  # released, and flushed by the reopening
    host.open()
    host.write(b"two")
    assert read_exactly(device, 3) == b"two"
    device.send(b"back")
    assert host.read(4) == b"back"


def test_device_writes_without_a_reading_host_overflow_instead_of_blocking():
    with Line(baud=38400, clock=SimClock(), pace=False) as line:
        line.send(b"z" * 200_000)
        assert line.overflowed > 0


def corrupted_copy(seed, data, **faults):
    clock = SimClock()
    with Line(baud=38400, clock=clock, pace=False, faults=LineFaults(**faults), seed=seed) as line:
        device = Device(line)
        host = serial.Serial(line.slave_path, 38400, timeout=0.05)
        try:
            host.write(data)
            received = read_exactly(device, len(data), timeout_s=0.5)
            line.send(data)
            sent = host.read(len(data) + 1)
        finally:
            host.close()
        return received, sent, line


def test_corruption_flips_bits_at_the_set_rate_and_is_seeded():
    data = bytes(range(256)) * 12  # 3072 bytes each way
    received, sent, line = corrupted_copy(7, data, corrupt_p=0.1)
    for got in (received, sent):
        assert len(got) == len(data)
        flipped = sum(a != b for a, b in zip(got, data, strict=True))
        assert 220 < flipped < 400  # binomial(3072, 0.1): mean 307, sd 17
    assert line.corrupted == sum(a != b for a, b in zip(received + sent, data * 2, strict=True))
    assert corrupted_copy(7, data, corrupt_p=0.1)[:2] == (received, sent)
    assert corrupted_copy(8, data, corrupt_p=0.1)[:2] != (received, sent)


def test_drop_loses_bytes_at_the_set_rate():
    data = bytes(range(256)) * 12
    received, sent, line = corrupted_copy(3, data, drop_p=0.2)
    for got in (received, sent):
        assert 2300 < len(got) < 2600  # binomial(3072, 0.8): mean 2458, sd 22
    assert line.dropped == 2 * len(data) - len(received) - len(sent)


def test_stall_loses_everything_for_its_duration_then_recovers():
    clock = SimClock()
    faults = LineFaults(stalls=((1.0, 0.5),))
    with Line(baud=38400, clock=clock, pace=False, faults=faults) as line:
        device = Device(line)
        host = serial.Serial(line.slave_path, 38400, timeout=0.05)
        try:
            host.write(b"before")
            assert read_exactly(device, 6, 0.5) == b"before"
            clock.sleep_until(1.2)
            host.write(b"during")
            assert device.read(0.05) == b""
            line.send(b"during")
            assert host.read(6) == b""
            clock.sleep_until(1.5)
            host.write(b"after")
            assert read_exactly(device, 5, 0.5) == b"after"
            line.send(b"after")
            assert host.read(5) == b"after"
            assert line.dropped == 12
        finally:
            host.close()


def test_disconnect_silences_the_line_for_good_but_the_port_stays_open():
    clock = SimClock()
    with Line(baud=38400, clock=clock, pace=False, faults=LineFaults(disconnect_at_s=2.0)) as line:
        device = Device(line)
        host = serial.Serial(line.slave_path, 38400, timeout=0.05)
        try:
            line.send(b"ok")
            assert host.read(2) == b"ok"
            clock.sleep_until(2.0)
            line.send(b"gone")
            host.write(b"gone")
            assert host.read(4) == b""
            assert device.read(0.05) == b""
            clock.sleep_until(100.0)
            host.write(b"still gone")
            assert device.read(0.05) == b""
            assert host.is_open
        finally:
            host.close()


def test_hangup_closes_the_pty_under_the_host():
    clock = SimClock()
    with Line(baud=38400, clock=clock, pace=False, faults=LineFaults(hangup_at_s=1.0)) as line:
        Device(line)
        host = serial.Serial(line.slave_path, 38400, timeout=0.05)
        try:
            clock.sleep_until(1.0)  # a served line hangs up on time, even with nothing said
            assert wait_for(lambda: not os.path.exists(line.slave_path))
            with pytest.raises(serial.SerialException):
                host.read(1)
            with pytest.raises(serial.SerialException):
                host.write(b"x")
            line.send(b"nobody")  # the device side just sees a dead line
        finally:
            host.close()


def test_close_is_idempotent_and_a_closed_line_is_inert(hold_ptys):
    line = Line(baud=38400, clock=RealClock())
    path = line.slave_path
    hold_ptys([path])  # gone once closed, never another test's pty of the same number
    line.close()
    line.close()
    line.send(b"after close")
    device = Device(line)  # serving a closed line hands over nothing
    assert device.read(0.01) == b""
    assert not os.path.exists(path)


def test_a_host_at_the_wrong_speed_gets_garbage_both_ways():
    with (
        Line(baud=38400, clock=RealClock(), pace=False, seed=3) as line,
        serial.Serial(line.slave_path, 115200, timeout=0.5) as host,
    ):
        device = Device(line)
        host.write(b"\x0e")
        assert device.read(0.5) != b"\x0e"
        line.send(b"hello")
        assert host.read(5) != b"hello"
        assert line.garbled == 6
        host.baudrate = 38400
        host.write(b"\x0e")
        assert device.read(0.5) == b"\x0e"


# -- a USB adapter's latency timer ------------------------------------------------------------


def test_an_adapter_holds_a_short_reply_until_its_timer_expires():
    adapter = UsbAdapter(0.016, anchor_s=10.0)
    assert adapter.receive(10.001) == (10.016, None)  # the 1 ms reply waits out the 16 ms
    assert adapter.receive(10.002) == (10.016, None)  # and takes the next byte along
    assert adapter.receive(10.017) == (10.032, None)  # after an expiry: the next one
    assert adapter.receive(10.1) == (10.112, None)  # idle expiries kept the beat


def test_an_adapter_passes_a_full_packet_on_at_once_and_restarts_its_timer():
    adapter = UsbAdapter(0.016)
    byte_s = BITS_PER_BYTE / 115200
    releases = [adapter.receive((i + 1) * byte_s) for i in range(USB_PACKET_BYTES + 1)]
    full_s = USB_PACKET_BYTES * byte_s
    assert releases[: USB_PACKET_BYTES - 1] == [(0.016, None)] * (USB_PACKET_BYTES - 1)
    assert releases[USB_PACKET_BYTES - 1] == (full_s, 0.016)  # the packet's bytes go with it
    assert releases[-1] == (full_s + 0.016, None)  # the timer restarted when it went


def test_an_adapter_line_queues_one_chunk_per_packet():
    """On the line's own schedule (nothing sent: the reactor is never started), a reply that
    fills a packet in two sends moves its first part up to the packet's time."""
    reactor = Reactor()
    timer_s = 0.016
    line = Line(baud=115200, clock=RealClock(), reactor=reactor,
                faults=LineFaults(latency_timer_s=timer_s))  # fmt: skip
    try:
        byte_s = BITS_PER_BYTE / 115200
        assert line.adapter is not None
        start_s = line.adapter.anchor_s + 1000 * timer_s  # on an expiry, well in the future
        line.send(b"a" * 40, start_s=start_s)
        ((due_s, chunk),) = line._pending
        assert (due_s, chunk) == (pytest.approx(start_s + timer_s, abs=1e-9), b"a" * 40)
        line.send(b"b" * 40, start_s=start_s + 40 * byte_s)
        full_s = start_s + USB_PACKET_BYTES * byte_s
        due_s, chunks = zip(*line._pending, strict=True)
        assert chunks == (b"a" * 40, b"b" * 22, b"b" * 18)
        assert due_s == pytest.approx((full_s, full_s, full_s + timer_s), abs=1e-9)
    finally:
        line.close()
        reactor.stop()


def test_an_adapter_line_hands_every_byte_over_in_order(open_line):
    device, host = open_line(baud=115200, faults=LineFaults(latency_timer_s=0.002))
    data = bytes(range(200))
    for first in range(0, len(data), 7):
        device.send(data[first : first + 7])
    assert host.read(len(data)) == data


def test_a_simulated_clock_has_no_adapter():
    with Line(baud=115200, clock=SimClock(), pace=False,
              faults=LineFaults(latency_timer_s=0.016)) as line:  # fmt: skip
        assert line.adapter is None
