"""protocols.epos against outside facts (the worked frames of docs/protocols.md, the EPOS4 CRC
example) and against itself: the host and device state machines wired together in memory."""

from __future__ import annotations

import itertools
from collections.abc import Callable

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocols import epos
from protocols.epos import (
    ACK,
    NAK,
    AbortCode,
    Acknowledged,
    BadResponseCrc,
    Controlword,
    DataType,
    DeviceConnection,
    DeviceStep,
    DriveState,
    FrameRejected,
    FrameTimedOut,
    HostStep,
    HostTransaction,
    MalformedResponse,
    NegativeReadyAck,
    RawRequest,
    RawResponse,
    ReadObject,
    ReadObjectResponse,
    RequestReceived,
    RequestRejected,
    ResponseAborted,
    ResponseDelivered,
    SendNMTService,
    Sniffer,
    StrayAck,
    Timeout,
    UnexpectedByte,
    WriteObject,
    WriteObjectResponse,
)

# --- outside facts: the worked examples, verbatim (words fed incl. header, CRC, wire bytes) --

WORKED_REQUESTS = [
    ("0x1001, 0x2003, 0x0201", 0xA888, "10 01 03 20 01 02 88 A8", ReadObject(0x2003, 0x01, 2)),
    ("0x1001, 0x6041, 0x0000", 0xC39A, "10 01 41 60 00 00 9A C3", ReadObject(0x6041, 0, 0)),
    ("0x1001, 0x606C, 0x0000", 0x070D, "10 01 6C 60 00 00 0D 07", ReadObject(0x606C, 0, 0)),
    ("0x1001, 0x606C, 0x0100", 0x343C, "10 01 6C 60 00 01 3C 34", ReadObject(0x606C, 0, 1)),
    (
        "0x1103, 0x6040, 0x0000, 0x0006, 0x0000",
        0x3463,
        "11 03 40 60 00 00 06 00 00 00 63 34",
        epos.CONTROLWORD.write(Controlword.SHUTDOWN, 0),
    ),
    (
        "0x1103, 0x6040, 0, 0x000F, 0",
        0xAAF2,
        "11 03 40 60 00 00 0F 00 00 00 F2 AA",
        epos.CONTROLWORD.write(Controlword.ENABLE_OPERATION, 0),
    ),
    (
        "0x1103, 0x6040, 0, 0x0080, 0",
        0xBD99,
        "11 03 40 60 00 00 80 00 00 00 99 BD",
        epos.CONTROLWORD.write(Controlword.FAULT_RESET, 0),
    ),
    (
        "0x1103, 0x6060, 0, 0x00FD, 0",
        0x4936,
        "11 03 60 60 00 00 FD 00 00 00 36 49",
        epos.MODES_OF_OPERATION.write(epos.OperationMode.CURRENT, 0),
    ),
    (
        "0x1103, 0x2030, 0, 0x01F4, 0",
        0xBD54,
        "11 03 30 20 00 00 F4 01 00 00 54 BD",
        epos.CURRENT_SETTING.write(500, 0),
    ),
    (  # a client that sign-extends; our own encoder zero-fills like maxon's library
        "0x1103, 0x2030, 0, 0xFE0C, 0xFFFF",
        0xA10B,
        "11 03 30 20 00 00 0C FE FF FF 0B A1",
        WriteObject(0x2030, 0, 0, bytes.fromhex("0CFEFFFF")),
    ),
    ("0x0E01, 0x0000, 0x0001", 0x3AD3, "0E 01 00 00 01 00 D3 3A", SendNMTService(0, 1)),
]

# (words, CRC, wire bytes, the request it answers, the decoded response)
WORKED_RESPONSES = [
    (
        "0x0003, 0, 0, 0x0437, 0",
        0xA780,
        "00 03 00 00 00 00 37 04 00 00 80 A7",
        ReadObject(0x606C, 0, 0),
        ReadObjectResponse(0, bytes.fromhex("37040000")),
    ),
    (
        "0x0003, 0, 0, 0xFB2E, 0xFFFF",
        0x2CDE,
        "00 03 00 00 00 00 2E FB FF FF DE 2C",
        ReadObject(0x606C, 0, 0),
        ReadObjectResponse(0, bytes.fromhex("2EFBFFFF")),
    ),
    (
        "0x0001, 0, 0",
        0xAA51,
        "00 01 00 00 00 00 51 AA",
        WriteObject(0x6040, 0, 0, bytes(4)),
        WriteObjectResponse(0),
    ),
    (
        "0x0003, 0x0000, 0x0602, 0, 0",
        0xE426,
        "00 03 00 00 02 06 00 00 00 00 26 E4",
        ReadObject(0x1234, 0, 0),
        ReadObjectResponse(AbortCode.OBJECT_DOES_NOT_EXIST),
    ),
]

# EPOS4 Communication Guide example: the same CalcFieldCRC, words incl. the trailing zero
EPOS4_CRC_VECTORS = [([0x0260, 0xB001, 0x0030, 0], 0x622E), ([0x0400, 0, 0, 0x9001, 0, 0], 0x5C9A)]


def _words(text: str) -> list[int]:
    return [int(w, 16) for w in text.split(", ")]


@pytest.mark.parametrize(("words", "crc", "wire", "message"), WORKED_REQUESTS)
def test_worked_request_frames(words, crc, wire, message):
    raw = bytes.fromhex(wire)
    assert message.encode() == raw
    frame = epos.parse_frame(raw)
    assert frame is not None and frame.crc_ok and frame.crc == crc
    assert epos.decode_request(frame) == message
    assert epos.frame_words(frame.opcode, frame.data) == _words(words)
    assert epos.calc_field_crc([*_words(words), 0]) == crc
    assert epos.frame_crc(frame.opcode, frame.data) == crc
    assert epos.crc_residue(raw) == 0


@pytest.mark.parametrize(("words", "crc", "wire", "asked", "response"), WORKED_RESPONSES)
def test_worked_response_frames(words, crc, wire, asked, response):
    raw = bytes.fromhex(wire)
    assert response.encode() == raw
    frame = epos.parse_frame(raw)
    assert frame is not None and frame.crc_ok and frame.crc == crc
    assert asked.decode_response(frame) == response
    assert epos.frame_words(frame.opcode, frame.data) == _words(words)
    assert epos.calc_field_crc([*_words(words), 0]) == crc
    assert epos.crc_residue(raw) == 0


