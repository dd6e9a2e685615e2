"""maxon EPOS (first generation) RS-232 protocol, "MaxonSerialV1", as pure code.

Frames are ``OpCode, Len-1, data words (low byte first), CRC (low byte first)``; the CRC is the
Communication Guide's ``CalcFieldCRC`` over the header word ``(OpCode << 8) | (Len-1)``, the data
words and one zero word. A transaction is a byte-level handshake (host = master)::

    host: OpCode          device: 'O' ready (or 'F')
    host: Len-1 .. CRC    device: 'O' frame ok (or 'F': bad CRC, no response follows)
                          device: 0x00 (response OpCode)
    host: 'O'             device: Len-1 .. CRC
    host: 'O' CRC ok (or 'F')

Commands without a response frame (SendNMTService, SendCANFrame) end after the device's 'O'.

Both ends are state machines fed with received bytes and the current time (no I/O, no clock):
``HostTransaction`` runs one request, ``DeviceConnection`` serves a stream of them, and
``Sniffer`` decodes both directions of recorded traffic. Facts and their public sources (CRC,
handshake, opcodes, abort codes, object dictionary, CiA-402 states): docs/protocols.md.
"""

from __future__ import annotations

import enum
import struct
from binascii import crc_hqx
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import ClassVar, TypeVar

from protocols.errors import EposError, ProtocolStateError

ACK = 0x4F  # 'O'
NAK = 0x46  # 'F'
RESPONSE_OPCODE = 0x00
DEFAULT_TIMEOUT_S = 0.5  # host wait per handshake step (maxon's library and Avalon use 500 ms)
DEFAULT_FRAME_TIMEOUT_S = 0.5  # object 0x2005 "RS232 Frame Timeout", 500 ms


class Opcode(enum.IntEnum):
    READ_OBJECT = 0x10
    WRITE_OBJECT = 0x11
    INITIATE_SEGMENTED_READ = 0x12
    INITIATE_SEGMENTED_WRITE = 0x13
    SEGMENT_READ = 0x14
    SEGMENT_WRITE = 0x15
    SEND_NMT_SERVICE = 0x0E
    SEND_CAN_FRAME = 0x20
    REQUEST_CAN_FRAME = 0x21


NO_RESPONSE_OPCODES = frozenset({Opcode.SEND_NMT_SERVICE, Opcode.SEND_CAN_FRAME})


# --- CRC ------------------------------------------------------------------------------------


def calc_field_crc(words: Iterable[int]) -> int:
    """``CalcFieldCRC`` exactly as the Communication Guide prints it (bit-serial, 16-bit words).

    The reference the fast ``frame_crc`` is proved against; feed it the header word, the data
    words and a trailing zero word.
    """
    crc = 0
    for word in words:
        shifter = 0x8000
        while shifter:
            carry = crc & 0x8000
            crc = (crc << 1) & 0xFFFF
            if word & shifter:
                crc |= 1
            if carry:
                crc ^= 0x1021
            shifter >>= 1
    return crc


