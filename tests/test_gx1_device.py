"""The emulated 3DM-GX1's device logic, driven through ``handle``/``poll`` without threads."""

import math
import time
from dataclasses import dataclass

import pytest

from fakes.faults import DeviceFaults
from fakes.gx1 import MODEL_NUMBER, EmulatedGx1, Gx1Noise
from protocols import gx1
from protocols.gx1 import Command, ReplyParser

G = gx1.STANDARD_GRAVITY_MPS2
CYCLE_S = 0.0065536
T0 = 100.0


def hx(text: str) -> bytes:
    return bytes.fromhex(text)


@dataclass
class Snap:
    theta_rad: float
    theta_dot_rad_s: float


class StillWorld:
    """The plant held at a given state; tests move it by assigning ``theta``/``theta_dot``."""

    def __init__(self, theta: float = 0.0, theta_dot: float = 0.0) -> None:
        self.theta, self.theta_dot = theta, theta_dot

    def snapshot(self) -> Snap:
        return Snap(self.theta, self.theta_dot)

    def advance_to(self, t_s: float) -> None:
        pass


class ManualClock:
    simulated = False

    def __init__(self, t_s: float = T0) -> None:
        self.t_s = t_s

    def now(self) -> float:
        return self.t_s


class NoLine:
    baud = 38400
    wire_free_s = 0.0  # long idle


def device(world=None, **kwargs) -> EmulatedGx1:
    kwargs.setdefault("noise", False)
    return EmulatedGx1(NoLine(), world or StillWorld(), ManualClock(), **kwargs)


def at(cycle: float) -> float:
    return T0 + cycle * CYCLE_S


def decode(command: Command, frame: bytes, **kwargs):
    return gx1.decode_reply(command, frame, **kwargs)


# --- EEPROM, both generations ---------------------------------------------------------------


@pytest.mark.parametrize(
    ("address", "value"),
    [(130, 8500), (230, 7000), (232, 2000), (238, 16), (240, 16), (242, 256), (246, 1), (44, 63)],
)
def test_eeprom_defaults_in_both_generations(address, value):
    imu = device()
    legacy = imu.handle(gx1.encode_read_eeprom(address, legacy=True), at(3))
    assert legacy == value.to_bytes(2, "big")
    reply = imu.handle(gx1.encode_read_eeprom(address), at(3))
    assert reply == gx1.encode_reply(gx1.EepromValue(address, value, 3))


def test_model_number_read_as_ms_sdk_does():
    reply = decode(Command.READ_EEPROM, device().handle(hx("28 00 EA"), at(1)), address=234)
    assert reply.value == MODEL_NUMBER > 0


def test_jav_writes_are_echoed_and_shared_by_both_generations():
    imu = device()
    assert imu.handle(hx("09 71 2C 00 15 AA"), at(0)) == hx("00 15")
    assert imu.handle(hx("09 71 EE 00 04 AA"), at(0)) == hx("00 04")
    assert decode(Command.READ_EEPROM, imu.handle(hx("28 00 2C"), at(0))).value == 21
    frame = imu.handle(gx1.encode_write_eeprom(230, 8500), at(2))
    assert frame == gx1.encode_reply(gx1.EepromWritten(230, 8500, 2))
    assert imu.handle(hx("08 E6"), at(2)) == hx("21 34")
    assert imu.cycle_s == pytest.approx(CYCLE_S)  # settings take effect at the next power-up


def test_eeprom_at_power_up_sets_cycle_and_gains():
    imu = device(eeprom={238: 4, 240: 10, 242: 250, 246: 10, 230: 8500})
    assert imu.cycle_s == pytest.approx(0.010)
    frame = imu.handle(hx("31"), T0 + 1.0)
    assert frame[11:13] == (-3855 & 0xFFFF).to_bytes(2, "big")  # -1 g at AccelGainScale 8500
    assert decode(Command.EULER_ACCEL_RATE, frame).timer_ticks == 100


# --- Orientation, vectors, quantization -----------------------------------------------------


def test_level_0x31_frame_is_the_quantized_truth():
    frame = device().handle(hx("31"), at(0x2000))
    assert frame == gx1.encode_frame(0x31, [0, 0, 0, 0, 0, -4681, 0, 0, 0, 0x2000])
    assert frame[11:13] == hx("ED B7")  # as in the worked 0x31 frame