def test_worked_values_decode():
    assert WORKED_RESPONSES[0][4].value(DataType.INTEGER32) == 0x437
    assert WORKED_RESPONSES[1][4].value(DataType.INTEGER32) == -1234
    # -500 to 0x2030 (INTEGER16): sign-extended and zero-filled both mean -500 to the device
    sign_extended = WORKED_REQUESTS[9][3]
    assert DataType.INTEGER16.decode_written(sign_extended.data) == -500
    zero_filled = epos.CURRENT_SETTING.write(-500, 0)
    assert zero_filled.data == bytes.fromhex("0CFE0000")
    assert DataType.INTEGER16.decode_written(zero_filled.data) == -500


@pytest.mark.parametrize(("words", "crc"), EPOS4_CRC_VECTORS)
def test_epos4_crc_vectors(words, crc):
    assert epos.calc_field_crc(words) == crc


# --- CRC properties ---------------------------------------------------------------------------

opcodes = st.integers(0, 255)
frame_data = st.integers(1, 256).flatmap(lambda n: st.binary(min_size=2 * n, max_size=2 * n))


@given(opcodes, frame_data)
def test_fast_crc_equals_calc_field_crc(opcode, data):
    reference = epos.calc_field_crc([*epos.frame_words(opcode, data), 0])
    assert epos.frame_crc(opcode, data) == reference
    assert epos.crc_residue(epos.encode_frame(opcode, data)) == 0


@given(opcodes, frame_data, st.data())
def test_any_single_bit_error_is_detected(opcode, data, draw):
    raw = bytearray(epos.encode_frame(opcode, data))
    position = draw.draw(st.integers(2, len(raw) - 1))  # after the length byte
    raw[position] ^= 1 << draw.draw(st.integers(0, 7))
    frame = epos.parse_frame(raw)
    assert frame is not None and not frame.crc_ok


def test_encode_frame_refuses_odd_or_empty_data():
    for data in (b"", b"\x01", bytes(514)):
        with pytest.raises(ValueError):
            epos.encode_frame(0x10, data)


# --- round trips ----------------------------------------------------------------------------

u8, u16 = st.integers(0, 0xFF), st.integers(0, 0xFFFF)
raw_opcodes = st.integers(0, 255).filter(lambda o: o not in (0x10, 0x11, 0x0E, ACK, NAK))
requests = st.one_of(
    st.builds(ReadObject, u16, u8, u8),
    st.builds(WriteObject, u16, u8, u8, st.binary(min_size=4, max_size=4)),
    st.builds(SendNMTService, u16, u16),
    st.builds(RawRequest, raw_opcodes, frame_data.filter(lambda d: len(d) <= 64)),
)
entries = st.sampled_from(list(epos.OBJECTS.values()))


@given(requests)
def test_request_round_trip(request):
    frame = epos.parse_frame(request.encode())
    assert frame is not None and frame.crc_ok
    assert epos.decode_request(frame) == request


@given(entries, u8, st.data())
def test_object_values_round_trip(entry, node_id, data):
    value = data.draw(st.integers(entry.dtype.min, entry.dtype.max))
    frame = epos.parse_frame(entry.write(value, node_id).encode())
    request = epos.decode_request(frame)
    assert isinstance(request, WriteObject)
    assert (request.index, request.subindex, request.node_id) == (
        entry.index,
        entry.subindex,
        node_id,
    )
    assert entry.dtype.decode_written(request.data) == value
    read = entry.read(node_id)
    assert epos.decode_request(epos.parse_frame(read.encode())) == read
    response = ReadObjectResponse(0, entry.dtype.encode(value))
    decoded = read.decode_response(epos.parse_frame(response.encode()))
    assert decoded == response and entry.decode(decoded.data) == value


@given(st.sampled_from([t for t in DataType if t.signed]), st.data())
def test_sign_extended_short_values_are_accepted(dtype, data):
    value = data.draw(st.integers(dtype.min, -1))
    sign_extended = value.to_bytes(4, "little", signed=True)
    assert dtype.decode_written(sign_extended) == value
    assert dtype.decode_written(dtype.encode(value)) == value


def test_values_that_do_not_fit_are_refused():
    assert DataType.INTEGER16.decode_written(bytes.fromhex("34120100")) is None
    assert DataType.INTEGER16.decode_written(bytes.fromhex("3412FFFF")) is None  # not negative
    assert DataType.UNSIGNED8.decode_written(bytes.fromhex("FF00FF00")) is None
    assert DataType.INTEGER32.decode_written(bytes.fromhex("3412")) is None  # too short
    assert DataType.UNSIGNED16.decode_written(bytes.fromhex("3412")) == 0x1234
    with pytest.raises(ValueError):
        DataType.INTEGER16.encode(40000)


def test_write_object_with_one_data_word_decodes():
    raw = epos.encode_frame(0x11, bytes.fromhex("3020 0000 0CFE"))
    request = epos.decode_request(epos.parse_frame(raw))
    assert request == WriteObject(0x2030, 0, 0, bytes.fromhex("0CFE"))
    assert DataType.INTEGER16.decode_written(request.data) == -500


@given(st.binary(max_size=600))
def test_parse_and_decode_never_raise(raw):
    frame = epos.parse_frame(raw)
    if frame is not None:
        epos.decode_request(frame)
        for request in (ReadObject(0, 0, 0), WriteObject(0, 0, 0, bytes(4)), RawRequest(1, b"")):
            request.decode_response(frame)


# --- prebuilt frames: the encoder's bytes, built once -------------------------------------------


def test_write_frame_gives_the_worked_setpoint_frame():
    setpoint = epos.WriteFrame(epos.CURRENT_SETTING, 0)
    assert setpoint.with_value(500) == bytes.fromhex("11 03 30 20 00 00 F4 01 00 00 54 BD")
    negative = setpoint.with_value(-500)  # zero-filled, its CRC by the bit-serial routine
    crc = epos.calc_field_crc([0x1103, 0x2030, 0x0000, 0xFE0C, 0x0000, 0])
    assert negative == bytes.fromhex("11 03 30 20 00 00 0C FE 00 00") + crc.to_bytes(2, "little")
    assert setpoint.template == epos.CURRENT_SETTING.write(0, 0)


