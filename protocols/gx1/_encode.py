"""Device role: a reply's bytes from SI values, quantized as the device scales."""

from __future__ import annotations

from collections.abc import Callable, Sequence

from protocols.errors import Gx1Error
from protocols.gx1._commands import STREAMABLE, C
from protocols.gx1._frames import check_int16, check_uint16, encode_frame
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
    DEFAULT_GAINS,
    UNIT_PER_COUNT,
    GainScales,
    angle_count,
    counts3,
    quantize,
    temperature_count,
)


def encode_reply(reply: Reply, gains: GainScales = DEFAULT_GAINS) -> bytes:
    """The bytes a device sends for ``reply``, quantized as the device scales."""
    encode = _ENCODERS.get(type(reply))
    if encode is None:
        raise Gx1Error(f"not a 3DM-GX1 reply: {reply!r}")
    return encode(reply, gains)


def _enc_euler(r: EulerAngles, g: GainScales) -> bytes:
    if r.command not in (C.INST_EULER, C.GYRO_STAB_EULER):
        raise Gx1Error(f"Euler angles come from 0x0D or 0x0E, not {r.command!r}")
    angles = [angle_count(a) for a in (r.roll_rad, r.pitch_rad, r.yaw_rad)]
    return encode_frame(r.command, [*angles, check_uint16(r.timer_ticks, "timer_ticks")])


def _enc_euler_accel_rate(r: EulerAccelRate, g: GainScales) -> bytes:
    words = [angle_count(a) for a in (r.roll_rad, r.pitch_rad, r.yaw_rad)]
    words += counts3(r.accel_mps2, g.accel_mps2_per_count)
    words += counts3(r.rate_rad_s, g.rate_rad_s_per_count)
    words.append(check_uint16(r.timer_ticks, "timer_ticks"))
    return encode_frame(C.EULER_ACCEL_RATE, words)


def _vector_words(r: Vectors | QuaternionVectors, g: GainScales) -> list[int]:
    return [
        *counts3(r.mag_gauss, g.mag_gauss_per_count),
        *counts3(r.accel_mps2, g.accel_mps2_per_count),
        *counts3(r.rate_rad_s, g.rate_rad_s_per_count),
    ]


def _enc_vectors(r: Vectors, g: GainScales) -> bytes:
    if r.command not in (C.GYRO_STAB_VECTORS, C.INST_VECTORS):
        raise Gx1Error(f"vectors come from 0x02 or 0x03, not {r.command!r}")
    words = [*_vector_words(r, g), check_uint16(r.timer_ticks, "timer_ticks")]
    return encode_frame(r.command, words)


def _enc_raw(r: RawSensorBits, g: GainScales) -> bytes:
    words = [check_uint16(c, "raw count") for group in (r.mag, r.accel, r.rate) for c in group]
    if len(words) != 9:
        raise Gx1Error("raw sensor bits need 3 x 3 counts")
    return encode_frame(C.RAW_SENSOR_BITS, [*words, check_uint16(r.timer_ticks, "timer_ticks")])


def _quat_words(q: Sequence[float]) -> list[int]:
    if len(q) != 4:
        raise Gx1Error(f"a quaternion has 4 components, got {len(q)}")
    return [quantize(v, UNIT_PER_COUNT) for v in q]


def _enc_quaternion(r: Quaternion, g: GainScales) -> bytes:
    if r.command not in (C.INST_QUATERNION, C.GYRO_STAB_QUATERNION):
        raise Gx1Error(f"quaternions come from 0x04 or 0x05, not {r.command!r}")
    return encode_frame(r.command, [*_quat_words(r.q), check_uint16(r.timer_ticks, "timer_ticks")])


def _enc_quat_vectors(r: QuaternionVectors, g: GainScales) -> bytes:
    if r.command not in (C.GYRO_STAB_QUAT_VECTORS, C.GYRO_STAB_QUAT_INST_VECTORS):
        raise Gx1Error(f"quaternion and vectors come from 0x0C or 0x12, not {r.command!r}")
    words = [*_quat_words(r.q), *_vector_words(r, g), check_uint16(r.timer_ticks, "timer_ticks")]
    return encode_frame(r.command, words)


