"""The emulated EPOS 24/5 over real pty pairs, with pyserial as the client: raw worked frames,
the handshake byte by byte, wire pacing, and current mode end to end against a running world."""

from __future__ import annotations

import time

import pytest
import serial

from fakes.epos import EmulatedEposPort, EposDrive
from fakes.faults import DeviceFaults
from fakes.ports import Line
from fakes.world import World
from protocols import epos
from protocols.epos import Controlword, HostTransaction, ReadObject, ReadObjectResponse
from twip_hil.clock import RealClock

pytestmark = pytest.mark.timeout(20)

BAUD = 115200
WHEEL_NM_PER_MA = 0.0139 * 66 * 0.70 / 1000
WRITE_OK = bytes.fromhex("00 01 00 00 00 00 51 AA")  # the worked WriteObject response


def hold(state, tau_Nm, tau_push_Nm, dt_s):
    return state


class Bench:
    """A real-time world with a left and a right drive, on two lines or one gateway line."""

    def __init__(self, *, gateway: bool, left_faults: DeviceFaults | None = None) -> None:
        self.clock = RealClock()
        self.world = World(hold, self.clock, (0.0, 0.0, 0.0, 0.0))
        self.left = EposDrive(self.world, self.clock, node_id=1, polarity=1, faults=left_faults)
        self.right = EposDrive(self.world, self.clock, node_id=2, polarity=-1)
        self.world.add_actuator(self.left)
        self.world.add_actuator(self.right)
        groups = [{1: self.left, 2: self.right}] if gateway else [{1: self.left}, {2: self.right}]
        self.lines = [Line(baud=BAUD, clock=self.clock) for _ in groups]
        self.ports = [
            EmulatedEposPort(ln, g, self.clock) for ln, g in zip(self.lines, groups, strict=True)
        ]
        self.hosts = [serial.Serial(ln.slave_path, BAUD, timeout=1.0) for ln in self.lines]
        self.world.start()
        for port in self.ports:
            port.start()

    def close(self) -> None:
        for port in self.ports:
            port.stop()
        self.world.stop()
        for host, line in zip(self.hosts, self.lines, strict=True):
            host.close()
            line.close()


@pytest.fixture
def bench():
    made = []

    def make(*, gateway: bool = False, left_faults: DeviceFaults | None = None) -> Bench:
        made.append(Bench(gateway=gateway, left_faults=left_faults))
        return made[-1]

    yield make
    for b in made:
        b.close()
    for b in made:
        assert all(port.error is None for port in b.ports)


def transact(host: serial.Serial, request, timeout_s: float = 0.5):
    """Run one transaction the way a host driver does: bytes read, the clock, bytes written."""
    tx = HostTransaction(request, timeout_s=timeout_s)
    host.write(tx.start(time.monotonic()))
    while not tx.done:
        host.timeout = max(0.0, min(0.05, tx.deadline - time.monotonic()))
        data = host.read(max(1, host.in_waiting))
        out = tx.receive_data(data, time.monotonic())
        if out:
            host.write(out)
    return tx.outcome


def handshake(host: serial.Serial, frame: bytes) -> bytes:
    """Step through the handshake byte by byte; return the response frame."""
    host.write(frame[:1])
    assert host.read(1) == b"O"  # ready-ack
    host.write(frame[1:])
    assert host.read(2) == b"O\x00"  # end-ack, response opcode
    host.write(b"O")
    len_m1 = host.read(1)
    rest = host.read(2 * len_m1[0] + 4)
    host.write(b"O")
    return b"\x00" + len_m1 + rest


def silent(host: serial.Serial, wait_s: float = 0.1) -> bool:
    host.timeout = wait_s
    return host.read(1) == b""


