"""The largest recoverable value of one input (theta0: the workspace), per point of the others.

A bisection that tests many values per round instead of one: each round splits every point's
bracket (largest value known to recover, smallest known to fail) in ten, or in a hundred while
that keeps a round within WIDE_ROUND samples and its step above the tolerance. So the batches
stay wide enough for the batch simulator and the rounds few: 100 degrees to 0.1 takes two
rounds for up to 20 points, three for more. Like any bisection it assumes that a point
recovers below its boundary and fails above it; where a point fails even at the low end, its
boundary is None.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

WIDE_ROUND = 2048

Evaluate = Callable[[list[dict[str, Any]]], list[dict[str, Any]]]


def _divisions(points: int, width: float, tolerance: float) -> int:
    if points * 100 <= WIDE_ROUND and width / 100 >= tolerance * (1 - 1e-9):
        return 100
    return 10


def search(
    points: list[dict[str, Any]],
    name: str,
    span: tuple[float, float, float],
    evaluate: Evaluate,
) -> list[float | None]:
    """For each point, the largest value of ``name`` in [low, high) that recovers, to the
    tolerance; ``evaluate`` runs samples and returns their outcome rows, in order."""
    low, high, tolerance = span
    lo: list[float | None] = [None] * len(points)
    hi = [high] * len(points)
    divisions = _divisions(len(points), high - low, tolerance)
    trials = {i: _values(low, high, divisions, first=True) for i in range(len(points))}
    while trials:
        samples = [{**points[i], name: v} for i, values in trials.items() for v in values]
        outcomes = iter(evaluate(samples))
        for i, values in trials.items():
            recovered = {v: next(outcomes)["recovered"] for v in values}
            failed = [v for v, ok in recovered.items() if not ok]
            hi[i] = min([*failed, hi[i]])
            passed = [v for v, ok in recovered.items() if ok and v < hi[i]]
            lo[i] = max(passed) if passed else lo[i]
        open_points = [
            i
            for i, lo_i in enumerate(lo)
            if lo_i is not None and hi[i] - lo_i > tolerance * (1 + 1e-9)
        ]
        widest = max((hi[i] - lo[i] for i in open_points), default=0.0)
        divisions = _divisions(len(open_points), widest, tolerance)
        trials = {i: _values(lo[i], hi[i], divisions, first=False) for i in open_points}
    return lo


def _values(low: float, high: float, divisions: int, *, first: bool) -> list[float]:
    """The values a round tests in (low, high): with ``first``, low itself too."""
    start = 0 if first else 1
    return [round(low + (high - low) * j / divisions, 9) for j in range(start, divisions)]
