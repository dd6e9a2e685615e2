"""The largest recoverable value of one input (theta0: the workspace), per point of the others.

A bisection that tests nine values per round instead of one: each round splits every point's
bracket (largest value known to recover, smallest known to fail) in ten, so the batches stay
wide enough for the batch simulator and the rounds few (three from 100 degrees to 0.1). Like
any bisection it assumes that a point recovers below its boundary and fails above it; where a
point fails even at the low end, its boundary is None.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

DIVISIONS = 10

Evaluate = Callable[[list[dict[str, Any]]], list[dict[str, Any]]]


def rounds_needed(low: float, high: float, tolerance: float) -> int:
    """How many rounds bring a bracket of high - low down to the tolerance."""
    rounds, width = 0, high - low
    while width > tolerance * (1 + 1e-9):
        width /= DIVISIONS
        rounds += 1
    return rounds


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
    trials = {i: _values(low, high, first=True) for i in range(len(points))}
    while trials:
        samples = [{**points[i], name: v} for i, values in trials.items() for v in values]
        outcomes = iter(evaluate(samples))
        for i, values in trials.items():
            recovered = {v: next(outcomes)["recovered"] for v in values}
            failed = [v for v, ok in recovered.items() if not ok]
            hi[i] = min([*failed, hi[i]])
            passed = [v for v, ok in recovered.items() if ok and v < hi[i]]
            lo[i] = max(passed) if passed else lo[i]
        trials = {
            i: _values(lo_i, hi[i], first=False)
            for i, lo_i in enumerate(lo)
            if lo_i is not None and hi[i] - lo_i > tolerance * (1 + 1e-9)
        }
    return lo


def _values(low: float, high: float, *, first: bool) -> list[float]:
    """The values a round tests in (low, high): with ``first``, low itself too."""
    start = 0 if first else 1
    return [round(low + (high - low) * j / DIVISIONS, 9) for j in range(start, DIVISIONS)]
