"""What ends a run from inside the loop."""

from __future__ import annotations

from twip_hil.errors import RunFault, TwipHilError


class Fault(RunFault):
    """Ends the run with exit status 1; the message is the one-line reason."""


class Stopped(TwipHilError):
    """A stop was requested while setting up or arming."""
