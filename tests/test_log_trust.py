"""A damaged log read honestly: a summary section is believed only once it passes its checks,
nothing after the data section is read as data, and every record the summary indexes but the
file lacks is reported by replay and recover.

Each damage is one bit flipped in a small log the project's recorder wrote; the records are
found by parsing the file, never at hard-coded offsets.
"""

import json
import struct
from pathlib import Path

import pytest
from conftest import twip_hil_cli
from mcap.opcode import Opcode
from mcap.writer import Writer

from twip_hil.clock import SimClock
from twip_hil.record.logread import read_log
from twip_hil.record.metadata import RUN_METADATA, RunMetadata
from twip_hil.record.recorder import Recorder
from twip_hil.record.recover import RECOVERY_METADATA
from twip_hil.record.summarysection import read_record

FOOTER_AT = -8 - 29  # the footer record: before the closing magic
CYCLES = 30


def small_log(path: Path) -> Path:
    """30 /loop cycles in six chunks, with the run metadata, as the recorder writes them."""
    clock = SimClock()
    with Recorder(path, clock, RunMetadata(rate_hz=100.0), chunk_size_bytes=512) as rec:
        for k in range(CYCLES):
            clock.sleep_until(k * 0.01)
            rec.write("/loop", {"cycle": k, "period_us": 1e4, "compute_us": 1.0,
                                "io_us": 1.0, "overrun": False, "missed": 0})  # fmt: skip
    return path


@pytest.fixture(scope="module")
def good(tmp_path_factory) -> bytes:
    return small_log(tmp_path_factory.mktemp("good") / "good.mcap").read_bytes()


def footer(data: bytes) -> tuple[int, int]:
    """(summary_start, summary_offset_start) from the footer."""
    return struct.unpack_from("<QQ", data, len(data) + FOOTER_AT + 9)


def records(data: bytes, start: int, end: int) -> list[tuple[int, int, bytes]]:
    """(offset, opcode, body) of each record framed from ``start`` to ``end``."""
    out, pos = [], start
    while pos < end:
        opcode, length = struct.unpack_from("<BQ", data, pos)
        out.append((pos, opcode, data[pos + 9 : pos + 9 + length]))
        pos += 9 + length
    return out


def summary_records(data: bytes) -> list[tuple[int, int, bytes]]:
    return records(data, footer(data)[0], len(data) + FOOTER_AT)


def data_records(data: bytes) -> list[tuple[int, int, bytes]]:
    return records(data, 8, footer(data)[0])


def first(found: list[tuple[int, int, bytes]], opcode: int) -> tuple[int, bytes]:
    return next((at, body) for at, op, body in found if op == opcode)


def flipped(data: bytes, at: int, bit: int) -> bytearray:
    out = bytearray(data)
    out[at] ^= 1 << bit
    return out


def without_crc(data: bytes | bytearray) -> bytearray:
    """As a writer that computes no summary CRC leaves it (0: not available): only the
    summary's own checks stand between a damaged summary and the reader."""
    out = bytearray(data)
    crc_at = len(out) + FOOTER_AT + 25
    out[crc_at : crc_at + 4] = bytes(4)
    return out


def replayed(path: Path, capsys) -> tuple[int, dict, str, int, str]:
    """(replay --json's exit, its summary, its stderr, replay's exit, its text)."""
    code = twip_hil_cli("replay", path, "--json")
    out = capsys.readouterr()
    summary = json.loads(out.out) if code == 0 else {}
    text_code = twip_hil_cli("replay", path)
    text = capsys.readouterr()
    assert text.err == out.err
    return code, summary, out.err, text_code, text.out


def recovered(path: Path, capsys) -> tuple[int, str, str]:
    code = twip_hil_cli("recover", path)
    out = capsys.readouterr()
    return code, out.out, out.err


def write(tmp_path: Path, data: bytes | bytearray, name: str = "damaged.mcap") -> Path:
    path = tmp_path / name
    path.write_bytes(bytes(data))
    return path


# -- the three flips -------------------------------------------------------------------


def test_a_summary_channel_turned_message_invents_no_message(good, tmp_path, capsys):
    at, _ = first(summary_records(good), Opcode.CHANNEL)
    path = write(tmp_path, flipped(good, at, 0))  # channel 0x04 -> message 0x05
    assert path.read_bytes()[at] == Opcode.MESSAGE
    code, summary, err, text_code, text = replayed(path, capsys)
    assert (code, text_code) == (0, 0)
    assert summary["channels"] == {"/loop": CYCLES} and summary["cycles"] == CYCLES
    assert "summary section not used (its CRC does not match, no message lost)" in err
    assert f"{CYCLES} messages" in err and "missing" not in err
    assert "salvaged, see the note on stderr" in text and f"{CYCLES} on 1 channels" in text

    code, out, err = recovered(path, capsys)
    assert code == 0 and f"recovered {CYCLES} messages" in out and "(nothing lost)" in out
    assert read_log(tmp_path / "damaged.recovered.mcap").counts == {"/loop": CYCLES}