@pytest.mark.parametrize(
    "request_hex",
    [
        "11 03 40 60 00 00 06 00 00 00 63 34",
        "11 03 40 60 00 00 0F 00 00 00 F2 AA",
        "11 03 40 60 00 00 80 00 00 00 99 BD",
        "11 03 60 60 00 00 FD 00 00 00 36 49",
        "11 03 30 20 00 00 F4 01 00 00 54 BD",
        "11 03 30 20 00 00 0C FE FF FF 0B A1",
    ],
)
def test_worked_write_frames_get_the_worked_reply(bench, request_hex):
    host = bench().hosts[0]
    assert handshake(host, bytes.fromhex(request_hex)) == WRITE_OK
    assert silent(host)


def test_worked_read_frames(bench):
    b = bench(gateway=True)
    host = b.hosts[0]
    assert handshake(host, bytes.fromhex("11 03 30 20 00 00 0C FE FF FF 0B A1")) == WRITE_OK
    read_2030 = ReadObject(0x2030, 0, 0)
    frame = epos.parse_frame(handshake(host, read_2030.encode()))
    assert read_2030.decode_response(frame).value(epos.DataType.INTEGER16) == -500
    status = handshake(host, bytes.fromhex("10 01 41 60 00 00 9A C3"))
    assert status == ReadObjectResponse(0, bytes.fromhex("40010000")).encode()
    version = handshake(host, bytes.fromhex("10 01 03 20 01 02 88 A8"))  # node 2, 0x2003-01
    assert epos.parse_frame(version).data == bytes.fromhex("00000000 33200000")
    velocity = handshake(host, bytes.fromhex("10 01 6C 60 00 01 3C 34"))
    assert velocity == ReadObjectResponse(0).encode()  # the wheels stand still
    missing = handshake(host, ReadObject(0x1234, 0, 0).encode())
    assert missing == bytes.fromhex("00 03 00 00 02 06 00 00 00 00 26 E4")  # worked error frame


def test_worked_nmt_frame_gets_only_acks(bench):
    b = bench()
    host = b.hosts[0]
    host.write(bytes.fromhex("0E"))
    assert host.read(1) == b"O"
    host.write(bytes.fromhex("01 00 00 01 00 D3 3A"))
    assert host.read(1) == b"O"
    assert silent(host)
    assert transact(host, epos.STATUSWORD.read(0)).data == bytes.fromhex("40030000")  # remote


def test_bad_crc_gets_f_and_no_response(bench):
    host = bench().hosts[0]
    frame = bytearray(ReadObject(0x6041, 0, 0).encode())
    frame[-2] ^= 0x01
    host.write(frame[:1])
    assert host.read(1) == b"O"
    host.write(frame[1:])
    assert host.read(1) == b"F"
    assert silent(host, 0.2)
    assert transact(host, epos.STATUSWORD.read(0)).ok  # and the drive serves the next one


def test_frame_timeout_drops_a_partial_frame(bench):
    host = bench().hosts[0]
    frame = ReadObject(0x6041, 0, 0).encode()
    host.write(frame[:4])
    assert host.read(1) == b"O"
    assert silent(host, 0.6)  # longer than the default 500 ms of 0x2005
    # had the partial frame been kept, 0x10 would complete it as data
    assert handshake(host, frame) == ReadObjectResponse(0, bytes.fromhex("40010000")).encode()


def test_unknown_opcode_gets_illegal_command(bench):
    host = bench().hosts[0]
    reply = handshake(host, epos.encode_frame(0x55, bytes(2)))
    assert epos.parse_frame(reply).data == bytes.fromhex("BF FF 00 0F")


def test_pipelined_request_and_ack(bench):
    host = bench().hosts[0]
    host.write(ReadObject(0x6041, 0, 0).encode() + b"O")
    expected = b"OO" + ReadObjectResponse(0, bytes.fromhex("40010000")).encode()
    assert host.read(len(expected)) == expected
    host.write(b"O")
    assert silent(host)
    assert transact(host, epos.STATUSWORD.read(0)).ok


