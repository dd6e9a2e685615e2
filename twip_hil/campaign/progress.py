"""The progress bar on a terminal (rich, on stderr): samples done, rate, robot-s/s, ETA."""

from __future__ import annotations

import time
from types import TracebackType

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)


class SweepProgress:
    """Shown only when ``enabled`` and stderr is a terminal; otherwise it only counts."""

    def __init__(self, enabled: bool) -> None:
        console = Console(stderr=True)
        self._bar = None
        if enabled and console.is_terminal:
            self._bar = Progress(
                TextColumn("sweep"),
                BarColumn(),
                MofNCompleteColumn(),
                TextColumn("{task.fields[rate]}"),
                TimeElapsedColumn(),
                TextColumn("ETA"),
                TimeRemainingColumn(),
                console=console,
                transient=True,
            )
        self._task = None
        self._started = time.perf_counter()
        self.robot_s = 0.0

    def __enter__(self) -> SweepProgress:
        if self._bar is not None:
            self._bar.start()
            self._task = self._bar.add_task("sweep", total=None, rate="")
        return self

    def __exit__(
        self, kind: type | None, value: BaseException | None, tb: TracebackType | None
    ) -> None:
        if self._bar is not None:
            self._bar.stop()

    def expect(self, samples: int) -> None:
        """``samples`` more to run."""
        if self._bar is not None and self._task is not None:
            total = self._bar.tasks[0].total or 0
            self._bar.update(self._task, total=total + samples)

    def advance(self, samples: int, robot_s: float) -> None:
        self.robot_s += robot_s
        if self._bar is not None and self._task is not None:
            wall_s = max(time.perf_counter() - self._started, 1e-9)
            done = self._bar.tasks[0].completed + samples
            rate = f"{done / wall_s:,.0f} samples/s, {self.robot_s / wall_s:,.0f} robot-s/s"
            self._bar.update(self._task, advance=samples, rate=rate)
