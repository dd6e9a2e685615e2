"""One RS-232 line to an EPOS (or to the gateway EPOS reaching the others): its queue of
requests, each run as a handshake transaction, retried on a failure of the line."""

from __future__ import annotations

import math
import time
from collections import deque
from typing import Any

from protocols import BITS_PER_BYTE, epos
from twip_hil.host.drivers.errors import LineLost
from twip_hil.host.drivers.ports import Port, drain, read_available, write


class Pending:
    """One request queued on a line; ``outcome`` is set when it is answered or given up.

    It is tried ``retries + 1`` times, or, with ``budget_s``, again and again until that
    long has passed since its first try.
    """

    __slots__ = ("budget_s", "failures", "frame", "give_up_s", "outcome", "request", "retries")

    def __init__(
        self,
        request: epos.Request,
        retries: int,
        budget_s: float | None = None,
        frame: bytes | None = None,
    ):
        self.request = request
        self.frame = frame  # the request's bytes, if built already (a cycle's, built once)
        self.retries = retries
        self.budget_s = budget_s
        self.give_up_s = -math.inf  # monotonic time after which no try begins (budget_s)
        self.outcome: epos.Outcome | None = None
        self.failures: list[str] = []

    @property
    def done(self) -> bool:
        return self.outcome is not None


