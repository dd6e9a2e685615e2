"""The requests (host to device) and the bytes the host sends for each."""

from __future__ import annotations

from dataclasses import dataclass

from protocols.errors import Gx1Error
from protocols.gx1._commands import (
    ARGUMENT_LENGTH,
    CONTINUOUS_CONFIRM,
    EEPROM_WRITE_END,
    EEPROM_WRITE_KEY,
    HARD_IRON_KEY,
    STREAMABLE,
    TARE_KEY,
    C,
    Command,
)
from protocols.gx1._frames import check_byte, check_int16, check_uint16


@dataclass(frozen=True, slots=True)
class Poll:
    """A command without arguments (data commands, 0x06, 0x41, 0xF0, 0xF1, null)."""

    command: Command


@dataclass(frozen=True, slots=True)
class Tare:
    """0x0F C1 C3 C5: the current orientation becomes the reference."""


@dataclass(frozen=True, slots=True)
class RemoveTare:
    """0x11 C1 C3 C5."""


@dataclass(frozen=True, slots=True)
class ReadEeprom:
    """0x28 AH AL, or legacy 0x08 AA (1-byte address)."""

    address: int
    legacy: bool = False


@dataclass(frozen=True, slots=True)
class WriteEeprom:
    """0x29 71 AH AL DH DL AA, or legacy 0x09 71 AA DH DL AA."""

    address: int
    value: int
    legacy: bool = False


@dataclass(frozen=True, slots=True)
class SetContinuous:
    """0x10 00 CC: stream command CC; CC = 0 stops continuous mode."""

    streamed: int


@dataclass(frozen=True, slots=True)
class InitHardIron:
    """0x40 71 3E."""


@dataclass(frozen=True, slots=True)
class ComputeHardIron:
    """0x42 71 3E T ZH ZL: T = 1 for a 2-D calibration (using magnitude_z), 0 for 3-D."""

    two_d: bool
    magnitude_z: int = 0


Request = (
    Poll
    | Tare
    | RemoveTare
    | ReadEeprom
    | WriteEeprom
    | SetContinuous
    | InitHardIron
    | ComputeHardIron
)


@dataclass(frozen=True, slots=True)
class UnknownByte:
    """A byte that starts no known command (device role); it is skipped."""

    value: int


@dataclass(frozen=True, slots=True)
class BadArguments:
    """A known command byte whose argument bytes do not fit; the command byte is skipped."""

    command: Command
    data: bytes


CommandEvent = Request | UnknownByte | BadArguments

POLLABLE = frozenset(c for c in Command if c not in ARGUMENT_LENGTH)


def encode_request(request: Request) -> bytes:
    """The bytes the host sends for ``request``."""
    match request:
        case Poll(command):
            if command not in POLLABLE:
                raise Gx1Error(f"{Command(command).name} takes arguments; use its own request")
            return bytes([command])
        case Tare():
            return bytes([C.TARE]) + TARE_KEY
        case RemoveTare():
            return bytes([C.REMOVE_TARE]) + TARE_KEY
        case ReadEeprom(address, legacy):
            if legacy:
                return bytes([C.READ_EEPROM_LEGACY, check_byte(address, "legacy EEPROM address")])
            addr = check_uint16(address, "EEPROM address").to_bytes(2, "big")
            return bytes([C.READ_EEPROM]) + addr
        case WriteEeprom(address, value, legacy):
            data = check_uint16(value, "EEPROM value").to_bytes(2, "big")
            if legacy:
                addr_byte = check_byte(address, "address")
                head = bytes([C.WRITE_EEPROM_LEGACY, EEPROM_WRITE_KEY, addr_byte])
            else:
                addr = check_uint16(address, "EEPROM address").to_bytes(2, "big")
                head = bytes([C.WRITE_EEPROM, EEPROM_WRITE_KEY]) + addr
            return head + data + bytes([EEPROM_WRITE_END])
        case SetContinuous(streamed):
            if streamed != 0 and streamed not in STREAMABLE:
                raise Gx1Error(f"0x{streamed:02X} is not a streamable command")
            return bytes([C.CONTINUOUS, CONTINUOUS_CONFIRM, streamed])
        case InitHardIron():
            return bytes([C.INIT_HARD_IRON]) + HARD_IRON_KEY
        case ComputeHardIron(two_d, magnitude_z):
            z = check_int16(magnitude_z, "magnitude_z") & 0xFFFF
            return (
                bytes([C.COMPUTE_HARD_IRON]) + HARD_IRON_KEY + bytes([int(two_d), z >> 8, z & 0xFF])
            )
    raise Gx1Error(f"not a 3DM-GX1 request: {request!r}")


def encode_command(command: Command) -> bytes:
    """A command without arguments, e.g. ``encode_command(Command.GYRO_STAB_EULER)``."""
    return encode_request(Poll(Command(command)))


def encode_tare() -> bytes:
    return encode_request(Tare())


def encode_remove_tare() -> bytes:
    return encode_request(RemoveTare())


def encode_read_eeprom(address: int, *, legacy: bool = False) -> bytes:
    return encode_request(ReadEeprom(address, legacy))


def encode_write_eeprom(address: int, value: int, *, legacy: bool = False) -> bytes:
    return encode_request(WriteEeprom(address, value, legacy))


def encode_continuous(command: Command) -> bytes:
    """Start streaming ``command``; the device acks, then sends one frame per cycle."""
    return encode_request(SetContinuous(Command(command)))


def encode_stop_continuous() -> bytes:
    return encode_request(SetContinuous(0))


def encode_init_hard_iron() -> bytes:
    return encode_request(InitHardIron())


def encode_compute_hard_iron(*, two_d: bool, magnitude_z: int = 0) -> bytes:
    return encode_request(ComputeHardIron(two_d, magnitude_z))
