"""Reading a twip-hil MCAP log, salvaging what an unfinished or damaged file still holds.

The reader frames the file's top-level records itself (parsing each with ``mcap.records``) so
that an unfinished ``.active`` file, or a truncated or damaged one, still yields every
complete chunk before the damage, and says what was lost. Time axis: ``t_s`` is seconds
from the log start, the earliest message's log_time.
"""

from __future__ import annotations

import bisect
import contextlib
import gc
import json
import os
import struct
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
import zstandard
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    Channel,
    Chunk,
    ChunkIndex,
    Header,
    McapRecord,
    Message,
    Metadata,
    Schema,
)

from twip_hil import files
from twip_hil.record.logerrors import LogError
from twip_hil.record.mcapfile import CHANNELS_METADATA
from twip_hil.record.mcapwrite import MAGIC
from twip_hil.record.messages import orjson
from twip_hil.record.metadata import RUN_METADATA, RunMetadata
from twip_hil.record.schemas import schema_data
from twip_hil.record.summarysection import Summary, opcode_name, read_record, read_summary
from twip_hil.record.taps import Columns, chunk_columns, decode_chunks, decode_topic_chunks

try:
    from lz4.frame import decompress as lz4_decompress
except ImportError:  # an optional codec, as for the mcap library: such chunks do not read
    lz4_decompress = None

RECOGNIZED_TOPICS = frozenset({"/control", "/loop", "/events"})

# Records whose loss loses messages (a lost index or summary record is rebuilt on recovery).
_DATA_OPCODES = frozenset(
    {Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE, Opcode.CHUNK, Opcode.ATTACHMENT}
    | {Opcode.METADATA}
)


# Records that belong after the data section (or at its start): one inside it is a damaged
# record, whatever it was. Message indexes do belong there, and are skipped unread (a 60 s
# run's log has some ten thousand, one per channel and chunk): a log is read start to end.
_OUT_OF_PLACE = frozenset(
    {Opcode.FOOTER, Opcode.CHUNK_INDEX, Opcode.ATTACHMENT_INDEX, Opcode.METADATA_INDEX}
    | {Opcode.STATISTICS, Opcode.SUMMARY_OFFSET}
)
MAX_RECORD_BYTES = 256 * 1024 * 1024  # a longer record is a damaged length field
_PARSED = frozenset(  # the records read; others (private opcodes) are skipped
    {Opcode.HEADER, Opcode.CHUNK, Opcode.MESSAGE, Opcode.SCHEMA, Opcode.CHANNEL}
    | {Opcode.METADATA, Opcode.ATTACHMENT}
)
# (bytes read, of the file's): told after each record, and (size, size) once reading ends
Progress = Callable[[int, int], None]


@contextlib.contextmanager
def collector_paused() -> Iterator[None]:
    """Python's cycle collector off while a log is decoded (also as a decorator): its records
    make no cycles, and a collection every few hundred new objects walks all those decoded
    before it again, a sixth of a --verify."""
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()


_SCAN = json.JSONDecoder().scan_once  # one JSON value from an index: (value, end)


def message_json(data: bytes) -> Any:
    """``json.loads`` of a message's data: by orjson (a fifth of json's time on /imu and
    /control) unless it refuses the text (NaN, a BOM, an infinite number), which json then
    reads. orjson reads an integer beyond 64 bits as the nearest float: the log's schemas
    hold none. Else the UTF-8 is read straight and scanned as one value: json.loads's
    detection of the encoding and its whitespace matches (half its time on a short message)
    only for data that does not fill the message with one value at once."""
    if orjson is not None:
        try:
            return orjson.loads(data)
        except orjson.JSONDecodeError:
            pass
    try:
        text = data.decode()
        value, end = _SCAN(text, 0)
        if end == len(text):
            return value
    except (ValueError, StopIteration):  # UnicodeDecodeError too: a BOM, UTF-16, no JSON
        pass
    return json.loads(data)


