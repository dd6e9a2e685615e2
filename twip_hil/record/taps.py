"""Serial taps: a pyserial-like port whose every chunk read or written goes into the log raw,
so ``replay --verify`` can decode the wire again."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from twip_hil.clock import Clock
from twip_hil.record.schemas import schema_for_topic

ChunkSink = Callable[[str, bytes, float], None]  # (topic, chunk, time on the clock)


class TappedPort:
    """A pyserial-like port whose every non-empty chunk read or written is logged.

    Reads go to ``/serial/<role>/rx`` stamped when they return, writes to
    ``/serial/<role>/tx`` stamped when they are issued, each handed to ``sink`` (the
    recorder queues it). Anything else passes through.
    """

    def __init__(self, port: Any, role: str, clock: Clock, sink: ChunkSink) -> None:
        object.__setattr__(self, "_port", port)
        object.__setattr__(self, "_sink", sink)
        object.__setattr__(self, "_clock", clock)
        object.__setattr__(self, "_rx_topic", f"/serial/{role}/rx")
        object.__setattr__(self, "_tx_topic", f"/serial/{role}/tx")
        schema_for_topic(self._rx_topic)  # reject a bad role now, not on the first byte

    def read(self, size: int = 1) -> bytes:
        return self._logged_rx(self._port.read(size))

    def read_until(self, expected: bytes = b"\n", size: int | None = None) -> bytes:
        return self._logged_rx(self._port.read_until(expected, size))

    def readline(self, size: int = -1) -> bytes:
        return self._logged_rx(self._port.readline(size))

    def write(self, data: bytes) -> int | None:
        t = self._clock.now()
        written = self._port.write(data)
        chunk = bytes(data if written is None else memoryview(data)[:written])
        if chunk:
            self._sink(self._tx_topic, chunk, t)
        return written

    def _logged_rx(self, data: bytes) -> bytes:
        if data:
            self._sink(self._rx_topic, bytes(data), self._clock.now())
        return data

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
