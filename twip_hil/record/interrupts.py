"""The recorder's lock, and the close requests and stop signals that land while a thread
holds it.

A signal handler runs on the main thread between two bytecodes, so it may land inside one of
the recorder's own writes, where finishing the log would write half a record. What lands
there is noted and acted on as the write returns: the writer is never entered twice.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from threading import get_ident
from typing import Any

FINISH_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


class Interrupts:
    """``with interrupts:`` holds the lock; ``close`` (the recorder's, idempotent) runs at
    once or, asked from inside a write on this thread, as that write returns;
    ``finish_on(signals)`` makes those signals close the log (after ``note`` logs which) and
    raise. A class, not a generator, as a context manager: it is entered on every write."""

    def __init__(self, close: Callable[[], Any], note: Callable[[str], None]) -> None:
        lock = threading.RLock()
        self._acquire, self._release = lock.acquire, lock.release
        self._owner: int | None = None  # the thread inside the writer
        self._close = close
        self._note = note
        self._close_pending = False
        self._signal_pending: int | None = None
        self._deferred = False  # either of them, to act on once out of the writer

    def __enter__(self) -> None:
        """The lock, this thread marked as inside the writer."""
        self._acquire()
        self._owner = get_ident()

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        """Out of the writer; a close or a signal that came meanwhile is acted on now (not
        after an exception, which may have left the writer half way)."""
        self._owner = None
        self._release()
        if self._deferred and exc_type is None:
            self._act_on_deferred()

    def _act_on_deferred(self) -> None:
        self._deferred = False
        if self._close_pending:
            self._close_pending = False
            self._close()
        if self._signal_pending is not None:
            self._finish_for(self._signal_pending)

    def close_later(self) -> bool:
        """True, and the close deferred, when this thread is inside the writer."""
        if self._owner != get_ident():
            return False
        self._close_pending = self._deferred = True
        return True

    @contextmanager
    def finish_on(self, signals: Iterable[int] = FINISH_SIGNALS) -> Iterator[None]:
        """Within the block, ``signals`` finish the log, then raise KeyboardInterrupt
        (SIGINT) or SystemExit(128 + signal number). Main thread only."""
        previous = {s: signal.signal(s, self._on_signal) for s in signals}
        try:
            yield
        finally:
            for s, handler in previous.items():
                signal.signal(s, handler)

    def _on_signal(self, signum: int, frame: Any) -> None:
        if self._owner == get_ident():
            self._signal_pending = signum
            self._deferred = True
            return
        self._finish_for(signum)

    def _finish_for(self, signum: int) -> None:
        self._signal_pending = None
        self._note(f"log finished on {signal.Signals(signum).name}")
        self._close()
        if signum == signal.SIGINT:
            raise KeyboardInterrupt
        raise SystemExit(128 + signum)
