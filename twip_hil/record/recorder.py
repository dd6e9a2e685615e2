"""MCAP recorder: every run's topics, raw serial traffic and metadata, crash-safe.

The log is written as ``NAME.mcap.active`` and renamed to ``NAME.mcap`` once finished, so a
file without the suffix is always complete. Messages are JSON (jsonschema schemas, one per
topic kind, registered on first use), written by ``mcapwrite`` (the mcap library's file, at a
fraction of its cost per message). The current chunk is closed and handed to the OS at
least once a second of wall time and once a second of log time, so a SIGKILL loses at most
that last second; ``twip-hil recover`` turns the ``.active`` file into a finished log.

Writes come from the loop thread and possibly reader threads: one lock guards the MCAP
writer, JSON encoding happens before taking it, but for the loop's held batches (``hold``),
encoded when written, in the next exchange's silence on the wire. ``close`` may be called
from any thread or from a signal handler, any number of times.
"""

from __future__ import annotations

import atexit
import contextlib
import json
import os
import platform
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, BinaryIO

from twip_hil import __version__
from twip_hil.clock import Clock
from twip_hil.errors import RunFault, UsageError
from twip_hil.record.mcapwrite import ChunkedWriter
from twip_hil.record.messages import encode_message, event_message
from twip_hil.record.schemas import schema_data, schema_for_topic
from twip_hil.record.taps import Chunk, TappedPort, encode_chunks

CHUNK_SIZE_BYTES = 16 * 1024
MESSAGE_RECORD_BYTES = 31  # a Message record beside its data: opcode, length, ids and times
FLUSH_INTERVAL_S = 1.0
# A chunk closes inside a control cycle's exchange: at 16 KiB and zstd level 1 it takes 0.4 ms
# there (64 KiB at level 3: 1.3 ms), for a log a fifth larger (3.4 to 1, not 4.0, on a run's).
ZSTD_LEVEL = 1
RUN_METADATA = "twip-hil.run"
CHANNELS_METADATA = "twip-hil.channels"  # channel id -> [topic, schema name, schema id]
ACTIVE_SUFFIX = ".active"
FINISH_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
LOG_LEVELS = {"debug": 1, "info": 2, "warning": 3, "warn": 3, "error": 4, "fatal": 5}


def default_versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    found = {"twip-hil": __version__, "python": platform.python_version()}
    for package in ("mcap", "numpy", "pyserial", "zstandard"):
        try:
            found[package] = version(package)
        except PackageNotFoundError:
            continue
    return found


class LogPathError(UsageError):
    """The log cannot be created where asked; the message is one line for the user."""


class LogWriteError(RunFault, OSError):
    """Writing the log failed mid-run; the message says what the file keeps."""


def default_log_paths(directory: Path = Path("logs")) -> Iterator[Path]:
    """``logs/run-YYYYmmdd-HHMMSS.mcap``, then the same suffixed ``-2``, ``-3``...: the
    recorder takes the first it can create exclusively, so concurrent runs never collide."""
    stem = time.strftime("run-%Y%m%d-%H%M%S")
    yield directory / f"{stem}.mcap"
    for n in range(2, 10_000):
        yield directory / f"{stem}-{n}.mcap"


def active_path_for(path: Path) -> Path:
    return path.with_name(path.name + ACTIVE_SUFFIX)


def create_log_file(path: Path | None) -> tuple[Path, BinaryIO]:
    """Create ``path``'s ``.active`` file exclusively (None: the first free default name).

    Only the default directory (``logs``) is created, and only its last level: a ``--log``
    into a directory that is not there (a USB stick not mounted) must not write to the file
    system underneath. LogPathError, one line, for anything that stops it: no file name, a
    missing directory or a parent that is not one, no permission, a finished log or an
    unfinished one already there.
    """
    if path is not None and Path(path).name in ("", ".."):
        raise LogPathError("the log needs a file name, e.g. --log logs/run.mcap")
    candidates = default_log_paths() if path is None else iter([Path(path)])
    for candidate in candidates:
        try:
            if path is not None:
                os.stat(candidate.parent)
        except FileNotFoundError:
            raise LogPathError(
                f"cannot create the log: no directory {candidate.parent} (create it first)"
            ) from None
        except OSError:
            pass  # not a directory, no permission: creating it below says which
        try:
            candidate.parent.mkdir(exist_ok=True)
        except FileExistsError:
            raise LogPathError(
                f"cannot create the log: {candidate.parent} is not a directory"
            ) from None
        except OSError as exc:
            raise LogPathError(
                f"cannot create the log directory {candidate.parent}: {exc.strerror or exc}"
            ) from None
        active = active_path_for(candidate)
        try:
            exists = candidate.exists()
            file = None if exists else open(active, "xb")  # noqa: SIM115 - the recorder's
        except FileExistsError:
            if path is None:
                continue
            raise LogPathError(
                f"{active} exists: an unfinished log; "
                "salvage it with `twip-hil recover` or remove it"
            ) from None
        except OSError as exc:
            raise LogPathError(f"cannot create the log {active}: {exc.strerror or exc}") from None
        if file is not None:
            return candidate, file
        if path is not None:
            raise LogPathError(f"{candidate} exists: give another --log")
    raise LogPathError("no free default log name in logs/: give --log")


