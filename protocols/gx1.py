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
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import IntEnum
from struct import Struct

from protocols.errors import Gx1Error

STANDARD_GRAVITY_MPS2 = 9.80665
GAIN_DIVISOR = 32_768_000  # vector = int16 * GainScale / 32 768 000 (in g, rad/s, Gauss)
ANGLE_RAD_PER_COUNT = 2.0 * math.pi / 65536.0  # Euler angles: 360 deg / 2^16
UNIT_PER_COUNT = 1.0 / 8192.0  # quaternion and matrix elements: 1.0 = 8192
DEFAULT_TICK_S = 0.0065536  # TimerTicks period and calculation cycle at the EEPROM defaults

TARE_KEY = b"\xc1\xc3\xc5"  # argument bytes of tare (0x0F) and remove tare (0x11)
EEPROM_WRITE_KEY = 0x71  # first argument byte of the EEPROM writes (0x09, 0x29)
EEPROM_WRITE_END = 0xAA  # last argument byte of the EEPROM writes
HARD_IRON_KEY = b"\x71\x3e"  # argument bytes of the hard-iron init (0x40) and compute (0x42)
CONTINUOUS_CONFIRM = 0x00  # middle byte of set-continuous: "confirms user intent"


class Command(IntEnum):
    NULL = 0x00  # a lone null byte some hosts send after opening the port; no reply
    RAW_SENSOR_BITS = 0x01
    GYRO_STAB_VECTORS = 0x02
    INST_VECTORS = 0x03
    INST_QUATERNION = 0x04
    GYRO_STAB_QUATERNION = 0x05
    CAPTURE_GYRO_BIAS = 0x06
    TEMPERATURE = 0x07
    READ_EEPROM_LEGACY = 0x08
    WRITE_EEPROM_LEGACY = 0x09
    INST_MATRIX = 0x0A
    GYRO_STAB_MATRIX = 0x0B
    GYRO_STAB_QUAT_VECTORS = 0x0C
    INST_EULER = 0x0D
    GYRO_STAB_EULER = 0x0E
    TARE = 0x0F
    CONTINUOUS = 0x10
    REMOVE_TARE = 0x11
    GYRO_STAB_QUAT_INST_VECTORS = 0x12
    READ_EEPROM = 0x28
    WRITE_EEPROM = 0x29
    EULER_ACCEL_RATE = 0x31
    INIT_HARD_IRON = 0x40
    COLLECT_HARD_IRON = 0x41
    COMPUTE_HARD_IRON = 0x42
    FIRMWARE_VERSION = 0xF0
    SERIAL_NUMBER = 0xF1


C = Command

# Total reply bytes, header and checksum included (legacy EEPROM: a bare word).
REPLY_LENGTH: dict[Command, int] = {
    C.NULL: 0,
    C.RAW_SENSOR_BITS: 23,
    C.GYRO_STAB_VECTORS: 23,
    C.INST_VECTORS: 23,
    C.INST_QUATERNION: 13,
    C.GYRO_STAB_QUATERNION: 13,
    C.CAPTURE_GYRO_BIAS: 5,
    C.TEMPERATURE: 7,
    C.READ_EEPROM_LEGACY: 2,
    C.WRITE_EEPROM_LEGACY: 2,
    C.INST_MATRIX: 23,
    C.GYRO_STAB_MATRIX: 23,
    C.GYRO_STAB_QUAT_VECTORS: 31,
    C.INST_EULER: 11,
    C.GYRO_STAB_EULER: 11,
    C.TARE: 5,
    C.CONTINUOUS: 7,
    C.REMOVE_TARE: 5,
    C.GYRO_STAB_QUAT_INST_VECTORS: 31,
    C.READ_EEPROM: 7,
    C.WRITE_EEPROM: 7,
    C.EULER_ACCEL_RATE: 23,
    C.INIT_HARD_IRON: 5,
    C.COLLECT_HARD_IRON: 23,
    C.COMPUTE_HARD_IRON: 11,
    C.FIRMWARE_VERSION: 5,
    C.SERIAL_NUMBER: 5,
}

# Argument bytes after the command byte.
ARGUMENT_LENGTH: dict[Command, int] = {
    C.READ_EEPROM_LEGACY: 1,
    C.WRITE_EEPROM_LEGACY: 5,
    C.TARE: 3,
    C.CONTINUOUS: 2,
    C.REMOVE_TARE: 3,
    C.READ_EEPROM: 2,
    C.WRITE_EEPROM: 6,
    C.INIT_HARD_IRON: 2,
    C.COMPUTE_HARD_IRON: 5,
}

