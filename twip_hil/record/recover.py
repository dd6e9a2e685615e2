"""``twip-hil recover``: turn an unfinished or damaged log into a finished, indexed one.

Every record the salvaging reader can read is copied; the output is read back with the mcap
library's own indexed reader before it is renamed into place.
"""

from __future__ import annotations

import itertools
import os
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Header, Message, Metadata, Schema
from mcap.writer import CompressionType, Writer

from twip_hil import files
from twip_hil.record.logpath import ACTIVE_SUFFIX
from twip_hil.record.logread import LogError, ScanReport, loss_notice, open_log, scan, scan_report
from twip_hil.record.mcapfile import CHUNK_SIZE_BYTES

RECOVERY_METADATA = "twip-hil.recovery"


@dataclass
class Recovery:
    """What ``recover`` made of a log: ``out`` None when nothing could be recovered."""

    out: Path | None
    messages: int  # copied
    lost: bool  # records the source held are not in ``out``
    notice: str | None  # one line on what could not be read, or why nothing was recovered
    source_finished: bool = True  # its writer had finished it

    def line(self) -> str:
        """What was recovered where, and what was lost."""
        lost = "records were dropped" if self.lost else "nothing lost"
        if not self.lost and not self.source_finished:
            lost = "nothing in the file lost; what its writer had not yet flushed never reached it"
        return f"recovered {self.messages} messages to {self.out} ({lost})"


def default_recovery_path(path: Path) -> Path:
    """x.mcap.active -> x.mcap; anything else -> x.recovered.mcap."""
    if path.name.endswith(ACTIVE_SUFFIX):
        return path.with_name(path.name.removesuffix(ACTIVE_SUFFIX))
    return path.with_name(path.stem + ".recovered.mcap")


def recover(path: Path, out: Path | None = None) -> Recovery:
    """Copy every readable record of ``path`` into a finished, indexed log at ``out``.

    The output is written beside its name, read back with the mcap library's own reader,
    and only then renamed into place. LogError for bad usage (unreadable input, existing
    output); a Recovery with out=None when nothing could be recovered.
    """
    out = out or default_recovery_path(path)
    with open_log(path) as fh:
        return _recover(path, fh, out)


def _recover(path: Path, fh: BinaryIO, out: Path) -> Recovery:
    if os.path.lexists(out) or out.resolve() == path.resolve():
        raise LogError(f"{out} exists: choose another output with -o")
    report = scan_report(path, fh)
    try:
        partial = files.NewFile(out)
    except OSError as error:
        raise LogError(f"cannot write {out}: {error.strerror or error}") from None
    with partial:
        try:
            copied = _copy_records(fh, report, partial.file, path.name)
        except LogError as error:
            return Recovery(None, 0, True, f"{path.name}: {error}")
        except OSError as error:
            raise LogError(f"cannot write {partial.path}: {error.strerror or error}") from None
        counts, orphans, start_ns, end_ns = copied
        messages = sum(counts.values())
        notice = loss_notice(path.name, report, orphans, messages, start_ns, end_ns)
        if messages == 0:
            return Recovery(None, 0, True, notice or f"{path.name}: no messages to recover")
        try:
            _read_back(partial.file, counts)
        except LogError as error:
            return Recovery(None, 0, True, str(error))
        try:
            partial.publish(overwrite=False)
        except FileExistsError:
            raise LogError(f"{out} exists: choose another output with -o") from None
        except OSError as error:
            raise LogError(f"cannot write {out}: {error.strerror or error}") from None
    return Recovery(out, messages, _lost(report, orphans, messages), notice, report.finished)


def _lost(report: ScanReport, orphans: int, messages: int) -> bool:
    return report.lost or orphans > 0 or report.messages_missing(messages + orphans) > 0


def _copy_records(
    fh: BinaryIO, report: ScanReport, out: BinaryIO, source_name: str
) -> tuple[dict[str, int], int, int | None, int | None]:
    counts: dict[str, int] = {}
    orphans = 0
    start_ns: int | None = None
    end_ns: int | None = None
    schemas: dict[int, Schema] = {}  # the last read of each id: the data section's, if any
    channels: dict[int, Channel] = {}
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, tuple[int, str]] = {}
    records = scan(fh, report)
    writer = Writer(out, chunk_size=CHUNK_SIZE_BYTES, compression=CompressionType.ZSTD)
    first = next(records, None)  # reading the first record reads the header
    header = report.header or Header(profile="", library="")
    writer.start(profile=header.profile, library=header.library)
    for record in itertools.chain([first] if first is not None else [], records):
        if isinstance(record, Message):
            channel = channel_ids.get(record.channel_id)
            if channel is None:
                channel = _register(writer, record.channel_id, channels, schemas, schema_ids)
                if channel is None:
                    orphans += 1
                    continue
                channel_ids[record.channel_id] = channel
            writer.add_message(
                channel[0], record.log_time, record.data, record.publish_time, record.sequence
            )
            counts[channel[1]] = counts.get(channel[1], 0) + 1
            start_ns = record.log_time if start_ns is None else min(start_ns, record.log_time)
            end_ns = record.log_time if end_ns is None else max(end_ns, record.log_time)
        elif isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Channel):
            channels[record.id] = record
        elif isinstance(record, Metadata):
            writer.add_metadata(record.name, dict(record.metadata))
        elif isinstance(record, Attachment):
            writer.add_attachment(
                record.create_time, record.log_time, record.name, record.media_type, record.data
            )
    for channel_id in sorted(channels.keys() - channel_ids.keys()):  # without messages
        _register(writer, channel_id, channels, schemas, schema_ids)
    writer.add_metadata(
        RECOVERY_METADATA,
        {
            "source": source_name,
            "messages": str(sum(counts.values())),
            "source_finished": str(report.finished).lower(),
            "records_dropped": str(_lost(report, orphans, sum(counts.values()))).lower(),
        },
    )
    writer.finish()
    return counts, orphans, start_ns, end_ns


def _register(
    writer: Writer,
    channel_id: int,
    channels: dict[int, Channel],
    schemas: dict[int, Schema],
    schema_ids: dict[int, int],
) -> tuple[int, str] | None:
    """(new id, topic) of a channel registered at its first message, so that the data
    section's record of it (read after the summary's, and inside a CRC-checked chunk) is
    the one copied; None if no record of it was read."""
    channel = channels.get(channel_id)
    if channel is None:
        return None
    schema = schemas.get(channel.schema_id)
    if schema is not None and schema.id not in schema_ids:
        schema_ids[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
    new_id = writer.register_channel(
        channel.topic,
        channel.message_encoding,
        schema_ids.get(channel.schema_id, 0),
        dict(channel.metadata),
    )
    return new_id, channel.topic


def _read_back(fh: BinaryIO, expected: dict[str, int]) -> None:
    """Re-validate with the mcap library's indexed reader: summary, CRCs, every message."""
    try:
        fh.flush()
        fh.seek(0)
        reader = make_reader(fh, validate_crcs=True)
        summary = reader.get_summary()
        counts: dict[str, int] = {}
        for _, channel, _ in reader.iter_messages(log_time_order=False):
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
        list(reader.iter_metadata())
    except Exception as error:  # whatever the reader objects to, the output is not valid
        raise LogError(f"the recovered log does not read back: {error}") from None
    if summary is None or summary.statistics is None:
        raise LogError("the recovered log has no summary section")
    if counts != expected or summary.statistics.message_count != sum(expected.values()):
        raise LogError("the recovered log does not read back with the messages written")
