"""3DM-GX1 codec: the worked frames of docs/protocols.md in both directions, the checksum pitfalls,
and property tests for round trips, chunking, garbage and random input."""

import itertools
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocols import gx1
from protocols.gx1 import (
    ARGUMENT_LENGTH,
    REPLY_LENGTH,
    STREAMABLE,
    BadArguments,
    Command,
    CommandAck,
    CommandParser,
    ComputeHardIron,
    ContinuousAck,
    EepromValue,
    EepromWritten,
    EulerAccelRate,
    EulerAngles,
    FirmwareVersion,
    GainScales,
    Gx1Error,
    InitHardIron,
    OrientationMatrix,
    Poll,
    Quaternion,
    QuaternionVectors,
    ReadEeprom,
    RemoveTare,
    ReplyParser,
    SerialNumber,
    SetContinuous,
    Tare,
    Temperature,
    UnknownByte,
    Vectors,
    WriteEeprom,
)

PROPERTY = settings(derandomize=True, database=None, max_examples=200, deadline=None)


def hx(text: str) -> bytes:
    return bytes.fromhex(text)


# --- Worked examples, docs/protocols.md (verbatim) -----------------------------------------

EULER_0E = hx("0E 07 1C FC 72 40 00 12 34 55 D0")
CONTINUOUS_ACK_31 = hx("10 00 31 01 00 01 41")
EEPROM_28_7000 = hx("28 1B 58 01 00 1C 80")
FRAME_31 = hx("31 07 1C FC 72 40 00 00 00 00 00 ED B7 00 00 00 00 00 00 20 00 51 76")

HOST_FRAMES = [
    (hx("09 71 2C 00 15 AA"), WriteEeprom(44, 21, legacy=True)),  # JAV: 115200
    (hx("09 71 EE 00 04 AA"), WriteEeprom(238, 4, legacy=True)),  # JAV: "100 Hz" cycle
    (hx("09 71 F0 00 0A AA"), WriteEeprom(240, 10, legacy=True)),
    (hx("09 71 F2 00 FA AA"), WriteEeprom(242, 250, legacy=True)),
    (hx("09 71 F6 00 0A AA"), WriteEeprom(246, 10, legacy=True)),
    (hx("10 00 31"), SetContinuous(0x31)),  # JAV, QT, ZEB: start continuous 0x31
    (hx("10 00 00"), SetContinuous(0)),  # stop
    (hx("28 00 EA"), ReadEeprom(234)),  # MS-SDK: model number
    (hx("0F C1 C3 C5"), Tare()),
    (hx("11 C1 C3 C5"), RemoveTare()),
    (hx("08 82"), ReadEeprom(130, legacy=True)),
    (hx("29 71 00 EE 00 04 AA"), WriteEeprom(238, 4)),
    (hx("40 71 3E"), InitHardIron()),
    (hx("42 71 3E 01 FF 38"), ComputeHardIron(two_d=True, magnitude_z=-200)),
    (hx("0E"), Poll(Command.GYRO_STAB_EULER)),
    (hx("31"), Poll(Command.EULER_ACCEL_RATE)),
]


@pytest.mark.parametrize(("frame", "request_"), HOST_FRAMES)
def test_host_frames_encode_and_parse(frame, request_):
    assert gx1.encode_request(request_) == frame
    assert CommandParser().feed(frame) == [request_]


def test_host_frame_helpers():
    assert gx1.encode_write_eeprom(44, 21, legacy=True) == hx("09 71 2C 00 15 AA")
    assert gx1.encode_continuous(Command.EULER_ACCEL_RATE) == hx("10 00 31")
    assert gx1.encode_stop_continuous() == hx("10 00 00")
    assert gx1.encode_read_eeprom(234) == hx("28 00 EA")
    assert gx1.encode_read_eeprom(130, legacy=True) == hx("08 82")
    assert gx1.encode_tare() == hx("0F C1 C3 C5")
    assert gx1.encode_remove_tare() == hx("11 C1 C3 C5")
    assert gx1.encode_init_hard_iron() == hx("40 71 3E")
    assert gx1.encode_compute_hard_iron(two_d=False) == hx("42 71 3E 00 00 00")
    assert gx1.encode_command(Command.SERIAL_NUMBER) == hx("F1")