def test_transactions_take_their_wire_time(bench):
    host = bench().hosts[0]
    transact(host, epos.VELOCITY_ACTUAL.read(0))
    n = 10
    start = time.monotonic()
    for _ in range(n):
        assert transact(host, epos.VELOCITY_ACTUAL.read(0)).ok
    elapsed = time.monotonic() - start
    # 24 bytes per transaction at 10 bits each; the last end-ack is not waited for
    assert elapsed >= (24 * n - 1) * 10 / BAUD


def enable(host, node_id=0):
    for entry, value in (
        (epos.MODES_OF_OPERATION, epos.OperationMode.CURRENT),
        (epos.CONTROLWORD, Controlword.SHUTDOWN),
        (epos.CONTROLWORD, Controlword.ENABLE_OPERATION),
    ):
        assert transact(host, entry.write(value, node_id)).ok
    status = transact(host, epos.STATUSWORD.read(node_id)).value(epos.DataType.UNSIGNED16)
    assert epos.decode_statusword(status) is epos.DriveState.OPERATION_ENABLED


def current_actual_mA(host, node_id=0):
    return transact(host, epos.CURRENT_ACTUAL.read(node_id)).value(epos.DataType.INTEGER16)


def test_current_mode_end_to_end(bench):
    b = bench()
    left, right = b.hosts
    enable(left)
    assert transact(left, epos.CURRENT_SETTING.write(300, 0)).ok
    time.sleep(0.03)
    assert current_actual_mA(left) == 300
    assert (
        transact(left, epos.CURRENT_ACTUAL_AVERAGED.read(0)).value(epos.DataType.INTEGER16) == 300
    )
    assert b.world.snapshot().tau_Nm == pytest.approx(300 * WHEEL_NM_PER_MA, rel=1e-6)
    # the right drive is mirrored: the same current gives the opposite torque
    enable(right)
    assert transact(right, epos.CURRENT_SETTING.write(300, 0)).ok
    assert transact(left, epos.CURRENT_SETTING.write(0, 0)).ok
    time.sleep(0.03)
    assert current_actual_mA(right) == 300 and current_actual_mA(left) == 0
    assert b.world.snapshot().tau_Nm == pytest.approx(-300 * WHEEL_NM_PER_MA, rel=1e-6)


def test_the_current_is_gone_as_the_power_stage_goes_off():
    """A read right after the disable, before the plant's next step, finds no current."""
    from twip_hil.clock import SimClock

    clock = SimClock()
    world = World(hold, clock, (0.0, 0.0, 0.0, 0.0))
    drive = EposDrive(world, clock, node_id=1, polarity=1)
    world.add_actuator(drive)
    world.start()
    writes = [
        (epos.MODES_OF_OPERATION, epos.OperationMode.CURRENT),
        (epos.CONTROLWORD, Controlword.SHUTDOWN),
        (epos.CONTROLWORD, Controlword.SWITCH_ON),
        (epos.CONTROLWORD, Controlword.ENABLE_OPERATION),
        (epos.CURRENT_SETTING, 300),
    ]
    for entry, value in writes:
        assert drive.write_object(entry.index, 0, entry.dtype.encode(value), clock.now()).ok
    clock.sleep_until(0.03)

    def actual_mA() -> int:
        return epos.CURRENT_ACTUAL.decode(drive.read_object(0x6078, 0, clock.now()).data)

    assert actual_mA() == 300
    shutdown = epos.CONTROLWORD.dtype.encode(Controlword.SHUTDOWN)
    assert drive.write_object(epos.CONTROLWORD.index, 0, shutdown, clock.now()).ok
    assert actual_mA() == 0


def test_gateway_serves_both_nodes(bench):
    b = bench(gateway=True)
    host = b.hosts[0]
    enable(host, 2)
    assert transact(host, epos.CURRENT_SETTING.write(300, 2)).ok
    time.sleep(0.03)
    assert current_actual_mA(host, 2) == 300
    assert current_actual_mA(host, 1) == 0
    assert b.world.snapshot().tau_Nm == pytest.approx(-300 * WHEEL_NM_PER_MA, rel=1e-6)
    absent = transact(host, epos.STATUSWORD.read(3))
    assert absent.error_code == epos.AbortCode.WRONG_NODE_ID


