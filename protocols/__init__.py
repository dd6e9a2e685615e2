"""Wire formats of the robot's serial devices, as pure code: bytes in, events out.

No I/O, no threads, no clock: callers pass received bytes (and, where a timeout matters,
the current time) and get back decoded events and the bytes to send.
"""