def test_euler_0e_worked_example():
    reply = gx1.decode_reply(Command.GYRO_STAB_EULER, EULER_0E)
    assert isinstance(reply, EulerAngles)
    assert math.degrees(reply.roll_rad) == pytest.approx(9.998, abs=5e-4)
    assert math.degrees(reply.pitch_rad) == pytest.approx(-4.999, abs=5e-4)
    assert math.degrees(reply.yaw_rad) == pytest.approx(90.0, abs=1e-9)
    assert reply.timer_ticks == 0x1234
    assert gx1.encode_reply(reply) == EULER_0E
    from_si = EulerAngles(
        Command.GYRO_STAB_EULER, math.radians(10), math.radians(-5), math.radians(90), 0x1234
    )
    assert gx1.encode_reply(from_si) == EULER_0E


def test_continuous_ack_worked_example():
    assert gx1.encode_reply(ContinuousAck(0x31, 0x0100)) == CONTINUOUS_ACK_31
    assert gx1.decode_reply(Command.CONTINUOUS, CONTINUOUS_ACK_31) == ContinuousAck(0x31, 0x0100)


def test_eeprom_28_worked_example():
    assert gx1.encode_reply(EepromValue(230, 7000, 0x0100)) == EEPROM_28_7000
    reply = gx1.decode_reply(Command.READ_EEPROM, EEPROM_28_7000, address=230)
    assert reply == EepromValue(230, 7000, 0x0100)


def test_euler_accel_rate_worked_example():
    reply = gx1.decode_reply(Command.EULER_ACCEL_RATE, FRAME_31)
    assert isinstance(reply, EulerAccelRate)
    assert math.degrees(reply.pitch_rad) == pytest.approx(-4.999, abs=5e-4)
    assert reply.accel_mps2[:2] == (0.0, 0.0)
    assert reply.accel_mps2[2] / gx1.STANDARD_GRAVITY_MPS2 == pytest.approx(-1.0, abs=2.2e-4)
    assert reply.rate_rad_s == (0.0, 0.0, 0.0)
    assert reply.timer_ticks == 0x2000
    assert gx1.encode_reply(reply) == FRAME_31
    one_g_down = EulerAccelRate(
        math.radians(10),
        math.radians(-5),
        math.radians(90),
        (0.0, 0.0, -gx1.STANDARD_GRAVITY_MPS2),
        (0.0, 0.0, 0.0),
        0x2000,
    )
    assert gx1.encode_reply(one_g_down) == FRAME_31


def test_minus_one_g_is_minus_4681_counts():
    frame = gx1.encode_reply(
        EulerAccelRate(0, 0, 0, (0, 0, -gx1.STANDARD_GRAVITY_MPS2), (0, 0, 0), 0)
    )
    assert frame[11:13] == hx("ED B7")  # -4681


def test_legacy_eeprom_replies_are_bare_words():
    assert gx1.encode_reply(EepromValue(130, 8500, None)) == hx("21 34")
    assert gx1.decode_reply(Command.READ_EEPROM_LEGACY, hx("21 34"), address=130) == EepromValue(
        130, 8500, None
    )
    assert gx1.encode_reply(EepromWritten(44, 21, None)) == hx("00 15")
    assert gx1.decode_reply(Command.WRITE_EEPROM_LEGACY, hx("00 15")) == EepromWritten(
        None, 21, None
    )


# --- Checksum pitfalls ----------------------------------------------------------------------


def test_header_at_or_above_0x80_is_added_unsigned():
    # 0xF0 + 0x1009 = 0x10F9; a sign-extended header (0xFFF0) would give 0x0FF9.
    frame = gx1.encode_reply(FirmwareVersion(4105))
    assert frame == hx("F0 10 09 10 F9")
    assert gx1.decode_reply(Command.FIRMWARE_VERSION, frame) == FirmwareVersion(4105)
    assert FirmwareVersion(4105).version == "4.1.05"
    assert gx1.checksum(hx("F1 00 01")) == 0x00F2


def test_checksum_at_or_above_0x8000_compares_unsigned():
    frame = hx("0E 7F FF 00 00 00 00 00 01 80 0E")  # 0x0E + 0x7FFF + 0x0001 = 0x800E
    assert gx1.frame_is_valid(frame)
    parser = ReplyParser()
    parser.expect(Command.GYRO_STAB_EULER)
    (reply,) = parser.feed(frame)
    assert reply.roll_rad == pytest.approx(32767 * gx1.ANGLE_RAD_PER_COUNT)
    assert parser.bad_checksums == 0


