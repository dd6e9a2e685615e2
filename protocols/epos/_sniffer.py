"""Passive decoding of recorded traffic: both directions of a line, as a logger saw them,
back into the requests and responses they carried.
"""

from __future__ import annotations

import enum
from collections.abc import Iterable, Sequence
from typing import NamedTuple, TypeVar

from protocols.epos._frames import ACK, NAK, RESPONSE_OPCODE, Frame, frame_length, parse_frame
from protocols.epos._messages import Request, Response, WriteObject, decode_request
from protocols.epos._objects import DEFAULT_FRAME_TIMEOUT_S, RS232_FRAME_TIMEOUT

_ACKS = frozenset({ACK, NAK})
T = TypeVar("T")  # what a caller tags each chunk with
Chunk = tuple[T, str, float | None, bytes]  # (tag, "tx" or "rx", t_s, data)
# What a host writes last in a transaction: the response's end-ack, alone or with one more byte
# (the next request's opcode).
_LAST_TX = frozenset({b"O", *(bytes((ACK, byte)) for byte in range(256))})


class SniffedFrame(NamedTuple):
    """A request (``direction`` "tx", host to device) or response ("rx") seen on the line.

    ``message`` is the decoded request or response, None when the CRC is bad or the layout
    does not fit; ``t_s`` is the time given with the chunk that completed it. A named tuple,
    as a line at 100 Hz makes 24,000 of them a minute: a third of a frozen dataclass's cost.
    """

    direction: str
    frame: Frame
    message: Request | Response | None
    t_s: float | None

    @property
    def crc_ok(self) -> bool:
        return self.frame.crc_ok


_new_tuple = tuple.__new__  # builds a SniffedFrame without NamedTuple's Python-level __new__


class _RequestEntry(NamedTuple):
    """A request frame's bytes, decoded once: what the line's later copies of it need."""

    frame: Frame
    request: Request | None  # None: bad CRC
    expects_response: bool
    sets_timeout_s: float | None  # a write of this drive's RS232 frame timeout: the new value
    responses: dict[bytes, _ResponseEntry]  # responses decoded as answers to its type


class _ResponseEntry(NamedTuple):
    """A response frame's bytes after its opcode, decoded once against a request type."""

    frame: Frame
    response: Response | None
    ok: bool


class _RxExpect(enum.Enum):
    READY_ACK = "ready-ack"
    END_ACK = "end-ack"
    OPCODE = "response opcode"
    FRAME = "response frame"


