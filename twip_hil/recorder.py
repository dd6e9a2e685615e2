"""MCAP recorder: every run's topics, raw serial traffic and metadata, crash-safe.

The log is written as ``NAME.mcap.active`` and renamed to ``NAME.mcap`` once finished, so a
file without the suffix is always complete. Messages are JSON (jsonschema schemas, one per
topic kind, registered on first use). The current chunk is closed and handed to the OS at
least once a second of wall time and once a second of log time, so a SIGKILL loses at most
that last second; ``twip-hil recover`` turns the ``.active`` file into a finished log.

Writes come from the loop thread and possibly reader threads: one lock guards the MCAP
writer, JSON encoding happens before taking it. ``close`` may be called from any thread or
from a signal handler, any number of times.
"""

from __future__ import annotations

import atexit
import base64
import json
import math
import os
import platform
import re
import signal
import sys
import threading
import time
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from mcap.writer import CompressionType, Writer

from twip_hil import __version__
from twip_hil.clock import Clock

CHUNK_SIZE_BYTES = 64 * 1024
FLUSH_INTERVAL_S = 1.0
RUN_METADATA = "twip-hil.run"
ACTIVE_SUFFIX = ".active"
FINISH_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
LOG_LEVELS = {"debug": 1, "info": 2, "warning": 3, "warn": 3, "error": 4, "fatal": 5}


def _obj(properties: dict[str, Any], description: str) -> dict[str, Any]:
    return {
        "type": "object",
        "description": description,
        "properties": properties,
        "required": list(properties),
    }


def _num(description: str) -> dict[str, Any]:
    return {"type": "number", "description": description}


def _int(description: str, *, nullable: bool = False) -> dict[str, Any]:
    return {"type": ["integer", "null"] if nullable else "integer", "description": description}


def _vec3(description: str) -> dict[str, Any]:
    items = {"type": "number"}
    return {
        "type": "array",
        "items": items,
        "minItems": 3,
        "maxItems": 3,
        "description": description,
    }


# One JSON Schema per topic kind, self-contained (no $ref) so every MCAP tool can use it.
SCHEMAS: dict[str, dict[str, Any]] = {
    "twip_hil.Imu": _obj(
        {
            "roll_rad": _num("roll angle"),
            "pitch_rad": _num("pitch angle: the pendulum inclination theta, + leaning forward"),
            "yaw_rad": _num("yaw angle"),
            "accel_mps2": _vec3("acceleration x, y, z"),
            "rate_rad_s": _vec3("angular rate x, y, z; y is theta_dot"),
            "timer_ticks": _int("the IMU's own timer"),
        },
        "A decoded 3DM-GX1 sample in SI units",
    ),
    "twip_hil.DriveState": _obj(
        {
            "velocity_rpm": _int(
                "motor velocity as reported (0x606C), drive polarity included; null if not read "
                "this cycle (the statusword read takes its place)",
                nullable=True,
            ),
            "current_mA": _int("actual current (0x6078), null if not read", nullable=True),
            "statusword": _int("CiA-402 statusword (0x6041), null if not read", nullable=True),
        },
        "An EPOS drive's state as read back",
    ),
    "twip_hil.DriveCommand": _obj(
        {"current_mA": _int("current setpoint sent (0x2030)")},
        "A current setpoint sent to an EPOS drive",
    ),
    "twip_hil.Control": _obj(
        {
            "theta_rad": _num("inclination from upright"),
            "theta_dot_rad_s": _num("inclination rate"),
            "phi_dot_rad_s": _num("wheel angular velocity, mean of both wheels"),
            "phi_dot_ref_rad_s": _num("wheel velocity reference"),
            "tau_asked_Nm": _num("torque the controller asked for, both motors"),
            "tau_sent_Nm": _num("torque sent after saturation, both motors"),
            "controller": {"type": "string", "enum": ["hinf", "lqr"]},
            "terms": {
                "type": "object",
                "description": "the control law's intermediate terms",
                "additionalProperties": {"type": "number"},
            },
        },
        "One control cycle: inputs, intermediate terms and torques",
    ),
    "twip_hil.Loop": _obj(
        {
            "cycle": _int("cycle number from 0"),
            "period_us": _num("time since the previous cycle started"),
            "compute_us": _num("time spent in the control law"),
            "io_us": _num("time spent on serial I/O"),
            "overrun": {"type": "boolean", "description": "the cycle exceeded its period"},
            "missed": _int("cycles skipped to catch up"),
        },
        "Timing of one control cycle",
    ),
    "twip_hil.PlantTruth": _obj(
        {
            "phi_rad": _num("wheel angle"),
            "theta_rad": _num("inclination"),
            "phi_dot_rad_s": _num("wheel angular velocity"),
            "theta_dot_rad_s": _num("inclination rate"),
            "tau_Nm": _num("motor torque applied to the plant"),
            "tau_push_Nm": _num("disturbance torque applied to the pendulum"),
        },
        "The emulated plant's exact state (emulated runs only)",
    ),
    "twip_hil.SerialChunk": _obj(
        {"data": {"type": "string", "contentEncoding": "base64", "description": "raw bytes"}},
        "One chunk of raw bytes read from or written to a serial port",
    ),
    "foxglove.Log": _obj(
        {
            "timestamp": {
                "type": "object",
                "title": "time",
                "properties": {
                    "sec": {"type": "integer", "minimum": 0},
                    "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
                },
            },
            "level": {
                "title": "foxglove.LogLevel",
                "oneOf": [
                    {"title": title, "const": value}
                    for value, title in enumerate(
                        ("UNKNOWN", "DEBUG", "INFO", "WARNING", "ERROR", "FATAL")
                    )
                ],
            },
            "message": {"type": "string"},
            "name": {
                "type": "string",
                "description": "category: fault, serial_error/<role>, state, warning, push",
            },
            "file": {"type": "string"},
            "line": {"type": "integer", "minimum": 0},
        },
        "A log message: faults, state changes, warnings",
    ),
}
for _name, _schema in SCHEMAS.items():
    _schema["title"] = _name

