"""Test doubles shared by the test files (``from doubles import ScriptedPort``)."""

from __future__ import annotations

import collections
import socket
from collections.abc import Iterable


class ScriptedPort:
    """The host end of a serial line, shaped like the part of a pyserial port that the host
    drivers and the recorder's taps use, for tests that need no pty.

    Each read returns the next chunk queued (``incoming``, then ``feed``), whatever the size
    asked, and ``repeat`` once none is left; each write is kept in ``writes``. On ``sock``
    (one end of a socket pair) it reads and writes there instead, for a device served on the
    other end. ``broken``: every read, write and reset raises, as a driver bug that no serial
    library documents would.
    """

    def __init__(
        self,
        incoming: Iterable[bytes] = (),
        *,
        repeat: bytes = b"",
        sock: socket.socket | None = None,
        fd: int = 42,
        broken: bool = False,
    ) -> None:
        self.incoming = collections.deque(incoming)
        self.repeat = repeat
        self.writes: list[bytes] = []
        self.timeout = 1.0
        self.closed = False
        self.flushed = False
        self._sock = sock
        self._fd = fd
        self._broken = broken
        if sock is not None:
            sock.setblocking(False)

    def feed(self, data: bytes) -> None:
        """Queue ``data`` for a later read."""
        self.incoming.append(data)

    @property
    def written(self) -> bytes:
        return b"".join(self.writes)

    def read(self, size: int = 1) -> bytes:
        self._fail_if_broken()
        if self._sock is not None:
            try:
                return self._sock.recv(size)
            except BlockingIOError:
                return b""
        return self.incoming.popleft() if self.incoming else self.repeat

    def read_until(self, expected: bytes = b"\n", size: int | None = None) -> bytes:
        return self.read()

    def write(self, data: bytes) -> int:
        self._fail_if_broken()
        self.writes.append(bytes(data))
        if self._sock is not None:
            self._sock.sendall(data)
        return len(data)

    @property
    def in_waiting(self) -> int:
        return len(self.incoming[0]) if self.incoming else 0

    def fileno(self) -> int:
        return self._fd if self._sock is None else self._sock.fileno()

    def reset_input_buffer(self) -> None:
        self._fail_if_broken()
        self.incoming.clear()
        while self._sock is not None and self.read(4096):
            pass

    def flush(self) -> None:
        self.flushed = True

    def close(self) -> None:
        self.closed = True
        if self._sock is not None:
            self._sock.close()

    def _fail_if_broken(self) -> None:
        if self._broken:
            raise RuntimeError("adapter driver bug")