def test_checksum_wraps_mod_2_16():
    frame = hx("F1 FF FF 00 F0")  # 0xF1 + 0xFFFF = 0x100F0
    assert gx1.decode_reply(Command.SERIAL_NUMBER, frame) == SerialNumber(0xFFFF)


def test_bad_checksum_is_rejected():
    broken = EULER_0E[:-1] + bytes([EULER_0E[-1] ^ 1])
    assert not gx1.frame_is_valid(broken)
    with pytest.raises(Gx1Error, match="checksum"):
        gx1.decode_reply(Command.GYRO_STAB_EULER, broken)


def test_decode_reply_rejects_wrong_length_and_header():
    with pytest.raises(Gx1Error, match="11 bytes"):
        gx1.decode_reply(Command.GYRO_STAB_EULER, EULER_0E[:-1])
    with pytest.raises(Gx1Error, match="starts with"):
        gx1.decode_reply(Command.INST_EULER, EULER_0E)
    with pytest.raises(Gx1Error, match="unknown command"):
        gx1.decode_reply(0x27, EULER_0E)


# --- Tables and scale factors ---------------------------------------------------------------


def test_reply_lengths_match_spec_table():
    lengths = {
        0x01: 23, 0x02: 23, 0x03: 23, 0x04: 13, 0x05: 13, 0x06: 5, 0x07: 7, 0x08: 2, 0x09: 2,
        0x0A: 23, 0x0B: 23, 0x0C: 31, 0x0D: 11, 0x0E: 11, 0x0F: 5, 0x10: 7, 0x11: 5, 0x12: 31,
        0x28: 7, 0x29: 7, 0x31: 23, 0x40: 5, 0x41: 23, 0x42: 11, 0xF0: 5, 0xF1: 5,
    }  # fmt: skip
    assert {int(c): n for c, n in REPLY_LENGTH.items() if n} == lengths


def test_calculation_cycle_rule_fits_known_settings():
    assert gx1.calc_cycle_s(16, 16, 256, 1) == pytest.approx(0.0065536)
    assert gx1.calc_cycle_s(4, 10, 250, 10) == pytest.approx(0.010)
    assert gx1.calc_cycle_s(4, 10, 250, 3) == pytest.approx(0.003)


def test_gain_scaling():
    g = GainScales()
    assert (g.accel, g.gyro, g.mag) == (7000, 8500, 2000)
    assert 32767 * g.accel_mps2_per_count / gx1.STANDARD_GRAVITY_MPS2 == pytest.approx(7.0, 1e-4)
    assert 32767 * g.rate_rad_s_per_count == pytest.approx(8.5, 1e-4)
    assert g.rate_rad_s_per_count == pytest.approx(2.594e-4, 1e-3)
    with pytest.raises(Gx1Error):
        GainScales(accel=0)


def test_temperature_scaling():
    assert gx1.temperature_count(25.0) == 9830
    frame = gx1.encode_reply(Temperature(25.0, 7))
    reply = gx1.decode_reply(Command.TEMPERATURE, frame)
    assert reply.temperature_C == pytest.approx(25.0, abs=0.01)


def test_matrix_words_are_column_major():
    words = list(range(1, 10))  # word k = m[k % 3][k // 3] / 8192
    frame = gx1.encode_frame(Command.GYRO_STAB_MATRIX, [*words, 5])
    reply = gx1.decode_reply(Command.GYRO_STAB_MATRIX, frame)
    assert isinstance(reply, OrientationMatrix)
    assert [[round(x * 8192) for x in row] for row in reply.m] == [[1, 4, 7], [2, 5, 8], [3, 6, 9]]
    assert gx1.encode_reply(reply) == frame


def test_quantization_saturates_vectors_and_wraps_angles():
    big = EulerAccelRate(math.pi, 0.0, -math.pi, (1e3, -1e3, 0.0), (1e9, 0.0, 0.0), 0)
    frame = gx1.encode_reply(big)
    reply = gx1.decode_reply(Command.EULER_ACCEL_RATE, frame)
    assert reply.roll_rad == pytest.approx(-math.pi)  # +180 deg is sent as -32768
    assert frame[7:9] == hx("7F FF") and frame[9:11] == hx("80 00")
    assert frame[13:15] == hx("7F FF")
    with pytest.raises(Gx1Error):
        gx1.encode_reply(EulerAngles(Command.INST_EULER, math.nan, 0, 0, 0))