@given(entries, u8, st.data())
def test_write_frame_is_the_encoders_frame(entry, node_id, data):
    value = data.draw(st.integers(entry.dtype.min, entry.dtype.max))
    frame = epos.WriteFrame(entry, node_id)
    assert frame.with_value(value) == entry.write(value, node_id).encode()
    assert frame.with_value(entry.dtype.max) == entry.write(entry.dtype.max, node_id).encode()


@given(entries, st.integers(-(2**40), 2**40))
def test_write_frame_refuses_what_the_encoder_refuses(entry, value):
    frame = epos.WriteFrame(entry, 1)
    try:
        expected = entry.write(value, 1).encode()
    except epos.EposError:
        with pytest.raises(epos.EposError, match="does not fit"):
            frame.with_value(value)
    else:
        assert frame.with_value(value) == expected


# --- host and device wired together in memory -----------------------------------------------

Transform = Callable[[bytes], bytes]


def answer(request):
    """A tiny application: reads return 0x12345678, writes succeed, unknown commands fail."""
    if isinstance(request, ReadObject):
        return ReadObjectResponse(0, (0x12345678).to_bytes(4, "little"))
    if isinstance(request, WriteObject):
        return WriteObjectResponse(0)
    return RawResponse(AbortCode.ILLEGAL_COMMAND)


class Wire:
    """Shuttles bytes between a HostTransaction and a DeviceConnection, recording both ways.

    Time stands still while bytes move; when nothing moves it jumps to the host's deadline.
    ``to_device``/``to_host`` tamper with bytes in flight; ``split`` cuts every chunk.
    """

    def __init__(
        self,
        respond=answer,
        *,
        to_device: Transform | None = None,
        to_host: Transform | None = None,
        split: Callable[[bytes], list[bytes]] | None = None,
        device: DeviceConnection | None = None,
    ) -> None:
        self.respond = respond
        self.to_device = to_device or (lambda b: b)
        self.to_host = to_host or (lambda b: b)
        self.split = split or (lambda b: [b] if b else [])
        self.device = device or DeviceConnection()
        self.events: list = []
        self.trace: list[tuple[str, bytes]] = []

    def run(
        self,
        request,
        *,
        timeout_s: float = 0.5,
        t_s: float = 0.0,
        pipelined: bool = False,
        frame: bytes | None = None,
    ) -> HostTransaction:
        host = HostTransaction(request, timeout_s=timeout_s, pipelined=pipelined, frame=frame)
        to_device = host.start(t_s)
        for _ in range(1000):
            device_out = self._device_side(self.to_device(to_device), t_s)
            to_host = self.to_host(device_out)
            if to_host:
                self.trace.append(("rx", to_host))
            to_device = b""
            for piece in self.split(to_host) or [b""]:
                to_device += host.receive_data(piece, t_s)
            if not to_host and not to_device:
                if host.done:
                    return host
                t_s = host.deadline
        raise AssertionError("the transaction never ended")

    def _device_side(self, data: bytes, t_s: float) -> bytes:
        if data:
            self.trace.append(("tx", data))
        out = b""
        for piece in self.split(data) or [b""]:
            out += self.device.receive_data(piece, t_s)
            for event in self.device.events():
                self.events.append(event)
                if isinstance(event, RequestReceived) and event.request.expects_response:
                    response = self.respond(event.request)
                    if response is not None:
                        out += self.device.send(response, t_s)
        return out


def corrupt_byte(position: int) -> Transform:
    """Flip one bit of the byte at ``position`` of the stream (counted across chunks)."""
    seen = 0

    def transform(data: bytes) -> bytes:
        nonlocal seen
        out = bytearray(data)
        if seen <= position < seen + len(data):
            out[position - seen] ^= 0x01
        seen += len(data)
        return bytes(out)

    return transform


def test_read_object_succeeds():
    wire = Wire()
    host = wire.run(epos.VELOCITY_ACTUAL.read(1))
    assert host.outcome == ReadObjectResponse(0, bytes.fromhex("78563412"))
    assert host.outcome.value(DataType.INTEGER32) == 0x12345678
    assert [e for e in wire.events if not isinstance(e, RequestReceived)] == [
        ResponseDelivered(True)
    ]
    assert wire.device.step is DeviceStep.IDLE
    # the exact byte sequence of the handshake
    request = epos.VELOCITY_ACTUAL.read(1).encode()
    response = ReadObjectResponse(0, bytes.fromhex("78563412")).encode()
    assert wire.trace == [
        ("tx", request[:1]),
        ("rx", b"O"),
        ("tx", request[1:]),
        ("rx", b"O" + response[:1]),
        ("tx", b"O"),
        ("rx", response[1:]),
        ("tx", b"O"),
    ]


def test_pipelined_host_sends_the_request_and_its_ack_at_once():
    wire = Wire()
    host = wire.run(epos.VELOCITY_ACTUAL.read(1), pipelined=True)
    assert host.outcome == ReadObjectResponse(0, bytes.fromhex("78563412"))
    request = epos.VELOCITY_ACTUAL.read(1).encode()
    response = ReadObjectResponse(0, bytes.fromhex("78563412")).encode()
    # the whole request and the response-opcode ack in one write, as [ML-GR] does; the
    # device's acks and response in one go; then the host's end-ack: two turnarounds
    assert wire.trace == [("tx", request + b"O"), ("rx", b"OO" + response), ("tx", b"O")]
    assert wire.events[-1] == ResponseDelivered(True)
    assert wire.device.step is DeviceStep.IDLE


def test_pipelined_host_sees_a_rejected_frame():
    wire = Wire(to_device=corrupt_byte(5))
    host = wire.run(ReadObject(0x6041, 0, 0), pipelined=True)
    assert host.outcome == FrameRejected()
    assert wire.device.step is DeviceStep.IDLE  # the early 'O' was dropped as a stray ack


def test_write_object_succeeds():
    host = Wire().run(epos.CURRENT_SETTING.write(-300, 2))
    assert host.outcome == WriteObjectResponse(0)


