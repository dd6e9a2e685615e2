"""An EPOS drive in current mode, addressed by node id on its line: set-up, the enable
sequence, a cycle's transactions, and the setpoint it is known to hold."""

from __future__ import annotations

import warnings
from dataclasses import dataclass

from protocols import epos
from twip_hil.host.drivers.errors import DeviceFault, DeviceRefused
from twip_hil.host.drivers.exchange import Exchange
from twip_hil.host.drivers.line import EposLine, Pending


def set_frame_timeout(exchange: Exchange, line: EposLine, ms: int, timeout_s: float) -> int | None:
    """Set the RS-232 frame timeout (0x2005) of the EPOS on ``line``; returns the old value,
    or None (with a warning) if the drive refuses: it then keeps its own."""
    entry = epos.RS232_FRAME_TIMEOUT
    try:
        response = exchange.call(line, entry.read(0), timeout_s)
        assert isinstance(response, epos.ReadObjectResponse)
        exchange.call(line, entry.write(ms, 0), timeout_s)
    except DeviceRefused as exc:
        warnings.warn(f"{exc}; retries after a broken frame may wait for its own", stacklevel=2)
        return None
    return entry.decode(response.data)


def restore_frame_timeout(exchange: Exchange, line: EposLine, ms: int, timeout_s: float) -> None:
    """Put back a frame timeout ``set_frame_timeout`` changed (one try: shutting down)."""
    exchange.call(line, epos.RS232_FRAME_TIMEOUT.write(ms, 0), timeout_s, retries=0)


@dataclass(frozen=True)
class DriveInfo:
    hardware_version: int
    software_version: int
    statusword: int


_CYCLE_READS = (epos.VELOCITY_ACTUAL, epos.STATUSWORD, epos.CURRENT_ACTUAL)
EPOS_24_5 = 0x6210
HARDWARE_VERSION_MASK = 0xFFF0