@dataclass
class ScanReport:
    """How far a file could be read, and what was lost."""

    size_bytes: int
    read_bytes: int = 8
    header: Header | None = None
    finished: bool = False  # its writer finished it (a Data End record, a checked summary)
    stop: str | None = None  # why reading stopped before the end of the file
    dropped: bool = False  # records carrying messages were lost
    skipped_chunks: list[tuple[int, int]] = field(default_factory=list)  # damaged, log_time span
    resumed: list[tuple[int, int]] = field(default_factory=list)  # damaged byte spans jumped over
    expected_messages: int | None = None  # the Statistics record's count, when present
    start_ns: int | None = None  # the Statistics record's earliest log_time, when present
    named_finished: bool = False  # the file's name says its writer finished it (no .active)
    data_end: int | None = None  # where the (checked) summary says the data section ends
    damaged: dict[int, str] = field(default_factory=dict)  # byte -> what is lost there
    summary_unused: str | None = None  # why a summary section there was not believed

    @property
    def lost(self) -> bool:
        return (
            self.dropped
            or bool(self.skipped_chunks)
            or bool(self.resumed)
            or bool(self.damaged)
            or self.cut_finished
        )

    def messages_missing(self, read: int) -> int:
        """How many of the Statistics record's messages ``read`` falls short of: 0 without
        one, or when more were read (then the count is wrong, not the file)."""
        expected = self.expected_messages
        return 0 if expected is None else max(0, expected - read)

    @property
    def cut_finished(self) -> bool:
        """A finished log (by its name) that ends before its data section does."""
        return self.named_finished and not self.finished

    @property
    def damage_start_ns(self) -> int | None:
        """The earliest log_time of the records skipped inside the file, if any."""
        return min((start for start, _ in self.skipped_chunks), default=None)


_RECORD_HEAD = struct.Struct("<BQ")  # opcode, length
# A message record's head: opcode, length, channel id, sequence, log time, publish time.
_MESSAGE_RECORD = struct.Struct("<BQHIQQ")
_MESSAGE = int(Opcode.MESSAGE)


class MessageRows(list[tuple[int, int, bytes]]):
    """A run of a chunk's message records as (channel id, log_time, data) rows: what
    ``read_log`` keeps of a message, without a record object for each of ~10^5."""


def _chunk_data(chunk: Chunk) -> bytes:
    """A chunk's records, decompressed and checked against its CRC (uncompressed_crc), or
    its uncompressed_size where it has none (a CRC of 0). Raises on either mismatch."""
    if chunk.compression == "zstd":
        data = zstandard.decompress(chunk.data, max_output_size=chunk.uncompressed_size)
    elif chunk.compression == "lz4" and lz4_decompress is not None:
        data = lz4_decompress(chunk.data)
    elif chunk.compression == "":
        data = chunk.data
    else:
        raise ValueError(f"unsupported chunk compression {chunk.compression!r}")
    if chunk.uncompressed_crc:
        if zlib.crc32(data) != chunk.uncompressed_crc:
            raise ValueError("chunk CRC mismatch")
    elif len(data) != chunk.uncompressed_size:
        raise ValueError("chunk size mismatch")
    return data


