"""The lean MCAP writer writes the file the mcap library's writer writes, byte for byte."""

import io
import random

import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from twip_hil.record.mcapwrite import ChunkedWriter


def _write(writer, seed: int, *, batched: bool = False) -> None:
    """Random messages on channels registered along the way, the odd flush between them;
    ``batched``: given to ``add_messages`` in batches of random sizes (the writer's own
    interface, not the library's)."""
    rng = random.Random(seed)
    writer.start(profile="", library="twip-hil/test")
    writer.add_metadata("twip-hil.run", {"clock": "sim", "rate_hz": "100.0"})
    schemas = [writer.register_schema(f"s{i}", "jsonschema", b'{"type":"object"}') for i in (1, 2)]
    channels = []
    cuts = random.Random(seed + 1000)  # where the batches end: the messages are the same
    for i in range(5):
        channels.append(writer.register_channel(f"/t{i}", "json", schemas[i % 2]))
        items = []
        for _ in range(rng.randrange(0, 300)):
            channel = rng.choice(channels)
            ns = 1_700_000_000_000_000_000 + rng.randrange(10**9)  # out of order too
            data = bytes(rng.randrange(256) for _ in range(rng.randrange(0, 200)))
            items.append((channel, rng.randrange(2**32), ns, ns + rng.randrange(9), data))
            if rng.random() < 0.01:
                items.append(None)  # a flush
        for batch in _batches(items, cuts if batched else None):
            if batch is None:
                writer.flush()
            elif batched:
                writer.add_messages(*zip(*batch, strict=True))
            else:
                [(channel, sequence, log_time, publish_time, data)] = batch
                writer.add_message(channel, log_time, data, publish_time, sequence)
    writer.finish()


def _batches(items, cuts):
    """``items`` (messages, and None for a flush) as lists of messages and Nones; lists of
    one message without ``cuts``, else cut where it says."""
    batch = []
    for item in items:
        if item is None:
            yield from [batch, None] if batch else [None]
            batch = []
            continue
        batch.append(item)
        if cuts is None or cuts.random() < 0.15:
            yield batch
            batch = []
    if batch:
        yield batch


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("chunk_size", [256, 4096, 1 << 20])
def test_the_same_bytes_as_the_mcap_library(seed, chunk_size):
    ours, theirs = io.BytesIO(), io.BytesIO()
    _write(ChunkedWriter(ours, chunk_size=chunk_size), seed)
    _write(Writer(theirs, chunk_size=chunk_size, compression=CompressionType.ZSTD), seed)
    assert ours.getvalue() == theirs.getvalue()


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("chunk_size", [0, 256, 4096, 1 << 20])
def test_messages_added_in_batches_are_the_library_s_bytes_too(seed, chunk_size):
    """A batch that takes the chunk past its size closes it after that message, as the
    library does, and goes on in the next: the split is the writer's, not its caller's."""
    ours, theirs = io.BytesIO(), io.BytesIO()
    _write(ChunkedWriter(ours, chunk_size=chunk_size), seed, batched=True)
    _write(Writer(theirs, chunk_size=chunk_size, compression=CompressionType.ZSTD), seed)
    assert ours.getvalue() == theirs.getvalue()


def test_the_mcap_reader_reads_every_message_through_the_summary():
    out = io.BytesIO()
    writer = ChunkedWriter(out, chunk_size=512)
    writer.start()
    schema = writer.register_schema("x", "jsonschema", b"{}")
    channel = writer.register_channel("/x", "json", schema)
    for i in range(100):
        writer.add_message(channel, 1000 + i, b'{"i":%d}' % i, 1000 + i, i)
    writer.finish()
    out.seek(0)
    reader = make_reader(out)
    summary = reader.get_summary()
    assert summary is not None and summary.statistics.message_count == 100
    assert len(summary.chunk_indexes) > 1
    got = [m.data for _, _, m in reader.iter_messages(log_time_order=True)]
    assert got == [b'{"i":%d}' % i for i in range(100)]