_TOPIC_KINDS = (
    (re.compile(r"/imu"), "twip_hil.Imu"),
    (re.compile(r"/drive/[a-z0-9_]+/state"), "twip_hil.DriveState"),
    (re.compile(r"/drive/[a-z0-9_]+/command"), "twip_hil.DriveCommand"),
    (re.compile(r"/control"), "twip_hil.Control"),
    (re.compile(r"/loop"), "twip_hil.Loop"),
    (re.compile(r"/plant/truth"), "twip_hil.PlantTruth"),
    (re.compile(r"/events"), "foxglove.Log"),
    (re.compile(r"/serial/[a-z0-9_]+/(rx|tx)"), "twip_hil.SerialChunk"),
)


def schema_for_topic(topic: str) -> str:
    """The schema name of a contract topic; ValueError for a topic outside the contract."""
    for pattern, name in _TOPIC_KINDS:
        if pattern.fullmatch(topic):
            return name
    raise ValueError(f"topic {topic!r} is not a twip-hil log topic")


def _numpy_scalar(value: Any) -> Any:
    if hasattr(value, "item"):  # numpy scalars and 0-d arrays
        return value.item()
    if hasattr(value, "tolist"):
        return value.tolist()
    raise TypeError(f"cannot log a {type(value).__name__}")


_encode_strict = json.JSONEncoder(
    separators=(",", ":"), allow_nan=False, default=_numpy_scalar
).encode


def _finite_or_null(value: Any) -> Any:
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite_or_null(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite_or_null(v) for v in value]
    return _finite_or_null(_numpy_scalar(value)) if hasattr(value, "item") else value


# -- the messages the loop and the simulation both write: one builder each, so a field
#    misspelt is an error here, not a column missing from the log


def control_message(
    *,
    theta_rad: float,
    theta_dot_rad_s: float,
    phi_dot_rad_s: float,
    phi_dot_ref_rad_s: float,
    tau_asked_Nm: float,
    tau_sent_Nm: float,
    controller: str,
    terms: dict[str, float],
) -> dict[str, Any]:
    """/control: the controller's inputs, terms, and the torque asked and sent."""
    return {
        "theta_rad": theta_rad,
        "theta_dot_rad_s": theta_dot_rad_s,
        "phi_dot_rad_s": phi_dot_rad_s,
        "phi_dot_ref_rad_s": phi_dot_ref_rad_s,
        "tau_asked_Nm": tau_asked_Nm,
        "tau_sent_Nm": tau_sent_Nm,
        "controller": controller,
        "terms": terms,
    }