# Data commands that sources stream in continuous mode (``10 00 CC``).
STREAMABLE: frozenset[Command] = frozenset(
    {
        C.RAW_SENSOR_BITS,
        C.GYRO_STAB_VECTORS,
        C.INST_VECTORS,
        C.INST_QUATERNION,
        C.GYRO_STAB_QUATERNION,
        C.INST_MATRIX,
        C.GYRO_STAB_MATRIX,
        C.GYRO_STAB_QUAT_VECTORS,
        C.INST_EULER,
        C.GYRO_STAB_EULER,
        C.GYRO_STAB_QUAT_INST_VECTORS,
        C.EULER_ACCEL_RATE,
    }
)

_LEGACY = frozenset({C.READ_EEPROM_LEGACY, C.WRITE_EEPROM_LEGACY})


class EepromAddress(IntEnum):
    BAUD_RATE = 44  # 21 selects 115200; other codes are not documented in the sources
    GYRO_STABILIZATION = 122
    GYRO_GAIN_SCALE = 130
    ACCEL_GAIN_SCALE = 230
    MAG_GAIN_SCALE = 232
    MODEL_NUMBER = 234
    CALC_CYCLE_1 = 238  # calculation cycle factors: defaults 16, 16, 256, 1
    CALC_CYCLE_2 = 240
    CALC_CYCLE_3 = 242
    CALC_CYCLE_4 = 246


BAUD_CODE: dict[int, int] = {115200: 21}  # EEPROM 44 value per baud, as far as confirmed

CALC_CYCLE_ADDRESSES = (
    EepromAddress.CALC_CYCLE_1,
    EepromAddress.CALC_CYCLE_2,
    EepromAddress.CALC_CYCLE_3,
    EepromAddress.CALC_CYCLE_4,
)
CALC_CYCLES: dict[str, tuple[int, int, int, int]] = {
    "default": (16, 16, 256, 1),  # 6.5536 ms, the factory setting (IMU3)
    "10ms": (4, 10, 250, 10),  # "100 Hz" (JAV, JAGE, IMU3)
    "3ms": (4, 10, 250, 3),  # "333 Hz" (PROP)
}
"""The calculation-cycle EEPROM sets the sources use; each takes effect at the next power-up."""


def calc_cycle_s(v238: int, v240: int, v242: int, v246: int) -> float:
    """Internal calculation cycle from the EEPROM factors: their product x 100 ns.

    A rule derived to fit the three known settings (16/16/256/1 -> 6.5536 ms,
    4/10/250/10 -> 10 ms, 4/10/250/3 -> 3 ms); the manual text defining it is not available.
    """
    return v238 * v240 * v242 * v246 * 100e-9


@dataclass(frozen=True, slots=True)
class GainScales:
    """The unit's vector gain scales (EEPROM 230 accel, 130 gyro, 232 mag); unit-specific."""

    accel: int = 7000
    gyro: int = 8500
    mag: int = 2000

    def __post_init__(self) -> None:
        for name in ("accel", "gyro", "mag"):
            value = getattr(self, name)
            if not isinstance(value, int) or not 0 < value <= 0xFFFF:
                raise Gx1Error(f"{name} gain scale must be an integer in 1..65535, got {value!r}")

    @property
    def accel_mps2_per_count(self) -> float:
        return self.accel / GAIN_DIVISOR * STANDARD_GRAVITY_MPS2

    @property
    def rate_rad_s_per_count(self) -> float:
        return self.gyro / GAIN_DIVISOR

    @property
    def mag_gauss_per_count(self) -> float:
        return self.mag / GAIN_DIVISOR


DEFAULT_GAINS = GainScales()

Vec3 = tuple[float, float, float]
Counts3 = tuple[int, int, int]


# ---------------------------------------------------------------------------------------------
# Replies (device -> host)


@dataclass(frozen=True, slots=True)
class EulerAngles:
    """0x0D (instantaneous) or 0x0E (gyro-stabilized)."""

    command: Command
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    timer_ticks: int


@dataclass(frozen=True, slots=True)
class EulerAccelRate:
    """0x31: gyro-stabilized Euler angles, acceleration and compensated angular rate."""

    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    accel_mps2: Vec3
    rate_rad_s: Vec3
    timer_ticks: int


@dataclass(frozen=True, slots=True)
class Vectors:
    """0x02 (gyro-stabilized) or 0x03 (instantaneous): magnetic field, accel, angular rate."""

    command: Command
    mag_gauss: Vec3
    accel_mps2: Vec3
    rate_rad_s: Vec3
    timer_ticks: int


@dataclass(frozen=True, slots=True)
class RawSensorBits:
    """0x01: unscaled, unsigned ADC counts."""

    mag: Counts3
    accel: Counts3
    rate: Counts3
    timer_ticks: int


@dataclass(frozen=True, slots=True)
class Quaternion:
    """0x04 (instantaneous) or 0x05 (gyro-stabilized); q = (q0, q1, q2, q3), q0 scalar."""

    command: Command
    q: tuple[float, float, float, float]
    timer_ticks: int