def frame_words(opcode: int, data: bytes) -> list[int]:
    """The words CalcFieldCRC sees for a frame, without the trailing zero word."""
    words = [(opcode << 8) | (len(data) // 2 - 1)]
    words.extend(data[i] | data[i + 1] << 8 for i in range(0, len(data) - 1, 2))
    return words


def _swap16(data: bytes | bytearray) -> bytearray:
    """Each 16-bit word's bytes swapped: wire order (low first) to CRC order (high first)."""
    swapped = bytearray(data)
    swapped[0::2] = data[1::2]
    swapped[1::2] = data[0::2]
    return swapped


def frame_crc(opcode: int, data: bytes) -> int:
    """The frame CRC: CRC-16/XMODEM (``binascii.crc_hqx``) over OpCode, Len-1, then each data
    word high byte first. Equal to CalcFieldCRC with its trailing zero word."""
    return crc_hqx(_swap16(data), crc_hqx(bytes((opcode, len(data) // 2 - 1)), 0))


def crc_residue(raw: bytes | bytearray) -> int:
    """CalcFieldCRC over a whole received frame, its CRC in place of the zero word: 0 iff valid."""
    return crc_hqx(_swap16(raw[2:]), crc_hqx(raw[:2], 0))


# --- frames ---------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Frame:
    """One frame as it was on the wire: opcode, data bytes (wire order) and the received CRC."""

    opcode: int
    data: bytes
    crc: int
    crc_ok: bool


def encode_frame(opcode: int, data: bytes) -> bytes:
    """``OpCode, Len-1, data, CRC lo, CRC hi``; data must be 1..256 whole words."""
    if len(data) % 2 or not 2 <= len(data) <= 512:
        raise EposError(f"frame data must be 1..256 16-bit words, got {len(data)} bytes")
    crc = frame_crc(opcode, data)
    return bytes((opcode, len(data) // 2 - 1)) + data + bytes((crc & 0xFF, crc >> 8))


def frame_length(len_m1: int) -> int:
    """Bytes in a whole frame with this Len-1 byte (opcode, Len-1, data, CRC)."""
    return 2 * len_m1 + 6


def parse_frame(raw: bytes | bytearray) -> Frame | None:
    """A whole frame from its bytes; None unless the length matches Len-1. Never raises."""
    if len(raw) < 6 or len(raw) != 2 * raw[1] + 6:
        return None
    return Frame(raw[0], bytes(raw[2:-2]), raw[-2] | raw[-1] << 8, crc_residue(raw) == 0)


# --- requests and responses -----------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class ReadObjectResponse:
    """Error code (0 = ok) and the object's 4 data bytes (unused high bytes zero)."""

    error_code: int
    data: bytes = bytes(4)

    @property
    def ok(self) -> bool:
        return self.error_code == 0

    def value(self, dtype: DataType) -> int:
        return dtype.decode(self.data)

    def encode(self) -> bytes:
        return encode_frame(RESPONSE_OPCODE, self.error_code.to_bytes(4, "little") + self.data)


@dataclass(frozen=True, slots=True)
class WriteObjectResponse:
    error_code: int

    @property
    def ok(self) -> bool:
        return self.error_code == 0

    def encode(self) -> bytes:
        return encode_frame(RESPONSE_OPCODE, self.error_code.to_bytes(4, "little"))


@dataclass(frozen=True, slots=True)
class RawResponse:
    """Response to a ``RawRequest``: error code, then whatever data the command returns."""

    error_code: int
    data: bytes = b""

    @property
    def ok(self) -> bool:
        return self.error_code == 0

    def encode(self) -> bytes:
        return encode_frame(RESPONSE_OPCODE, self.error_code.to_bytes(4, "little") + self.data)


Response = ReadObjectResponse | WriteObjectResponse | RawResponse


def _error_code(frame: Frame) -> int:
    return int.from_bytes(frame.data[:4], "little")


@dataclass(frozen=True, slots=True)
class ReadObject:
    """Read an object of up to 4 bytes (opcode 0x10) from node ``node_id`` (0 = this drive)."""

    index: int
    subindex: int
    node_id: int
    opcode: ClassVar[int] = Opcode.READ_OBJECT
    expects_response: ClassVar[bool] = True

    def payload(self) -> bytes:
        return bytes((self.index & 0xFF, self.index >> 8, self.subindex, self.node_id))

    def encode(self) -> bytes:
        index, sub, node = self.index, self.subindex, self.node_id
        crc = crc_hqx(bytes((0x10, 0x01, index >> 8, index & 0xFF, node, sub)), 0)
        return bytes((0x10, 0x01, index & 0xFF, index >> 8, sub, node, crc & 0xFF, crc >> 8))

    def decode_response(self, frame: Frame) -> ReadObjectResponse | None:
        if len(frame.data) != 8:
            return None
        data = frame.data
        return ReadObjectResponse(int.from_bytes(data[:4], "little"), data[4:])


@dataclass(frozen=True, slots=True)
class WriteObject:
    """Write an object of up to 4 bytes (opcode 0x11).

    ``data`` is the 4 bytes sent (objects shorter than 4 bytes zero-filled, as maxon's library
    does); a decoded request may also carry 2 bytes, from hosts that send Len-1 = 2.
    """

    index: int
    subindex: int
    node_id: int
    data: bytes
    opcode: ClassVar[int] = Opcode.WRITE_OBJECT
    expects_response: ClassVar[bool] = True

    def __post_init__(self) -> None:
        if len(self.data) not in (2, 4):
            raise EposError(f"WriteObject data must be 4 (or 2) bytes, got {len(self.data)}")

    def payload(self) -> bytes:
        return bytes((self.index & 0xFF, self.index >> 8, self.subindex, self.node_id)) + self.data

    def encode(self) -> bytes:
        return encode_frame(Opcode.WRITE_OBJECT, self.payload())

    def decode_response(self, frame: Frame) -> WriteObjectResponse | None:
        if len(frame.data) != 4:
            return None
        return WriteObjectResponse(_error_code(frame))


@dataclass(frozen=True, slots=True)
class SendNMTService:
    """An NMT command to ``node_id`` (0 = all nodes), e.g. 1 = start; no response frame."""

    node_id: int
    command: int
    opcode: ClassVar[int] = Opcode.SEND_NMT_SERVICE
    expects_response: ClassVar[bool] = False

    def payload(self) -> bytes:
        return struct.pack("<HH", self.node_id, self.command)

    def encode(self) -> bytes:
        return encode_frame(Opcode.SEND_NMT_SERVICE, self.payload())

    def decode_response(self, frame: Frame) -> None:
        return None


@dataclass(frozen=True, slots=True)
class RawRequest:
    """Any other command (segmented transfers, CAN frames, unknown opcodes) as opcode + data."""

    opcode: int
    data: bytes

    @property
    def expects_response(self) -> bool:
        return self.opcode not in NO_RESPONSE_OPCODES

    def payload(self) -> bytes:
        return self.data

    def encode(self) -> bytes:
        return encode_frame(self.opcode, self.data)

    def decode_response(self, frame: Frame) -> RawResponse | None:
        if len(frame.data) < 4:
            return None
        return RawResponse(_error_code(frame), frame.data[4:])


Request = ReadObject | WriteObject | SendNMTService | RawRequest


def decode_request(frame: Frame) -> Request:
    """The typed request in a (CRC-checked) frame; layouts we do not know become RawRequest."""
    data, opcode = frame.data, frame.opcode
    if opcode == Opcode.READ_OBJECT and len(data) == 4:
        return ReadObject(data[0] | data[1] << 8, data[2], data[3])
    if opcode == Opcode.WRITE_OBJECT and len(data) in (8, 6):
        return WriteObject(data[0] | data[1] << 8, data[2], data[3], data[4:])
    if opcode == Opcode.SEND_NMT_SERVICE and len(data) == 4:
        node_id, command = struct.unpack("<HH", data)
        return SendNMTService(node_id, command)
    return RawRequest(opcode, data)


# --- host transaction -----------------------------------------------------------------------


class HostStep(enum.Enum):
    """What the host is waiting for."""

    NOT_STARTED = "not started"
    READY_ACK = "ready-ack"
    END_ACK = "end-ack"
    RESPONSE_OPCODE = "response opcode"
    RESPONSE_FRAME = "response frame"
    DONE = "done"


class TransactionFailure:
    """Base of the ways a transaction can fail; ``str()`` says what happened."""

    __slots__ = ()


@dataclass(frozen=True, slots=True)
class NegativeReadyAck(TransactionFailure):
    """The device answered the opcode with 'F' (not ready / busy)."""

    def __str__(self) -> str:
        return "device not ready: ready-ack 'F'"


@dataclass(frozen=True, slots=True)
class FrameRejected(TransactionFailure):
    """The device answered the frame with end-ack 'F' (bad CRC or frame); no response follows."""

    def __str__(self) -> str:
        return "device rejected the frame: end-ack 'F'"


@dataclass(frozen=True, slots=True)
class BadResponseCrc(TransactionFailure):
    frame: Frame

    def __str__(self) -> str:
        return f"bad CRC in the response (received 0x{self.frame.crc:04X})"


@dataclass(frozen=True, slots=True)
class MalformedResponse(TransactionFailure):
    """A response with a valid CRC but a layout that does not fit the request."""

    frame: Frame

    def __str__(self) -> str:
        return f"response of {len(self.frame.data)} data bytes does not fit the request"


@dataclass(frozen=True, slots=True)
class Timeout(TransactionFailure):
    step: HostStep

    def __str__(self) -> str:
        return f"timeout waiting for the {self.step.value}"


@dataclass(frozen=True, slots=True)
class UnexpectedByte(TransactionFailure):
    step: HostStep
    byte: int

    def __str__(self) -> str:
        return f"unexpected byte 0x{self.byte:02X} instead of the {self.step.value}"


@dataclass(frozen=True, slots=True)
class Acknowledged:
    """A command without response frame was accepted (``confirmed``: its end-ack was seen;
    NMT Reset Node / Reset Communication may reset before sending it)."""

    confirmed: bool = True


Outcome = Response | Acknowledged | TransactionFailure

_RESETTING_NMT = frozenset({129, 130})


class HostTransaction:
    """The host side of one transaction.

    ``start(now)`` returns the opcode byte to send. Then, each time bytes arrive (or the read
    times out, with ``b""``), ``receive_data(data, now)`` returns the bytes to send next. Wait
    at most until ``deadline`` for more. When ``done``, ``outcome`` is the response (an abort
    code is a response with ``error_code != 0``), ``Acknowledged`` for commands without a
    response frame, or a ``TransactionFailure``; bytes that came after the end are in
    ``unused``. The timeout applies to each step afresh (maxon's library waits 500 ms per step).
    Bytes in hand are used before the deadline is checked.

    ``pipelined`` sends the whole request, and the ack of the response opcode, at once
    instead of waiting for each turn (as one published client does): two turnarounds fewer
    per transaction. Whether EPOS firmware tolerates it is UNCONFIRMED; the emulated drive
    does, so that a host can be tried with it.
    """

    __slots__ = (
        "_rest",
        "_rx",
        "deadline",
        "outcome",
        "pipelined",
        "request",
        "step",
        "timeout_s",
        "unused",
    )

    def __init__(
        self, request: Request, *, timeout_s: float = DEFAULT_TIMEOUT_S, pipelined: bool = False
    ) -> None:
        self.request = request
        self.timeout_s = timeout_s
        self.pipelined = pipelined
        self.step = HostStep.NOT_STARTED
        self.outcome: Outcome | None = None
        self.deadline: float | None = None
        self.unused = b""
        self._rest = b""
        self._rx = bytearray()

    @property
    def done(self) -> bool:
        return self.step is HostStep.DONE

    def start(self, now: float) -> bytes:
        if self.step is not HostStep.NOT_STARTED:
            raise ProtocolStateError("transaction already started")
        frame = self.request.encode()
        self.step = HostStep.READY_ACK
        self.deadline = now + self.timeout_s
        if self.pipelined:
            self._rest = b""
            return frame + (b"O" if self.request.expects_response else b"")
        self._rest = frame[1:]
        return frame[:1]

    def receive_data(self, data: bytes, now: float) -> bytes:
        step = self.step
        if step is HostStep.DONE:
            self.unused += data
            return b""
        if step is HostStep.NOT_STARTED:
            raise ProtocolStateError("call start() first")
        out = b""
        pos, n = 0, len(data)
        while pos < n and step is not HostStep.DONE:
            if step is HostStep.RESPONSE_FRAME:
                rx = self._rx
                need = (frame_length(rx[1]) if len(rx) >= 2 else 2) - len(rx)
                rx += data[pos : pos + need]
                pos += min(need, n - pos)
                if len(rx) >= 2 and len(rx) == frame_length(rx[1]):
                    frame = parse_frame(rx)
                    assert frame is not None  # the length was just checked
                    if frame.crc_ok:
                        out += b"O"
                        response = self.request.decode_response(frame)
                        self._finish(response or MalformedResponse(frame))
                    else:
                        out += b"F"
                        self._finish(BadResponseCrc(frame))
                step = self.step
                continue
            byte = data[pos]
            pos += 1
            if step is HostStep.RESPONSE_OPCODE:
                if byte == RESPONSE_OPCODE:
                    if not self.pipelined:
                        out += b"O"
                    self._rx = bytearray(b"\x00")
                    step = self._next(HostStep.RESPONSE_FRAME, now)
                else:
                    self._finish(UnexpectedByte(step, byte))
            elif byte == ACK:
                if step is HostStep.READY_ACK:
                    out += self._rest
                    step = self._next(HostStep.END_ACK, now)
                elif self.request.expects_response:
                    step = self._next(HostStep.RESPONSE_OPCODE, now)
                else:
                    self._finish(Acknowledged())
            elif byte == NAK:
                self._finish(NegativeReadyAck() if step is HostStep.READY_ACK else FrameRejected())
            else:
                self._finish(UnexpectedByte(step, byte))
            step = self.step
        if step is HostStep.DONE:
            self.unused += data[pos:]
        elif self.deadline is not None and now >= self.deadline:
            request = self.request
            no_end_ack_expected = (
                step is HostStep.END_ACK
                and isinstance(request, SendNMTService)
                and request.command in _RESETTING_NMT
            )
            self._finish(Acknowledged(False) if no_end_ack_expected else Timeout(step))
        return out

    def _next(self, step: HostStep, now: float) -> HostStep:
        self.step = step
        self.deadline = now + self.timeout_s
        return step

    def _finish(self, outcome: Outcome) -> None:
        self.outcome = outcome
        self.step = HostStep.DONE
        self.deadline = None


# --- device side ----------------------------------------------------------------------------


class DeviceStep(enum.Enum):
    """What the device is doing."""

    IDLE = "waiting for an opcode"
    FRAME = "receiving a frame"
    EXECUTING = "executing a request"
    RESPONSE_READY_ACK = "waiting for the host's ready-ack"
    RESPONSE_END_ACK = "waiting for the host's end-ack"


@dataclass(frozen=True, slots=True)
class RequestReceived:
    """A request with a valid CRC; answer it with ``send`` if ``request.expects_response``."""

    request: Request


@dataclass(frozen=True, slots=True)
class RequestRejected:
    """A frame with a bad CRC, answered 'F' and dropped."""

    frame: Frame


@dataclass(frozen=True, slots=True)
class FrameTimedOut:
    """A partial frame dropped after the frame timeout."""

    received: bytes


@dataclass(frozen=True, slots=True)
class ResponseDelivered:
    """The host's end-ack for a response: True for 'O', False for 'F' (not resent)."""

    acknowledged: bool


@dataclass(frozen=True, slots=True)
class ResponseAborted:
    """The host did not take the response: a byte other than 'O', or (``byte`` None) silence."""

    step: DeviceStep
    byte: int | None


@dataclass(frozen=True, slots=True)
class StrayAck:
    """An 'O' or 'F' while idle (e.g. a late end-ack), ignored: no command has these opcodes."""

    byte: int


DeviceEvent = (
    RequestReceived
    | RequestRejected
    | FrameTimedOut
    | ResponseDelivered
    | ResponseAborted
    | StrayAck
)

_MAX_BUFFERED = 1024  # host bytes kept while a request executes; more are dropped


class DeviceConnection:
    """The device side of the handshake, serving one request after another.

    ``receive_data(data, now)`` returns the bytes to send (acks, and response bytes the host
    has already asked for); the application takes ``events()`` and answers each
    ``RequestReceived`` whose request expects a response with ``send(response, now)``.

    - Every opcode gets ready-ack 'O' and the frame is received by its Len-1 byte, so even an
      unknown opcode's frame is read whole; a bad CRC gets end-ack 'F' and no response frame.
      Unknown opcodes arrive as ``RawRequest``: answer them with error 0x0F00FFBF ("RS232
      command illegal"), a code that can only reach the host in a response to a frame the
      device accepted. 'O'/'F' bytes while idle are ignored (no opcode has those values).
    - A frame must be complete within ``frame_timeout_s`` of its opcode (0x2005); else it is
      dropped and the next byte starts a new frame. The same timeout bounds the waits for the
      host's acks of a response. Bytes arriving at or after a deadline see it expired first.
    - Bytes that come before the device is ready for them (a pipelining host writing the
      request and its 'O' at once) are kept and used in order.
    - A byte other than 'O'/'F' where the host's ack of a response is due ends that response
      and starts a new frame (a host that gave up, or never sends the end-ack).
    Never raises on any input.
    """

    def __init__(self, *, frame_timeout_s: float = DEFAULT_FRAME_TIMEOUT_S) -> None:
        self.frame_timeout_s = frame_timeout_s
        self.step = DeviceStep.IDLE
        self.deadline: float | None = None
        self._buffer = bytearray()
        self._frame = bytearray()
        self._response_rest = b""
        self._events: list[DeviceEvent] = []

    def events(self) -> list[DeviceEvent]:
        """The events since the last call, oldest first."""
        events, self._events = self._events, []
        return events

    def receive_data(self, data: bytes, now: float) -> bytes:
        if self.deadline is not None and now >= self.deadline:
            self._expire()
        buffer = self._buffer
        buffer += data
        if len(buffer) > _MAX_BUFFERED:
            del buffer[_MAX_BUFFERED:]
        return self._process(now)

    def send(self, response: Response, now: float) -> bytes:
        """Start sending the response to the request being executed."""
        if self.step is not DeviceStep.EXECUTING:
            raise ProtocolStateError(f"no request awaits a response (device is {self.step.value})")
        raw = response.encode()
        self._response_rest = raw[1:]
        self.step = DeviceStep.RESPONSE_READY_ACK
        self.deadline = now + self.frame_timeout_s
        return raw[:1] + self._process(now)

    def _process(self, now: float) -> bytes:
        out = bytearray()
        buffer = self._buffer
        while buffer and self.step is not DeviceStep.EXECUTING:
            step = self.step
            if step is DeviceStep.FRAME:
                frame = self._frame
                need = (frame_length(frame[1]) if len(frame) >= 2 else 2) - len(frame)
                frame += buffer[:need]
                del buffer[:need]
                if len(frame) >= 2 and len(frame) == frame_length(frame[1]):
                    self._complete(out)
                continue
            byte = buffer.pop(0)
            if step is DeviceStep.IDLE:
                if byte in (ACK, NAK):
                    self._events.append(StrayAck(byte))
                    continue
                self._frame = bytearray((byte,))
                out.append(ACK)
                self.step = DeviceStep.FRAME
                self.deadline = now + self.frame_timeout_s
            elif step is DeviceStep.RESPONSE_READY_ACK and byte == ACK:
                out += self._response_rest
                self.step = DeviceStep.RESPONSE_END_ACK
                self.deadline = now + self.frame_timeout_s
            elif step is DeviceStep.RESPONSE_END_ACK and byte in (ACK, NAK):
                self._events.append(ResponseDelivered(byte == ACK))
                self._idle()
            else:  # the host is not acking the response: it is starting over
                self._events.append(ResponseAborted(step, byte))
                self._idle()
                if byte != NAK:
                    buffer.insert(0, byte)
        return bytes(out)

    def _complete(self, out: bytearray) -> None:
        frame = parse_frame(self._frame)
        assert frame is not None  # the length was just checked
        if not frame.crc_ok:
            out.append(NAK)
            self._events.append(RequestRejected(frame))
            self._idle()
            return
        out.append(ACK)
        request = decode_request(frame)
        self._events.append(RequestReceived(request))
        if request.expects_response:
            self.step = DeviceStep.EXECUTING
            self.deadline = None
        else:
            self._idle()

    def _expire(self) -> None:
        if self.step is DeviceStep.FRAME:
            self._events.append(FrameTimedOut(bytes(self._frame)))
        else:
            self._events.append(ResponseAborted(self.step, None))
        self._idle()

    def _idle(self) -> None:
        self.step = DeviceStep.IDLE
        self.deadline = None


# --- passive decoding of recorded traffic ---------------------------------------------------

_ACKS = frozenset({ACK, NAK})
T = TypeVar("T")  # what a caller tags each chunk with


@dataclass(frozen=True, slots=True)
class SniffedFrame:
    """A request (``direction`` "tx", host to device) or response ("rx") seen on the line.

    ``message`` is the decoded request or response, None when the CRC is bad or the layout
    does not fit; ``t_s`` is the time given with the chunk that completed it.
    """

    direction: str
    frame: Frame
    message: Request | Response | None
    t_s: float | None

    @property
    def crc_ok(self) -> bool:
        return self.frame.crc_ok


class Sniffer:
    """Decodes both directions of an EPOS line from the two byte streams, fed in time order.

    The host stream is ``opcode frame [ack ack]``; acks are never opcodes, so they tell the
    host's response acks from its next request even when a host pipelines. The device stream
    is ``ready-ack end-ack [0x00 frame]``, decoded against the request it answers. With times
    given, a partial frame older than ``frame_timeout_s`` is dropped, as the device would; an
    acknowledged write of the RS232 frame timeout (0x2005, node 0) sets it from then on, as
    it does the drive's. Never raises; bytes that fit nowhere are counted in ``skipped_tx`` /
    ``skipped_rx``, partial frames dropped as too old in ``stale_drops``.

    ``feed`` takes a whole recorded line at once (a log holds ~10^5 chunks a line): its state
    lives in locals across chunks, a transaction chunked as a host's reads and writes chunk it
    is taken in one step, a chunk that holds just a whole frame in one slice, and a frame seen
    before is not parsed again; anything else goes byte by byte, with the same result.
    ``feed_tx`` / ``feed_rx`` are one chunk of it.
    """

    CACHE_FRAMES = 4096  # decoded frames kept: a control loop repeats a few hundred

    def __init__(self, *, frame_timeout_s: float = DEFAULT_FRAME_TIMEOUT_S) -> None:
        self.frame_timeout_s = frame_timeout_s
        self.skipped_tx = 0
        self.skipped_rx = 0
        self.stale_drops = 0
        self._tx = bytearray()  # partial request frame
        self._tx_t: float | None = None
        self._host_acks_due = 0  # host acks of the current response still to come
        self._request: Request | None = None  # the request the device is answering
        self._rx_expect: _RxExpect | None = None
        self._rx = bytearray()  # partial response frame
        self._rx_t: float | None = None
        self._requests: dict[bytes, tuple[Frame, Request | None]] = {}
        self._responses: dict[tuple[type, bytes], tuple[Frame, Response | None]] = {}

    def feed_tx(self, data: bytes, t_s: float | None = None) -> list[SniffedFrame]:
        """Host bytes: the frames they complete."""
        return [frame for _, frame in self.feed(((None, "tx", t_s, data),))]

    def feed_rx(self, data: bytes, t_s: float | None = None) -> list[SniffedFrame]:
        """Device bytes: the frames they complete."""
        return [frame for _, frame in self.feed(((None, "rx", t_s, data),))]

    def feed(
        self, chunks: Iterable[tuple[T, str, float | None, bytes]]
    ) -> list[tuple[T, SniffedFrame]]:
        """``(tag, "tx" or "rx", t_s, data)`` chunks in line order: each frame they complete,
        with the tag of the chunk that completed it."""
        out: list[tuple[T, SniffedFrame]] = []
        tx, rx = self._tx, self._rx
        tx_t, rx_t = self._tx_t, self._rx_t
        acks_due, request, expect = self._host_acks_due, self._request, self._rx_expect
        ready, end, opcode_next, frame_next = (
            _RxExpect.READY_ACK,
            _RxExpect.END_ACK,
            _RxExpect.OPCODE,
            _RxExpect.FRAME,
        )
        chunks = chunks if isinstance(chunks, Sequence) else list(chunks)
        count, i = len(chunks), 0
        while i < count:
            tag, direction, t_s, data = chunks[i]
            i += 1
            n = len(data)
            if n == 2 and acks_due == 1 and direction == "tx" and not tx and data[0] == ACK:
                # a response's end-ack written with the next request's opcode
                acks_due, data, n = 0, data[1:], 1
            if n == 1 and direction == "tx" and not tx and i + 6 <= count and data[0] not in _ACKS:
                # the fast path: a whole transaction, chunked as a host reads and writes it
                # (opcode, ready-ack, the rest, end-ack and 0x00, ack, the response, ack, or
                # that ack with the next opcode)
                (_, d1, _, b1), (tag2, d2, t2, b2), (_, d3, t3, b3) = chunks[i : i + 3]
                (_, d4, _, b4), (tag5, d5, t5, b5), (_, d6, _, b6) = chunks[i + 3 : i + 6]
                if (
                    b1 == b"O"
                    and d1 == "rx"
                    and d2 == "tx"
                    and b2
                    and len(b2) == frame_length(b2[0]) - 1
                    and b3 == b"O\x00"
                    and d3 == "rx"
                    and b4 == b"O"
                    and d4 == "tx"
                    and d5 == "rx"
                    and b5
                    and len(b5) == frame_length(b5[0]) - 1
                    and b6[:1] == b"O"
                    and len(b6) <= 2
                    and d6 == "tx"
                    and (t_s is None or t2 is None or t2 - t_s <= self.frame_timeout_s)
                    and (t3 is None or t5 is None or t5 - t3 <= self.frame_timeout_s)
                ):
                    frame, asked = self._request_frame(data + b2)
                    if asked is not None and asked.expects_response:
                        out.append((tag2, SniffedFrame("tx", frame, asked, t2)))
                        frame, response = self._response_frame(asked, b"\x00" + b5)
                        out.append((tag5, SniffedFrame("rx", frame, response, t5)))
                        if response is not None and response.ok:
                            self._frame_timeout_written(asked)
                        tx_t, rx_t, request, expect = t_s, t3, None, None
                        acks_due = len(b6) - 1  # 1: the last chunk is the ack and an opcode
                        i += 6 - acks_due
                        continue
            if direction == "tx":
                if tx and self._stale(tx_t, t_s):
                    tx.clear()
                pos = 0
                if not tx and n >= 6 and data[0] not in _ACKS and n == frame_length(data[1]):
                    # the fast path: just a whole request frame
                    frame, request = self._request_frame(data)
                    acks_due = 2 if request is not None and request.expects_response else 0
                    expect, tx_t = ready, t_s
                    out.append((tag, SniffedFrame("tx", frame, request, t_s)))
                    continue
                while pos < n:
                    if tx:
                        # The rest of the frame in one slice: a frame's bytes are never acks.
                        have = len(tx)
                        total = frame_length(tx[1] if have >= 2 else data[pos])
                        tx += data[pos : pos + total - have]
                        pos += total - have
                        if len(tx) == total:
                            frame, request = self._request_frame(bytes(tx))
                            acks_due = 2 if request is not None and request.expects_response else 0
                            out.append((tag, SniffedFrame("tx", frame, request, t_s)))
                            tx.clear()
                        continue
                    byte = data[pos]
                    pos += 1
                    if byte in _ACKS:
                        if acks_due:
                            acks_due = 0 if byte == NAK else acks_due - 1
                        else:
                            self.skipped_tx += 1
                    else:  # an opcode: a new transaction
                        tx.append(byte)
                        tx_t, acks_due, request, expect = t_s, 0, None, ready
                continue
            if expect is frame_next and self._stale(rx_t, t_s):
                expect = None
            pos = 0
            while pos < n:
                if expect is frame_next:
                    have = len(rx)
                    total = frame_length(rx[1] if have >= 2 else data[pos])
                    rx += data[pos : pos + total - have]
                    pos += total - have
                    if len(rx) == total:
                        frame, response = self._response_frame(request, bytes(rx))
                        out.append((tag, SniffedFrame("rx", frame, response, t_s)))
                        if response is not None and response.ok:
                            self._frame_timeout_written(request)
                        expect, request = None, None
                    continue
                byte = data[pos]
                pos += 1
                if expect is ready and byte in _ACKS:
                    expect = end
                    if byte == NAK:
                        expect = None
                        if len(tx) == 1:
                            tx.clear()  # the host will not send the rest of this frame
                elif expect is end and byte in _ACKS:
                    if byte == ACK and request is not None and request.expects_response:
                        expect = opcode_next
                    else:
                        expect, acks_due = None, 0
                elif expect is opcode_next and byte == RESPONSE_OPCODE:
                    rx[:] = data[pos - 1 : pos]
                    rx_t, expect = t_s, frame_next
                else:
                    self.skipped_rx += 1
        self._tx_t, self._rx_t = tx_t, rx_t
        self._host_acks_due, self._request, self._rx_expect = acks_due, request, expect
        return out

    def _stale(self, started_t: float | None, t_s: float | None) -> bool:
        stale = started_t is not None and t_s is not None and t_s - started_t > self.frame_timeout_s
        self.stale_drops += stale
        return stale

    def _request_frame(self, raw: bytes | bytearray) -> tuple[Frame, Request | None]:
        """A whole request frame's bytes, parsed and decoded (None when the CRC is bad)."""
        raw = bytes(raw)
        cached = self._requests.get(raw)
        if cached is None:
            frame = parse_frame(raw)
            assert frame is not None  # the length was checked
            cached = (frame, decode_request(frame) if frame.crc_ok else None)
            if len(self._requests) >= self.CACHE_FRAMES:
                self._requests.clear()
            self._requests[raw] = cached
        return cached

    def _response_frame(self, request: Request | None, raw: bytes) -> tuple[Frame, Response | None]:
        """A whole response frame's bytes, parsed and decoded against ``request``."""
        key = (type(request), raw)
        cached = self._responses.get(key)
        if cached is None:
            frame = parse_frame(raw)
            assert frame is not None  # the length was checked
            message = request.decode_response(frame) if frame.crc_ok and request else None
            cached = (frame, message)
            if len(self._responses) >= self.CACHE_FRAMES:
                self._responses.clear()
            self._responses[key] = cached
        return cached

    def _frame_timeout_written(self, request: Request | None) -> None:
        """After an acknowledged request: a write of this drive's RS232 frame timeout."""
        if (
            isinstance(request, WriteObject)
            and request.node_id == 0
            and request.index == RS232_FRAME_TIMEOUT.index
            and request.subindex == RS232_FRAME_TIMEOUT.subindex
        ):
            ms = RS232_FRAME_TIMEOUT.dtype.decode_written(request.data)
            if ms:
                self.frame_timeout_s = ms / 1000.0


class _RxExpect(enum.Enum):
    READY_ACK = "ready-ack"
    END_ACK = "end-ack"
    OPCODE = "response opcode"
    FRAME = "response frame"


# --- abort codes and device errors ----------------------------------------------------------


class AbortCode(enum.IntEnum):
    """Communication error codes in responses: CANopen SDO aborts plus maxon's own."""

    NO_ERROR = 0x00000000
    TOGGLE_BIT_NOT_ALTERNATED = 0x05030000
    SDO_TIMEOUT = 0x05040000
    COMMAND_SPECIFIER_UNKNOWN = 0x05040001
    INVALID_BLOCK_SIZE = 0x05040002
    INVALID_SEQUENCE_NUMBER = 0x05040003
    BLOCK_CRC_ERROR = 0x05040004
    OUT_OF_MEMORY = 0x05040005
    UNSUPPORTED_ACCESS = 0x06010000
    READ_OF_WRITE_ONLY = 0x06010001
    WRITE_OF_READ_ONLY = 0x06010002
    OBJECT_DOES_NOT_EXIST = 0x06020000
    NOT_MAPPABLE = 0x06040041
    PDO_LENGTH_EXCEEDED = 0x06040042
    PARAMETER_INCOMPATIBILITY = 0x06040043
    INTERNAL_INCOMPATIBILITY = 0x06040047
    HARDWARE_ERROR = 0x06060000
    LENGTH_MISMATCH = 0x06070010
    LENGTH_TOO_HIGH = 0x06070012
    LENGTH_TOO_LOW = 0x06070013
    SUBINDEX_DOES_NOT_EXIST = 0x06090011
    VALUE_RANGE_EXCEEDED = 0x06090030
    VALUE_TOO_HIGH = 0x06090031
    VALUE_TOO_LOW = 0x06090032
    MAX_LESS_THAN_MIN = 0x06090036
    GENERAL_ERROR = 0x08000000
    CANNOT_TRANSFER_OR_STORE = 0x08000020
    LOCAL_CONTROL = 0x08000021
    DEVICE_STATE = 0x08000022
    WRONG_NMT_STATE = 0x0F00FFC0
    ILLEGAL_COMMAND = 0x0F00FFBF
    PASSWORD_INCORRECT = 0x0F00FFBE
    NOT_IN_SERVICE_MODE = 0x0F00FFBC
    WRONG_NODE_ID = 0x0F00FFB9

    @property
    def message(self) -> str:
        return ABORT_MESSAGES[self]


ABORT_MESSAGES: dict[int, str] = {
    AbortCode.NO_ERROR: "no error",
    AbortCode.TOGGLE_BIT_NOT_ALTERNATED: "toggle bit not alternated",
    AbortCode.SDO_TIMEOUT: "SDO protocol timed out",
    AbortCode.COMMAND_SPECIFIER_UNKNOWN: "client/server command specifier not valid or unknown",
    AbortCode.INVALID_BLOCK_SIZE: "invalid block size",
    AbortCode.INVALID_SEQUENCE_NUMBER: "invalid sequence number",
    AbortCode.BLOCK_CRC_ERROR: "CRC error",
    AbortCode.OUT_OF_MEMORY: "out of memory",
    AbortCode.UNSUPPORTED_ACCESS: "unsupported access to an object",
    AbortCode.READ_OF_WRITE_ONLY: "attempt to read a write-only object",
    AbortCode.WRITE_OF_READ_ONLY: "attempt to write a read-only object",
    AbortCode.OBJECT_DOES_NOT_EXIST: "object does not exist in the object dictionary",
    AbortCode.NOT_MAPPABLE: "object cannot be mapped to the PDO",
    AbortCode.PDO_LENGTH_EXCEEDED: "number/length of mapped objects would exceed PDO length",
    AbortCode.PARAMETER_INCOMPATIBILITY: "general parameter incompatibility",
    AbortCode.INTERNAL_INCOMPATIBILITY: "general internal incompatibility in the device",
    AbortCode.HARDWARE_ERROR: "access failed due to a hardware error",
    AbortCode.LENGTH_MISMATCH: "data type does not match, length of service parameter does not"
    " match",
    AbortCode.LENGTH_TOO_HIGH: "data type does not match, length of service parameter too high",
    AbortCode.LENGTH_TOO_LOW: "data type does not match, length of service parameter too low",
    AbortCode.SUBINDEX_DOES_NOT_EXIST: "sub-index does not exist",
    AbortCode.VALUE_RANGE_EXCEEDED: "value range of parameter exceeded",
    AbortCode.VALUE_TOO_HIGH: "value of parameter written too high",
    AbortCode.VALUE_TOO_LOW: "value of parameter written too low",
    AbortCode.MAX_LESS_THAN_MIN: "maximum value is less than minimum value",
    AbortCode.GENERAL_ERROR: "general error",
    AbortCode.CANNOT_TRANSFER_OR_STORE: "data cannot be transferred or stored to the application",
    AbortCode.LOCAL_CONTROL: "data cannot be transferred or stored because of local control",
    AbortCode.DEVICE_STATE: "data cannot be transferred or stored because of the present device"
    " state",
    AbortCode.WRONG_NMT_STATE: "device is in wrong NMT state",
    AbortCode.ILLEGAL_COMMAND: "RS232 command illegal (does not exist)",
    AbortCode.PASSWORD_INCORRECT: "password incorrect",
    AbortCode.NOT_IN_SERVICE_MODE: "device not in service mode",
    AbortCode.WRONG_NODE_ID: "error Node-ID (wrong CAN id)",
}


def abort_message(code: int) -> str:
    """The message for a response error code; never raises."""
    return ABORT_MESSAGES.get(code, f"unknown error code 0x{code & 0xFFFFFFFF:08X}")


@dataclass(frozen=True, slots=True)
class DeviceError:
    """An entry of the device error table (0x1003 history, EMCY) and its 0x1001 register bit."""

    code: int
    message: str
    register_bit: int


OVER_CURRENT = 0x2310

# Register bits as listed; codes listed without one take their CiA 301 class (0x8xxx
# communication 0x10, 0xFFxx manufacturer 0x80, 0x5114 voltage 0x04).
DEVICE_ERRORS: dict[int, DeviceError] = {
    e.code: e
    for e in (
        DeviceError(0x0000, "no error", 0x00),
        DeviceError(0x1000, "generic error", 0x01),
        DeviceError(OVER_CURRENT, "over-current", 0x02),
        DeviceError(0x3210, "over-voltage", 0x04),
        DeviceError(0x3220, "under-voltage", 0x04),
        DeviceError(0x4210, "over-temperature", 0x08),
        DeviceError(0x5113, "supply voltage (+5 V) too low", 0x04),
        DeviceError(0x5114, "supply voltage output stage too low", 0x04),
        DeviceError(0x6100, "internal software error", 0x20),
        DeviceError(0x6320, "software parameter error", 0x20),
        DeviceError(0x7320, "position sensor error", 0x20),
        DeviceError(0x8110, "CAN overrun error (objects lost)", 0x10),
        DeviceError(0x8111, "CAN overrun error", 0x10),
        DeviceError(0x8120, "CAN passive mode error", 0x10),
        DeviceError(0x8130, "CAN life guard error / heartbeat error", 0x10),
        DeviceError(0x8150, "CAN transmit COB-ID collision", 0x10),
        DeviceError(0x81FD, "CAN bus off", 0x10),
        DeviceError(0x81FE, "CAN Rx queue overrun", 0x10),
        DeviceError(0x81FF, "CAN Tx queue overrun", 0x10),
        DeviceError(0x8210, "CAN PDO length error", 0x10),
        DeviceError(0x8611, "following error", 0x20),
        DeviceError(0xFF01, "hall sensor error", 0x80),
        DeviceError(0xFF02, "index processing error", 0x80),
        DeviceError(0xFF03, "encoder resolution error", 0x80),
        DeviceError(0xFF04, "hall sensor not found error", 0x80),
        DeviceError(0xFF06, "negative limit error", 0x80),
        DeviceError(0xFF07, "positive limit error", 0x80),
        DeviceError(0xFF08, "hall angle detection error", 0x80),
        DeviceError(0xFF09, "software position limit error", 0x80),
        DeviceError(0xFF0A, "position sensor breach", 0x80),
        DeviceError(0xFF0B, "system overloaded", 0x20),
    )
}


def device_error_message(code: int) -> str:
    """The message for a device error code (0x1003 entries: low 16 bits); never raises."""
    entry = DEVICE_ERRORS.get(code & 0xFFFF)
    return entry.message if entry else f"unknown device error 0x{code & 0xFFFF:04X}"


# --- object dictionary ----------------------------------------------------------------------


class DataType(enum.Enum):
    """CANopen data types of the objects; ``size`` bytes on the wire, little-endian."""

    INTEGER8 = ("INTEGER8", 1, True)
    UNSIGNED8 = ("UNSIGNED8", 1, False)
    INTEGER16 = ("INTEGER16", 2, True)
    UNSIGNED16 = ("UNSIGNED16", 2, False)
    INTEGER32 = ("INTEGER32", 4, True)
    UNSIGNED32 = ("UNSIGNED32", 4, False)
    VISIBLE_STRING = ("VISIBLE_STRING", 4, False)  # ReadObject carries its first 4 characters

    def __init__(self, _name: str, size: int, signed: bool) -> None:
        self.size = size
        self.signed = signed
        bits = 8 * size
        self.min = -(1 << (bits - 1)) if signed else 0
        self.max = (1 << (bits - 1)) - 1 if signed else (1 << bits) - 1

    def encode(self, value: int) -> bytes:
        """The 4 WriteObject data bytes: the value, high bytes zero-filled (as maxon's library)."""
        if not self.min <= value <= self.max:
            raise EposError(f"{value} does not fit {self.name}")
        return (value & ((1 << (8 * self.size)) - 1)).to_bytes(4, "little")

    def decode(self, data: bytes) -> int:
        """The value in a response's data bytes (only the object's own low bytes count)."""
        return int.from_bytes(data[: self.size], "little", signed=self.signed)

    def decode_written(self, data: bytes) -> int | None:
        """The value a WriteObject carries, or None if it does not fit the object's size.

        High bytes beyond the object's size may be zero-filled or sign-extended (clients do
        both); anything else does not fit.
        """
        size = self.size
        if len(data) < size:
            return None
        value = int.from_bytes(data[:size], "little", signed=self.signed)
        rest = data[size:]
        if rest.count(0) == len(rest):
            return value
        if rest.count(0xFF) == len(rest) and data[size - 1] & 0x80:
            return value
        return None


class Access(enum.Enum):
    RO = "ro"
    RW = "rw"
    WO = "wo"
    CONST = "const"

    @property
    def readable(self) -> bool:
        return self is not Access.WO

    @property
    def writable(self) -> bool:
        return self in (Access.RW, Access.WO)


@dataclass(frozen=True, slots=True)
class ObjectEntry:
    """One object-dictionary entry; ``read``/``write`` build the requests for it."""

    index: int
    subindex: int
    name: str
    dtype: DataType
    unit: str
    access: Access

    def read(self, node_id: int) -> ReadObject:
        return ReadObject(self.index, self.subindex, node_id)

    def write(self, value: int, node_id: int) -> WriteObject:
        return WriteObject(self.index, self.subindex, node_id, self.dtype.encode(value))

    def decode(self, data: bytes) -> int:
        return self.dtype.decode(data)


_I8, _U8, _I16, _U16 = (
    DataType.INTEGER8,
    DataType.UNSIGNED8,
    DataType.INTEGER16,
    DataType.UNSIGNED16,
)
_I32, _U32, _STR = DataType.INTEGER32, DataType.UNSIGNED32, DataType.VISIBLE_STRING
_RO, _RW, _CONST = Access.RO, Access.RW, Access.CONST

DEVICE_TYPE = ObjectEntry(0x1000, 0, "Device Type", _U32, "", _RO)
ERROR_REGISTER = ObjectEntry(0x1001, 0, "Error Register", _U8, "", _RO)
ERROR_HISTORY_COUNT = ObjectEntry(0x1003, 0, "Error History: number of errors", _U8, "", _RW)
ERROR_HISTORY = tuple(
    ObjectEntry(0x1003, sub, f"Error History {sub}", _U32, "", _RO) for sub in range(1, 6)
)
DEVICE_NAME = ObjectEntry(0x1008, 0, "Manufacturer Device Name", _STR, "", _CONST)
STORE_PARAMETERS = ObjectEntry(0x1010, 1, "Store Parameters: save all", _U32, "", _RW)
RESTORE_DEFAULTS = ObjectEntry(0x1011, 1, "Restore Default Parameters: all", _U32, "", _RW)
VENDOR_ID = ObjectEntry(0x1018, 1, "Identity: Vendor ID", _U32, "", _RO)
PRODUCT_CODE = ObjectEntry(0x1018, 2, "Identity: Product Code", _U32, "", _RO)
REVISION_NUMBER = ObjectEntry(0x1018, 3, "Identity: Revision Number", _U32, "", _RO)
IDENTITY_SERIAL_NUMBER = ObjectEntry(0x1018, 4, "Identity: Serial Number", _U32, "", _RO)
NODE_ID = ObjectEntry(0x2000, 0, "Node ID", _U8, "", _RW)
CAN_BITRATE = ObjectEntry(0x2001, 0, "CAN Bitrate", _U16, "index", _RW)
RS232_BAUDRATE = ObjectEntry(0x2002, 0, "RS232 Baudrate", _U16, "index", _RW)
SOFTWARE_VERSION = ObjectEntry(0x2003, 1, "Version: Software", _U16, "", _RO)
HARDWARE_VERSION = ObjectEntry(0x2003, 2, "Version: Hardware", _U16, "", _RO)
APPLICATION_NUMBER = ObjectEntry(0x2003, 3, "Version: Application Number", _U16, "", _RO)
APPLICATION_VERSION = ObjectEntry(0x2003, 4, "Version: Application Version", _U16, "", _RO)
BASE_VERSION = ObjectEntry(0x2003, 5, "Version: Base", _U16, "", _RO)
SERIAL_NUMBER = ObjectEntry(0x2004, 0, "Serial Number", _U32, "", _RO)  # size UNCONFIRMED
RS232_FRAME_TIMEOUT = ObjectEntry(0x2005, 0, "RS232 Frame Timeout", _U16, "ms", _RW)
MISC_CONFIGURATION = ObjectEntry(0x2008, 0, "Miscellaneous Configuration", _U16, "", _RW)
ENCODER_COUNTER = ObjectEntry(0x2020, 0, "Encoder Counter", _U16, "qc", _RO)
ENCODER_COUNTER_AT_INDEX = ObjectEntry(0x2021, 0, "Encoder Counter at Index Pulse", _U16, "qc", _RO)
HALL_SENSOR_PATTERN = ObjectEntry(0x2022, 0, "Hall Sensor Pattern", _U16, "", _RO)
CURRENT_ACTUAL_AVERAGED = ObjectEntry(0x2027, 0, "Current Actual Value Averaged", _I16, "mA", _RO)
VELOCITY_ACTUAL_AVERAGED = ObjectEntry(
    0x2028, 0, "Velocity Actual Value Averaged", _I16, "rpm", _RO
)
CURRENT_SETTING = ObjectEntry(0x2030, 0, "Current Mode Setting Value", _I16, "mA", _RW)
POSITION_SETTING = ObjectEntry(0x2062, 0, "Position Mode Setting Value", _I32, "qc", _RW)
VELOCITY_SETTING = ObjectEntry(0x206B, 0, "Velocity Mode Setting Value", _I32, "rpm", _RW)
HOMING_CURRENT_THRESHOLD = ObjectEntry(0x2080, 0, "Current Threshold for Homing", _U16, "mA", _RW)
FOLLOWING_ERROR_ACTUAL = ObjectEntry(0x20F4, 0, "Following Error Actual Value", _I16, "qc", _RO)
ENCODER_PULSES = ObjectEntry(0x2210, 1, "Sensor: Encoder Pulse Number", _U16, "pulses/turn", _RW)
POSITION_SENSOR_TYPE = ObjectEntry(0x2210, 2, "Sensor: Position Sensor Type", _U16, "", _RW)
SENSOR_POLARITY = ObjectEntry(0x2210, 4, "Sensor: Polarity", _U16, "", _RW)  # type UNCONFIRMED
CONTROLWORD = ObjectEntry(0x6040, 0, "Controlword", _U16, "", _RW)
STATUSWORD = ObjectEntry(0x6041, 0, "Statusword", _U16, "", _RO)
MODES_OF_OPERATION = ObjectEntry(0x6060, 0, "Modes of Operation", _I8, "", _RW)
MODES_OF_OPERATION_DISPLAY = ObjectEntry(0x6061, 0, "Modes of Operation Display", _I8, "", _RO)
POSITION_DEMAND = ObjectEntry(0x6062, 0, "Position Demand Value", _I32, "qc", _RO)
POSITION_ACTUAL = ObjectEntry(0x6064, 0, "Position Actual Value", _I32, "qc", _RO)
VELOCITY_SENSOR_ACTUAL = ObjectEntry(0x6069, 0, "Velocity Sensor Actual Value", _I32, "qc/s", _RO)
VELOCITY_DEMAND = ObjectEntry(0x606B, 0, "Velocity Demand Value", _I32, "rpm", _RO)
VELOCITY_ACTUAL = ObjectEntry(0x606C, 0, "Velocity Actual Value", _I32, "rpm", _RO)
CURRENT_ACTUAL = ObjectEntry(0x6078, 0, "Current Actual Value", _I16, "mA", _RO)
TARGET_POSITION = ObjectEntry(0x607A, 0, "Target Position", _I32, "qc", _RW)
VELOCITY_NOTATION_INDEX = ObjectEntry(0x608B, 0, "Velocity Notation Index", _I8, "", _RW)
CURRENT_P_GAIN = ObjectEntry(0x60F6, 1, "Current Control: P gain", _I16, "", _RW)
CURRENT_I_GAIN = ObjectEntry(0x60F6, 2, "Current Control: I gain", _I16, "", _RW)
SPEED_P_GAIN = ObjectEntry(0x60F9, 1, "Speed Control: P gain", _I16, "", _RW)
SPEED_I_GAIN = ObjectEntry(0x60F9, 2, "Speed Control: I gain", _I16, "", _RW)
POSITION_P_GAIN = ObjectEntry(0x60FB, 1, "Position Control: P gain", _I16, "", _RW)
POSITION_I_GAIN = ObjectEntry(0x60FB, 2, "Position Control: I gain", _I16, "", _RW)
POSITION_D_GAIN = ObjectEntry(0x60FB, 3, "Position Control: D gain", _I16, "", _RW)
POSITION_VELOCITY_FF = ObjectEntry(
    0x60FB, 4, "Position Control: velocity feed forward", _I16, "", _RW
)
POSITION_ACCEL_FF = ObjectEntry(
    0x60FB, 5, "Position Control: acceleration feed forward", _I16, "", _RW
)
TARGET_VELOCITY = ObjectEntry(0x60FF, 0, "Target Velocity", _I32, "rpm", _RW)
MOTOR_TYPE = ObjectEntry(0x6402, 0, "Motor Type", _U16, "", _RW)
CONTINUOUS_CURRENT_LIMIT = ObjectEntry(
    0x6410, 1, "Motor: Continuous Current Limit", _U16, "mA", _RW
)
OUTPUT_CURRENT_LIMIT = ObjectEntry(0x6410, 2, "Motor: Output Current Limit", _U16, "mA", _RW)
POLE_PAIR_NUMBER = ObjectEntry(0x6410, 3, "Motor: Pole Pair Number", _U8, "", _RW)
MAX_SPEED_CURRENT_MODE = ObjectEntry(
    0x6410, 4, "Motor: Maximal Speed in Current Mode", _U16, "rpm", _RW
)
THERMAL_TIME_CONSTANT = ObjectEntry(
    0x6410, 5, "Motor: Thermal Time Constant Winding", _U16, "0.1 s", _RW
)
SUPPORTED_DRIVE_MODES = ObjectEntry(0x6502, 0, "Supported Drive Modes", _U32, "", _RO)

# fmt: off
_ENTRIES = (
    DEVICE_TYPE, ERROR_REGISTER, ERROR_HISTORY_COUNT, *ERROR_HISTORY, DEVICE_NAME,
    STORE_PARAMETERS, RESTORE_DEFAULTS, VENDOR_ID, PRODUCT_CODE, REVISION_NUMBER,
    IDENTITY_SERIAL_NUMBER, NODE_ID, CAN_BITRATE, RS232_BAUDRATE, SOFTWARE_VERSION,
    HARDWARE_VERSION, APPLICATION_NUMBER, APPLICATION_VERSION, BASE_VERSION, SERIAL_NUMBER,
    RS232_FRAME_TIMEOUT, MISC_CONFIGURATION, ENCODER_COUNTER, ENCODER_COUNTER_AT_INDEX,
    HALL_SENSOR_PATTERN, CURRENT_ACTUAL_AVERAGED, VELOCITY_ACTUAL_AVERAGED, CURRENT_SETTING,
    POSITION_SETTING, VELOCITY_SETTING, HOMING_CURRENT_THRESHOLD, FOLLOWING_ERROR_ACTUAL,
    ENCODER_PULSES, POSITION_SENSOR_TYPE, SENSOR_POLARITY, CONTROLWORD, STATUSWORD,
    MODES_OF_OPERATION, MODES_OF_OPERATION_DISPLAY, POSITION_DEMAND, POSITION_ACTUAL,
    VELOCITY_SENSOR_ACTUAL, VELOCITY_DEMAND, VELOCITY_ACTUAL, CURRENT_ACTUAL, TARGET_POSITION,
    VELOCITY_NOTATION_INDEX, CURRENT_P_GAIN, CURRENT_I_GAIN, SPEED_P_GAIN, SPEED_I_GAIN,
    POSITION_P_GAIN, POSITION_I_GAIN, POSITION_D_GAIN, POSITION_VELOCITY_FF, POSITION_ACCEL_FF,
    TARGET_VELOCITY, MOTOR_TYPE, CONTINUOUS_CURRENT_LIMIT, OUTPUT_CURRENT_LIMIT,
    POLE_PAIR_NUMBER, MAX_SPEED_CURRENT_MODE, THERMAL_TIME_CONSTANT, SUPPORTED_DRIVE_MODES,
)
# fmt: on


def _highest_subindex(index: int, name: str) -> ObjectEntry:
    """Sub-index 0 of a record: its highest sub-index (CiA 301), which clients may probe."""
    return ObjectEntry(index, 0, f"{name}: highest sub-index", _U8, "", _RO)


_RECORD_NAMES = {
    0x1010: "Store Parameters",
    0x1011: "Restore Default Parameters",
    0x1018: "Identity",
    0x2003: "Version",
    0x2210: "Sensor Configuration",
    0x60F6: "Current Control Parameters",
    0x60F9: "Speed Control Parameters",
    0x60FB: "Position Control Parameters",
    0x6410: "Motor Data",
}

OBJECTS: dict[tuple[int, int], ObjectEntry] = {
    (e.index, e.subindex): e
    for e in (*_ENTRIES, *(_highest_subindex(i, n) for i, n in _RECORD_NAMES.items()))
}
OBJECT_INDICES = frozenset(index for index, _ in OBJECTS)


# --- CiA-402 state machine words ------------------------------------------------------------


class Controlword(enum.IntEnum):
    """Controlword (0x6040) commands."""

    DISABLE_VOLTAGE = 0x0000
    QUICK_STOP = 0x0002
    SHUTDOWN = 0x0006
    SWITCH_ON = 0x0007  # also "disable operation" from operation enabled
    ENABLE_OPERATION = 0x000F
    FAULT_RESET = 0x0080  # acts on the rising edge of bit 7
    HALT = 0x0102


class StatuswordBit(enum.IntFlag):
    READY_TO_SWITCH_ON = 1 << 0
    SWITCHED_ON = 1 << 1
    OPERATION_ENABLED = 1 << 2
    FAULT = 1 << 3
    VOLTAGE_ENABLED = 1 << 4
    QUICK_STOP = 1 << 5
    SWITCH_ON_DISABLED = 1 << 6
    WARNING = 1 << 7
    OFFSET_CURRENT_MEASURED = 1 << 8
    REMOTE = 1 << 9
    TARGET_REACHED = 1 << 10
    INTERNAL_LIMIT_ACTIVE = 1 << 11
    REFRESH_POWER_STAGE = 1 << 14
    POSITION_REFERENCED = 1 << 15


class DriveState(enum.Enum):
    """Device states of the EPOS firmware spec (8.1.1); value = their example statusword."""

    START = 0x0000
    NOT_READY_TO_SWITCH_ON = 0x0100
    SWITCH_ON_DISABLED = 0x0140
    READY_TO_SWITCH_ON = 0x0121
    SWITCHED_ON = 0x0123
    REFRESH = 0x4123
    MEASURE_INIT = 0x4133
    OPERATION_ENABLED = 0x0137
    QUICK_STOP_ACTIVE = 0x0117
    FAULT_REACTION_ACTIVE_DISABLED = 0x010F
    FAULT_REACTION_ACTIVE_ENABLED = 0x011F
    FAULT = 0x0108
    UNKNOWN = -1  # a statusword matching no pattern


STATUSWORD_STATE_MASK = 0x417F  # bits 14, 8 and 6..0 decide the state
_STATES_BY_PATTERN = {s.value: s for s in DriveState if s is not DriveState.UNKNOWN}


def decode_statusword(statusword: int) -> DriveState:
    """The device state a statusword shows; UNKNOWN if it fits no pattern. Never raises."""
    return _STATES_BY_PATTERN.get(statusword & STATUSWORD_STATE_MASK, DriveState.UNKNOWN)


class OperationMode(enum.IntEnum):
    """Modes of operation (0x6060 / 0x6061)."""

    HOMING = 6
    PROFILE_VELOCITY = 3
    PROFILE_POSITION = 1
    POSITION = -1
    VELOCITY = -2
    CURRENT = -3
    DIAGNOSTIC = -4
    MASTER_ENCODER = -5
    STEP_DIRECTION = -6


class NmtCommand(enum.IntEnum):
    START_REMOTE_NODE = 1
    STOP_REMOTE_NODE = 2
    ENTER_PRE_OPERATIONAL = 128
    RESET_NODE = 129
    RESET_COMMUNICATION = 130