def test_without_a_crc_a_message_in_the_summary_section_is_refused(good, tmp_path, capsys):
    at, _ = first(summary_records(good), Opcode.CHANNEL)
    path = write(tmp_path, without_crc(flipped(good, at, 0)))
    code, summary, err, _, _ = replayed(path, capsys)
    assert code == 0 and summary["channels"] == {"/loop": CYCLES}
    assert f"summary section not used (a message record at byte {at}, no message lost)" in err
    code, out, _ = recovered(path, capsys)
    assert code == 0 and f"recovered {CYCLES} messages" in out


def run_metadata_at(data: bytes) -> int:
    return next(
        at
        for at, op, body in data_records(data)
        if op == Opcode.METADATA and read_record(op, body).name == RUN_METADATA
    )


@pytest.mark.parametrize("bit", [0, 7])  # 0x0c -> a metadata index 0x0d, or private 0x8c
def test_a_lost_run_metadata_record_is_reported(good, tmp_path, capsys, bit):
    at = run_metadata_at(good)
    path = write(tmp_path, flipped(good, at, bit))
    code, summary, err, text_code, text = replayed(path, capsys)
    assert (code, text_code) == (0, 0)
    assert summary["target_rate_hz"] is None and summary["channels"] == {"/loop": CYCLES}
    note = f"the {RUN_METADATA} metadata record at byte {at} that the summary indexes is missing"
    assert note in err and err.count("\n") == 1
    assert "clock ?, controller ?" in text and "salvaged, see the note on stderr" in text

    code, out, err = recovered(path, capsys)
    assert code == 3 and "(records were dropped)" in out and note in err
    log = read_log(tmp_path / "damaged.recovered.mcap")
    assert RUN_METADATA not in log.metadata and log.counts == {"/loop": CYCLES}
    assert log.metadata[RECOVERY_METADATA]["records_dropped"] == "true"


@pytest.mark.parametrize("crc", ["kept", "zeroed"])
def test_a_flipped_statistics_count_is_not_believed(good, tmp_path, capsys, crc):
    at, body = first(summary_records(good), Opcode.STATISTICS)
    assert struct.unpack_from("<Q", body)[0] == CYCLES  # message_count comes first
    damaged = flipped(good, at + 9 + 3, 7)  # + 2**31 messages
    path = write(tmp_path, damaged if crc == "kept" else without_crc(damaged))
    code, summary, err, _, _ = replayed(path, capsys)
    assert code == 0 and summary["channels"] == {"/loop": CYCLES}
    why = {
        "kept": "its CRC does not match",
        "zeroed": f"the statistics count {CYCLES + 2**31} messages, their channels {CYCLES}",
    }[crc]
    assert f"summary section not used ({why}, no message lost)" in err
    assert "missing" not in err
    code, out, _ = recovered(path, capsys)
    assert code == 0 and "(nothing lost)" in out


@pytest.mark.parametrize("bit", [0, 4, 7])  # 0x0f -> an attachment index, invalid, private
def test_a_damaged_data_end_before_a_checked_summary_loses_nothing(good, tmp_path, capsys, bit):
    at, _ = first(data_records(good), Opcode.DATA_END)
    path = write(tmp_path, flipped(good, at, bit))
    code, summary, err, _, text = replayed(path, capsys)
    assert code == 0 and summary["channels"] == {"/loop": CYCLES}
    assert err == "" and "finished)" in text
    code, out, _ = recovered(path, capsys)
    assert code == 0 and "(nothing lost)" in out


# -- the summary's other checks ----------------------------------------------------------------


def test_a_summary_offset_pointing_at_other_records_is_refused(good, tmp_path, capsys):
    _, offsets_start = footer(good)
    offsets = records(good, offsets_start, len(good) + FOOTER_AT)
    at = next(at for at, op, body in offsets if body[0] == Opcode.CHANNEL)
    path = write(tmp_path, without_crc(flipped(good, at + 9, 0)))  # names messages
    code, _, err, _, _ = replayed(path, capsys)
    assert code == 0
    assert "summary section not used (the summary offset of the message records points at " in err
    assert recovered(path, capsys)[0] == 0


# -- the summary's index against the data section ---------------------------------------------