@dataclass(frozen=True, slots=True)
class QuaternionVectors:
    """0x0C (stabilized vectors) or 0x12 (instantaneous vectors) with the stabilized q."""

    command: Command
    q: tuple[float, float, float, float]
    mag_gauss: Vec3
    accel_mps2: Vec3
    rate_rad_s: Vec3
    timer_ticks: int


@dataclass(frozen=True, slots=True)
class OrientationMatrix:
    """0x0A (instantaneous) or 0x0B (gyro-stabilized); ``m[i][j]``, sent column by column."""

    command: Command
    m: tuple[Vec3, Vec3, Vec3]
    timer_ticks: int


@dataclass(frozen=True, slots=True)
class Temperature:
    """0x07."""

    temperature_C: float
    timer_ticks: int


@dataclass(frozen=True, slots=True)
class CommandAck:
    """The 5-byte reply of 0x06, 0x0F, 0x11 and 0x40 (its word taken to be TimerTicks)."""

    command: Command
    timer_ticks: int


@dataclass(frozen=True, slots=True)
class ContinuousAck:
    """0x10: the command now streamed (0 when stopped)."""

    streamed: int
    timer_ticks: int


@dataclass(frozen=True, slots=True)
class EepromValue:
    """0x28, or legacy 0x08 (``timer_ticks`` None: bare word, no checksum).

    ``address`` is what the host asked for; the reply itself does not carry it.
    """

    address: int | None
    value: int
    timer_ticks: int | None


@dataclass(frozen=True, slots=True)
class EepromWritten:
    """0x29 (value echo, TimerTicks), or legacy 0x09 (``timer_ticks`` None: bare echo)."""

    address: int | None
    value: int
    timer_ticks: int | None


@dataclass(frozen=True, slots=True)
class HardIronData:
    """0x41: the magnetic field, and the minimum and maximum collected so far."""

    mag_gauss: Vec3
    mag_min_gauss: Vec3
    mag_max_gauss: Vec3
    timer_ticks: int


@dataclass(frozen=True, slots=True)
class HardIronOffset:
    """0x42: computed offsets, in magnetometer counts (their scaling is not documented)."""

    offset_counts: Counts3
    timer_ticks: int


@dataclass(frozen=True, slots=True)
class FirmwareVersion:
    """0xF0: decimal firmware number, shown as major.minor.build (#.#.##)."""

    number: int

    @property
    def version(self) -> str:
        n = self.number
        return f"{n // 1000}.{(n % 1000) // 100}.{n % 100:02d}"


@dataclass(frozen=True, slots=True)
class SerialNumber:
    """0xF1."""

    number: int


Reply = (
    EulerAngles
    | EulerAccelRate
    | Vectors
    | RawSensorBits
    | Quaternion
    | QuaternionVectors
    | OrientationMatrix
    | Temperature
    | CommandAck
    | ContinuousAck
    | EepromValue
    | EepromWritten
    | HardIronData
    | HardIronOffset
    | FirmwareVersion
    | SerialNumber
)


# ---------------------------------------------------------------------------------------------
# Checksum and raw frames


def checksum(frame: bytes | bytearray | memoryview) -> int:
    """Header byte (unsigned) + every big-endian word after it, mod 2^16.

    ``frame`` is a reply without its checksum: the header and an even number of bytes.
    """
    if len(frame) % 2 != 1:
        raise Gx1Error(f"a frame without checksum has odd length, got {len(frame)} bytes")
    return (frame[0] + (sum(frame[1::2]) << 8) + sum(frame[2::2])) & 0xFFFF


def frame_is_valid(frame: bytes | bytearray | memoryview) -> bool:
    """True if ``frame`` (header, words, checksum) carries a matching checksum."""
    n = len(frame)
    if n < 3 or n % 2 != 1:
        return False
    return checksum(frame[:-2]) == (frame[-2] << 8 | frame[-1])


def encode_frame(command: int, words: Sequence[int]) -> bytes:
    """A checksummed reply from raw words (each -32768..65535, sent as 16 bits)."""
    if not 0 <= command <= 0xFF:
        raise Gx1Error(f"header must be a byte, got {command}")
    for word in words:
        if not -0x8000 <= word <= 0xFFFF:
            raise Gx1Error(f"word {word} does not fit 16 bits")
    body = bytes([command]) + b"".join((w & 0xFFFF).to_bytes(2, "big") for w in words)
    return body + checksum(body).to_bytes(2, "big")


# ---------------------------------------------------------------------------------------------
# Quantization (device role): round to nearest, saturate vectors at int16, wrap angles


def quantize(value: float, per_count: float) -> int:
    """The int16 word for ``value``: round to nearest, saturate at -32768..32767."""
    x = value / per_count
    if x != x:
        raise Gx1Error(f"cannot quantize {value!r}")
    return round(-32768.0 if x < -32768.0 else 32767.0 if x > 32767.0 else x)


