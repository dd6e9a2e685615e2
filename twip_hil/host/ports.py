"""Serial ports a run is given: each must be a terminal device, checked before the run
starts, so that a typo is bad usage (with the ports that do exist listed), not a fault."""

from __future__ import annotations

import os


class PortError(ValueError):
    """A ``--port`` that is not a serial device; the message is one line for the user."""


def existing_serial_ports() -> list[str]:
    """The serial ports pyserial finds on this machine (USB adapters, on-board UARTs)."""
    from serial.tools import list_ports

    return sorted(port.device for port in list_ports.comports())


def check_serial_ports(ports: dict[str, str]) -> None:
    """PortError unless every role's path opens as a terminal device (without waiting for
    carrier, without becoming its controlling terminal)."""
    for role, path in ports.items():
        problem = _not_a_tty(path)
        if problem is not None:
            found = ", ".join(existing_serial_ports()) or "none found"
            raise PortError(f"--port {role}={path}: {problem} (serial ports here: {found})")


def _not_a_tty(path: str) -> str | None:
    try:
        fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    except OSError as exc:
        return exc.strerror or str(exc)
    try:
        return None if os.isatty(fd) else "not a serial device"
    finally:
        os.close(fd)
