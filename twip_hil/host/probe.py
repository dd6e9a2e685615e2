"""``twip-hil ports`` and ``twip-hil probe``: which serial line has which device on it.

Probing is read-only. On each line it asks, at one baud after another, what a 3DM-GX1 or an
EPOS answers about itself, and stops at the first answer that decodes:

- 3DM-GX1 (docs/protocols.md): the stop-continuous command (a stream left running would drown the
  replies), then the firmware version (0xF0) and serial number (0xF1). 38400 first, the
  factory default, then 115200 (confirmed) and the rates the 3DM-G
  SDK supports (unconfirmed for the GX1).
- EPOS (docs/protocols.md): ReadObject only, never a write: Version (0x2003-02 hardware,
  -01 software), Identity serial number (0x1018-04, the object the Avalon tools probe nodes
  with), Statusword (0x6041), and the node's own id (0x2000). 115200 first (this robot's
  drives), then 38400 (the factory default) and the other EPOS rates. Each node id
  asked (1-9 by default) that answers is a drive on that line: one on a line of its own, two
  or more behind a gateway.

Each ReadObject that an EPOS answers is timed: its median says what a handshake turn costs on
that line beyond its wire time (the drive's reaction, the gateway's CAN hop, a USB adapter's
latency timer), from which ``--write-config`` picks a rate and handshake the line holds
(``twip_hil.host.budget``).

Bytes meant for the other device, or sent at a wrong baud, can leave an EPOS inside a frame it
will not finish; it drops it after its RS-232 frame timeout (0x2005, 500 ms: "EPOS will reset
communication after 500ms of inactivity", libEPOS; docs/protocols.md), so each EPOS attempt
first waits for that much quiet on the line.
"""

from __future__ import annotations

import contextlib
import os
import statistics
import threading
import time
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import serial
from serial.tools import list_ports

from protocols import epos
from twip_hil import budget, files
from twip_hil.clock import RealClock
from twip_hil.errors import TwipHilError, UsageError
from twip_hil.host.config import LEFT_NODE_ID, RIGHT_NODE_ID, LoopConfig, toml_value
from twip_hil.host.drivers import (
    DeviceFault,
    DeviceRefused,
    EposLine,
    Exchange,
    Gx1Imu,
    drain,
    ftdi_latency_timer_ms,
    open_port,
)

GX1_PROBE_BAUDS = (38400, 115200, 57600, 19200, 9600)
EPOS_PROBE_BAUDS = (115200, 38400, 57600, 19200, 14400, 9600)
DEFAULT_NODES = tuple(range(1, 10))
REPLY_TIMEOUT_S = 0.1  # GX1 clients wait at most 50 ms for a reply; one EPOS handshake step
EPOS_QUIET_S = epos.DEFAULT_FRAME_TIMEOUT_S
GX1, EPOS = "3DM-GX1", "EPOS"  # the devices probing tells apart
LATENCY_WARN_MS = 1
TIMING_READS = 8  # statusword reads per drive found, timed beside the identity reads


# -- ports ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PortInfo:
    device: str
    description: str
    vid_pid: str | None
    serial_number: str | None
    latency_timer_ms: int | None  # FTDI adapters only

    def line(self) -> str:
        parts = [self.device, self.description]
        if self.vid_pid:
            parts.append(self.vid_pid)
        if self.serial_number:
            parts.append(f"serial {self.serial_number}")
        if self.latency_timer_ms is not None:
            warn = " (above 1 ms: each handshake turn waits for it)"
            slow = self.latency_timer_ms > LATENCY_WARN_MS
            parts.append(f"latency timer {self.latency_timer_ms} ms{warn if slow else ''}")
        return "  ".join(parts)


def list_serial_ports() -> list[PortInfo]:
    """The serial ports pyserial finds, sorted by device path."""
    found = []
    for p in sorted(list_ports.comports(), key=lambda p: p.device):
        vid_pid = f"{p.vid:04X}:{p.pid:04X}" if p.vid is not None and p.pid is not None else None
        found.append(
            PortInfo(
                p.device,
                p.description or "n/a",
                vid_pid,
                p.serial_number,
                ftdi_latency_timer_ms(p.device),
            )
        )
    return found


class PortError(UsageError):
    """A ``--port`` that is not a serial device; the message is one line for the user."""


