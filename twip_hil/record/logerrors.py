"""What the log's writer and its readers raise: one line each, for the user.

Apart from the modules that raise them, so that the run metadata's reader (``metadata``) and
the file's (``logread``) share ``LogError`` without importing each other.
"""

from __future__ import annotations

from twip_hil.errors import RunFault, TwipHilError, UsageError


class LogError(TwipHilError):
    """The file cannot be replayed; the message is one line for the user."""


class LogPathError(UsageError):
    """The log cannot be created where asked; the message is one line for the user."""


class LogWriteError(RunFault, OSError):
    """Writing the log failed mid-run; the message says what the file keeps."""