def test_encoders_reject_bad_fields():
    with pytest.raises(Gx1Error):
        gx1.encode_request(Poll(Command.TARE))  # takes arguments
    with pytest.raises(Gx1Error):
        gx1.encode_read_eeprom(300, legacy=True)  # 1-byte address
    with pytest.raises(Gx1Error):
        gx1.encode_request(SetContinuous(0x07))
    with pytest.raises(Gx1Error):
        gx1.encode_reply(EulerAngles(Command.GYRO_STAB_EULER, 0, 0, 0, 70000))
    with pytest.raises(Gx1Error):
        gx1.encode_frame(0x0E, [0x10000])


# --- Device-role command parser -------------------------------------------------------------


def test_command_parser_waits_for_split_arguments():
    parser = CommandParser()
    assert parser.feed(hx("29 71")) == []
    assert parser.feed(hx("00 E6 1B")) == []
    assert parser.feed(hx("58 AA 0E")) == [WriteEeprom(230, 7000), Poll(Command.GYRO_STAB_EULER)]


def test_command_parser_reports_unknown_and_bad_bytes():
    parser = CommandParser()
    events = parser.feed(hx("27 0F C1 00 0E"))
    assert events == [
        UnknownByte(0x27),
        BadArguments(Command.TARE, hx("C1 00 0E")),  # the argument bytes seen
        UnknownByte(0xC1),
        Poll(Command.NULL),
        Poll(Command.GYRO_STAB_EULER),
    ]
    assert (parser.unknown_bytes, parser.bad_arguments) == (2, 1)
    assert parser.feed(hx("10 00 07")) == [
        BadArguments(Command.CONTINUOUS, hx("00 07")),
        Poll(Command.NULL),
        Poll(Command.TEMPERATURE),
    ]


# --- Host-role reply parser -----------------------------------------------------------------


def test_polled_fifo_with_legacy_reply_and_addresses():
    parser = ReplyParser()
    parser.sent(gx1.encode_read_eeprom(130, legacy=True))
    parser.sent(gx1.encode_read_eeprom(230))
    parser.sent(gx1.encode_command(Command.GYRO_STAB_EULER))
    assert parser.pending == 3
    stream = hx("21 34") + EEPROM_28_7000 + EULER_0E
    replies = [r for byte in stream for r in parser.feed(bytes([byte]))]
    assert replies == [
        EepromValue(130, 8500, None),
        EepromValue(230, 7000, 0x0100),
        gx1.decode_reply(Command.GYRO_STAB_EULER, EULER_0E),
    ]
    assert parser.pending == 0
    assert (parser.skipped_bytes, parser.bad_checksums) == (0, 0)


def test_continuous_with_polled_reply_in_between():
    parser = ReplyParser()
    parser.sent(gx1.encode_continuous(Command.EULER_ACCEL_RATE))
    parser.sent(gx1.encode_command(Command.TEMPERATURE))
    temperature = gx1.encode_reply(Temperature(30.0, 0x2001))
    replies = parser.feed(CONTINUOUS_ACK_31 + FRAME_31 + temperature + FRAME_31)
    assert [type(r) for r in replies] == [
        ContinuousAck,
        EulerAccelRate,
        Temperature,
        EulerAccelRate,
    ]
    assert parser.streaming == Command.EULER_ACCEL_RATE


def test_stream_resynchronises_after_garbage_and_corruption():
    parser = ReplyParser()
    parser.stream(Command.EULER_ACCEL_RATE)
    corrupted = FRAME_31[:5] + bytes([FRAME_31[5] ^ 0x40]) + FRAME_31[6:]
    replies = parser.feed(b"\x31\x00garbage" + FRAME_31 + corrupted + FRAME_31)
    assert len(replies) == 2
    assert parser.bad_checksums == 2  # the stray 0x31 and the corrupted frame
    assert parser.skipped_bytes == 9 + 23