def _chunk_records(chunk: Chunk, rows: bool = False) -> list[McapRecord | MessageRows]:
    """The channel, schema and message records of a chunk, its CRC checked, read as mcap's
    ``breakup_chunk`` reads them but each message in one struct call: a log is almost all
    messages; with ``rows``, each run of messages as MessageRows. Raises on a record that
    does not fit."""
    data = _chunk_data(chunk)
    size = len(data)
    records: list[McapRecord | MessageRows] = []
    run = None
    pos = 0
    message, unpack = _MESSAGE, _MESSAGE_RECORD.unpack_from
    while pos < size:
        if data[pos] == message and pos + _MESSAGE_RECORD.size <= size:
            _, length, channel_id, sequence, log_time, publish_time = unpack(data, pos)
            end = pos + 9 + length
            if length < 22 or end > size:
                raise ValueError("a message record overruns its chunk")
            payload = data[pos + _MESSAGE_RECORD.size : end]
            pos = end
            if not rows:
                records.append(
                    Message(
                        channel_id=channel_id,
                        log_time=log_time,
                        data=payload,
                        publish_time=publish_time,
                        sequence=sequence,
                    )
                )
            elif run is None:
                run = MessageRows([(channel_id, log_time, payload)])
                records.append(run)
            else:
                run.append((channel_id, log_time, payload))
            continue
        opcode, length = _RECORD_HEAD.unpack_from(data, pos)
        if opcode == message:
            raise ValueError("a message record overruns its chunk")
        if opcode in (Opcode.CHANNEL, Opcode.SCHEMA):
            records.append(read_record(opcode, data[pos + 9 : pos + 9 + length]))
            run = None
        pos += 9 + length
    if pos != size:
        raise ValueError("the last record overruns its chunk")
    return records


def open_log(path: Path) -> BinaryIO:
    """``path`` opened for reading if it is a regular file (``files.open_regular``);
    LogError otherwise."""
    try:
        return files.open_regular(path)
    except files.FileError as error:
        raise LogError(str(error)) from None


def scan(
    fh: BinaryIO,
    report: ScanReport,
    progress: Progress | None = None,
    *,
    message_rows: bool = False,
) -> Iterator[McapRecord | MessageRows]:
    """Yield the data section's schema, channel, message, metadata and attachment records,
    reading ``fh`` one record at a time (memory bounded by the largest record); with
    ``message_rows``, a chunk's messages as MessageRows.

    A summary section is used only once it passes its checks (``summarysection``). Its
    schemas and channels come first, so that messages whose channel record was in a damaged
    chunk still have their topic. Reading ends at the Data End record (or where the checked
    summary says the data section ends): nothing after it is data. A chunk that is framed
    correctly but fails to decompress or to match its CRC is skipped and noted; where the
    framing itself is broken, reading resumes at the next chunk or metadata record the
    summary indexes, or stops (setting ``report.stop``). Once read, every chunk and metadata
    record the summary indexes but the file did not yield is noted as lost. Raises LogError
    only when the file is not MCAP at all.
    """
    scanner = _Scanner(fh, report, message_rows)
    size = report.size_bytes
    while (found := scanner.next_records()) is not None:
        start, records = found
        if progress is not None:
            progress(scanner.pos, size)
        yield from scanner.named(start, records)
    if progress is not None:
        progress(size, size)
    scanner.finish()


