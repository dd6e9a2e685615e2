"""The live view's server process: foxglove-sdk's WebSocket server, fed by the host over a
socket pair, at a lower CPU priority than the run (nice +10).

The SDK's threads cost the host's process hundreds of microseconds of CPU a cycle, and on a
machine with few cores the loop lost cycles to them. Here they run in a process of their own
at nice +10: where the server and a busy task at nice 0 share a core, the scheduler gives the
server about a tenth of it (the kernel's CFS weights, 110 against 1024), so the loop keeps
most of the core and the viewer is throttled, never starved. SCHED_IDLE, which this once was,
runs a thread only on a core nothing else wants: beside any busy process the server never
started, and ``run --live`` could not run at all. The server starts (the interpreter, the
SDK's import) at the run's priority, before the run's loop begins, and lowers every thread
of its own once it listens.

Started by ``live.LiveView`` as ``python -m twip_hil.record.liveserver FD HOST PORT PPID``.
FD is one end of an AF_UNIX SOCK_SEQPACKET pair: every datagram is one whole batch (a kind
byte, then a ``marshal`` payload), so the host never sends half a batch. The first datagram
back tells the host where the server listens, or why it could not. The process ends when the
host shuts the pair or closes its end (exit, SIGKILL), or when its parent process is gone.
"""

from __future__ import annotations

import contextlib
import importlib
import json
import logging
import marshal
import os
import signal
import socket
import sys
from typing import Any

ADVERTISE = b"A"  # payload: [topic, ...]
MESSAGES = b"M"  # payload: [(topic, json bytes, log_time_ns), ...]
LISTENING = b"P"  # child -> host: the port, as decimal text
FAILED = b"E"  # child -> host: one line on why it cannot serve
MAX_DATAGRAM_BYTES = 1 << 20  # a batch larger than this is dropped by the host
PARENT_CHECK_S = 1.0  # how often an idle server looks whether its parent still lives
NO_SDK = "the live view needs foxglove-sdk: pip install 'twip-hil[live]'"
BACKLOG_MESSAGES = 1024  # per viewer; beyond it the SDK drops that viewer's oldest
NICE = 10  # the server's threads' nice value: throttled beside busy work, never starved


def host_port(host: str, port: int) -> str:
    """``HOST:PORT`` as a URL writes it: an IPv6 address in brackets (RFC 3986, 3.2.2)."""
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


def lower_priority() -> None:
    """Every thread of this process to at least NICE (on Linux a nice value is a thread's
    own: the SDK's threads, already started, must each be set; threads they start inherit
    it). A thread that ends meanwhile, or a system that refuses, leaves it as it was."""
    try:
        tids = [int(tid) for tid in os.listdir("/proc/self/task")]
    except OSError:  # no /proc: this thread only, which the rest are started from
        tids = [0]
    for tid in tids:
        with contextlib.suppress(OSError):
            os.setpriority(os.PRIO_PROCESS, tid, max(NICE, os.getpriority(os.PRIO_PROCESS, tid)))


def serve(sock: socket.socket, host: str, port: int, parent_pid: int) -> int:
    """Serve until the host goes; returns the exit status (1 if the server never started)."""
    # Now, not on the first message: this import (numpy with it) takes a CPU-heavy while.
    importlib.import_module("twip_hil.record.schemas")
    try:
        import foxglove
    except ImportError:
        sock.send(FAILED + NO_SDK.encode())
        return 1
    # The SDK logs a viewer that closes its tab as an error: not the run's business.
    logging.getLogger("foxglove").setLevel(logging.CRITICAL)
    context = foxglove.Context()
    try:
        server = foxglove.start_server(
            name="twip-hil",
            host=host,
            port=port,
            context=context,
            message_backlog_size=BACKLOG_MESSAGES,
        )
    except Exception as exc:  # the SDK raises its own error types
        text = " ".join(str(exc).split())
        sock.send(
            FAILED + f"cannot serve the live view on {host_port(host, port)}: {text}".encode()
        )
        return 1
    lower_priority()  # before the host hears of it: the run's loop starts after that
    try:
        sock.send(LISTENING + str(server.port).encode())
        _relay(sock, _Channels(foxglove, context), parent_pid)
    finally:
        server.stop()
    return 0


class _Channels(dict):
    """topic -> the SDK's channel, made on first use with the log's schema for the topic."""

    def __init__(self, foxglove: Any, context: Any) -> None:
        super().__init__()
        self._foxglove, self._context = foxglove, context

    def __missing__(self, topic: str) -> Any:
        from twip_hil.record.schemas import SCHEMAS, schema_for_topic

        kind = schema_for_topic(topic)
        schema = self._foxglove.Schema(
            name=kind,
            encoding="jsonschema",
            data=json.dumps(SCHEMAS[kind], separators=(",", ":")).encode(),
        )
        channel = self[topic] = self._foxglove.Channel(
            topic, schema=schema, message_encoding="json", context=self._context
        )
        return channel


def _relay(sock: socket.socket, channels: _Channels, parent_pid: int) -> None:
    """Each batch from the host to the SDK's channels, until the host is gone."""
    buffer = bytearray(MAX_DATAGRAM_BYTES)
    view = memoryview(buffer)
    sock.settimeout(PARENT_CHECK_S)
    while True:
        try:
            n = sock.recv_into(buffer)
        except TimeoutError:
            if os.getppid() != parent_pid:  # reparented: the host died without closing
                return
            continue
        except OSError:
            return
        if n == 0:  # the host shut the pair or closed its end
            return
        payload = marshal.loads(view[1:n])
        if buffer[0] == ADVERTISE[0]:
            for topic in payload:
                with contextlib.suppress(ValueError):  # a topic the log has no schema for
                    channels[topic]  # made, and so advertised, now
            continue
        for topic, data, log_time_ns in payload:
            try:
                channels[topic].log(data, log_time=log_time_ns)
            except Exception:  # a topic without a schema, an SDK error: the rest still go
                continue


def main(argv: list[str]) -> int:
    fd, host, port, parent_pid = argv
    # The terminal's Ctrl-C and hang-up go to the host, which finishes its run and then
    # closes the pair; the server must keep serving until then.
    for signum in (signal.SIGINT, signal.SIGHUP):
        signal.signal(signum, signal.SIG_IGN)
    sock = socket.socket(fileno=int(fd))
    try:
        return serve(sock, host, int(port), int(parent_pid))
    finally:
        sock.close()


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
