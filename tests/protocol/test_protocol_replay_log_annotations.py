"""Replay-log version 2: annotation records between the records (docs/protocol.md 2.1)."""

from __future__ import annotations

import dataclasses
import struct
import zlib

import pytest
from facestream.protocol.errors import CorruptReason, LocalProtocolError
from facestream.protocol.replay_log import (
    ANNOTATION_SYNC,
    CorruptRecord,
    LogAnnotation,
    LogHeader,
    LogRecord,
    decode_header,
    encode_annotation,
    encode_header,
    encode_record,
)
from hypothesis import given, settings
from hypothesis import strategies as st
from protocol_spec_vectors import load_vectors
from replay_log_helpers import ends_of, read, read_every_cut

LOGS = load_vectors("log-vector")
HEADER = LogHeader(
    layout_name="face57",
    rate_hz=120.0,
    source="udp://127.0.0.1:9100",
    framing="udp",
    start_unix_ns=1_700_000_000_000_000_000,
    format_version=2,
)
EVENTS: list[LogRecord | LogAnnotation] = []
for i in range(40):
    EVENTS.append(LogRecord(i * 8333, bytes([i % 251 + 1]) * (i % 30)))
    if i % 7 == 3:
        EVENTS.append(LogAnnotation(i * 8333 + 100, f"trial {i // 7} – Übung"))
HEAD_BYTES = encode_header(HEADER)


def _encode(ev: LogRecord | LogAnnotation) -> bytes:
    return encode_annotation(ev) if isinstance(ev, LogAnnotation) else encode_record(ev)


LOG = HEAD_BYTES + b"".join(_encode(e) for e in EVENTS)


@pytest.mark.parametrize("chunk", [1, 5, 97, 1 << 16])
def test_records_and_annotations_round_trip_in_file_order(chunk: int) -> None:
    events, end = read(LOG, chunk)
    assert events[0] == HEADER and events[0].format_version == 2
    assert events[1:] == EVENTS
    assert not end.truncated


def test_a_cut_at_any_byte_recovers_everything_before_it() -> None:
    ends = ends_of(HEAD_BYTES, (_encode(ev) for ev in EVENTS))
    for cut, events, _, complete in read_every_cut(LOG, ends, 5):
        assert events[1:] == EVENTS[:complete], cut


def test_a_damaged_annotation_costs_only_itself() -> None:
    i = next(j for j, e in enumerate(EVENTS) if isinstance(e, LogAnnotation))
    offset = len(HEAD_BYTES) + sum(len(_encode(e)) for e in EVENTS[:i])
    data = bytearray(LOG)
    data[offset + 17] ^= 0xFF  # a byte of the text: the CRC fails
    events, _ = read(bytes(data))
    corrupt = [e for e in events if isinstance(e, CorruptRecord)]
    assert len(corrupt) == 1 and corrupt[0].reason is CorruptReason.CRC
    assert corrupt[0].offset == offset and "annotation CRC mismatch" in corrupt[0].detail
    assert [e for e in events[1:] if not isinstance(e, CorruptRecord)] == (
        EVENTS[:i] + EVENTS[i + 1 :]
    )


def test_resynchronising_finds_an_annotation_after_garbage() -> None:
    annotation = LogAnnotation(5, "start")
    data = HEAD_BYTES + b"\x00garbage" + encode_annotation(annotation) + encode_record(6, b"x")
    events, _ = read(data, 3)
    assert isinstance(events[1], CorruptRecord) and events[1].skipped_bytes == 8
    assert events[2:] == [annotation, LogRecord(6, b"x")]


def test_a_version_1_log_has_no_annotations() -> None:
    v1 = dataclasses.replace(HEADER, format_version=1)
    data = encode_header(v1) + encode_annotation(LogAnnotation(1, "x")) + encode_record(2, b"y")
    events, _ = read(data)
    assert decode_header(data)[0].format_version == 1
    assert isinstance(events[1], CorruptRecord)  # the annotation sync is nothing in version 1
    assert events[2:] == [LogRecord(2, b"y")]


def test_bad_annotation_text_is_rejected_as_damage() -> None:
    body = b"\xff\xfe"
    head = ANNOTATION_SYNC + struct.pack("<IQ", len(body), 7) + body
    data = HEAD_BYTES + head + struct.pack("<I", zlib.crc32(head)) + encode_record(8, b"z")
    events, _ = read(data)
    assert isinstance(events[1], CorruptRecord) and events[1].reason is CorruptReason.FORMAT
    assert events[2:] == [LogRecord(8, b"z")]


def test_annotation_fields_are_checked_by_the_caller() -> None:
    with pytest.raises(LocalProtocolError, match="exceeds 4096"):
        LogAnnotation(0, "x" * 4097)
    with pytest.raises(LocalProtocolError, match="without NUL"):
        LogAnnotation(0, "a\x00b")
    with pytest.raises(LocalProtocolError, match="outside u64"):
        LogAnnotation(-1, "a")
    with pytest.raises(LocalProtocolError, match="format_version must be one of"):
        dataclasses.replace(HEADER, format_version=3)


def test_the_spec_vectors() -> None:
    # The version 1 vector's header (its fields are checked in test_protocol_vectors), at 2.
    v1 = decode_header(bytes.fromhex(LOGS["header"]["bytes"]))[0]
    assert v1.format_version == 1
    v2 = dataclasses.replace(v1, format_version=2)
    assert encode_header(v2).hex() == LOGS["header-v2"]["bytes"]
    vec = LOGS["annotation"]
    annotation = LogAnnotation(int(vec["time_us"]), vec["text"])
    assert encode_annotation(annotation).hex() == vec["bytes"]
    events, end = read(bytes.fromhex(LOGS["header-v2"]["bytes"] + vec["bytes"]))
    assert events == [v2, annotation] and not end.truncated


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=300), st.integers(1, 64))
def test_random_bytes_after_a_v2_header_never_raise(junk: bytes, chunk: int) -> None:
    # Damage after a valid header never raises (no ProtocolError escapes).
    events, _ = read(HEAD_BYTES + junk + encode_annotation(LogAnnotation(1, "end")), chunk)
    assert events[0] == HEADER
    assert all(isinstance(e, LogRecord | LogAnnotation | CorruptRecord) for e in events[1:])
