"""The campaign's Parquet file: one row per sample, its inputs and outcomes as columns.

A Parquet file is readable only once its footer is written, so each finished batch rewrites the
whole file to a new file beside it (``files.NewFile``: created exclusively under a random name,
never through a planted link) and renames it over the old one: whenever the sweep is killed,
the file on disk is a complete Parquet file of the batches finished by then, which --resume
reads. Rewriting costs milliseconds per thousand rows, small beside simulating them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from twip_hil import files
from twip_hil.campaign import inputs
from twip_hil.campaign.engine import OUTCOMES, sample_key
from twip_hil.errors import UsageError

INSTALL_HINT = "pip install 'twip-hil[sweep]'"
COLUMNS = (*inputs.INPUTS, *inputs.RUN_KEYS, *OUTCOMES)


class StoreError(UsageError):
    """The file cannot be used: one line for the user."""


def _pyarrow() -> tuple[Any, Any]:
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        raise StoreError(f"Parquet output needs pyarrow: {INSTALL_HINT}") from None
    return pa, pq


def _schema(pa: Any) -> Any:
    kinds = {float: pa.float64(), bool: pa.bool_(), str: pa.string()}
    fields = [(name, kinds[spec.kind]) for name, spec in inputs.INPUTS.items()]
    fields += [("duration_s", pa.float64()), ("seed", pa.int64()), ("recovered", pa.bool_())]
    fields += [(name, pa.float64()) for name in OUTCOMES if name != "recovered"]
    return pa.schema(fields)


class Store:
    """The rows of a campaign, in memory and (with a path) on disk after every batch."""

    def __init__(self, path: Path | None, *, resume: bool) -> None:
        self.path = path
        self.rows: dict[tuple[Any, ...], dict[str, Any]] = {}
        self._pa = None
        if path is None:
            if resume:
                raise StoreError("--resume needs the --out file to resume")
            return
        self._pa, self._pq = _pyarrow()
        if path.exists() and not resume:
            raise StoreError(f"{path} exists: give --resume to continue it, or another --out")
        if path.exists():
            self._load(path)
        elif not path.parent.is_dir():
            raise StoreError(f"cannot write {path}: no directory {path.parent}")

    def _load(self, path: Path) -> None:
        try:
            table = self._pq.read_table(path)
        except (OSError, self._pa.ArrowException) as exc:
            raise StoreError(f"cannot resume {path}: not a readable Parquet file ({exc})") from None
        if tuple(table.column_names) != COLUMNS:
            raise StoreError(f"cannot resume {path}: its columns are not a sweep's of this version")
        for row in table.to_pylist():
            self.rows[sample_key(row)] = row

    def done(self, sample: dict[str, Any]) -> dict[str, Any] | None:
        """The stored row of ``sample``, if it has run already."""
        return self.rows.get(sample_key(sample))

    def add(self, samples: list[dict[str, Any]], outcomes: dict[str, list[Any]]) -> None:
        """Keep a finished batch's rows and rewrite the file."""
        for i, sample in enumerate(samples):
            row = {name: sample[name] for name in (*inputs.INPUTS, *inputs.RUN_KEYS)}
            row.update({name: outcomes[name][i] for name in OUTCOMES})
            self.rows[sample_key(sample)] = row
        if self.path is not None:
            self._write()

    def _write(self) -> None:
        assert self.path is not None
        table = self._pa.Table.from_pylist(list(self.rows.values()), schema=_schema(self._pa))
        with files.NewFile(self.path) as partial:
            self._pq.write_table(table, partial.file)
            partial.publish(overwrite=True)
