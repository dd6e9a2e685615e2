"""MCAP recorder: every run's topics, raw serial traffic and metadata, crash-safe.

A fan-out, as python-can's ``Notifier`` is to its listeners: what the loop, the taps and the
events hand the recorder becomes one ``Batch`` a write, handed to each sink in turn, the log
file (``mcapfile``) and, when given, a ``mirror`` (the live view's ``publish``, which must
return at once). Messages are JSON (jsonschema schemas, one per topic kind, registered on
first use). The log is written as ``NAME.mcap.active`` and renamed once finished
(``logpath``). The current chunk is closed and handed to the OS at least once a second of
wall time and once a second of log time (``flusher`` when nothing writes), so a SIGKILL
loses at most that last second; ``twip-hil recover`` turns the ``.active`` file into a
finished log.

Writes come from the loop thread and possibly reader threads: one lock guards the file,
JSON encoding happens before taking it, but for the loop's held batches (``hold``), encoded
when written, in the next exchange's silence on the wire (``pending``). ``close`` may be
called from any thread or from a signal handler, any number of times: one that lands inside
this thread's own write is acted on when the write returns.
"""

from __future__ import annotations

import atexit
import sys
import time
from collections.abc import Callable, Iterable
from contextlib import AbstractContextManager
from pathlib import Path
from typing import Any

from twip_hil.clock import Clock
from twip_hil.record.flusher import Flusher
from twip_hil.record.interrupts import FINISH_SIGNALS, Interrupts
from twip_hil.record.logerrors import LogPathError, LogWriteError
from twip_hil.record.mcapfile import CHUNK_SIZE_BYTES, Batch, McapFile
from twip_hil.record.messages import encode_message, event_message
from twip_hil.record.metadata import RunMetadata
from twip_hil.record.pending import Pending
from twip_hil.record.taps import TappedPort

FLUSH_INTERVAL_S = 1.0
LOG_LEVELS = {"debug": 1, "info": 2, "warning": 3, "warn": 3, "error": 4, "fatal": 5}

__all__ = ["LogPathError", "LogWriteError", "Recorder"]  # what it raises, beside it