@pytest.mark.parametrize("pipelined", [False, True])
def test_a_prebuilt_frame_is_sent_as_the_request_it_equals(pipelined):
    setpoint = epos.WriteFrame(epos.CURRENT_SETTING, 2)
    built, prebuilt = Wire(), Wire()
    by_request = built.run(epos.CURRENT_SETTING.write(-300, 2), pipelined=pipelined)
    by_frame = prebuilt.run(setpoint.template, pipelined=pipelined, frame=setpoint.with_value(-300))
    assert by_frame.outcome == by_request.outcome == WriteObjectResponse(0)
    assert prebuilt.trace == built.trace
    assert RequestReceived(epos.CURRENT_SETTING.write(-300, 2)) in prebuilt.events


def test_abort_code_is_a_response_not_a_failure():
    wire = Wire(respond=lambda r: ReadObjectResponse(AbortCode.OBJECT_DOES_NOT_EXIST))
    outcome = wire.run(ReadObject(0x1234, 0, 0)).outcome
    assert isinstance(outcome, ReadObjectResponse) and not outcome.ok
    assert (
        epos.abort_message(outcome.error_code) == "object does not exist in the object dictionary"
    )


def test_nmt_ends_after_the_end_ack():
    wire = Wire()
    host = wire.run(SendNMTService(0, epos.NmtCommand.START_REMOTE_NODE))
    assert host.outcome == Acknowledged(True)
    assert wire.events == [RequestReceived(SendNMTService(0, 1))]
    assert [d for d, _ in wire.trace] == ["tx", "rx", "tx", "rx"]


def test_negative_ready_ack():
    wire = Wire(to_host=lambda b: b"F" if b == b"O" else b)
    assert wire.run(ReadObject(0x6041, 0, 0)).outcome == NegativeReadyAck()


def test_rejected_frame_gets_no_response():
    wire = Wire(to_device=corrupt_byte(5))  # a data byte of the request
    host = wire.run(ReadObject(0x6041, 0, 0))
    assert host.outcome == FrameRejected()
    assert [type(e) for e in wire.events] == [RequestRejected]
    assert wire.trace[-1] == ("rx", b"F")  # 'F' and nothing after it
    assert wire.device.step is DeviceStep.IDLE


def test_bad_request_crc_byte_is_rejected():
    wire = Wire(to_device=corrupt_byte(7))  # the CRC's high byte
    assert wire.run(ReadObject(0x6041, 0, 0)).outcome == FrameRejected()


def test_bad_response_crc():
    wire = Wire(to_host=corrupt_byte(5))  # ready-ack, end-ack, 0x00, Len-1, then data
    host = wire.run(ReadObject(0x6041, 0, 0))
    assert isinstance(host.outcome, BadResponseCrc) and not host.outcome.frame.crc_ok
    assert wire.trace[-1] == ("tx", b"F")
    assert wire.events[-1] == ResponseDelivered(False)
    assert wire.device.step is DeviceStep.IDLE


def test_stalled_device_times_out_waiting_for_the_ready_ack():
    wire = Wire(to_host=lambda b: b"")
    host = wire.run(ReadObject(0x6041, 0, 0), t_s=10.0, timeout_s=0.2)
    assert host.outcome == Timeout(HostStep.READY_ACK)
    assert "ready-ack" in str(host.outcome)


@pytest.mark.parametrize(
    ("keep", "step"),
    [(1, HostStep.END_ACK), (2, HostStep.RESPONSE_OPCODE), (5, HostStep.RESPONSE_FRAME)],
)
def test_device_stalling_mid_transaction_times_out_at_that_step(keep, step):
    sent = 0

    def cut(data: bytes) -> bytes:
        nonlocal sent
        data = data[: max(0, keep - sent)]
        sent += len(data)
        return data

    host = Wire(to_host=cut).run(ReadObject(0x6041, 0, 0))
    assert host.outcome == Timeout(step)


def test_application_never_answering_times_out_at_the_response_opcode():
    host = Wire(respond=lambda r: None).run(ReadObject(0x6041, 0, 0), timeout_s=0.05)
    assert host.outcome == Timeout(HostStep.RESPONSE_OPCODE)


def test_timeout_is_per_step_and_configurable():
    host = HostTransaction(ReadObject(0x6041, 0, 0), timeout_s=0.25)
    assert host.start(1.0) == b"\x10"
    assert host.deadline == 1.25
    assert host.receive_data(b"", 1.2499) == b"" and not host.done
    host.receive_data(b"O", 1.2)
    assert host.deadline == pytest.approx(1.45)
    host.receive_data(b"", 1.45)
    assert host.outcome == Timeout(HostStep.END_ACK)
    assert HostTransaction(ReadObject(0, 0, 0)).timeout_s == 0.5


def test_unexpected_bytes():
    outcome = Wire(to_host=lambda b: b"X" if b == b"O" else b).run(ReadObject(0, 0, 0)).outcome
    assert outcome == UnexpectedByte(HostStep.READY_ACK, ord("X"))
    host = HostTransaction(ReadObject(0, 0, 0))
    host.start(0.0)
    host.receive_data(b"OO\x07", 0.0)
    assert host.outcome == UnexpectedByte(HostStep.RESPONSE_OPCODE, 0x07)


def test_malformed_response_is_acked_but_fails():
    wire = Wire(respond=lambda r: WriteObjectResponse(0))
    host = wire.run(ReadObject(0x6041, 0, 0))
    assert isinstance(host.outcome, MalformedResponse)
    assert wire.trace[-1] == ("tx", b"O")


def only_ready_ack() -> Transform:
    """Pass the device's first byte (the ready-ack) and nothing after it."""
    sent = 0

    def transform(data: bytes) -> bytes:
        nonlocal sent
        data = data[: max(0, 1 - sent)]
        sent += len(data)
        return data

    return transform


def test_nmt_reset_may_lack_its_end_ack():
    reset = SendNMTService(0, epos.NmtCommand.RESET_NODE)
    assert Wire(to_host=only_ready_ack()).run(reset).outcome == Acknowledged(False)
    start = SendNMTService(0, epos.NmtCommand.START_REMOTE_NODE)
    assert Wire(to_host=only_ready_ack()).run(start).outcome == Timeout(HostStep.END_ACK)