def loop_message(
    *, cycle: int, period_us: float, compute_us: float, io_us: float, overrun: bool, missed: int
) -> dict[str, Any]:
    """/loop: one cycle's timing."""
    return {
        "cycle": cycle,
        "period_us": period_us,
        "compute_us": compute_us,
        "io_us": io_us,
        "overrun": overrun,
        "missed": missed,
    }


def truth_message(
    *,
    phi_rad: float,
    theta_rad: float,
    phi_dot_rad_s: float,
    theta_dot_rad_s: float,
    tau_Nm: float,
    tau_push_Nm: float,
) -> dict[str, Any]:
    """/plant/truth: the emulated or simulated plant's exact state and torques."""
    return {
        "phi_rad": phi_rad,
        "theta_rad": theta_rad,
        "phi_dot_rad_s": phi_dot_rad_s,
        "theta_dot_rad_s": theta_dot_rad_s,
        "tau_Nm": tau_Nm,
        "tau_push_Nm": tau_push_Nm,
    }


def encode_message(message: dict[str, Any]) -> bytes:
    """Compact JSON; a NaN or infinity (not valid JSON) is written as null."""
    try:
        return _encode_strict(message).encode()
    except ValueError:
        return _encode_strict(_finite_or_null(message)).encode()


def default_versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    found = {"twip-hil": __version__, "python": platform.python_version()}
    for package in ("mcap", "numpy", "pyserial", "zstandard"):
        try:
            found[package] = version(package)
        except PackageNotFoundError:
            continue
    return found


def active_path_for(path: Path) -> Path:
    return path.with_name(path.name + ACTIVE_SUFFIX)


