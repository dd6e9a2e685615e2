"""The requests (ReadObject, WriteObject, SendNMTService, any other) and their responses: the
typed content of a frame, each able to encode itself and decode its answer.
"""

from __future__ import annotations

import enum
import struct
from binascii import crc_hqx
from dataclasses import dataclass
from typing import ClassVar

from protocols.epos._datatypes import DataType
from protocols.epos._frames import (
    NO_RESPONSE_OPCODES,
    RESPONSE_OPCODE,
    Frame,
    Opcode,
    encode_frame,
)
from protocols.errors import EposError


@dataclass(frozen=True, slots=True)
class ReadObjectResponse:
    """Error code (0 = ok) and the object's 4 data bytes (unused high bytes zero)."""

    error_code: int
    data: bytes = bytes(4)

    @property
    def ok(self) -> bool:
        return self.error_code == 0

    def value(self, dtype: DataType) -> int:
        return dtype.decode(self.data)

    def encode(self) -> bytes:
        return encode_frame(RESPONSE_OPCODE, self.error_code.to_bytes(4, "little") + self.data)


@dataclass(frozen=True, slots=True)
class WriteObjectResponse:
    error_code: int

    @property
    def ok(self) -> bool:
        return self.error_code == 0

    def encode(self) -> bytes:
        return encode_frame(RESPONSE_OPCODE, self.error_code.to_bytes(4, "little"))


@dataclass(frozen=True, slots=True)
class RawResponse:
    """Response to a ``RawRequest``: error code, then whatever data the command returns."""

    error_code: int
    data: bytes = b""

    @property
    def ok(self) -> bool:
        return self.error_code == 0

    def encode(self) -> bytes:
        return encode_frame(RESPONSE_OPCODE, self.error_code.to_bytes(4, "little") + self.data)


Response = ReadObjectResponse | WriteObjectResponse | RawResponse


def _error_code(data: bytes) -> int:
    return int.from_bytes(data[:4], "little")


@dataclass(frozen=True, slots=True)
class ReadObject:
    """Read an object of up to 4 bytes (opcode 0x10) from node ``node_id`` (0 = this drive)."""

    index: int
    subindex: int
    node_id: int
    opcode: ClassVar[int] = Opcode.READ_OBJECT
    expects_response: ClassVar[bool] = True

    def payload(self) -> bytes:
        return bytes((self.index & 0xFF, self.index >> 8, self.subindex, self.node_id))

    def encode(self) -> bytes:
        index, sub, node = self.index, self.subindex, self.node_id
        crc = crc_hqx(bytes((0x10, 0x01, index >> 8, index & 0xFF, node, sub)), 0)
        return bytes((0x10, 0x01, index & 0xFF, index >> 8, sub, node, crc & 0xFF, crc >> 8))

    def decode_response(self, frame: Frame) -> ReadObjectResponse | None:
        return self.decode_data(frame.data)

    def decode_data(self, data: bytes) -> ReadObjectResponse | None:
        """The answer in a response's data bytes (CRC checked); None if it does not fit."""
        if len(data) != 8:
            return None
        return ReadObjectResponse(int.from_bytes(data[:4], "little"), data[4:])


@dataclass(frozen=True, slots=True)
class WriteObject:
    """Write an object of up to 4 bytes (opcode 0x11).

    ``data`` is the 4 bytes sent (objects shorter than 4 bytes zero-filled, as maxon's library
    does); a decoded request may also carry 2 bytes, from hosts that send Len-1 = 2.
    """

    index: int
    subindex: int
    node_id: int
    data: bytes
    opcode: ClassVar[int] = Opcode.WRITE_OBJECT
    expects_response: ClassVar[bool] = True

    def __post_init__(self) -> None:
        if len(self.data) not in (2, 4):
            raise EposError(f"WriteObject data must be 4 (or 2) bytes, got {len(self.data)}")

    def payload(self) -> bytes:
        return bytes((self.index & 0xFF, self.index >> 8, self.subindex, self.node_id)) + self.data

    def encode(self) -> bytes:
        return encode_frame(Opcode.WRITE_OBJECT, self.payload())

    def decode_response(self, frame: Frame) -> WriteObjectResponse | None:
        return self.decode_data(frame.data)

    def decode_data(self, data: bytes) -> WriteObjectResponse | None:
        """The answer in a response's data bytes (CRC checked); None if it does not fit."""
        if len(data) != 4:
            return None
        return WriteObjectResponse(_error_code(data))


@dataclass(frozen=True, slots=True)
class SendNMTService:
    """An NMT command to ``node_id`` (0 = all nodes), e.g. 1 = start; no response frame."""

    node_id: int
    command: int
    opcode: ClassVar[int] = Opcode.SEND_NMT_SERVICE
    expects_response: ClassVar[bool] = False

    def payload(self) -> bytes:
        return struct.pack("<HH", self.node_id, self.command)

    def encode(self) -> bytes:
        return encode_frame(Opcode.SEND_NMT_SERVICE, self.payload())

    def decode_response(self, frame: Frame) -> None:
        return None

    def decode_data(self, data: bytes) -> None:
        """No response frame answers an NMT command: none fits."""
        return None


@dataclass(frozen=True, slots=True)
class RawRequest:
    """Any other command (segmented transfers, CAN frames, unknown opcodes) as opcode + data."""

    opcode: int
    data: bytes

    @property
    def expects_response(self) -> bool:
        return self.opcode not in NO_RESPONSE_OPCODES

    def payload(self) -> bytes:
        return self.data

    def encode(self) -> bytes:
        return encode_frame(self.opcode, self.data)

    def decode_response(self, frame: Frame) -> RawResponse | None:
        return self.decode_data(frame.data)

    def decode_data(self, data: bytes) -> RawResponse | None:
        """The answer in a response's data bytes (CRC checked); None if it does not fit."""
        if len(data) < 4:
            return None
        return RawResponse(_error_code(data), data[4:])


Request = ReadObject | WriteObject | SendNMTService | RawRequest


def decode_request(frame: Frame) -> Request:
    """The typed request in a (CRC-checked) frame; layouts we do not know become RawRequest."""
    data, opcode = frame.data, frame.opcode
    if opcode == Opcode.READ_OBJECT and len(data) == 4:
        return ReadObject(data[0] | data[1] << 8, data[2], data[3])
    if opcode == Opcode.WRITE_OBJECT and len(data) in (8, 6):
        return WriteObject(data[0] | data[1] << 8, data[2], data[3], data[4:])
    if opcode == Opcode.SEND_NMT_SERVICE and len(data) == 4:
        node_id, command = struct.unpack("<HH", data)
        return SendNMTService(node_id, command)
    return RawRequest(opcode, data)


class NmtCommand(enum.IntEnum):
    START_REMOTE_NODE = 1
    STOP_REMOTE_NODE = 2
    ENTER_PRE_OPERATIONAL = 128
    RESET_NODE = 129
    RESET_COMMUNICATION = 130
