"""An emulated 3DM-GX1 IMU on a pty line, reading its orientation from the running plant.

Three concerns, one module each: ``sensor``, what the unit measures (mounting, noise, the
replies quantized as the device scales); ``device``, ``EmulatedGx1`` itself (commands, EEPROM,
modes); ``schedule``, when it samples and answers (calculation cycles, continuous mode's
frames, the service on the line's reactor). The public names are imported from here.
"""

from fakes.gx1.device import (
    FIRMWARE_NUMBER,
    MODEL_NUMBER,
    SERIAL_NUMBER,
    EmulatedGx1,
    baud_code_guess,
    default_eeprom,
)
from fakes.gx1.sensor import EARTH_FIELD_GAUSS, NO_NOISE, Gx1Noise

__all__ = [
    "EARTH_FIELD_GAUSS",
    "FIRMWARE_NUMBER",
    "MODEL_NUMBER",
    "NO_NOISE",
    "SERIAL_NUMBER",
    "EmulatedGx1",
    "Gx1Noise",
    "baud_code_guess",
    "default_eeprom",
]