class Recorder:
    """Records one run to ``path`` (via ``path.mcap.active``; see the module docstring).

    ``metadata`` goes into the ``twip-hil.run`` record; non-string values are JSON-encoded,
    and the clock anchors (and ``clock``/``versions`` when absent) are added here.
    """

    def __init__(
        self,
        path: Path | str,
        clock: Clock,
        metadata: dict[str, Any],
        *,
        chunk_size_bytes: int = CHUNK_SIZE_BYTES,
        flush_interval_s: float = FLUSH_INTERVAL_S,
        fsync: bool = False,
    ) -> None:
        self.path = Path(path)
        self.active_path = active_path_for(self.path)
        self._clock = clock
        self._flush_interval_s = flush_interval_s
        self._fsync = fsync
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._file = open(self.active_path, "xb")  # noqa: SIM115 - closed in close()
        except FileExistsError:
            raise FileExistsError(
                f"{self.active_path} exists: an unfinished log; "
                "salvage it with `twip-hil recover` or remove it"
            ) from None
        self._writer = Writer(
            self._file, chunk_size=chunk_size_bytes, compression=CompressionType.ZSTD
        )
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

        self._lock = threading.RLock()
        self._owner: int | None = None  # thread inside the writer, for signal-safe close
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._sequence: dict[int, int] = {}
        self._closed = False
        self._close_pending = False
        self._pending_signal: int | None = None
        self._damaged = False
        self._failure: OSError | None = None
        self._dirty = False
        self._taps: list[tuple[str, bytes, float]] = []  # tapped chunks not yet written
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
        self._write_encoded(topic, encode_message(message), t_s)

    def event(self, level: str, name: str, message: str, t_s: float | None = None) -> None:
        """Log a foxglove.Log on /events; the file and line are the caller's."""
        t = self._clock.now() if t_s is None else t_s
        ns = self.log_time_ns(t)
        caller = sys._getframe(1)
        log = {
            "timestamp": {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000},
            "level": LOG_LEVELS.get(level.lower(), 0),
            "message": message,
            "name": name,
            "file": Path(caller.f_code.co_filename).name,
            "line": caller.f_lineno,
        }
        self._write_encoded("/events", encode_message(log), t)

    def tap(self, port: Any, role: str) -> TappedPort:
        """Wrap a pyserial-like port so every chunk read or written is logged raw."""
        return TappedPort(port, self, role)

    def _write_raw(self, topic: str, data: bytes, t_s: float) -> None:
        """Queue a tapped chunk; it is written with the next message (or flush, or close).

        A tap runs between the bytes of a handshake, where every microsecond is the line's:
        the control loop writes its cycle's messages after the exchange, and the chunks
        queued during it go into the log then, in order, with their own times.
        """
        self._taps.append((topic, data, t_s))

    def _write_taps_locked(self) -> None:
        taps, self._taps = self._taps, []
        for topic, data, t_s in taps:
            # base64 needs no JSON escaping, so the serial taps skip the encoder.
            self._add_locked(topic, b'{"data":"' + base64.b64encode(data) + b'"}', t_s)

    def _write_encoded(self, topic: str, data: bytes, t_s: float | None) -> None:
        t = self._clock.now() if t_s is None else t_s
        with self._lock:
            self._owner = threading.get_ident()
            try:
                if self._failure is not None:
                    failure, self._failure = self._failure, None
                    raise failure
                if self._closed or self._damaged:
                    self.dropped_after_close += 1
                    return
                if topic not in self._channels:
                    schema_for_topic(topic)  # a foreign topic is refused before any write
                try:
                    if self._taps:
                        self._write_taps_locked()
                    self._add_locked(topic, data, t)
                    if t - self._last_flush_log_s >= self._flush_interval_s or (
                        time.monotonic() - self._last_flush_wall_s >= self._flush_interval_s
                    ):
                        self._flush_locked(t)
                except BaseException:
                    self._damaged = True  # the writer may hold half a record: never finish it
                    raise
            finally:
                self._owner = None
        if self._close_pending or self._pending_signal is not None:
            self._after_interrupted_write()

    def _add_locked(self, topic: str, data: bytes, t_s: float) -> None:
        ns = self.log_time_ns(t_s)
        channel = self._channels.get(topic)
        if channel is None:
            channel = self._register(schema_for_topic(topic), topic)
        sequence = self._sequence[channel] = self._sequence[channel] + 1
        self._writer.add_message(channel, ns, data, ns, sequence)
        self._dirty = True

    def _register(self, kind: str, topic: str) -> int:
        schema = self._schemas.get(kind)
        if schema is None:
            data = json.dumps(SCHEMAS[kind], separators=(",", ":")).encode()
            schema = self._schemas[kind] = self._writer.register_schema(kind, "jsonschema", data)
        channel = self._channels[topic] = self._writer.register_channel(topic, "json", schema)
        self._sequence[channel] = 0
        return channel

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
        if self._taps:
            self._write_taps_locked()
        self._writer.flush()
        if self._fsync:
            os.fsync(self._file.fileno())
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
                    if self._dirty or self._taps:
                        self._flush_locked(self._clock.now())
                    else:
                        self._last_flush_wall_s = time.monotonic()
                except OSError as error:
                    self._damaged = True
                    self._failure = error  # raised by the next write, on the loop's thread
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
                self._writer.finish()
                self._file.flush()
                os.fsync(self._file.fileno())
        finally:
            self._file.close()
        if not self._damaged:
            os.replace(self.active_path, self.path)
            _fsync_directory(self.path.parent)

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


class TappedPort:
    """A pyserial-like port whose every non-empty chunk read or written is logged.

    Reads go to ``/serial/<role>/rx`` stamped when they return, writes to
    ``/serial/<role>/tx`` stamped when they are issued. Anything else passes through.
    """

    def __init__(self, port: Any, recorder: Recorder, role: str) -> None:
        object.__setattr__(self, "_port", port)
        object.__setattr__(self, "_recorder", recorder)
        object.__setattr__(self, "_clock", recorder._clock)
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
            self._recorder._write_raw(self._tx_topic, chunk, t)
        return written

    def _logged_rx(self, data: bytes) -> bytes:
        if data:
            self._recorder._write_raw(self._rx_topic, bytes(data), self._clock.now())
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
