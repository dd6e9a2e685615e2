"""The emulated 3DM-GX1 over real pty pairs, with pyserial as the client."""

import itertools
import math
import time

import pytest
import serial

from fakes.faults import DeviceFaults
from fakes.gx1 import MODEL_NUMBER, EmulatedGx1
from fakes.ports import Line
from fakes.world import World
from protocols import gx1
from protocols.gx1 import Command, ReplyParser
from twip_hil.clock import RealClock, SimClock

pytestmark = pytest.mark.timeout(30)

BAUD = 38400
CYCLE_S = 0.0065536


def hx(text: str) -> bytes:
    return bytes.fromhex(text)


def hold(state, tau_Nm, tau_push_Nm, dt_s):
    return state


def spin(state, tau_Nm, tau_push_Nm, dt_s):
    """theta grows at its constant rate theta_dot."""
    phi, theta, phi_dot, theta_dot = state
    return (phi, theta + theta_dot * dt_s, phi_dot, theta_dot)


@pytest.fixture
def imu_port():
    """Make an emulated IMU on a pty line and a pyserial client; stop and close all at the end."""
    made = []

    def make(*, clock=None, state=(0.0, 0.0, 0.0, 0.0), step=hold, **kwargs):
        clock = clock or RealClock()
        line = Line(baud=BAUD, clock=clock, pace=not clock.simulated)
        world = World(step, clock, state)
        imu = EmulatedGx1(line, world, clock, **kwargs)
        host = serial.Serial(line.slave_path, BAUD, timeout=1.0)
        made.append((imu, world, host, line))
        imu.start()
        world.start()
        return imu, host

    yield make
    for imu, world, host, line in made:
        imu.stop()
        world.stop()
        host.close()
        line.close()
        assert imu.error is None


def ask(host, data: bytes, length: int) -> bytes:
    host.write(data)
    return host.read(length)


def read_replies(host, parser, count, timeout_s=5.0):
    replies = []
    deadline = time.monotonic() + timeout_s
    while len(replies) < count and time.monotonic() < deadline:
        replies += parser.feed(host.read(max(1, host.in_waiting)))
    return replies


def test_worked_frames_get_the_expected_replies(imu_port):
    _imu, host = imu_port(state=(0.0, math.radians(-5), 0.0, 0.0), noise=False)
    model = ask(host, hx("28 00 EA"), 7)  # MS-SDK's model-number read
    assert gx1.frame_is_valid(model) and model[0] == 0x28
    assert int.from_bytes(model[1:3], "big") == MODEL_NUMBER
    accel_gain = ask(host, hx("28 00 E6"), 7)
    assert accel_gain[:3] == hx("28 1B 58") and gx1.frame_is_valid(accel_gain)
    assert ask(host, hx("08 82"), 2) == hx("21 34")  # legacy read: gyro gain scale 8500
    assert ask(host, hx("09 71 2C 00 15 AA"), 2) == hx("00 15")  # JAV: baud code 21
    assert ask(host, hx("09 71 EE 00 04 AA"), 2) == hx("00 04")
    euler = ask(host, hx("0E"), 11)
    assert euler[:5] == hx("0E 00 00 FC 72") and gx1.frame_is_valid(euler)  # pitch -5 deg
    for command in (hx("0F C1 C3 C5"), hx("11 C1 C3 C5")):
        ack = ask(host, command, 5)
        assert ack[0] == command[0] and gx1.frame_is_valid(ack)
    assert ask(host, hx("F0"), 5)[:3] == hx("F0 0C 21")  # firmware 3105
    ack = ask(host, hx("10 00 31"), 7)
    assert ack[:3] == hx("10 00 31") and gx1.frame_is_valid(ack)
    frame = gx1.decode_reply(Command.EULER_ACCEL_RATE, host.read(23))
    assert frame.timer_ticks == int.from_bytes(ack[3:5], "big") + 1
    g = gx1.STANDARD_GRAVITY_MPS2
    assert frame.accel_mps2[2] == pytest.approx(-g * math.cos(math.radians(5)), abs=3e-3)


def test_continuous_0x31_at_38400_is_paced_by_the_cycle(imu_port):
    imu, host = imu_port(noise=False)
    parser = ReplyParser()
    request = gx1.encode_continuous(Command.EULER_ACCEL_RATE)
    parser.sent(request)
    host.write(request)
    arrivals, ticks = [], []
    deadline = time.monotonic() + 1.0
    while time.monotonic() < deadline:
        for reply in parser.feed(host.read(max(1, host.in_waiting))):
            if isinstance(reply, gx1.EulerAccelRate):
                arrivals.append(time.monotonic())
                ticks.append(reply.timer_ticks)
    assert len(ticks) >= 2
    elapsed_s = arrivals[-1] - arrivals[0]
    assert len(ticks) - 1 <= 167 * elapsed_s + 3  # 23 bytes at 38400 leave at most 167/s
    assert all(b > a for a, b in itertools.pairwise(ticks))  # at most one frame per cycle
    assert (parser.skipped_bytes, parser.bad_checksums) == (0, 0)

    stop = gx1.encode_stop_continuous()
    parser.sent(stop)
    host.write(stop)
    host.timeout = 0.1
    while host.read(64):  # frames still on their way
        pass
    assert host.read(64) == b""
    assert imu.streaming is None


