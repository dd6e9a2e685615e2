"""A lean MCAP writer for the recorder: the file ``mcap.writer.Writer`` writes (zstd chunks,
message indexes, the summary with its offsets and CRC), byte for byte, at a fraction of the
cost per message.

The library's writer builds each message record through a dozen Python calls (a record
object, a stream write per field, statistics updated per message): about 10 us a message,
over a hundred microseconds of every control cycle. Here a write's messages come as columns
and go into the open chunk through ``map`` and ``zip``, no Python step a message; the chunk's
times, the statistics and the indexes are worked out once, when the chunk closes. The rare
records (header, schema, channel, metadata, chunk, indexes, summary) are written with the
library's own record classes.
"""

from __future__ import annotations

import struct
import zlib
from collections import Counter
from collections.abc import Sequence
from itertools import accumulate, chain, compress, repeat
from typing import BinaryIO

import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    McapRecord,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

MAGIC = b"\x89MCAP0\r\n"
# A message record's head: opcode, record length, channel id, sequence, log and publish time.
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")
_MESSAGE = int(Opcode.MESSAGE)
_MESSAGE_FIELDS_BYTES = 22  # the head after opcode and length
_MESSAGE_RECORD_BYTES = 9 + _MESSAGE_FIELDS_BYTES  # a message record beside its data


def _record(record: McapRecord) -> bytes:
    builder = RecordBuilder()
    record.write(builder)
    return builder.end()