def test_bytes_after_the_end_are_kept():
    host = HostTransaction(SendNMTService(0, 1))
    host.start(0.0)
    host.receive_data(b"O", 0.0)
    host.receive_data(b"OXY", 0.0)
    assert host.outcome == Acknowledged(True) and host.unused == b"XY"
    with pytest.raises(RuntimeError):
        HostTransaction(SendNMTService(0, 1)).receive_data(b"O", 0.0)


@given(requests, st.data())
@settings(max_examples=150)
def test_any_chunking_gives_the_same_transaction(request, data):
    whole = Wire()
    whole_host = whole.run(request)

    def split(chunk: bytes) -> list[bytes]:
        cuts = sorted(data.draw(st.sets(st.integers(1, max(1, len(chunk) - 1)), max_size=4)))
        return [chunk[a:b] for a, b in zip([0, *cuts], [*cuts, len(chunk)], strict=True) if a < b]

    pieces = Wire(split=split)
    assert pieces.run(request).outcome == whole_host.outcome
    assert pieces.events == whole.events


def test_unknown_opcode_gets_illegal_command():
    wire = Wire()
    outcome = wire.run(RawRequest(0x55, bytes.fromhex("0102"))).outcome
    assert outcome == RawResponse(AbortCode.ILLEGAL_COMMAND)
    assert wire.events[0] == RequestReceived(RawRequest(0x55, bytes.fromhex("0102")))


# --- device side on its own -----------------------------------------------------------------


def test_device_pipelined_request():
    device = DeviceConnection()
    request = ReadObject(0x6041, 0, 0).encode()
    assert device.receive_data(request + b"O", 0.0) == b"OO"
    [event] = device.events()
    assert event == RequestReceived(ReadObject(0x6041, 0, 0))
    response = ReadObjectResponse(0, bytes.fromhex("37010000")).encode()
    assert device.send(ReadObjectResponse(0, bytes.fromhex("37010000")), 0.0) == response
    assert device.step is DeviceStep.RESPONSE_END_ACK
    assert device.receive_data(b"O", 0.0) == b""
    assert device.events() == [ResponseDelivered(True)]


def test_device_pipelined_back_to_back_with_end_ack():
    device = DeviceConnection()
    first, second = ReadObject(0x6041, 0, 0), ReadObject(0x606C, 0, 0)
    assert device.receive_data(first.encode() + b"OO" + second.encode() + b"O", 0.0) == b"OO"
    assert device.events() == [RequestReceived(first)]
    out = device.send(ReadObjectResponse(0), 0.0)
    assert out == ReadObjectResponse(0).encode() + b"OO"  # then the second's acks
    assert device.events() == [ResponseDelivered(True), RequestReceived(second)]


def test_device_frame_timeout_drops_a_partial_frame():
    device = DeviceConnection()
    request = ReadObject(0x6041, 0, 0).encode()
    assert device.receive_data(request[:4], 0.0) == b"O"
    assert device.receive_data(b"", 0.4999) == b""
    # the rest comes too late: the partial frame is gone, its bytes start a new frame
    assert device.receive_data(request[4:5], 0.5) == b"O"
    events = device.events()
    assert events == [FrameTimedOut(request[:4])]
    assert device.step is DeviceStep.FRAME
    assert device.receive_data(b"", 1.0) == b""
    assert isinstance(device.events()[0], FrameTimedOut)
    # after that, a whole request is served
    assert device.receive_data(request, 2.0) == b"OO"
    assert device.events() == [RequestReceived(ReadObject(0x6041, 0, 0))]


def test_device_frame_timeout_follows_0x2005():
    device = DeviceConnection(frame_timeout_s=0.05)
    device.receive_data(b"\x10", 0.0)
    device.receive_data(b"", 0.05)
    assert device.events() == [FrameTimedOut(b"\x10")]


def test_device_rejects_a_bad_crc_with_f_and_nothing_after():
    device = DeviceConnection()
    raw = bytearray(ReadObject(0x6041, 0, 0).encode())
    raw[-1] ^= 0xFF
    assert device.receive_data(bytes(raw), 0.0) == b"OF"
    [event] = device.events()
    assert isinstance(event, RequestRejected) and not event.frame.crc_ok
    assert device.step is DeviceStep.IDLE
    assert device.receive_data(b"O", 0.0) == b""  # a host's 'O' now is ignored
    assert device.events() == [StrayAck(ACK)]
    with pytest.raises(RuntimeError):
        device.send(ReadObjectResponse(0), 0.0)


def test_device_response_waits_time_out():
    device = DeviceConnection()
    device.receive_data(ReadObject(0x6041, 0, 0).encode(), 0.0)
    device.events()
    assert device.send(ReadObjectResponse(0), 1.0) == b"\x00"
    device.receive_data(b"", 1.5)
    assert device.events() == [ResponseAborted(DeviceStep.RESPONSE_READY_ACK, None)]
    assert device.step is DeviceStep.IDLE


def test_device_host_starting_over_instead_of_acking():
    device = DeviceConnection()
    device.receive_data(ReadObject(0x6041, 0, 0).encode(), 0.0)
    device.events()
    device.send(ReadObjectResponse(0), 0.0)
    assert device.receive_data(b"\x10", 0.0) == b"O"  # a new opcode: the response is dropped
    assert device.events() == [ResponseAborted(DeviceStep.RESPONSE_READY_ACK, 0x10)]
    assert device.step is DeviceStep.FRAME


@given(st.lists(st.tuples(st.binary(max_size=40), st.floats(0, 0.3)), max_size=30))
@settings(max_examples=200)
def test_device_never_raises_on_garbage_and_recovers(chunks):
    device = DeviceConnection()
    t_s = 0.0
    for chunk, dt in chunks:
        t_s += dt
        device.receive_data(chunk, t_s)
        for event in device.events():
            if isinstance(event, RequestReceived) and event.request.expects_response:
                device.send(answer(event.request), t_s)
    # silence longer than the frame timeout, then a valid transaction works
    wire = Wire(device=device)
    host = wire.run(ReadObject(0x6041, 0, 0), t_s=t_s + 1.0)
    assert host.outcome == answer(ReadObject(0x6041, 0, 0))