def test_polled_while_streaming(imu_port):
    _imu, host = imu_port(noise=False)
    parser = ReplyParser()
    for request in (gx1.encode_continuous(Command.EULER_ACCEL_RATE), hx("07"), hx("28 00 82")):
        parser.sent(request)
        host.write(request)
        time.sleep(0.02)
    replies = []
    deadline = time.monotonic() + 5.0
    while parser.pending and time.monotonic() < deadline:
        replies += parser.feed(host.read(max(1, host.in_waiting)))
    replies += read_replies(host, parser, 2)  # the stream goes on after the polled replies
    kinds = {type(r) for r in replies}
    assert {gx1.ContinuousAck, gx1.EulerAccelRate, gx1.Temperature, gx1.EepromValue} <= kinds
    assert [r.value for r in replies if isinstance(r, gx1.EepromValue)] == [8500]
    assert (parser.skipped_bytes, parser.bad_checksums, parser.pending) == (0, 0, 0)


def test_silent_fault_stops_all_output(imu_port):
    _imu, host = imu_port(faults=DeviceFaults(silent_at_s=0.3), noise=False)
    assert len(ask(host, hx("0E"), 11)) == 11
    time.sleep(0.35)
    host.timeout = 0.2
    assert ask(host, hx("0E"), 11) == b""


def test_a_slow_imu_holds_each_reply_for_its_respond_time(imu_port):
    respond_s = 0.2
    _imu, host = imu_port(faults=DeviceFaults(respond_s=respond_s), noise=False)
    for command, length in ((hx("0E"), 11), (hx("31"), 23)):
        start_s = time.monotonic()
        reply = ask(host, command, length)
        assert time.monotonic() - start_s >= respond_s
        assert reply[0] == command[0] and gx1.frame_is_valid(reply)


def test_respond_time_waits_no_simulated_time():
    """On a simulated clock a reply comes at once: far sooner than the 5 s asked."""
    clock = SimClock()
    line = Line(baud=BAUD, clock=clock, pace=False)
    imu = EmulatedGx1(
        line,
        World(hold, clock, (0.0, 0.0, 0.0, 0.0)),
        clock,
        noise=False,
        faults=DeviceFaults(respond_s=5.0),
    )
    with serial.Serial(line.slave_path, BAUD, timeout=2.0) as host:
        imu.start()
        try:
            assert gx1.frame_is_valid(ask(host, hx("0E"), 11))
        finally:
            imu.stop()
            line.close()


def run_simulated(noise: bool) -> list[gx1.Reply]:
    """A scripted session on a simulated clock; the host waits for each answer (lockstep)."""
    clock = SimClock()
    line = Line(baud=BAUD, clock=clock, pace=False)
    world = World(spin, clock, (0.0, 0.1, 0.0, 0.5))
    imu = EmulatedGx1(line, world, clock, noise=noise, seed=11)
    host = serial.Serial(line.slave_path, BAUD, timeout=1.0)
    imu.start()
    world.start()
    parser = ReplyParser()
    replies = []
    try:

        def send(data: bytes, count: int) -> None:
            parser.sent(data)
            host.write(data)
            replies.extend(read_replies(host, parser, count))

        send(hx("0E"), 1)
        clock.sleep_until(0.1)
        send(hx("0E"), 1)
        send(gx1.encode_continuous(Command.EULER_ACCEL_RATE), 1)
        clock.sleep_until(0.2)
        replies.extend(read_replies(host, parser, 15))  # cycles 16..30
        send(hx("07"), 1)
        clock.sleep_until(0.25)
        replies.extend(read_replies(host, parser, 8))  # cycles 31..38
    finally:
        imu.stop()
        world.stop()
        host.close()
        line.close()
    assert (parser.skipped_bytes, parser.bad_checksums) == (0, 0)
    return replies


def test_simulated_clock_answers_from_the_plant_at_each_cycle():
    replies = run_simulated(noise=False)
    first, second, ack = replies[:3]
    assert first.timer_ticks == 0 and first.pitch_rad == pytest.approx(0.1, abs=1e-4)
    assert second.timer_ticks == 15  # int(0.1 / 6.5536 ms)
    assert second.pitch_rad == pytest.approx(0.1 + 0.5 * 0.1, abs=2e-3)
    assert ack == gx1.ContinuousAck(0x31, 15)
    frames = [r for r in replies if isinstance(r, gx1.EulerAccelRate)]
    assert [f.timer_ticks for f in frames] == list(range(16, 39))
    for f in frames:  # the plant sampled at each frame's own cycle, to the world's 1 ms step
        assert f.pitch_rad == pytest.approx(0.1 + 0.5 * f.timer_ticks * CYCLE_S, abs=2e-3)
        assert f.rate_rad_s[1] == pytest.approx(0.5, abs=2e-4)


def test_simulated_runs_are_deterministic():
    assert run_simulated(noise=True) == run_simulated(noise=True)
