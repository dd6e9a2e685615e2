"""The object-dictionary entries this project uses, after canopen's ``objectdictionary``: one
``ObjectEntry`` each, building the requests that read and write it.
"""

from __future__ import annotations

from dataclasses import dataclass

from protocols.epos._datatypes import Access, DataType
from protocols.epos._messages import ReadObject, WriteObject

DEFAULT_FRAME_TIMEOUT_S = 0.5  # object 0x2005 "RS232 Frame Timeout", 500 ms


@dataclass(frozen=True, slots=True)
class ObjectEntry:
    """One object-dictionary entry; ``read``/``write`` build the requests for it."""

    index: int
    subindex: int
    name: str
    dtype: DataType
    unit: str
    access: Access

    def read(self, node_id: int) -> ReadObject:
        return ReadObject(self.index, self.subindex, node_id)

    def write(self, value: int, node_id: int) -> WriteObject:
        return WriteObject(self.index, self.subindex, node_id, self.dtype.encode(value))

    def decode(self, data: bytes) -> int:
        return self.dtype.decode(data)


_I8, _U8, _I16, _U16 = (
    DataType.INTEGER8,
    DataType.UNSIGNED8,
    DataType.INTEGER16,
    DataType.UNSIGNED16,
)
_I32, _U32, _STR = DataType.INTEGER32, DataType.UNSIGNED32, DataType.VISIBLE_STRING
_RO, _RW, _CONST = Access.RO, Access.RW, Access.CONST

