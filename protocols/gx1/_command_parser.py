"""Device role: host bytes, in any chunks, to requests."""

from __future__ import annotations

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
from protocols.gx1._requests import (
    POLLABLE,
    BadArguments,
    CommandEvent,
    ComputeHardIron,
    InitHardIron,
    Poll,
    ReadEeprom,
    RemoveTare,
    Request,
    SetContinuous,
    Tare,
    UnknownByte,
    WriteEeprom,
)


class CommandParser:
    """Device role: host bytes, in any chunks, to requests.

    A byte that starts no known command gives ``UnknownByte``; argument bytes that break a
    fixed key (C1 C3 C5, 71, AA, 71 3E, the 00 of continuous, the calibration type, a
    streamable command) give ``BadArguments`` as soon as they arrive, and parsing resumes at
    the byte after the command byte. Never raises.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self.unknown_bytes = 0
        self.bad_arguments = 0

    def feed(self, data: bytes | bytearray) -> list[CommandEvent]:
        buf = self._buf
        buf += data
        events: list[CommandEvent] = []
        pos, n = 0, len(buf)
        while pos < n:
            b = buf[pos]
            if b in _POLLABLE_BYTES:
                events.append(Poll(Command(b)))
                pos += 1
                continue
            nargs = _ARGS_BY_BYTE.get(b)
            if nargs is None:
                self.unknown_bytes += 1
                events.append(UnknownByte(b))
                pos += 1
                continue
            args = bytes(buf[pos + 1 : pos + 1 + nargs])
            if not _args_plausible(b, args):
                self.bad_arguments += 1
                events.append(BadArguments(Command(b), args))
                pos += 1
                continue
            if len(args) < nargs:
                break
            events.append(_request(b, args))
            pos += 1 + nargs
        del buf[:pos]
        return events

    def reset(self) -> None:
        """Drop a partial command (e.g. after a pause on the line)."""
        self._buf.clear()


_POLLABLE_BYTES = frozenset(int(c) for c in POLLABLE)
_ARGS_BY_BYTE = {int(c): n for c, n in ARGUMENT_LENGTH.items()}

# Fixed argument bytes per command: {offset: allowed byte values}.
_KEYS: dict[int, dict[int, frozenset[int]]] = {
    C.TARE: {i: frozenset({k}) for i, k in enumerate(TARE_KEY)},
    C.REMOVE_TARE: {i: frozenset({k}) for i, k in enumerate(TARE_KEY)},
    C.WRITE_EEPROM_LEGACY: {0: frozenset({EEPROM_WRITE_KEY}), 4: frozenset({EEPROM_WRITE_END})},
    C.WRITE_EEPROM: {0: frozenset({EEPROM_WRITE_KEY}), 5: frozenset({EEPROM_WRITE_END})},
    C.CONTINUOUS: {
        0: frozenset({CONTINUOUS_CONFIRM}),
        1: frozenset({0, *(int(c) for c in STREAMABLE)}),
    },
    C.INIT_HARD_IRON: {i: frozenset({k}) for i, k in enumerate(HARD_IRON_KEY)},
    C.COMPUTE_HARD_IRON: {
        **{i: frozenset({k}) for i, k in enumerate(HARD_IRON_KEY)},
        2: frozenset({0, 1}),
    },
}


def _args_plausible(command: int, args: bytes) -> bool:
    keys = _KEYS.get(command)
    if keys is None:
        return True
    return all(args[i] in allowed for i, allowed in keys.items() if i < len(args))


def _request(command: int, a: bytes) -> Request:
    if command == C.READ_EEPROM_LEGACY:
        return ReadEeprom(a[0], legacy=True)
    if command == C.WRITE_EEPROM_LEGACY:
        return WriteEeprom(a[1], a[2] << 8 | a[3], legacy=True)
    if command == C.READ_EEPROM:
        return ReadEeprom(a[0] << 8 | a[1])
    if command == C.WRITE_EEPROM:
        return WriteEeprom(a[1] << 8 | a[2], a[3] << 8 | a[4])
    if command == C.TARE:
        return Tare()
    if command == C.REMOVE_TARE:
        return RemoveTare()
    if command == C.CONTINUOUS:
        return SetContinuous(a[1])
    if command == C.INIT_HARD_IRON:
        return InitHardIron()
    z = a[3] << 8 | a[4]  # COMPUTE_HARD_IRON
    return ComputeHardIron(bool(a[2]), z - 0x10000 if z & 0x8000 else z)