def check_serial_ports(ports: dict[str, str]) -> None:
    """PortError unless every role's path opens as a terminal device (without waiting for
    carrier, without becoming its controlling terminal), checked before a run starts so that
    a typo is bad usage, with the serial ports that do exist listed, not a fault."""
    for role, path in ports.items():
        problem = _not_a_tty(path)
        if problem is not None:
            found = ", ".join(p.device for p in list_serial_ports()) or "none found"
            raise PortError(f"--port {role}={path}: {problem} (serial ports here: {found})")


def _not_a_tty(path: str) -> str | None:
    try:
        fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    except OSError as exc:
        return exc.strerror or str(exc)
    try:
        return None if os.isatty(fd) else "not a serial device"
    finally:
        os.close(fd)


# -- what probing finds ----------------------------------------------------------------------


@dataclass(frozen=True)
class NodeInfo:
    node_id: int
    hardware_version: int
    software_version: int
    serial: int
    statusword: int


@dataclass
class PortReport:
    """What one line answered: ``device`` None if nothing identified itself."""

    port: str
    device: str | None = None
    baud: int | None = None
    firmware: str | None = None
    serial: int | None = None
    nodes: list[NodeInfo] = field(default_factory=list)
    error: str | None = None  # the port could not be opened
    transaction_ms: float | None = None  # EPOS: the median ReadObject, documented handshake
    latency_timer_ms: int | None = None  # FTDI adapters only

    @property
    def gateway(self) -> bool:
        """An EPOS line reaching two drives or more by node id."""
        return len(self.nodes) >= 2

    def adapter_warning(self) -> str | None:
        """For an EPOS line: when its adapter's latency timer leaves the default rate out of
        reach with the documented handshake."""
        if self.device != EPOS or self.baud is None:
            return None
        return budget.adapter_warning(
            self.port,
            self.latency_timer_ms,
            gateway=self.gateway,
            baud=self.baud,
            rate_hz=LoopConfig().rate_hz,
            pipelined=False,
        )

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"port": self.port, "device": self.device, "baud": self.baud}
        if self.device == GX1:
            out |= {"firmware": self.firmware, "serial": self.serial}
        elif self.device == EPOS:
            out["nodes"] = [asdict(n) for n in self.nodes]
            out["transaction_ms"] = self.transaction_ms
        if self.latency_timer_ms is not None:
            out["latency_timer_ms"] = self.latency_timer_ms
        if self.error is not None:
            out["error"] = self.error
        return out

    def line(self) -> str:
        if self.error is not None:
            return f"{self.port}: {self.error}"
        if self.device is None:
            return f"{self.port}: nothing answered (3DM-GX1 or EPOS, at any baud)"
        head = f"{self.port}: {self.device} at {self.baud} baud"
        if self.device == GX1:
            return f"{head}, firmware {self.firmware}, serial {self.serial}"
        nodes = "; ".join(
            f"node {n.node_id}: hardware 0x{n.hardware_version:04X}, software "
            f"0x{n.software_version:04X}, serial 0x{n.serial:08X}, statusword "
            f"0x{n.statusword:04X} ({epos.decode_statusword(n.statusword).name.lower()})"
            for n in self.nodes
        )
        timed = f"; ReadObject {self.transaction_ms:.2f} ms" if self.transaction_ms else ""
        warning = self.adapter_warning()
        return f"{head}, {nodes}{timed}" + (f"\n  warning: {warning}" if warning else "")


def parse_nodes(text: str) -> tuple[int, ...]:
    """``1-9`` or ``1,2,5`` (or both, ``1-3,8``): node ids 1..127. ValueError otherwise."""
    ids: set[int] = set()
    try:
        for part in text.split(","):
            low, dash, high = part.strip().partition("-")
            first, last = int(low), int(high) if dash else int(low)
            ids.update(range(first, last + 1))
    except ValueError:
        raise UsageError(f"bad --nodes {text!r}: node ids like 1-9 or 1,2,5") from None
    if not ids or min(ids) < 1 or max(ids) > 127:
        raise UsageError(f"bad --nodes {text!r}: node ids are 1..127")
    return tuple(sorted(ids))


# -- probing ----------------------------------------------------------------------------------


