"""Serial taps: a pyserial-like port whose every chunk read or written goes into the log raw,
so ``replay --verify`` can decode the wire again.

A tap only appends each chunk, its time and its place on the line to a list: it runs between
the bytes of a handshake, where every microsecond is the line's. The recorder takes the lists
when it next writes (the loop writes its cycle's messages after the exchange) and logs each
direction's chunks as one message (``encode_chunks``): a few messages per cycle instead of
one per chunk, every byte and its time kept.
"""

from __future__ import annotations

import base64
import binascii
import itertools
import json
import re
from collections.abc import Iterable, Iterator
from itertools import repeat
from operator import add, itemgetter
from typing import Any

from twip_hil.clock import Clock
from twip_hil.record.messages import int_array
from twip_hil.record.schemas import schema_for_topic

Chunk = tuple[bytes, float, int]  # (bytes, time on the clock, index on the line)


class TappedPort:
    """A pyserial-like port whose every non-empty chunk read or written is kept for the log.

    Reads go to ``/serial/<role>/rx``, stamped when the read is issued (the bytes were there
    then: the reads never block), writes to ``/serial/<role>/tx``, stamped when issued. Each
    chunk also gets its index on the line, counted over both directions, so the two topics
    interleave again in the order the host saw them, even on a simulated clock where every
    chunk of a cycle has the same time. Anything else passes through.
    """

    def __init__(self, port: Any, role: str, clock: Clock) -> None:
        object.__setattr__(self, "_port", port)
        object.__setattr__(self, "_now", clock.now)
        object.__setattr__(self, "rx_topic", f"/serial/{role}/rx")
        object.__setattr__(self, "tx_topic", f"/serial/{role}/tx")
        object.__setattr__(self, "_rx", [])
        object.__setattr__(self, "_tx", [])
        object.__setattr__(self, "_next_seq", itertools.count().__next__)
        schema_for_topic(self.rx_topic)  # reject a bad role now, not on the first byte

    def read(self, size: int = 1) -> bytes:
        t = self._now()
        return self._logged_rx(self._port.read(size), t)

    def read_until(self, expected: bytes = b"\n", size: int | None = None) -> bytes:
        t = self._now()
        return self._logged_rx(self._port.read_until(expected, size), t)

    def readline(self, size: int = -1) -> bytes:
        t = self._now()
        return self._logged_rx(self._port.readline(size), t)

    def write(self, data: bytes) -> int | None:
        t = self._now()
        written = self._port.write(data)
        if type(data) is bytes and (written is None or written == len(data)):
            chunk = data  # the usual case: no copy
        else:
            chunk = bytes(data if written is None else memoryview(data)[:written])
        if chunk:
            self._tx.append((chunk, t, self._next_seq()))
        return written

    def _logged_rx(self, data: bytes, t: float) -> bytes:
        if data:
            self._rx.append((bytes(data), t, self._next_seq()))
        return data

    def take(self) -> Iterator[tuple[str, list[Chunk]]]:
        """(topic, chunks) for each direction with chunks kept since the last call.

        Safe against a concurrent read or write: each list is swapped out whole.
        """
        for topic, name in ((self.tx_topic, "_tx"), (self.rx_topic, "_rx")):
            chunks = getattr(self, name)
            if chunks:
                object.__setattr__(self, name, [])
                yield topic, chunks

    @property
    def pending(self) -> bool:
        return bool(self._rx or self._tx)

    @property
    def in_waiting(self) -> int:
        return self._port.in_waiting

    def fileno(self) -> int:
        return self._port.fileno()

    def reset_input_buffer(self) -> None:
        self._port.reset_input_buffer()

    def close(self) -> None:
        self._port.close()

    def __enter__(self) -> TappedPort:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __getattr__(self, name: str) -> Any:
        return getattr(self._port, name)

    def __setattr__(self, name: str, value: Any) -> None:
        setattr(self._port, name, value)


