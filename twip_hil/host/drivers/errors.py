"""The ways a device ends a run: each a ``RunFault`` (exit 1) whose message starts with the
device's role."""

from __future__ import annotations

from twip_hil.errors import RunFault


class DeviceFault(RunFault):
    """A device that cannot be used; the message is one line and starts with its role."""


class NoAnswer(DeviceFault):
    """The device did not answer in its protocol: the line may hold another device."""

    def __init__(self, role: str, message: str) -> None:
        super().__init__(message)
        self.role = role


class DeviceRefused(DeviceFault):
    """The drive answered, with an abort code: the line works, the request does not."""


class LineLost(DeviceFault):
    """The port itself failed (a pulled adapter, a closed pty): nothing more passes it."""
