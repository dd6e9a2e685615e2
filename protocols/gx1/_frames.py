"""The reply frame: header byte, big-endian 16-bit words, checksum; and the ranges of the
words and bytes that go on the wire.
"""

from __future__ import annotations

from collections.abc import Sequence

from protocols.errors import Gx1Error


def checksum(frame: bytes | bytearray | memoryview) -> int:
    """Header byte (unsigned) + every big-endian word after it, mod 2^16.

    ``frame`` is a reply without its checksum: the header and an even number of bytes.
    """
    if len(frame) % 2 != 1:
        raise Gx1Error(f"a frame without checksum has odd length, got {len(frame)} bytes")
    return (frame[0] + (sum(frame[1::2]) << 8) + sum(frame[2::2])) & 0xFFFF


def frame_is_valid(frame: bytes | bytearray | memoryview) -> bool:
    """True if ``frame`` (header, words, checksum) carries a matching checksum."""
    n = len(frame)
    if n < 3 or n % 2 != 1:
        return False
    return checksum(frame[:-2]) == (frame[-2] << 8 | frame[-1])


def encode_frame(command: int, words: Sequence[int]) -> bytes:
    """A checksummed reply from raw words (each -32768..65535, sent as 16 bits)."""
    if not 0 <= command <= 0xFF:
        raise Gx1Error(f"header must be a byte, got {command}")
    for word in words:
        if not -0x8000 <= word <= 0xFFFF:
            raise Gx1Error(f"word {word} does not fit 16 bits")
    body = bytes([command]) + b"".join((w & 0xFFFF).to_bytes(2, "big") for w in words)
    return body + checksum(body).to_bytes(2, "big")


def check_uint16(value: int, name: str) -> int:
    """``value`` if it is a word the device takes as unsigned; else Gx1Error naming it."""
    if not isinstance(value, int) or not 0 <= value <= 0xFFFF:
        raise Gx1Error(f"{name} must be an integer in 0..65535, got {value!r}")
    return value


def check_int16(value: int, name: str) -> int:
    """``value`` if it is a word the device takes as signed; else Gx1Error naming it."""
    if not isinstance(value, int) or not -0x8000 <= value <= 0x7FFF:
        raise Gx1Error(f"{name} must be an integer in -32768..32767, got {value!r}")
    return value


def check_byte(value: int, name: str) -> int:
    """``value`` if it fits an argument byte; else Gx1Error naming it."""
    if not isinstance(value, int) or not 0 <= value <= 0xFF:
        raise Gx1Error(f"{name} must be an integer in 0..255, got {value!r}")
    return value
