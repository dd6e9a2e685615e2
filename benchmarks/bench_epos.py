"""EPOS codec speed: ReadObject request + response, the handshake state machines, the CRC,
the setpoint frame, and the sniffer that ``replay --verify`` decodes each drive line with.

The hot path is the control loop reading 0x606C (and writing 0x2030) each cycle: at 115200 a
transaction's 24 bytes take 2.08 ms of wire time, so anything well under that per transaction
is fast enough. ``replay --verify`` decodes every logged byte again: two transactions a cycle
on each of two lines, 24,000 a minute at 100 Hz. Figures are per second of one core, medians
over repeats; each fast path is printed beside the general path it stands in for, measured in
the same run, and their ratio.
Run: ``python -m benchmarks epos``.
"""

from __future__ import annotations

import math
from collections.abc import Callable

from benchmarks.timing import REPEATS, median_rate
from protocols import epos
from protocols.epos import (
    DeviceConnection,
    HostTransaction,
    ReadObjectResponse,
    RequestReceived,
    Sniffer,
    WriteObjectResponse,
)

N = 20_000
REQUEST = epos.VELOCITY_ACTUAL.read(1)
RESPONSE = ReadObjectResponse(0, epos.DataType.INTEGER32.encode(-1234))


def codec() -> int:
    """Encode the request, decode it (device), encode the response, decode it (host)."""
    request, response = REQUEST, RESPONSE
    parse, decode = epos.parse_frame, epos.decode_request
    for _ in range(N):
        decoded = decode(parse(request.encode()))
        assert decoded.decode_response(parse(response.encode())) is not None
    return N


def transactions() -> int:
    """Whole transactions, host and device state machines wired together in memory."""
    device = DeviceConnection()
    for _ in range(N):
        host = HostTransaction(REQUEST)
        out = host.start(0.0)
        while not host.done:
            reply = device.receive_data(out, 0.0)
            for event in device.events():
                if isinstance(event, RequestReceived):
                    reply += device.send(RESPONSE, 0.0)
            out = host.receive_data(reply, 0.0)
        device.receive_data(out, 0.0)
        device.events()
        assert host.outcome == RESPONSE
    return N


def host_side() -> int:
    """The host's share alone: what the control loop spends per transaction, I/O aside."""
    raw = RESPONSE.encode()
    chunks = (b"O", b"O" + raw[:1], raw[1:])
    for _ in range(N):
        host = HostTransaction(REQUEST)
        host.start(0.0)
        for chunk in chunks:
            host.receive_data(chunk, 0.0)
        assert host.outcome == RESPONSE
    return N


def setpoint_encoded() -> int:
    """The setpoint frame as the request built and encoded anew."""
    write = epos.CURRENT_SETTING.write
    for k in range(N):
        write(k % 4000 - 2000, 1).encode()
    return N


def setpoint_patched() -> int:
    """The setpoint frame built once, the value patched in."""
    with_value = epos.WriteFrame(epos.CURRENT_SETTING, 1).with_value
    for k in range(N):
        with_value(k % 4000 - 2000)
    return N


Chunk = tuple[int, str, float, bytes]


def recorded_line(seconds: float, rate_hz: float = 100.0) -> list[Chunk]:
    """A drive line as a log holds it: each cycle a setpoint write and a velocity read,
    chunked as the host driver writes and reads them (the write's end-ack with the read's
    opcode), 6.5 chunks a transaction; their values swing and settle as a balancing run's
    do, ~300 distinct of each in 2,000 cycles, as in a recorded run."""
    read = epos.VELOCITY_ACTUAL.read(1).encode()
    written = WriteObjectResponse(0).encode()
    chunks: list[tuple[str, bytes]] = []
    for k in range(int(seconds * rate_hz)):
        swing = math.exp(-k / 150)
        write = epos.CURRENT_SETTING.write(round(600 * swing * math.sin(k * 0.03)), 1).encode()
        rpm = epos.DataType.INTEGER32.encode(round(900 * swing * math.cos(k * 0.03)))
        velocity = ReadObjectResponse(0, rpm).encode()
        chunks += [
            ("tx", write[:1]),
            ("rx", b"O"),
            ("tx", write[1:]),
            ("rx", b"O" + written[:1]),
            ("tx", b"O"),
            ("rx", written[1:]),
            ("tx", b"O" + read[:1]),
            ("rx", b"O"),
            ("tx", read[1:]),
            ("rx", b"O" + velocity[:1]),
            ("tx", b"O"),
            ("rx", velocity[1:]),
            ("tx", b"O"),
        ]
    step_s = 1.0 / rate_hz / 13
    return [(n, d, n * step_s, data) for n, (d, data) in enumerate(chunks)]


