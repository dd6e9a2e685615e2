"""Emulated maxon EPOS 24/5 drives in current mode, answering on an RS-232 line.

``EposDrive`` is one drive: its object dictionary (the table in ``protocols.epos``, with values),
the CiA-402 state machine, and the motor current, which follows the 0x2030 setpoint with a
1 ms first-order lag and turns into wheel torque for the world (it is the world's Actuator).
``EmulatedEposPort`` serves one line with ``protocols.epos.DeviceConnection``: one drive, or two
behind a gateway, reached by node id.

Emulator choices where the public sources leave a value open (docs/protocols.md):

- Identity: device type 0x00020192 (CiA 402 drive), vendor 0x000000FB (maxon), product code
  0x6210, software version 0x2033, serial numbers 0x1000 + node id; power-on mode of operation
  1 (profile position), so a host must select current mode (-3) itself.
- Modes other than current mode are accepted by 0x6060 but not run: enabling operation in them
  (or switching to them while enabled) is refused with 0x08000022 (device state).
- An over-current fault sets 0x1001 bit 1 (current) and bit 0 (generic: CiA 301 sets it with
  any error), puts 0x00002310 at 0x1003-01 (newest first) and drops the current to zero;
  fault reset (rising edge of controlword bit 7) clears 0x1001, not the history.
- A node id behind the gateway that has no drive gets 0x0F00FFB9 ("error Node-ID"), as the
  Avalon EPOS simulator answers: a real gateway's request would end in an SDO timeout or this
  code (UNCONFIRMED which); an immediate answer keeps the host from waiting out a timeout.
- Values high bytes beyond an object's size read as zero; written values may be zero-filled or
  sign-extended. NMT to node 0 reaches every drive on the port (CANopen broadcast).
- 0x2027 (averaged current) equals 0x6078: the emulated current has no ripple to average.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable

from fakes.errors import EmulationError
from fakes.faults import DeviceFaults
from fakes.ports import Line
from fakes.reactor import Timer
from fakes.world import Clock, Snapshot, World
from protocols import epos
from protocols.epos import (
    AbortCode,
    DeviceConnection,
    DriveState,
    NmtCommand,
    ObjectEntry,
    OperationMode,
    RawRequest,
    ReadObject,
    ReadObjectResponse,
    RequestReceived,
    Response,
    SendNMTService,
    WriteObject,
    WriteObjectResponse,
)

CURRENT_LAG_S = 0.001  # current loop: first-order lag of the actual current to the setpoint
HARDWARE_VERSION_EPOS_24_5 = 0x6210
SAVE_SIGNATURE = 0x65766173  # "save" to 0x1010-01
LOAD_SIGNATURE = 0x64616F6C  # "load" to 0x1011-01
_HISTORY_DEPTH = 5  # 0x1003-01..05


def _key(entry: ObjectEntry) -> tuple[int, int]:
    return entry.index, entry.subindex


# Live objects are computed when read; every other entry has a stored value.
_LIVE = frozenset(
    _key(e)
    for e in (
        epos.STATUSWORD,
        epos.MODES_OF_OPERATION_DISPLAY,
        epos.POSITION_ACTUAL,
        epos.ENCODER_COUNTER,
        epos.VELOCITY_ACTUAL,
        epos.VELOCITY_ACTUAL_AVERAGED,
        epos.VELOCITY_SENSOR_ACTUAL,
        epos.CURRENT_ACTUAL,
        epos.CURRENT_ACTUAL_AVERAGED,
        epos.ERROR_REGISTER,
        epos.ERROR_HISTORY_COUNT,
        *epos.ERROR_HISTORY,
    )
)

# Allowed values of written objects beyond their type's range: a set, or (low, high).
_ALLOWED: dict[tuple[int, int], frozenset[int] | tuple[int, int]] = {
    _key(epos.MODES_OF_OPERATION): frozenset(int(m) for m in OperationMode),
    _key(epos.NODE_ID): (1, 127),
    _key(epos.CAN_BITRATE): (0, 6),
    _key(epos.RS232_BAUDRATE): (0, 5),
    _key(epos.RS232_FRAME_TIMEOUT): (1, 0xFFFF),
    _key(epos.MOTOR_TYPE): frozenset({1, 10, 11}),
    _key(epos.POSITION_SENSOR_TYPE): frozenset({1, 2, 3}),
}


def _defaults(node_id: int, encoder_pulses: int) -> dict[tuple[int, int], int | bytes]:
    """Power-on values of the stored objects."""
    serial = 0x1000 + node_id
    values: dict[tuple[int, int], int | bytes] = {
        _key(e): 0 for e in epos.OBJECTS.values() if _key(e) not in _LIVE
    }
    for index, sub in epos.OBJECTS:  # a record's sub-index 0: its highest sub-index
        if sub > 0 and (index, 0) not in _LIVE:
            values[(index, 0)] = max(sub, values.get((index, 0), 0))
    values.update(
        {
            _key(epos.DEVICE_TYPE): 0x00020192,
            _key(epos.DEVICE_NAME): b"EPOS 24/5",
            _key(epos.STORE_PARAMETERS): 1,  # CiA 301: saves on command
            _key(epos.RESTORE_DEFAULTS): 1,
            _key(epos.VENDOR_ID): 0x000000FB,
            _key(epos.PRODUCT_CODE): HARDWARE_VERSION_EPOS_24_5,
            _key(epos.REVISION_NUMBER): 0x2033,
            _key(epos.IDENTITY_SERIAL_NUMBER): serial,
            _key(epos.NODE_ID): node_id,
            _key(epos.RS232_BAUDRATE): 5,  # 115200
            _key(epos.SOFTWARE_VERSION): 0x2033,
            _key(epos.HARDWARE_VERSION): HARDWARE_VERSION_EPOS_24_5,
            _key(epos.SERIAL_NUMBER): serial,
            _key(epos.RS232_FRAME_TIMEOUT): 500,
            _key(epos.ENCODER_PULSES): encoder_pulses,
            _key(epos.POSITION_SENSOR_TYPE): 1,  # 3-channel encoder
            _key(epos.MODES_OF_OPERATION): OperationMode.PROFILE_POSITION,
            _key(epos.MOTOR_TYPE): 1,  # brushed DC (RE 30)
            _key(epos.CONTINUOUS_CURRENT_LIMIT): 5000,
            _key(epos.OUTPUT_CURRENT_LIMIT): 10000,
            _key(epos.POLE_PAIR_NUMBER): 1,
            _key(epos.MAX_SPEED_CURRENT_MODE): 12000,
            _key(epos.THERMAL_TIME_CONSTANT): 163,  # 16.3 s
            _key(epos.SUPPORTED_DRIVE_MODES): 0x00000025,  # profile position, velocity, homing
        }
    )
    return values


def _fit(value: int, dtype: epos.DataType) -> int:
    """A computed value in its type: positions wrap like a counter, others saturate."""
    if dtype is epos.DataType.INTEGER32:
        return (value + 2**31) % 2**32 - 2**31
    return max(dtype.min, min(dtype.max, value))


class EposDrive:
    """One EPOS 24/5 with its motor, acting on the world's wheels.

    It implements the world's Actuator (``torque_Nm``) but does not register itself: whoever
    builds the robot calls ``world.add_actuator(drive)`` once. Fault times count from
    ``epoch_s`` (default: the clock at construction), like the line's faults. Its port waits
    ``respond_s`` (``faults.respond_s``) before each of its responses: a slower firmware.
    """

    def __init__(
        self,
        world: World,
        clock: Clock,
        *,
        node_id: int,
        polarity: int,
        faults: DeviceFaults | None = None,
        kt_Nm_A: float = 0.0139,
        gear: float = 66.0,
        efficiency: float = 0.70,
        encoder_pulses: int = 500,
        epoch_s: float | None = None,
    ) -> None:
        if polarity not in (1, -1):
            raise EmulationError(f"polarity must be +1 or -1, got {polarity}")
        if not 1 <= node_id <= 127:
            raise EmulationError(f"node id must be 1..127, got {node_id}")
        self.node_id = node_id
        self.polarity = polarity
        self._world = world
        self._clock = clock
        self._wheel_Nm_per_mA = kt_Nm_A * gear * efficiency / 1000.0
        self._gear = gear
        self._encoder_pulses = encoder_pulses
        self._qc_per_turn = 4 * encoder_pulses
        self._epoch_s = clock.now() if epoch_s is None else epoch_s
        self._overcurrent_at_s = faults.overcurrent_at_s if faults else None
        self.respond_s = faults.respond_s if faults else 0.0
        # A current setpoint has been written while the power stage was on: the host's
        # control has begun (the setup's zero before enabling does not count). Latched.
        self.commanded = False
        self._lock = threading.Lock()
        self._power_on()

    def _power_on(self) -> None:
        self._values = _defaults(self.node_id, self._encoder_pulses)
        self._state = DriveState.SWITCH_ON_DISABLED
        self._controlword = 0
        self._current_mA = 0.0
        self._error_register = 0
        self._history: list[int] = []  # newest first
        self._operational = False  # NMT state operational (statusword bit 9)

    # --- what tests and the port read -------------------------------------------------------

    @property
    def state(self) -> DriveState:
        return self._state

    @property
    def current_mA(self) -> float:
        return self._current_mA

    @property
    def frame_timeout_s(self) -> float:
        return self._values[_key(epos.RS232_FRAME_TIMEOUT)] / 1000.0

    # --- the world's actuator ---------------------------------------------------------------

    def torque_Nm(self, t_s: float, dt_s: float, snap: object) -> float:
        """Advance the current over the step; the wheel torque it gives, with polarity."""
        with self._lock:
            self._check_fault(t_s)
            state = self._state
            if state is DriveState.OPERATION_ENABLED:
                limit = self._values[_key(epos.OUTPUT_CURRENT_LIMIT)]
                setpoint = self._values[_key(epos.CURRENT_SETTING)]
                target = float(max(-limit, min(limit, setpoint)))
            elif state is DriveState.QUICK_STOP_ACTIVE:
                target = 0.0
            else:  # power stage off
                self._current_mA = 0.0
                return 0.0
            decay = math.exp(-dt_s / CURRENT_LAG_S)
            self._current_mA = target + (self._current_mA - target) * decay
            return self._wheel_Nm_per_mA * self._current_mA * self.polarity

    # --- the object dictionary --------------------------------------------------------------

    def read_object(self, index: int, subindex: int, now: float) -> ReadObjectResponse:
        entry = epos.OBJECTS.get((index, subindex))
        if entry is None:
            return ReadObjectResponse(_missing(index))
        snap = self._world.snapshot()
        with self._lock:
            self._check_fault(now)
            value = self._read(entry, snap)
        if isinstance(value, bytes):
            return ReadObjectResponse(0, value[:4].ljust(4, b"\x00"))
        return ReadObjectResponse(0, entry.dtype.encode(_fit(value, entry.dtype)))

    def write_object(
        self, index: int, subindex: int, data: bytes, now: float
    ) -> WriteObjectResponse:
        entry = epos.OBJECTS.get((index, subindex))
        if entry is None:
            return WriteObjectResponse(_missing(index))
        if not entry.access.writable:
            return WriteObjectResponse(AbortCode.WRITE_OF_READ_ONLY)
        if len(data) < entry.dtype.size:
            return WriteObjectResponse(AbortCode.LENGTH_TOO_LOW)
        value = entry.dtype.decode_written(data)
        if value is None:
            return WriteObjectResponse(AbortCode.LENGTH_TOO_HIGH)
        with self._lock:
            self._check_fault(now)
            return WriteObjectResponse(self._write(entry, value))

    def nmt(self, command: int) -> None:
        with self._lock:
            if command == NmtCommand.START_REMOTE_NODE:
                self._operational = True
            elif command in (NmtCommand.STOP_REMOTE_NODE, NmtCommand.ENTER_PRE_OPERATIONAL):
                self._operational = False
            elif command == NmtCommand.RESET_NODE:
                self._power_on()
            elif command == NmtCommand.RESET_COMMUNICATION:
                self._operational = False

    def _read(self, entry: ObjectEntry, snap: Snapshot) -> int | bytes:
        key = _key(entry)
        if key not in _LIVE:
            return self._values[key]
        if entry is epos.STATUSWORD:
            remote = epos.StatuswordBit.REMOTE if self._operational else 0
            return self._state.value | remote
        if entry is epos.MODES_OF_OPERATION_DISPLAY:
            return self._values[_key(epos.MODES_OF_OPERATION)]
        if entry in (epos.CURRENT_ACTUAL, epos.CURRENT_ACTUAL_AVERAGED):
            return round(self._current_mA)
        if entry is epos.ERROR_REGISTER:
            return self._error_register
        if entry is epos.ERROR_HISTORY_COUNT:
            return len(self._history)
        if entry in epos.ERROR_HISTORY:
            n = entry.subindex
            return self._history[n - 1] if n <= len(self._history) else 0
        motor_turns = snap.phi_rad / (2 * math.pi) * self._gear * self.polarity
        motor_turns_s = snap.phi_dot_rad_s / (2 * math.pi) * self._gear * self.polarity
        if entry is epos.POSITION_ACTUAL:
            return round(motor_turns * self._qc_per_turn)
        if entry is epos.ENCODER_COUNTER:
            return round(motor_turns * self._qc_per_turn) & 0xFFFF
        if entry is epos.VELOCITY_SENSOR_ACTUAL:
            return round(motor_turns_s * self._qc_per_turn)
        return round(motor_turns_s * 60.0)  # 0x606C, 0x2028: motor rpm

    def _write(self, entry: ObjectEntry, value: int) -> int:
        key = _key(entry)
        allowed = _ALLOWED.get(key)
        if isinstance(allowed, frozenset) and value not in allowed:
            return AbortCode.VALUE_RANGE_EXCEEDED
        if isinstance(allowed, tuple):
            if value < allowed[0]:
                return AbortCode.VALUE_TOO_LOW
            if value > allowed[1]:
                return AbortCode.VALUE_TOO_HIGH
        if entry is epos.CONTROLWORD:
            return self._apply_controlword(value)
        running = self._state is DriveState.OPERATION_ENABLED
        if entry is epos.CURRENT_SETTING and running:
            self.commanded = True
        if entry is epos.MODES_OF_OPERATION and running and value != OperationMode.CURRENT:
            return AbortCode.DEVICE_STATE  # only current mode is emulated
        if entry is epos.ERROR_HISTORY_COUNT:
            if value != 0:
                return AbortCode.VALUE_RANGE_EXCEEDED
            self._history.clear()
            return AbortCode.NO_ERROR
        if entry is epos.STORE_PARAMETERS or entry is epos.RESTORE_DEFAULTS:
            signature = SAVE_SIGNATURE if entry is epos.STORE_PARAMETERS else LOAD_SIGNATURE
            ok = value == signature
            return AbortCode.NO_ERROR if ok else AbortCode.CANNOT_TRANSFER_OR_STORE
        self._values[key] = value
        return AbortCode.NO_ERROR

    def _apply_controlword(self, controlword: int) -> int:
        """CiA-402 transitions; from fault only the rising edge of bit 7 (fault reset) acts."""
        S = DriveState
        state = self._state
        rising_reset = bool(controlword & 0x80) and not self._controlword & 0x80
        if state is S.FAULT:
            if rising_reset:
                state = S.SWITCH_ON_DISABLED
                self._error_register = 0
        elif not controlword & 0x02:  # disable voltage
            state = S.SWITCH_ON_DISABLED
        elif not controlword & 0x04:  # quick stop
            if state is S.OPERATION_ENABLED:
                state = S.QUICK_STOP_ACTIVE
            elif state in (S.READY_TO_SWITCH_ON, S.SWITCHED_ON):
                state = S.SWITCH_ON_DISABLED
        elif not controlword & 0x01:  # shutdown
            if state in (S.SWITCH_ON_DISABLED, S.SWITCHED_ON, S.OPERATION_ENABLED):
                state = S.READY_TO_SWITCH_ON
        elif not controlword & 0x08:  # switch on / disable operation
            if state in (S.READY_TO_SWITCH_ON, S.OPERATION_ENABLED):
                state = S.SWITCHED_ON
        elif state in (S.READY_TO_SWITCH_ON, S.SWITCHED_ON, S.QUICK_STOP_ACTIVE):
            if self._values[_key(epos.MODES_OF_OPERATION)] != OperationMode.CURRENT:
                return AbortCode.DEVICE_STATE  # only current mode is emulated
            state = S.OPERATION_ENABLED
        self._controlword = controlword
        self._state = state
        if state not in (S.OPERATION_ENABLED, S.QUICK_STOP_ACTIVE):
            self._current_mA = 0.0  # the power stage is off: no current from this moment
        return AbortCode.NO_ERROR

    def _check_fault(self, t_s: float) -> None:
        at_s = self._overcurrent_at_s
        if at_s is None or t_s - self._epoch_s < at_s:
            return
        self._overcurrent_at_s = None
        self._state = DriveState.FAULT
        self._current_mA = 0.0
        self._error_register |= 0x01 | epos.DEVICE_ERRORS[epos.OVER_CURRENT].register_bit
        self._history = [epos.OVER_CURRENT, *self._history][:_HISTORY_DEPTH]


def _missing(index: int) -> int:
    if index in epos.OBJECT_INDICES:
        return AbortCode.SUBINDEX_DOES_NOT_EXIST
    return AbortCode.OBJECT_DOES_NOT_EXIST


class EmulatedEposPort:
    """The drives reachable on one RS-232 line; node id 0 means the first (the port's own).

    ``handle(data, now)`` is the whole device logic without threads or waiting; ``start()``
    serves ``line`` with it on the line's reactor. Its answers start on the wire once the
    host's bytes have arrived (``Line.arrived_s``): acks and response go out in one paced
    send, as fast as the wire allows, unless the addressed drive's ``respond_s`` holds the
    response.

    The handshake's timeouts (0x2005: a half-received frame, the host's acks of a
    response) are about the wire: on a real clock they run on real time; on a simulated
    one ``SimulatedWait`` decides them.
    """

    def __init__(self, line: Line, drives: dict[int, EposDrive], clock: Clock) -> None:
        if not drives:
            raise EmulationError("a port needs at least one drive")
        self._line = line
        self._drives = dict(drives)
        self._own = next(iter(self._drives.values()))
        self._clock = clock
        self._device = DeviceConnection(frame_timeout_s=self._own.frame_timeout_s)
        self._wait = SimulatedWait(line, self._device) if clock.simulated else None
        self._serving = False
        self.error: BaseException | None = None  # what ended the service, if anything

    def handle(self, data: bytes, now: float) -> bytes:
        """Feed bytes from the host; return every byte the drive sends back, at once."""
        out = bytearray(self._device.receive_data(data, now))
        self._serve(out, lambda _delay_s: now, lambda: now)
        return bytes(out)

    def start(self) -> None:
        if self._serving:
            return
        self._serving = True
        if self._wait is not None:
            self._line.reactor.add_quiet_hook(self._wait.on_quiet)
        self._line.serve(self._on_bytes)

    def stop(self) -> None:
        """Stop serving; idempotent. The line stays open."""
        self._serving = False
        if self._wait is not None:
            self._line.reactor.remove_quiet_hook(self._wait.on_quiet)
            self._wait.stop()
        self._line.unserve()

    def _on_bytes(self, data: bytes) -> None:
        """The host's bytes, on the reactor's thread: answer what they complete."""
        line, clock, wait = self._line, self._clock, self._wait
        start_s = line.arrived_s  # the earliest start on the wire of what ``out`` holds
        out = bytearray()

        def respond_time(delay_s: float) -> float:
            """The handshake's time; a slower drive (real time: its respond_s is) sends what
            it has acked so far, then takes ``delay_s``."""
            nonlocal start_s
            if wait is not None:
                return wait.now_s
            if delay_s > 0.0:
                start_s = line.send(bytes(out), start_s) + delay_s
                out.clear()
            return max(start_s, time.monotonic())

        # The drive itself (its current, the plant it reads) follows the injected clock.
        try:
            if wait is not None:
                wait.before_bytes()
            out += self._device.receive_data(data, respond_time(0.0))
            self._serve(out, respond_time, clock.now)
            if out:
                line.send(bytes(out), start_s)
                if wait is not None:
                    wait.sent()
        except OSError as exc:  # the line went away under us
            self.error = exc
            self.stop()

    def _serve(
        self,
        out: bytearray,
        respond_time: Callable[[float], float],
        drive_time: Callable[[], float],
    ) -> None:
        """Execute the requests the handshake delivered (at ``drive_time``), adding each
        response to ``out``; ``respond_time(delay_s)`` gives the handshake's clock at it."""
        device = self._device
        while events := device.events():
            for event in events:
                if not isinstance(event, RequestReceived):
                    continue
                request = event.request
                if request.expects_response:
                    response, delay_s = self._execute(request, drive_time())
                    out += device.send(response, respond_time(delay_s))
                elif isinstance(request, SendNMTService):
                    for drive in self._nmt_targets(request.node_id):
                        drive.nmt(request.command)
        device.frame_timeout_s = self._own.frame_timeout_s

    def _execute(
        self, request: ReadObject | WriteObject | RawRequest, now: float
    ) -> tuple[Response, float]:
        """The response, and the time its drive takes to answer (the gateway's, if none)."""
        if isinstance(request, RawRequest):
            return epos.RawResponse(AbortCode.ILLEGAL_COMMAND), self._own.respond_s
        drive = self._own if request.node_id == 0 else self._drives.get(request.node_id)
        if drive is None:
            missing = ReadObjectResponse if isinstance(request, ReadObject) else WriteObjectResponse
            return missing(AbortCode.WRONG_NODE_ID), self._own.respond_s
        if isinstance(request, ReadObject):
            response = drive.read_object(request.index, request.subindex, now)
        else:
            response = drive.write_object(request.index, request.subindex, request.data, now)
        return response, drive.respond_s

    def _nmt_targets(self, node_id: int) -> list[EposDrive]:
        if node_id == 0:
            return list(self._drives.values())
        drive = self._drives.get(node_id)
        return [drive] if drive else []


