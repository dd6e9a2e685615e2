"""Serial taps: a pyserial-like port whose every chunk read or written goes into the log raw,
so ``replay --verify`` can decode the wire again.

A tap only appends each chunk, its time and its place on the line to a list, one flat list a
direction: it runs between the bytes of a handshake, where every microsecond is the line's.
The recorder takes the lists when it next writes (the loop writes its cycle's messages after
the exchange) and logs each direction's chunks as one message (``encode_chunks``): a few
messages per cycle instead of one per chunk, every byte and its time kept.
"""

from __future__ import annotations

import base64
import binascii
import itertools
import json
import re
from itertools import repeat
from operator import itemgetter, mul, sub
from typing import Any

import numpy as np

from twip_hil.clock import Clock
from twip_hil.record.messages import int_array
from twip_hil.record.schemas import schema_for_topic

# Each chunk's bytes, time on the clock and index on the line, one after the other; the
# columns sliced out of it.
Chunks = list[bytes | float | int]
_DATAS, _TIMES, _SEQS = slice(0, None, 3), slice(1, None, 3), slice(2, None, 3)


class TappedPort:
    """A pyserial-like port whose every non-empty chunk read or written is kept for the log.

    Reads go to ``/serial/<role>/rx``, stamped when the read is issued (the bytes were there
    then: the reads never block), writes to ``/serial/<role>/tx``, stamped when issued. Each
    chunk also gets its index on the line, counted over both directions, so the two topics
    interleave again in the order the host saw them, even on a simulated clock where every
    chunk of a cycle has the same time. Anything else passes through.
    """

    def __init__(self, port: Any, role: str, clock: Clock) -> None:
        self.__dict__.update(  # the tap's own attributes: its __setattr__ sets the port's
            _port=port,
            _now=clock.now,
            rx_topic=f"/serial/{role}/rx",
            tx_topic=f"/serial/{role}/tx",
            _rx=[],
            _tx=[],
            _next_seq=itertools.count().__next__,
        )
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
        if written != len(data) and written is not None:
            data = memoryview(data)[:written]  # what the port took
        if data:
            self._tx.extend((bytes(data), t, self._next_seq()))  # bytes: no copy of bytes
        return written

    def _logged_rx(self, data: bytes, t: float) -> bytes:
        if data:
            self._rx.extend((bytes(data), t, self._next_seq()))
        return data

    def take(self) -> list[tuple[str, Chunks]]:
        """(topic, chunks) for each direction with chunks kept since the last call, tx first.

        Safe against a concurrent read or write: each list is swapped out whole.
        """
        taken = []
        if self._tx:
            taken.append((self.tx_topic, self._tx))
            self.__dict__["_tx"] = []
        if self._rx:
            taken.append((self.rx_topic, self._rx))
            self.__dict__["_rx"] = []
        return taken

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


def encode_chunks(
    anchor_ns: int, anchor_s: float, topic: str, chunks: Chunks
) -> tuple[str, bytes, int]:
    """The /serial message of ``chunks`` on ``topic``, as a ``Batch`` row: (topic, the
    JSON, its log_time), times on the clock that the log anchors at ``anchor_s`` =
    ``anchor_ns`` since the epoch (``Recorder.log_time_ns``); the anchors first, for the
    ``partial`` a recorder binds them in (``Pending``).

    ``data`` is every chunk's bytes back to back (base64), so a reader that only wants the
    byte stream decodes one field; ``chunk_bytes``, ``chunk_offset_ns`` (from the message's
    log_time, the first chunk's) and ``chunk_seq`` (index on the line) cut it again. Built
    by hand: base64 and integers need no JSON escaping; the numbers a column at a time.
    """
    datas = chunks[_DATAS]
    # round((t - anchor_s) * 1e9) of each time, as Recorder.log_time_ns rounds it
    since = map(sub, chunks[_TIMES], repeat(anchor_s))
    clock_ns = list(map(round, map(mul, since, repeat(1e9))))
    first = clock_ns[0]
    data = b'{"data":"%b","chunk_bytes":%b,"chunk_offset_ns":%b,"chunk_seq":%b}' % (
        binascii.b2a_base64(b"".join(datas), newline=False),
        int_array(list(map(len, datas))),
        int_array(list(map(sub, clock_ns, repeat(first)))),
        int_array(chunks[_SEQS]),
    )
    return topic, data, max(1, anchor_ns + first)