def sniffed_whole(line: list[Chunk]) -> Callable[[], int]:
    """The whole line in one ``feed``, as ``replay --verify`` gives it: transactions/s."""

    def work() -> int:
        frames = Sniffer().feed(line)
        assert len(frames) == len(line) // 13 * 4
        return len(frames) // 2

    return work


def sniffed_per_byte(line: list[Chunk]) -> Callable[[], int]:
    """Every byte fed alone: the general path, which any chunking takes."""

    def work() -> int:
        sniffer, frames = Sniffer(), 0
        for _, direction, t_s, data in line:
            feed = sniffer.feed_tx if direction == "tx" else sniffer.feed_rx
            for i in range(len(data)):
                frames += len(feed(data[i : i + 1], t_s))
        return frames // 2

    return work


def crc_rate(fn: Callable[[int, bytes], int], data: bytes, n: int) -> Callable[[], int]:
    def work() -> int:
        for _ in range(n):
            fn(0x00, data)
        return n * len(data)

    return work


def bit_serial(opcode: int, data: bytes) -> int:
    return epos.calc_field_crc([*epos.frame_words(opcode, data), 0])


def main() -> None:
    print(f"EPOS ReadObject (median of {REPEATS} repeats, one core)")
    print(f"  bare codec, request+response encode/decode: {median_rate(codec):>10,.0f} /s")
    print(f"  in-memory transaction, host+device:         {median_rate(transactions):>10,.0f} /s")
    print(f"  host side of a transaction only:            {median_rate(host_side):>10,.0f} /s")
    built, patched = median_rate(setpoint_encoded), median_rate(setpoint_patched)
    print("The setpoint frame (WriteObject 0x2030)")
    print(f"  request built and encoded:                  {built:>10,.0f} /s")
    print(f"  WriteFrame.with_value, built once:          {patched:>10,.0f} /s", end="")
    print(f" ({patched / built:.1f}x)")
    print("Sniffer on a recorded line (transactions/s)")
    line = recorded_line(20.0)
    per_byte, whole = median_rate(sniffed_per_byte(line)), median_rate(sniffed_whole(line))
    print(f"  every byte alone, the general path:         {per_byte:>10,.0f} /s")
    print(f"  the whole line in one feed:                 {whole:>10,.0f} /s", end="")
    print(f" ({whole / per_byte:.1f}x)")
    minute = 2 * 2 * 100 * 60  # two lines, two transactions a cycle at 100 Hz
    print(
        f"  a 60 s log's two drive lines: {1e3 * minute / whole:.0f} ms, "
        f"{60 * whole / minute:.0f}x real time on one core"
    )
    print("CRC throughput (data bytes/s)")
    for words in (4, 63):
        data = bytes(range(2 * words))
        fast = median_rate(crc_rate(epos.frame_crc, data, N))
        slow = median_rate(crc_rate(bit_serial, data, N // 20))
        print(
            f"  {words:>2}-word frame: fast {fast / 1e6:7.2f} MB/s, "
            f"bit-serial CalcFieldCRC {slow / 1e6:6.3f} MB/s ({fast / slow:,.0f}x)"
        )


if __name__ == "__main__":
    main()