def test_lost_reply_is_counted_when_a_later_one_arrives():
    parser = ReplyParser()
    parser.expect(Command.TEMPERATURE)
    parser.expect(Command.GYRO_STAB_EULER)
    assert parser.feed(EULER_0E) == [gx1.decode_reply(Command.GYRO_STAB_EULER, EULER_0E)]
    assert (parser.missed_replies, parser.pending) == (1, 0)


def test_stop_keeps_draining_old_stream_and_accepts_a_stop_ack():
    parser = ReplyParser()
    parser.stream(Command.EULER_ACCEL_RATE)
    parser.sent(gx1.encode_stop_continuous())
    assert parser.streaming is None
    stop_ack = gx1.encode_reply(ContinuousAck(0, 0x2002))
    replies = parser.feed(FRAME_31 + stop_ack + FRAME_31)
    assert [type(r) for r in replies] == [EulerAccelRate, ContinuousAck]
    assert parser.skipped_bytes == 23  # the old stream ends with the next other reply


def test_gains_apply_to_decoding():
    parser = ReplyParser(GainScales(accel=8500, gyro=10000, mag=2000))
    parser.stream(Command.EULER_ACCEL_RATE)
    (reply,) = parser.feed(FRAME_31)
    assert reply.accel_mps2[2] == pytest.approx(-4681 * 8500 / 32768000 * 9.80665)
    parser.gains = GainScales()
    (reply,) = parser.feed(FRAME_31)
    assert reply.accel_mps2[2] == pytest.approx(-4681 * 7000 / 32768000 * 9.80665)


# --- Property tests -------------------------------------------------------------------------

RESPONSIVE = sorted(c for c, n in REPLY_LENGTH.items() if n)
WORD = st.integers(0, 0xFFFF)
gains_st = st.builds(
    GainScales, st.integers(1, 0xFFFF), st.integers(1, 0xFFFF), st.integers(1, 0xFFFF)
)


