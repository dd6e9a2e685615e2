"""Passive decoding of recorded traffic: both directions of a line, as a logger saw them,
back into the requests and responses they carried.
"""

from __future__ import annotations

import enum
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import TypeVar

from protocols.epos._frames import ACK, NAK, RESPONSE_OPCODE, Frame, frame_length, parse_frame
from protocols.epos._messages import Request, Response, WriteObject, decode_request
from protocols.epos._objects import DEFAULT_FRAME_TIMEOUT_S, RS232_FRAME_TIMEOUT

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