class Sniffer:
    """Decodes both directions of an EPOS line from the two byte streams, fed in time order.

    The host stream is ``opcode frame [ack ack]``; acks are never opcodes, so they tell the
    host's response acks from its next request even when a host pipelines. The device stream
    is ``ready-ack end-ack [0x00 frame]``, decoded against the request it answers. With times
    given, a partial frame older than ``frame_timeout_s`` is dropped, as the device would; an
    acknowledged write of the RS232 frame timeout (0x2005, node 0) sets it from then on, as
    it does the drive's. Never raises; bytes that fit nowhere are counted in ``skipped_tx`` /
    ``skipped_rx``, partial frames dropped as too old in ``stale_drops``.

    ``feed`` takes a whole recorded line at once (a log holds ~10^5 chunks a line): a
    transaction chunked as a host's reads and writes chunk it is taken in one step, a chunk
    that holds just a whole frame in one slice, and a frame seen before is not parsed again;
    anything else goes byte by byte, with the same result. ``feed_tx`` / ``feed_rx`` are one
    chunk of it.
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
        self._request: _RequestEntry | None = None  # the request the device is answering
        self._rx_expect: _RxExpect | None = None
        self._rx = bytearray()  # partial response frame
        self._rx_t: float | None = None
        self._requests: dict[bytes, _RequestEntry] = {}
        self._responses: dict[type, dict[bytes, _ResponseEntry]] = {}

    def feed_tx(self, data: bytes, t_s: float | None = None) -> list[SniffedFrame]:
        """Host bytes: the frames they complete."""
        return [frame for _, frame in self.feed(((None, "tx", t_s, data),))]

    def feed_rx(self, data: bytes, t_s: float | None = None) -> list[SniffedFrame]:
        """Device bytes: the frames they complete."""
        return [frame for _, frame in self.feed(((None, "rx", t_s, data),))]

    def feed(self, chunks: Iterable[Chunk[T]]) -> list[tuple[T, SniffedFrame]]:
        """``(tag, "tx" or "rx", t_s, data)`` chunks in line order: each frame they complete,
        with the tag of the chunk that completed it."""
        out: list[tuple[T, SniffedFrame]] = []
        chunks = chunks if isinstance(chunks, Sequence) else list(chunks)
        count, i = len(chunks), 0
        while i < count:
            tag, direction, t_s, data = chunks[i]
            i += 1
            if direction != "tx":
                self._device_chunk(tag, t_s, data, out)
                continue
            if len(data) == 2 and self._host_acks_due == 1 and not self._tx and data[0] == ACK:
                # a response's end-ack written with the next request's opcode
                self._host_acks_due, data = 0, data[1:]
            if len(data) == 1 and not self._tx and data[0] not in _ACKS:
                went_on = self._transactions(t_s, data, chunks, i - 1, out)
                if went_on != i - 1:
                    i = went_on
                    continue
            self._host_chunk(tag, t_s, data, out)
        return out

    def _transactions(
        self,
        t_s: float | None,
        opcode: bytes,
        chunks: Sequence[Chunk[T]],
        i: int,
        out: list[tuple[T, SniffedFrame]],
    ) -> int:
        """The fast path: whole transactions one after another, from the ``opcode`` (at
        ``t_s``) of chunk ``i``, each chunked as a host reads and writes it (opcode, ready-ack,
        the rest, end-ack and 0x00, ack, the response, ack or that ack with the next opcode).
        The chunk to go on from: ``i`` if the first has another shape (then nothing changed),
        else the one after the last ack, or the last ack's own when an opcode came with it and
        starts no whole transaction (the host's ack then counted, the opcode still to take)."""
        requests, timeout_s, count = self._requests, self.frame_timeout_s, len(chunks)
        while i + 7 <= count:
            (
                (_, d1, _, b1),
                (tag2, d2, t2, b2),
                (_, d3, t3, b3),
                (_, d4, _, b4),
                (tag5, d5, t5, b5),
                (_, d6, t6, b6),
            ) = chunks[i + 1 : i + 7]
            if (
                b1 != b"O"
                or b3 != b"O\x00"
                or b4 != b"O"
                or b6 not in _LAST_TX
                or d1 != "rx"
                or d2 != "tx"
                or d3 != "rx"
                or d4 != "tx"
                or d5 != "rx"
                or d6 != "tx"
                or (t_s is not None and t2 is not None and t2 - t_s > timeout_s)
                or (t3 is not None and t5 is not None and t5 - t3 > timeout_s)
            ):
                break
            raw = opcode + b2  # a frame seen before was whole; else its length is checked
            asked = requests.get(raw) or (_whole_rest(b2) and self._new_request(raw))
            if not asked or not asked.expects_response:
                break
            answer = asked.responses.get(b5) or (_whole_rest(b5) and self._new_response(asked, b5))
            if not answer:
                break
            out.append((tag2, _new_tuple(SniffedFrame, ("tx", asked.frame, asked.request, t2))))
            out.append((tag5, _new_tuple(SniffedFrame, ("rx", answer.frame, answer.response, t5))))
            if answer.ok and asked.sets_timeout_s:
                self.frame_timeout_s = timeout_s = asked.sets_timeout_s
            self._tx_t, self._rx_t, self._request, self._rx_expect = t_s, t3, None, None
            if len(b6) == 1:
                self._host_acks_due = 0
                return i + 7
            self._host_acks_due = 1  # the ack is counted once chunk i + 6 is taken again
            i, t_s, opcode = i + 6, t6, b6[1:]
            if opcode[0] in _ACKS:
                break
        return i

    def _host_chunk(
        self, tag: T, t_s: float | None, data: bytes, out: list[tuple[T, SniffedFrame]]
    ) -> None:
        """Host bytes: request frames, each opcode starting a transaction, acks of responses."""
        tx = self._tx
        if tx and self._stale(self._tx_t, t_s):
            tx.clear()
        n = len(data)
        if not tx and n >= 6 and data[0] not in _ACKS and n == frame_length(data[1]):
            # the fast path: just a whole request frame
            self._host_request(tag, t_s, bytes(data), out)
            self._rx_expect, self._tx_t = _RxExpect.READY_ACK, t_s
            return
        pos = 0
        while pos < n:
            if tx:
                # The rest of the frame in one slice: a frame's bytes are never acks.
                have = len(tx)
                total = frame_length(tx[1] if have >= 2 else data[pos])
                tx += data[pos : pos + total - have]
                pos += total - have
                if len(tx) == total:
                    self._host_request(tag, t_s, bytes(tx), out)
                    tx.clear()
                continue
            byte = data[pos]
            pos += 1
            if byte not in _ACKS:  # an opcode: a new transaction
                tx.append(byte)
                self._tx_t, self._host_acks_due = t_s, 0
                self._request, self._rx_expect = None, _RxExpect.READY_ACK
            elif self._host_acks_due:
                self._host_acks_due = 0 if byte == NAK else self._host_acks_due - 1
            else:
                self.skipped_tx += 1

    def _host_request(
        self, tag: T, t_s: float | None, raw: bytes, out: list[tuple[T, SniffedFrame]]
    ) -> None:
        """A whole request frame seen: the device's answer to it comes next."""
        asked = self._requests.get(raw) or self._new_request(raw)
        out.append((tag, _new_tuple(SniffedFrame, ("tx", asked.frame, asked.request, t_s))))
        self._request = asked
        self._host_acks_due = 2 if asked.expects_response else 0

    def _device_chunk(
        self, tag: T, t_s: float | None, data: bytes, out: list[tuple[T, SniffedFrame]]
    ) -> None:
        """Device bytes: acks of the request, then its response frame."""
        if self._rx_expect is _RxExpect.FRAME and self._stale(self._rx_t, t_s):
            self._rx_expect = None
        rx, pos, n = self._rx, 0, len(data)
        while pos < n:
            expect = self._rx_expect
            if expect is _RxExpect.FRAME:
                have = len(rx)
                total = frame_length(rx[1] if have >= 2 else data[pos])
                rx += data[pos : pos + total - have]
                pos += total - have
                if len(rx) == total:
                    self._device_response(tag, t_s, bytes(rx[1:]), out)
                continue
            byte = data[pos]
            pos += 1
            if expect is _RxExpect.OPCODE and byte == RESPONSE_OPCODE:
                rx[:] = data[pos - 1 : pos]
                self._rx_t, self._rx_expect = t_s, _RxExpect.FRAME
            elif byte in _ACKS and expect in (_RxExpect.READY_ACK, _RxExpect.END_ACK):
                self._device_ack(expect, byte)
            else:
                self.skipped_rx += 1

    def _device_response(
        self, tag: T, t_s: float | None, rest: bytes, out: list[tuple[T, SniffedFrame]]
    ) -> None:
        """A whole response frame seen (``rest``: after its opcode), as an answer to the
        request in hand, if any."""
        asked = self._request
        if asked is None:
            answer = self._new_response(None, rest)
        else:
            answer = asked.responses.get(rest) or self._new_response(asked, rest)
        out.append((tag, _new_tuple(SniffedFrame, ("rx", answer.frame, answer.response, t_s))))
        if answer.ok and asked is not None and asked.sets_timeout_s:
            self.frame_timeout_s = asked.sets_timeout_s
        self._rx_expect, self._request = None, None

    def _device_ack(self, expect: _RxExpect, byte: int) -> None:
        """The device's ready-ack or end-ack: 'F' to the first ends the transaction, 'O' to
        the second announces a response if the request has one."""
        if expect is _RxExpect.READY_ACK:
            self._rx_expect = _RxExpect.END_ACK
            if byte == NAK:
                self._rx_expect = None
                if len(self._tx) == 1:
                    self._tx.clear()  # the host will not send the rest of this frame
        elif byte == ACK and self._request is not None and self._request.expects_response:
            self._rx_expect = _RxExpect.OPCODE
        else:
            self._rx_expect, self._host_acks_due = None, 0

    def _stale(self, started_t: float | None, t_s: float | None) -> bool:
        stale = started_t is not None and t_s is not None and t_s - started_t > self.frame_timeout_s
        self.stale_drops += stale
        return stale

    def _new_request(self, raw: bytes) -> _RequestEntry:
        """A request frame not seen before (or no longer cached), parsed and decoded."""
        frame = parse_frame(raw)
        assert frame is not None  # the length was checked
        request = decode_request(frame) if frame.crc_ok else None
        if len(self._requests) >= self.CACHE_FRAMES:
            self._requests.clear()
        entry = self._requests[raw] = _RequestEntry(
            frame,
            request,
            request is not None and request.expects_response,
            _timeout_written_s(request),
            self._responses.setdefault(type(request), {}),
        )
        return entry

    def _new_response(self, asked: _RequestEntry | None, rest: bytes) -> _ResponseEntry:
        """A response frame not seen before as an answer to ``asked``'s type, decoded so."""
        frame = parse_frame(bytes((RESPONSE_OPCODE,)) + rest)
        assert frame is not None  # the length was checked
        request = asked.request if asked is not None else None
        response = request.decode_response(frame) if frame.crc_ok and request else None
        entry = _ResponseEntry(frame, response, response is not None and response.ok)
        if asked is not None:
            if len(asked.responses) >= self.CACHE_FRAMES:
                asked.responses.clear()
            asked.responses[rest] = entry
        return entry


def _whole_rest(rest: bytes) -> bool:
    """Whether ``rest``, a frame after its opcode, is as long as its Len-1 byte says."""
    return bool(rest) and len(rest) == 2 * rest[0] + 5


def _timeout_written_s(request: Request | None) -> float | None:
    """The RS232 frame timeout a request writes to the drive it reaches directly, if it does."""
    if (
        isinstance(request, WriteObject)
        and request.node_id == 0
        and request.index == RS232_FRAME_TIMEOUT.index
        and request.subindex == RS232_FRAME_TIMEOUT.subindex
    ):
        ms = RS232_FRAME_TIMEOUT.dtype.decode_written(request.data)
        if ms:
            return ms / 1000.0
    return None