class _Scanner:
    """``scan``'s walk over the file: where it is, what the checked summary indexes, and
    what it has met."""

    def __init__(self, fh: BinaryIO, report: ScanReport, rows: bool) -> None:
        size = report.size_bytes
        if not size:
            raise LogError("empty file")
        fh.seek(0)
        if fh.read(len(MAGIC)) != MAGIC:
            raise LogError("not an MCAP file (no MCAP magic)")
        self.fh, self.report, self.rows = fh, report, rows
        self.summary, report.summary_unused = read_summary(fh, size)
        summary = self.summary
        self.chunks = summary.chunks if summary is not None else {}
        if summary is not None:
            report.finished = True  # its writer finished it, whatever happened to its Data End
            report.data_end = summary.data_end
            if summary.statistics is not None:
                report.expected_messages = summary.statistics.message_count
                report.start_ns = summary.statistics.message_start_time
        self.data_end = report.data_end or size
        indexed = self.chunks | summary.metadata | summary.attachments if summary else self.chunks
        self.resumes = sorted(indexed)  # where reading may go on after broken framing
        self.seen_chunks: set[int] = set()  # indexed chunks read, or noted as damaged
        self.names_at: dict[int, str] = {}  # byte -> name of each metadata or attachment read
        self.known: set[tuple[type, int]] = set()  # (Schema or Channel, id) already yielded
        self.summary_yielded = False
        self.pos = len(MAGIC)

    def next_records(self) -> tuple[int, list[Any]] | None:
        """(where, the records) of the next framed record read; None once reading ends."""
        report = self.report
        while self.pos < self.data_end:
            pos = self.pos
            self.fh.seek(pos)
            head = self.fh.read(9)
            if len(head) < 9:
                report.stop = f"the file ends inside a record at byte {pos}"
                report.dropped |= head[:1] != b"" and head[0] in _DATA_OPCODES
                return None
            opcode, length = _RECORD_HEAD.unpack(head)
            end = pos + 9 + length
            if report.header is None and opcode != Opcode.HEADER:
                raise LogError("not a valid MCAP file (no header record)")
            if end == self.data_end and length == 4 and self.summary is not None:
                opcode = Opcode.DATA_END  # its size and place, before a checked summary, say so
            broken = self._framing(opcode, length, pos, end)
            if broken is not None:
                if not self._resume(pos, *broken):
                    return None
                continue
            if opcode == Opcode.DATA_END and (self.summary is None or end == self.data_end):
                report.finished = True
                report.read_bytes = end
                return None
            if (
                opcode in _OUT_OF_PLACE
                or opcode == Opcode.DATA_END
                or (opcode == Opcode.HEADER and report.header is not None)
            ):
                report.damaged[pos] = f"a {opcode_name(opcode)} record out of place at byte {pos}"
                opcode = Opcode.MESSAGE_INDEX  # skipped as one: its kind is not what it was
            self.pos = report.read_bytes = end
            if opcode == Opcode.MESSAGE_INDEX:  # nothing read from them: not even their bytes
                continue
            return pos, self._records(opcode, self.fh.read(length), pos)
        return None

    def _framing(self, opcode: int, length: int, pos: int, end: int) -> tuple[str, bool] | None:
        """(what is wrong, whether records carrying messages are lost) where the record at
        ``pos`` is not framed as one; None where it is."""
        invalid = opcode == 0 or 0x10 <= opcode < 0x80 or length > MAX_RECORD_BYTES
        if not invalid and end <= self.data_end:
            return None
        if not invalid and self.summary is None:  # the file is cut, or still being written
            return f"the file ends inside a record at byte {pos}", opcode in _DATA_OPCODES
        return f"damaged at byte {pos}: no valid record there", True

    def _resume(self, pos: int, framing: str, loses: bool) -> bool:
        """Go on at the next record the summary indexes after ``pos``, noting the chunks
        jumped over; False (and why reading stops) if there is none."""
        report = self.report
        resume = next((o for o in self.resumes if o > pos), None)
        if resume is None:
            report.stop = framing
            report.dropped |= loses
            return False
        report.resumed.append((pos, resume))
        for o in self.chunks:
            if pos <= o < resume:
                report.skipped_chunks.append(_span(self.chunks[o]))
                self.seen_chunks.add(o)
        self.pos = resume
        return True

    def _records(self, opcode: int, body: bytes, pos: int) -> list[Any]:
        """The records of the framed record at ``pos``; a chunk whose insides do not read
        is noted as skipped (with its span), anything else as lost."""
        report = self.report
        if opcode == Opcode.CHUNK:
            self.seen_chunks.add(pos)
        try:
            records = _parse(opcode, body, report, self.rows)
        except Exception:  # any garbage inside a framed record: skip that record
            if opcode == Opcode.CHUNK and len(body) >= 16:
                index = self.chunks.get(pos)
                report.skipped_chunks.append(
                    _span(index) if index is not None else struct.unpack_from("<QQ", body)
                )
            else:
                report.dropped |= opcode in _DATA_OPCODES
            records = []
        if not self.summary_yielded and report.header is not None:
            self.summary_yielded = True  # the summary's schemas and channels, first
            records = (self.summary.records if self.summary is not None else []) + records
        return records

    def named(self, start: int, records: list[Any]) -> Iterator[McapRecord | MessageRows]:
        """``records`` as ``scan`` yields them: a CHANNELS_METADATA record as the schemas and
        channels it stands for; the name of each metadata record and attachment noted."""
        for record in records:
            if isinstance(record, Attachment):
                self.names_at[start] = record.name
            if isinstance(record, Metadata):
                self.names_at[start] = record.name
                if record.name == CHANNELS_METADATA:
                    yield from _announced(record, self.known)
                    continue
            if isinstance(record, Channel | Schema):
                self.known.add((type(record), record.id))
            yield record

    def finish(self) -> None:
        """Note what the summary indexes that reading did not meet."""
        report = self.report
        if self.summary is not None:
            _check_against_summary(report, self.summary, self.seen_chunks, self.names_at)
        elif report.finished and report.read_bytes < report.size_bytes:
            report.summary_unused = report.summary_unused or "no footer at the end of the file"


