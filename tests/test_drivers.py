"""Host driver behaviour that needs no emulated robot: a scripted EPOS on a socket pair."""

from __future__ import annotations

import socket
import threading
import time

import pytest
from doubles import ScriptedPort

from protocols import epos
from twip_hil.clock import RealClock, SimClock
from twip_hil.host.drivers import DeviceFault, EposLine, Exchange
from twip_hil.host.drivers import exchange as exchanging

pytestmark = pytest.mark.timeout(20)


def slow_first_answer(sock: socket.socket, delay_s: float) -> threading.Thread:
    """An EPOS that takes ``delay_s`` before its first ready-ack, then answers at once."""

    def serve() -> None:
        device = epos.DeviceConnection()
        first = True
        while True:
            try:
                data = sock.recv(64)
            except OSError:  # the test closed the pair
                return
            if not data:
                return
            if first:
                time.sleep(delay_s)
                first = False
            out = device.receive_data(data, time.monotonic())
            for event in device.events():
                if isinstance(event, epos.RequestReceived):
                    response = epos.ReadObjectResponse(0, (1234).to_bytes(4, "little"))
                    out += device.send(response, time.monotonic())
            try:
                sock.sendall(out)
            except OSError:
                return

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    return thread


@pytest.fixture
def line():
    host, device = socket.socketpair()
    yield EposLine(ScriptedPort(sock=host), "left", retries=0), device
    host.close()
    device.close()


def test_a_deadline_missed_while_this_process_was_stalled_is_not_a_dead_drive(line, monkeypatch):
    epos_line, device = line
    slow_first_answer(device, delay_s=0.16)  # stalled with the host, it answers just after
    real_wait = exchanging.wait_readable
    stalled = []

    def wait(fds, timeout_s):
        if not stalled:  # the machine freezes this process for 150 ms, past the deadline
            stalled.append(True)
            time.sleep(0.15)
            return []
        return real_wait(fds, timeout_s)

    monkeypatch.setattr(exchanging, "wait_readable", wait)
    exchange = Exchange(RealClock(), [epos_line])
    response = exchange.call(epos_line, epos.VELOCITY_ACTUAL.read(0), timeout_s=0.1)
    assert epos.VELOCITY_ACTUAL.decode(response.data) == 1234


def test_a_slow_drive_while_this_process_runs_still_times_out(line):
    epos_line, device = line
    slow_first_answer(device, delay_s=0.3)
    exchange = Exchange(RealClock(), [epos_line])
    with pytest.raises(DeviceFault, match="timeout waiting for the ready-ack"):
        exchange.call(epos_line, epos.VELOCITY_ACTUAL.read(0), timeout_s=0.1)


def test_idle_runs_once_in_the_silence_a_written_request_guarantees(monkeypatch):
    """At 115200 the request's 7 bytes after its opcode, and the answer's first byte, take
    0.69 ms on the wire: the exchange's idle() runs there, once, with the ready-ack already
    answered and the end-ack still to come; a line of unknown baud promises no silence and
    idle() waits. The silence is the one promised when the ready-ack was read (its time as
    the exchange saw it), not what is left of it by the time idle() looks: that depends on
    the machine's speed."""
    host, device = socket.socketpair()
    slow_first_answer(device, delay_s=0.0)
    seen = []
    try:
        line = EposLine(ScriptedPort(sock=host), "left", retries=0, baud=115200)
        sent = line.port.writes
        pending = line.submit(epos.VELOCITY_ACTUAL.read(0))
        read_at = []
        receive = line.receive
        monkeypatch.setattr(line, "receive", lambda now: (read_at.append(now), receive(now)))

        def idle() -> None:
            seen.append(([len(d) for d in sent], line.quiet_until - read_at[-1]))

        Exchange(RealClock(), [line]).run(0.1, idle=idle)
        assert epos.VELOCITY_ACTUAL.decode(pending.outcome.data) == 1234
        ((written, promised_s),) = seen
        assert written == [1, len(epos.VELOCITY_ACTUAL.read(0).encode()) - 1]
        assert promised_s == pytest.approx((written[1] + 1) * 10 / 115200)
        assert promised_s >= exchanging.IDLE_MIN_S

        unknown = EposLine(ScriptedPort(sock=host), "left", retries=0)
        unknown.submit(epos.VELOCITY_ACTUAL.read(0))
        Exchange(RealClock(), [unknown]).run(0.1, idle=lambda: seen.append("unknown"))
        assert "unknown" not in seen
    finally:
        host.close()
        device.close()


def test_an_end_ack_goes_out_with_the_next_transactions_opcode_and_the_last_alone():
    """Back to back on the wire either way; one write less a transaction. Both answers are
    read whole, so the drive took the merged bytes as the end-ack and a new opcode."""
    host, device = socket.socketpair()
    slow_first_answer(device, delay_s=0.0)
    try:
        line = EposLine(ScriptedPort(sock=host), "left", retries=0, baud=115200)
        sent = line.port.writes
        request = epos.VELOCITY_ACTUAL.read(0).encode()
        first, second = (line.submit(epos.VELOCITY_ACTUAL.read(0)) for _ in range(2))
        Exchange(RealClock(), [line]).run(0.1)
        assert [epos.VELOCITY_ACTUAL.decode(p.outcome.data) for p in (first, second)] == [1234] * 2
        opcode, rest = request[:1], request[1:]
        assert sent == [opcode, rest, b"O", b"O" + opcode, rest, b"O", b"O"]
    finally:
        host.close()
        device.close()


def test_a_quiet_simulated_world_ends_a_steps_wait_past_the_frame_timeout(line, monkeypatch):
    """No answer can come once the world is quiet: the step ends ``quiet_after_s`` after it
    began, as it would have at its deadline (20 s here), and fails the same way."""
    epos_line, _silent = line
    clock = SimClock()
    asked, expired = [], []

    def quiet() -> bool:
        asked.append(time.monotonic())
        return True

    clock.add_quiet_probe(quiet)
    expire = epos_line.expire
    monkeypatch.setattr(epos_line, "expire", lambda now: (expired.append(now), expire(now)))
    pending = epos_line.submit(epos.VELOCITY_ACTUAL.read(0))
    t0 = time.monotonic()
    Exchange(clock, [epos_line]).run(20.0, quiet_after_s=0.1)
    assert isinstance(pending.outcome, epos.Timeout)
    assert asked and min(asked) - t0 >= 0.1  # asked only once the step was that old
    assert len(expired) == 1  # ended by the quiet world, not by its deadline


def test_a_world_with_something_in_flight_is_waited_for_to_the_deadline(line):
    epos_line, _silent = line
    assert not SimClock().quiet()  # a world that tells nothing is never taken for quiet
    clock = SimClock()
    clock.add_quiet_probe(lambda: False)
    pending = epos_line.submit(epos.VELOCITY_ACTUAL.read(0))
    t0 = time.monotonic()
    Exchange(clock, [epos_line]).run(0.3, quiet_after_s=0.05)
    assert isinstance(pending.outcome, epos.Timeout)
    assert time.monotonic() - t0 >= 0.3
