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
import itertools
from collections.abc import Callable, Iterator
from typing import Any

from twip_hil.clock import Clock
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


def encode_chunks(chunks: list[Chunk], log_time_ns: Callable[[float], int]) -> tuple[int, bytes]:
    """One /serial message of ``chunks``: (its log_time, the JSON).

    ``data`` is every chunk's bytes back to back (base64), so a reader that only wants the
    byte stream decodes one field; ``chunk_bytes``, ``chunk_offset_ns`` (from the message's
    log_time, the first chunk's) and ``chunk_seq`` (index on the line) cut it again. Built
    by hand: base64 and integers need no JSON escaping.
    """
    first_ns = log_time_ns(chunks[0][1])
    sizes = ",".join([str(len(data)) for data, _, _ in chunks])
    offsets = ",".join([str(log_time_ns(t) - first_ns) for _, t, _ in chunks])
    seqs = ",".join([str(seq) for _, _, seq in chunks])
    data = base64.b64encode(b"".join([data for data, _, _ in chunks]))
    return first_ns, b'{"data":"%b","chunk_bytes":[%b],"chunk_offset_ns":[%b],"chunk_seq":[%b]}' % (
        data,
        sizes.encode(),
        offsets.encode(),
        seqs.encode(),
    )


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