def _span(index: ChunkIndex) -> tuple[int, int]:
    return index.message_start_time, index.message_end_time


def _check_against_summary(
    report: ScanReport, summary: Summary, seen_chunks: set[int], names_at: dict[int, str]
) -> None:
    """Note each chunk, metadata record and attachment the summary indexes that reading did
    not meet (a damaged opcode skips a record silently: the index knows it was there)."""
    for offset in sorted(set(summary.chunks) - seen_chunks):
        report.skipped_chunks.append(_span(summary.chunks[offset]))
        report.damaged.pop(offset, None)  # the damaged chunk says it
    for kind, entries in (
        ("metadata record", summary.metadata),
        ("attachment", summary.attachments),
    ):
        for offset, entry in entries.items():
            if names_at.get(offset) != entry.name:
                report.damaged[offset] = (
                    f"the {entry.name} {kind} at byte {offset} that the summary indexes is missing"
                )


def _announced(metadata: Metadata, known: set[tuple[type, int]]) -> Iterator[McapRecord]:
    """The schema and channel records a CHANNELS_METADATA record stands for, of the ids not
    read yet (their own records were in a chunk that was damaged, or come later)."""
    for key, value in metadata.metadata.items():
        try:
            channel_id, (topic, kind, schema_id) = int(key), json.loads(value)
            if (Schema, schema_id) not in known:
                yield Schema(id=schema_id, name=kind, encoding="jsonschema", data=schema_data(kind))
                known.add((Schema, schema_id))
            if (Channel, channel_id) not in known:
                yield Channel(
                    id=channel_id,
                    topic=topic,
                    message_encoding="json",
                    metadata={},
                    schema_id=schema_id,
                )
                known.add((Channel, channel_id))
        except (ValueError, TypeError, KeyError):  # a damaged entry: its messages are orphans
            continue


def _parse(opcode: int, body: bytes, report: ScanReport, rows: bool) -> list[Any]:
    """The records a framed top-level record yields (a chunk's, with ``rows`` its messages
    as MessageRows); the header goes into ``report``. Raises on a body that does not read."""
    if opcode not in _PARSED:
        return []
    record = read_record(opcode, body)
    if isinstance(record, Chunk):
        return _chunk_records(record, rows)
    if isinstance(record, Header):
        report.header = record
        return []
    return [record]