@pytest.mark.parametrize("bit", [0, 2, 7])  # 0x06 -> message index, footer, private 0x86
def test_a_chunk_whose_opcode_flipped_is_reported_from_the_index(good, tmp_path, capsys, bit):
    chunks = [at for at, op, _ in data_records(good) if op == Opcode.CHUNK]
    at = chunks[2]
    path = write(tmp_path, flipped(good, at, bit))
    code, summary, err, _, _ = replayed(path, capsys)
    assert code == 0 and 0 < summary["channels"]["/loop"] < CYCLES
    lost = CYCLES - summary["channels"]["/loop"]
    assert "a damaged chunk skipped (" in err and f"{lost} of {CYCLES} messages missing" in err
    assert "out of place" not in err  # the chunk the index names says it
    code, out, err = recovered(path, capsys)
    assert code == 3 and "(records were dropped)" in out and "a damaged chunk skipped" in err
    assert read_log(tmp_path / "damaged.recovered.mcap").counts == summary["channels"]


def test_a_damaged_chunk_crc_is_still_caught(good, tmp_path, capsys):
    at, body = first(data_records(good), Opcode.CHUNK)
    path = write(tmp_path, flipped(good, at + 9 + len(body) - 3, 4))  # inside its records
    code, summary, err, _, _ = replayed(path, capsys)
    assert code == 0 and summary["channels"]["/loop"] < CYCLES and "a damaged chunk" in err
    assert recovered(path, capsys)[0] == 3


def test_a_lost_attachment_is_reported(tmp_path, capsys):
    """The recorder writes no attachments: this log comes from the mcap library's writer."""
    path = tmp_path / "attached.mcap"
    with path.open("wb") as fh:
        writer = Writer(fh)
        writer.start()
        writer.add_metadata(RUN_METADATA, {"rate_hz": "100"})
        writer.add_attachment(1, 2, "notes.txt", "text/plain", b"a note")
        channel = writer.register_channel("/loop", "json", 0)
        for k in range(CYCLES):
            writer.add_message(channel, k * 10**7, json.dumps({"cycle": k}).encode(), k * 10**7)
        writer.finish()
    data = path.read_bytes()
    at, _ = first(data_records(data), Opcode.ATTACHMENT)
    damaged = write(tmp_path, flipped(data, at, 7))  # private 0x89: skipped, as the spec says
    code, summary, err, _, _ = replayed(damaged, capsys)
    assert code == 0 and summary["channels"] == {"/loop": CYCLES}
    note = f"the notes.txt attachment at byte {at} that the summary indexes is missing"
    assert note in err
    code, out, err = recovered(damaged, capsys)
    assert code == 3 and "(records were dropped)" in out and note in err


# -- every byte of the summary section --------------------------------------------------------


def test_no_flip_in_the_summary_section_invents_messages_or_hides_a_loss(good, tmp_path, capsys):
    """One bit of each byte of the summary, summary offset and footer fields in turn, on a
    log without its CRC (so the summary's own checks are what stands): replay never reports
    more messages than the log holds, recover's "nothing lost" always has every message and
    metadata record, and neither raises. The schema's JSON text is left out: it is text to
    both, and a third of the section."""
    base = without_crc(good)
    original = read_log(write(tmp_path, base, "base.mcap"))
    schema_at, schema = first(summary_records(good), Opcode.SCHEMA)
    name_bytes = struct.unpack_from("<I", schema, 2)[0]  # after the id
    encoding_bytes = struct.unpack_from("<I", schema, 6 + name_bytes)[0]
    text_from = schema_at + 9 + 6 + name_bytes + 4 + encoding_bytes + 4  # the data's first
    text_to = schema_at + 9 + len(schema)
    summary_start, _ = footer(good)
    places = [at for at in range(summary_start, len(good) - 8) if not text_from <= at < text_to]
    assert len(places) > 500
    codes = set()
    for at in places:
        path = write(tmp_path, flipped(base, at, at % 8))
        code = twip_hil_cli("replay", path, "--json")
        out = capsys.readouterr()
        assert code == 0, (at, out.err)
        assert json.loads(out.out)["channels"].get("/loop", 0) <= CYCLES, (at, out.err)
        recovery = tmp_path / "damaged.recovered.mcap"
        recovery.unlink(missing_ok=True)
        code = twip_hil_cli("recover", path)
        out = capsys.readouterr()
        codes.add(code)
        assert code in (0, 3), (at, out.err)
        if "(nothing lost)" in out.out:
            log = read_log(recovery)
            assert log.counts == original.counts, (at, out.err)
            assert set(log.metadata) == set(original.metadata) | {RECOVERY_METADATA}, at
    assert codes == {0, 3}