def _angle_count(rad: float) -> int:
    if not math.isfinite(rad):
        raise Gx1Error(f"cannot quantize angle {rad!r}")
    return (round(rad / ANGLE_RAD_PER_COUNT) + 32768) % 65536 - 32768


def _counts3(values: Sequence[float], per_count: float) -> list[int]:
    if len(values) != 3:
        raise Gx1Error(f"expected 3 components, got {len(values)}")
    return [quantize(v, per_count) for v in values]


def _uint16(value: int, name: str) -> int:
    if not isinstance(value, int) or not 0 <= value <= 0xFFFF:
        raise Gx1Error(f"{name} must be an integer in 0..65535, got {value!r}")
    return value


def _int16(value: int, name: str) -> int:
    if not isinstance(value, int) or not -0x8000 <= value <= 0x7FFF:
        raise Gx1Error(f"{name} must be an integer in -32768..32767, got {value!r}")
    return value


def temperature_count(temperature_C: float) -> int:
    """Raw temperature word for a temperature: inverse of ((raw * 5/65536) - 0.5) * 100."""
    return quantize(temperature_C / 100.0 + 0.5, 5.0 / 65536.0)


def encode_reply(reply: Reply, gains: GainScales = DEFAULT_GAINS) -> bytes:
    """The bytes a device sends for ``reply``, quantized as the device scales."""
    encode = _ENCODERS.get(type(reply))
    if encode is None:
        raise Gx1Error(f"not a 3DM-GX1 reply: {reply!r}")
    return encode(reply, gains)


def _enc_euler(r: EulerAngles, g: GainScales) -> bytes:
    if r.command not in (C.INST_EULER, C.GYRO_STAB_EULER):
        raise Gx1Error(f"Euler angles come from 0x0D or 0x0E, not {r.command!r}")
    angles = [_angle_count(a) for a in (r.roll_rad, r.pitch_rad, r.yaw_rad)]
    return encode_frame(r.command, [*angles, _uint16(r.timer_ticks, "timer_ticks")])


def _enc_euler_accel_rate(r: EulerAccelRate, g: GainScales) -> bytes:
    words = [_angle_count(a) for a in (r.roll_rad, r.pitch_rad, r.yaw_rad)]
    words += _counts3(r.accel_mps2, g.accel_mps2_per_count)
    words += _counts3(r.rate_rad_s, g.rate_rad_s_per_count)
    words.append(_uint16(r.timer_ticks, "timer_ticks"))
    return encode_frame(C.EULER_ACCEL_RATE, words)


def _vector_words(r: Vectors | QuaternionVectors, g: GainScales) -> list[int]:
    return [
        *_counts3(r.mag_gauss, g.mag_gauss_per_count),
        *_counts3(r.accel_mps2, g.accel_mps2_per_count),
        *_counts3(r.rate_rad_s, g.rate_rad_s_per_count),
    ]


def _enc_vectors(r: Vectors, g: GainScales) -> bytes:
    if r.command not in (C.GYRO_STAB_VECTORS, C.INST_VECTORS):
        raise Gx1Error(f"vectors come from 0x02 or 0x03, not {r.command!r}")
    words = [*_vector_words(r, g), _uint16(r.timer_ticks, "timer_ticks")]
    return encode_frame(r.command, words)


def _enc_raw(r: RawSensorBits, g: GainScales) -> bytes:
    words = [_uint16(c, "raw count") for group in (r.mag, r.accel, r.rate) for c in group]
    if len(words) != 9:
        raise Gx1Error("raw sensor bits need 3 x 3 counts")
    return encode_frame(C.RAW_SENSOR_BITS, [*words, _uint16(r.timer_ticks, "timer_ticks")])


def _quat_words(q: Sequence[float]) -> list[int]:
    if len(q) != 4:
        raise Gx1Error(f"a quaternion has 4 components, got {len(q)}")
    return [quantize(v, UNIT_PER_COUNT) for v in q]


def _enc_quaternion(r: Quaternion, g: GainScales) -> bytes:
    if r.command not in (C.INST_QUATERNION, C.GYRO_STAB_QUATERNION):
        raise Gx1Error(f"quaternions come from 0x04 or 0x05, not {r.command!r}")
    return encode_frame(r.command, [*_quat_words(r.q), _uint16(r.timer_ticks, "timer_ticks")])


def _enc_quat_vectors(r: QuaternionVectors, g: GainScales) -> bytes:
    if r.command not in (C.GYRO_STAB_QUAT_VECTORS, C.GYRO_STAB_QUAT_INST_VECTORS):
        raise Gx1Error(f"quaternion and vectors come from 0x0C or 0x12, not {r.command!r}")
    words = [*_quat_words(r.q), *_vector_words(r, g), _uint16(r.timer_ticks, "timer_ticks")]
    return encode_frame(r.command, words)


