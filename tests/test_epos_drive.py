"""The emulated EPOS drive and port logic, without threads or ptys: a host transaction runs
against ``EmulatedEposPort.handle`` on a simulated clock, with the world stepping the drives."""

from __future__ import annotations

import math
from dataclasses import dataclass

import pytest

from fakes.epos import EmulatedEposPort, EposDrive
from fakes.faults import DeviceFaults
from fakes.world import World
from protocols import epos
from protocols.epos import (
    AbortCode,
    Controlword,
    DataType,
    DriveState,
    HostTransaction,
    RawRequest,
    RawResponse,
    ReadObject,
    SendNMTService,
    WriteObject,
)
from twip_hil.clock import SimClock

WHEEL_NM_PER_MA = 0.0139 * 66 * 0.70 / 1000


def hold(state, tau_Nm, tau_push_Nm, dt_s):
    """A plant that does not move: the torques still reach the world's snapshot."""
    return state


class Robot:
    """A world on a simulated clock with a left (node 1) and a right (node 2) drive."""

    def __init__(self, *, gateway: bool = True, faults: DeviceFaults | None = None) -> None:
        self.clock = SimClock()
        self.world = World(hold, self.clock, (0.0, 0.0, 0.0, 0.0))
        self.left = EposDrive(self.world, self.clock, node_id=1, polarity=1, faults=faults)
        self.right = EposDrive(self.world, self.clock, node_id=2, polarity=-1)
        for drive in (self.left, self.right):
            self.world.add_actuator(drive)
        self.world.start()
        drives = {1: self.left, 2: self.right} if gateway else {1: self.left}
        self.port = EmulatedEposPort(None, drives, self.clock)

    def transact(self, request):
        now = self.clock.now()
        host = HostTransaction(request)
        out = host.start(now)
        while not host.done:
            out = host.receive_data(self.port.handle(out, now), now)
        self.port.handle(out, now)  # the host's end-ack
        return host.outcome

    def read(self, entry, node_id=0):
        response = self.transact(entry.read(node_id))
        assert response.ok, epos.abort_message(response.error_code)
        return entry.decode(response.data)

    def write(self, entry, value, node_id=0):
        return self.transact(entry.write(value, node_id)).error_code

    def enable(self, node_id=0):
        assert self.write(epos.MODES_OF_OPERATION, epos.OperationMode.CURRENT, node_id) == 0
        assert self.write(epos.CONTROLWORD, Controlword.SHUTDOWN, node_id) == 0
        assert self.write(epos.CONTROLWORD, Controlword.ENABLE_OPERATION, node_id) == 0
        state = epos.decode_statusword(self.read(epos.STATUSWORD, node_id))
        assert state is DriveState.OPERATION_ENABLED

    def advance(self, dt_s):
        self.clock.sleep_until(self.clock.now() + dt_s)


@pytest.fixture
def robot():
    return Robot()


def test_identity_objects(robot):
    assert robot.read(epos.DEVICE_TYPE) == 0x00020192
    assert robot.transact(epos.DEVICE_NAME.read(0)).data == b"EPOS"
    assert robot.read(epos.VENDOR_ID) == 0xFB
    assert robot.read(epos.PRODUCT_CODE) == 0x6210
    assert robot.read(epos.REVISION_NUMBER) == 0x2033
    assert robot.read(epos.IDENTITY_SERIAL_NUMBER, 1) != robot.read(epos.IDENTITY_SERIAL_NUMBER, 2)
    assert robot.read(epos.NODE_ID, 2) == 2
    assert robot.read(epos.SOFTWARE_VERSION) == 0x2033
    assert robot.read(epos.HARDWARE_VERSION) == 0x6210  # EPOS 24/5
    assert robot.read(epos.OBJECTS[(0x1018, 0)]) == 4
    assert robot.read(epos.OBJECTS[(0x6410, 0)]) == 5
    assert robot.read(epos.RS232_FRAME_TIMEOUT) == 500
    assert robot.read(epos.ENCODER_PULSES) == 500


def test_every_object_in_the_table_reads(robot):
    for entry in epos.OBJECTS.values():
        assert robot.transact(entry.read(0)).ok, entry.name


