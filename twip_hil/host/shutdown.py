"""The safe stop: every drive that can be reached ends at zero current, its power stage off.

Whatever ended the run, each drive gets its own requests on its own line: the zero setpoint
(0x2030 = 0), the shutdown controlword (0x6040 = 0x0006: power stage off) and a read of the
statusword (0x6041) to confirm it. All lines are served at once through the ``Exchange``, so
a dead line never holds up a live one, and a port that raises loses only its own line.

Each request is retried on its own time budget (``[drives] shutdown_timeout_s``), not on the
loop's cycle timeouts, and a request that ran out of budget does not stop the next: a drive
silent for a moment (a stalled adapter, a frozen emulator) is still reached, since the zero,
the disable and the read-back each wait that long. A drive that answers but is not yet
confirmed gets the requests again (``ROUNDS`` in all). A drive counts as disabled only once
its statusword shows the power stage off; one that never does is unreachable and keeps
whatever setpoint it last took: EPOS drives do not zero their current when the host falls
silent, so such a drive needs its power cut by hand.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

from protocols import epos
from twip_hil.host.drivers import EposDrive, Exchange, Pending, describe_request

ROUNDS = 3
MIN_STEP_S = 0.1  # a handshake step's bound while stopping, at the least ...
FRAME_MARGIN_S = 0.05  # ... and this much past the drive's RS-232 frame timeout
# Power stage off: the states a shutdown may leave a drive in (fault: the drive cut it).
DISABLED_STATES = frozenset(
    {
        epos.DriveState.NOT_READY_TO_SWITCH_ON,
        epos.DriveState.SWITCH_ON_DISABLED,
        epos.DriveState.READY_TO_SWITCH_ON,
        epos.DriveState.FAULT,
    }
)
CommandLog = Callable[[str, dict[str, Any]], None]  # (role, /drive/<role>/command message)


@dataclass(frozen=True)
class DriveEnd:
    """How the shutdown left one drive."""

    role: str
    disabled: bool  # its statusword, read back, shows the power stage off
    setpoint_mA: int | None  # the last setpoint it acknowledged (0 once the zero was)
    zeroed: bool  # the zero setpoint was acknowledged
    statusword: int | None
    problem: str | None  # the last failure, if any
    unconfirmed_mA: int | None = None  # a later setpoint asked, never acknowledged
    ever_enabled: bool = True  # this run enabled it (or may have), or found it on: it may
    # drive its motor; one never enabled holds no current and needs no power cut

    @property
    def state(self) -> str:
        return "disabled" if self.disabled else "unreachable"

    def reason(self) -> str:
        """The one-line fault reason for a drive left unreachable that may be on: what it
        holds, as far as its acknowledgements tell."""
        if self.setpoint_mA is None:
            held = "setpoint unknown"
        else:
            held = f"last acknowledged setpoint {self.setpoint_mA} mA"
        if self.unconfirmed_mA is not None and self.unconfirmed_mA != self.setpoint_mA:
            held += f" ({self.unconfirmed_mA} mA asked after it, unconfirmed)"
        return f"{self.role} drive unreachable, {held}: cut its power"


class _DriveStop:
    """One drive's progress through the stop: what it has confirmed, what is still due."""

    def __init__(self, drive: EposDrive, *, write: bool) -> None:
        self.drive = drive
        self.write = write  # send the zero and the disable (a dry run: only to a drive found on)
        self.zeroed = False
        self.disabled = False
        self.statusword: int | None = None
        self.problem: str | None = None
        self.finished = False
        self._queued: list[tuple[str, Pending]] = []

    def queue(self, phase: str, budget_s: float) -> None:
        """Queue this round's request of ``phase``: the zero and the disable go out together
        every round until confirmed (both are harmless again), the read-back always."""
        node = self.drive.node_id
        if phase == "zero" and self.write:
            request = epos.CURRENT_SETTING.write(0, node)
        elif phase == "disable" and self.write:
            request = epos.CONTROLWORD.write(epos.Controlword.SHUTDOWN, node)
        elif phase == "status":
            request = epos.STATUSWORD.read(node)
        else:
            return
        self._queued.append((phase, self.drive.line.submit(request, budget_s=budget_s)))

    def settle(self, log: CommandLog | None) -> None:
        """Take this round's answers (logging the zero and the disable sent, as the loop logs
        its setpoints: after the exchange); finished once confirmed, or when nothing
        answered."""
        if log is not None and any(phase == "disable" for phase, _ in self._queued):
            log(self.drive.role, {"current_mA": 0, "controlword": int(epos.Controlword.SHUTDOWN)})
        answered = False
        for phase, pending in self._queued:
            outcome = pending.outcome
            if outcome is None or isinstance(outcome, epos.TransactionFailure):
                self.problem = pending.failures[-1] if pending.failures else "not answered"
                continue
            answered = True
            if not isinstance(outcome, epos.Acknowledged) and not outcome.ok:
                code = outcome.error_code
                self.problem = (
                    f"{self.drive.role}: {describe_request(pending.request)} refused: "
                    f"0x{code:08X} {epos.abort_message(code)}"
                )
                continue
            if phase == "zero":
                self.zeroed = True
                self.drive.held(0)
            elif phase == "status":
                assert isinstance(outcome, epos.ReadObjectResponse)
                self.statusword = epos.STATUSWORD.decode(outcome.data)
                self.disabled = epos.decode_statusword(self.statusword) in DISABLED_STATES
                self.drive.ever_enabled |= not self.disabled
                self.write = self.write or not self.disabled
        self._queued = []
        lost = self.drive.line.lost
        if lost is not None:
            self.problem = lost
        confirmed = self.disabled and (self.zeroed or not self.write)
        self.finished = confirmed or not answered or lost is not None

    def end(self) -> DriveEnd:
        d = self.drive
        if self.statusword is not None:
            d.enabled = not self.disabled
        return DriveEnd(
            d.role,
            self.disabled,
            d.setpoint_mA,
            self.zeroed,
            self.statusword,
            self.problem,
            d.unconfirmed_mA,
            d.ever_enabled,
        )


