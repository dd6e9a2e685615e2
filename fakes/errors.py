"""The one root of what the emulated devices raise: a device, port or fault asked for with
values it cannot take (a node id out of 1..127, a ``--fault`` spec that does not parse).

A ``ValueError`` as well, as what it refuses is a bad value.
"""


class EmulationError(ValueError):
    """An emulated device, port or fault that cannot be built from the values given."""