def _enc_matrix(r: OrientationMatrix, g: GainScales) -> bytes:
    if r.command not in (C.INST_MATRIX, C.GYRO_STAB_MATRIX):
        raise Gx1Error(f"matrices come from 0x0A or 0x0B, not {r.command!r}")
    if len(r.m) != 3 or any(len(row) != 3 for row in r.m):
        raise Gx1Error("an orientation matrix is 3 x 3")
    words = [quantize(r.m[i][j], UNIT_PER_COUNT) for j in range(3) for i in range(3)]
    return encode_frame(r.command, [*words, _uint16(r.timer_ticks, "timer_ticks")])


def _enc_temperature(r: Temperature, g: GainScales) -> bytes:
    raw = temperature_count(r.temperature_C)
    return encode_frame(C.TEMPERATURE, [raw, _uint16(r.timer_ticks, "timer_ticks")])


def _enc_ack(r: CommandAck, g: GainScales) -> bytes:
    if r.command not in _ACK_COMMANDS:
        raise Gx1Error(f"a 5-byte acknowledgement answers 0x06/0x0F/0x11/0x40, not {r.command!r}")
    return encode_frame(r.command, [_uint16(r.timer_ticks, "timer_ticks")])


def _enc_continuous_ack(r: ContinuousAck, g: GainScales) -> bytes:
    if r.streamed != 0 and r.streamed not in STREAMABLE:
        raise Gx1Error(f"0x{r.streamed:02X} is not a streamable command")
    return encode_frame(C.CONTINUOUS, [r.streamed, _uint16(r.timer_ticks, "timer_ticks")])


def _enc_eeprom(r: EepromValue | EepromWritten, g: GainScales) -> bytes:
    value = _uint16(r.value, "EEPROM value")
    if r.timer_ticks is None:
        return value.to_bytes(2, "big")
    header = C.READ_EEPROM if isinstance(r, EepromValue) else C.WRITE_EEPROM
    return encode_frame(header, [value, _uint16(r.timer_ticks, "timer_ticks")])


def _enc_hard_iron_data(r: HardIronData, g: GainScales) -> bytes:
    per = g.mag_gauss_per_count
    words = [
        *_counts3(r.mag_gauss, per),
        *_counts3(r.mag_min_gauss, per),
        *_counts3(r.mag_max_gauss, per),
        _uint16(r.timer_ticks, "timer_ticks"),
    ]
    return encode_frame(C.COLLECT_HARD_IRON, words)


def _enc_hard_iron_offset(r: HardIronOffset, g: GainScales) -> bytes:
    if len(r.offset_counts) != 3:
        raise Gx1Error("hard-iron offsets have 3 components")
    words = [_int16(c, "offset") for c in r.offset_counts]
    return encode_frame(C.COMPUTE_HARD_IRON, [*words, _uint16(r.timer_ticks, "timer_ticks")])


def _enc_firmware(r: FirmwareVersion, g: GainScales) -> bytes:
    return encode_frame(C.FIRMWARE_VERSION, [_uint16(r.number, "firmware number")])


def _enc_serial(r: SerialNumber, g: GainScales) -> bytes:
    return encode_frame(C.SERIAL_NUMBER, [_uint16(r.number, "serial number")])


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


# ---------------------------------------------------------------------------------------------
# Decoding (host role). Each decoder reads one frame at ``pos`` of ``buf`` (its length already
# checked), verifies the checksum in the same unpack, and returns the reply or None.


class _Scale:
    """Per-count factors of one GainScales, precomputed for the hot path."""

    __slots__ = ("accel", "gains", "mag", "rate")

    def __init__(self, gains: GainScales) -> None:
        self.gains = gains
        self.accel = gains.accel_mps2_per_count
        self.rate = gains.rate_rad_s_per_count
        self.mag = gains.mag_gauss_per_count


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
_Decoder = Callable[[_Buf, int, _Scale, int | None], "Reply | None"]
_CMD = {int(c): c for c in Command}


def _dec_euler_accel_rate(buf: _Buf, pos: int, s: _Scale, address: int | None) -> Reply | None:
    h, r, p, y, ax, ay, az, gx, gy, gz, tt, cs = _S23.unpack_from(buf, pos)
    if (h + r + p + y + ax + ay + az + gx + gy + gz + tt) & 0xFFFF != cs:
        return None
    a, w = s.accel, s.rate
    return EulerAccelRate(
        r * _A, p * _A, y * _A, (ax * a, ay * a, az * a), (gx * w, gy * w, gz * w), tt
    )


def _dec_euler(buf: _Buf, pos: int, s: _Scale, address: int | None) -> Reply | None:
    h, r, p, y, tt, cs = _S11.unpack_from(buf, pos)
    if (h + r + p + y + tt) & 0xFFFF != cs:
        return None
    return EulerAngles(_CMD[h], r * _A, p * _A, y * _A, tt)


