"""What the numbers in a drive's answers mean: the error codes of responses (CANopen SDO
aborts and maxon's own) and the device error table (0x1003 history, EMCY).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass


class AbortCode(enum.IntEnum):
    """Communication error codes in responses: CANopen SDO aborts plus maxon's own."""

    NO_ERROR = 0x00000000
    TOGGLE_BIT_NOT_ALTERNATED = 0x05030000
    SDO_TIMEOUT = 0x05040000
    COMMAND_SPECIFIER_UNKNOWN = 0x05040001
    INVALID_BLOCK_SIZE = 0x05040002
    INVALID_SEQUENCE_NUMBER = 0x05040003
    BLOCK_CRC_ERROR = 0x05040004
    OUT_OF_MEMORY = 0x05040005
    UNSUPPORTED_ACCESS = 0x06010000
    READ_OF_WRITE_ONLY = 0x06010001
    WRITE_OF_READ_ONLY = 0x06010002
    OBJECT_DOES_NOT_EXIST = 0x06020000
    NOT_MAPPABLE = 0x06040041
    PDO_LENGTH_EXCEEDED = 0x06040042
    PARAMETER_INCOMPATIBILITY = 0x06040043
    INTERNAL_INCOMPATIBILITY = 0x06040047
    HARDWARE_ERROR = 0x06060000
    LENGTH_MISMATCH = 0x06070010
    LENGTH_TOO_HIGH = 0x06070012
    LENGTH_TOO_LOW = 0x06070013
    SUBINDEX_DOES_NOT_EXIST = 0x06090011
    VALUE_RANGE_EXCEEDED = 0x06090030
    VALUE_TOO_HIGH = 0x06090031
    VALUE_TOO_LOW = 0x06090032
    MAX_LESS_THAN_MIN = 0x06090036
    GENERAL_ERROR = 0x08000000
    CANNOT_TRANSFER_OR_STORE = 0x08000020
    LOCAL_CONTROL = 0x08000021
    DEVICE_STATE = 0x08000022
    WRONG_NMT_STATE = 0x0F00FFC0
    ILLEGAL_COMMAND = 0x0F00FFBF
    PASSWORD_INCORRECT = 0x0F00FFBE
    NOT_IN_SERVICE_MODE = 0x0F00FFBC
    WRONG_NODE_ID = 0x0F00FFB9

    @property
    def message(self) -> str:
        return ABORT_MESSAGES[self]


ABORT_MESSAGES: dict[int, str] = {
    AbortCode.NO_ERROR: "no error",
    AbortCode.TOGGLE_BIT_NOT_ALTERNATED: "toggle bit not alternated",
    AbortCode.SDO_TIMEOUT: "SDO protocol timed out",
    AbortCode.COMMAND_SPECIFIER_UNKNOWN: "client/server command specifier not valid or unknown",
    AbortCode.INVALID_BLOCK_SIZE: "invalid block size",
    AbortCode.INVALID_SEQUENCE_NUMBER: "invalid sequence number",
    AbortCode.BLOCK_CRC_ERROR: "CRC error",
    AbortCode.OUT_OF_MEMORY: "out of memory",
    AbortCode.UNSUPPORTED_ACCESS: "unsupported access to an object",
    AbortCode.READ_OF_WRITE_ONLY: "attempt to read a write-only object",
    AbortCode.WRITE_OF_READ_ONLY: "attempt to write a read-only object",
    AbortCode.OBJECT_DOES_NOT_EXIST: "object does not exist in the object dictionary",
    AbortCode.NOT_MAPPABLE: "object cannot be mapped to the PDO",
    AbortCode.PDO_LENGTH_EXCEEDED: "number/length of mapped objects would exceed PDO length",
    AbortCode.PARAMETER_INCOMPATIBILITY: "general parameter incompatibility",
    AbortCode.INTERNAL_INCOMPATIBILITY: "general internal incompatibility in the device",
    AbortCode.HARDWARE_ERROR: "access failed due to a hardware error",
    AbortCode.LENGTH_MISMATCH: "data type does not match, length of service parameter does not"
    " match",
    AbortCode.LENGTH_TOO_HIGH: "data type does not match, length of service parameter too high",
    AbortCode.LENGTH_TOO_LOW: "data type does not match, length of service parameter too low",
    AbortCode.SUBINDEX_DOES_NOT_EXIST: "sub-index does not exist",
    AbortCode.VALUE_RANGE_EXCEEDED: "value range of parameter exceeded",
    AbortCode.VALUE_TOO_HIGH: "value of parameter written too high",
    AbortCode.VALUE_TOO_LOW: "value of parameter written too low",
    AbortCode.MAX_LESS_THAN_MIN: "maximum value is less than minimum value",
    AbortCode.GENERAL_ERROR: "general error",
    AbortCode.CANNOT_TRANSFER_OR_STORE: "data cannot be transferred or stored to the application",
    AbortCode.LOCAL_CONTROL: "data cannot be transferred or stored because of local control",
    AbortCode.DEVICE_STATE: "data cannot be transferred or stored because of the present device"
    " state",
    AbortCode.WRONG_NMT_STATE: "device is in wrong NMT state",
    AbortCode.ILLEGAL_COMMAND: "RS232 command illegal (does not exist)",
    AbortCode.PASSWORD_INCORRECT: "password incorrect",
    AbortCode.NOT_IN_SERVICE_MODE: "device not in service mode",
    AbortCode.WRONG_NODE_ID: "error Node-ID (wrong CAN id)",
}