def stop_drives(
    exchange: Exchange,
    drives: Iterable[EposDrive],
    *,
    budget_s: float,
    step_timeout_s: float,
    write: bool = True,
    log: CommandLog | None = None,
) -> list[DriveEnd]:
    """Zero and disable ``drives`` (module docstring); ``write=False`` (a dry run) only
    reads their statusword, and stops only a drive it finds enabled. ``log`` is told every
    zero and disable sent. Never raises for a line or a drive that fails."""
    stops = [_DriveStop(d, write=write) for d in drives]
    lines = list(dict.fromkeys(s.drive.line for s in stops))
    for line in lines:  # whatever the loop left under way or unread is void now
        line.abandon("shutting down")
        with contextlib.suppress(Exception):  # a port that raises here fails its writes too
            line.port.reset_input_buffer()
    for _ in range(ROUNDS):
        todo = [s for s in stops if not s.finished]
        if not todo:
            break
        for phase in ("zero", "disable", "status"):  # interleaved on a shared gateway line
            for stop in todo:
                stop.queue(phase, budget_s)
        longest = max(len(line) for line in lines)
        # Every request's budget, and the last try begun inside it (four handshake steps and
        # the drain before it), in a row on the longest queue.
        exchange.run(step_timeout_s, within_s=longest * (budget_s + 5 * step_timeout_s))
        for stop in todo:
            stop.settle(log)
    return [s.end() for s in stops]


def step_timeout_s(frame_timeout_ms: int) -> float:
    """A handshake step's bound while stopping: past the drive's frame timeout, so that a
    drive left mid-frame has dropped it before the retry, and at least MIN_STEP_S."""
    return max(MIN_STEP_S, frame_timeout_ms / 1000.0 + FRAME_MARGIN_S)