class SimulatedWait:
    """When a drive's handshake stops waiting for the host (0x2005: the rest of a frame, the
    host's acks of a response), on a simulated clock.

    Simulated time stands still while the host waits for an answer, and real time is the
    machine's: a host that a loaded machine holds up between the drive's ready-ack and the
    rest of its frame must find the frame kept, or the run depends on the machine. So the
    handshake's own time (``now_s``) stands still, and a wait ends, as on its timeout, only
    once the host has read every byte the drive sent and sends nothing more:

    - when the host finds the world quiet (``Reactor.quiet``: it waits, and nothing is in
      flight), at once: it gives its step up then, and its retry must find the frame gone;
    - for a host that waits on real time instead (a probe, a world never quiet), when its
      next bytes come a frame timeout of real time after the wait began (the drive's last
      bytes sent), as on the wire, but counted from the last moment the host had those
      bytes unread: a host held up before it reads loses nothing.
    """

    WATCH_S = 0.001  # real seconds between looks at a host with the drive's bytes unread

    def __init__(self, line: Line, device: DeviceConnection) -> None:
        self.now_s = 0.0  # the handshake's time: moved on only to a deadline that it ends
        self._line = line
        self._device = device
        self._unread_s = 0.0  # real time at which the host last had the drive's bytes unread
        self._watch: Timer | None = None

    def before_bytes(self) -> None:
        """The host's bytes come: a wait over by real time ends first, and they begin anew."""
        device = self._device
        waited_s = time.monotonic() - self._unread_s
        if device.deadline is not None and waited_s >= device.frame_timeout_s:
            self._end()

    def sent(self) -> None:
        """The drive has sent the host bytes: while the handshake waits, watch them read."""
        self._unread_s = time.monotonic()
        self.stop()
        if self._device.deadline is not None:
            self._watch = self._line.reactor.call_at(self._unread_s + self.WATCH_S, self._look)

    def on_quiet(self) -> None:
        """The host has found the world quiet (a reactor quiet hook)."""
        if self._device.deadline is not None and not self._line.host_has_unread():
            self._end()

    def stop(self) -> None:
        if self._watch is not None:
            self._line.reactor.cancel(self._watch)
            self._watch = None

    def _look(self) -> None:
        self._watch = None
        if self._device.deadline is None or not self._line.host_has_unread():
            return
        self._unread_s = time.monotonic()
        self._watch = self._line.reactor.call_at(self._unread_s + self.WATCH_S, self._look)

    def _end(self) -> None:
        device = self._device
        assert device.deadline is not None
        self.now_s = device.deadline
        device.receive_data(b"", self.now_s)  # nothing is buffered while a wait runs
        device.events()  # FrameTimedOut or ResponseAborted: nothing to answer
