"""The command line's bar for reading a long log: ``read_log`` and what reads through it
take a ``progress`` callback and draw nothing themselves; ``replay`` and the summary at the
end of ``run`` and ``sim`` hand them this one."""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Callable, Iterator
from typing import Any

READING_BAR_BYTES = 8 * 1024 * 1024  # a smaller log reads too fast for a bar to say anything


@contextlib.contextmanager
def reading_bar() -> Iterator[Callable[[int, int], None]]:
    """A ``progress`` callback that draws how much of a log of READING_BAR_BYTES or more has
    been read, as a bar on stderr while stdout is a terminal; the bar goes once the whole
    file is read, or when the block ends."""
    bar: Any = None
    shown: bool | None = None  # decided at the first call, when the size is known

    def update(done: int, total: int) -> None:
        nonlocal bar, shown
        if shown is None:
            shown = total >= READING_BAR_BYTES and sys.stdout.isatty()
            if shown:
                bar = _bar(total)
        if shown:
            bar.update(bar.task_ids[0], completed=done)
            if done >= total:
                bar.stop()

    try:
        yield update
    finally:
        if bar is not None:
            bar.stop()


def _bar(total_bytes: int) -> Any:
    from rich.console import Console
    from rich.progress import BarColumn, DownloadColumn, Progress, TimeRemainingColumn

    bar = Progress(
        "reading",
        BarColumn(),
        DownloadColumn(),
        TimeRemainingColumn(),
        console=Console(stderr=True),
        transient=True,
    )
    bar.add_task("log", total=total_bytes)
    bar.start()
    return bar
