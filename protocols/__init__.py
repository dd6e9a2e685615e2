"""Wire formats of the robot's serial devices, as pure code: bytes in, events out.

No I/O, no threads, no clock: callers pass received bytes (and, where a timeout matters,
the current time) and get back decoded events and the bytes to send.
"""

BITS_PER_BYTE = 10  # both devices' RS-232 frames a byte 8N1: start bit, 8 data bits, stop bit
