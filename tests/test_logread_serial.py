"""A port's serial chunks read back from its /serial messages: the topic-at-a-time path for
messages as the taps write them gives exactly what the message-at-a-time JSON path gives,
and any message it does not recognise sends the whole topic down that path."""

from __future__ import annotations

import base64
import json
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from twip_hil.record import logread
from twip_hil.record.logread import Log, ScanReport
from twip_hil.record.taps import decode_topic_chunks, encode_chunks

START_NS = 1_000_000_000


def line_log(messages: dict[str, list[tuple[int, int, bytes]]]) -> Log:
    return Log(
        path=Path("line.mcap"),
        report=ScanReport(size_bytes=0),
        metadata={},
        schema_names={},
        times={},
        raw=messages,
        start_ns=START_NS,
        end_ns=START_NS,
    )


def both_paths(messages, monkeypatch) -> tuple[tuple, tuple]:
    """(chunks, undecodable) read with the topic-at-a-time path allowed, and without it."""
    fast = line_log(messages)
    fast_result = (fast.serial("left"), fast.undecodable)
    with monkeypatch.context() as patch:
        patch.setattr(logread, "decode_topic_chunks", lambda messages: None)
        slow = line_log(messages)
        slow_result = (slow.serial("left"), slow.undecodable)
    return fast_result, slow_result


chunks = st.tuples(st.binary(min_size=1, max_size=12), st.integers(0, 10**7))


@st.composite
def tap_messages(draw):
    """Both directions of a line, as the recorder logs them: each message a batch of chunks,
    their places on the line interleaved."""
    seq, n = 0, 0
    messages: dict[str, list[tuple[int, int, bytes]]] = {
        "/serial/left/tx": [],
        "/serial/left/rx": [],
    }
    for _ in range(draw(st.integers(1, 6))):
        for direction in draw(st.permutations(["tx", "rx"])):
            batch = []
            for data, offset_ns in draw(st.lists(chunks, min_size=1, max_size=5)):
                batch.extend((data, (START_NS + offset_ns) / 1e9, seq))
                seq += draw(st.integers(1, 2))
            n += 1
            topic, body, t_ns = encode_chunks(0, 0.0, f"/serial/left/{direction}", batch)
            messages[topic].append((t_ns, n, body))
    return messages


MANGLES = [
    lambda b: b.replace(b'"chunk_bytes":[', b'"chunk_bytes":[0'),  # a leading zero
    lambda b: b.replace(b"],", b"], ", 1),  # JSON still, laid out otherwise
    lambda b: b.replace(b'"chunk_seq":[', b'"chunk_seq":[1,'),  # lists of unequal lengths
    lambda b: b.replace(b'"chunk_bytes":[', b'"chunk_bytes":[1,'),
    lambda b: b.replace(b'"chunk_offset_ns":[', b'"chunk_offset_ns":[-'),  # a negative offset
    lambda b: b.replace(b'"chunk_seq":[', b'"chunk_seq":[-'),  # a number no tap writes
    lambda b: b.replace(b'"data":"', b'"data":"A'),  # base64 cut wrong
    lambda b: b.replace(b'"data":"', b'"data":"===='),
    lambda b: b.replace(b",", b",,", 1),
    lambda b: b[:-1],  # cut short
    lambda b: b.replace(b'"chunk_bytes"', b'"chunk_sizes"'),
    lambda b: b.replace(b'"chunk_offset_ns":[', b'"chunk_offset_ns":[99999999999999999999'),
    lambda b: b.replace(b'"chunk_seq":[', b'"chunk_seq":[4611686018427387904'),  # 2^62
    lambda b: b.replace(b'"chunk_seq":[', b'"chunk_seq":[1.5,'),  # no integer
]


@given(tap_messages())
@settings(max_examples=60)
def test_tap_messages_read_the_same_either_way(messages):
    with pytest.MonkeyPatch.context() as monkeypatch:
        fast, slow = both_paths(messages, monkeypatch)
    assert fast == slow and fast[1] == 0
    assert decode_topic_chunks(messages["/serial/left/tx"]) is not None


@given(tap_messages(), st.data())
@settings(max_examples=200)
def test_a_mangled_tap_message_reads_the_same_either_way(messages, data):
    topic = data.draw(st.sampled_from(sorted(messages)))
    k = data.draw(st.integers(0, len(messages[topic]) - 1))
    t_ns, n, body = messages[topic][k]
    mangle = data.draw(st.sampled_from(MANGLES))
    messages[topic][k] = (t_ns, n, mangle(body))
    with pytest.MonkeyPatch.context() as monkeypatch:
        fast, slow = both_paths(messages, monkeypatch)
    assert fast == slow


@given(
    st.lists(st.tuples(st.binary(max_size=8), st.floats(-1e6, 1e6)), min_size=1, max_size=6),
    st.floats(-1e6, 1e6),
    st.integers(1, 2**62),
)
def test_a_tap_message_holds_each_chunk_s_time_as_the_log_rounds_it(chunks, anchor_s, anchor_ns):
    """Each chunk's time as ``Recorder.log_time_ns`` rounds it, less the first's."""
    flat = [value for i, (data, t) in enumerate(chunks) for value in (data, t, 7 + i)]
    topic, body, log_time = encode_chunks(anchor_ns, anchor_s, "/serial/left/tx", flat)
    ns = [round((t - anchor_s) * 1e9) for _, t in chunks]
    message = json.loads(body)
    assert topic == "/serial/left/tx" and log_time == max(1, anchor_ns + ns[0])
    assert message["chunk_offset_ns"] == [n - ns[0] for n in ns]
    assert message["chunk_bytes"] == [len(data) for data, _ in chunks]
    assert message["chunk_seq"] == list(range(7, 7 + len(chunks)))
    assert base64.b64decode(message["data"]) == b"".join(data for data, _ in chunks)


def test_a_message_whose_sizes_miss_its_data_is_undecodable():
    _, body, t_ns = encode_chunks(0, 0.0, "/serial/left/tx", [b"abc", 1.0, 0, b"de", 1.0, 1])
    body = body.replace(b'"chunk_bytes":[3,2]', b'"chunk_bytes":[3,3]')
    log = line_log({"/serial/left/tx": [(t_ns, 1, body)]})
    assert log.serial("left") == [] and log.undecodable == 1
    assert decode_topic_chunks([(t_ns, 1, body)]) is None


def test_a_topic_of_one_empty_batch_reads_the_same_either_way(monkeypatch):
    empty = b'{"data":"","chunk_bytes":[],"chunk_offset_ns":[],"chunk_seq":[]}'
    fast, slow = both_paths({"/serial/left/rx": [(START_NS, 1, empty)]}, monkeypatch)
    assert fast == slow == ([], 0)
