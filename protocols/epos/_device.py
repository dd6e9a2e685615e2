"""The device (slave) side of the handshake: acks, frames received, responses sent, as events
for the application that executes the requests.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from protocols.epos._frames import ACK, NAK, Frame, frame_length, parse_frame
from protocols.epos._messages import Request, Response, decode_request
from protocols.epos._objects import DEFAULT_FRAME_TIMEOUT_S
from protocols.errors import ProtocolStateError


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
