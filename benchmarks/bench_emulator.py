"""How fast the emulated devices answer: the device turn latency of `twip-hil emulate`.

`twip-hil emulate` runs in its own process; the client here is not the project's driver stack
but raw reads and writes on the pty slaves (opened with pyserial, framed with ``protocols``),
so the figures measure the emulator. A device turn is the time from the end of the last byte
the host wrote to the start of the device's first byte back, as a logic analyser on the wire
would see it: the host's bytes end ``n x byte time`` after its write (its UART starts at once,
or when the previous bytes are out), the device's start ``k x byte time`` before the read that
brought its first ``k`` bytes (the emulator releases bytes when they would have left a UART).
Each figure includes this client's own wake-up on the reply (one scheduler wake-up, as the
noise floor shows). The row ``execution`` is not a turn: from the end of the drive's end-ack
to the start of its response opcode, the drive's own time (0 when both come in one chunk).

One thread serves both drive lines at 115200 (ReadObject of 0x606C and WriteObject of 0x2030
in turn, with the documented handshake) and polls the IMU (0x31, at its 38400) at the same
time, as the control loop loads the emulator. Then, on a new emulator with its drives at
38400, one line does ReadObject after ReadObject: the round trip (this client's own three
turns included) beside the wire time of its 24 bytes. The noise floor is a bare 1 ms sleep
loop of this process, measured first with the emulator's timer slack.

    python -m benchmarks emulator                        # 10 s of turns
    python -m benchmarks.bench_emulator --seconds 60     # a 60 s run
    python -m benchmarks.bench_emulator --fault left:respond=2ms
    python -m benchmarks.bench_emulator --realtime          # the devices at SCHED_FIFO
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import select
import signal
import statistics
import subprocess
import sys
import time
from collections.abc import Generator
from pathlib import Path

import serial

from benchmarks import handoff
from protocols import BITS_PER_BYTE, epos, gx1
from twip_hil.host.emulated import serve_promptly

ACK = ord("O")
OUTLIER_S = 0.005  # a fast device never takes this long for a turn
NO_ANSWER_S = 1.0  # a line silent this long has stopped answering: the benchmark fails
EXECUTION = "execution"  # end-ack to response opcode: the drive's own time, not a turn
TRANSACTION_BYTES = 24  # ReadObject or WriteObject: 8 + 12 or 12 + 8 frame bytes, 4 acks
# A line's exchange yields (turn kind, bytes to write, bytes it then expects) and is sent what
# came back; an empty kind expects nothing (the host writes on at once).
Exchange = Generator[tuple[str, bytes, int], bytes, None]


READ_VELOCITY = epos.ReadObject(epos.VELOCITY_ACTUAL.index, epos.VELOCITY_ACTUAL.subindex, 0)
WRITE_ZERO_CURRENT = epos.WriteObject(
    epos.CURRENT_SETTING.index, epos.CURRENT_SETTING.subindex, 0, bytes(4)
)


def epos_exchange(
    requests: tuple[epos.ReadObject | epos.WriteObject, ...], starts_s: list[float]
) -> Exchange:
    """The requests in turn, again and again, each with the documented handshake (the
    host's end-ack right before the next opcode); each one's start goes into ``starts_s``."""
    frames = [r.encode() for r in requests]
    n = 0
    while True:
        frame = frames[n % len(frames)]
        n += 1
        starts_s.append(time.perf_counter())
        acks = yield "ready-ack", frame[:1], 1
        acks += yield "end-ack", frame[1:], 1
        opcode = yield EXECUTION, b"", 1  # after the end-ack: the drive executes
        body = yield "response body", bytes((ACK,)), 1
        body += yield "response body", b"", epos.frame_length(body[0]) - 2
        response = epos.parse_frame(opcode + body)
        if acks != b"OO" or response is None or not response.crc_ok:
            raise RuntimeError(f"bad transaction: acks {acks!r}, response {opcode + body!r}")
        yield "", bytes((ACK,)), 0


def imu_exchange() -> Exchange:
    """Poll 0x31 and check its reply, again and again."""
    command = gx1.Command.EULER_ACCEL_RATE
    while True:
        reply = yield "imu reply", bytes((command,)), gx1.REPLY_LENGTH[command]
        if not gx1.frame_is_valid(reply):
            raise RuntimeError(f"bad IMU reply {reply!r}")


class LineClient:
    """One line: drives its exchange from the bytes that arrive, timing each device turn."""

    def __init__(self, port: str, baud: int, exchange: Exchange) -> None:
        self.serial = serial.Serial(port, baud, timeout=0)
        self.fd = self.serial.fileno()
        self.turns_s: dict[str, list[float]] = {}
        self.last_rx_s = time.perf_counter()
        self._byte_s = BITS_PER_BYTE / baud
        self._exchange = exchange
        self._buffer = bytearray()
        self._wire_free_s = 0.0  # when the host's last byte written has left its UART
        self._turn_open = False  # the device's first byte of this turn is still to come
        self._kind, self._expected = "", 0
        self._advance(None)

    def _advance(self, reply: bytes | None) -> None:
        kind, data, expected = self._exchange.send(reply)  # type: ignore[arg-type]
        while True:
            if data:
                os.write(self.fd, data)
                start_s = max(time.perf_counter(), self._wire_free_s)
                self._wire_free_s = start_s + len(data) * self._byte_s
            if kind:
                break
            kind, data, expected = self._exchange.send(b"")
        if data or kind != self._kind:  # a new turn, not the rest of the last one's reply
            self._turn_open = True
        self._kind, self._expected = kind, expected

    def readable(self, now_s: float) -> None:
        chunk = os.read(self.fd, 4096)
        if not chunk:
            return
        self.last_rx_s = now_s
        first_start_s = now_s - len(chunk) * self._byte_s
        self._buffer += chunk
        while True:
            if self._turn_open:
                start_s = first_start_s + (len(chunk) - len(self._buffer)) * self._byte_s
                self.turns_s.setdefault(self._kind, []).append(start_s - self._wire_free_s)
                self._turn_open = False
            if len(self._buffer) < self._expected:
                return
            reply = bytes(self._buffer[: self._expected])
            del self._buffer[: self._expected]
            self._wire_free_s = now_s - len(self._buffer) * self._byte_s
            self._advance(reply)
            if not self._buffer:
                return

    def close(self) -> None:
        self._exchange.close()
        self.serial.close()


def serve_lines(clients: list[LineClient], seconds: float) -> None:
    """Drive every line's exchange from one thread for ``seconds``."""
    by_fd = {c.fd: c for c in clients}
    end_s = time.perf_counter() + seconds
    while (now_s := time.perf_counter()) < end_s:
        readable, _, _ = select.select(list(by_fd), [], [], 0.1)
        now_s = time.perf_counter()
        for fd in readable:
            by_fd[fd].readable(now_s)
        for c in clients:
            if now_s - c.last_rx_s > NO_ANSWER_S:
                raise RuntimeError(f"{c.serial.port} stopped answering ({c._kind})")


def emulator(*args: str) -> tuple[subprocess.Popen[str], dict[str, str]]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "twip_hil", "emulate", *args], stdout=subprocess.PIPE, text=True
    )
    assert proc.stdout is not None
    line = proc.stdout.readline()
    if not line:
        proc.wait(10)
        sys.exit(f"emulate {' '.join(args)} exited with {proc.returncode}")
    return proc, json.loads(line)