DEVICE_TYPE = ObjectEntry(0x1000, 0, "Device Type", _U32, "", _RO)
ERROR_REGISTER = ObjectEntry(0x1001, 0, "Error Register", _U8, "", _RO)
ERROR_HISTORY_COUNT = ObjectEntry(0x1003, 0, "Error History: number of errors", _U8, "", _RW)
ERROR_HISTORY = tuple(
    ObjectEntry(0x1003, sub, f"Error History {sub}", _U32, "", _RO) for sub in range(1, 6)
)
DEVICE_NAME = ObjectEntry(0x1008, 0, "Manufacturer Device Name", _STR, "", _CONST)
STORE_PARAMETERS = ObjectEntry(0x1010, 1, "Store Parameters: save all", _U32, "", _RW)
RESTORE_DEFAULTS = ObjectEntry(0x1011, 1, "Restore Default Parameters: all", _U32, "", _RW)
VENDOR_ID = ObjectEntry(0x1018, 1, "Identity: Vendor ID", _U32, "", _RO)
PRODUCT_CODE = ObjectEntry(0x1018, 2, "Identity: Product Code", _U32, "", _RO)
REVISION_NUMBER = ObjectEntry(0x1018, 3, "Identity: Revision Number", _U32, "", _RO)
IDENTITY_SERIAL_NUMBER = ObjectEntry(0x1018, 4, "Identity: Serial Number", _U32, "", _RO)
NODE_ID = ObjectEntry(0x2000, 0, "Node ID", _U8, "", _RW)
CAN_BITRATE = ObjectEntry(0x2001, 0, "CAN Bitrate", _U16, "index", _RW)
RS232_BAUDRATE = ObjectEntry(0x2002, 0, "RS232 Baudrate", _U16, "index", _RW)
SOFTWARE_VERSION = ObjectEntry(0x2003, 1, "Version: Software", _U16, "", _RO)
HARDWARE_VERSION = ObjectEntry(0x2003, 2, "Version: Hardware", _U16, "", _RO)
APPLICATION_NUMBER = ObjectEntry(0x2003, 3, "Version: Application Number", _U16, "", _RO)
APPLICATION_VERSION = ObjectEntry(0x2003, 4, "Version: Application Version", _U16, "", _RO)
BASE_VERSION = ObjectEntry(0x2003, 5, "Version: Base", _U16, "", _RO)
SERIAL_NUMBER = ObjectEntry(0x2004, 0, "Serial Number", _U32, "", _RO)  # size UNCONFIRMED
RS232_FRAME_TIMEOUT = ObjectEntry(0x2005, 0, "RS232 Frame Timeout", _U16, "ms", _RW)
MISC_CONFIGURATION = ObjectEntry(0x2008, 0, "Miscellaneous Configuration", _U16, "", _RW)
ENCODER_COUNTER = ObjectEntry(0x2020, 0, "Encoder Counter", _U16, "qc", _RO)
ENCODER_COUNTER_AT_INDEX = ObjectEntry(0x2021, 0, "Encoder Counter at Index Pulse", _U16, "qc", _RO)
HALL_SENSOR_PATTERN = ObjectEntry(0x2022, 0, "Hall Sensor Pattern", _U16, "", _RO)
CURRENT_ACTUAL_AVERAGED = ObjectEntry(0x2027, 0, "Current Actual Value Averaged", _I16, "mA", _RO)
VELOCITY_ACTUAL_AVERAGED = ObjectEntry(
    0x2028, 0, "Velocity Actual Value Averaged", _I16, "rpm", _RO
)
CURRENT_SETTING = ObjectEntry(0x2030, 0, "Current Mode Setting Value", _I16, "mA", _RW)
POSITION_SETTING = ObjectEntry(0x2062, 0, "Position Mode Setting Value", _I32, "qc", _RW)
VELOCITY_SETTING = ObjectEntry(0x206B, 0, "Velocity Mode Setting Value", _I32, "rpm", _RW)
HOMING_CURRENT_THRESHOLD = ObjectEntry(0x2080, 0, "Current Threshold for Homing", _U16, "mA", _RW)
FOLLOWING_ERROR_ACTUAL = ObjectEntry(0x20F4, 0, "Following Error Actual Value", _I16, "qc", _RO)
ENCODER_PULSES = ObjectEntry(0x2210, 1, "Sensor: Encoder Pulse Number", _U16, "pulses/turn", _RW)
POSITION_SENSOR_TYPE = ObjectEntry(0x2210, 2, "Sensor: Position Sensor Type", _U16, "", _RW)
SENSOR_POLARITY = ObjectEntry(0x2210, 4, "Sensor: Polarity", _U16, "", _RW)  # type UNCONFIRMED
CONTROLWORD = ObjectEntry(0x6040, 0, "Controlword", _U16, "", _RW)
STATUSWORD = ObjectEntry(0x6041, 0, "Statusword", _U16, "", _RO)
MODES_OF_OPERATION = ObjectEntry(0x6060, 0, "Modes of Operation", _I8, "", _RW)
MODES_OF_OPERATION_DISPLAY = ObjectEntry(0x6061, 0, "Modes of Operation Display", _I8, "", _RO)
POSITION_DEMAND = ObjectEntry(0x6062, 0, "Position Demand Value", _I32, "qc", _RO)
POSITION_ACTUAL = ObjectEntry(0x6064, 0, "Position Actual Value", _I32, "qc", _RO)
VELOCITY_SENSOR_ACTUAL = ObjectEntry(0x6069, 0, "Velocity Sensor Actual Value", _I32, "qc/s", _RO)
VELOCITY_DEMAND = ObjectEntry(0x606B, 0, "Velocity Demand Value", _I32, "rpm", _RO)
VELOCITY_ACTUAL = ObjectEntry(0x606C, 0, "Velocity Actual Value", _I32, "rpm", _RO)
CURRENT_ACTUAL = ObjectEntry(0x6078, 0, "Current Actual Value", _I16, "mA", _RO)
TARGET_POSITION = ObjectEntry(0x607A, 0, "Target Position", _I32, "qc", _RW)
VELOCITY_NOTATION_INDEX = ObjectEntry(0x608B, 0, "Velocity Notation Index", _I8, "", _RW)
CURRENT_P_GAIN = ObjectEntry(0x60F6, 1, "Current Control: P gain", _I16, "", _RW)
CURRENT_I_GAIN = ObjectEntry(0x60F6, 2, "Current Control: I gain", _I16, "", _RW)
SPEED_P_GAIN = ObjectEntry(0x60F9, 1, "Speed Control: P gain", _I16, "", _RW)
SPEED_I_GAIN = ObjectEntry(0x60F9, 2, "Speed Control: I gain", _I16, "", _RW)
POSITION_P_GAIN = ObjectEntry(0x60FB, 1, "Position Control: P gain", _I16, "", _RW)
POSITION_I_GAIN = ObjectEntry(0x60FB, 2, "Position Control: I gain", _I16, "", _RW)
POSITION_D_GAIN = ObjectEntry(0x60FB, 3, "Position Control: D gain", _I16, "", _RW)
POSITION_VELOCITY_FF = ObjectEntry(
    0x60FB, 4, "Position Control: velocity feed forward", _I16, "", _RW
)
POSITION_ACCEL_FF = ObjectEntry(
    0x60FB, 5, "Position Control: acceleration feed forward", _I16, "", _RW
)
TARGET_VELOCITY = ObjectEntry(0x60FF, 0, "Target Velocity", _I32, "rpm", _RW)
MOTOR_TYPE = ObjectEntry(0x6402, 0, "Motor Type", _U16, "", _RW)
CONTINUOUS_CURRENT_LIMIT = ObjectEntry(
    0x6410, 1, "Motor: Continuous Current Limit", _U16, "mA", _RW
)
OUTPUT_CURRENT_LIMIT = ObjectEntry(0x6410, 2, "Motor: Output Current Limit", _U16, "mA", _RW)
POLE_PAIR_NUMBER = ObjectEntry(0x6410, 3, "Motor: Pole Pair Number", _U8, "", _RW)
MAX_SPEED_CURRENT_MODE = ObjectEntry(
    0x6410, 4, "Motor: Maximal Speed in Current Mode", _U16, "rpm", _RW
)
THERMAL_TIME_CONSTANT = ObjectEntry(
    0x6410, 5, "Motor: Thermal Time Constant Winding", _U16, "0.1 s", _RW
)
SUPPORTED_DRIVE_MODES = ObjectEntry(0x6502, 0, "Supported Drive Modes", _U32, "", _RO)