def test_pitch_minus_5_deg_is_sent_as_fc72():
    frame = device(StillWorld(math.radians(-5))).handle(hx("0E"), at(0x1234))
    assert frame[:9] == hx("0E 00 00 FC 72 00 00 12 34")
    assert gx1.frame_is_valid(frame)


@pytest.mark.parametrize("theta", [0.3, -1.2, 2.0])
def test_gravity_and_rate_follow_the_plant(theta):
    imu = device(StillWorld(theta, 0.7))
    frame = imu.handle(hx("31"), at(7))
    truth = gx1.EulerAccelRate(
        0.0, theta, 0.0, (G * math.sin(theta), 0.0, -G * math.cos(theta)), (0.0, 0.7, 0.0), 7
    )
    assert frame == gx1.encode_reply(truth)
    reply = decode(Command.EULER_ACCEL_RATE, frame)
    assert reply.pitch_rad == pytest.approx(theta, abs=gx1.ANGLE_RAD_PER_COUNT / 2)
    assert reply.accel_mps2[0] == pytest.approx(G * math.sin(theta), abs=3e-3)


def test_quaternion_and_matrix_agree_with_pitch_and_gravity():
    theta = 0.4
    imu = device(StillWorld(theta))
    q = decode(Command.GYRO_STAB_QUATERNION, imu.handle(hx("05"), at(1))).q
    assert q == pytest.approx((math.cos(theta / 2), 0, math.sin(theta / 2), 0), abs=1e-4)
    m = decode(Command.GYRO_STAB_MATRIX, imu.handle(hx("0B"), at(1))).m
    accel = decode(Command.INST_VECTORS, imu.handle(hx("03"), at(1))).accel_mps2
    expected = tuple(-G * row[2] for row in m)  # M (0, 0, -g): gravity seen in the sensor frame
    assert accel == pytest.approx(expected, abs=5e-3)


def test_temperature_firmware_serial():
    imu = device(temperature_C=31.5)
    assert decode(Command.TEMPERATURE, imu.handle(hx("07"), at(2))).temperature_C == (
        pytest.approx(31.5, abs=0.01)
    )
    firmware = decode(Command.FIRMWARE_VERSION, imu.handle(hx("F0"), at(2)))
    assert firmware.version == "3.1.05"
    assert decode(Command.SERIAL_NUMBER, imu.handle(hx("F1"), at(2))).number == 1234


ANSWERED = [
    gx1.Poll(c)
    for c in Command
    if c not in gx1.ARGUMENT_LENGTH and c not in (Command.NULL, Command.CAPTURE_GYRO_BIAS)
] + [
    gx1.Tare(),
    gx1.RemoveTare(),
    gx1.ReadEeprom(130),
    gx1.ReadEeprom(130, legacy=True),
    gx1.WriteEeprom(122, 0),
    gx1.WriteEeprom(122, 0, legacy=True),
    gx1.SetContinuous(0x0C),
    gx1.InitHardIron(),
    gx1.ComputeHardIron(two_d=True, magnitude_z=100),
]


@pytest.mark.parametrize("request_", ANSWERED, ids=repr)
def test_every_command_gets_one_reply_the_host_parser_takes(request_):
    data = gx1.encode_request(request_)
    imu = device(StillWorld(0.1, -0.2))
    out = imu.handle(data, at(5))
    parser = ReplyParser()
    parser.sent(data)
    replies = parser.feed(out)
    assert len(replies) == 1
    assert (parser.skipped_bytes, parser.bad_checksums, parser.pending) == (0, 0, 0)


def test_hard_iron_sequence_reports_offsets():
    world = StillWorld(0.0)
    imu = device(world)
    assert imu.handle(hx("40 71 3E"), at(1)) == gx1.encode_reply(
        gx1.CommandAck(Command.INIT_HARD_IRON, 1)
    )
    for theta in (-0.5, 0.5):
        world.theta = theta
        data = decode(Command.COLLECT_HARD_IRON, imu.handle(hx("41"), at(2)))
    assert data.mag_min_gauss[0] < data.mag_max_gauss[0]
    offset = decode(Command.COMPUTE_HARD_IRON, imu.handle(hx("42 71 3E 00 00 00"), at(3)))
    assert offset.offset_counts == imu.hard_iron_offset_counts
    assert offset.offset_counts[0] != 0


