"""The live view: the log's topics served over the Foxglove WebSocket protocol as they are
written (``run --live``), or a recorded log played back at its own pace (``replay --live``).

foxglove-sdk's server (an optional extra, ``twip-hil[live]``) runs in a process of its own at
a lower CPU priority than the run (nice +10, ``liveserver``): in the host's process its threads took
CPU, and cycles, from the loop. The recorder hands this view each write's messages, already encoded
for the log, as one batch; the view gathers them and sends them every SEND_INTERVAL_S as one
datagram, without waiting: when the socket to the server is full it drops them and counts
them (``dropped``). Every wake-up costs the server far more than the messages it brings, hence
the gathering. The server keeps a bounded queue per viewer and drops that viewer's oldest
message when it falls behind. A slow, stalled or vanished viewer, or a starved server,
therefore costs the loop nothing but a list append a write and a non-blocking send every
SEND_INTERVAL_S.
"""

from __future__ import annotations

import contextlib
import errno
import importlib.util
import itertools
import marshal
import os
import select
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from twip_hil.errors import UsageError
from twip_hil.record import liveserver
from twip_hil.record.schemas import schema_for_topic

if TYPE_CHECKING:
    from twip_hil.record.logread import Progress

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
SEND_INTERVAL_S = 0.03  # a viewer's frame or two; the server wakes ~33 times a second
BATCH_MESSAGES = 512  # or sooner: a burst stays a datagram the socket can take whole
SEND_BUFFER_BYTES = 1 << 20  # batches the server may fall behind by before they are dropped
START_TIMEOUT_S = 30.0  # the server's interpreter start and the SDK's import, on a busy machine
STOP_TIMEOUT_S = 5.0

Message = tuple[str, bytes, int]  # topic, JSON bytes, log time (ns)


class LiveUnavailable(UsageError):
    """foxglove-sdk is not installed, or the server cannot listen where asked."""


def parse_address(text: str) -> tuple[str, int]:
    """``[HOST:]PORT`` -> (host, port), loopback unless a host is given; an IPv6 host with or
    without brackets (``[::1]:8765``, ``::1:8765``). ValueError if bad."""
    host, sep, port_text = text.rpartition(":")
    bracketed = host.startswith("["), host.endswith("]")
    try:
        if bracketed[0] != bracketed[1]:
            raise ValueError
        port = int(port_text)
    except ValueError:
        raise UsageError(f"bad --live {text!r}: expected [HOST:]PORT, e.g. 8765") from None
    host = host[1:-1] if all(bracketed) else host if sep else DEFAULT_HOST
    if not 0 <= port <= 65535 or (sep and not host):
        raise UsageError(f"bad --live {text!r}: expected [HOST:]PORT with PORT 0..65535")
    return host, port


