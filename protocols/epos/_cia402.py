"""The CiA 402 drive profile as the EPOS implements it (after canopen's ``profiles/p402.py``):
controlword commands, statusword bits and the device states they show, modes of operation.
"""

from __future__ import annotations

import enum


class Controlword(enum.IntEnum):
    """Controlword (0x6040) commands."""

    DISABLE_VOLTAGE = 0x0000
    QUICK_STOP = 0x0002
    SHUTDOWN = 0x0006
    SWITCH_ON = 0x0007  # also "disable operation" from operation enabled
    ENABLE_OPERATION = 0x000F
    FAULT_RESET = 0x0080  # acts on the rising edge of bit 7
    HALT = 0x0102


class StatuswordBit(enum.IntFlag):
    READY_TO_SWITCH_ON = 1 << 0
    SWITCHED_ON = 1 << 1
    OPERATION_ENABLED = 1 << 2
    FAULT = 1 << 3
    VOLTAGE_ENABLED = 1 << 4
    QUICK_STOP = 1 << 5
    SWITCH_ON_DISABLED = 1 << 6
    WARNING = 1 << 7
    OFFSET_CURRENT_MEASURED = 1 << 8
    REMOTE = 1 << 9
    TARGET_REACHED = 1 << 10
    INTERNAL_LIMIT_ACTIVE = 1 << 11
    REFRESH_POWER_STAGE = 1 << 14
    POSITION_REFERENCED = 1 << 15


class DriveState(enum.Enum):
    """Device states of the EPOS firmware spec (8.1.1); value = their example statusword."""

    START = 0x0000
    NOT_READY_TO_SWITCH_ON = 0x0100
    SWITCH_ON_DISABLED = 0x0140
    READY_TO_SWITCH_ON = 0x0121
    SWITCHED_ON = 0x0123
    REFRESH = 0x4123
    MEASURE_INIT = 0x4133
    OPERATION_ENABLED = 0x0137
    QUICK_STOP_ACTIVE = 0x0117
    FAULT_REACTION_ACTIVE_DISABLED = 0x010F
    FAULT_REACTION_ACTIVE_ENABLED = 0x011F
    FAULT = 0x0108
    UNKNOWN = -1  # a statusword matching no pattern


STATUSWORD_STATE_MASK = 0x417F  # bits 14, 8 and 6..0 decide the state
_STATES_BY_PATTERN = {s.value: s for s in DriveState if s is not DriveState.UNKNOWN}


def decode_statusword(statusword: int) -> DriveState:
    """The device state a statusword shows; UNKNOWN if it fits no pattern. Never raises."""
    return _STATES_BY_PATTERN.get(statusword & STATUSWORD_STATE_MASK, DriveState.UNKNOWN)


class OperationMode(enum.IntEnum):
    """Modes of operation (0x6060 / 0x6061)."""

    HOMING = 6
    PROFILE_VELOCITY = 3
    PROFILE_POSITION = 1
    POSITION = -1
    VELOCITY = -2
    CURRENT = -3
    DIAGNOSTIC = -4
    MASTER_ENCODER = -5
    STEP_DIRECTION = -6