class EposDrive:
    """One EPOS in current mode, addressed by node id on its line (0: the drive on the port)."""

    def __init__(self, line: EposLine, role: str, *, node_id: int, timeout_s: float = 0.5):
        self.line = line
        self.role = role
        self.node_id = node_id
        self.timeout_s = timeout_s
        self.enabled = False
        # Set before the enable request goes out (its answer may be lost with the drive on),
        # or when a statusword read shows the drive on: this drive may drive its motor.
        self.ever_enabled = False
        # The last current setpoint the drive acknowledged: what it holds; None: not known.
        self.setpoint_mA: int | None = None
        self._last_write: tuple[Pending, int] | None = None  # the last setpoint queued, its value
        # The cycle's requests, built once: its reads whole, its setpoint but for the value.
        self._setpoint = epos.WriteFrame(epos.CURRENT_SETTING, node_id)
        self._velocity, self._status, self._current = (
            (request, request.encode())
            for request in (entry.read(node_id) for entry in _CYCLE_READS)
        )

    def _read(self, exchange: Exchange, entry: epos.ObjectEntry) -> int:
        response = exchange.call(self.line, entry.read(self.node_id), self.timeout_s)
        assert isinstance(response, epos.ReadObjectResponse)
        return entry.decode(response.data)

    def _write(self, exchange: Exchange, entry: epos.ObjectEntry, value: int) -> None:
        exchange.call(self.line, entry.write(value, self.node_id), self.timeout_s)

    def _expect_state(self, exchange: Exchange, wanted: epos.DriveState, after: str) -> int:
        statusword = self._read(exchange, epos.STATUSWORD)
        state = epos.decode_statusword(statusword)
        if state is not wanted:
            raise DeviceFault(
                f"{self.role}: after {after} the drive is {state.name.lower()} "
                f"(statusword 0x{statusword:04X}), expected {wanted.name.lower()}"
            )
        return statusword

    def setup(self, exchange: Exchange, *, enable: bool) -> DriveInfo:
        """Identify the drive, clear a fault, and (``enable``) ``enable`` it."""
        hardware = self._read(exchange, epos.HARDWARE_VERSION)
        software = self._read(exchange, epos.SOFTWARE_VERSION)
        if hardware & HARDWARE_VERSION_MASK != EPOS_24_5:
            warnings.warn(
                f"{self.role}: hardware version 0x{hardware:04X} is not an EPOS 24/5 (0x6210)",
                stacklevel=2,
            )
        statusword = self._read(exchange, epos.STATUSWORD)
        if epos.decode_statusword(statusword) is epos.DriveState.OPERATION_ENABLED:
            self.ever_enabled = True  # left on by whatever ran before
        if epos.decode_statusword(statusword) is epos.DriveState.FAULT:
            self._write(exchange, epos.CONTROLWORD, epos.Controlword.DISABLE_VOLTAGE)
            self._write(exchange, epos.CONTROLWORD, epos.Controlword.FAULT_RESET)
            statusword = self._read(exchange, epos.STATUSWORD)
            if statusword & epos.StatuswordBit.FAULT:
                raise DeviceFault(f"{self.role}: {self.fault_reason(exchange)}; reset failed")
        if enable:
            statusword = self.enable(exchange)
        return DriveInfo(hardware, software, statusword)

    def enable(self, exchange: Exchange) -> int:
        """The current-mode enable sequence at a 0 mA setpoint, checking the statusword at
        each step; returns the last statusword read (operation enabled)."""
        self._write(exchange, epos.CURRENT_SETTING, 0)
        self.setpoint_mA = 0
        self._write(exchange, epos.MODES_OF_OPERATION, epos.OperationMode.CURRENT)
        self._check_current_mode(exchange)
        self._write(exchange, epos.CONTROLWORD, epos.Controlword.SHUTDOWN)
        self._expect_state(exchange, epos.DriveState.READY_TO_SWITCH_ON, "shutdown")
        self._write(exchange, epos.CONTROLWORD, epos.Controlword.SWITCH_ON)
        self._expect_state(exchange, epos.DriveState.SWITCHED_ON, "switch on")
        self.ever_enabled = True
        self._write(exchange, epos.CONTROLWORD, epos.Controlword.ENABLE_OPERATION)
        self.enabled = True
        return self._expect_state(exchange, epos.DriveState.OPERATION_ENABLED, "enable operation")

    def _check_current_mode(self, exchange: Exchange) -> None:
        """The mode display (0x6061) must say current mode; a drive without that object is
        taken at its word, since it accepted the write of 0x6060."""
        try:
            mode = self._read(exchange, epos.MODES_OF_OPERATION_DISPLAY)
        except DeviceRefused as exc:
            warnings.warn(f"{self.role}: cannot check the mode ({exc})", stacklevel=2)
            return
        if mode != epos.OperationMode.CURRENT:
            raise DeviceFault(f"{self.role}: refused current mode (mode display {mode})")

    def fault_reason(self, exchange: Exchange) -> str:
        """What the drive's error history says (best effort)."""
        try:
            code = self._read(exchange, epos.ERROR_HISTORY[0])
        except DeviceFault:
            return "drive fault"
        return f"drive fault 0x{code & 0xFFFF:04X} {epos.device_error_message(code & 0xFFFF)}"

    def queue_cycle(
        self, current_mA: int | None, read_status: bool, read_current: bool = False
    ) -> tuple[Pending | None, ...]:
        """Queue this cycle's two transactions: the setpoint, then the velocity, or, when
        ``read_status`` (``read_current``), the statusword (the actual current, 0x6078) in its
        place: a third would not fit a 100 Hz cycle at 115200 baud. Returns (write, velocity,
        status, current) with None for what is not queued."""
        line = self.line
        write = None
        if current_mA is not None:
            self.settle_setpoint()
            setpoint = self._setpoint
            write = line.submit(setpoint.template, frame=setpoint.with_value(current_mA))
            self._last_write = (write, current_mA)
        if read_status:
            return write, None, line.submit(self._status[0], frame=self._status[1]), None
        if read_current:
            return write, None, None, line.submit(self._current[0], frame=self._current[1])
        return write, line.submit(self._velocity[0], frame=self._velocity[1]), None, None

    def settle_setpoint(self) -> None:
        """Take the last setpoint queued as held once the drive has acknowledged it."""
        if self._last_write is not None and acknowledged(self._last_write[0].outcome):
            self.setpoint_mA, self._last_write = self._last_write[1], None

    def held(self, current_mA: int) -> None:
        """The drive acknowledged ``current_mA`` outside the cycle (the shutdown's zero)."""
        self.setpoint_mA, self._last_write = current_mA, None

    @property
    def unconfirmed_mA(self) -> int | None:
        """A setpoint asked after the last acknowledged one and never acknowledged (it may
        or may not have reached the drive); None if there is none."""
        self.settle_setpoint()
        return None if self._last_write is None else self._last_write[1]


def acknowledged(outcome: epos.Outcome | None) -> bool:
    """The drive took the request: an answer without an abort code."""
    if outcome is None or isinstance(outcome, epos.TransactionFailure):
        return False
    return isinstance(outcome, epos.Acknowledged) or outcome.ok