class Recorder:
    """Records one run to ``path`` (via ``path.mcap.active``; see the module docstring).

    ``path`` None: the first free default name. ``metadata`` is written as the
    ``twip-hil.run`` record, with the clock anchors (``RunMetadata.stamped``). LogPathError
    when the log cannot be created. A write that fails (a full disk) raises LogWriteError
    once; from then on messages are counted as lost, and ``failure`` says what the file
    keeps. ``mirror(batch)`` gets every write's messages, under the lock.
    """

    def __init__(
        self,
        path: Path | str | None,
        clock: Clock,
        metadata: RunMetadata,
        *,
        chunk_size_bytes: int = CHUNK_SIZE_BYTES,
        flush_interval_s: float = FLUSH_INTERVAL_S,
        fsync: bool = False,
        mirror: Callable[[Batch], None] | None = None,
    ) -> None:
        self._clock = clock
        self.anchor_wall_ns = time.time_ns()
        self.anchor_clock_s = clock.now()
        record = metadata.stamped(
            simulated=clock.simulated,
            anchor_wall_ns=self.anchor_wall_ns,
            anchor_clock_s=float(self.anchor_clock_s),
        ).to_record()
        self._file = McapFile(
            None if path is None else Path(path),
            record,
            chunk_size_bytes=chunk_size_bytes,
            fsync=fsync,
        )
        self.path, self.active_path = self._file.path, self._file.active_path
        self._sinks = [self._file.add] if mirror is None else [self._file.add, mirror]
        self._pending = Pending(self.anchor_wall_ns, self.anchor_clock_s)
        self._interrupts = Interrupts(self.close, self._note_signal)
        self._closed = self._damaged = False
        self._failure_pending = False  # found by the flusher: raise it from the next write
        self.dropped_after_close = 0
        self._flusher = Flusher(flush_interval_s, self.anchor_clock_s, self._flush_if_idle)
        atexit.register(self.close)

    # -- writing ---------------------------------------------------------------------------

    def log_time_ns(self, t_s: float) -> int:
        """Nanoseconds since the Unix epoch for a time on the injected clock (never 0)."""
        return max(1, self.anchor_wall_ns + round((t_s - self.anchor_clock_s) * 1e9))

    def write(self, topic: str, message: dict[str, Any], t_s: float | None = None) -> None:
        """Log ``message`` on ``topic`` at ``t_s`` (default: now on the injected clock)."""
        self._write([(topic, encode_message(message))], t_s)

    def write_all(
        self, messages: list[tuple[str, dict[str, Any]]], t_s: float | None = None
    ) -> None:
        """Log each (topic, message) at ``t_s``, in order: one take of the lock for a cycle's
        messages."""
        self._write([(topic, encode_message(m)) for topic, m in messages], t_s)

    def hold(self, messages: list[tuple[str, dict[str, Any]]], t_s: float | None = None) -> None:
        """``write_all`` in two steps, for a loop whose cycle has no time to spare: the taps'
        chunks so far are taken now, and they and ``messages`` (not to be changed from now)
        are encoded and written by ``write_held``, called where the wire guarantees silence,
        or first by any write, flush or close. The file is as ``write_all`` now would make
        it. A message that cannot be encoded is dropped with its batch, and the error
        raised by that ``write_held`` or the next ``hold`` (never by the shutdown's writes,
        which must not fail for it)."""
        t = self._clock.now() if t_s is None else t_s
        self._file.check(messages)  # refused now, as by write_all
        with self._interrupts:
            self._pending.raise_unencodable()
            if self._closed or self._damaged:
                self.dropped_after_close += len(messages)
                return
            self._pending.hold(messages, t)

    def write_held(self) -> None:
        """Write what ``hold`` kept (nothing if it is written already); the chunks the taps
        took since wait for the next write."""
        if self._pending.held:
            self._write([], None, taps=False)
        self._pending.raise_unencodable()

    def event(self, level: str, category: str, message: str, t_s: float | None = None) -> None:
        """Log a foxglove.Log on /events (``messages.event_message``: the category, e.g.
        ``fault`` or ``serial_error/left``, heads the message); file and line are the caller's."""
        t = self._clock.now() if t_s is None else t_s
        caller = sys._getframe(1)
        log = event_message(
            ns=self.log_time_ns(t),
            level=LOG_LEVELS.get(level.lower(), 0),
            category=category,
            text=message,
            file=Path(caller.f_code.co_filename).name,
            line=caller.f_lineno,
        )
        self._write([("/events", encode_message(log))], t)

    def tap(self, port: Any, role: str) -> TappedPort:
        """Wrap a pyserial-like port so every chunk read or written is logged raw.

        The tap keeps its chunks until the next message is written (or a flush, or close):
        then each direction's chunks since go into the log as one message, in order, each
        with its own time (``twip_hil.record.taps``).
        """
        return self._pending.tap(port, role, self._clock)

    def _write(
        self, encoded: list[tuple[str, bytes]], t_s: float | None, *, taps: bool = True
    ) -> None:
        t = self._clock.now() if t_s is None else t_s
        with self._interrupts:
            if self._failure_pending:
                self._failure_pending = False
                self.dropped_after_close += len(encoded)
                raise LogWriteError(self.failure)
            if self._closed or self._damaged:
                self.dropped_after_close += len(encoded)
                return
            if encoded:
                self._file.check(encoded)  # refused before any write
            try:
                batch = self._pending.drain(taps=taps)
                if encoded:
                    ns = self.log_time_ns(t)
                    batch += [(topic, data, ns) for topic, data in encoded]
                self._emit(batch)
                if self._file.full or self._flusher.due(t):
                    self._flush_locked(t)
            except OSError as error:  # the log stops, raised once as LogWriteError
                self._fail(error)
                raise LogWriteError(self.failure) from None
            except BaseException:  # the writer may hold half a record: never finish it
                self._damaged = True
                raise

    def _emit(self, batch: Batch) -> None:
        if batch:
            for sink in self._sinks:
                sink(batch)

    # -- flushing --------------------------------------------------------------------------

    def flush(self) -> None:
        """Close the current chunk and hand it to the OS now."""
        with self._interrupts:
            if not (self._closed or self._damaged):
                self._flush_locked(self._clock.now())

    def _flush_locked(self, t_s: float) -> None:
        self._emit(self._pending.drain())
        self._file.flush()
        self._flusher.flushed(t_s)

    def _flush_if_idle(self) -> bool:
        """The flusher's turn: flush what waits since a second of wall time.
        False once the log is closed or failed (a failure is raised by the next write)."""
        if not self._flusher.idle:
            return True
        with self._interrupts:
            if self._closed or self._damaged:
                return False
            try:
                if self._file.unflushed or self._pending.waiting:
                    self._flush_locked(self._clock.now())
                else:
                    self._flusher.flushed(None)
            except OSError as error:
                self._fail(error)
                self._failure_pending = True
                return False
        return True

    # -- finishing -------------------------------------------------------------------------

    def close(self) -> Path:
        """Finish the log and rename it to ``path``; returns where the log is.

        Idempotent and thread-safe. From a signal handler that interrupted this thread's
        own write, the finish happens as soon as that write returns. A log whose write was
        broken off by an exception is left as ``.active`` (finishing it could write half a
        record); ``recover`` salvages it.
        """
        if self._interrupts.close_later():
            return self.path
        with self._interrupts:
            self._finish_locked()
        return self.active_path if self._damaged else self.path

    def _finish_locked(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._flusher.stop()
        atexit.unregister(self.close)
        if self._damaged:
            self._file.close()
            return
        try:
            self._emit(self._pending.drain())
            self._file.finish()
        except OSError as error:
            self._fail(error)
            return
        self._damaged = not self._file.publish()

    def _fail(self, error: OSError) -> None:
        """Stop writing for good after ``error``: what the file and the taps still held is lost."""
        self._damaged = True
        kept_until_s = self._flusher.last_log_s - self.anchor_clock_s
        self._file.fail(error, kept_until_s, self._pending.discard())

    @property
    def failure(self) -> str | None:
        """One line on why the log stopped being written and what was lost, or None."""
        failure, lost = self._file.failure, self._file.lost + self.dropped_after_close
        return f"{failure}; at most {lost} messages after it lost" if failure and lost else failure

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, exc_type: Any, exc: BaseException | None, tb: Any) -> None:
        if isinstance(exc, Exception) and not self._closed:
            self.event("error", "state", f"log closed on {type(exc).__name__}: {exc}")
        self.close()

    def finish_on_signals(
        self, signals: Iterable[int] = FINISH_SIGNALS
    ) -> AbstractContextManager[None]:
        """Within the block, SIGINT/SIGTERM/SIGHUP finish the log, then raise.

        The handler logs the signal on /events, closes the log, and raises
        KeyboardInterrupt (SIGINT) or SystemExit(128 + signal number). A signal that lands
        inside a write is acted on when that write returns. Main thread only.
        """
        return self._interrupts.finish_on(signals)

    def _note_signal(self, text: str) -> None:
        if not self._closed:
            self.event("warning", "state", text)
