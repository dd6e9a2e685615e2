"""CANopen data types and access rights of the object dictionary (CiA 301), as the EPOS puts
them in a ReadObject / WriteObject's 4 data bytes.
"""

from __future__ import annotations

import enum

from protocols.errors import EposError


class DataType(enum.Enum):
    """CANopen data types of the objects; ``size`` bytes on the wire, little-endian."""

    INTEGER8 = ("INTEGER8", 1, True)
    UNSIGNED8 = ("UNSIGNED8", 1, False)
    INTEGER16 = ("INTEGER16", 2, True)
    UNSIGNED16 = ("UNSIGNED16", 2, False)
    INTEGER32 = ("INTEGER32", 4, True)
    UNSIGNED32 = ("UNSIGNED32", 4, False)
    VISIBLE_STRING = ("VISIBLE_STRING", 4, False)  # ReadObject carries its first 4 characters

    def __init__(self, _name: str, size: int, signed: bool) -> None:
        self.size = size
        self.signed = signed
        bits = 8 * size
        self.min = -(1 << (bits - 1)) if signed else 0
        self.max = (1 << (bits - 1)) - 1 if signed else (1 << bits) - 1

    def encode(self, value: int) -> bytes:
        """The 4 WriteObject data bytes: the value, high bytes zero-filled (as maxon's library)."""
        if not self.min <= value <= self.max:
            raise EposError(f"{value} does not fit {self.name}")
        return (value & ((1 << (8 * self.size)) - 1)).to_bytes(4, "little")

    def decode(self, data: bytes) -> int:
        """The value in a response's data bytes (only the object's own low bytes count)."""
        return int.from_bytes(data[: self.size], "little", signed=self.signed)

    def decode_written(self, data: bytes) -> int | None:
        """The value a WriteObject carries, or None if it does not fit the object's size.

        High bytes beyond the object's size may be zero-filled or sign-extended (clients do
        both); anything else does not fit.
        """
        size = self.size
        if len(data) < size:
            return None
        value = int.from_bytes(data[:size], "little", signed=self.signed)
        rest = data[size:]
        if rest.count(0) == len(rest):
            return value
        if rest.count(0xFF) == len(rest) and data[size - 1] & 0x80:
            return value
        return None


class Access(enum.Enum):
    RO = "ro"
    RW = "rw"
    WO = "wo"
    CONST = "const"

    @property
    def readable(self) -> bool:
        return self is not Access.WO

    @property
    def writable(self) -> bool:
        return self in (Access.RW, Access.WO)
