"""The host (master) side of one transaction: the request's bytes out, turn by turn, and the
outcome, a response or the way it failed.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from protocols.epos._frames import ACK, NAK, RESPONSE_OPCODE, Frame, frame_length, parse_frame
from protocols.epos._messages import NmtCommand, Request, Response, SendNMTService
from protocols.errors import ProtocolStateError

DEFAULT_TIMEOUT_S = 0.5  # host wait per handshake step (maxon's library and Avalon use 500 ms)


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

_RESETTING_NMT = frozenset({NmtCommand.RESET_NODE, NmtCommand.RESET_COMMUNICATION})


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

    ``frame``: the request's bytes if they are built already (``WriteFrame.with_value``, a
    setpoint), instead of ``request.encode()``; the answer is decoded against ``request``.
    """

    __slots__ = (
        "_frame",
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
        self,
        request: Request,
        *,
        timeout_s: float = DEFAULT_TIMEOUT_S,
        pipelined: bool = False,
        frame: bytes | None = None,
    ) -> None:
        self.request = request
        self._frame = frame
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
        frame = self.request.encode() if self._frame is None else self._frame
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