@pytest.mark.parametrize(
    ("request_", "code"),
    [
        (ReadObject(0x1234, 0, 0), AbortCode.OBJECT_DOES_NOT_EXIST),
        (ReadObject(0x6041, 5, 0), AbortCode.SUBINDEX_DOES_NOT_EXIST),
        (WriteObject(0x6041, 0, 0, bytes(4)), AbortCode.WRITE_OF_READ_ONLY),
        (WriteObject(0x1008, 0, 0, b"ABCD"), AbortCode.WRITE_OF_READ_ONLY),
        (WriteObject(0x2030, 0, 0, bytes.fromhex("45230100")), AbortCode.LENGTH_TOO_HIGH),
        (WriteObject(0x6064, 0, 0, bytes(4)), AbortCode.WRITE_OF_READ_ONLY),
        (WriteObject(0x607A, 0, 0, bytes(2)), AbortCode.LENGTH_TOO_LOW),
        (epos.MODES_OF_OPERATION.write(7, 0), AbortCode.VALUE_RANGE_EXCEEDED),
        (epos.RS232_BAUDRATE.write(9, 0), AbortCode.VALUE_TOO_HIGH),
        (epos.NODE_ID.write(0, 0), AbortCode.VALUE_TOO_LOW),
        (epos.ERROR_HISTORY_COUNT.write(2, 0), AbortCode.VALUE_RANGE_EXCEEDED),
        (epos.STORE_PARAMETERS.write(1234, 0), AbortCode.CANNOT_TRANSFER_OR_STORE),
        (epos.STORE_PARAMETERS.write(0x65766173, 0), AbortCode.NO_ERROR),
        (epos.RESTORE_DEFAULTS.write(0x64616F6C, 0), AbortCode.NO_ERROR),
        (ReadObject(0x6041, 0, 3), AbortCode.WRONG_NODE_ID),
        (epos.CURRENT_SETTING.write(100, 3), AbortCode.WRONG_NODE_ID),
    ],
)
def test_abort_codes(robot, request_, code):
    assert robot.transact(request_).error_code == code


def test_short_values_zero_filled_or_sign_extended(robot):
    for data in ("0CFE0000", "0CFEFFFF", "0CFE"):
        assert robot.transact(WriteObject(0x2030, 0, 0, bytes.fromhex(data))).ok
        assert robot.read(epos.CURRENT_SETTING) == -500
        assert robot.write(epos.CURRENT_SETTING, 0) == 0
    assert robot.transact(ReadObject(0x2030, 0, 0)).data == bytes(4)


def test_cia402_state_machine(robot):
    def state():
        return epos.decode_statusword(robot.read(epos.STATUSWORD))

    assert robot.read(epos.STATUSWORD) == 0x0140 and state() is DriveState.SWITCH_ON_DISABLED
    assert robot.read(epos.MODES_OF_OPERATION_DISPLAY) == epos.OperationMode.PROFILE_POSITION
    robot.write(epos.CONTROLWORD, Controlword.SHUTDOWN)
    assert robot.read(epos.STATUSWORD) == 0x0121
    robot.write(epos.CONTROLWORD, Controlword.SWITCH_ON)
    assert robot.read(epos.STATUSWORD) == 0x0123
    # profile position is in the dictionary but not emulated: enabling it is refused
    assert robot.write(epos.CONTROLWORD, Controlword.ENABLE_OPERATION) == AbortCode.DEVICE_STATE
    assert state() is DriveState.SWITCHED_ON
    robot.write(epos.MODES_OF_OPERATION, epos.OperationMode.CURRENT)
    assert robot.read(epos.MODES_OF_OPERATION_DISPLAY) == -3
    robot.write(epos.CONTROLWORD, Controlword.ENABLE_OPERATION)
    assert robot.read(epos.STATUSWORD) == 0x0137 and state() is DriveState.OPERATION_ENABLED
    assert robot.write(epos.MODES_OF_OPERATION, epos.OperationMode.VELOCITY) == 0x08000022
    robot.write(epos.CONTROLWORD, Controlword.QUICK_STOP)
    assert robot.read(epos.STATUSWORD) == 0x0117
    robot.write(epos.CONTROLWORD, Controlword.ENABLE_OPERATION)
    assert state() is DriveState.OPERATION_ENABLED
    robot.write(epos.CONTROLWORD, Controlword.SWITCH_ON)  # disable operation
    assert state() is DriveState.SWITCHED_ON
    robot.write(epos.CONTROLWORD, Controlword.DISABLE_VOLTAGE)
    assert state() is DriveState.SWITCH_ON_DISABLED
    robot.write(epos.CONTROLWORD, Controlword.ENABLE_OPERATION)  # no transition from here
    assert state() is DriveState.SWITCH_ON_DISABLED
    robot.write(epos.CONTROLWORD, Controlword.SHUTDOWN)
    robot.write(epos.CONTROLWORD, Controlword.ENABLE_OPERATION)  # 0x0006 -> 0x000F directly
    assert state() is DriveState.OPERATION_ENABLED


