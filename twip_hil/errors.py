"""The one root of what twip-hil raises, and the two kinds the command line tells apart.

``UsageError`` is a request that cannot be carried out as given (a bad option, config, spec
or file): nothing ran, exit 2. ``RunFault`` is a run, device or log that failed after it
started: exit 1. Every other class of the package derives from one of them, so that a
caller catches ``TwipHilError`` for anything twip-hil refused, and a bug (a plain
``ValueError`` from deep inside) is never mistaken for bad input.

``ControllerHung`` (twip_hil.host.watchdog) is the exception: a ``BaseException`` raised
into a user's hung controller, so that the user's own ``except Exception`` cannot swallow it.
"""


class TwipHilError(Exception):
    """Anything twip-hil refused or that failed in its hands."""


class UsageError(TwipHilError, ValueError):
    """A request that cannot be carried out as given; nothing ran (exit 2). A ``ValueError``
    too, as what it refuses is a bad value."""


class RunFault(TwipHilError):
    """A run, a device or a log that failed once started (exit 1)."""