def probe(paths: Iterable[str], nodes: Sequence[int] = DEFAULT_NODES) -> list[PortReport]:
    """Probe every line at once (each waits mostly on its own timeouts), in the given order."""
    paths = list(paths)
    reports = [PortReport(path) for path in paths]
    threads = [
        threading.Thread(target=_probe_into, args=(r, nodes), name=f"probe {r.port}")
        for r in reports
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return reports


def _probe_into(report: PortReport, nodes: Sequence[int]) -> None:
    report.latency_timer_ms = ftdi_latency_timer_ms(report.port)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a slow adapter is `ports`' to report
        try:
            port = open_port(report.port, GX1_PROBE_BAUDS[0], "probe")
        except DeviceFault as exc:
            report.error = str(exc).removeprefix("probe: ")
            return
    try:
        for baud in GX1_PROBE_BAUDS:
            if _gx1_at(port, baud, report):
                return
        for baud in EPOS_PROBE_BAUDS:
            if _epos_at(port, baud, nodes, report):
                return
    except (serial.SerialException, OSError, DeviceFault) as exc:
        report.error = f"line failed while probing: {exc}"
    finally:
        port.close()


def answers_as(port: serial.Serial, device: str, baud: int) -> PortReport | None:
    """What answers on an opened ``port`` in ``device``'s protocol at ``baud`` (read-only, as
    ``probe``), or None; the port's own baud is put back."""
    report = PortReport(str(getattr(port, "port", "")))
    baud_before = port.baudrate
    try:
        found = _gx1_at(port, baud, report) if device == GX1 else _epos_at(port, baud, (), report)
    except (serial.SerialException, OSError, DeviceFault):
        found = False
    finally:
        port.baudrate = baud_before
    return report if found else None


def _gx1_at(port: serial.Serial, baud: int, report: PortReport) -> bool:
    port.baudrate = baud
    port.reset_input_buffer()
    imu = Gx1Imu(port, RealClock(), timeout_s=REPLY_TIMEOUT_S)
    try:
        firmware, serial_number = imu.identify(tries=2)
    except DeviceFault:
        return False
    report.device, report.baud, report.firmware, report.serial = (
        GX1,
        baud,
        firmware,
        serial_number,
    )
    return True


def _epos_at(port: serial.Serial, baud: int, nodes: Sequence[int], report: PortReport) -> bool:
    port.baudrate = baud
    drain(port, "probe", quiet_s=EPOS_QUIET_S, limit_s=2 * EPOS_QUIET_S)
    line = EposLine(port, "probe", retries=1)
    exchange = Exchange(RealClock(), [line])

    took_s: list[float] = []

    def read(entry: epos.ObjectEntry, node: int, retries: int | None = None) -> int:
        started_s = time.monotonic()
        response = exchange.call(line, entry.read(node), REPLY_TIMEOUT_S, retries)
        took_s.append(time.monotonic() - started_s)
        assert isinstance(response, epos.ReadObjectResponse)
        return entry.decode(response.data)

    try:
        # Node 0: the drive on this port, whatever its id. One try: silence is the usual
        # answer here, and a retry would only wait it out twice.
        read(epos.HARDWARE_VERSION, 0, retries=0)
    except DeviceRefused:
        pass  # it answered with an abort code: an EPOS all the same
    except DeviceFault:
        return False
    try:
        own = read(epos.NODE_ID, 0)
    except DeviceFault:
        own = None
    found = []
    for node in sorted(set(nodes) | ({own} if own else set())):
        try:
            found.append(
                NodeInfo(
                    node,
                    read(epos.HARDWARE_VERSION, node),
                    read(epos.SOFTWARE_VERSION, node),
                    read(epos.IDENTITY_SERIAL_NUMBER, node),
                    read(epos.STATUSWORD, node),
                )
            )
        except DeviceFault:
            continue  # no such node on this line (error Node-ID, or no answer)
    for node in found:
        for _ in range(TIMING_READS):
            with contextlib.suppress(DeviceFault):
                read(epos.STATUSWORD, node.node_id)
    report.device, report.baud, report.nodes = EPOS, baud, found
    report.transaction_ms = 1000 * statistics.median(took_s) if took_s else None
    return True


# -- a configuration from what was found ------------------------------------------------------


class RolesUnclear(TwipHilError):
    """The reports do not make one IMU and two drives."""


def config_toml(reports: Sequence[PortReport]) -> str:
    """The ``[imu]`` and ``[drives]`` sections ``run --config`` takes, roles guessed: the IMU;
    two drives by node id (1 = left, 2 = right) on lines of their own or behind a gateway."""
    imus = [r for r in reports if r.device == GX1]
    drives = [r for r in reports if r.device == EPOS and r.nodes]
    if len(imus) != 1:
        raise RolesUnclear(f"found {len(imus)} 3DM-GX1 IMUs, need exactly one")
    imu = imus[0]
    sections: dict[str, dict[str, Any]] = {"imu": {"port": imu.port, "baud": imu.baud}}
    gateways = [r for r in drives if r.gateway]
    if gateways:
        line = gateways[0]
        drive_lines = [line]
        ids = [n.node_id for n in line.nodes]
        left, right = (
            (LEFT_NODE_ID, RIGHT_NODE_ID) if {LEFT_NODE_ID, RIGHT_NODE_ID} <= set(ids) else ids[:2]
        )
        sections["drives"] = {
            "gateway_port": line.port,
            "baud": line.baud,
            "left_node": left,
            "right_node": right,
        }
    elif len(drives) == 2:
        by_id = {r.nodes[0].node_id: r for r in drives}
        if set(by_id) == {LEFT_NODE_ID, RIGHT_NODE_ID}:
            left, right = by_id[LEFT_NODE_ID], by_id[RIGHT_NODE_ID]
        else:
            raise RolesUnclear(
                f"two drive lines with node ids {sorted(by_id)}: which is left cannot be told "
                f"(the convention is node {LEFT_NODE_ID} = left, {RIGHT_NODE_ID} = right)"
            )
        if left.baud != right.baud:
            raise RolesUnclear(f"the drive lines run at {left.baud} and {right.baud} baud")
        sections["drives"] = {"left_port": left.port, "right_port": right.port, "baud": left.baud}
        drive_lines = [left, right]
    else:
        raise RolesUnclear(f"found {len(drives)} EPOS lines and no gateway, need two drives")
    rate_hz, pipelined, notes = plan_rate(drive_lines)
    sections = {"loop": {"rate_hz": rate_hz}, **sections}
    sections["drives"]["pipeline"] = pipelined
    lines = ["# written by twip-hil probe: check the roles before the first run", *notes, ""]
    for name, values in sections.items():
        lines.append(f"[{name}]")
        lines += [f"{key} = {toml_value(value)}" for key, value in values.items()]
        lines.append("")
    return "\n".join(lines)


def plan_rate(drive_lines: Sequence[PortReport]) -> tuple[float, bool, list[str]]:
    """(rate_hz, pipelined, comment lines) for the drive lines found: the default rate with
    the documented handshake where the line holds it (``budget.choose``), from the
    slowest line's timed ReadObject (or, untimed, a nominal turn and its adapter's timer)."""
    line = max(drive_lines, key=lambda r: r.transaction_ms or 0.0)
    assert line.baud is not None
    if line.transaction_ms is not None:
        turn_allowance_s, timer_s = budget.allowance_s(line.transaction_ms / 1000, line.baud), 0.0
        measured = f"a ReadObject took {line.transaction_ms:.2f} ms (median)"
    else:
        turn_allowance_s, timer_s = budget.NOMINAL_TURN_S, (line.latency_timer_ms or 0) / 1000
        measured = f"no ReadObject timed: {1000 * turn_allowance_s:g} ms a turn assumed"
    rates = budget.line_rates(
        gateway=line.gateway, baud=line.baud, latency_timer_s=timer_s, allowance_s=turn_allowance_s
    )
    target_hz = LoopConfig().rate_hz
    rate_hz, pipelined = budget.choose(rates, target_hz)
    documented, piped = (
        budget.round_down_hz(rates.documented_hz),
        budget.round_down_hz(rates.pipelined_hz),
    )
    notes = [
        f"# {line.port} at {line.baud} baud{' (a gateway)' if line.gateway else ''}: {measured};",
        f"# the line holds {documented:g} Hz with the documented handshake, {piped:g} Hz with "
        f"pipelined requests",
        f"# (the serial I/O of a cycle in {100 * budget.IO_SHARE:.0f} % of its period)",
    ]
    if pipelined:
        notes.append(
            f"# pipeline = true makes {target_hz:g} Hz possible; whether EPOS firmware takes "
            f"pipelined requests is unconfirmed: if not, pipeline = false, rate_hz = {documented:g}"
        )
    return rate_hz, pipelined, notes


def write_config(path: Path, reports: Sequence[PortReport], *, overwrite: bool) -> None:
    """``config_toml`` written to ``path`` through a new file beside it, renamed into place:
    a failed write leaves whatever was there. FileExistsError if something is at ``path``
    and not ``overwrite``; RolesUnclear or OSError otherwise, nothing written."""
    text = config_toml(reports)
    with files.NewFile(path) as new:
        new.file.write(text.encode())
        new.publish(overwrite=overwrite)