@dataclass
class Log:
    """The readable content of one log file."""

    path: Path
    report: ScanReport
    metadata: dict[str, dict[str, str]]
    schema_names: dict[str, str]  # topic -> schema name
    times: dict[str, list[int]]  # topic -> log_time_ns of every message read, sorted
    raw: dict[str, list[tuple[int, int, bytes]]]  # kept topics: (log_time_ns, n-th in file, data)
    start_ns: int
    end_ns: int
    orphans: int = 0  # messages whose channel record was lost
    undecodable: int = 0
    _decoded: dict[str, list[tuple[float, Any]]] = field(default_factory=dict, repr=False)
    _serial: dict[str, list[tuple[float, str, float, bytes]]] = field(
        default_factory=dict, repr=False
    )

    @cached_property
    def run(self) -> RunMetadata:
        """The run metadata; LogError naming a field the file holds but that does not parse."""
        return RunMetadata.from_log(self)

    @property
    def counts(self) -> dict[str, int]:
        return {topic: len(times) for topic, times in self.times.items()}

    def times_s(self, topic: str, window: Window | None = None) -> list[float]:
        """t_s of every message of ``topic`` (kept or not) inside ``window``."""
        times = self.times.get(topic, [])
        lo, hi = 0, len(times)
        if window is not None and window.start_s is not None:
            lo = bisect.bisect_left(times, self.start_ns + window.start_s * 1e9)
        if window is not None and window.end_s is not None:
            hi = bisect.bisect_left(times, self.start_ns + window.end_s * 1e9)
        return [self.t_s(t) for t in times[lo:hi]]

    @collector_paused()
    def ordered(self, topic: str) -> list[tuple[int, float, dict[str, Any]]]:
        """(n-th message in the file, t_s, decoded JSON) of a kept topic, in file order."""
        out = []
        for t_ns, n, data in self.raw.get(topic, ()):
            try:
                message = message_json(data)
            except ValueError:
                continue
            if isinstance(message, dict):
                out.append((n, self.t_s(t_ns), message))
        return out

    @collector_paused()
    def serial(self, role: str) -> list[tuple[float, str, float, bytes]]:
        """(place, "tx"/"rx", t_s, bytes) of each chunk of a port's traffic, in line order.

        ``place`` orders the chunks among the file's other messages (as their n-th in the
        file): a chunk comes after every message before the one that holds it, and before
        every later message that is not a tap. Chunks of one message share its n-th place and
        are told apart by fractions below the next. Decoded once a role (the summary and
        --verify both walk it): the same list each call, not to be changed.
        """
        cached = self._serial.get(role)
        if cached is None:
            cached = self._serial[role] = self._decode_serial(role)
        return cached

    def _decode_serial(self, role: str) -> list[tuple[float, str, float, bytes]]:
        tx, rx = (self._chunks(f"/serial/{role}/{direction}") for direction in ("tx", "rx"))
        return _line_order(tx, rx, self.start_ns)

    def _chunks(self, topic: str) -> Columns:
        """A /serial topic's chunks as columns: a topic at a time where every message is as
        the taps write it, else message by message (counting those that do not add up)."""
        messages = self.raw.get(topic, [])
        batched = decode_topic_chunks(messages)
        if batched is not None:
            return batched
        seqs, nths, t_ns, chunks = [], [], [], []
        for log_time_ns, n, data in messages:
            try:
                decoded = decode_chunks(message_json(data), log_time_ns)
            except (ValueError, KeyError, TypeError, AttributeError):
                self.undecodable += 1
                continue
            for chunk_ns, seq, chunk in decoded:
                seqs.append(n if seq is None else seq)
                nths.append(n)
                t_ns.append(chunk_ns)
                chunks.append(chunk)
        return chunk_columns(seqs, nths, t_ns, chunks)

    @property
    def span_s(self) -> float:
        return (self.end_ns - self.start_ns) / 1e9

    def t_s(self, log_time_ns: int) -> float:
        return (log_time_ns - self.start_ns) / 1e9

    @collector_paused()
    def messages(self, topic: str, window: Window | None = None) -> list[tuple[float, Any]]:
        """(t_s, decoded JSON) of a kept topic, in time order, inside ``window``."""
        decoded = self._decoded.get(topic)
        if decoded is None:
            decoded = []
            for log_time_ns, _, data in sorted(self.raw.get(topic, ())):
                try:
                    message = message_json(data)
                except ValueError:
                    message = None
                if isinstance(message, dict):
                    decoded.append((self.t_s(log_time_ns), message))
                else:
                    self.undecodable += 1
            self._decoded[topic] = decoded
        if window is None or window.everything:
            return decoded
        return [m for m in decoded if window.contains(m[0])]

    @property
    def damage_start_s(self) -> float | None:
        """t_s from which records inside the file are missing (skipped damaged chunks, lost
        channel records), or None: a cut tail is not damage, what precedes it is whole."""
        if self.orphans:
            return 0.0
        start_ns = self.report.damage_start_ns
        return None if start_ns is None else self.t_s(start_ns)

    def notice(self) -> str | None:
        """One line on what could not be read, or None for a complete, finished log."""
        messages = sum(self.counts.values())
        return loss_notice(
            self.path.name, self.report, self.orphans, messages, self.start_ns, self.end_ns
        )


