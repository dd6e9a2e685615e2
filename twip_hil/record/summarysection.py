"""The summary section of a finished MCAP log (https://mcap.dev/spec), read and checked before
any of it is believed.

A summary section that one flipped bit has changed would invent messages, hide a lost record
or count billions of messages missing, so it is used only when every check passes: the
footer's summary CRC (over the summary section and the footer's fields before it); each
record framed inside the section and of a kind the summary section holds; each Summary Offset
record pointing at a group of records of the opcode it names; the Statistics record's counts
agreeing with the chunk, attachment and metadata indexes; every indexed record lying in the
data section. The checks cost a pass over the summary's records, nothing per message.
"""

from __future__ import annotations

import io
import struct
import zlib
from dataclasses import dataclass
from typing import BinaryIO

from mcap.opcode import Opcode
from mcap.records import (
    AttachmentIndex,
    Channel,
    ChunkIndex,
    McapRecord,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.stream_reader import StreamReader

from twip_hil.record.mcapwrite import MAGIC

FOOTER_BYTES = 1 + 8 + 20  # opcode, length, summary_start, summary_offset_start, crc
_FOOTER = struct.Struct("<BQQQI")
_RECORD_HEAD = struct.Struct("<BQ")  # opcode, length

# What a summary section may hold (the spec's list); opcodes from 0x80 are private: skipped.
_SUMMARY_OPCODES = frozenset(
    {Opcode.SCHEMA, Opcode.CHANNEL, Opcode.STATISTICS, Opcode.CHUNK_INDEX}
    | {Opcode.ATTACHMENT_INDEX, Opcode.METADATA_INDEX}
)


class _Untrusted(Exception):
    """The summary section fails a check; the message says which, for the user."""


@dataclass
class Summary:
    """What a finished log's summary section says, once checked."""

    records: list[McapRecord]  # schemas and channels
    statistics: Statistics | None
    chunks: dict[int, ChunkIndex]  # chunk_start_offset -> index
    metadata: dict[int, MetadataIndex]  # offset -> index
    attachments: dict[int, AttachmentIndex]  # offset -> index
    data_end: int  # where the data section ends: the summary section's first byte


def read_record(opcode: int, body: bytes) -> McapRecord:
    """The record of ``opcode`` whose body is ``body``, read by the mcap library's one
    exported reader, ``StreamReader`` (the record classes' own ``read`` takes the library's
    unexported byte stream). For the records the spec defines but the footer; raises on a
    body that does not read as one."""
    framed = io.BytesIO(_RECORD_HEAD.pack(opcode, len(body)) + body)
    return next(iter(StreamReader(framed, skip_magic=True, emit_chunks=True).records))


def opcode_name(opcode: int) -> str:
    """A record's kind for the user ("chunk index" for 0x08), or its unknown opcode in hex."""
    try:
        return Opcode(opcode).name.lower().replace("_", " ")
    except ValueError:
        return f"0x{opcode:02x}"


def read_summary(fh: BinaryIO, size: int) -> tuple[Summary | None, str | None]:
    """(the summary, None) when the file ends in a footer whose summary section passes every
    check; (None, why not) when a footer is there but its summary fails one; (None, None)
    without a footer (an unfinished or cut log) or a summary section (summary_start 0)."""
    if size < len(MAGIC) * 2 + FOOTER_BYTES:
        return None, None
    footer_at = size - len(MAGIC) - FOOTER_BYTES
    fh.seek(footer_at)
    tail = fh.read(FOOTER_BYTES + len(MAGIC))
    if tail[-len(MAGIC) :] != MAGIC:
        return None, None
    opcode, length, summary_start, offsets_start, crc = _FOOTER.unpack_from(tail)
    if opcode != Opcode.FOOTER or length != FOOTER_BYTES - 9:
        return None, "the footer is damaged"
    if summary_start == 0:
        return None, None
    if not len(MAGIC) < summary_start <= footer_at:
        return None, "the footer points outside the file"
    fh.seek(summary_start)
    section = fh.read(footer_at - summary_start)
    if crc and zlib.crc32(tail[: FOOTER_BYTES - 4], zlib.crc32(section)) != crc:
        return None, "its CRC does not match"
    try:
        return _checked(section, summary_start, offsets_start or footer_at), None
    except _Untrusted as error:
        return None, str(error)


def _records(section: bytes, start: int, end: int, base: int) -> list[tuple[int, int, bytes]]:
    """(offset in the file, opcode, body) of each record in section[start:end]; the section
    starts at byte ``base`` of the file."""
    records = []
    pos = start
    while pos < end:
        length = _RECORD_HEAD.unpack_from(section, pos)[1] if pos + 9 <= end else end
        if pos + 9 + length > end:
            raise _Untrusted(f"the record at byte {base + pos} runs past its section")
        records.append((base + pos, section[pos], section[pos + 9 : pos + 9 + length]))
        pos += 9 + length
    return records


def _checked(section: bytes, summary_start: int, offsets_start: int) -> Summary:
    """The summary of ``section`` (the bytes from ``summary_start`` to the footer), or
    _Untrusted naming the first check it fails."""
    split = offsets_start - summary_start
    if not 0 <= split <= len(section):
        raise _Untrusted("the footer's summary offset start is outside the summary")
    summary = Summary([], None, {}, {}, {}, summary_start)
    records = _records(section, 0, split, summary_start)
    for at, opcode, body in records:
        if opcode >= 0x80:
            continue
        if opcode not in _SUMMARY_OPCODES:
            raise _Untrusted(f"a {opcode_name(opcode)} record at byte {at}")
        try:
            _add(summary, opcode, body)
        except _Untrusted:
            raise
        except Exception:
            what = opcode_name(opcode)
            raise _Untrusted(f"the {what} record at byte {at} does not read") from None
    starts = {at: opcode for at, opcode, _ in records}
    for at, opcode, body in _records(section, split, len(section), summary_start):
        if opcode != Opcode.SUMMARY_OFFSET:
            what = opcode_name(opcode)
            raise _Untrusted(f"a {what} record among the summary offsets, at byte {at}")
        try:
            offset = read_record(Opcode.SUMMARY_OFFSET, body)
            if not isinstance(offset, SummaryOffset):
                raise TypeError(type(offset).__name__)
        except Exception:
            raise _Untrusted(f"the summary offset record at byte {at} does not read") from None
        _check_group(offset, starts, offsets_start)
    _check_indexes(summary)
    if summary.statistics is not None:
        _check_statistics(summary)
    return summary


def _add(summary: Summary, opcode: int, body: bytes) -> None:
    record = read_record(opcode, body)
    if isinstance(record, Schema | Channel):
        summary.records.append(record)
    elif isinstance(record, Statistics):
        if summary.statistics is not None:
            raise _Untrusted("two statistics records")
        summary.statistics = record
    elif isinstance(record, ChunkIndex):
        summary.chunks[record.chunk_start_offset] = record
    elif isinstance(record, MetadataIndex):
        summary.metadata[record.offset] = record
    elif isinstance(record, AttachmentIndex):
        summary.attachments[record.offset] = record


def _check_group(offset: SummaryOffset, starts: dict[int, int], offsets_start: int) -> None:
    """A Summary Offset must point at a run of whole records, each of the opcode it names."""
    start, end = offset.group_start, offset.group_start + offset.group_length
    what = f"the summary offset of the {opcode_name(offset.group_opcode)} records"
    if offset.group_length == 0:
        return
    if start not in starts or not (end in starts or end == offsets_start):
        raise _Untrusted(f"{what} does not point at whole records")
    opcodes = {op for at, op in starts.items() if start <= at < end}
    if opcodes != {offset.group_opcode}:
        raise _Untrusted(f"{what} points at {', '.join(sorted(map(opcode_name, opcodes)))} records")


def _check_indexes(summary: Summary) -> None:
    """Indexed records lie in the data section, the chunks one after another."""
    data_end = summary.data_end
    previous_end = len(MAGIC)
    for start in sorted(summary.chunks):
        index = summary.chunks[start]
        if start < previous_end or start + index.chunk_length > data_end:
            raise _Untrusted(f"the chunk index of byte {start} points outside the data section")
        previous_end = start + index.chunk_length
    for kind, entries in (("metadata", summary.metadata), ("attachment", summary.attachments)):
        for offset, entry in entries.items():
            if offset < len(MAGIC) or offset + entry.length > data_end:
                raise _Untrusted(
                    f"the {kind} index of byte {offset} points outside the data section"
                )


def _check_statistics(summary: Summary) -> None:
    """The Statistics record's counts against the indexes the summary also holds."""
    stats = summary.statistics
    assert stats is not None
    per_channel = stats.channel_message_counts
    if per_channel and sum(per_channel.values()) != stats.message_count:
        raise _Untrusted(
            f"the statistics count {stats.message_count} messages, their channels "
            f"{sum(per_channel.values())}"
        )
    channels = {r.id for r in summary.records if isinstance(r, Channel)}
    if channels and (len(channels) != stats.channel_count or not set(per_channel) <= channels):
        raise _Untrusted("the statistics disagree with the summary's channels")
    chunks = summary.chunks.values()
    if chunks and len(chunks) != stats.chunk_count:
        raise _Untrusted(
            f"the statistics count {stats.chunk_count} chunks, the summary indexes {len(chunks)}"
        )
    if (
        chunks
        and stats.message_count
        and not (
            stats.message_start_time <= min(c.message_start_time for c in chunks)
            and max(c.message_end_time for c in chunks) <= stats.message_end_time
        )
    ):
        raise _Untrusted("the statistics' time span does not cover the indexed chunks")
    if summary.attachments and len(summary.attachments) != stats.attachment_count:
        raise _Untrusted(
            f"the statistics count {stats.attachment_count} attachments, the summary "
            f"indexes {len(summary.attachments)}"
        )
    if summary.metadata and len(summary.metadata) != stats.metadata_count:
        raise _Untrusted(
            f"the statistics count {stats.metadata_count} metadata records, the summary "
            f"indexes {len(summary.metadata)}"
        )