def _checked(struct: Struct, buf: _Buf, pos: int) -> tuple[int, ...] | None:
    values = struct.unpack_from(buf, pos)
    return values if sum(values[:-1]) & 0xFFFF == values[-1] else None


def _scaled3(v: Sequence[int], per: float) -> Vec3:
    return (v[0] * per, v[1] * per, v[2] * per)


def _dec_vectors(buf: _Buf, pos: int, s: _Scale, address: int | None) -> Reply | None:
    v = _checked(_S23, buf, pos)
    if v is None:
        return None
    return Vectors(
        _CMD[v[0]],
        _scaled3(v[1:4], s.mag),
        _scaled3(v[4:7], s.accel),
        _scaled3(v[7:10], s.rate),
        v[10],
    )


def _dec_raw(buf: _Buf, pos: int, s: _Scale, address: int | None) -> Reply | None:
    v = _checked(_S23U, buf, pos)
    if v is None:
        return None
    return RawSensorBits(v[1:4], v[4:7], v[7:10], v[10])


def _dec_quaternion(buf: _Buf, pos: int, s: _Scale, address: int | None) -> Reply | None:
    v = _checked(_S13, buf, pos)
    if v is None:
        return None
    return Quaternion(_CMD[v[0]], (v[1] * _U, v[2] * _U, v[3] * _U, v[4] * _U), v[5])


def _dec_quat_vectors(buf: _Buf, pos: int, s: _Scale, address: int | None) -> Reply | None:
    v = _checked(_S31, buf, pos)
    if v is None:
        return None
    return QuaternionVectors(
        _CMD[v[0]],
        (v[1] * _U, v[2] * _U, v[3] * _U, v[4] * _U),
        _scaled3(v[5:8], s.mag),
        _scaled3(v[8:11], s.accel),
        _scaled3(v[11:14], s.rate),
        v[14],
    )


def _dec_matrix(buf: _Buf, pos: int, s: _Scale, address: int | None) -> Reply | None:
    v = _checked(_S23, buf, pos)
    if v is None:
        return None
    w = [x * _U for x in v[1:10]]  # word k = m[i][j] with k = 3 j + i
    m = ((w[0], w[3], w[6]), (w[1], w[4], w[7]), (w[2], w[5], w[8]))
    return OrientationMatrix(_CMD[v[0]], m, v[10])


def _dec_temperature(buf: _Buf, pos: int, s: _Scale, address: int | None) -> Reply | None:
    v = _checked(_S7, buf, pos)
    if v is None:
        return None
    return Temperature((v[1] * 5.0 / 65536.0 - 0.5) * 100.0, v[2])


def _dec_ack(buf: _Buf, pos: int, s: _Scale, address: int | None) -> Reply | None:
    v = _checked(_S5, buf, pos)
    return None if v is None else CommandAck(_CMD[v[0]], v[1])


def _dec_continuous_ack(buf: _Buf, pos: int, s: _Scale, address: int | None) -> Reply | None:
    v = _checked(_S7U, buf, pos)
    if v is None or (v[1] != 0 and v[1] not in STREAMABLE):
        return None
    return ContinuousAck(v[1], v[2])


def _dec_eeprom_read(buf: _Buf, pos: int, s: _Scale, address: int | None) -> Reply | None:
    v = _checked(_S7U, buf, pos)
    return None if v is None else EepromValue(address, v[1], v[2])


def _dec_eeprom_written(buf: _Buf, pos: int, s: _Scale, address: int | None) -> Reply | None:
    v = _checked(_S7U, buf, pos)
    return None if v is None else EepromWritten(address, v[1], v[2])


def _dec_eeprom_read_legacy(buf: _Buf, pos: int, s: _Scale, address: int | None) -> Reply | None:
    return EepromValue(address, _LEGACY_WORD.unpack_from(buf, pos)[0], None)


def _dec_eeprom_written_legacy(buf: _Buf, pos: int, s: _Scale, address: int | None) -> Reply | None:
    return EepromWritten(address, _LEGACY_WORD.unpack_from(buf, pos)[0], None)


def _dec_hard_iron_data(buf: _Buf, pos: int, s: _Scale, address: int | None) -> Reply | None:
    v = _checked(_S23, buf, pos)
    if v is None:
        return None
    m = s.mag
    return HardIronData(_scaled3(v[1:4], m), _scaled3(v[4:7], m), _scaled3(v[7:10], m), v[10])


def _dec_hard_iron_offset(buf: _Buf, pos: int, s: _Scale, address: int | None) -> Reply | None:
    v = _checked(_S11, buf, pos)
    return None if v is None else HardIronOffset(v[1:4], v[4])


def _dec_firmware(buf: _Buf, pos: int, s: _Scale, address: int | None) -> Reply | None:
    v = _checked(_S5, buf, pos)
    return None if v is None else FirmwareVersion(v[1])


