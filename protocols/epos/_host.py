"""The host (master) side of one transaction: the request's bytes out, turn by turn, and the
outcome, a response or the way it failed.
"""

from __future__ import annotations

import enum
from binascii import crc_hqx
from dataclasses import dataclass

from protocols.epos._crc import words_crc
from protocols.epos._frames import ACK, NAK, RESPONSE_OPCODE, Frame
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
# The steps as module globals: the hot loop compares against them without attribute lookups.
_NOT_STARTED, _READY_ACK, _END_ACK = HostStep.NOT_STARTED, HostStep.READY_ACK, HostStep.END_ACK
_RESPONSE_OPCODE, _RESPONSE_FRAME = HostStep.RESPONSE_OPCODE, HostStep.RESPONSE_FRAME
_DONE = HostStep.DONE


def _crc(body: bytes) -> int:
    """The CRC a frame's last two bytes carry (low byte first)."""
    return body[-2] | body[-1] << 8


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
        "_responds",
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
        self._responds = request.expects_response
        self._frame = frame
        self.timeout_s = timeout_s
        self.pipelined = pipelined
        self.step = HostStep.NOT_STARTED
        self.outcome: Outcome | None = None
        self.deadline: float | None = None
        self.unused = b""
        self._rest = b""
        self._rx = b""  # a response frame's bytes after its opcode, while they come in pieces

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
            return frame + (b"O" if self._responds else b"")
        self._rest = frame[1:]
        return frame[:1]

    def receive_data(self, data: bytes, now: float) -> bytes:
        step = self.step
        # The usual turns, each in one chunk as the device sends it: the ready-ack, the
        # end-ack with the response opcode. The same as the bytes one by one below would do,
        # in a few steps (a whole response frame has its own path there).
        if step is _READY_ACK and data == b"O":
            self.step, self.deadline = _END_ACK, now + self.timeout_s
            return self._rest
        if step is _END_ACK and data == b"O\x00" and self._responds:
            self.step, self.deadline = _RESPONSE_FRAME, now + self.timeout_s
            return b"" if self.pipelined else b"O"
        if step is _DONE:
            self.unused += data
            return b""
        if step is _NOT_STARTED:
            raise ProtocolStateError("call start() first")
        out = b""
        pos, n = 0, len(data)
        while pos < n:
            if step is _RESPONSE_FRAME:
                rx = self._rx
                if not rx and n - pos >= 2 * data[pos] + 5:
                    # The usual case: the chunk holds the whole frame (the device sends it in
                    # one write, and a line delivers it in one read).
                    end = pos + 2 * data[pos] + 5
                    out += self._answer(data[pos:end])
                    pos = end
                    break
                # The frame in pieces: Len-1 first, then the rest it says.
                need = (2 * rx[0] + 5 if rx else 1) - len(rx)
                rx = self._rx = rx + data[pos : pos + need]
                pos += need
                if len(rx) == 2 * rx[0] + 5:
                    out += self._answer(rx)
                    break
                continue
            byte = data[pos]
            pos += 1
            if step is _RESPONSE_OPCODE:
                if byte != RESPONSE_OPCODE:
                    self._finish(UnexpectedByte(step, byte))
                    break
                if not self.pipelined:
                    out += b"O"
                step = self.step = _RESPONSE_FRAME
                self.deadline = now + self.timeout_s
            elif byte == ACK:
                if step is _READY_ACK:
                    out += self._rest
                    step = self.step = _END_ACK
                    self.deadline = now + self.timeout_s
                elif self._responds:
                    step = self.step = _RESPONSE_OPCODE
                    self.deadline = now + self.timeout_s
                else:
                    self._finish(Acknowledged())
                    break
            else:
                self._finish(
                    (NegativeReadyAck() if step is _READY_ACK else FrameRejected())
                    if byte == NAK
                    else UnexpectedByte(step, byte)
                )
                break
        if self.step is _DONE:
            if pos < n:
                self.unused += data[pos:]
        elif self.deadline is not None and now >= self.deadline:
            request = self.request
            no_end_ack_expected = (
                step is _END_ACK
                and isinstance(request, SendNMTService)
                and request.command in _RESETTING_NMT
            )
            self._finish(Acknowledged(False) if no_end_ack_expected else Timeout(step))
        return out

    def _answer(self, body: bytes) -> bytes:
        """Settle on a whole response frame, ``body`` its bytes after the opcode (Len-1, data,
        CRC); the host's end-ack: 'O' if its CRC is good, else 'F'. The CRC residue, whose
        leading 0x00 opcode leaves an XMODEM CRC at 0, is taken over ``body`` alone."""
        data = bytes(body[1:-2])
        if words_crc(body[1:], crc_hqx(body[:1], 0)) == 0:
            response = self.request.decode_data(data)
            self._finish(
                response or MalformedResponse(Frame(RESPONSE_OPCODE, data, _crc(body), True))
            )
            return b"O"
        self._finish(BadResponseCrc(Frame(RESPONSE_OPCODE, data, _crc(body), False)))
        return b"F"

    def _finish(self, outcome: Outcome) -> None:
        self.outcome = outcome
        self.step = HostStep.DONE
        self.deadline = None