RESPOND_S = 0.2  # a slow firmware, far beyond any scheduling noise


def time_to_response(host: serial.Serial, request) -> float:
    """Seconds from the end of the request's frame written to its response opcode read;
    the acks must come first, and the response must be the request's."""
    frame = request.encode()
    host.write(frame[:1])
    assert host.read(1) == b"O"
    host.write(frame[1:])
    written_s = time.monotonic()
    assert host.read(1) == b"O"  # the end-ack is not held back
    assert host.read(1) == b"\x00"
    elapsed_s = time.monotonic() - written_s
    host.write(b"O")
    len_m1 = host.read(1)
    rest = host.read(2 * len_m1[0] + 4)
    host.write(b"O")
    assert request.decode_response(epos.parse_frame(b"\x00" + len_m1 + rest)).ok
    return elapsed_s


def held_replies(line, monkeypatch) -> list[float]:
    """For each reply the device queues on ``line``: how long after the request's arrival
    it asked it to start on the wire. The device's own schedule: what the host measures
    also holds the machine's stalls."""
    held = []
    send = line.send

    def spy(data, start_s=None):
        held.append((start_s or 0.0) - line.arrived_s)
        return send(data, start_s)

    monkeypatch.setattr(line, "send", spy)
    return held


def test_a_slow_drive_holds_each_response_for_its_respond_time(bench, monkeypatch):
    b = bench(left_faults=DeviceFaults(respond_s=RESPOND_S))
    left, right = b.hosts
    assert time_to_response(left, epos.STATUSWORD.read(0)) >= RESPOND_S
    assert time_to_response(left, epos.CURRENT_SETTING.write(0, 0)) >= RESPOND_S
    held = held_replies(b.lines[1], monkeypatch)
    time_to_response(right, epos.STATUSWORD.read(0))
    assert held and max(held) <= 0.0  # the other drive answers as its request arrives
    assert transact(left, epos.STATUSWORD.read(0), timeout_s=1.0).ok


def test_behind_a_gateway_only_the_slow_node_answers_late(bench, monkeypatch):
    b = bench(gateway=True, left_faults=DeviceFaults(respond_s=RESPOND_S))
    host = b.hosts[0]
    held = held_replies(b.lines[0], monkeypatch)
    assert time_to_response(host, epos.STATUSWORD.read(1)) >= RESPOND_S
    assert max(held) >= RESPOND_S
    held.clear()
    time_to_response(host, epos.STATUSWORD.read(2))
    assert held and max(held) <= 0.0


def test_stop_joins_and_the_line_goes_quiet(bench):
    b = bench()
    port, host = b.ports[0], b.hosts[0]
    port.stop()
    port.stop()  # idempotent
    host.write(b"\x10")
    assert silent(host, 0.1)


# --- the handshake's timeouts on a simulated clock ------------------------------------------


@pytest.fixture
def sim_line():
    """A drive on a line served on a simulated clock, its frame timeout 20 ms, and pyserial
    as the host; ``(host, line, port)``."""
    from twip_hil.clock import SimClock

    clock = SimClock()
    world = World(hold, clock, (0.0, 0.0, 0.0, 0.0))
    drive = EposDrive(world, clock, node_id=1, polarity=1)
    line = Line(baud=BAUD, clock=clock, pace=False)
    port = EmulatedEposPort(line, {1: drive}, clock)
    host = serial.Serial(line.slave_path, BAUD, timeout=1.0)
    port.start()
    assert handshake(host, epos.RS232_FRAME_TIMEOUT.write(20, 0).encode()) == WRITE_OK
    yield host, line, port
    port.stop()
    host.close()
    line.close()
    assert port.error is None


