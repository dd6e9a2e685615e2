"""The Python API to a recorded run: ``open_log(path)``.

A thin face over the reader ``replay`` uses (``logread``: unfinished and damaged logs are
read up to what survives), with each topic laid out as columns (``tables``): the arrays of
``table(topic)`` hold the values ``replay --csv`` writes. pandas is optional and imported
only by ``to_pandas``.
"""

from __future__ import annotations

from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from twip_hil.record.logread import Log, LogError, read_log
from twip_hil.record.summary import summary_of
from twip_hil.record.tables import topic_rows


class LogFile:
    """One log: its topics, metadata, run summary, and each topic as columns."""

    def __init__(self, log: Log) -> None:
        self._log = log

    @property
    def path(self) -> Path:
        return self._log.path

    @property
    def topics(self) -> list[str]:
        """The topics with at least one message, sorted."""
        return sorted(self._log.times)

    @property
    def counts(self) -> dict[str, int]:
        """Messages per topic."""
        return self._log.counts

    @property
    def metadata(self) -> dict[str, dict[str, str]]:
        """Every metadata record, by name, as the file holds it (values are strings)."""
        return self._log.metadata

    @cached_property
    def run(self) -> dict[str, Any]:
        """The run's metadata record (``twip-hil.run``), each field as ``RunMetadata`` reads
        it (JSON decoded, the rate a float); keys it does not know as the file holds them."""
        return self._log.run.as_dict()

    @cached_property
    def summary(self) -> dict[str, Any]:
        """The run summary, as ``replay --json`` prints it."""
        return summary_of(self._log)

    @property
    def notice(self) -> str | None:
        """What could not be read (a cut or damaged file), or None for a whole log."""
        return self._log.notice()

    def table(self, topic: str) -> dict[str, np.ndarray]:
        """``t_s`` then one array per scalar field (nested fields dotted): numbers as
        float64 with NaN where a message lacked the field (int64 or bool where every message
        carried it as one), anything else as objects."""
        if topic not in self._log.times:
            raise KeyError(f"{topic!r} is not in this log; its topics: {', '.join(self.topics)}")
        columns, rows = topic_rows(self._log, topic)
        return {name: _column([row.get(name) for row in rows]) for name in columns}

    def to_pandas(self, topic: str) -> Any:
        """``table(topic)`` as a pandas DataFrame (pandas must be installed)."""
        try:
            import pandas as pd
        except ImportError:
            raise ImportError("to_pandas needs pandas: pip install pandas") from None
        return pd.DataFrame(self.table(topic))


def open_log(path: str | Path) -> LogFile:
    """Read the log at ``path``. ``LogError`` if it is not a readable twip-hil log."""
    return LogFile(read_log(path))


def _column(values: list[Any]) -> np.ndarray:
    if all(type(v) is bool for v in values):
        return np.array(values, dtype=bool)
    if all(type(v) is int for v in values):
        return np.array(values, dtype=np.int64)
    if all(v is None or type(v) in (int, float) for v in values):
        return np.array([np.nan if v is None else v for v in values], dtype=np.float64)
    return np.array(values, dtype=object)


__all__ = ["LogError", "LogFile", "open_log"]
