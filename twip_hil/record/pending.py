"""What the recorder keeps between writes: the taps' chunks and the loop's held batches.

A held batch (``Recorder.hold``) is a cycle's messages, not yet encoded, with the taps'
chunks taken when it was held: both are encoded only when written, in the next exchange's
silence on the wire. ``drain`` turns everything kept into one ``Batch`` in the order the
file must have it: each held batch's chunks, then its messages; then the chunks since.
"""

from __future__ import annotations

from functools import partial
from itertools import chain, repeat, starmap
from operator import itemgetter
from typing import Any

from twip_hil.clock import Clock
from twip_hil.record.mcapfile import Batch
from twip_hil.record.messages import encode_messages
from twip_hil.record.taps import Chunks, TappedPort, encode_chunks

Held = tuple[list[tuple[str, Chunks]], list[tuple[str, dict[str, Any]]], float]
_topic, _message = itemgetter(0), itemgetter(1)


class Pending:
    """The taps and the held batches of one recorder. Not thread-safe: the recorder calls it
    under its lock (the taps themselves append from any thread)."""

    def __init__(self, anchor_ns: int, anchor_s: float) -> None:
        """``anchor_s`` on the clock is ``anchor_ns`` since the epoch: what every message
        is stamped on (``Recorder.log_time_ns``)."""
        self._anchor_ns, self._anchor_s = anchor_ns, anchor_s
        self._encode_chunks = partial(encode_chunks, anchor_ns, anchor_s)
        self._taps: list[TappedPort] = []  # each keeps its chunks until drained
        self._held: list[Held] = []  # (the taps' chunks taken, the messages, their time)
        self._unencodable: Exception | None = None  # from a held message: for the next write

    def tap(self, port: Any, role: str, clock: Clock) -> TappedPort:
        tapped = TappedPort(port, role, clock)
        self._taps.append(tapped)
        return tapped

    def hold(self, messages: list[tuple[str, dict[str, Any]]], t_s: float) -> None:
        """Keep ``messages`` (not to be changed from now) with the taps' chunks so far."""
        taken = list(chain.from_iterable(map(TappedPort.take, self._taps)))
        self._held.append((taken, messages, t_s))

    @property
    def held(self) -> bool:
        return bool(self._held)

    @property
    def waiting(self) -> bool:
        """Anything kept: a held batch or a tap's chunk."""
        return bool(self._held) or any(tapped.pending for tapped in self._taps)

    def drain(self, *, taps: bool = True) -> Batch:
        """Every held batch, in the order held (its chunks, then its messages), then (with
        ``taps``) the taps' chunks since. A held batch with a message that cannot be encoded
        is left out whole, and the error kept for ``raise_unencodable``."""
        encode, anchor_ns, anchor_s = self._encode_chunks, self._anchor_ns, self._anchor_s
        batch: Batch = []
        held, self._held = self._held, []
        for taken, messages, t_s in held:
            try:
                encoded = encode_messages(map(_message, messages))
            except (TypeError, ValueError) as error:  # a bug's message: not half a batch
                self._unencodable = error
                continue
            batch.extend(starmap(encode, taken))
            ns = max(1, anchor_ns + round((t_s - anchor_s) * 1e9))
            batch.extend(zip(map(_topic, messages), encoded, repeat(ns), strict=False))
        if taps:
            for tapped in self._taps:
                batch.extend(starmap(encode, tapped.take()))
        return batch

    def raise_unencodable(self) -> None:
        """Raise, once, the error of a held message that could not be encoded."""
        if self._unencodable is not None:
            error, self._unencodable = self._unencodable, None
            raise error

    def discard(self) -> int:
        """Drop everything kept (the log failed); how many messages that was."""
        lost = sum(len(tapped.take()) for tapped in self._taps)
        held, self._held = self._held, []
        return lost + sum(len(taken) + len(messages) for taken, messages, _ in held)