def until_quiet(line: Line) -> bool:
    """Ask the world whether it is quiet, as a waiting host does, until it is (5 s at most):
    the drive's reactor may not have read every byte the host wrote yet."""
    deadline = time.monotonic() + 5.0
    while not line.reactor.quiet() and time.monotonic() < deadline:
        time.sleep(0.001)
    return line.reactor.quiet()


STATUSWORD = ReadObject(0x6041, 0, 0).encode()
STATUSWORD_RESPONSE = ReadObjectResponse(0, bytes.fromhex("40010000")).encode()


def test_on_a_simulated_clock_a_host_held_up_before_the_ready_ack_keeps_its_frame(sim_line):
    """The host is held up (a loaded machine) with the ready-ack unread, far past the frame
    timeout in real time: the simulated world has not moved, so the frame goes on."""
    host, _line, _port = sim_line
    host.write(STATUSWORD[:1])
    time.sleep(0.1)  # five frame timeouts of real time
    assert host.read(1) == b"O"
    host.write(STATUSWORD[1:])
    time.sleep(0.1)  # the end-ack and the response's opcode unread as long
    assert host.read(2) == b"O\x00"
    host.write(b"O")
    assert host.read(len(STATUSWORD_RESPONSE) - 1) == STATUSWORD_RESPONSE[1:]
    host.write(b"O")
    assert silent(host)


def test_on_a_simulated_clock_a_host_on_real_time_finds_its_broken_frame_gone(sim_line):
    """A host that waits on real time, not for the world to be quiet (a probe): a frame
    timeout after it has read the ready-ack and sent nothing more, the frame is dropped."""
    host, _line, _port = sim_line
    host.write(STATUSWORD[:4])
    assert host.read(1) == b"O"
    time.sleep(0.03)  # the frame timeout is 20 ms
    assert handshake(host, STATUSWORD) == STATUSWORD_RESPONSE


def test_on_a_simulated_clock_a_half_frame_ends_once_the_host_finds_the_world_quiet(sim_line):
    """The rest of the frame was lost: once the host has read the ready-ack and finds the
    world quiet, the drive has dropped the frame, and the retry's opcode starts a new one."""
    host, line, _port = sim_line
    host.write(STATUSWORD[:4])  # the opcode and part of the rest: the remainder lost
    assert host.read(1) == b"O"
    assert until_quiet(line)
    assert handshake(host, STATUSWORD) == STATUSWORD_RESPONSE


def test_on_a_simulated_clock_a_half_frame_is_kept_while_its_ack_is_unread(sim_line):
    """Quiet found before the host has read the ready-ack: the host goes on with the frame
    (it has an answer to read), so the drive must not drop it."""
    host, line, _port = sim_line
    host.write(STATUSWORD[:1])
    deadline = time.monotonic() + 5.0
    while not (line.host_has_unread() and line.reactor.quiet()) and time.monotonic() < deadline:
        time.sleep(0.001)  # the drive acks once its reactor has read the opcode
    assert line.host_has_unread()
    assert host.read(1) == b"O"
    host.write(STATUSWORD[1:])
    assert host.read(2) == b"O\x00"
    host.write(b"O")
    assert host.read(len(STATUSWORD_RESPONSE) - 1) == STATUSWORD_RESPONSE[1:]
    host.write(b"O")


def test_on_a_simulated_clock_a_response_ends_once_its_ack_is_lost_and_the_world_quiet(
    sim_line,
):
    """The host's ack of the response's first byte was lost: found quiet, the drive gives the
    response up, and the next request is answered."""
    host, line, _port = sim_line
    host.write(STATUSWORD[:1])
    assert host.read(1) == b"O"
    host.write(STATUSWORD[1:])
    assert host.read(2) == b"O\x00"  # end-ack, the response's opcode: its 'O' never sent
    assert until_quiet(line)
    assert handshake(host, STATUSWORD) == STATUSWORD_RESPONSE
