"""Replay-log format: round trip, truncation at every cut, damage, fuzzing."""

from __future__ import annotations

import contextlib

import pytest
from facestream.protocol.errors import CorruptReason, LocalProtocolError, RemoteProtocolError
from facestream.protocol.replay_log import (
    RECORD_SYNC,
    CorruptRecord,
    LogDecoder,
    LogEnd,
    LogHeader,
    LogRecord,
    encode_header,
    encode_record,
)
from hypothesis import given, settings
from hypothesis import strategies as st
from replay_log_helpers import ends_of, read, read_every_cut

HEADER = LogHeader(
    layout_name="face57",
    rate_hz=120.0,
    source="c3d:data/synth/b",
    framing="serial",
    start_unix_ns=1_700_000_000_123_456_789,
    model_id="m1",
    layout_csv="id,name,region,x_mm,y_mm,z_mm\n1,A,r,0,0,0\n",
    extra={"marker_ids": [1]},
)
RECORDS = [LogRecord(i * 8333, bytes([i % 251 + 1]) * (i % 40)) for i in range(60)]
HEAD_BYTES = encode_header(HEADER)
LOG = HEAD_BYTES + b"".join(encode_record(r) for r in RECORDS)


def records_of(events: list) -> list[LogRecord]:
    return [e for e in events if isinstance(e, LogRecord)]


@pytest.mark.parametrize("chunk", [1, 7, 100, 1 << 16])
def test_round_trip(chunk: int) -> None:
    events, end = read(LOG, chunk)
    assert events[0] == HEADER
    assert records_of(events) == RECORDS
    assert end == LogEnd(False, 0, len(LOG), "complete")


def test_header_fields() -> None:
    assert HEADER.start_time_utc == "2023-11-14T22:13:20.123456Z"
    assert HEADER.layout_sha256 is not None and len(HEADER.layout_sha256) == 64
    assert HEADER.to_json_dict()["marker_ids"] == [1]


def test_truncated_log_recovers_every_complete_record() -> None:
    ends = ends_of(HEAD_BYTES, (encode_record(r) for r in RECORDS))
    for cut, events, end, complete in read_every_cut(LOG, ends, 3):
        assert records_of(events) == RECORDS[:complete], cut
        if end.truncated:
            assert end.offset == ends[complete] and end.trailing_bytes == cut - ends[complete]


def test_damaged_record_is_skipped_and_reported() -> None:
    data = bytearray(LOG)
    offset = len(HEAD_BYTES) + 30 * 20 + sum(len(r.payload) for r in RECORDS[:30]) + 17
    data[offset] ^= 0x40
    for chunk in (5, 1 << 16):
        events, end = read(bytes(data), chunk)
        corrupt = [e for e in events if isinstance(e, CorruptRecord)]
        assert len(corrupt) == 1 and corrupt[0].reason is CorruptReason.CRC
        assert records_of(events) == RECORDS[:30] + RECORDS[31:]
        assert not end.truncated


def test_damaged_length_field() -> None:
    data = bytearray(LOG)
    start = len(HEAD_BYTES) + 10 * 20 + sum(len(r.payload) for r in RECORDS[:10])
    assert data[start : start + 4] == RECORD_SYNC
    data[start + 6] = 0xFF  # length becomes > 64 KiB
    events, _ = read(bytes(data))
    corrupt = [e for e in events if isinstance(e, CorruptRecord)]
    assert [c.reason for c in corrupt] == [CorruptReason.LENGTH]
    assert records_of(events) == RECORDS[:10] + RECORDS[11:]


def test_length_pointing_past_the_end_but_more_records_follow() -> None:
    data = bytearray(LOG)
    start = len(HEAD_BYTES) + 50 * 20 + sum(len(r.payload) for r in RECORDS[:50])
    data[start + 5] = 0xF0  # about 61 KiB: waits for bytes that never come
    events, end = read(bytes(data))
    assert records_of(events) == RECORDS[:50] + RECORDS[51:]
    assert not end.truncated


def test_garbage_between_records() -> None:
    data = HEAD_BYTES + encode_record(RECORDS[0]) + b"junk!" + encode_record(RECORDS[1])
    events, _ = read(data, 3)
    assert records_of(events) == RECORDS[:2]
    corrupt = [e for e in events if isinstance(e, CorruptRecord)]
    assert len(corrupt) == 1 and corrupt[0].reason is CorruptReason.SYNC
    assert corrupt[0].skipped_bytes == 5 and corrupt[0].offset == len(HEAD_BYTES) + 20


@pytest.mark.parametrize(
    ("data", "reason", "match"),
    [
        (b"PK\x03\x04 not a log at all", CorruptReason.SYNC, "not a facestream replay log"),
        (HEAD_BYTES[:8] + b"\x03" + HEAD_BYTES[9:], CorruptReason.VERSION, "version 3"),
        (HEAD_BYTES[:-1] + b"\x00", CorruptReason.CRC, "header CRC mismatch"),
        (HEAD_BYTES[:20], CorruptReason.LENGTH, "file ends inside the log header"),
        (b"", CorruptReason.LENGTH, "file ends inside the log header"),
    ],
)
def test_bad_header_raises(data: bytes, reason: CorruptReason, match: str) -> None:
    with pytest.raises(RemoteProtocolError, match=match) as info:
        read(data)
    assert info.value.reason is reason


def test_local_errors() -> None:
    with pytest.raises(LocalProtocolError, match="framing 'tcp' is not one of"):
        LogHeader(layout_name="x", rate_hz=1.0, source="", framing="tcp", start_unix_ns=0)
    with pytest.raises(LocalProtocolError, match="rate_hz must be a positive number"):
        LogHeader(layout_name="x", rate_hz=0.0, source="", framing="udp", start_unix_ns=0)
    with pytest.raises(LocalProtocolError, match="exceeds 65536"):
        LogRecord(0, b"x" * 70_000)
    with pytest.raises(LocalProtocolError, match="outside u64"):
        LogRecord(-1, b"")
    dec = LogDecoder()
    dec.feed(HEAD_BYTES)
    dec.close()
    with pytest.raises(LocalProtocolError, match=r"feed\(\) after close\(\)"):
        dec.feed(b"x")


@settings(max_examples=150, deadline=None)
@given(st.binary(max_size=600), st.integers(1, 64))
def test_fuzzed_tail_never_raises(tail: bytes, chunk: int) -> None:
    events, end = read(HEAD_BYTES + tail, chunk)
    assert events[0] == HEADER
    assert isinstance(end, LogEnd)


@settings(max_examples=100, deadline=None)
@given(st.lists(st.tuples(st.integers(0, len(LOG) - 1), st.integers(1, 255)), max_size=6))
def test_fuzzed_log_yields_only_original_records(flips: list[tuple[int, int]]) -> None:
    data = bytearray(LOG)
    for pos, value in flips:
        data[max(pos, len(HEAD_BYTES))] ^= value
    events, _ = read(bytes(data), 50)
    for r in records_of(events):
        assert r in RECORDS
    assert len(records_of(events)) >= len(RECORDS) - 2 * len(flips)


@settings(max_examples=100, deadline=None)
@given(st.binary(max_size=300))
def test_random_files_raise_only_remote_errors(data: bytes) -> None:
    with contextlib.suppress(RemoteProtocolError):
        read(data, 17)