def _dec_serial(buf: _Buf, pos: int, s: _Scale, address: int | None) -> Reply | None:
    v = _checked(_S5, buf, pos)
    return None if v is None else SerialNumber(v[1])


_DECODERS: dict[Command, _Decoder] = {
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
    if command not in _LEGACY and frame[0] != command:
        raise Gx1Error(f"{command.name} reply starts with 0x{command:02X}, got 0x{frame[0]:02X}")
    reply = _DECODERS[command](frame, 0, _Scale(gains), address)
    if reply is None:
        raise Gx1Error(f"{command.name} reply has a bad checksum or field: {bytes(frame).hex(' ')}")
    return reply


# ---------------------------------------------------------------------------------------------
# Requests (host -> device)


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

_POLLABLE = frozenset(c for c in Command if c not in ARGUMENT_LENGTH)


def encode_request(request: Request) -> bytes:
    """The bytes the host sends for ``request``."""
    match request:
        case Poll(command):
            if command not in _POLLABLE:
                raise Gx1Error(f"{Command(command).name} takes arguments; use its own request")
            return bytes([command])
        case Tare():
            return bytes([C.TARE]) + TARE_KEY
        case RemoveTare():
            return bytes([C.REMOVE_TARE]) + TARE_KEY
        case ReadEeprom(address, legacy):
            if legacy:
                return bytes([C.READ_EEPROM_LEGACY, _byte(address, "legacy EEPROM address")])
            return bytes([C.READ_EEPROM]) + _uint16(address, "EEPROM address").to_bytes(2, "big")
        case WriteEeprom(address, value, legacy):
            data = _uint16(value, "EEPROM value").to_bytes(2, "big")
            if legacy:
                head = bytes([C.WRITE_EEPROM_LEGACY, EEPROM_WRITE_KEY, _byte(address, "address")])
            else:
                addr = _uint16(address, "EEPROM address").to_bytes(2, "big")
                head = bytes([C.WRITE_EEPROM, EEPROM_WRITE_KEY]) + addr
            return head + data + bytes([EEPROM_WRITE_END])
        case SetContinuous(streamed):
            if streamed != 0 and streamed not in STREAMABLE:
                raise Gx1Error(f"0x{streamed:02X} is not a streamable command")
            return bytes([C.CONTINUOUS, CONTINUOUS_CONFIRM, streamed])
        case InitHardIron():
            return bytes([C.INIT_HARD_IRON]) + HARD_IRON_KEY
        case ComputeHardIron(two_d, magnitude_z):
            z = _int16(magnitude_z, "magnitude_z") & 0xFFFF
            return (
                bytes([C.COMPUTE_HARD_IRON]) + HARD_IRON_KEY + bytes([int(two_d), z >> 8, z & 0xFF])
            )
    raise Gx1Error(f"not a 3DM-GX1 request: {request!r}")


def _byte(value: int, name: str) -> int:
    if not isinstance(value, int) or not 0 <= value <= 0xFF:
        raise Gx1Error(f"{name} must be an integer in 0..255, got {value!r}")
    return value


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


_POLLABLE_BYTES = frozenset(int(c) for c in _POLLABLE)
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


# ---------------------------------------------------------------------------------------------
# Host-side reply stream parser


@dataclass(frozen=True, slots=True)
class _Expected:
    command: Command
    address: int | None = None


class ReplyParser:
    """Host role: device bytes, in any chunks, to replies.

    Tell it what to expect: ``expect(command)`` per polled command sent (a FIFO), and
    ``stream(command)`` while continuous mode runs; or hand it every chunk the host sends
    with ``sent(data)`` and it works that out itself. Frames are found by header byte,
    length and checksum. At each position it tries the stream's command, the awaited
    replies and a continuous-mode ack; a frame that does not check is counted in
    ``bad_checksums`` and the parser moves on one byte; bytes that start no frame are
    counted in ``skipped_bytes``. A checksummed reply that arrives while earlier awaited
    ones did not counts those as ``missed_replies``. A legacy 0x08/0x09 reply (a bare word)
    is taken only when it heads the FIFO and no checksummed frame starts at that position.
    After the stream stops or changes, frames of the old stream are still recognised until
    another reply arrives. Never raises.
    """

    def __init__(self, gains: GainScales = DEFAULT_GAINS) -> None:
        self._buf = bytearray()
        self._scale = _Scale(gains)
        self._expected: deque[_Expected] = deque()
        self._streaming: Command | None = None
        self._draining: Command | None = None
        self._sent = CommandParser()
        self._headers: dict[int, int] = {}
        self._single: int | None = None
        self._stream_only: int | None = None  # the streamed header, if no awaited reply has it
        self._stream_decoder: _Decoder | None = None
        self.bad_checksums = 0
        self.skipped_bytes = 0
        self.missed_replies = 0
        self._refresh()

    @property
    def gains(self) -> GainScales:
        return self._scale.gains

    @gains.setter
    def gains(self, gains: GainScales) -> None:
        self._scale = _Scale(gains)

    @property
    def streaming(self) -> Command | None:
        return self._streaming

    @property
    def pending(self) -> int:
        """Replies awaited."""
        return len(self._expected)

    def expect(self, command: Command | int, *, address: int | None = None) -> None:
        """Await one reply to ``command`` (after those already awaited)."""
        command = Command(command)
        if REPLY_LENGTH[command]:
            self._expected.append(_Expected(command, address))
            self._refresh()

    def stream(self, command: Command | int | None) -> None:
        """Continuous mode now streams ``command`` (None: stopped)."""
        new = None if not command else Command(command)
        if new != self._streaming:
            self._draining = self._streaming
            self._streaming = new
            self._refresh()

    def clear_expected(self) -> None:
        """Forget the awaited replies (call it when a reply timed out)."""
        self._expected.clear()
        self._refresh()

    def sent(self, data: bytes | bytearray) -> None:
        """Register the replies that the host bytes ``data`` will provoke."""
        for event in self._sent.feed(data):
            match event:
                case SetContinuous(streamed):
                    if streamed:
                        self.expect(C.CONTINUOUS)
                    self.stream(streamed or None)
                case ReadEeprom(address, legacy):
                    self.expect(C.READ_EEPROM_LEGACY if legacy else C.READ_EEPROM, address=address)
                case WriteEeprom(address, _, legacy):
                    self.expect(
                        C.WRITE_EEPROM_LEGACY if legacy else C.WRITE_EEPROM, address=address
                    )
                case Poll(command):
                    self.expect(command)
                case Tare():
                    self.expect(C.TARE)
                case RemoveTare():
                    self.expect(C.REMOVE_TARE)
                case InitHardIron():
                    self.expect(C.INIT_HARD_IRON)
                case ComputeHardIron():
                    self.expect(C.COMPUTE_HARD_IRON)

    def _refresh(self) -> None:
        """Recompute the headers acceptable now: header byte -> reply length."""
        headers: dict[int, int] = {}
        head = self._expected[0] if self._expected else None
        if head is None or head.command not in _LEGACY:
            headers[C.CONTINUOUS] = REPLY_LENGTH[C.CONTINUOUS]
            for e in self._expected:
                if e.command not in _LEGACY:
                    headers[e.command] = REPLY_LENGTH[e.command]
        for c in (self._draining, self._streaming):
            if c is not None:
                headers[c] = REPLY_LENGTH[c]
        self._headers = headers
        self._single = next(iter(headers)) if len(headers) == 1 else None
        awaited = {e.command for e in self._expected}
        streamed = self._streaming
        self._stream_only = streamed if streamed is not None and streamed not in awaited else None
        self._stream_decoder = None if streamed is None else _DECODERS[streamed]

    def feed(self, data: bytes | bytearray) -> list[Reply]:
        buf = self._buf
        buf += data
        replies: list[Reply] = []
        pos, n = 0, len(buf)
        while pos < n:
            headers = self._headers
            b = buf[pos]
            length = headers.get(b)
            if length is not None:
                if pos + length > n:
                    break  # wait for the rest of this candidate
                reply = self._decode(b, buf, pos)
                if reply is not None:
                    replies.append(reply)
                    pos += length
                    continue
                self.bad_checksums += 1
            expected = self._expected
            if expected and expected[0].command in _LEGACY:
                if pos + 2 > n:
                    break
                head = expected.popleft()
                replies.append(_DECODERS[head.command](buf, pos, self._scale, head.address))
                self._draining = None
                self._refresh()
                pos += 2
                continue
            if self._single is not None and length is None:
                nxt = buf.find(self._single, pos + 1)
                nxt = n if nxt < 0 else nxt
            else:
                nxt = pos + 1
            self.skipped_bytes += nxt - pos
            pos = nxt
        del buf[:pos]
        return replies

    def _decode(self, header: int, buf: bytearray, pos: int) -> Reply | None:
        """Decode a candidate frame; settle the FIFO and the draining stream if it checks."""
        if header == self._stream_only:  # the hot path: a frame of the stream
            return self._stream_decoder(buf, pos, self._scale, None)
        expected = self._expected
        for i, e in enumerate(expected):
            if e.command == header:
                reply = _DECODERS[e.command](buf, pos, self._scale, e.address)
                if reply is None:
                    return None
                for _ in range(i):
                    expected.popleft()
                self.missed_replies += i
                expected.popleft()
                self._draining = None
                self._refresh()
                return reply
        reply = _DECODERS[_CMD[header]](buf, pos, self._scale, None)
        if reply is not None and header != self._streaming and header != self._draining:
            self._draining = None  # an unsolicited continuous ack
            self._refresh()
        return reply
