"""Frames as they are on the wire, ``OpCode, Len-1, data words, CRC``, and the handshake bytes
around them.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from protocols.epos._crc import crc_residue, frame_crc
from protocols.errors import EposError

ACK = 0x4F  # 'O'
NAK = 0x46  # 'F'
RESPONSE_OPCODE = 0x00


class Opcode(enum.IntEnum):
    READ_OBJECT = 0x10
    WRITE_OBJECT = 0x11
    INITIATE_SEGMENTED_READ = 0x12
    INITIATE_SEGMENTED_WRITE = 0x13
    SEGMENT_READ = 0x14
    SEGMENT_WRITE = 0x15
    SEND_NMT_SERVICE = 0x0E
    SEND_CAN_FRAME = 0x20
    REQUEST_CAN_FRAME = 0x21


NO_RESPONSE_OPCODES = frozenset({Opcode.SEND_NMT_SERVICE, Opcode.SEND_CAN_FRAME})


@dataclass(frozen=True, slots=True)
class Frame:
    """One frame as it was on the wire: opcode, data bytes (wire order) and the received CRC."""

    opcode: int
    data: bytes
    crc: int
    crc_ok: bool


def encode_frame(opcode: int, data: bytes) -> bytes:
    """``OpCode, Len-1, data, CRC lo, CRC hi``; data must be 1..256 whole words."""
    if len(data) % 2 or not 2 <= len(data) <= 512:
        raise EposError(f"frame data must be 1..256 16-bit words, got {len(data)} bytes")
    crc = frame_crc(opcode, data)
    return bytes((opcode, len(data) // 2 - 1)) + data + bytes((crc & 0xFF, crc >> 8))


def frame_length(len_m1: int) -> int:
    """Bytes in a whole frame with this Len-1 byte (opcode, Len-1, data, CRC)."""
    return 2 * len_m1 + 6


def parse_frame(raw: bytes | bytearray) -> Frame | None:
    """A whole frame from its bytes; None unless the length matches Len-1. Never raises."""
    if len(raw) < 6 or len(raw) != 2 * raw[1] + 6:
        return None
    return Frame(raw[0], bytes(raw[2:-2]), raw[-2] | raw[-1] << 8, crc_residue(raw) == 0)