# --- Timer ticks, continuous mode -----------------------------------------------------------


def test_timer_ticks_once_per_cycle_and_wrap():
    imu = device()
    ticks = [decode(Command.TEMPERATURE, imu.handle(hx("07"), at(c))).timer_ticks for c in (0, 1)]
    assert ticks == [0, 1]
    assert decode(Command.TEMPERATURE, imu.handle(hx("07"), at(1.999))).timer_ticks == 1
    assert decode(Command.TEMPERATURE, imu.handle(hx("07"), at(65537.5))).timer_ticks == 1


@pytest.mark.parametrize(("baud", "merged"), [(38400, True), (115200, False)])
def test_a_frame_that_would_end_just_before_the_next_cycle_ends_at_it(baud, merged):
    """A 0x31 frame takes 5.99 ms at 38400, 0.56 ms short of the next cycle: it starts late
    enough to end with it (one wake-up for its release and the next sample); at 115200 it
    takes 2.0 ms and goes at once."""
    line, clock = NoLine(), ManualClock()
    line.baud = baud
    imu = EmulatedGx1(line, StillWorld(), clock, noise=False)
    clock.t_s = at(0.25)
    imu.handle(hx("100031"), clock.now())  # stream 0x31 from the next cycle
    clock.t_s = at(1)
    frame = imu.poll(clock.now())  # cycle 1's frame, sent at its start
    start_s = imu._service._merged_start_s(len(frame))
    if merged:
        assert start_s is not None
        ends_in_s = start_s + len(frame) * 10 / baud - time.monotonic()
        assert ends_in_s == pytest.approx(at(2) - clock.now(), abs=1e-4)
    else:
        assert start_s is None


def test_continuous_ack_then_one_frame_per_cycle():
    imu = device()
    assert imu.handle(hx("10 00 31"), at(10.2)) == gx1.encode_reply(gx1.ContinuousAck(0x31, 10))
    assert imu.poll(at(10.9)) == b""
    frame = imu.poll(at(11.0))
    assert decode(Command.EULER_ACCEL_RATE, frame).timer_ticks == 11
    assert imu.poll(at(11.5)) == b""
    late = imu.poll(at(15.3))  # real time, late: only the latest cycle, no burst
    assert len(late) == 23 and decode(Command.EULER_ACCEL_RATE, late).timer_ticks == 15
    assert imu.next_due_s() == pytest.approx(at(16))


def test_polled_while_streaming_and_stop():
    imu = device()
    imu.handle(hx("10 00 31"), at(0))
    temperature = imu.handle(hx("07"), at(1.5))
    assert decode(Command.TEMPERATURE, temperature).timer_ticks == 1
    assert len(imu.poll(at(2))) == 23
    assert imu.handle(hx("10 00 00"), at(2.5)) == b""  # the stop gets no reply by default
    assert imu.streaming is None and imu.poll(at(4)) == b""


def test_stop_ack_on_request():
    imu = device(ack_stop=True)
    imu.handle(hx("10 00 0E"), at(0))
    assert imu.handle(hx("10 00 00"), at(3)) == gx1.encode_reply(gx1.ContinuousAck(0, 3))


# --- Tare, gyro bias ------------------------------------------------------------------------


def test_tare_and_remove_tare():
    world = StillWorld(0.2)
    imu = device(world)
    assert imu.handle(hx("0F C1 C3 C5"), at(4)) == gx1.encode_reply(gx1.CommandAck(Command.TARE, 4))
    world.theta = 0.3
    assert decode(Command.GYRO_STAB_EULER, imu.handle(hx("0E"), at(5))).pitch_rad == (
        pytest.approx(0.1, abs=1e-4)
    )
    accel = decode(Command.EULER_ACCEL_RATE, imu.handle(hx("31"), at(5))).accel_mps2
    assert accel[0] == pytest.approx(G * math.sin(0.3), abs=3e-3)  # vectors are not tared
    assert imu.handle(hx("11 C1 C3 C5"), at(6)) == gx1.encode_reply(
        gx1.CommandAck(Command.REMOVE_TARE, 6)
    )
    assert decode(Command.GYRO_STAB_EULER, imu.handle(hx("0E"), at(6))).pitch_rad == (
        pytest.approx(0.3, abs=1e-4)
    )


