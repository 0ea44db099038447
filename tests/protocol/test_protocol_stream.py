"""StreamDecoder: chunking, resynchronisation, the buffer cap and fuzzing."""

from __future__ import annotations

import math
import random

import pytest
from facestream.protocol.errors import CorruptReason, LocalProtocolError
from facestream.protocol.frames import MarkerFrame, frames_equal
from facestream.protocol.marker_packet import (
    MAX_SERIAL_FRAME_SIZE,
    decode_packet,
    encode_packet,
    encode_serial,
)
from facestream.protocol.stream import CorruptFrame, StreamDecoder, decode_datagram
from hypothesis import given, settings
from hypothesis import strategies as st


def make_frames(n: int, k: int = 10, seed: int = 0) -> list[MarkerFrame]:
    rng = random.Random(seed)
    return [
        MarkerFrame(
            i,
            i * 8333,
            tuple(range(30, 30 + k)),
            tuple(
                (
                    rng.uniform(-50, 50),
                    rng.uniform(-100, 50),
                    math.nan if rng.random() < 0.05 else rng.uniform(60, 110),
                )
                for _ in range(k)
            ),
        )
        for i in range(n)
    ]


# Rounded to f32 once, so that decoded frames compare equal bit for bit.
FRAMES = [decode_packet(encode_packet(f)) for f in make_frames(50)]
STREAM = b"".join(encode_serial(f) for f in FRAMES)


def decode_chunks(data: bytes, sizes: list[int]) -> tuple[list, StreamDecoder]:
    dec = StreamDecoder()
    out: list = []
    i = 0
    for size in sizes:
        dec.feed(data[i : i + size])
        out.extend(dec.events())
        i += size
    dec.feed(data[i:])
    out.extend(dec.events())
    return out, dec


def test_whole_stream() -> None:
    events, dec = decode_chunks(STREAM, [])
    assert len(events) == 50 and all(
        frames_equal(a, b) for a, b in zip(events, FRAMES, strict=True)
    )
    assert (dec.frames, dec.corrupt, dec.bytes_skipped) == (50, 0, 0)
    assert dec.bytes_received == len(STREAM) and dec.buffered_bytes == 0


@settings(max_examples=50)
@given(st.lists(st.integers(0, 400), max_size=40))
def test_any_chunking_gives_the_same_frames(sizes: list[int]) -> None:
    events, _ = decode_chunks(STREAM, sizes)
    assert len(events) == 50
    assert all(frames_equal(a, b) for a, b in zip(events, FRAMES, strict=True))


def test_decode_all_and_next_event() -> None:
    dec = StreamDecoder()
    dec.feed(STREAM[:400])  # two whole frames of about 162 bytes, and a part
    first = dec.next_event()
    assert isinstance(first, MarkerFrame) and first.frame_number == 0
    rest = dec.decode_all()
    assert [f.frame_number for f in rest] == [1]
    assert dec.next_event() is None
    assert dec.buffered_bytes > 0  # the partial third frame waits


def test_idle_zeros_are_not_corruption() -> None:
    events, dec = decode_chunks(b"\x00\x00" + encode_serial(FRAMES[0]) + b"\x00\x00\x00", [1, 3])
    assert len(events) == 1 and dec.corrupt == 0


def test_flipped_byte_costs_one_frame() -> None:
    data = bytearray(STREAM)
    data[len(encode_serial(FRAMES[0])) + 40] ^= 0x55
    events, dec = decode_chunks(bytes(data), [7] * 100)
    corrupt = [e for e in events if isinstance(e, CorruptFrame)]
    assert len(corrupt) == 1 and len(events) == 50
    assert corrupt[0].reason in (CorruptReason.CRC, CorruptReason.COBS, CorruptReason.LENGTH)
    assert [e.frame_number for e in events if isinstance(e, MarkerFrame)] == [0] + list(
        range(2, 50)
    )