class Recorder:
    """Records one run to ``path`` (via ``path.mcap.active``; see the module docstring).

    ``path`` None: the first free default name (``default_log_paths``). ``metadata`` goes
    into the ``twip-hil.run`` record; non-string values are JSON-encoded, and the clock
    anchors (and ``clock``/``versions`` when absent) are added here. LogPathError when the
    log cannot be created. A write that fails (a full disk) raises LogWriteError once; from
    then on messages are counted as lost, and ``failure`` says what the file keeps.
    ``mirror(messages)`` is handed every message written, as (topic, data, log_time_ns), in
    one batch a write (or flush), under the writer's lock: it must return at once
    (``LiveView.publish`` does).
    """

    def __init__(
        self,
        path: Path | str | None,
        clock: Clock,
        metadata: dict[str, Any],
        *,
        chunk_size_bytes: int = CHUNK_SIZE_BYTES,
        flush_interval_s: float = FLUSH_INTERVAL_S,
        fsync: bool = False,
        mirror: Callable[[list[tuple[str, bytes, int]]], None] | None = None,
    ) -> None:
        self.path, self._file = create_log_file(None if path is None else Path(path))
        self._mirror = mirror  # also gets every message as written (the live view)
        self._mirrored: list[tuple[str, bytes, int]] = []  # this write's, for the mirror
        self.active_path = active_path_for(self.path)
        self._clock = clock
        self._flush_interval_s = flush_interval_s
        self._fsync = fsync
        try:
            # The recorder closes every chunk itself (``_flush_locked``), so it always knows
            # which messages the OS has: the writer's own size limit is never reached.
            self._writer = ChunkedWriter(self._file, chunk_size=sys.maxsize, zstd_level=ZSTD_LEVEL)
            self._writer.start(profile="", library=f"twip-hil/{__version__}")
            self.anchor_wall_ns = time.time_ns()
            self.anchor_clock_s = clock.now()
            record = {k: v if isinstance(v, str) else json.dumps(v) for k, v in metadata.items()}
            record.setdefault("clock", "sim" if clock.simulated else "real")
            record.setdefault("versions", json.dumps(default_versions()))
            record["anchor_wall_ns"] = str(self.anchor_wall_ns)
            record["anchor_clock_s"] = repr(float(self.anchor_clock_s))
            self._writer.add_metadata(RUN_METADATA, record)
            self._writer.flush()
        except OSError as exc:
            with contextlib.suppress(OSError):
                self._file.close()
            self.active_path.unlink(missing_ok=True)
            raise LogPathError(
                f"cannot write the log {self.active_path}: {exc.strerror or exc}"
            ) from None

        self._lock = threading.RLock()
        self._owner: int | None = None  # thread inside the writer, for signal-safe close
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._unannounced = False  # channels registered since the last CHANNELS_METADATA
        self._sequence: dict[int, int] = {}
        self._closed = False
        self._close_pending = False
        self._pending_signal: int | None = None
        self._damaged = False
        self._failure: str | None = None  # why writing stopped
        self._failure_pending = False  # found by the flusher: raise it from the next write
        self._unflushed = 0  # messages not yet handed to the OS
        self._chunk_size_bytes = chunk_size_bytes
        self._chunk_bytes = 0  # message records in the open chunk, as the writer counts them
        self._dirty = False
        self._taps: list[TappedPort] = []  # each keeps its chunks until the next write
        # Held batches (``hold``): the taps' chunks taken, the messages, their time.
        self._held: list[tuple[list[tuple[str, list[Chunk]]], list[tuple[str, Any]], float]] = []
        self._unencodable: Exception | None = None  # from a held message: for the next write
        self._last_flush_wall_s = time.monotonic()
        self._last_flush_log_s = self.anchor_clock_s
        self.dropped_after_close = 0
        self._stop_flusher = threading.Event()
        threading.Thread(target=self._flush_when_idle, name="recorder-flush", daemon=True).start()
        atexit.register(self.close)

    # -- writing ---------------------------------------------------------------------------

    def log_time_ns(self, t_s: float) -> int:
        """Nanoseconds since the Unix epoch for a time on the injected clock (never 0)."""
        return max(1, self.anchor_wall_ns + round((t_s - self.anchor_clock_s) * 1e9))

    def write(self, topic: str, message: dict[str, Any], t_s: float | None = None) -> None:
        """Log ``message`` on ``topic`` at ``t_s`` (default: now on the injected clock)."""
        self._write_encoded([(topic, encode_message(message))], t_s)

    def write_all(
        self, messages: list[tuple[str, dict[str, Any]]], t_s: float | None = None
    ) -> None:
        """Log each (topic, message) at ``t_s``, in order: one take of the lock for a cycle's
        messages."""
        self._write_encoded([(topic, encode_message(m)) for topic, m in messages], t_s)

    def hold(self, messages: list[tuple[str, dict[str, Any]]], t_s: float | None = None) -> None:
        """``write_all`` in two steps, for a loop whose cycle has no time to spare: the taps'
        chunks so far are taken now, and they and ``messages`` (not to be changed from now)
        are encoded and written by ``write_held``, called where the wire guarantees silence,
        or first by any write, flush or close. The file is as ``write_all`` now would make
        it. A message that cannot be encoded is dropped with its batch, and the error
        raised by that ``write_held`` or the next ``hold`` (never by the shutdown's writes,
        which must not fail for it)."""
        t = self._clock.now() if t_s is None else t_s
        for topic, _ in messages:
            if topic not in self._channels:
                schema_for_topic(topic)  # a foreign topic is refused now, as by write_all
        with self._lock:
            self._owner = threading.get_ident()
            try:
                self._raise_unencodable()
                if self._closed or self._damaged:
                    self.dropped_after_close += len(messages)
                    return
                taken = [b for tapped in self._taps if tapped.pending for b in tapped.take()]
                self._held.append((taken, messages, t))
            finally:
                self._owner = None
        if self._close_pending or self._pending_signal is not None:
            self._after_interrupted_write()

    def write_held(self) -> None:
        """Write what ``hold`` kept (nothing if it is written already); the chunks the taps
        took since wait for the next write."""
        if self._held:
            self._write_encoded([], None, taps=False)
        self._raise_unencodable()

    def _raise_unencodable(self) -> None:
        error, self._unencodable = self._unencodable, None
        if error is not None:
            raise error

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
        self._write_encoded([("/events", encode_message(log))], t)

    def tap(self, port: Any, role: str) -> TappedPort:
        """Wrap a pyserial-like port so every chunk read or written is logged raw.

        The tap keeps its chunks until the next message is written (or a flush, or close):
        then each direction's chunks since go into the log as one message, in order, each
        with its own time (``twip_hil.record.taps``).
        """
        tapped = TappedPort(port, role, self._clock)
        self._taps.append(tapped)
        return tapped

    def _write_taps_locked(self) -> None:
        self._write_held_locked()
        for tapped in self._taps:
            if not tapped.pending:
                continue
            for topic, chunks in tapped.take():
                ns, data = encode_chunks(chunks, self.log_time_ns)
                self._add_ns_locked(topic, data, ns)

    def _write_held_locked(self) -> None:
        """Each held batch, in the order held: its chunks, then its messages."""
        held, self._held = self._held, []
        for taken, messages, t in held:
            try:
                encoded = [(topic, encode_message(m)) for topic, m in messages]
            except (TypeError, ValueError) as error:  # a bug's message: not half a batch
                self._unencodable = error
                continue
            for topic, chunks in taken:
                ns, data = encode_chunks(chunks, self.log_time_ns)
                self._add_ns_locked(topic, data, ns)
            ns = self.log_time_ns(t)
            for topic, data in encoded:
                self._add_ns_locked(topic, data, ns)

    def _write_encoded(
        self, encoded: list[tuple[str, bytes]], t_s: float | None, *, taps: bool = True
    ) -> None:
        t = self._clock.now() if t_s is None else t_s
        with self._lock:
            self._owner = threading.get_ident()
            try:
                if self._failure_pending:
                    self._failure_pending = False
                    self.dropped_after_close += len(encoded)
                    raise LogWriteError(self.failure)
                if self._closed or self._damaged:
                    self.dropped_after_close += len(encoded)
                    return
                for topic, _ in encoded:
                    if topic not in self._channels:
                        schema_for_topic(topic)  # a foreign topic is refused before any write
                try:
                    if taps:
                        self._write_taps_locked()
                    else:
                        self._write_held_locked()
                    ns = self.log_time_ns(t)
                    for topic, data in encoded:
                        self._add_ns_locked(topic, data, ns)
                    if (
                        self._chunk_bytes >= self._chunk_size_bytes
                        or t - self._last_flush_log_s >= self._flush_interval_s
                        or time.monotonic() - self._last_flush_wall_s >= self._flush_interval_s
                    ):
                        self._flush_locked(t)
                    self._mirror_locked()
                except OSError as error:
                    self._fail(error)
                    raise LogWriteError(self.failure) from None
                except BaseException:
                    self._damaged = True  # the writer may hold half a record: never finish it
                    raise
            finally:
                self._owner = None
        if self._close_pending or self._pending_signal is not None:
            self._after_interrupted_write()

    def _add_ns_locked(self, topic: str, data: bytes, ns: int) -> None:
        channel = self._channels.get(topic)
        if channel is None:
            channel = self._register(schema_for_topic(topic), topic)
        sequence = self._sequence[channel] = self._sequence[channel] + 1
        self._writer.add_message(channel, ns, data, ns, sequence)
        self._unflushed += 1
        self._chunk_bytes += MESSAGE_RECORD_BYTES + len(data)
        self._dirty = True
        if self._mirror is not None:
            self._mirrored.append((topic, data, ns))

    def _mirror_locked(self) -> None:
        """Hand the messages written since the last hand-over to the mirror, as one batch."""
        if self._mirrored:
            batch, self._mirrored = self._mirrored, []
            self._mirror(batch)

    def _register(self, kind: str, topic: str) -> int:
        schema = self._schemas.get(kind)
        if schema is None:
            schema = self._schemas[kind] = self._writer.register_schema(
                kind, "jsonschema", schema_data(kind)
            )
        channel = self._channels[topic] = self._writer.register_channel(topic, "json", schema)
        self._sequence[channel] = 0
        self._unannounced = True
        return channel

    def _announce_channels_locked(self) -> None:
        """A metadata record, outside any chunk, of every channel so far. The channel records
        live in the chunk that first used them: when that chunk of an unfinished log (no
        summary section to repeat them) is damaged, this still gives the later messages
        their topics."""
        channels = {
            str(channel): json.dumps([topic, kind, self._schemas[kind]])
            for topic, channel in self._channels.items()
            for kind in [schema_for_topic(topic)]
        }
        self._writer.add_metadata(CHANNELS_METADATA, channels)
        self._unannounced = False

    def _after_interrupted_write(self) -> None:
        """Act on a close or a signal that arrived while this thread was inside the writer."""
        if self._close_pending:
            self.close()
        if self._pending_signal is not None:
            self._finish_for_signal(self._pending_signal)

    # -- flushing --------------------------------------------------------------------------

    def flush(self) -> None:
        """Close the current chunk and hand it to the OS now."""
        with self._lock:
            self._owner = threading.get_ident()
            try:
                if not (self._closed or self._damaged):
                    self._flush_locked(self._clock.now())
            finally:
                self._owner = None
        if self._close_pending or self._pending_signal is not None:
            self._after_interrupted_write()

    def _flush_locked(self, t_s: float) -> None:
        self._write_taps_locked()
        if self._unannounced:
            self._announce_channels_locked()
        self._mirror_locked()
        self._writer.flush()
        if self._fsync:
            os.fsync(self._file.fileno())
        self._unflushed = 0
        self._chunk_bytes = 0
        self._dirty = False
        self._last_flush_wall_s = time.monotonic()
        self._last_flush_log_s = t_s

    def _flush_when_idle(self) -> None:
        """Flush data that would otherwise wait for the next write (a stalled or idle loop)."""
        while not self._stop_flusher.wait(self._flush_interval_s / 4):
            if time.monotonic() - self._last_flush_wall_s < self._flush_interval_s:
                continue
            with self._lock:
                if self._closed or self._damaged:
                    return
                self._owner = threading.get_ident()
                try:
                    if self._dirty or self._held or any(t.pending for t in self._taps):
                        self._flush_locked(self._clock.now())
                    else:
                        self._last_flush_wall_s = time.monotonic()
                except OSError as error:
                    self._fail(error)
                    self._failure_pending = True  # raised by the next write, on its thread
                    return
                finally:
                    self._owner = None

    # -- finishing -------------------------------------------------------------------------

    def close(self) -> Path:
        """Finish the log and rename it to ``path``; returns where the log is.

        Idempotent and thread-safe. From a signal handler that interrupted this thread's
        own write, the finish happens as soon as that write returns. A log whose write was
        broken off by an exception is left as ``.active`` (finishing it could write half a
        record); ``recover`` salvages it.
        """
        if self._owner == threading.get_ident():
            self._close_pending = True
            return self.path
        with self._lock:
            self._owner = threading.get_ident()
            try:
                self._finish_locked()
            finally:
                self._owner = None
        if self._pending_signal is not None:
            self._finish_for_signal(self._pending_signal)
        return self.active_path if self._damaged else self.path

    def _finish_locked(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._close_pending = False
        self._stop_flusher.set()
        atexit.unregister(self.close)
        try:
            if not self._damaged:
                self._write_taps_locked()
                self._mirror_locked()
                self._writer.finish()
                self._file.flush()
                os.fsync(self._file.fileno())
        except OSError as error:
            self._fail(error)
        finally:
            with contextlib.suppress(OSError):  # what it could not write is counted as lost
                self._file.close()
        if not self._damaged:
            try:
                os.replace(self.active_path, self.path)
            except OSError as error:
                self._damaged = True
                gone = "" if self.path.parent.is_dir() else f" ({self.path.parent} was removed)"
                self._failure = (
                    f"the log could not be finished as {self.path}: {error.strerror}{gone}"
                )
                return
            _fsync_directory(self.path.parent)

    def _fail(self, error: OSError) -> None:
        """Stop writing for good after ``error``: what the writer still held is lost."""
        self._damaged = True
        self._unflushed += sum(1 for tapped in self._taps for _ in tapped.take())
        held, self._held = self._held, []
        self._unflushed += sum(len(taken) + len(messages) for taken, messages, _ in held)
        self._failure = (
            f"the log could not be written ({error.strerror or error}): "
            f"{self.active_path.name} keeps at least the run up to "
            f"t = {self._last_flush_log_s - self.anchor_clock_s:.3f} s"
        )

    @property
    def failure(self) -> str | None:
        """One line on why the log stopped being written and what was lost, or None."""
        if self._failure is None:
            return None
        lost = self._unflushed + self.dropped_after_close
        return f"{self._failure}; at most {lost} messages after it lost" if lost else self._failure

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, exc_type: Any, exc: BaseException | None, tb: Any) -> None:
        if isinstance(exc, Exception) and not self._closed:
            self.event("error", "state", f"log closed on {type(exc).__name__}: {exc}")
        self.close()

    @contextmanager
    def finish_on_signals(self, signals: Iterable[int] = FINISH_SIGNALS) -> Iterator[None]:
        """Within the block, SIGINT/SIGTERM/SIGHUP finish the log, then raise.

        The handler logs the signal on /events, closes the log, and raises
        KeyboardInterrupt (SIGINT) or SystemExit(128 + signal number). A signal that lands
        inside a write is acted on when that write returns. Main thread only.
        """
        previous = {s: signal.signal(s, self._on_signal) for s in signals}
        try:
            yield
        finally:
            for s, handler in previous.items():
                signal.signal(s, handler)

    def _on_signal(self, signum: int, frame: Any) -> None:
        if self._owner == threading.get_ident():
            self._pending_signal = signum
            return
        self._finish_for_signal(signum)

    def _finish_for_signal(self, signum: int) -> None:
        self._pending_signal = None
        if not self._closed:
            self.event("warning", "state", f"log finished on {signal.Signals(signum).name}")
        self.close()
        if signum == signal.SIGINT:
            raise KeyboardInterrupt
        raise SystemExit(128 + signum)


def _fsync_directory(directory: Path) -> None:
    """Make the rename durable; not every platform can open a directory."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
