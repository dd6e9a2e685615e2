"""The one timing rule the codec benchmarks share: the median of repeated runs, since a
shared machine's noise only ever adds time."""

import statistics
import time
from collections.abc import Callable

REPEATS = 7


def median_rate(work: Callable[[], int], repeats: int = REPEATS) -> float:
    """Median over ``repeats`` runs of items per second, where ``work`` returns the items."""
    rates = []
    for _ in range(repeats):
        start = time.perf_counter()
        items = work()
        rates.append(items / (time.perf_counter() - start))
    return statistics.median(rates)