def test_current_follows_the_setpoint_with_a_1ms_lag(robot):
    robot.enable()
    robot.write(epos.CURRENT_SETTING, 300)
    robot.advance(0.001)
    assert robot.left.current_mA == pytest.approx(300 * (1 - math.exp(-1)), rel=1e-9)
    robot.advance(0.020)
    assert robot.read(epos.CURRENT_ACTUAL) == 300
    assert robot.read(epos.CURRENT_ACTUAL_AVERAGED) == 300
    assert robot.world.snapshot().tau_Nm == pytest.approx(300 * WHEEL_NM_PER_MA, rel=1e-6)
    robot.write(epos.OUTPUT_CURRENT_LIMIT, 200)
    robot.advance(0.020)
    assert robot.read(epos.CURRENT_ACTUAL) == 200
    robot.write(epos.CURRENT_SETTING, -1000)
    robot.advance(0.020)
    assert robot.read(epos.CURRENT_ACTUAL) == -200


def test_no_current_unless_operation_enabled(robot):
    robot.write(epos.CURRENT_SETTING, 300)
    robot.advance(0.02)
    assert robot.read(epos.CURRENT_ACTUAL) == 0 and robot.world.snapshot().tau_Nm == 0.0
    robot.enable()
    robot.advance(0.02)
    assert robot.read(epos.CURRENT_ACTUAL) == 300
    robot.write(epos.CONTROLWORD, Controlword.SHUTDOWN)
    robot.advance(0.001)
    assert robot.read(epos.CURRENT_ACTUAL) == 0


def test_right_drive_is_mirrored(robot):
    robot.enable(2)
    robot.write(epos.CURRENT_SETTING, 300, 2)
    robot.advance(0.02)
    assert robot.read(epos.CURRENT_ACTUAL, 2) == 300
    assert robot.world.snapshot().tau_Nm == pytest.approx(-300 * WHEEL_NM_PER_MA, rel=1e-6)
    robot.enable(1)
    robot.write(epos.CURRENT_SETTING, 300, 1)
    robot.advance(0.02)
    assert robot.world.snapshot().tau_Nm == pytest.approx(0.0, abs=1e-9)


@dataclass
class Wheel:
    phi_rad: float
    phi_dot_rad_s: float


class FixedWorld:
    def __init__(self, phi_rad: float, phi_dot_rad_s: float) -> None:
        self.wheel = Wheel(phi_rad, phi_dot_rad_s)

    def snapshot(self) -> Wheel:
        return self.wheel


@pytest.mark.parametrize("polarity", [1, -1])
def test_encoder_and_velocity_units(polarity):
    clock = SimClock()
    world = FixedWorld(2 * math.pi, 1.0)  # one wheel turn, 1 rad/s
    drive = EposDrive(world, clock, node_id=1, polarity=polarity)

    def read(entry):
        return entry.decode(drive.read_object(entry.index, entry.subindex, 0.0).data)

    assert read(epos.POSITION_ACTUAL) == polarity * 66 * 2000
    assert read(epos.ENCODER_COUNTER) == (polarity * 66 * 2000) & 0xFFFF
    assert read(epos.VELOCITY_ACTUAL) == polarity * round(66 * 60 / (2 * math.pi))
    assert read(epos.VELOCITY_ACTUAL_AVERAGED) == read(epos.VELOCITY_ACTUAL)
    assert read(epos.VELOCITY_SENSOR_ACTUAL) == polarity * round(66 * 2000 / (2 * math.pi))
    world.wheel.phi_rad = 1e6  # far beyond INTEGER32 counts: wraps like a counter
    counts = round(1e6 / (2 * math.pi) * 66 * 2000) * polarity
    assert read(epos.POSITION_ACTUAL) == (counts + 2**31) % 2**32 - 2**31


def test_overcurrent_fault_and_reset():
    robot = Robot(faults=DeviceFaults(overcurrent_at_s=0.05))
    robot.enable()
    robot.write(epos.CURRENT_SETTING, 300)
    robot.advance(0.04)
    assert robot.read(epos.CURRENT_ACTUAL) == 300
    robot.advance(0.02)
    assert robot.read(epos.STATUSWORD) == 0x0108
    assert robot.read(epos.ERROR_REGISTER) == 0x03
    assert robot.read(epos.ERROR_HISTORY_COUNT) == 1
    assert robot.read(epos.ERROR_HISTORY[0]) == 0x2310
    assert epos.device_error_message(robot.read(epos.ERROR_HISTORY[0])) == "over-current"
    assert robot.read(epos.CURRENT_ACTUAL) == 0 and robot.world.snapshot().tau_Nm == 0.0
    robot.write(epos.CONTROLWORD, Controlword.ENABLE_OPERATION)  # ignored in fault
    assert robot.read(epos.STATUSWORD) == 0x0108
    robot.write(epos.CONTROLWORD, Controlword.FAULT_RESET)
    assert robot.read(epos.STATUSWORD) == 0x0140
    assert robot.read(epos.ERROR_REGISTER) == 0
    assert robot.read(epos.ERROR_HISTORY_COUNT) == 1  # the history stays until cleared
    robot.write(epos.ERROR_HISTORY_COUNT, 0)
    assert robot.read(epos.ERROR_HISTORY_COUNT) == 0
    robot.enable()  # and it runs again: the fault was a one-off event
    robot.advance(0.02)
    assert robot.read(epos.CURRENT_ACTUAL) == 300


