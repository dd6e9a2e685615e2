"""MicroStrain 3DM-GX1 serial protocol, both roles, as pure code (no I/O, threads or clock).

The host sends one command byte, sometimes with argument bytes, with no framing and no
checksum. The device answers with the command byte as header, big-endian 16-bit words and a
16-bit checksum; the legacy EEPROM commands 0x08/0x09 answer with a bare 2-byte word. Frames
carry no delimiter, so receivers find them by header byte, known length and checksum.

Host role: ``encode_*`` functions build command bytes, ``ReplyParser`` turns a byte stream
arriving in arbitrary chunks into typed replies in SI units (polled, continuous, or both).
Device role: ``CommandParser`` turns host bytes into requests, ``encode_reply`` builds reply
frames from SI values (quantized as the device scales) and ``encode_frame`` from raw words.

Units: angles rad, acceleration m/s^2 (the device reports g; 1 g = 9.80665 m/s^2, the
standard gravity that defines the g unit, rather than the rounded 9.81 some drivers use),
angular rate rad/s, magnetic field Gauss, temperature deg C.

One module per concern, each importing only those above it in this list; import the names
from here, the package's face:

    _commands        command bytes, argument and reply lengths, keys, EEPROM addresses
    _scaling         counts to SI units and back, the unit's gain scales
    _frames          the checksum, reply frames from raw words, word ranges
    _replies         the typed replies
    _encode          device role: reply frames from SI values
    _decode          host role: replies from frames
    _requests        the typed requests and their bytes
    _command_parser  device role: host bytes to requests
    _reply_parser    host role: the device's byte stream to replies
"""

from __future__ import annotations

from protocols.errors import Gx1Error
from protocols.gx1._command_parser import CommandParser
from protocols.gx1._commands import (
    ARGUMENT_LENGTH,
    BAUD_CODE,
    CALC_CYCLE_ADDRESSES,
    CALC_CYCLES,
    CONTINUOUS_CONFIRM,
    EEPROM_WRITE_END,
    EEPROM_WRITE_KEY,
    HARD_IRON_KEY,
    REPLY_LENGTH,
    STREAMABLE,
    TARE_KEY,
    Command,
    EepromAddress,
    calc_cycle_s,
)
from protocols.gx1._decode import decode_reply
from protocols.gx1._encode import encode_reply
from protocols.gx1._frames import checksum, encode_frame, frame_is_valid
from protocols.gx1._replies import (
    CommandAck,
    ContinuousAck,
    EepromValue,
    EepromWritten,
    EulerAccelRate,
    EulerAngles,
    FirmwareVersion,
    HardIronData,
    HardIronOffset,
    OrientationMatrix,
    Quaternion,
    QuaternionVectors,
    RawSensorBits,
    Reply,
    SerialNumber,
    Temperature,
    Vectors,
)
from protocols.gx1._reply_parser import ReplyParser
from protocols.gx1._requests import (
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
    encode_command,
    encode_compute_hard_iron,
    encode_continuous,
    encode_init_hard_iron,
    encode_read_eeprom,
    encode_remove_tare,
    encode_request,
    encode_stop_continuous,
    encode_tare,
    encode_write_eeprom,
)
from protocols.gx1._scaling import (
    ANGLE_RAD_PER_COUNT,
    DEFAULT_GAINS,
    DEFAULT_TICK_S,
    GAIN_DIVISOR,
    STANDARD_GRAVITY_MPS2,
    UNIT_PER_COUNT,
    Counts3,
    GainScales,
    Vec3,
    quantize,
    temperature_count,
)

__all__ = (
    "ANGLE_RAD_PER_COUNT",
    "ARGUMENT_LENGTH",
    "BAUD_CODE",
    "CALC_CYCLES",
    "CALC_CYCLE_ADDRESSES",
    "CONTINUOUS_CONFIRM",
    "DEFAULT_GAINS",
    "DEFAULT_TICK_S",
    "EEPROM_WRITE_END",
    "EEPROM_WRITE_KEY",
    "GAIN_DIVISOR",
    "HARD_IRON_KEY",
    "REPLY_LENGTH",
    "STANDARD_GRAVITY_MPS2",
    "STREAMABLE",
    "TARE_KEY",
    "UNIT_PER_COUNT",
    "BadArguments",
    "Command",
    "CommandAck",
    "CommandEvent",
    "CommandParser",
    "ComputeHardIron",
    "ContinuousAck",
    "Counts3",
    "EepromAddress",
    "EepromValue",
    "EepromWritten",
    "EulerAccelRate",
    "EulerAngles",
    "FirmwareVersion",
    "GainScales",
    "Gx1Error",
    "HardIronData",
    "HardIronOffset",
    "InitHardIron",
    "OrientationMatrix",
    "Poll",
    "Quaternion",
    "QuaternionVectors",
    "RawSensorBits",
    "ReadEeprom",
    "RemoveTare",
    "Reply",
    "ReplyParser",
    "Request",
    "SerialNumber",
    "SetContinuous",
    "Tare",
    "Temperature",
    "UnknownByte",
    "Vec3",
    "Vectors",
    "WriteEeprom",
    "calc_cycle_s",
    "checksum",
    "decode_reply",
    "encode_command",
    "encode_compute_hard_iron",
    "encode_continuous",
    "encode_frame",
    "encode_init_hard_iron",
    "encode_read_eeprom",
    "encode_remove_tare",
    "encode_reply",
    "encode_request",
    "encode_stop_continuous",
    "encode_tare",
    "encode_write_eeprom",
    "frame_is_valid",
    "quantize",
    "temperature_count",
)
