"""Stop signals for ``twip-hil run``: caught from the process's first moment, acted on by the run.

SIGINT, SIGTERM and SIGHUP must never interrupt a run where they land: a KeyboardInterrupt
inside the shutdown would leave a drive enabled or the log unfinished. From ``catch()`` on,
the first of them is recorded and handed to the listener (the run's), and later ones change
nothing. The entry point catches them before anything heavy is imported, so that a Ctrl-C in
the first milliseconds still ends the run the safe way; every command but ``run`` gets
Python's own handling back with ``release()``. Main thread only (elsewhere nothing is caught).
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Callable, Iterator
from typing import Any

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)

_previous: dict[int, Any] = {}
_state: dict[str, Any] = {"first": None, "handed": False, "listener": None}


def catch() -> bool:
    """Record stop signals from now on; False if they were caught already (or off the main
    thread), and then nothing changed."""
    if _previous or threading.current_thread() is not threading.main_thread():
        return False
    for sig in STOP_SIGNALS:
        _previous[sig] = signal.signal(sig, _record)
    return True


def _record(signum: int, frame: Any) -> None:
    if _state["first"] is not None:
        return
    _state["first"] = signum
    _hand_over()


def _hand_over() -> None:
    listener = _state["listener"]
    if listener is not None and _state["first"] is not None and not _state["handed"]:
        _state["handed"] = True
        listener(_state["first"])


def listen(callback: Callable[[int], None] | None) -> None:
    """Hand the stop signal to ``callback`` (None: to nobody); one already recorded and not
    yet handed to anyone is handed at once."""
    _state["listener"] = callback
    _hand_over()


def release() -> None:
    """Back to the handlers from before ``catch``. A signal recorded but handed to nobody is
    raised again now, to act as it would have."""
    pending = None if _state["handed"] else _state["first"]
    for sig, handler in _previous.items():
        signal.signal(sig, handler)
    _previous.clear()
    _state.update(first=None, handed=False, listener=None)
    if pending is not None:
        signal.raise_signal(pending)


def ignore() -> None:
    """Ignore stop signals from now on (the process is about to exit)."""
    for sig in STOP_SIGNALS:
        signal.signal(sig, signal.SIG_IGN)


@contextlib.contextmanager
def caught() -> Iterator[None]:
    """Stop signals caught within the block (released after it, if this caught them)."""
    installed = catch()
    try:
        yield
    finally:
        if installed:
            release()
