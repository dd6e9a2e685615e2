"""Host role: replies from frames. Each decoder reads one frame at ``pos`` of ``buf`` (its
length already checked), verifies the checksum in the same unpack, and returns the reply
or None.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from struct import Struct

from protocols.errors import Gx1Error
from protocols.gx1._commands import LEGACY_EEPROM, REPLY_LENGTH, STREAMABLE, C, Command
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
from protocols.gx1._scaling import (
    ANGLE_RAD_PER_COUNT,
    DEFAULT_GAINS,
    UNIT_PER_COUNT,
    GainScales,
    PerCount,
    Vec3,
)

_S5 = Struct(">BHH")
_S7 = Struct(">BhHH")
_S7U = Struct(">BHHH")
_S11 = Struct(">B3hHH")
_S13 = Struct(">B4hHH")
_S23 = Struct(">B9hHH")
_S23U = Struct(">B9HHH")
_S31 = Struct(">B13hHH")
_LEGACY_WORD = Struct(">H")
_A = ANGLE_RAD_PER_COUNT
_U = UNIT_PER_COUNT

_Buf = bytes | bytearray
Decoder = Callable[[_Buf, int, PerCount, int | None], "Reply | None"]
COMMAND_BY_BYTE = {int(c): c for c in Command}


def _dec_euler_accel_rate(buf: _Buf, pos: int, s: PerCount, address: int | None) -> Reply | None:
    h, r, p, y, ax, ay, az, gx, gy, gz, tt, cs = _S23.unpack_from(buf, pos)
    if (h + r + p + y + ax + ay + az + gx + gy + gz + tt) & 0xFFFF != cs:
        return None
    a, w = s.accel, s.rate
    return EulerAccelRate(
        r * _A, p * _A, y * _A, (ax * a, ay * a, az * a), (gx * w, gy * w, gz * w), tt
    )


def _dec_euler(buf: _Buf, pos: int, s: PerCount, address: int | None) -> Reply | None:
    h, r, p, y, tt, cs = _S11.unpack_from(buf, pos)
    if (h + r + p + y + tt) & 0xFFFF != cs:
        return None
    return EulerAngles(COMMAND_BY_BYTE[h], r * _A, p * _A, y * _A, tt)


def _checked(struct: Struct, buf: _Buf, pos: int) -> tuple[int, ...] | None:
    values = struct.unpack_from(buf, pos)
    return values if sum(values[:-1]) & 0xFFFF == values[-1] else None


def _scaled3(v: Sequence[int], per: float) -> Vec3:
    return (v[0] * per, v[1] * per, v[2] * per)


def _dec_vectors(buf: _Buf, pos: int, s: PerCount, address: int | None) -> Reply | None:
    v = _checked(_S23, buf, pos)
    if v is None:
        return None
    return Vectors(
        COMMAND_BY_BYTE[v[0]],
        _scaled3(v[1:4], s.mag),
        _scaled3(v[4:7], s.accel),
        _scaled3(v[7:10], s.rate),
        v[10],
    )


def _dec_raw(buf: _Buf, pos: int, s: PerCount, address: int | None) -> Reply | None:
    v = _checked(_S23U, buf, pos)
    if v is None:
        return None
    return RawSensorBits(v[1:4], v[4:7], v[7:10], v[10])


def _dec_quaternion(buf: _Buf, pos: int, s: PerCount, address: int | None) -> Reply | None:
    v = _checked(_S13, buf, pos)
    if v is None:
        return None
    return Quaternion(COMMAND_BY_BYTE[v[0]], (v[1] * _U, v[2] * _U, v[3] * _U, v[4] * _U), v[5])


def _dec_quat_vectors(buf: _Buf, pos: int, s: PerCount, address: int | None) -> Reply | None:
    v = _checked(_S31, buf, pos)
    if v is None:
        return None
    return QuaternionVectors(
        COMMAND_BY_BYTE[v[0]],
        (v[1] * _U, v[2] * _U, v[3] * _U, v[4] * _U),
        _scaled3(v[5:8], s.mag),
        _scaled3(v[8:11], s.accel),
        _scaled3(v[11:14], s.rate),
        v[14],
    )


def _dec_matrix(buf: _Buf, pos: int, s: PerCount, address: int | None) -> Reply | None:
    v = _checked(_S23, buf, pos)
    if v is None:
        return None
    w = [x * _U for x in v[1:10]]  # word k = m[i][j] with k = 3 j + i
    m = ((w[0], w[3], w[6]), (w[1], w[4], w[7]), (w[2], w[5], w[8]))
    return OrientationMatrix(COMMAND_BY_BYTE[v[0]], m, v[10])


def _dec_temperature(buf: _Buf, pos: int, s: PerCount, address: int | None) -> Reply | None:
    v = _checked(_S7, buf, pos)
    if v is None:
        return None
    return Temperature((v[1] * 5.0 / 65536.0 - 0.5) * 100.0, v[2])


def _dec_ack(buf: _Buf, pos: int, s: PerCount, address: int | None) -> Reply | None:
    v = _checked(_S5, buf, pos)
    return None if v is None else CommandAck(COMMAND_BY_BYTE[v[0]], v[1])


def _dec_continuous_ack(buf: _Buf, pos: int, s: PerCount, address: int | None) -> Reply | None:
    v = _checked(_S7U, buf, pos)
    if v is None or (v[1] != 0 and v[1] not in STREAMABLE):
        return None
    return ContinuousAck(v[1], v[2])


def _dec_eeprom_read(buf: _Buf, pos: int, s: PerCount, address: int | None) -> Reply | None:
    v = _checked(_S7U, buf, pos)
    return None if v is None else EepromValue(address, v[1], v[2])


def _dec_eeprom_written(buf: _Buf, pos: int, s: PerCount, address: int | None) -> Reply | None:
    v = _checked(_S7U, buf, pos)
    return None if v is None else EepromWritten(address, v[1], v[2])


def _dec_eeprom_read_legacy(buf: _Buf, pos: int, s: PerCount, address: int | None) -> Reply | None:
    return EepromValue(address, _LEGACY_WORD.unpack_from(buf, pos)[0], None)


def _dec_eeprom_written_legacy(
    buf: _Buf, pos: int, s: PerCount, address: int | None
) -> Reply | None:
    return EepromWritten(address, _LEGACY_WORD.unpack_from(buf, pos)[0], None)


def _dec_hard_iron_data(buf: _Buf, pos: int, s: PerCount, address: int | None) -> Reply | None:
    v = _checked(_S23, buf, pos)
    if v is None:
        return None
    m = s.mag
    return HardIronData(_scaled3(v[1:4], m), _scaled3(v[4:7], m), _scaled3(v[7:10], m), v[10])


def _dec_hard_iron_offset(buf: _Buf, pos: int, s: PerCount, address: int | None) -> Reply | None:
    v = _checked(_S11, buf, pos)
    return None if v is None else HardIronOffset(v[1:4], v[4])


def _dec_firmware(buf: _Buf, pos: int, s: PerCount, address: int | None) -> Reply | None:
    v = _checked(_S5, buf, pos)
    return None if v is None else FirmwareVersion(v[1])


def _dec_serial(buf: _Buf, pos: int, s: PerCount, address: int | None) -> Reply | None:
    v = _checked(_S5, buf, pos)
    return None if v is None else SerialNumber(v[1])


DECODERS: dict[Command, Decoder] = {
    C.RAW_SENSOR_BITS: _dec_raw,
    C.GYRO_STAB_VECTORS: _dec_vectors,
    C.INST_VECTORS: _dec_vectors,
    C.INST_QUATERNION: _dec_quaternion,
    C.GYRO_STAB_QUATERNION: _dec_quaternion,
    C.CAPTURE_GYRO_BIAS: _dec_ack,
    C.TEMPERATURE: _dec_temperature,
    C.READ_EEPROM_LEGACY: _dec_eeprom_read_legacy,
    C.WRITE_EEPROM_LEGACY: _dec_eeprom_written_legacy,
    C.INST_MATRIX: _dec_matrix,
    C.GYRO_STAB_MATRIX: _dec_matrix,
    C.GYRO_STAB_QUAT_VECTORS: _dec_quat_vectors,
    C.INST_EULER: _dec_euler,
    C.GYRO_STAB_EULER: _dec_euler,
    C.TARE: _dec_ack,
    C.CONTINUOUS: _dec_continuous_ack,
    C.REMOVE_TARE: _dec_ack,
    C.GYRO_STAB_QUAT_INST_VECTORS: _dec_quat_vectors,
    C.READ_EEPROM: _dec_eeprom_read,
    C.WRITE_EEPROM: _dec_eeprom_written,
    C.EULER_ACCEL_RATE: _dec_euler_accel_rate,
    C.INIT_HARD_IRON: _dec_ack,
    C.COLLECT_HARD_IRON: _dec_hard_iron_data,
    C.COMPUTE_HARD_IRON: _dec_hard_iron_offset,
    C.FIRMWARE_VERSION: _dec_firmware,
    C.SERIAL_NUMBER: _dec_serial,
}


def decode_reply(
    command: Command | int,
    frame: bytes | bytearray,
    gains: GainScales = DEFAULT_GAINS,
    *,
    address: int | None = None,
) -> Reply:
    """Decode one complete reply to ``command``; Gx1Error if it is not a valid one.

    ``address`` fills the EEPROM replies' address (the frame does not carry it).
    """
    try:
        command = Command(command)
    except ValueError:
        raise Gx1Error(f"unknown command 0x{command:02X}") from None
    length = REPLY_LENGTH[command]
    if length == 0:
        raise Gx1Error(f"{command.name} has no reply")
    if len(frame) != length:
        raise Gx1Error(f"{command.name} reply is {length} bytes, got {len(frame)}")
    if command not in LEGACY_EEPROM and frame[0] != command:
        raise Gx1Error(f"{command.name} reply starts with 0x{command:02X}, got 0x{frame[0]:02X}")
    reply = DECODERS[command](frame, 0, PerCount(gains), address)
    if reply is None:
        raise Gx1Error(f"{command.name} reply has a bad checksum or field: {bytes(frame).hex(' ')}")
    return reply