def stop(proc: subprocess.Popen[str]) -> None:
    proc.send_signal(signal.SIGINT)
    proc.wait(10)


def usage(pid: int) -> tuple[float, int] | None:
    """CPU seconds and context switches of every thread of process ``pid`` so far (Linux
    /proc; None elsewhere): what the emulator spends per transaction, and how often its
    threads sleep and wake, less noisy on a loaded machine than latencies."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        cpu_s = (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
        switches = 0
        for task in os.listdir(f"/proc/{pid}/task"):
            with open(f"/proc/{pid}/task/{task}/status") as status:
                switches += sum(int(line.split()[1]) for line in status if "ctxt_switches" in line)
    except OSError:
        return None
    return cpu_s, switches


def noise_floor(seconds: float, sleep_s: float = 0.001) -> list[float]:
    """Lateness of each wake-up of a bare sleep loop: what scheduling alone costs here."""
    late_s = []
    end_s = time.perf_counter() + seconds
    while (start_s := time.perf_counter()) < end_s:
        time.sleep(sleep_s)
        late_s.append(time.perf_counter() - start_s - sleep_s)
    return late_s


def periods(starts_s: list[float]) -> list[float]:
    """Each transaction's time, from its start to the next one's (its end-ack included)."""
    return [b - a for a, b in itertools.pairwise(starts_s)]


def quantiles_us(values_s: list[float]) -> tuple[int, int, int]:
    """p50, p99 and max in whole us (so that a rounding error prints as 0, not -0)."""
    ordered = sorted(values_s)
    p99 = ordered[min(len(ordered) - 1, int(0.99 * len(ordered)))]
    return round(1e6 * statistics.median(ordered)), round(1e6 * p99), round(1e6 * ordered[-1])


def print_row(name: str, values_s: list[float], floor_p50_us: float) -> None:
    p50, p99, top = quantiles_us(values_s)
    over = sum(v > OUTLIER_S for v in values_s)
    print(
        f"{name:>22} {len(values_s):8d} {p50:9.0f} {p99:9.0f} {top:9.0f} {over:8d}"
        f" {p50 / floor_p50_us if floor_p50_us > 0 else float('nan'):12.1f}"
    )


def turn_run(seconds: float, faults: list[str], floor_p50_us: float, realtime: bool) -> None:
    args = [a for f in faults for a in ("--fault", f)] + (["--realtime"] if realtime else [])
    proc, ports = emulator(*args)
    starts_s: dict[str, list[float]] = {"left": [], "right": []}
    clients = [
        LineClient(
            ports[role], 115200, epos_exchange((READ_VELOCITY, WRITE_ZERO_CURRENT), starts_s[role])
        )
        for role in ("left", "right")
    ]
    clients.append(LineClient(ports["imu"], 38400, imu_exchange()))
    try:
        before = usage(proc.pid)
        serve_lines(clients, seconds)
        after = usage(proc.pid)
    finally:
        for c in clients:
            c.close()
        stop(proc)
    print(f"-- device turns, both drives at 115200 and the IMU at 38400 at once, {seconds:g} s")
    print(
        f"{'turn':>22} {'count':>8} {'p50 us':>9} {'p99 us':>9} {'max us':>9} "
        f"{'> 5 ms':>8} {'p50 / floor':>12}"
    )
    for role, c in zip(("left", "right", "imu"), clients, strict=True):
        for kind, values in c.turns_s.items():
            print_row(f"{role} {kind}" if role != "imu" else kind, values, floor_p50_us)
    turns = [v for c in clients for kind, vs in c.turns_s.items() if kind != EXECUTION for v in vs]
    print_row("all turns", turns, floor_p50_us)
    wire_ms = 1e3 * TRANSACTION_BYTES * BITS_PER_BYTE / 115200
    rtts = [*periods(starts_s["left"]), *periods(starts_s["right"])]
    print(
        f"transaction at 115200: p50 {1e3 * statistics.median(rtts):.2f} ms over "
        f"{wire_ms:.2f} ms of wire time (x{1e3 * statistics.median(rtts) / wire_ms:.2f}), "
        f"{len(rtts) / seconds / 2:.0f} per second per line"
    )
    if before is not None and after is not None:
        served = len(rtts) + sum(len(c.turns_s.get("imu reply", ())) for c in clients)
        print(
            f"emulator: {1e6 * (after[0] - before[0]) / served:.0f} us of CPU and "
            f"{(after[1] - before[1]) / served:.1f} context switches per transaction "
            f"({served} drive transactions and IMU polls)"
        )


def round_trip_run(seconds: float, realtime: bool) -> None:
    proc, ports = emulator("--baud-drives", "38400", *(["--realtime"] if realtime else []))
    starts_s: list[float] = []
    client = LineClient(ports["left"], 38400, epos_exchange((READ_VELOCITY,), starts_s))
    try:
        serve_lines([client], seconds)
    finally:
        client.close()
        stop(proc)
    reads = periods(starts_s)
    wire_ms = 1e3 * TRANSACTION_BYTES * BITS_PER_BYTE / 38400
    p50, p99, top = (v / 1e3 for v in quantiles_us(reads))
    print(f"-- ReadObject round trip at 38400 (one line, {seconds:g} s, {len(reads)} reads)")
    print(
        f"p50 {p50:.2f} ms, p99 {p99:.2f} ms, max {top:.2f} ms over {wire_ms:.2f} ms of wire "
        f"time (p50 x{p50 / wire_ms:.2f}); {sum(r > 2 * wire_ms / 1e3 for r in reads)} reads "
        f"over twice the wire time, {sum(r > 0.05 for r in reads)} over 50 ms"
    )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="of device turns [10]")
    parser.add_argument("--fault", action="append", default=[], help="passed to emulate")
    parser.add_argument(
        "--realtime", action="store_true", help="emulate --realtime (the devices at SCHED_FIFO)"
    )
    args = parser.parse_args(argv)
    serve_promptly()  # the timer slack the emulator runs with, for a comparable noise floor
    floor_s = noise_floor(max(1.0, args.seconds / 5))
    p50, p99, top = quantiles_us(floor_s)
    print("emulated devices (twip-hil emulate in its own process), real time")
    print(
        f"noise floor, lateness of a bare 1 ms sleep: p50 {p50:.0f} us, p99 {p99:.0f} us, "
        f"max {top:.0f} us"
    )
    print(handoff.describe(handoff.round_trips_us()))
    turn_run(args.seconds, args.fault, p50, args.realtime)
    round_trip_run(max(1.0, args.seconds / 2), args.realtime)


if __name__ == "__main__":
    main()
