"""Both drives' share of a cycle: the transactions queued, and what came of them.

Each cycle writes both current setpoints and reads both velocities back; every
``[drives] status_every`` cycles the statusword takes the velocity's place, and half-way
between two such reads the actual current does (a third transaction would not fit a 100 Hz
cycle at 115200 baud). The loop keeps the latest velocity of each wheel.
"""

from __future__ import annotations

from typing import Any

from protocols import epos
from twip_hil.control.model import TwipParams
from twip_hil.host.config import DrivesConfig
from twip_hil.host.conventions import wheel_speed_rad_s
from twip_hil.host.drivers import EposDrive, Exchange, Pending
from twip_hil.host.loop.faults import Fault
from twip_hil.host.loop.robot import HostRobot

Queued = tuple[Pending | None, ...]  # (write, velocity, status, current): None if not queued
Messages = list[tuple[str, dict[str, Any]]]


class DriveCycle:
    """The two drives' transactions of each cycle, and the wheels' latest velocities."""

    def __init__(self, robot: HostRobot, drives: DrivesConfig, params: TwipParams) -> None:
        self._drives = (robot.left, robot.right)
        self._exchange: Exchange = robot.exchange
        self._status_every = drives.status_every
        self._params = params
        self._polarities = (drives.left_polarity, drives.right_polarity)
        self._topics = [
            (f"/drive/{d.role}/command", f"/drive/{d.role}/state") for d in self._drives
        ]
        self._queued: tuple[Queued, Queued] = ((), ())
        self.rpms = [0, 0]

    def read_velocities(self, timeout_s: float) -> None:
        """Both wheels' velocities before the first cycle."""
        self._queued = (
            self._drives[0].queue_cycle(None, False),
            self._drives[1].queue_cycle(None, False),
        )
        self._exchange.run(timeout_s)
        self.rpms = [settle(d, q)[0] or 0 for d, q in zip(self._drives, self._queued, strict=True)]

    @property
    def phi_dot_rad_s(self) -> float:
        """The wheels' mean velocity, from the latest read of each."""
        return wheel_speed_rad_s((self.rpms[0], self.rpms[1]), self._params, self._polarities)

    def queue(self, cycle: int, currents: tuple[int, int] | None) -> None:
        """Queue cycle ``cycle``'s transactions: the setpoints (None: none, a dry run), then
        each drive's read of the velocity, statusword or actual current."""
        every = self._status_every
        read_status = cycle % every == 0
        # The actual current half-way between two statusword reads, in the velocity's place.
        read_current = every > 1 and cycle % every == every // 2
        left, right = (None, None) if currents is None else currents
        self._queued = (
            self._drives[0].queue_cycle(left, read_status, read_current),
            self._drives[1].queue_cycle(right, read_status, read_current),
        )

    def commands(self, currents: tuple[int, int]) -> Messages:
        """/drive/<role>/command of the setpoints sent, whatever came of them: the drive may
        hold them now."""
        return [
            (command, {"current_mA": current_mA})
            for (command, _), current_mA in zip(self._topics, currents, strict=True)
        ]

    def settle(self, messages: Messages) -> None:
        """Check this cycle's transactions, appending each drive's /drive/<role>/state to
        ``messages``; ``Fault`` for a failed transaction or a drive in fault."""
        for i, drive in enumerate(self._drives):
            rpm, statusword, current_mA = settle(drive, self._queued[i])
            if rpm is not None:
                self.rpms[i] = rpm
            messages.append((self._topics[i][1], state_message(rpm, current_mA, statusword)))
            if statusword is not None and statusword & epos.StatuswordBit.FAULT:
                raise Fault(f"{drive.role}: {drive.fault_reason(self._exchange)}")


def settle(drive: EposDrive, queued: Queued) -> tuple[int | None, int | None, int | None]:
    """Check a drive's transactions of this cycle, in the order queued; return (rpm,
    statusword, current_mA), None for what was not read."""
    write, velocity, status, current = queued
    if write is not None:
        answer(drive, write)
    return (
        None if velocity is None else epos.VELOCITY_ACTUAL.decode(answer(drive, velocity).data),
        None if status is None else epos.STATUSWORD.decode(answer(drive, status).data),
        None if current is None else epos.CURRENT_ACTUAL.decode(answer(drive, current).data),
    )


def answer(drive: EposDrive, pending: Pending) -> Any:
    """The drive's answer to ``pending`` (a response without an abort code); ``Fault`` if
    the line failed it or the drive refused it."""
    outcome = pending.outcome
    if outcome is None or isinstance(outcome, epos.TransactionFailure):
        if drive.line.lost is not None:
            raise Fault(drive.line.lost)
        tries = len(pending.failures)
        last = pending.failures[-1] if pending.failures else "not answered"
        raise Fault(f"{drive.role}: line failure after {tries} tries: {last}")
    if not outcome.ok:
        raise Fault(
            f"{drive.role}: drive refused a request: 0x{outcome.error_code:08X} "
            f"{epos.abort_message(outcome.error_code)}"
        )
    return outcome


def state_message(rpm: int | None, current_mA: int | None, statusword: int | None) -> dict:
    """/drive/<role>/state: the fields read this cycle (the schema has no null values)."""
    state = {} if rpm is None else {"velocity_rpm": rpm}
    if current_mA is not None:
        state["current_mA"] = current_mA
    if statusword is not None:
        state["statusword"] = statusword
    return state