class LiveView:
    """A Foxglove WebSocket server, in a process of its own, publishing the log's topics with
    the log's schemas.

    Listening when the constructor returns; LiveUnavailable (one line) if foxglove-sdk is
    missing or the server cannot listen there. ``publish`` never blocks and never raises:
    what it cannot hand over is counted in ``dropped`` (the server fell behind) or ``errors``
    (the server is gone), so the live view cannot break a run or its log. Calls must not
    overlap (the recorder makes them under its lock).
    """

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT):
        if importlib.util.find_spec("foxglove") is None:
            raise LiveUnavailable(liveserver.NO_SDK)
        try:
            self._sock, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
            with contextlib.suppress(OSError):
                self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SEND_BUFFER_BYTES)
            with theirs:
                self._process = subprocess.Popen(
                    [sys.executable, "-m", liveserver.__name__, str(theirs.fileno()), host,
                     str(port), str(os.getpid())],
                    pass_fds=(theirs.fileno(),),
                    stdin=subprocess.DEVNULL,
                    stdout=subprocess.DEVNULL,
                )  # fmt: skip
        except OSError as exc:  # no SOCK_SEQPACKET (not Linux), no process to be had
            raise LiveUnavailable(f"cannot start the live view's server: {exc}") from None
        self._closed = False
        self._pending: list[Message] = []
        self._due_s = 0.0  # when the pending messages go
        self.dropped = 0
        self.errors = 0
        reply = self._first_reply()
        if not reply.startswith(liveserver.LISTENING):
            self.close()
            raise LiveUnavailable(
                reply[1:].decode(errors="replace")
                if reply.startswith(liveserver.FAILED)
                else f"the live view's server on {liveserver.host_port(host, port)} did not start"
            )
        self.host = host
        self.port = int(reply[1:])
        self.pid = self._process.pid
        self._sock.setblocking(False)

    def _first_reply(self) -> bytes:
        """The server's first datagram (b"" if it ended or did not answer in time)."""
        readable, _, _ = select.select([self._sock], [], [], START_TIMEOUT_S)
        if not readable:
            return b""
        try:
            return self._sock.recv(4096)
        except OSError:
            return b""

    @property
    def url(self) -> str:
        return f"ws://{liveserver.host_port(self.host, self.port)}"

    def advertise(self, topics: list[str]) -> None:
        """Offer these topics now, before their first message: a viewer that connects sees
        them all at once, rather than a channel appear while it subscribes to the others."""
        self._send(liveserver.ADVERTISE + marshal.dumps(list(topics)), 0, wait=True)

    def publish(self, messages: list[Message]) -> None:
        """Queue messages for the server; returns at once. At most every SEND_INTERVAL_S,
        what is queued goes in one non-blocking send (the rest at the next call, or ``close``)."""
        self._pending += messages
        now_s = time.monotonic()
        if now_s >= self._due_s or len(self._pending) >= BATCH_MESSAGES:
            self._due_s = now_s + SEND_INTERVAL_S
            self._send_pending()

    def _send_pending(self) -> None:
        pending, self._pending = self._pending, []
        if pending:
            self._send(liveserver.MESSAGES + marshal.dumps(pending), len(pending), wait=False)

    def play(self, messages: list[Message]) -> None:
        """``publish``, but wait for room when the server is behind (a replay has the time)."""
        self._send(liveserver.MESSAGES + marshal.dumps(messages), len(messages), wait=True)

    def _send(self, datagram: bytes, count: int, *, wait: bool) -> None:
        if len(datagram) > liveserver.MAX_DATAGRAM_BYTES:
            self.dropped += count
            return
        while True:
            try:
                self._sock.send(datagram)
                return
            except BlockingIOError:
                if not wait:
                    self.dropped += count
                    return
                select.select([], [self._sock], [], STOP_TIMEOUT_S)
            except OSError as error:
                if error.errno == errno.EMSGSIZE:  # larger than the socket's whole buffer
                    self.dropped += count
                else:  # the server is gone, or the view closed
                    self.errors += count
                return

    def close(self) -> None:
        """Stop serving and wait for the server process to end; idempotent."""
        if self._closed:
            return
        self._closed = True
        self._send_pending()
        with contextlib.suppress(OSError):
            # Shut, not only closed: a process forked since holds a copy of this end.
            self._sock.shutdown(socket.SHUT_RDWR)
        self._sock.close()
        try:
            self._process.wait(STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self._process.kill()
            self._process.wait()


def replay_live(
    path: Path | str,
    host: str,
    port: int,
    *,
    speed: float = 1.0,
    stop: threading.Event | None = None,
    on_ready: Any = None,
    progress: Progress | None = None,
) -> int:
    """Serve a recorded log's messages at ``speed`` times their recorded pace, each with its
    own log time, those of one log time in one batch; returns how many were sent. ``stop``
    ends it early; ``progress``: as for ``read_log``."""
    from twip_hil.record.logread import read_log

    log = read_log(path, progress=progress)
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
        for ns, same_time in itertools.groupby(messages, key=lambda m: m[0]):
            due = start + (ns - first_ns) / 1e9 / speed
            if stop.wait(max(0.0, due - time.monotonic())):
                break
            batch = [(topic, data, ns) for _, _, topic, data in same_time]  # one cycle's
            view.play(batch)
            sent += len(batch)
    finally:
        view.close()
    return sent


def _known(topic: str) -> bool:
    try:
        schema_for_topic(topic)
    except ValueError:
        return False
    return True
