"""A campaign from end to end: samples, batches on the executor, rows in the store, the summary
(the ``sweep --json`` contract), the boundary and the workspace map."""

from __future__ import annotations

import math
import signal
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from twip_hil.campaign import boundary as boundary_search
from twip_hil.campaign.engine import batch_key, check_controllers, robot_s, sample_key
from twip_hil.campaign.execute import Batch, Executor, check, executor
from twip_hil.campaign.inputs import INPUTS
from twip_hil.campaign.progress import SweepProgress
from twip_hil.campaign.spec import BOUNDARIES, SpecError, SweepSpec
from twip_hil.campaign.store import Store

MAX_BATCH = 2048
MIN_BATCH = 16


@dataclass
class SweepResult:
    rows: list[dict[str, Any]]
    wall_s: float
    robot_s: float
    workers: int
    resumed: int
    boundary: list[dict[str, Any]] | None = None

    def summary(self) -> dict[str, Any]:
        """The ``sweep --json`` object."""
        out: dict[str, Any] = {
            "samples": len(self.rows),
            "recovered": sum(1 for r in self.rows if r["recovered"]),
            "wall_s": round(self.wall_s, 3),
            "robot_s_per_s": round(self.robot_s / self.wall_s, 1) if self.wall_s > 0 else None,
            "workers": self.workers,
            "resumed": self.resumed,
        }
        if self.boundary is not None:
            out["boundary"] = self.boundary
        return out


@dataclass
class _Runner:
    """Runs samples not yet in the store, in batches, and keeps this campaign's rows."""

    pool: Executor
    store: Store
    progress: SweepProgress
    rows: dict[tuple[Any, ...], dict[str, Any]] = field(default_factory=dict)
    resumed: int = 0

    def evaluate(self, samples: list[dict[str, Any]]) -> list[dict[str, Any]]:
        pending: dict[tuple[Any, ...], dict[str, Any]] = {}
        for sample in samples:
            key = sample_key(sample)
            if key in self.rows or key in pending:
                continue
            row = self.store.done(sample)
            if row is None:
                pending[key] = sample
            else:
                self.rows[key] = row
                self.resumed += 1
        batches = make_batches(list(pending.values()), self.pool.workers)
        self.progress.expect(len(pending))
        for batch, outcomes in self.pool.map(batches):
            self.store.add(batch, outcomes)
            seconds = 0.0
            for sample in batch:
                row = self.store.done(sample)
                assert row is not None
                self.rows[sample_key(sample)] = row
                seconds += robot_s(sample, row)
            self.progress.advance(len(batch), seconds)
        return [self.rows[sample_key(s)] for s in samples]


def make_batches(samples: list[dict[str, Any]], workers: int) -> list[Batch]:
    """Samples sharing a batch key, in chunks of an equal share per worker: wide batches
    are what makes numpy pay (see ``control.batch``), up to MAX_BATCH."""
    groups: dict[tuple[Any, ...], list[dict[str, Any]]] = {}
    for sample in samples:
        groups.setdefault(batch_key(sample), []).append(sample)
    size = math.ceil(len(samples) / workers) if samples else 1
    size = max(MIN_BATCH, min(MAX_BATCH, size))
    return [group[i : i + size] for group in groups.values() for i in range(0, len(group), size)]


def run_sweep(
    spec: SweepSpec,
    *,
    out: Path | None = None,
    resume: bool = False,
    workers: int | None = None,
    scheduler: str | None = None,
    progress: bool = False,
) -> SweepResult:
    """Run the campaign; SpecError, StoreError or ExecutorError before anything runs."""
    check(workers, scheduler)  # the options first: making the points may take a while
    points = spec.points()
    try:
        check_controllers({p["controller"] for p in points}, {p["rate_hz"] for p in points})
    except ValueError as error:  # a user's controller that does not build
        raise SpecError(str(error)) from None
    store = Store(out, resume=resume)
    started = time.perf_counter()
    with (
        _terminate_as_interrupt(),
        executor(workers, scheduler) as pool,
        SweepProgress(progress) as bar,
    ):
        runner = _Runner(pool, store, bar)
        found = None
        if spec.boundary is None:
            runner.evaluate(points)
        else:
            found = boundary_search.search(
                points, spec.boundary, BOUNDARIES[spec.boundary], runner.evaluate
            )
        wall_s = time.perf_counter() - started
    result = SweepResult(
        list(runner.rows.values()), wall_s, bar.robot_s, pool.workers, runner.resumed
    )
    if found is not None:
        names = [axis.name for axis in spec.axes]
        result.boundary = [
            {**{n: point[n] for n in names}, spec.boundary: value}
            for point, value in zip(points, found, strict=True)
        ]
    return result


@contextmanager
def _terminate_as_interrupt() -> Iterator[None]:
    """SIGTERM and SIGHUP (the terminal closed) end the sweep as Ctrl-C does: workers
    stopped, the finished batches kept, exit 1; by default they would kill this process
    before it could stop its workers. SIGINT too, also where it was ignored (as for a
    process a shell started in the background, which Python then leaves ignored): a sweep
    sent SIGINT ends, as ``run`` does."""

    def interrupt(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    stops = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
    previous = {signum: signal.signal(signum, interrupt) for signum in stops}
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


def plot_axes(spec: SweepSpec) -> tuple[str, str]:
    """(x, y) of the workspace map: y the boundary input or theta0, x the first other numeric
    axis; SpecError if there is none."""
    y = spec.boundary or "theta0_deg"
    for axis in spec.axes:
        if axis.name != y and INPUTS[axis.name].kind is float:
            return axis.name, y
    raise SpecError(f"--plot maps {y} against another numeric axis: give one with --axis")


def plot_workspace(result: SweepResult, spec: SweepSpec, path: Path) -> Path:
    """The map of ``result`` (see ``twip_hil.plot.plot_workspace``), one panel per controller."""
    from twip_hil.plot import WorkspacePanel
    from twip_hil.plot import plot_workspace as draw

    x, y = plot_axes(spec)
    controllers = sorted({row["controller"] for row in result.rows})
    panels = []
    for name in controllers:
        rows = [r for r in result.rows if r["controller"] == name]
        edge = [
            (b[x], b[y])
            for b in result.boundary or []
            if b.get("controller", name) == name and b[y] is not None
        ]
        panels.append(
            WorkspacePanel(
                title=name,
                x=[r[x] for r in rows],
                y=[r[y] for r in rows],
                settling_time_s=[r["settling_time_s"] for r in rows],
                recovered=[r["recovered"] for r in rows],
                boundary=sorted(edge),
            )
        )
    return draw(path, panels, x_label=x, y_label=y)


def report(result: SweepResult, out: Path | None) -> str:
    """The readable summary of a campaign."""
    s = result.summary()
    lines = [
        f"sweep: {s['samples']} samples, {s['recovered']} recovered "
        f"({s['resumed']} from the file), {s['wall_s']:.2f} s on {s['workers']} "
        f"worker{'s' if s['workers'] != 1 else ''}, "
        f"{s['robot_s_per_s'] or 0:,.0f} robot-s/s"
    ]
    if out is not None:
        lines.append(f"out -> {out}")
    for point in result.boundary or []:
        *axes, (name, value) = point.items()
        where = "  ".join(f"{k}={v}" for k, v in axes) or "(no axes)"
        shown = "none recovers" if value is None else f"{value:g}"
        lines.append(f"  {where}:  largest recoverable {name} {shown}")
    return "\n".join(lines)
