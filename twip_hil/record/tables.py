"""A topic's messages as columns: one per scalar field, nested fields dotted.

``replay --csv`` and ``open_log(...).table`` both lay a topic out here, so the CSV's columns
and the arrays' are the same: ``t_s`` (seconds from the log start), then the fields in the
order they first appear (``accel_mps2.0``, ``terms.KDsu``, ...).
"""

from __future__ import annotations

from typing import Any

from twip_hil.record.logread import Log, Window


def flatten(value: Any, prefix: str, out: dict[str, Any]) -> None:
    """``out`` gets each scalar of ``value`` under its dotted path (``a.b``, ``v.0``)."""
    if isinstance(value, dict):
        for key, item in value.items():
            flatten(item, f"{prefix}.{key}" if prefix else str(key), out)
    elif isinstance(value, list):
        for i, item in enumerate(value):
            flatten(item, f"{prefix}.{i}" if prefix else str(i), out)
    else:
        out[prefix or "value"] = value


def topic_rows(
    log: Log, topic: str, window: Window | None = None
) -> tuple[list[str], list[dict[str, Any]]]:
    """The columns and rows of ``topic`` inside ``window``; a row lacks the fields its
    message did not carry (a drive state without a statusword that cycle)."""
    rows = []
    columns: dict[str, None] = {"t_s": None}
    for t_s, message in log.messages(topic, window):
        row: dict[str, Any] = {"t_s": t_s}
        flatten(message, "", row)
        columns.update(dict.fromkeys(row))
        rows.append(row)
    return list(columns), rows