class EposLine:
    """One RS-232 line to an EPOS, or to the gateway EPOS that reaches the others by node id.

    Runs the queued transactions one after another. A transaction that fails on the line
    (negative ack, rejected frame, bad CRC, timeout) is retried ``retries`` times, then its
    ``outcome`` is the failure. Each failure is reported through ``on_error``. A port that
    raises loses the line (``lost`` says why): everything queued fails at once, and the
    ``on_lost`` callback (the exchange serving the line) stops watching it.
    """

    def __init__(
        self,
        port: Port,
        role: str,
        *,
        retries: int = 2,
        on_error: Any = None,
        pipelined: bool = False,
        baud: int | None = None,
    ):
        self.port = port
        self.role = role
        self.retries = retries
        self.pipelined = pipelined
        self._byte_s = BITS_PER_BYTE / baud if baud else 0.0
        # (time.monotonic) no answer to the bytes last written can be in before then: they
        # take their wire time, and so does the first byte back. 0: unknown baud.
        self.quiet_until = 0.0
        self.on_error = on_error
        self.errors = 0
        self.lost: str | None = None
        self.on_lost: Any = None
        self._queue: deque[Pending] = deque()
        self._current: Pending | None = None
        # Plain attributes, not properties: the exchange reads them on every turn.
        self.busy = False  # a transaction under way or queued
        self.tx: epos.HostTransaction | None = None  # the transaction under way
        self._timeout_s = epos.DEFAULT_TIMEOUT_S
        # What the handshake has for the device, written once the line has been fed: a
        # transaction's end-ack goes with the next one's opcode. On the wire
        # they go back to back either way (the UART is still sending the one when the other
        # comes), and one write less is a system call less here and a wake-up less on the
        # device's side.
        self._out = b""

    def fileno(self) -> int:
        return self.port.fileno()

    def __len__(self) -> int:
        """Transactions not yet settled."""
        return len(self._queue) + (self._current is not None)

    @property
    def step_began_s(self) -> float | None:
        """When the current handshake step began (its deadline less its timeout)."""
        tx = self.tx
        return tx.deadline - tx.timeout_s if tx is not None and tx.deadline is not None else None

    def expire(self, now: float) -> None:
        """End the current handshake step's wait now, as its deadline would have."""
        tx = self.tx
        if tx is not None and tx.deadline is not None:
            if now < tx.deadline:
                tx.deadline = now
            self.feed(b"", now)

    def postpone(self, deadline: float) -> None:
        """Move the current handshake step's deadline to no earlier than ``deadline``."""
        if self.tx is not None and self.tx.deadline is not None:
            self.tx.deadline = max(self.tx.deadline, deadline)

    def submit(
        self,
        request: epos.Request,
        retries: int | None = None,
        *,
        budget_s: float | None = None,
        frame: bytes | None = None,
    ) -> Pending:
        """Queue ``request`` (sent as ``frame`` if its bytes are built already): tried
        ``retries + 1`` times (default: the line's), or, with ``budget_s``, until that long
        after its first try."""
        if budget_s is not None:
            retries = 0
        pending = Pending(request, self.retries if retries is None else retries, budget_s, frame)
        self._queue.append(pending)
        self.busy = True
        return pending

    def start(self, now: float, timeout_s: float) -> None:
        """Begin the next queued transaction if the line is free (its first bytes wait for
        ``flush``)."""
        self._timeout_s = timeout_s
        if self._current is None and self._queue:
            self._current = self._queue.popleft()
            self._begin(now)

    def _begin(self, now: float) -> None:
        pending = self._current
        assert pending is not None
        if pending.budget_s is not None and not pending.failures:
            pending.give_up_s = now + pending.budget_s
        self.tx = epos.HostTransaction(
            pending.request,
            timeout_s=self._timeout_s,
            pipelined=self.pipelined,
            frame=pending.frame,
        )
        self._out += self.tx.start(now)

    def flush(self, now: float) -> None:
        """Write the bytes the handshake has for the device (if any)."""
        if self._out:
            try:
                self._flush(now)
            except LineLost as exc:
                self._lose(exc)

    def _flush(self, now: float) -> None:
        data = self._out
        if not data:
            return
        self._out = b""
        write(self.port, data, self.role)
        self.quiet_until = now + (len(data) + 1) * self._byte_s

    def receive(self, now: float) -> None:
        """The port is readable: read what came, advance the transaction with it, and write
        what it has next."""
        try:
            data = read_available(self.port, self.role)
        except LineLost as exc:
            self._lose(exc)
            return
        self.feed(data, now)

    def feed(self, data: bytes, now: float) -> None:
        """Bytes arrived (or, with ``b""``, time passed): advance the transaction, and write
        what it has for the device (the end-ack with the next transaction's opcode)."""
        tx = self.tx
        if tx is None:
            return  # stray bytes between transactions; the next one resynchronises
        out = tx.receive_data(data, now)
        try:
            if tx.outcome is not None:  # done: the next transaction's opcode goes with ``out``
                self._out += out
                self._settle(tx.outcome, now)
                out, self._out = self._out, b""
            if out:
                write(self.port, out, self.role)
                self.quiet_until = now + (len(out) + 1) * self._byte_s
        except LineLost as exc:
            self._lose(exc)

    def _settle(self, outcome: epos.Outcome | None, now: float) -> None:
        pending = self._current
        assert pending is not None and outcome is not None
        if isinstance(outcome, epos.TransactionFailure):
            self.errors += 1
            pending.failures.append(str(outcome))
            if self.on_error is not None:
                self.on_error(self.role, f"{describe_request(pending.request)}: {outcome}")
            self._flush(now)  # a failed try's last bytes go alone, before anything else
            if len(pending.failures) <= pending.retries or now < pending.give_up_s:
                # A late answer to the try given up must not be read as the retry's.
                drain(self.port, self.role, quiet_s=0.01, limit_s=self._timeout_s)
                self._begin(time.monotonic())
                return
        pending.outcome = outcome
        self._current = None
        self.tx = None
        self.busy = bool(self._queue)
        self.start(now, self._timeout_s)

    def abandon(self, reason: str) -> None:
        """Give up the transaction under way and the queue (the cycle ran out of time)."""
        for pending in ([self._current] if self._current else []) + list(self._queue):
            pending.failures.append(reason)
            pending.outcome = epos.Timeout(self.tx.step if self.tx else epos.HostStep.NOT_STARTED)
        self._queue.clear()
        self._current = None
        self.tx = None
        self.busy = False
        self._out = b""

    def _lose(self, exc: LineLost) -> None:
        first = self.lost is None
        self.lost = str(exc)
        if self.busy and self.on_error is not None:
            self.on_error(self.role, self.lost)
        self.abandon(self.lost)
        if first and self.on_lost is not None:
            self.on_lost(self)


def describe_request(request: epos.Request) -> str:
    entry = epos.OBJECTS.get((getattr(request, "index", -1), getattr(request, "subindex", -1)))
    name = f" {entry.name}" if entry else ""
    kind = type(request).__name__
    if hasattr(request, "index"):
        return f"{kind} 0x{request.index:04X}-{request.subindex:02X}{name}"
    return kind