def encode_chunks(chunks: list[Chunk], anchor_ns: int, anchor_s: float) -> tuple[int, bytes]:
    """One /serial message of ``chunks``: (its log_time, the JSON), times on the clock that
    the log anchors at ``anchor_s`` = ``anchor_ns`` since the epoch (``Recorder.log_time_ns``).

    ``data`` is every chunk's bytes back to back (base64), so a reader that only wants the
    byte stream decodes one field; ``chunk_bytes``, ``chunk_offset_ns`` (from the message's
    log_time, the first chunk's) and ``chunk_seq`` (index on the line) cut it again. Built
    by hand: base64 and integers need no JSON escaping.
    """
    datas, times, seqs = zip(*chunks, strict=True)
    first = round((times[0] - anchor_s) * 1e9)
    offsets = [round((t - anchor_s) * 1e9) - first for t in times]
    data = b'{"data":"%b","chunk_bytes":%b,"chunk_offset_ns":%b,"chunk_seq":%b}' % (
        binascii.b2a_base64(b"".join(datas), newline=False),
        int_array(list(map(len, datas))),
        int_array(offsets),
        int_array(seqs),
    )
    return max(1, anchor_ns + first), data


def decode_chunks(message: dict[str, Any], log_time_ns: int) -> list[tuple[int, int | None, bytes]]:
    """(time ns, index on the line or None, bytes) of each chunk of a /serial message.

    A message with ``data`` alone (a log written before chunks were batched) is one chunk.
    ValueError, KeyError or TypeError for a message that does not add up.
    """
    data = base64.b64decode(message["data"], validate=True)
    sizes = message.get("chunk_bytes")
    if sizes is None:
        return [(log_time_ns, None, data)]
    offsets, seqs = message["chunk_offset_ns"], message["chunk_seq"]
    if not (len(sizes) == len(offsets) == len(seqs)) or sum(sizes) != len(data):
        raise ValueError("chunk lists disagree with the data")
    ends = itertools.accumulate(sizes)
    return [
        (log_time_ns + offset, seq, data[end - size : end])
        for size, offset, seq, end in zip(sizes, offsets, seqs, ends, strict=True)
    ]


# A /serial message laid out as encode_chunks writes it. The lists' numbers are read as
# JSON, and the base64 strictly, as json.loads and decode_chunks would read them.
_BATCHED = re.compile(
    rb'\{"data":"([A-Za-z0-9+/=]*)","chunk_bytes":\[([0-9,]*)\],"chunk_offset_ns":\[([0-9,-]*)\],'
    rb'"chunk_seq":\[([0-9,]*)\]\}'
)


def decode_topic_chunks(
    messages: list[tuple[int, int, bytes]], direction: str
) -> list[tuple[int, int, str, int, bytes]] | None:
    """(index on the line, n-th message, direction, t ns, bytes) of every chunk of a /serial
    topic's messages, or None unless each is as ``encode_chunks`` writes it and adds up.

    What ``json.loads`` and ``decode_chunks`` make of them, a topic at a time: a run logs
    ~10^5 of them, and a column at a time the work is in C, not in a loop a message.
    """
    matches = list(map(_BATCHED.fullmatch, map(itemgetter(2), messages)))
    if None in matches:
        return None
    if not matches:
        return []
    b64s, sizes_s, offsets_s, seqs_s = zip(*map(re.Match.groups, matches), strict=True)
    counts = [s.count(b",") + 1 for s in sizes_s]
    if counts != [s.count(b",") + 1 for s in offsets_s] or counts != [
        s.count(b",") + 1 for s in seqs_s
    ]:
        return None
    try:
        datas = [binascii.a2b_base64(b, strict_mode=True) for b in b64s]
        sizes, offsets, seqs = (
            json.loads(b"[%b]" % b",".join(c)) for c in (sizes_s, offsets_s, seqs_s)
        )
    except ValueError:  # binascii.Error is one; an empty list or a number JSON refuses
        return None
    if not len(sizes) == len(offsets) == len(seqs) == sum(counts):
        return None
    ends = list(itertools.accumulate(sizes))
    message_ends = [ends[k - 1] for k in itertools.accumulate(counts)]
    if message_ends != list(itertools.accumulate(map(len, datas))):
        return None  # a message whose chunk sizes do not add up to its data
    data = b"".join(datas)
    chunks = map(data.__getitem__, map(slice, [0, *ends[:-1]], ends))
    t_ns = map(add, _each_chunk(map(itemgetter(0), messages), counts), offsets)
    n = _each_chunk(map(itemgetter(1), messages), counts)
    return list(zip(seqs, n, repeat(direction), t_ns, chunks, strict=False))  # repeat: endless


def _each_chunk(values: Iterable[int], counts: list[int]) -> Iterator[int]:
    """Each message's value once for each of its chunks."""
    return itertools.chain.from_iterable(map(repeat, values, counts))