# fmt: off
_ENTRIES = (
    DEVICE_TYPE, ERROR_REGISTER, ERROR_HISTORY_COUNT, *ERROR_HISTORY, DEVICE_NAME,
    STORE_PARAMETERS, RESTORE_DEFAULTS, VENDOR_ID, PRODUCT_CODE, REVISION_NUMBER,
    IDENTITY_SERIAL_NUMBER, NODE_ID, CAN_BITRATE, RS232_BAUDRATE, SOFTWARE_VERSION,
    HARDWARE_VERSION, APPLICATION_NUMBER, APPLICATION_VERSION, BASE_VERSION, SERIAL_NUMBER,
    RS232_FRAME_TIMEOUT, MISC_CONFIGURATION, ENCODER_COUNTER, ENCODER_COUNTER_AT_INDEX,
    HALL_SENSOR_PATTERN, CURRENT_ACTUAL_AVERAGED, VELOCITY_ACTUAL_AVERAGED, CURRENT_SETTING,
    POSITION_SETTING, VELOCITY_SETTING, HOMING_CURRENT_THRESHOLD, FOLLOWING_ERROR_ACTUAL,
    ENCODER_PULSES, POSITION_SENSOR_TYPE, SENSOR_POLARITY, CONTROLWORD, STATUSWORD,
    MODES_OF_OPERATION, MODES_OF_OPERATION_DISPLAY, POSITION_DEMAND, POSITION_ACTUAL,
    VELOCITY_SENSOR_ACTUAL, VELOCITY_DEMAND, VELOCITY_ACTUAL, CURRENT_ACTUAL, TARGET_POSITION,
    VELOCITY_NOTATION_INDEX, CURRENT_P_GAIN, CURRENT_I_GAIN, SPEED_P_GAIN, SPEED_I_GAIN,
    POSITION_P_GAIN, POSITION_I_GAIN, POSITION_D_GAIN, POSITION_VELOCITY_FF, POSITION_ACCEL_FF,
    TARGET_VELOCITY, MOTOR_TYPE, CONTINUOUS_CURRENT_LIMIT, OUTPUT_CURRENT_LIMIT,
    POLE_PAIR_NUMBER, MAX_SPEED_CURRENT_MODE, THERMAL_TIME_CONSTANT, SUPPORTED_DRIVE_MODES,
)
# fmt: on


def _highest_subindex(index: int, name: str) -> ObjectEntry:
    """Sub-index 0 of a record: its highest sub-index (CiA 301), which clients may probe."""
    return ObjectEntry(index, 0, f"{name}: highest sub-index", _U8, "", _RO)


_RECORD_NAMES = {
    0x1010: "Store Parameters",
    0x1011: "Restore Default Parameters",
    0x1018: "Identity",
    0x2003: "Version",
    0x2210: "Sensor Configuration",
    0x60F6: "Current Control Parameters",
    0x60F9: "Speed Control Parameters",
    0x60FB: "Position Control Parameters",
    0x6410: "Motor Data",
}

OBJECTS: dict[tuple[int, int], ObjectEntry] = {
    (e.index, e.subindex): e
    for e in (*_ENTRIES, *(_highest_subindex(i, n) for i, n in _RECORD_NAMES.items()))
}
OBJECT_INDICES = frozenset(index for index, _ in OBJECTS)