def test_capture_gyro_bias_takes_seconds_and_removes_the_bias():
    noise = Gx1Noise(0.0, 0.0, 0.0, 0.0, gyro_bias_rad_s=0.02)
    imu = device(noise=noise, seed=3, bias_capture_s=2.5)
    bias = imu.gyro_bias_rad_s
    per = gx1.GainScales().rate_rad_s_per_count
    assert min(abs(b) for b in bias) > 2 * per
    before = decode(Command.EULER_ACCEL_RATE, imu.handle(hx("31"), T0)).rate_rad_s
    assert before == pytest.approx(bias, abs=per)
    imu.handle(hx("10 00 31"), T0)
    assert imu.handle(hx("06 0E"), T0 + 0.1) == b""
    assert imu.poll(T0 + 2.59) == b""  # busy: no frames, no replies
    assert imu.next_due_s() == pytest.approx(T0 + 2.6)
    done = imu.poll(T0 + 2.6)
    k = imu.cycle_at(T0 + 2.6)
    assert done[:5] == gx1.encode_reply(gx1.CommandAck(Command.CAPTURE_GYRO_BIAS, k))
    assert decode(Command.GYRO_STAB_EULER, done[5:]).timer_ticks == k  # the deferred poll
    after = decode(Command.EULER_ACCEL_RATE, imu.poll(at(k + 1)))
    assert after.rate_rad_s == pytest.approx((0.0, 0.0, 0.0), abs=per)
    raw = decode(Command.INST_VECTORS, imu.handle(hx("03"), T0 + 3.0)).rate_rad_s
    assert raw == pytest.approx(bias, abs=per)  # the instantaneous rate keeps the bias


# --- Noise, faults, bad input ---------------------------------------------------------------


def test_noise_is_seeded_and_depends_on_the_cycle_only():
    a, b, c = device(noise=True, seed=7), device(noise=True, seed=7), device(noise=True, seed=8)
    frames_a = [a.handle(hx("31"), at(k)) for k in range(20)]
    assert [b.handle(hx("31"), at(k)) for k in reversed(range(20))][::-1] == frames_a
    assert [c.handle(hx("31"), at(k)) for k in range(20)] != frames_a
    pitch = [decode(Command.EULER_ACCEL_RATE, f).pitch_rad for f in frames_a]
    spread = max(pitch) - min(pitch)
    assert 0.0 < spread < 10 * Gx1Noise().angle_rad
    assert a.handle(hx("31"), at(3)) == frames_a[3]  # one computation per cycle


def test_silent_from_the_fault_time():
    imu = device(faults=DeviceFaults(silent_at_s=1.0))
    imu.handle(hx("10 00 31"), T0)
    assert len(imu.handle(hx("0E"), T0 + 0.5)) == 11
    assert len(imu.poll(T0 + 0.9)) == 23
    assert imu.handle(hx("0E"), T0 + 1.0) == b""
    assert imu.poll(T0 + 1.5) == b""


def test_unknown_bytes_are_counted_and_ignored():
    imu = device()
    assert imu.handle(hx("27 24 25 0F C1 00"), at(1)) == b""
    assert imu.unknown_bytes == 5  # 27 24 25, a tare with a broken key, then its stray C1
    assert len(imu.handle(hx("0E"), at(1))) == 11


def test_commands_split_across_chunks():
    imu = device()
    assert imu.handle(hx("29 71 00"), at(1)) == b""
    assert imu.handle(hx("7A 00 00"), at(1)) == b""
    assert imu.handle(hx("AA 0F C1"), at(1)) == gx1.encode_reply(gx1.EepromWritten(122, 0, 1))
    assert imu.handle(hx("C3 C5"), at(1)) == gx1.encode_reply(gx1.CommandAck(Command.TARE, 1))
