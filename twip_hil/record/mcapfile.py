"""The log file being written: the MCAP writer on ``NAME.mcap.active`` (``logpath``), the
channels registered on first use, chunks closed and handed to the OS when the recorder says,
and the finish that renames the file into place.

Not thread-safe: the recorder calls it under its lock.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import sys
from collections.abc import Collection, Iterator
from operator import itemgetter
from pathlib import Path
from typing import Any

from twip_hil import __version__
from twip_hil.record.logerrors import LogPathError
from twip_hil.record.logpath import active_path_for, create_log_file, fsync_directory
from twip_hil.record.mcapwrite import ChunkedWriter
from twip_hil.record.metadata import RUN_METADATA
from twip_hil.record.schemas import schema_data, schema_for_topic

CHUNK_SIZE_BYTES = 16 * 1024
# A chunk closes inside a control cycle's exchange: at 16 KiB and zstd level 1 it takes 0.4 ms
# there (64 KiB at level 3: 1.3 ms), for a log a fifth larger (3.4 to 1, not 4.0, on a run's).
ZSTD_LEVEL = 1
CHANNELS_METADATA = "twip-hil.channels"  # channel id -> [topic, schema name, schema id]

Batch = list[tuple[str, bytes, int]]  # (topic, JSON, log_time ns): what one write logs
_topic = itemgetter(0)


class McapFile:
    """Writes ``Batch``es to a new log at ``path`` (None: the first free default name),
    which starts with the ``twip-hil.run`` ``record``. LogPathError when it cannot be created.

    Chunks close only when ``flush`` says (the writer's own size limit is never reached), so
    the recorder always knows which messages the OS has: ``unflushed`` counts the others.
    """

    def __init__(
        self,
        path: Path | None,
        record: dict[str, str],
        *,
        chunk_size_bytes: int = CHUNK_SIZE_BYTES,
        fsync: bool = False,
    ) -> None:
        self.path, self._file = create_log_file(path)
        self.active_path = active_path_for(self.path)
        try:
            self._writer = ChunkedWriter(self._file, chunk_size=sys.maxsize, zstd_level=ZSTD_LEVEL)
            self._writer.start(profile="", library=f"twip-hil/{__version__}")
            self._writer.add_metadata(RUN_METADATA, record)
            self._writer.flush()
        except OSError as exc:
            self.close()
            self.active_path.unlink(missing_ok=True)
            raise LogPathError(
                f"cannot write the log {self.active_path}: {exc.strerror or exc}"
            ) from None
        self._fsync = fsync
        self._chunk_size_bytes = chunk_size_bytes
        self._chunk_bytes = 0  # the bytes of the open chunk's message records
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._sequences: dict[str, Iterator[int]] = {}  # topic -> its sequence numbers
        self._log_topics: set[str] = set()  # topics found to be log topics
        self._unannounced = False  # channels registered since the last CHANNELS_METADATA
        self.unflushed = 0  # messages not yet handed to the OS
        self.lost = 0  # messages never handed to the OS, once writing failed
        self.failure: str | None = None  # why the file stopped being written, what it keeps

    def check(self, messages: Collection[tuple[str, Any]]) -> None:
        """ValueError for a (topic, message) whose topic is not a log topic, before anything
        is written. Safe from any thread: it only reads and grows a set."""
        if not self._log_topics.issuperset(map(_topic, messages)):
            self._check_each(messages)

    def _check_each(self, messages: Collection[tuple[str, Any]]) -> None:
        for topic, _ in messages:
            if topic not in self._log_topics:
                schema_for_topic(topic)
                self._log_topics.add(topic)

    def add(self, batch: Batch) -> None:
        """Each message into the open chunk, in order; a topic's first registers its channel."""
        if not batch:
            return
        topics, datas, times = zip(*batch, strict=True)
        channels = self._channels
        if not all(map(channels.__contains__, topics)):
            self._register_new(topics)
        sequences = list(map(next, map(self._sequences.__getitem__, topics)))
        self._chunk_bytes += self._writer.add_messages(
            list(map(channels.__getitem__, topics)), sequences, times, times, datas
        )
        self.unflushed += len(batch)

    @property
    def full(self) -> bool:
        """The open chunk has reached its size."""
        return self._chunk_bytes >= self._chunk_size_bytes

    def flush(self) -> None:
        """Close the open chunk and hand the file's bytes to the OS (and the disk: ``fsync``)."""
        if self._unannounced:
            self._announce_channels()
        self._writer.flush()
        if self._fsync:
            os.fsync(self._file.fileno())
        self.unflushed = 0
        self._chunk_bytes = 0

    def finish(self) -> None:
        """The summary section and footer, on the disk; then closed. OSError if any fails."""
        self._writer.finish()
        self._file.flush()
        os.fsync(self._file.fileno())
        self.unflushed = 0
        self.close()

    def close(self) -> None:
        """Close the file as it is; what it could not write is lost."""
        with contextlib.suppress(OSError):
            self._file.close()

    def publish(self) -> bool:
        """Rename the finished file to ``path``, durably; False (and ``failure`` says why)
        if it cannot be renamed."""
        try:
            os.replace(self.active_path, self.path)
        except OSError as error:
            gone = "" if self.path.parent.is_dir() else f" ({self.path.parent} was removed)"
            self.failure = f"the log could not be finished as {self.path}: {error.strerror}{gone}"
            return False
        fsync_directory(self.path.parent)
        return True

    def fail(self, error: OSError, kept_until_s: float, lost: int) -> None:
        """Stop for good after ``error``: what was not handed to the OS, and ``lost`` messages
        more, are lost; the file keeps the run up to ``kept_until_s``."""
        self.lost += self.unflushed + lost
        self.unflushed = 0
        self.failure = (
            f"the log could not be written ({error.strerror or error}): "
            f"{self.active_path.name} keeps at least the run up to t = {kept_until_s:.3f} s"
        )
        self.close()

    def _register_new(self, topics: tuple[str, ...]) -> None:
        """A channel for each of ``topics`` that has none, in the order of their first."""
        for topic in dict.fromkeys(topics):
            if topic not in self._channels:
                self._register(topic)

    def _register(self, topic: str) -> None:
        kind = schema_for_topic(topic)
        schema = self._schemas.get(kind)
        if schema is None:
            schema = self._schemas[kind] = self._writer.register_schema(
                kind, "jsonschema", schema_data(kind)
            )
        self._channels[topic] = self._writer.register_channel(topic, "json", schema)
        self._sequences[topic] = itertools.count(1)
        self._unannounced = True

    def _announce_channels(self) -> None:
        """A metadata record, outside any chunk, of every channel so far. The channel records
        live in the chunk that first used them: when that chunk of an unfinished log (no
        summary section to repeat them) is damaged, this still gives the later messages
        their topics."""
        channels = {
            str(channel): json.dumps([topic, kind, self._schemas[kind]])
            for topic, channel in self._channels.items()
            for kind in [schema_for_topic(topic)]
        }
        self._writer.add_metadata(CHANNELS_METADATA, channels)
        self._unannounced = False