def _line_order(tx: Columns, rx: Columns, start_ns: int) -> list[tuple[float, str, float, bytes]]:
    """(place, "tx"/"rx", t_s, bytes) of a line's chunks in line order (index on the line,
    then n-th message). A chunk's place is its message's n-th, never below a chunk earlier
    on the line; equal places are made distinct, in order, each run of them kept below the
    next integer (k/count above it). Columns in numpy, the same numbers as in Python."""
    seq, nth, t_ns = (np.concatenate(c) for c in zip(tx[:3], rx[:3], strict=True))
    if not len(seq):
        return []
    order = np.lexsort((nth, seq))  # stable: tx before rx where both are equal
    places = np.maximum.accumulate(nth[order])
    starts = np.flatnonzero(np.concatenate(([True], places[1:] != places[:-1])))
    counts = np.diff(np.append(starts, len(places)))
    within = np.arange(len(places)) - np.repeat(starts, counts)
    spread = places + within / np.repeat(counts, counts)
    t_s = (t_ns[order] - start_ns) / 1e9
    labels = ("tx",) * len(tx[3]) + ("rx",) * len(rx[3])
    chunks = tx[3] + rx[3]
    ordered = order.tolist()
    return list(
        zip(
            spread.tolist(),
            map(labels.__getitem__, ordered),
            t_s.tolist(),
            map(chunks.__getitem__, ordered),
            strict=True,
        )
    )


def loss_notice(
    name: str,
    report: ScanReport,
    orphans: int,
    messages: int,
    start_ns: int | None,
    end_ns: int | None,
) -> str | None:
    """One line on what could not be read, times in seconds from the log start; None for a
    complete, finished log."""
    if report.start_ns:
        start_ns = report.start_ns if start_ns is None else min(start_ns, report.start_ns)
    parts = []
    if report.cut_finished:
        parts.append(
            f"a finished log cut short (no summary section): the records after byte "
            f"{report.read_bytes} are lost"
        )
    elif not report.finished:
        parts.append("unfinished log (no summary section): read up to the last complete chunk")
    if report.stop:
        unread = (report.data_end or report.size_bytes) - report.read_bytes
        parts.append(f"{report.stop}, {unread} bytes from there unreadable")
    for damaged_at, resumed_at in report.resumed:
        parts.append(
            f"damaged at byte {damaged_at}: read on from the next indexed record, {resumed_at}"
        )
    for chunk_start_ns, chunk_end_ns in report.skipped_chunks:
        if start_ns is None:
            parts.append("a damaged chunk skipped")
            continue
        parts.append(
            f"a damaged chunk skipped ({(chunk_start_ns - start_ns) / 1e9:.3f}-"
            f"{(chunk_end_ns - start_ns) / 1e9:.3f} s)"
        )
    parts.extend(note for _, note in sorted(report.damaged.items()))
    if orphans:
        parts.append(f"{orphans} messages without their channel record dropped")
    expected, read = report.expected_messages, messages + orphans
    if report.messages_missing(read):
        parts.append(f"{report.messages_missing(read)} of {expected} messages missing")
    elif expected is not None and read > expected:
        parts.append(f"the summary counts {expected} messages, not the {read} read: count unused")
    if report.summary_unused:
        lost = "" if parts else ", no message lost"
        parts.append(f"summary section not used ({report.summary_unused}{lost})")
    if not parts:
        return None
    span_s = 0.0 if start_ns is None or end_ns is None else (end_ns - start_ns) / 1e9
    return f"{name}: " + "; ".join(parts) + f"; {messages} messages, {span_s:.3f} s of data"