@given(st.lists(st.binary(max_size=20), max_size=20))
def test_host_never_raises_on_garbage(chunks):
    host = HostTransaction(ReadObject(0x6041, 0, 0))
    host.start(0.0)
    for i, chunk in enumerate(chunks):
        host.receive_data(chunk, i * 0.1)
    host.receive_data(b"", 100.0)
    assert host.done


# --- sniffer --------------------------------------------------------------------------------


def sniff(trace: list[tuple[str, bytes]], sniffer: Sniffer | None = None) -> list:
    sniffer = sniffer or Sniffer()
    frames = []
    for direction, data in trace:
        feed = sniffer.feed_tx if direction == "tx" else sniffer.feed_rx
        frames.extend(feed(data))
    return frames


def test_sniffer_decodes_a_session():
    wire = Wire()
    wire.run(epos.CURRENT_SETTING.write(300, 1))
    wire.run(epos.VELOCITY_ACTUAL.read(1))
    wire.run(SendNMTService(0, 1))
    wire.run(RawRequest(0x55, b"\x00\x00"))
    frames = sniff(wire.trace)
    assert [(f.direction, f.message) for f in frames] == [
        ("tx", epos.CURRENT_SETTING.write(300, 1)),
        ("rx", WriteObjectResponse(0)),
        ("tx", epos.VELOCITY_ACTUAL.read(1)),
        ("rx", answer(ReadObject(0, 0, 0))),
        ("tx", SendNMTService(0, 1)),
        ("tx", RawRequest(0x55, b"\x00\x00")),
        ("rx", RawResponse(AbortCode.ILLEGAL_COMMAND)),
    ]
    assert all(f.crc_ok for f in frames)


def test_sniffer_reports_bad_crcs_both_ways():
    wire = Wire(to_device=corrupt_byte(5))
    wire.run(ReadObject(0x6041, 0, 0))
    wire.to_device, wire.to_host = (lambda b: b), corrupt_byte(5)
    wire.run(ReadObject(0x6041, 0, 0))
    wire.to_host = lambda b: b
    wire.run(ReadObject(0x6064, 0, 0))
    frames = sniff(wire.trace)
    assert [(f.direction, f.crc_ok) for f in frames] == [
        ("tx", False),
        ("tx", True),
        ("rx", False),
        ("tx", True),
        ("rx", True),
    ]
    assert frames[2].message is None
    assert frames[-1].message == answer(ReadObject(0, 0, 0))


def test_sniffer_follows_a_pipelining_host():
    device = DeviceConnection()
    trace = []
    for request in (ReadObject(0x6041, 0, 0), ReadObject(0x6064, 0, 0)):
        tx = request.encode() + b"O"
        trace.append(("tx", tx))
        rx = device.receive_data(tx, 0.0)
        device.events()
        rx += device.send(answer(request), 0.0)
        trace += [("rx", rx), ("tx", b"O")]
        device.receive_data(b"O", 0.0)
    frames = sniff(trace)
    assert [f.message for f in frames] == [
        ReadObject(0x6041, 0, 0),
        answer(ReadObject(0, 0, 0)),
        ReadObject(0x6064, 0, 0),
        answer(ReadObject(0, 0, 0)),
    ]


@given(st.data())
@settings(max_examples=100)
def test_sniffer_any_chunking_decodes_the_same(data):
    wire = Wire()
    for request in data.draw(st.lists(requests, min_size=1, max_size=4)):
        wire.run(request)
    whole = [(f.direction, f.frame, f.message) for f in sniff(wire.trace)]
    rechunked = []
    for direction, chunk in wire.trace:
        cut = data.draw(st.integers(0, len(chunk)))
        rechunked += [(direction, chunk[:cut]), (direction, chunk[cut:])]
    assert [(f.direction, f.frame, f.message) for f in sniff(rechunked)] == whole


def test_sniffer_drops_stale_partial_frames():
    sniffer = Sniffer()
    assert sniffer.feed_tx(b"\x10\x01\x41", t_s=0.0) == []
    frames = sniffer.feed_tx(ReadObject(0x6041, 0, 0).encode(), t_s=1.0)
    assert [f.message for f in frames] == [ReadObject(0x6041, 0, 0)]
    assert sniffer.stale_drops == 1


def handshake(request: bytes, response: bytes | None) -> list[tuple[str, bytes]]:
    """One transaction as a host's reads and writes chunk it: opcode, ready-ack, the rest,
    end-ack (and the response opcode), then the response and the host's two acks."""
    chunks = [("tx", request[:1]), ("rx", b"O"), ("tx", request[1:])]
    if response is None:
        return [*chunks, ("rx", b"O")]
    return [*chunks, ("rx", b"O" + response[:1]), ("tx", b"O"), ("rx", response[1:]), ("tx", b"O")]


def end_acks_with_opcodes(chunks: list[tuple[str, bytes]]) -> list[tuple[str, bytes]]:
    """The chunks as a host writes them that sends a response's end-ack with its next
    request's opcode (the drivers do)."""
    merged: list[tuple[str, bytes]] = []
    for direction, data in chunks:
        if merged and merged[-1] == ("tx", b"O") and direction == "tx" and len(data) == 1:
            merged[-1] = ("tx", b"O" + data)
        else:
            merged.append((direction, data))
    return merged


WORKED_RESPONSE_LINE = [
    c
    for _, _, wire, asked, _ in WORKED_RESPONSES
    for c in handshake(asked.encode(), bytes.fromhex(wire))
]

# Every worked example as a recorded line would hold it, the same frames again (a control loop
# repeats them), again with each end-ack written with the next opcode, and a pipelining host's
# whole frames in one chunk.
SPEC_LINE = (
    [
        c
        for _, _, wire, request in WORKED_REQUESTS
        for c in handshake(
            bytes.fromhex(wire),
            None if not request.expects_response else answer(request).encode(),
        )
    ]
    + WORKED_RESPONSE_LINE * 2
    + end_acks_with_opcodes(WORKED_RESPONSE_LINE)
    + [
        ("tx", ReadObject(0x6041, 0, 0).encode() + b"O"),
        ("rx", b"OO" + answer(ReadObject(0, 0, 0)).encode()),
        ("tx", b"O"),
        ("tx", epos.CURRENT_SETTING.write(-500, 1).encode()),
        ("rx", b"OO"),
        ("rx", WriteObjectResponse(0).encode()),
        ("tx", b"OO"),
        ("tx", SendNMTService(0, 1).encode()),
        ("rx", b"O"),
        ("rx", b"O"),
    ]
)