def test_fault_reset_needs_a_rising_edge():
    robot = Robot(faults=DeviceFaults(overcurrent_at_s=0.005))
    robot.write(epos.CONTROLWORD, 0x0080)
    robot.advance(0.01)  # the fault comes while bit 7 is already high
    assert robot.read(epos.STATUSWORD) == 0x0108
    robot.write(epos.CONTROLWORD, 0x0080)
    assert robot.read(epos.STATUSWORD) == 0x0108
    robot.write(epos.CONTROLWORD, 0x0000)
    robot.write(epos.CONTROLWORD, 0x0080)
    assert robot.read(epos.STATUSWORD) == 0x0140


def test_gateway_addresses_nodes():
    robot = Robot()
    assert robot.read(epos.NODE_ID, 0) == 1  # node 0: the drive on the port
    assert robot.read(epos.NODE_ID, 1) == 1
    assert robot.read(epos.NODE_ID, 2) == 2
    robot.write(epos.CURRENT_SETTING, 123, 2)
    assert robot.read(epos.CURRENT_SETTING, 2) == 123
    assert robot.read(epos.CURRENT_SETTING, 1) == 0
    single = Robot(gateway=False)
    assert single.transact(ReadObject(0x2000, 0, 2)).error_code == AbortCode.WRONG_NODE_ID


def test_nmt_services(robot):
    assert robot.transact(SendNMTService(0, epos.NmtCommand.START_REMOTE_NODE)).confirmed
    assert robot.read(epos.STATUSWORD, 1) == 0x0140 | 0x0200  # remote
    assert robot.read(epos.STATUSWORD, 2) == 0x0340  # node 0 reached both
    robot.transact(SendNMTService(2, epos.NmtCommand.ENTER_PRE_OPERATIONAL))
    assert robot.read(epos.STATUSWORD, 2) == 0x0140
    robot.enable(1)
    robot.write(epos.RS232_FRAME_TIMEOUT, 100)
    robot.transact(SendNMTService(1, epos.NmtCommand.RESET_NODE))
    assert robot.read(epos.STATUSWORD, 1) == 0x0140
    assert robot.read(epos.RS232_FRAME_TIMEOUT, 1) == 500


def test_unknown_opcode_answers_illegal_command(robot):
    assert robot.transact(RawRequest(0x55, bytes(2))) == RawResponse(AbortCode.ILLEGAL_COMMAND)
    assert robot.transact(RawRequest(0x12, bytes(4))) == RawResponse(AbortCode.ILLEGAL_COMMAND)


def test_frame_timeout_follows_0x2005(robot):
    request = ReadObject(0x6041, 0, 0).encode()
    assert robot.port.handle(request[:3], 0.0) == b"O"
    assert robot.port.handle(request[3:], 0.4) == b"O\x00"  # within the default 500 ms
    robot.port.handle(b"F", 0.4)  # refuse the response; the drive drops it
    assert robot.write(epos.RS232_FRAME_TIMEOUT, 100) == 0
    t0 = robot.clock.now()
    assert robot.port.handle(request[:3], t0) == b"O"
    # 100 ms later the partial frame is gone: the rest is taken as a new frame
    assert robot.port.handle(request[3:], t0 + 0.1) == b"O"
    assert robot.port.handle(b"", t0 + 0.2) == b""
    assert robot.port.handle(request, t0 + 0.3)[:2] == b"OO"


def test_values_never_leak_between_types(robot):
    response = robot.transact(epos.MODES_OF_OPERATION.read(0))
    assert response.data == bytes.fromhex("01000000")
    robot.write(epos.MODES_OF_OPERATION, -3)
    assert robot.transact(epos.MODES_OF_OPERATION.read(0)).data == bytes.fromhex("FD000000")
    assert response.value(DataType.INTEGER8) == 1
