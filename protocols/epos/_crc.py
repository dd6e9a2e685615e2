"""The EPOS frame CRC: maxon's bit-serial ``CalcFieldCRC`` as printed, and the same CRC as
CRC-16/XMODEM in one ``binascii.crc_hqx`` call, which the codec uses.
"""

from __future__ import annotations

from array import array
from binascii import crc_hqx
from collections.abc import Iterable


def calc_field_crc(words: Iterable[int]) -> int:
    """``CalcFieldCRC`` exactly as the Communication Guide prints it (bit-serial, 16-bit words).

    The reference the fast ``frame_crc`` is proved against; feed it the header word, the data
    words and a trailing zero word.
    """
    crc = 0
    for word in words:
        shifter = 0x8000
        while shifter:
            carry = crc & 0x8000
            crc = (crc << 1) & 0xFFFF
            if word & shifter:
                crc |= 1
            if carry:
                crc ^= 0x1021
            shifter >>= 1
    return crc


def frame_words(opcode: int, data: bytes) -> list[int]:
    """The words CalcFieldCRC sees for a frame, without the trailing zero word."""
    words = [(opcode << 8) | (len(data) // 2 - 1)]
    words.extend(data[i] | data[i + 1] << 8 for i in range(0, len(data) - 1, 2))
    return words


def words_crc(data: bytes | bytearray, crc: int = 0) -> int:
    """``crc`` carried on over ``data``'s 16-bit words, each high byte first as CalcFieldCRC
    takes them (the wire sends them low byte first): the bytes swapped in one C call."""
    words = array("H", data)  # the bytes as they are, whatever the machine's byte order
    words.byteswap()
    return crc_hqx(words, crc)


def frame_crc(opcode: int, data: bytes) -> int:
    """The frame CRC: CRC-16/XMODEM (``binascii.crc_hqx``) over OpCode, Len-1, then each data
    word high byte first. Equal to CalcFieldCRC with its trailing zero word."""
    return words_crc(data, crc_hqx(bytes((opcode, len(data) // 2 - 1)), 0))


def crc_residue(raw: bytes | bytearray) -> int:
    """CalcFieldCRC over a whole received frame, its CRC in place of the zero word: 0 iff valid."""
    return words_crc(raw[2:], crc_hqx(raw[:2], 0))
