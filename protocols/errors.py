"""The one root of what the wire formats raise, so that a caller catches ``ProtocolError``
for a frame or value that does not fit, whichever device's codec refused it; and one class
below it per device, so that a caller can tell them apart.

A ``ValueError`` as well: what they refuse is a bad value, as ``json`` and ``struct`` say.
"""


class ProtocolError(ValueError):
    """A frame, field or argument that does not fit the device's wire format."""


class ProtocolStateError(ProtocolError, RuntimeError):
    """A protocol object driven out of order (a transaction started twice, a response sent
    with no request waiting): a caller's mistake, not the device's."""


class EposError(ProtocolError):
    """A frame, object value or argument that does not fit the EPOS wire format."""


class Gx1Error(ProtocolError):
    """A frame or argument that does not fit the 3DM-GX1 protocol."""
