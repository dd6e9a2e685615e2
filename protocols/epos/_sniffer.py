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
Chunk = tuple[T, str, float | None, bytes]  # (tag, "tx" or "rx", t_s, data)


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
            if len(data) == 1 and not self._tx and i + 6 <= count and data[0] not in _ACKS:
                taken = self._transaction(t_s, data, chunks, i, out)
                if taken:
                    i += taken
                    continue
            self._host_chunk(tag, t_s, data, out)
        return out

    def _transaction(
        self,
        t_s: float | None,
        opcode: bytes,
        chunks: Sequence[Chunk[T]],
        i: int,
        out: list[tuple[T, SniffedFrame]],
    ) -> int:
        """The fast path: a whole transaction after its ``opcode`` chunk, chunked as a host
        reads and writes it (ready-ack, the rest, end-ack and 0x00, ack, the response, ack,
        or that ack with the next opcode). The chunks it took, 0 if they have another shape
        (then nothing has changed)."""
        (_, d1, _, b1), (tag2, d2, t2, b2), (_, d3, t3, b3) = chunks[i : i + 3]
        (_, d4, _, b4), (tag5, d5, t5, b5), (_, d6, _, b6) = chunks[i + 3 : i + 6]
        if not (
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
            return 0
        frame, asked = self._request_frame(opcode + b2)
        if asked is None or not asked.expects_response:
            return 0
        out.append((tag2, SniffedFrame("tx", frame, asked, t2)))
        frame, response = self._response_frame(asked, b"\x00" + b5)
        out.append((tag5, SniffedFrame("rx", frame, response, t5)))
        if response is not None and response.ok:
            self._frame_timeout_written(asked)
        self._tx_t, self._rx_t, self._request, self._rx_expect = t_s, t3, None, None
        self._host_acks_due = len(b6) - 1  # 1: the last chunk is the ack and an opcode
        return 6 - self._host_acks_due  # that chunk is then taken again, for its opcode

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
            frame, request = self._request_frame(data)
            self._host_request(request)
            self._rx_expect, self._tx_t = _RxExpect.READY_ACK, t_s
            out.append((tag, SniffedFrame("tx", frame, request, t_s)))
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
                    frame, request = self._request_frame(bytes(tx))
                    self._host_request(request)
                    out.append((tag, SniffedFrame("tx", frame, request, t_s)))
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

    def _host_request(self, request: Request | None) -> None:
        """A whole request frame seen: the device's answer to it comes next."""
        self._request = request
        self._host_acks_due = 2 if request is not None and request.expects_response else 0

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
                    request = self._request
                    frame, response = self._response_frame(request, bytes(rx))
                    out.append((tag, SniffedFrame("rx", frame, response, t_s)))
                    if response is not None and response.ok:
                        self._frame_timeout_written(request)
                    self._rx_expect, self._request = None, None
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