def sniffed_per_byte(chunks: list[tuple[str, float, bytes]]) -> tuple[list, tuple]:
    """The per-byte path: every byte fed alone, at its chunk's time; frames tagged with the
    chunk whose byte completed them."""
    sniffer = Sniffer()
    frames = []
    for tag, (direction, t_s, data) in enumerate(chunks):
        feed = sniffer.feed_tx if direction == "tx" else sniffer.feed_rx
        for i in range(len(data)):
            frames += [(tag, f) for f in feed(data[i : i + 1], t_s)]
        if not data:
            frames += [(tag, f) for f in feed(data, t_s)]
    return frames, (sniffer.skipped_tx, sniffer.skipped_rx, sniffer.stale_drops)


def sniffed_whole(chunks: list[tuple[str, float, bytes]]) -> tuple[list, tuple]:
    """The line at once through ``feed``, whole-frame chunks on its fast path."""
    sniffer = Sniffer()
    frames = sniffer.feed((tag, d, t, data) for tag, (d, t, data) in enumerate(chunks))
    return frames, (sniffer.skipped_tx, sniffer.skipped_rx, sniffer.stale_drops)


def test_sniffer_decodes_the_spec_frames_on_a_line():
    chunks = [(d, 0.0, data) for d, data in SPEC_LINE]
    frames, counts = sniffed_whole(chunks)
    requests = [f.message for _, f in frames if f.direction == "tx"]
    responses = [f.message for _, f in frames if f.direction == "rx"]
    assert requests[: len(WORKED_REQUESTS)] == [r[3] for r in WORKED_REQUESTS]
    first = sum(r[3].expects_response for r in WORKED_REQUESTS)
    worked = [r[4] for r in WORKED_RESPONSES] * 3
    assert responses[first : first + len(worked)] == worked
    assert responses[-2:] == [answer(ReadObject(0, 0, 0)), WriteObjectResponse(0)]
    assert requests[-3:] == [
        ReadObject(0x6041, 0, 0),
        epos.CURRENT_SETTING.write(-500, 1),
        SendNMTService(0, 1),
    ]
    assert all(f.crc_ok for _, f in frames) and counts == (0, 0, 0)
    assert (frames, counts) == sniffed_per_byte(chunks)


def test_sniffer_decodes_a_response_by_the_request_it_answers():
    """The same response bytes after a read and after an unknown command: a seen frame is
    not decoded as what it meant last time."""
    response = answer(ReadObject(0, 0, 0)).encode()
    line = handshake(ReadObject(0x6041, 0, 0).encode(), response)
    line += handshake(RawRequest(0x55, b"\x00\x00").encode(), response)
    frames, _ = sniffed_whole([(d, 0.0, data) for d, data in line])
    assert [f.message for _, f in frames if f.direction == "rx"] == [
        answer(ReadObject(0, 0, 0)),
        RawResponse(0, (0x12345678).to_bytes(4, "little")),
    ]


def test_sniffer_follows_the_drive_frame_timeout_the_host_writes():
    line = handshake(
        epos.RS232_FRAME_TIMEOUT.write(50, 0).encode(), WriteObjectResponse(0).encode()
    )
    request = ReadObject(0x6041, 0, 0).encode()
    chunks = [(d, 0.0, data) for d, data in line]
    chunks += [("tx", 1.0, request[:3]), ("tx", 1.1, request[3:])]  # 100 ms apart
    sniffer = Sniffer()
    frames = sniffer.feed((None, d, t, data) for d, t, data in chunks)
    assert sniffer.frame_timeout_s == 0.05 and sniffer.stale_drops == 1
    assert len(frames) == 2  # the write and its response; the read's start was dropped


def test_sniffer_feed_declines_a_transaction_it_cannot_take_whole():
    """Each way a recorded transaction can fall off the usual shape: a chunk in the other
    direction, a NAK for any chunk, a pause that makes a partial frame too old, a stray ack
    after it, a command that has no response answered anyway."""
    read = handshake(ReadObject(0x6041, 0, 0).encode(), answer(ReadObject(0, 0, 0)).encode())
    nmt = handshake(SendNMTService(0, 1).encode(), WriteObjectResponse(0).encode())
    lines = []
    for k in range(len(read)):
        turned = list(read)
        turned[k] = ("rx" if read[k][0] == "tx" else "tx", read[k][1])
        lines.append([(d, 0.0, data) for d, data in turned + read])
        lines.append([(d, 0.6 * (j >= k), data) for j, (d, data) in enumerate(read + read)])
        refused = list(read)
        refused[k] = (read[k][0], b"F")
        lines.append([(d, 0.0, data) for d, data in refused + read])
    lines.append([(d, 0.0, data) for d, data in [*read, ("tx", b"O"), *read]])
    lines.append([(d, 0.0, data) for d, data in nmt + read])
    for chunks in lines:
        assert sniffed_whole(chunks) == sniffed_per_byte(chunks)


@st.composite
def damaged_lines(draw):
    """SPEC_LINE with bytes flipped, dropped or inserted, cut short, re-split anywhere, and
    times that sometimes leave a partial frame too old."""
    line = [(d, bytearray(data)) for d, data in SPEC_LINE]
    for _ in range(draw(st.integers(0, 4))):
        k = draw(st.integers(0, len(line) - 1))
        data = line[k][1]
        if not data:
            continue
        i = draw(st.integers(0, len(data) - 1))
        match draw(st.sampled_from(["flip", "drop", "garbage", "turn"])):
            case "turn":  # a chunk logged as the other direction's
                line[k] = ("rx" if line[k][0] == "tx" else "tx", data)
            case "flip":
                data[i] ^= 1 << draw(st.integers(0, 7))
            case "drop":
                del data[i]
            case "garbage":
                data[i:i] = draw(st.binary(min_size=1, max_size=6))
    line = line[: draw(st.integers(1, len(line)))]
    chunks, t_s = [], 0.0
    for direction, data in line:
        cuts = sorted(draw(st.lists(st.integers(0, len(data)), max_size=3)))
        for a, b in itertools.pairwise([0, *cuts, len(data)]):
            t_s += draw(st.sampled_from([0.0, 0.001, 0.6]))
            chunks.append((direction, t_s, bytes(data[a:b])))
    return chunks


