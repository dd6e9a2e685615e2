"""HostTransaction gives the same outcome for the same bytes however a line chunks them: a
chunk holding a whole response frame is parsed at once, pieces are gathered byte by byte,
and both must agree on every outcome, every byte the host sends back, and what is left over
(good answers, bad CRCs, NAKs, stray and missing bytes alike)."""

from __future__ import annotations

from itertools import pairwise

from hypothesis import given
from hypothesis import strategies as st

from protocols import epos
from protocols.epos import (
    HostTransaction,
    RawRequest,
    RawResponse,
    ReadObjectResponse,
    SendNMTService,
    WriteObjectResponse,
)

READ = epos.VELOCITY_ACTUAL.read(1)
WRITE = epos.CURRENT_SETTING.write(-500, 2)
RAW = RawRequest(0x14, b"\x00\x00")  # SegmentRead
NMT = SendNMTService(0, epos.NmtCommand.RESET_NODE)
TIMEOUT_S = 0.5


def bad_crc(frame: bytes) -> bytes:
    return frame[:-1] + bytes((frame[-1] ^ 0x01,))


def responses(request: epos.Request) -> st.SearchStrategy[bytes]:
    """Response frames to ``request``: fitting ones, ones that do not fit it, bad CRCs."""
    fitting = {
        READ: st.builds(
            ReadObjectResponse, st.integers(0, 2**32 - 1), st.binary(min_size=4, max_size=4)
        ),
        WRITE: st.builds(WriteObjectResponse, st.integers(0, 2**32 - 1)),
        RAW: st.builds(
            RawResponse,
            st.integers(0, 2**32 - 1),
            st.integers(0, 8).map(lambda words: bytes(2 * words)),
        ),
    }.get(request)
    frames = st.builds(
        epos.encode_frame, st.just(0), st.integers(1, 12).map(lambda w: bytes(2 * w))
    )
    if fitting is not None:
        frames = st.one_of(fitting.map(lambda r: r.encode()), frames)
    return st.one_of(frames, frames.map(bad_crc))


@st.composite
def device_streams(draw: st.DrawFn) -> tuple[epos.Request, bool, bytes]:
    """(request, pipelined, what the device sends): the handshake's answers, perhaps cut
    short (a timeout), a byte wrong (NAK or stray), or followed by stray bytes."""
    request = draw(st.sampled_from([READ, WRITE, RAW, NMT]))
    stream = b"OO"
    if request.expects_response:
        stream += draw(responses(request))
    cut = draw(st.integers(0, len(stream)))
    if draw(st.booleans()):
        stream = stream[:cut]
    elif draw(st.booleans()):
        stream = stream[:cut] + draw(st.sampled_from([b"F", b"X", b"\x07", b"\x00"])) + stream[cut:]
    stream += draw(st.binary(max_size=6))
    return request, draw(st.booleans()), stream


def chunked(stream: bytes, cuts: list[int]) -> list[bytes]:
    points = sorted({min(c, len(stream)) for c in cuts} | {0, len(stream)})
    return [stream[a:b] for a, b in pairwise(points)]


def run(request: epos.Request, pipelined: bool, chunks: list[bytes]) -> tuple[object, ...]:
    """Feed the chunks one read each at time 0, then the deadline's empty read; all of what
    the host did: its outcome, the bytes it sent, what it left, its last step."""
    host = HostTransaction(request, timeout_s=TIMEOUT_S, pipelined=pipelined)
    sent = host.start(0.0)
    for chunk in chunks:
        sent += host.receive_data(chunk, 0.0)
    step = host.step
    sent += host.receive_data(b"", TIMEOUT_S)
    return host.outcome, sent, host.unused, step


@given(device_streams(), st.lists(st.integers(0, 40), max_size=8))
def test_any_chunking_gives_the_byte_by_byte_outcome(
    case: tuple[epos.Request, bool, bytes], cuts: list[int]
) -> None:
    request, pipelined, stream = case
    byte_by_byte = run(request, pipelined, [stream[i : i + 1] for i in range(len(stream))])
    assert run(request, pipelined, chunked(stream, cuts)) == byte_by_byte
    assert run(request, pipelined, [stream]) == byte_by_byte


def test_a_whole_answer_in_one_chunk_is_the_response() -> None:
    response = ReadObjectResponse(0, epos.DataType.INTEGER32.encode(-1234))
    outcome, sent, unused, _ = run(READ, True, [b"OO" + response.encode() + b"xy"])
    assert outcome == response
    assert sent == READ.encode() + b"OO"
    assert unused == b"xy"


def test_a_whole_frame_with_a_bad_crc_in_one_chunk_is_refused() -> None:
    frame = bad_crc(WriteObjectResponse(0).encode())
    outcome, sent, _, _ = run(WRITE, False, [b"O", b"O", frame])
    assert isinstance(outcome, epos.BadResponseCrc) and not outcome.frame.crc_ok
    assert outcome.frame == epos.parse_frame(frame)
    assert sent.endswith(b"OF")
