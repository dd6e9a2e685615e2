"""EPOS codec speed: ReadObject request + response, the handshake state machines, the CRC.

The hot path is the control loop reading 0x606C (and writing 0x2030) each cycle: at 115200 a
transaction's 24 bytes take 2.08 ms of wire time, so anything well under that per transaction
is fast enough. Figures are per second of one core, medians over repeats.
Run: ``python -m benchmarks epos``.
"""

from __future__ import annotations

from collections.abc import Callable

from benchmarks.timing import REPEATS, median_rate
from protocols import epos
from protocols.epos import (
    DeviceConnection,
    HostTransaction,
    ReadObjectResponse,
    RequestReceived,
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
