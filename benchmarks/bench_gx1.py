"""3DM-GX1 codec speed: 0x31 stream decoding, 0x31 encoding, checksum; medians over repeats.

The hot path is the host decoding a continuous 0x31 stream (at most 167 frames/s at 38400 and
501 at 115200 on the wire), so everything here is in frames (or bytes) per second of one core;
``replay --verify`` decodes a log's IMU line again, read as the host read it (37 bytes a read
at 38400 and 100 Hz, 1.6 frames).
Run: ``python -m benchmarks gx1``.
"""

from __future__ import annotations

import math
from collections.abc import Callable

from benchmarks.timing import REPEATS, median_rate
from protocols import gx1
from protocols.gx1 import Command, EulerAccelRate, ReplyParser

FRAMES = 20_000


def _stream(n: int) -> bytes:
    frames = []
    for k in range(n):
        theta = 0.3 * math.sin(k * 0.01)
        sample = EulerAccelRate(
            0.0, theta, 0.0, (9.8 * math.sin(theta), 0.0, -9.8 * math.cos(theta)), (0, 0.2, 0), k
        )
        frames.append(gx1.encode_reply(sample))
    return b"".join(frames)


def _decode(data: bytes, chunk: int) -> Callable[[], int]:
    def work() -> int:
        parser = ReplyParser()
        parser.stream(Command.EULER_ACCEL_RATE)
        count = 0
        for i in range(0, len(data), chunk):
            count += len(parser.feed(data[i : i + chunk]))
        assert count == len(data) // 23 and parser.skipped_bytes == 0
        return count

    return work


def _report(label: str, value: float, unit: str) -> None:
    print(f"  {label:<38} {value:14,.1f} {unit}")


def main() -> None:
    data = _stream(FRAMES)
    print(f"3DM-GX1 codec, median of {REPEATS} repeats")
    rates = {
        what: median_rate(_decode(data, chunk))
        for chunk, what in (
            (len(data), "one buffer"),
            (230, "10-frame chunks"),
            (37, "37-byte reads"),
            (23, "one frame"),
        )
    }
    for what, rate in rates.items():
        _report(f"0x31 stream decode, {what}:", rate, "frames/s")
    minute = 167 * 60  # the stream at 38400 baud: the most frames a 60 s log holds
    _report("a 60 s log's IMU line, as logged:", 1e3 * minute / rates["37-byte reads"], "ms")

    samples = [
        EulerAccelRate(0.0, 0.1 * i, 0.0, (1.0, 0.0, -9.7), (0.0, 0.5, 0.0), i & 0xFFFF)
        for i in range(2_000)
    ]

    def encode() -> int:
        for s in samples:
            gx1.encode_reply(s)
        return len(samples)

    _report("0x31 encode from SI values:", median_rate(encode), "frames/s")

    bodies = [data[i : i + 21] for i in range(0, 23 * 5_000, 23)]  # frames without checksum

    def checksum_frames() -> int:
        for body in bodies:
            gx1.checksum(body)
        return len(bodies)

    rate = median_rate(checksum_frames)
    _report("checksum, 23-byte frames:", rate, "frames/s")
    _report("checksum, 23-byte frames:", rate * 23 / 1e6, "MB/s")
    big = data[: 1 + 2 * (len(data) // 2 - 1)]

    def checksum_buffer() -> int:
        gx1.checksum(big)
        return len(big)

    _report(
        f"checksum, one {len(big) // 1000} kB buffer:",
        median_rate(checksum_buffer) / 1e6,
        "MB/s",
    )


if __name__ == "__main__":
    main()