Columns = tuple[np.ndarray, np.ndarray, np.ndarray, list[bytes]]  # seq, n-th, t ns, bytes
_NUMBER_LIMIT = 2**62  # an offset or an index beyond it is no tap's: the columns are int64


def decode_chunks(message: dict[str, Any], log_time_ns: int) -> list[tuple[int, int | None, bytes]]:
    """(time ns, index on the line or None, bytes) of each chunk of a /serial message.

    A message with ``data`` alone (a log written before chunks were batched) is one chunk.
    ValueError, KeyError or TypeError for a message that does not add up, or whose offsets
    or indexes are not integers as a tap writes them (below 2^62).
    """
    data = base64.b64decode(message["data"], validate=True)
    sizes = message.get("chunk_bytes")
    if sizes is None:
        return [(log_time_ns, None, data)]
    offsets, seqs = message["chunk_offset_ns"], message["chunk_seq"]
    if not (len(sizes) == len(offsets) == len(seqs)) or sum(sizes) != len(data):
        raise ValueError("chunk lists disagree with the data")
    if any(type(x) is not int or abs(x) >= _NUMBER_LIMIT for x in itertools.chain(offsets, seqs)):
        raise ValueError("a chunk's offset or index is no tap's")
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


def decode_topic_chunks(messages: list[tuple[int, int, bytes]]) -> Columns | None:
    """Every chunk of a /serial topic's (log_time ns, n-th message, data) as columns: its
    index on the line, its message's n-th, its time (ns) and bytes; None unless each message
    is as ``encode_chunks`` writes it and adds up.

    What ``json.loads`` and ``decode_chunks`` make of them, a topic at a time: a run logs
    ~10^5 of them, and a column at a time the work is in C, not in a loop a message.
    """
    matches = list(map(_BATCHED.fullmatch, map(itemgetter(2), messages)))
    if None in matches:
        return None
    if not matches:
        return chunk_columns([], [], [], [])
    b64s, sizes_s, offsets_s, seqs_s = zip(*map(re.Match.groups, matches), strict=True)
    counts = [s.count(b",") + 1 for s in sizes_s]
    if counts != [s.count(b",") + 1 for s in offsets_s] or counts != [
        s.count(b",") + 1 for s in seqs_s
    ]:
        return None
    try:
        datas = [binascii.a2b_base64(b, strict_mode=True) for b in b64s]
        sizes, offsets, seqs = (
            np.array(json.loads(b"[%b]" % b",".join(c)), dtype=np.int64)
            for c in (sizes_s, offsets_s, seqs_s)
        )
    except (ValueError, OverflowError):  # binascii.Error is one; a number JSON or int64 refuses
        return None
    if not len(sizes) == len(offsets) == len(seqs) == sum(counts):
        return None
    if len(sizes) and not -_NUMBER_LIMIT < offsets.min() <= offsets.max() < _NUMBER_LIMIT:
        return None
    if len(seqs) and seqs.max() >= _NUMBER_LIMIT:
        return None
    ends = np.cumsum(sizes)
    message_ends = ends[np.cumsum(counts) - 1]
    if not np.array_equal(message_ends, np.cumsum([len(d) for d in datas])):
        return None  # a message whose chunk sizes do not add up to its data
    data = b"".join(datas)
    chunks = list(map(data.__getitem__, map(slice, (ends - sizes).tolist(), ends.tolist())))
    times, nths = zip(*((t, n) for t, n, _ in messages), strict=True)
    t_ns = np.repeat(np.array(times, dtype=np.int64), counts) + offsets
    return seqs, np.repeat(np.array(nths, dtype=np.int64), counts), t_ns, chunks


def chunk_columns(
    seqs: list[int], nths: list[int], t_ns: list[int], chunks: list[bytes]
) -> Columns:
    """Columns of chunks given as lists."""
    int64 = np.int64
    return np.array(seqs, dtype=int64), np.array(nths, dtype=int64), np.array(t_ns, int64), chunks