def _enc_matrix(r: OrientationMatrix, g: GainScales) -> bytes:
    if r.command not in (C.INST_MATRIX, C.GYRO_STAB_MATRIX):
        raise Gx1Error(f"matrices come from 0x0A or 0x0B, not {r.command!r}")
    if len(r.m) != 3 or any(len(row) != 3 for row in r.m):
        raise Gx1Error("an orientation matrix is 3 x 3")
    words = [quantize(r.m[i][j], UNIT_PER_COUNT) for j in range(3) for i in range(3)]
    return encode_frame(r.command, [*words, check_uint16(r.timer_ticks, "timer_ticks")])


def _enc_temperature(r: Temperature, g: GainScales) -> bytes:
    raw = temperature_count(r.temperature_C)
    return encode_frame(C.TEMPERATURE, [raw, check_uint16(r.timer_ticks, "timer_ticks")])


def _enc_ack(r: CommandAck, g: GainScales) -> bytes:
    if r.command not in _ACK_COMMANDS:
        raise Gx1Error(f"a 5-byte acknowledgement answers 0x06/0x0F/0x11/0x40, not {r.command!r}")
    return encode_frame(r.command, [check_uint16(r.timer_ticks, "timer_ticks")])


def _enc_continuous_ack(r: ContinuousAck, g: GainScales) -> bytes:
    if r.streamed != 0 and r.streamed not in STREAMABLE:
        raise Gx1Error(f"0x{r.streamed:02X} is not a streamable command")
    return encode_frame(C.CONTINUOUS, [r.streamed, check_uint16(r.timer_ticks, "timer_ticks")])


def _enc_eeprom(r: EepromValue | EepromWritten, g: GainScales) -> bytes:
    value = check_uint16(r.value, "EEPROM value")
    if r.timer_ticks is None:
        return value.to_bytes(2, "big")
    header = C.READ_EEPROM if isinstance(r, EepromValue) else C.WRITE_EEPROM
    return encode_frame(header, [value, check_uint16(r.timer_ticks, "timer_ticks")])


def _enc_hard_iron_data(r: HardIronData, g: GainScales) -> bytes:
    per = g.mag_gauss_per_count
    words = [
        *counts3(r.mag_gauss, per),
        *counts3(r.mag_min_gauss, per),
        *counts3(r.mag_max_gauss, per),
        check_uint16(r.timer_ticks, "timer_ticks"),
    ]
    return encode_frame(C.COLLECT_HARD_IRON, words)


def _enc_hard_iron_offset(r: HardIronOffset, g: GainScales) -> bytes:
    if len(r.offset_counts) != 3:
        raise Gx1Error("hard-iron offsets have 3 components")
    words = [check_int16(c, "offset") for c in r.offset_counts]
    return encode_frame(C.COMPUTE_HARD_IRON, [*words, check_uint16(r.timer_ticks, "timer_ticks")])


def _enc_firmware(r: FirmwareVersion, g: GainScales) -> bytes:
    return encode_frame(C.FIRMWARE_VERSION, [check_uint16(r.number, "firmware number")])


def _enc_serial(r: SerialNumber, g: GainScales) -> bytes:
    return encode_frame(C.SERIAL_NUMBER, [check_uint16(r.number, "serial number")])


_ACK_COMMANDS = frozenset({C.CAPTURE_GYRO_BIAS, C.TARE, C.REMOVE_TARE, C.INIT_HARD_IRON})

_ENCODERS: dict[type, Callable[..., bytes]] = {
    EulerAngles: _enc_euler,
    EulerAccelRate: _enc_euler_accel_rate,
    Vectors: _enc_vectors,
    RawSensorBits: _enc_raw,
    Quaternion: _enc_quaternion,
    QuaternionVectors: _enc_quat_vectors,
    OrientationMatrix: _enc_matrix,
    Temperature: _enc_temperature,
    CommandAck: _enc_ack,
    ContinuousAck: _enc_continuous_ack,
    EepromValue: _enc_eeprom,
    EepromWritten: _enc_eeprom,
    HardIronData: _enc_hard_iron_data,
    HardIronOffset: _enc_hard_iron_offset,
    FirmwareVersion: _enc_firmware,
    SerialNumber: _enc_serial,
}