def test_joining_mid_stream_reports_the_tail_once() -> None:
    events, dec = decode_chunks(STREAM[37:], [64] * 10)
    assert isinstance(events[0], CorruptFrame)
    assert sum(isinstance(e, CorruptFrame) for e in events) == 1
    assert dec.bytes_skipped == events[0].skipped_bytes


@pytest.mark.parametrize("chunk", [1, 100, 10_000])
def test_overflow_without_delimiter(chunk: int) -> None:
    junk = b"\x07" * (3 * MAX_SERIAL_FRAME_SIZE)
    events, dec = decode_chunks(junk + b"\x00" + encode_serial(FRAMES[3]), [chunk] * 200)
    corrupt = [e for e in events if isinstance(e, CorruptFrame)]
    assert corrupt and all(e.reason is CorruptReason.OVERFLOW for e in corrupt)
    assert sum(e.skipped_bytes for e in corrupt) == len(junk)
    assert isinstance(events[-1], MarkerFrame) and events[-1].frame_number == 3
    assert dec.buffered_bytes == 0


def test_buffer_never_exceeds_cap_between_calls() -> None:
    dec = StreamDecoder()
    for _ in range(50):
        dec.feed(b"\x01" * 1000)
        list(dec.events())
        assert dec.buffered_bytes <= MAX_SERIAL_FRAME_SIZE + 1000


def test_overlong_piece_is_overflow() -> None:
    events, _ = decode_chunks(b"\x09" * 5000 + b"\x00", [])
    assert [e.reason for e in events] == [CorruptReason.OVERFLOW]


def test_custom_cap() -> None:
    with pytest.raises(LocalProtocolError, match="max_buffer_bytes must be positive"):
        StreamDecoder(max_buffer_bytes=0)
    dec = StreamDecoder(max_buffer_bytes=100)
    dec.feed(encode_serial(FRAMES[0]))  # 10 markers: 161 bytes > 100
    assert [type(e) for e in dec.events()] == [CorruptFrame]


def test_decode_datagram_never_raises() -> None:
    packet = encode_packet(FRAMES[1])
    assert frames_equal(decode_datagram(packet), FRAMES[1])
    bad = decode_datagram(packet[:-1])
    assert isinstance(bad, CorruptFrame) and bad.reason is CorruptReason.LENGTH
    assert bad.skipped_bytes == len(packet) - 1


@settings(max_examples=200)
@given(st.binary(max_size=3000), st.lists(st.integers(1, 500), max_size=10))
def test_random_bytes_never_raise(data: bytes, sizes: list[int]) -> None:
    events, dec = decode_chunks(data, sizes)
    for e in events:
        assert isinstance(e, MarkerFrame | CorruptFrame)
    assert dec.frames + dec.corrupt == len(events)


@settings(max_examples=100)
@given(
    st.lists(
        st.tuples(
            st.integers(0, len(STREAM) - 1),
            st.sampled_from(["flip", "drop", "insert"]),
            st.integers(0, 255),
        ),
        max_size=8,
    ),
    st.lists(st.integers(1, 300), max_size=20),
)
def test_damaged_stream_yields_only_original_frames(edits, sizes) -> None:
    data = bytearray(STREAM)
    for pos, op, value in edits:
        pos = min(pos, len(data) - 1)
        if op == "flip":
            data[pos] ^= value or 1
        elif op == "drop":
            del data[pos]
        else:
            data.insert(pos, value)
    events, dec = decode_chunks(bytes(data), sizes)
    by_number = {f.frame_number: f for f in FRAMES}
    frames = [e for e in events if isinstance(e, MarkerFrame)]
    # No frame that fails its CRC gets through: every frame is an original one.
    for f in frames:
        assert frames_equal(f, by_number[f.frame_number])
    # Each edit damages at most two frames (it can merge or split two).
    assert len(frames) >= 50 - 2 * len(edits)
