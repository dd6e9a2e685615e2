"""The command set: command bytes, their argument and reply lengths, the fixed argument
keys, and the EEPROM addresses and settings the sources name.
"""

from __future__ import annotations

from enum import IntEnum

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

LEGACY_EEPROM = frozenset({C.READ_EEPROM_LEGACY, C.WRITE_EEPROM_LEGACY})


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