@dataclass(frozen=True)
class Window:
    """A [start_s, end_s) span of the log's time axis; None means open."""

    start_s: float | None = None
    end_s: float | None = None

    @property
    def everything(self) -> bool:
        return self.start_s is None and self.end_s is None

    def contains(self, t_s: float) -> bool:
        return (self.start_s is None or t_s >= self.start_s) and (
            self.end_s is None or t_s < self.end_s
        )


def scan_report(path: Path, fh: BinaryIO) -> ScanReport:
    """A report to scan ``fh`` (opened from ``path``) with."""
    return ScanReport(
        size_bytes=os.fstat(fh.fileno()).st_size, named_finished=not path.name.endswith(".active")
    )


@collector_paused()
def read_log(
    path: Path | str, *, topics: frozenset[str] | None = None, progress: Progress | None = None
) -> Log:
    """Read every complete record of ``path``; keep the data of ``topics`` (None: all);
    ``progress`` is told how far reading has come.

    LogError when the file cannot be read, is not MCAP, is not a twip-hil log, or holds
    no complete message.
    """
    path = Path(path)
    with open_log(path) as fh:
        return _read(path, fh, topics, progress)


def _read(
    path: Path, fh: BinaryIO, topics: frozenset[str] | None, progress: Progress | None
) -> Log:
    report = scan_report(path, fh)
    metadata: dict[str, dict[str, str]] = {}
    schemas: dict[int, str] = {}
    channels: dict[int, tuple[str, str]] = {}  # id -> (topic, schema name)
    times: dict[str, list[int]] = {}
    raw: dict[str, list[tuple[int, int, bytes]]] = {}
    sinks: dict[int, tuple[list[int], list[tuple[int, int, bytes]] | None]] = {}  # by channel
    orphans = ordinal = 0
    for record in scan(fh, report, progress, message_rows=True):
        if isinstance(record, MessageRows | Message):
            rows = (
                record
                if type(record) is MessageRows
                else [(record.channel_id, record.log_time, record.data)]
            )
            first = ordinal + 1
            ordinal += len(rows)
            for n, (channel_id, t, data) in enumerate(rows, first):
                sink = sinks.get(channel_id)
                if sink is None:
                    channel = channels.get(channel_id)
                    if channel is None:
                        orphans += 1
                        continue
                    topic = channel[0]
                    sink = sinks[channel_id] = (
                        times.setdefault(topic, []),
                        raw.setdefault(topic, []) if topics is None or topic in topics else None,
                    )
                sink[0].append(t)
                if sink[1] is not None:
                    sink[1].append((t, n, data))
        elif isinstance(record, Channel):
            channels[record.id] = (record.topic, schemas.get(record.schema_id, ""))
            sinks.pop(record.id, None)
        elif isinstance(record, Schema):
            schemas[record.id] = record.name
        elif isinstance(record, Metadata):
            metadata.setdefault(record.name, dict(record.metadata))
    times = {topic: sorted(ts) for topic, ts in times.items() if ts}
    start_ns = min((ts[0] for ts in times.values()), default=None)
    end_ns = max((ts[-1] for ts in times.values()), default=None)
    if start_ns is None or end_ns is None:
        what = "an unfinished log with no complete chunk" if not report.finished else "no messages"
        raise LogError(f"{path.name}: {what}: nothing to replay")
    if RUN_METADATA not in metadata and not any(t in times for t in RECOGNIZED_TOPICS):
        raise LogError(f"{path.name}: not a twip-hil log (no {RUN_METADATA} metadata, no /control)")
    return Log(
        path=path,
        report=report,
        metadata=metadata,
        schema_names={topic: schema for topic, schema in channels.values()},
        times=times,
        raw=raw,
        start_ns=min(start_ns, report.start_ns or start_ns),
        end_ns=end_ns,
        orphans=orphans,
    )
