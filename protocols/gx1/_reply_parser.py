"""Host role: the device's byte stream, in any chunks, to replies."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

from protocols.gx1._command_parser import CommandParser
from protocols.gx1._commands import LEGACY_EEPROM, REPLY_LENGTH, C, Command
from protocols.gx1._decode import COMMAND_BY_BYTE, DECODERS, Decoder, PerCount
from protocols.gx1._replies import Reply
from protocols.gx1._requests import (
    ComputeHardIron,
    InitHardIron,
    Poll,
    ReadEeprom,
    RemoveTare,
    SetContinuous,
    Tare,
    WriteEeprom,
)
from protocols.gx1._scaling import DEFAULT_GAINS, GainScales


@dataclass(frozen=True, slots=True)
class _Expected:
    command: Command
    address: int | None = None


class ReplyParser:
    """Host role: device bytes, in any chunks, to replies.

    Tell it what to expect: ``expect(command)`` per polled command sent (a FIFO), and
    ``stream(command)`` while continuous mode runs; or hand it every chunk the host sends
    with ``sent(data)`` and it works that out itself. Frames are found by header byte,
    length and checksum. At each position it tries the stream's command, the awaited
    replies and a continuous-mode ack; a frame that does not check is counted in
    ``bad_checksums`` and the parser moves on one byte; bytes that start no frame are
    counted in ``skipped_bytes``. A checksummed reply that arrives while earlier awaited
    ones did not counts those as ``missed_replies``. A legacy 0x08/0x09 reply (a bare word)
    is taken only when it heads the FIFO and no checksummed frame starts at that position.
    After the stream stops or changes, frames of the old stream are still recognised until
    another reply arrives. Never raises.
    """

    def __init__(self, gains: GainScales = DEFAULT_GAINS) -> None:
        self._buf = bytearray()
        self._scale = PerCount(gains)
        self._expected: deque[_Expected] = deque()
        self._streaming: Command | None = None
        self._draining: Command | None = None
        self._sent = CommandParser()
        self._headers: dict[int, int] = {}
        self._single: int | None = None
        self._stream_only: int | None = None  # the streamed header, if no awaited reply has it
        self._stream_decoder: Decoder | None = None
        self.bad_checksums = 0
        self.skipped_bytes = 0
        self.missed_replies = 0
        self._refresh()

    @property
    def gains(self) -> GainScales:
        return self._scale.gains

    @gains.setter
    def gains(self, gains: GainScales) -> None:
        self._scale = PerCount(gains)

    @property
    def streaming(self) -> Command | None:
        return self._streaming

    @property
    def pending(self) -> int:
        """Replies awaited."""
        return len(self._expected)

    def expect(self, command: Command | int, *, address: int | None = None) -> None:
        """Await one reply to ``command`` (after those already awaited)."""
        command = Command(command)
        if REPLY_LENGTH[command]:
            self._expected.append(_Expected(command, address))
            self._refresh()

    def stream(self, command: Command | int | None) -> None:
        """Continuous mode now streams ``command`` (None: stopped)."""
        new = None if not command else Command(command)
        if new != self._streaming:
            self._draining = self._streaming
            self._streaming = new
            self._refresh()

    def clear_expected(self) -> None:
        """Forget the awaited replies (call it when a reply timed out)."""
        self._expected.clear()
        self._refresh()

    def sent(self, data: bytes | bytearray) -> None:
        """Register the replies that the host bytes ``data`` will provoke."""
        for event in self._sent.feed(data):
            match event:
                case SetContinuous(streamed):
                    if streamed:
                        self.expect(C.CONTINUOUS)
                    self.stream(streamed or None)
                case ReadEeprom(address, legacy):
                    self.expect(C.READ_EEPROM_LEGACY if legacy else C.READ_EEPROM, address=address)
                case WriteEeprom(address, _, legacy):
                    self.expect(
                        C.WRITE_EEPROM_LEGACY if legacy else C.WRITE_EEPROM, address=address
                    )
                case Poll(command):
                    self.expect(command)
                case Tare():
                    self.expect(C.TARE)
                case RemoveTare():
                    self.expect(C.REMOVE_TARE)
                case InitHardIron():
                    self.expect(C.INIT_HARD_IRON)
                case ComputeHardIron():
                    self.expect(C.COMPUTE_HARD_IRON)

    def _refresh(self) -> None:
        """Recompute the headers acceptable now: header byte -> reply length."""
        headers: dict[int, int] = {}
        head = self._expected[0] if self._expected else None
        if head is None or head.command not in LEGACY_EEPROM:
            headers[C.CONTINUOUS] = REPLY_LENGTH[C.CONTINUOUS]
            for e in self._expected:
                if e.command not in LEGACY_EEPROM:
                    headers[e.command] = REPLY_LENGTH[e.command]
        for c in (self._draining, self._streaming):
            if c is not None:
                headers[c] = REPLY_LENGTH[c]
        self._headers = headers
        self._single = next(iter(headers)) if len(headers) == 1 else None
        awaited = {e.command for e in self._expected}
        streamed = self._streaming
        self._stream_only = streamed if streamed is not None and streamed not in awaited else None
        self._stream_decoder = None if streamed is None else DECODERS[streamed]

    def feed(self, data: bytes | bytearray) -> list[Reply]:
        buf = self._buf
        buf += data
        replies: list[Reply] = []
        pos, n = 0, len(buf)
        while pos < n:
            headers = self._headers
            b = buf[pos]
            length = headers.get(b)
            if length is not None:
                if pos + length > n:
                    break  # wait for the rest of this candidate
                reply = self._decode(b, buf, pos)
                if reply is not None:
                    replies.append(reply)
                    pos += length
                    continue
                self.bad_checksums += 1
            expected = self._expected
            if expected and expected[0].command in LEGACY_EEPROM:
                if pos + 2 > n:
                    break
                head = expected.popleft()
                replies.append(DECODERS[head.command](buf, pos, self._scale, head.address))
                self._draining = None
                self._refresh()
                pos += 2
                continue
            if self._single is not None and length is None:
                nxt = buf.find(self._single, pos + 1)
                nxt = n if nxt < 0 else nxt
            else:
                nxt = pos + 1
            self.skipped_bytes += nxt - pos
            pos = nxt
        del buf[:pos]
        return replies

    def _decode(self, header: int, buf: bytearray, pos: int) -> Reply | None:
        """Decode a candidate frame; settle the FIFO and the draining stream if it checks."""
        if header == self._stream_only:  # the hot path: a frame of the stream
            return self._stream_decoder(buf, pos, self._scale, None)
        expected = self._expected
        for i, e in enumerate(expected):
            if e.command == header:
                reply = DECODERS[e.command](buf, pos, self._scale, e.address)
                if reply is None:
                    return None
                for _ in range(i):
                    expected.popleft()
                self.missed_replies += i
                expected.popleft()
                self._draining = None
                self._refresh()
                return reply
        reply = DECODERS[COMMAND_BY_BYTE[header]](buf, pos, self._scale, None)
        if reply is not None and header != self._streaming and header != self._draining:
            self._draining = None  # an unsolicited continuous ack
            self._refresh()
        return reply
