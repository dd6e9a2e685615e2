"""The live view: the log's topics served over the Foxglove WebSocket protocol as they are
written (``run --live``), or a recorded log played back at its own pace (``replay --live``).

The foxglove-sdk package (an optional extra, ``twip-hil[live]``) runs the server on its own
threads, outside the interpreter. The recorder hands it each message's JSON bytes, already
encoded for the log, with one call that never waits on the network: the server keeps a bounded
queue per viewer and drops that viewer's oldest message when it falls behind. A slow, stalled
or vanished viewer therefore costs the loop nothing but that hand-over.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from pathlib import Path
from typing import Any

from twip_hil.record.schemas import SCHEMAS, schema_for_topic

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
INSTALL_HINT = "pip install 'twip-hil[live]'"
BACKLOG_MESSAGES = 1024  # per viewer; beyond it the oldest is dropped


class LiveUnavailable(RuntimeError):
    """foxglove-sdk is not installed, or the server cannot listen where asked."""


def parse_address(text: str) -> tuple[str, int]:
    """``[HOST:]PORT`` -> (host, port), loopback unless a host is given. ValueError if bad."""
    host, sep, port_text = text.rpartition(":")
    host = host.strip("[]") if sep else DEFAULT_HOST
    try:
        port = int(port_text)
    except ValueError:
        raise ValueError(f"bad --live {text!r}: expected [HOST:]PORT, e.g. 8765") from None
    if not 0 <= port <= 65535 or (sep and not host):
        raise ValueError(f"bad --live {text!r}: expected [HOST:]PORT with PORT 0..65535")
    return host, port


def _foxglove() -> Any:
    try:
        import foxglove
    except ImportError:
        raise LiveUnavailable(f"the live view needs foxglove-sdk: {INSTALL_HINT}") from None
    return foxglove


class LiveView:
    """A Foxglove WebSocket server publishing the log's topics with the log's schemas.

    ``publish`` may be called from any thread; an error inside it is counted, never raised,
    so the live view cannot break a run or its log.
    """

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, **server: Any):
        foxglove = _foxglove()
        self._foxglove = foxglove
        # The SDK logs a viewer that closes its tab as an error: not the run's business.
        logging.getLogger("foxglove").setLevel(logging.CRITICAL)
        self._context = foxglove.Context()
        try:
            self._server = foxglove.start_server(
                name="twip-hil",
                host=host,
                port=port,
                context=self._context,
                message_backlog_size=BACKLOG_MESSAGES,
                **server,
            )
        except Exception as exc:  # the SDK raises its own error types
            raise LiveUnavailable(f"cannot serve the live view on {host}:{port}: {exc}") from None
        self.host = host
        self.port = self._server.port
        self._channels: dict[str, Any] = {}
        self._lock = threading.Lock()
        self.errors = 0

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def _channel(self, topic: str) -> Any:
        with self._lock:
            channel = self._channels.get(topic)
            if channel is None:
                kind = schema_for_topic(topic)
                schema = self._foxglove.Schema(
                    name=kind,
                    encoding="jsonschema",
                    data=json.dumps(SCHEMAS[kind], separators=(",", ":")).encode(),
                )
                channel = self._foxglove.Channel(
                    topic, schema=schema, message_encoding="json", context=self._context
                )
                self._channels[topic] = channel
            return channel

    def advertise(self, topics: list[str]) -> None:
        """Offer these topics now, before their first message: a viewer that connects sees
        them all at once, rather than a channel appear while it subscribes to the others."""
        for topic in topics:
            self._channel(topic)

    def publish(self, topic: str, data: bytes, log_time_ns: int) -> None:
        """Hand one message (its JSON bytes) to the server; returns at once."""
        try:
            channel = self._channels.get(topic) or self._channel(topic)
            channel.log(data, log_time=log_time_ns)
        except Exception:
            self.errors += 1

    def close(self) -> None:
        """Stop serving; idempotent."""
        server, self._server = self._server, None
        if server is not None:
            server.stop()


def replay_live(
    path: Path | str,
    host: str,
    port: int,
    *,
    speed: float = 1.0,
    stop: threading.Event | None = None,
    on_ready: Any = None,
) -> int:
    """Serve a recorded log's messages at ``speed`` times their recorded pace, each with its
    own log time; returns how many were sent. ``stop`` ends it early."""
    from twip_hil.record.logread import read_log

    log = read_log(path)
    messages = sorted(
        (ns, n, topic, data) for topic, kept in log.raw.items() for ns, n, data in kept
    )
    view = LiveView(host, port)
    view.advertise([topic for topic in log.raw if _known(topic)])
    stop = stop or threading.Event()
    sent = 0
    try:
        if on_ready is not None:
            on_ready(view)
        if not messages:
            return 0
        first_ns, start = messages[0][0], time.monotonic()
        for ns, _, topic, data in messages:
            due = start + (ns - first_ns) / 1e9 / speed
            if stop.wait(max(0.0, due - time.monotonic())):
                break
            view.publish(topic, data, ns)
            sent += 1
    finally:
        view.close()
    return sent


def _known(topic: str) -> bool:
    try:
        schema_for_topic(topic)
    except ValueError:
        return False
    return True
