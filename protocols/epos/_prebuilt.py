"""Request frames built once, with only the value patched in per use: what a control loop sends
every cycle (its setpoint), at a fraction of the cost of a request built and encoded anew.
"""

from __future__ import annotations

import struct
from binascii import crc_hqx

from protocols.epos._crc import words_crc
from protocols.epos._objects import ObjectEntry
from protocols.errors import EposError

_TAIL = struct.Struct("<HHH")  # a WriteObject's two value words and the CRC, low byte first
_VALUE_WORDS = struct.Struct(">HH")  # the value words as the CRC takes them, high byte first


class WriteFrame:
    """The WriteObject frame of ``entry`` on ``node_id``, for any value.

    ``with_value(v)`` is ``entry.write(v, node_id).encode()`` byte for byte: the header
    (opcode, Len-1, index, sub-index, node id) and its CRC are computed once; per value, the
    4 data bytes (the value, high bytes zero-filled) are packed and the CRC carried on over
    them, as a CRC allows. ``template`` is a WriteObject of the same object and node, which
    the answer to any of them decodes as: ``HostTransaction(template, frame=with_value(v))``.
    """

    __slots__ = ("_crc", "_head", "_mask", "_max", "_min", "entry", "node_id", "template")

    def __init__(self, entry: ObjectEntry, node_id: int) -> None:
        self.entry = entry
        self.node_id = node_id
        self.template = entry.write(0, node_id)
        self._head = self.template.encode()[:6]
        self._crc = words_crc(self._head[2:], crc_hqx(self._head[:2], 0))
        self._min, self._max = entry.dtype.min, entry.dtype.max
        self._mask = (1 << 8 * entry.dtype.size) - 1

    def with_value(self, value: int) -> bytes:
        """The whole frame writing ``value``; EposError if it does not fit the object."""
        if not self._min <= value <= self._max:
            raise EposError(f"{value} does not fit {self.entry.dtype.name}")
        word = value & self._mask
        low, high = word & 0xFFFF, word >> 16
        return self._head + _TAIL.pack(low, high, crc_hqx(_VALUE_WORDS.pack(low, high), self._crc))