def abort_message(code: int) -> str:
    """The message for a response error code; never raises."""
    return ABORT_MESSAGES.get(code, f"unknown error code 0x{code & 0xFFFFFFFF:08X}")


@dataclass(frozen=True, slots=True)
class DeviceError:
    """An entry of the device error table (0x1003 history, EMCY) and its 0x1001 register bit."""

    code: int
    message: str
    register_bit: int


OVER_CURRENT = 0x2310

# Register bits as listed; codes listed without one take their CiA 301 class (0x8xxx
# communication 0x10, 0xFFxx manufacturer 0x80, 0x5114 voltage 0x04).
DEVICE_ERRORS: dict[int, DeviceError] = {
    e.code: e
    for e in (
        DeviceError(0x0000, "no error", 0x00),
        DeviceError(0x1000, "generic error", 0x01),
        DeviceError(OVER_CURRENT, "over-current", 0x02),
        DeviceError(0x3210, "over-voltage", 0x04),
        DeviceError(0x3220, "under-voltage", 0x04),
        DeviceError(0x4210, "over-temperature", 0x08),
        DeviceError(0x5113, "supply voltage (+5 V) too low", 0x04),
        DeviceError(0x5114, "supply voltage output stage too low", 0x04),
        DeviceError(0x6100, "internal software error", 0x20),
        DeviceError(0x6320, "software parameter error", 0x20),
        DeviceError(0x7320, "position sensor error", 0x20),
        DeviceError(0x8110, "CAN overrun error (objects lost)", 0x10),
        DeviceError(0x8111, "CAN overrun error", 0x10),
        DeviceError(0x8120, "CAN passive mode error", 0x10),
        DeviceError(0x8130, "CAN life guard error / heartbeat error", 0x10),
        DeviceError(0x8150, "CAN transmit COB-ID collision", 0x10),
        DeviceError(0x81FD, "CAN bus off", 0x10),
        DeviceError(0x81FE, "CAN Rx queue overrun", 0x10),
        DeviceError(0x81FF, "CAN Tx queue overrun", 0x10),
        DeviceError(0x8210, "CAN PDO length error", 0x10),
        DeviceError(0x8611, "following error", 0x20),
        DeviceError(0xFF01, "hall sensor error", 0x80),
        DeviceError(0xFF02, "index processing error", 0x80),
        DeviceError(0xFF03, "encoder resolution error", 0x80),
        DeviceError(0xFF04, "hall sensor not found error", 0x80),
        DeviceError(0xFF06, "negative limit error", 0x80),
        DeviceError(0xFF07, "positive limit error", 0x80),
        DeviceError(0xFF08, "hall angle detection error", 0x80),
        DeviceError(0xFF09, "software position limit error", 0x80),
        DeviceError(0xFF0A, "position sensor breach", 0x80),
        DeviceError(0xFF0B, "system overloaded", 0x20),
    )
}


def device_error_message(code: int) -> str:
    """The message for a device error code (0x1003 entries: low 16 bits); never raises."""
    entry = DEVICE_ERRORS.get(code & 0xFFFF)
    return entry.message if entry else f"unknown device error 0x{code & 0xFFFF:04X}"