class ChunkedWriter:
    """Writes an MCAP file to ``stream`` as ``mcap.writer.Writer`` does with zstd chunks of
    about ``chunk_size`` bytes and every index; the same methods, the same bytes (at the
    library's zstd level, 3; any level reads the same).

    Not thread-safe: the recorder calls it under its lock.
    """

    def __init__(self, stream: BinaryIO, *, chunk_size: int, zstd_level: int = 3) -> None:
        self._stream = stream
        self._chunk_size = chunk_size
        self._compress = zstandard.ZstdCompressor(level=zstd_level).compress
        self._parts: list[bytes] = []  # the open chunk's records
        self._size = 0  # their bytes
        # The open chunk's messages, a column each: channel, log time, offset in the chunk.
        self._channel_ids: list[int] = []
        self._log_times: list[int] = []
        self._offsets: list[int] = []
        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._message_counts: Counter[int] = Counter()  # channel -> messages in chunks
        self._start_ns: int | None = None
        self._end_ns = 0

    # -- the library's interface ---------------------------------------------------------

    def start(self, profile: str = "", library: str = "") -> None:
        self._stream.write(MAGIC + _record(Header(profile, library)))

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """A metadata record outside any chunk (the open chunk stays open)."""
        offset = self._stream.tell()
        record = _record(Metadata(name=name, metadata=data))
        self._stream.write(record)
        self._metadata_indexes.append(MetadataIndex(offset, len(record), name))

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema = Schema(id=len(self._schemas) + 1, name=name, encoding=encoding, data=data)
        self._schemas.append(schema)
        self._add_record(_record(schema))
        return schema.id

    def register_channel(
        self,
        topic: str,
        message_encoding: str,
        schema_id: int,
        metadata: dict[str, str] | None = None,
    ) -> int:
        channel = Channel(
            id=len(self._channels) + 1,
            topic=topic,
            message_encoding=message_encoding,
            schema_id=schema_id,
            metadata=metadata or {},
        )
        self._channels.append(channel)
        self._add_record(_record(channel))
        return channel.id

    def add_message(
        self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0
    ) -> None:
        self.add_messages((channel_id,), (sequence,), (log_time,), (publish_time,), (data,))

    def add_messages(
        self,
        channel_ids: Sequence[int],
        sequences: Sequence[int],
        log_times: Sequence[int],
        publish_times: Sequence[int],
        datas: Sequence[bytes],
    ) -> int:
        """The hot path: a write's messages as columns, into the open chunk in order, as
        ``add_message`` one at a time would put them; the bytes their records take."""
        sizes = map(_MESSAGE_RECORD_BYTES.__add__, map(len, datas))
        ends = list(accumulate(sizes, initial=self._size))  # the chunk's size before, after each
        if ends[-1] > self._chunk_size and len(datas) > 1:  # the chunk closes inside the batch
            columns = channel_ids, sequences, log_times, publish_times, datas
            return sum(
                self.add_messages(*zip(message, strict=True))  # columns of one
                for message in zip(*columns, strict=True)
            )
        lengths = map(_MESSAGE_FIELDS_BYTES.__add__, map(len, datas))
        heads = map(
            _MESSAGE_HEAD.pack,
            repeat(_MESSAGE),
            lengths,
            channel_ids,
            sequences,
            log_times,
            publish_times,
        )
        self._parts.extend(chain.from_iterable(zip(heads, datas, strict=True)))
        self._channel_ids.extend(channel_ids)
        self._log_times.extend(log_times)
        self._offsets.extend(ends)
        self._size = self._offsets.pop()  # the last end is no message's offset
        if self._size > self._chunk_size:
            self._close_chunk()
        return ends[-1] - ends[0]

    def flush(self) -> None:
        """Close the open chunk (if it holds a message) and hand the file's bytes to the OS."""
        self._close_chunk()
        self._stream.flush()

    def finish(self) -> None:
        """Close the chunk, end the data section, write the summary and the footer."""
        self._close_chunk()
        stream = self._stream
        stream.write(_record(DataEnd(0)))
        summary_start = stream.tell()
        summary = bytearray()
        offsets: list[SummaryOffset] = []

        def group(opcode: int, records: list[McapRecord]) -> None:
            start = len(summary)
            for record in records:
                summary.extend(_record(record))
            offsets.append(SummaryOffset(opcode, summary_start + start, len(summary) - start))

        group(Opcode.SCHEMA, list(self._schemas))
        group(Opcode.CHANNEL, list(self._channels))
        group(Opcode.STATISTICS, [self._statistics()])
        group(Opcode.CHUNK_INDEX, list(self._chunk_indexes))
        group(Opcode.ATTACHMENT_INDEX, [])
        group(Opcode.METADATA_INDEX, list(self._metadata_indexes))
        summary_offset_start = summary_start + len(summary)
        for offset in offsets:
            summary.extend(_record(offset))
        footer_start = struct.pack(
            "<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start, summary_offset_start
        )
        crc = zlib.crc32(footer_start, zlib.crc32(summary))
        stream.write(bytes(summary))
        stream.write(_record(Footer(summary_start, summary_offset_start, crc)))
        stream.write(MAGIC)

    # -- chunks ----------------------------------------------------------------------------

    def _add_record(self, record: bytes) -> None:
        self._parts.append(record)
        self._size += len(record)
        if self._size > self._chunk_size:
            self._close_chunk()

    def _close_chunk(self) -> None:
        channel_ids, log_times = self._channel_ids, self._log_times
        if not channel_ids:
            return  # no message: schemas and channels wait for the chunk of their first
        records = b"".join(self._parts)
        start_ns, end_ns = min(log_times), max(log_times)
        compressed = self._compress(records)
        chunk = _record(
            Chunk(
                compression="zstd",
                data=compressed,
                message_start_time=start_ns,
                message_end_time=end_ns,
                uncompressed_crc=zlib.crc32(records),
                uncompressed_size=len(records),
            )
        )
        stream = self._stream
        chunk_offset = stream.tell()
        stream.write(chunk)
        channels = list(dict.fromkeys(channel_ids))  # in the order of their first message
        index_records = list(map(self._message_index, channels))
        starts = accumulate(map(len, index_records), initial=chunk_offset + len(chunk))
        index_offsets = dict(zip(channels, starts, strict=False))  # starts: one more, the end
        indexes = b"".join(index_records)
        stream.write(indexes)
        self._message_counts.update(channel_ids)
        self._chunk_indexes.append(
            ChunkIndex(
                message_start_time=start_ns,
                message_end_time=end_ns,
                chunk_start_offset=chunk_offset,
                chunk_length=len(chunk),
                message_index_offsets=index_offsets,
                message_index_length=len(indexes),
                compression="zstd",
                compressed_size=len(compressed),
                uncompressed_size=len(records),
            )
        )
        self._start_ns = start_ns if self._start_ns is None else min(self._start_ns, start_ns)
        self._end_ns = max(self._end_ns, end_ns)
        self._parts = []
        self._size = 0
        self._channel_ids, self._log_times, self._offsets = [], [], []

    def _message_index(self, channel_id: int) -> bytes:
        """The Message Index record of ``channel_id`` in the open chunk: its messages' log
        times and offsets, in order (what ``mcap.records.MessageIndex`` writes, in one pack)."""
        mine = list(map(channel_id.__eq__, self._channel_ids))
        times, offsets = compress(self._log_times, mine), compress(self._offsets, mine)
        entries = list(chain.from_iterable(zip(times, offsets, strict=True)))
        body = 8 * len(entries)
        return struct.pack(
            f"<BQHI{len(entries)}Q", Opcode.MESSAGE_INDEX, 6 + body, channel_id, body, *entries
        )

    def _statistics(self) -> Statistics:
        return Statistics(
            message_count=sum(self._message_counts.values()),
            schema_count=len(self._schemas),
            channel_count=len(self._channels),
            attachment_count=0,
            metadata_count=len(self._metadata_indexes),
            chunk_count=len(self._chunk_indexes),
            message_start_time=self._start_ns or 0,
            message_end_time=self._end_ns,
            channel_message_counts=dict(self._message_counts),
        )