@st.composite
def reply_frames(draw, commands=RESPONSIVE):
    """(command, frame) for any reply with arbitrary words."""
    command = draw(st.sampled_from(commands))
    length = REPLY_LENGTH[command]
    if length == 2:
        return command, draw(st.binary(min_size=2, max_size=2))
    if command == Command.CONTINUOUS:
        words = [draw(st.sampled_from([0, *sorted(STREAMABLE)])), draw(WORD)]
    else:
        words = draw(st.lists(WORD, min_size=(length - 3) // 2, max_size=(length - 3) // 2))
    return command, gx1.encode_frame(command, words)


@PROPERTY
@given(reply_frames(), gains_st, st.none() | st.integers(0, 0xFFFF))
def test_every_reply_round_trips_bytes_exactly(command_frame, gains, address):
    command, frame = command_frame
    reply = gx1.decode_reply(command, frame, gains, address=address)
    assert gx1.encode_reply(reply, gains) == frame


finite = st.floats(-1e3, 1e3, allow_nan=False)
angle = st.floats(-math.pi, math.pi * (1 - 1e-9), allow_nan=False)
ticks = st.integers(0, 0xFFFF)


@PROPERTY
@given(
    angle, angle, angle, st.tuples(finite, finite, finite), st.tuples(finite, finite, finite), ticks
)
def test_si_values_round_trip_within_half_a_count(roll, pitch, yaw, accel, rate, tt):
    gains = GainScales()
    sent = EulerAccelRate(roll, pitch, yaw, accel, rate, tt)
    got = gx1.decode_reply(Command.EULER_ACCEL_RATE, gx1.encode_reply(sent, gains), gains)
    half_angle = gx1.ANGLE_RAD_PER_COUNT / 2 + 1e-12
    for a, b in zip((roll, pitch, yaw), (got.roll_rad, got.pitch_rad, got.yaw_rad), strict=True):
        assert abs(math.remainder(a - b, 2 * math.pi)) <= half_angle
    for values, decoded, per in (
        (accel, got.accel_mps2, gains.accel_mps2_per_count),
        (rate, got.rate_rad_s, gains.rate_rad_s_per_count),
    ):
        for v, d in zip(values, decoded, strict=True):
            clamped = min(max(v, -32768 * per), 32767 * per)
            assert abs(clamped - d) <= per / 2 * (1 + 1e-9)
    assert got.timer_ticks == tt


requests_st = st.one_of(
    st.builds(Poll, st.sampled_from(sorted(c for c in Command if c not in ARGUMENT_LENGTH))),
    st.builds(Tare),
    st.builds(RemoveTare),
    st.builds(ReadEeprom, st.integers(0, 0xFFFF)),
    st.builds(ReadEeprom, st.integers(0, 0xFF), st.just(True)),
    st.builds(WriteEeprom, st.integers(0, 0xFFFF), WORD),
    st.builds(WriteEeprom, st.integers(0, 0xFF), WORD, st.just(True)),
    st.builds(SetContinuous, st.sampled_from([0, *sorted(STREAMABLE)])),
    st.builds(InitHardIron),
    st.builds(ComputeHardIron, st.booleans(), st.integers(-0x8000, 0x7FFF)),
)


def chunked(data: bytes, cuts: list[int]) -> list[bytes]:
    points = sorted({c % (len(data) + 1) for c in cuts})
    edges = [0, *points, len(data)]
    return [data[a:b] for a, b in itertools.pairwise(edges)]


@PROPERTY
@given(st.lists(requests_st, min_size=1, max_size=12), st.lists(st.integers(0, 10_000)))
def test_requests_round_trip_through_any_chunking(requests, cuts):
    data = b"".join(gx1.encode_request(r) for r in requests)
    parser = CommandParser()
    events = [e for chunk in chunked(data, cuts) for e in parser.feed(chunk)]
    assert events == requests
    assert (parser.unknown_bytes, parser.bad_arguments) == (0, 0)


@st.composite
def polled_streams(draw):
    """A parser told what the host sent, and (command, frame, address) of each reply."""
    frames = []
    parser = ReplyParser()
    for _ in range(draw(st.integers(1, 10))):
        command, frame = draw(reply_frames([c for c in RESPONSIVE if c != Command.CONTINUOUS]))
        address = draw(st.integers(0, 0xFF))
        if command in (Command.READ_EEPROM_LEGACY, Command.READ_EEPROM):
            parser.sent(gx1.encode_read_eeprom(address, legacy=command == 0x08))
        elif command in (Command.WRITE_EEPROM_LEGACY, Command.WRITE_EEPROM):
            parser.sent(gx1.encode_write_eeprom(address, 1, legacy=command == 0x09))
        else:
            parser.expect(command, address=None)
        frames.append((command, frame, address))
    return parser, frames


@PROPERTY
@given(polled_streams(), st.lists(st.integers(0, 10_000)))
def test_polled_replies_decode_the_same_under_any_chunking(session, cuts):
    parser, frames = session
    data = b"".join(f for _, f, _ in frames)
    replies = [r for chunk in chunked(data, cuts) for r in parser.feed(chunk)]
    wanted = [
        gx1.decode_reply(c, f, address=a if c in (0x08, 0x09, 0x28, 0x29) else None)
        for c, f, a in frames
    ]
    assert replies == wanted
    assert (parser.skipped_bytes, parser.bad_checksums, parser.pending) == (0, 0, 0)


stream_frames = st.lists(
    st.tuples(angle, angle, st.tuples(finite, finite, finite), ticks), min_size=1, max_size=8
).map(lambda items: [gx1.encode_reply(EulerAccelRate(r, p, 0.0, v, v, t)) for r, p, v, t in items])


@PROPERTY
@given(stream_frames, st.lists(st.integers(0, 10_000)))
def test_stream_decodes_the_same_under_any_chunking(frames, cuts):
    data = b"".join(frames)
    whole = ReplyParser()
    whole.stream(Command.EULER_ACCEL_RATE)
    pieces = ReplyParser()
    pieces.stream(Command.EULER_ACCEL_RATE)
    expected = whole.feed(data)
    assert len(expected) == len(frames)
    assert [r for chunk in chunked(data, cuts) for r in pieces.feed(chunk)] == expected


@PROPERTY
@given(stream_frames, st.lists(st.binary(max_size=40), min_size=1, max_size=9))
def test_garbage_between_stream_frames_is_skipped(frames, garbage):
    parser = ReplyParser()
    parser.stream(Command.EULER_ACCEL_RATE)
    data = b""
    for i, frame in enumerate(frames):
        data += garbage[i % len(garbage)] + frame
    replies = parser.feed(data + b"\x00" * 23)  # trailing bytes flush a stray header at the end
    wanted = [gx1.decode_reply(Command.EULER_ACCEL_RATE, f) for f in frames]
    it = iter(replies)
    assert all(any(r == w for r in it) for w in wanted)  # every frame, in order
    assert parser.skipped_bytes + 23 * len(replies) == len(data) + 23  # every byte accounted


@PROPERTY
@given(
    st.lists(st.binary(max_size=64), max_size=12),
    st.lists(st.sampled_from(RESPONSIVE), max_size=4),
    st.none() | st.sampled_from(sorted(STREAMABLE)),
)
def test_random_bytes_never_raise_in_the_reply_parser(chunks, awaited, streamed):
    parser = ReplyParser()
    for command in awaited:
        parser.expect(command)
    parser.stream(streamed)
    total = 0
    for chunk in chunks:
        total += len(chunk)
        for reply in parser.feed(chunk):
            assert isinstance(reply, gx1.Reply)
    assert parser.skipped_bytes <= total


@PROPERTY
@given(st.lists(st.binary(max_size=64), max_size=12))
def test_random_bytes_never_raise_in_the_command_parser(chunks):
    parser = CommandParser()
    for chunk in chunks:
        for event in parser.feed(chunk):
            assert isinstance(event, gx1.CommandEvent)
    assert parser.unknown_bytes <= sum(map(len, chunks))


@PROPERTY
@given(st.lists(st.binary(max_size=64), max_size=12))
def test_random_host_bytes_never_raise_in_sent(chunks):
    parser = ReplyParser()
    for chunk in chunks:
        parser.sent(chunk)
        parser.feed(chunk)


def test_quaternion_and_vector_replies_from_si():
    q = Quaternion(Command.GYRO_STAB_QUATERNION, (1.0, 0.0, -0.5, 0.25), 3)
    frame = gx1.encode_reply(q)
    assert frame[:3] == hx("05 20 00")
    assert gx1.decode_reply(Command.GYRO_STAB_QUATERNION, frame) == q
    v = Vectors(Command.INST_VECTORS, (0.2, 0.0, 0.4), (0.0, 0.0, -9.80665), (0.0, 0.1, 0.0), 9)
    got = gx1.decode_reply(Command.INST_VECTORS, gx1.encode_reply(v))
    assert got.mag_gauss == pytest.approx(v.mag_gauss, abs=1e-4)
    assert got.rate_rad_s == pytest.approx(v.rate_rad_s, abs=2e-4)
    qv = QuaternionVectors(
        Command.GYRO_STAB_QUAT_VECTORS, (1, 0, 0, 0), v.mag_gauss, v.accel_mps2, v.rate_rad_s, 4
    )
    assert len(gx1.encode_reply(qv)) == 31
    assert gx1.encode_reply(CommandAck(Command.TARE, 1)) == hx("0F 00 01 00 10")


@st.composite
def streamed_with_polls(draw):
    """A 0x31 stream with polled replies (legacy ones too) between its frames."""
    parser = ReplyParser()
    parser.stream(Command.EULER_ACCEL_RATE)
    data, wanted = b"", []
    for _ in range(draw(st.integers(1, 8))):
        tt = draw(ticks)
        frame = gx1.encode_reply(EulerAccelRate(0.1, draw(angle), 0.0, (0, 0, -9.8), (0, 0, 0), tt))
        data += frame
        wanted.append(gx1.decode_reply(Command.EULER_ACCEL_RATE, frame))
        if draw(st.booleans()):
            command, reply = draw(
                reply_frames(
                    [Command.TEMPERATURE, Command.READ_EEPROM_LEGACY, Command.SERIAL_NUMBER]
                )
            )
            parser.expect(command, address=7 if command == Command.READ_EEPROM_LEGACY else None)
            data += reply
            wanted.append(gx1.decode_reply(command, reply, address=7 if len(reply) == 2 else None))
    return parser, data, wanted


@PROPERTY
@given(streamed_with_polls(), st.lists(st.integers(0, 10_000)))
def test_polled_while_streaming_under_any_chunking(session, cuts):
    parser, data, wanted = session
    # a frame last: a bare legacy word whose first byte looks like 0x31 waits for the next frame
    data += FRAME_31
    wanted.append(gx1.decode_reply(Command.EULER_ACCEL_RATE, FRAME_31))
    assert [r for chunk in chunked(data, cuts) for r in parser.feed(chunk)] == wanted
    assert parser.pending == 0