@given(damaged_lines())
@settings(max_examples=300)
def test_sniffer_feed_equals_the_per_byte_path(chunks):
    assert sniffed_whole(chunks) == sniffed_per_byte(chunks)


@given(st.lists(st.tuples(st.booleans(), st.binary(max_size=30)), max_size=30))
def test_sniffer_never_raises(chunks):
    sniffer = Sniffer()
    for is_tx, chunk in chunks:
        (sniffer.feed_tx if is_tx else sniffer.feed_rx)(chunk)


# --- codes, objects, states -----------------------------------------------------------------

SPEC_ABORT_CODES = """
0x00000000 0x05030000 0x05040000 0x05040001 0x05040002 0x05040003 0x05040004 0x05040005
0x06010000 0x06010001 0x06010002 0x06020000 0x06040041 0x06040042 0x06040043 0x06040047
0x06060000 0x06070010 0x06070012 0x06070013 0x06090011 0x06090030 0x06090031 0x06090032
0x06090036 0x08000000 0x08000020 0x08000021 0x08000022 0x0F00FFC0 0x0F00FFBF 0x0F00FFBE
0x0F00FFBC 0x0F00FFB9
"""


def test_every_abort_code_of_the_spec_has_a_message():
    codes = [int(c, 16) for c in SPEC_ABORT_CODES.split()]
    assert set(codes) == set(epos.ABORT_MESSAGES) == {int(c) for c in AbortCode}
    assert AbortCode.WRONG_NODE_ID.message == "error Node-ID (wrong CAN id)"
    assert epos.abort_message(0x12345678) == "unknown error code 0x12345678"


def test_device_errors():
    assert epos.DEVICE_ERRORS[0x2310].register_bit == 0x02
    assert epos.device_error_message(0x2310) == "over-current"
    assert "unknown" in epos.device_error_message(0xABCD)
    assert len(epos.DEVICE_ERRORS) == 31


@pytest.mark.parametrize(
    ("entry", "index", "subindex", "dtype", "unit", "access"),
    [
        (epos.CURRENT_SETTING, 0x2030, 0, DataType.INTEGER16, "mA", epos.Access.RW),
        (epos.VELOCITY_ACTUAL, 0x606C, 0, DataType.INTEGER32, "rpm", epos.Access.RO),
        (epos.CURRENT_ACTUAL, 0x6078, 0, DataType.INTEGER16, "mA", epos.Access.RO),
        (epos.CURRENT_ACTUAL_AVERAGED, 0x2027, 0, DataType.INTEGER16, "mA", epos.Access.RO),
        (epos.POSITION_ACTUAL, 0x6064, 0, DataType.INTEGER32, "qc", epos.Access.RO),
        (epos.STATUSWORD, 0x6041, 0, DataType.UNSIGNED16, "", epos.Access.RO),
        (epos.CONTROLWORD, 0x6040, 0, DataType.UNSIGNED16, "", epos.Access.RW),
        (epos.MODES_OF_OPERATION, 0x6060, 0, DataType.INTEGER8, "", epos.Access.RW),
        (epos.RS232_FRAME_TIMEOUT, 0x2005, 0, DataType.UNSIGNED16, "ms", epos.Access.RW),
        (epos.OUTPUT_CURRENT_LIMIT, 0x6410, 2, DataType.UNSIGNED16, "mA", epos.Access.RW),
        (epos.CONTINUOUS_CURRENT_LIMIT, 0x6410, 1, DataType.UNSIGNED16, "mA", epos.Access.RW),
        (epos.HARDWARE_VERSION, 0x2003, 2, DataType.UNSIGNED16, "", epos.Access.RO),
        (epos.ERROR_REGISTER, 0x1001, 0, DataType.UNSIGNED8, "", epos.Access.RO),
    ],
)
def test_object_table(entry, index, subindex, dtype, unit, access):
    assert (entry.index, entry.subindex, entry.dtype, entry.unit, entry.access) == (
        index,
        subindex,
        dtype,
        unit,
        access,
    )
    assert epos.OBJECTS[(index, subindex)] is entry


def test_object_table_is_consistent():
    assert all(e.access.readable for e in epos.OBJECTS.values())
    assert (0x1018, 4) in epos.OBJECTS and (0x6410, 0) in epos.OBJECTS
    assert 0x1234 not in epos.OBJECT_INDICES


@pytest.mark.parametrize(
    ("statusword", "state"),
    [
        (0x0000, DriveState.START),
        (0x0100, DriveState.NOT_READY_TO_SWITCH_ON),
        (0x0140, DriveState.SWITCH_ON_DISABLED),
        (0x0121, DriveState.READY_TO_SWITCH_ON),
        (0x0123, DriveState.SWITCHED_ON),
        (0x4123, DriveState.REFRESH),
        (0x4133, DriveState.MEASURE_INIT),
        (0x0137, DriveState.OPERATION_ENABLED),
        (0x0117, DriveState.QUICK_STOP_ACTIVE),
        (0x010F, DriveState.FAULT_REACTION_ACTIVE_DISABLED),
        (0x011F, DriveState.FAULT_REACTION_ACTIVE_ENABLED),
        (0x0108, DriveState.FAULT),
        (0x0337 | 0x8000 | 0x0480, DriveState.OPERATION_ENABLED),  # don't-care bits set
        (0x0101, DriveState.UNKNOWN),
    ],
)
def test_statusword_states(statusword, state):
    assert epos.decode_statusword(statusword) is state


@given(st.integers(-(2**40), 2**40))
def test_statusword_decoding_never_raises(statusword):
    assert isinstance(epos.decode_statusword(statusword), DriveState)


def test_controlword_commands():
    assert [int(c) for c in Controlword] == [0x0000, 0x0002, 0x0006, 0x0007, 0x000F, 0x0080, 0x0102]
