"""The batch decoders against the per-packet ones: one decoder, two shapes.

``StreamDecoder.decode_chunks`` must give the frames and corrupt events of
``feed`` + ``events()`` for every chunking, and ``decode_datagrams`` those of
``decode_datagram`` per payload. A table of byte streams is fed whole, byte by
byte and in random chunkings; fuzzing checks that no peer input raises and
that every byte is accounted for.
"""

from __future__ import annotations

import math
import random
import struct
import zlib

import numpy as np
import pytest
from facestream.protocol.cobs import cobs_encode
from facestream.protocol.errors import CorruptReason, LocalProtocolError
from facestream.protocol.frames import FrameRun, MarkerFrame, frames_equal
from facestream.protocol.marker_packet import (
    MAX_SERIAL_FRAME_SIZE,
    decode_packet,
    encode_packet,
    encode_serial,
)
from facestream.protocol.stream import (
    CorruptFrame,
    StreamDecoder,
    decode_datagram,
    decode_datagrams,
)
from hypothesis import given, settings
from hypothesis import strategies as st


def _frame(n: int, ids: tuple[int, ...], rng: random.Random) -> MarkerFrame:
    pos = tuple(
        (rng.uniform(-50, 50), math.nan if rng.random() < 0.1 else rng.uniform(-9, 9), 100.0)
        for _ in ids
    )
    return decode_packet(encode_packet(MarkerFrame(n, n * 8333, ids, pos)))


RNG = random.Random(7)
IDS_A = tuple(range(30, 44))
IDS_B = tuple(range(50, 64))  # same k, another marker set
FRAMES = [_frame(i, IDS_A, RNG) for i in range(12)]
OTHER = [_frame(100 + i, IDS_B, RNG) for i in range(3)]
SHORT = [_frame(200 + i, (1, 2), RNG) for i in range(2)]
EMPTY = decode_packet(encode_packet(MarkerFrame(300, 0, (), ())))


def _with_crc(body: bytes) -> bytes:
    return body + struct.pack("<I", zlib.crc32(body))


def _repeated_id_packet(frame: MarkerFrame) -> bytes:
    # A well-formed packet (length, CRC) whose second record repeats the first id.
    body = bytearray(encode_packet(frame)[:-4])
    body[30:32] = body[16:18]
    return _with_crc(bytes(body))


def _late_time_packet(frame: MarkerFrame) -> bytes:
    # A well-formed packet (length, header, CRC, ids) whose device time is 2**63 + its own.
    body = bytearray(encode_packet(frame)[:-4])
    body[15] |= 0x80
    return _with_crc(bytes(body))


def _bad_crc_packet(frame: MarkerFrame) -> bytes:
    packet = bytearray(encode_packet(frame))
    packet[20] ^= 0x10
    return bytes(packet)


def _serial(*frames: MarkerFrame) -> bytes:
    return b"".join(encode_serial(f) for f in frames)


JUNK = b"\x07" * 5000
STREAMS: dict[str, bytes] = {
    "clean": _serial(*FRAMES),
    "idle-fill": b"\x00\x00" + _serial(*FRAMES[:3]) + b"\x00\x00\x00",
    "joined-mid-packet": _serial(*FRAMES)[37:],
    "junk-between": _serial(*FRAMES[:3]) + b"\x13\x37\xfe\x00" + _serial(*FRAMES[3:]),
    "bad-crc": _serial(*FRAMES[:4])
    + cobs_encode(_bad_crc_packet(FRAMES[4]))
    + b"\x00"
    + _serial(*FRAMES[5:]),
    "repeated-ids": _serial(*FRAMES[:2])
    + cobs_encode(_repeated_id_packet(FRAMES[2]))
    + b"\x00"
    + _serial(*FRAMES[3:6]),
    "marker-sets-change": _serial(*FRAMES[:3], *OTHER, *FRAMES[3:5], *SHORT, EMPTY, *FRAMES[5:]),
    # The case the former service fast path got wrong: part of a packet and
    # 5000 junk bytes in one chunk (two OVERFLOW reports when chunked so).
    "packet-then-junk": _serial(*FRAMES[:2])
    + encode_serial(FRAMES[2])[:30]
    + JUNK
    + b"\x07" * 77
    + b"\x00"
    + _serial(*FRAMES[3:]),
    "overlong-piece": b"\x09" * 5000 + b"\x00" + _serial(*FRAMES[:3]),
    "junk-three-caps": b"\x07" * (3 * MAX_SERIAL_FRAME_SIZE) + b"\x00" + _serial(*FRAMES[:3]),
    "two-overflows": JUNK + b"\x00" + JUNK + b"\x00" + _serial(*FRAMES[:2]),
}


def flatten(events: list) -> list[MarkerFrame | CorruptFrame]:
    """Runs as one MarkerFrame per packet; corrupt events as they are."""
    out: list[MarkerFrame | CorruptFrame] = []
    for e in events:
        out.extend(e.to_frames() if isinstance(e, FrameRun) else [e])
    return out


def assert_same(got: list, want: list) -> None:
    assert len(got) == len(want)
    for g, w in zip(got, want, strict=True):
        assert type(g) is type(w)
        if isinstance(w, CorruptFrame):
            assert g == w  # reason, skipped_bytes and detail
        else:
            assert frames_equal(g, w)


def by_events(chunks: list[bytes], cap: int = MAX_SERIAL_FRAME_SIZE) -> tuple[list, list[int]]:
    """feed + events() per chunk: the events, and the chunk index that gave each."""
    dec = StreamDecoder(max_buffer_bytes=cap)
    events: list = []
    where: list[int] = []
    for j, chunk in enumerate(chunks):
        dec.feed(chunk)
        for e in dec.events():
            events.append(e)
            where.append(j)
    return events, where


def by_batches(chunks: list[bytes], cap: int = MAX_SERIAL_FRAME_SIZE) -> tuple[list, StreamDecoder]:
    dec = StreamDecoder(max_buffer_bytes=cap)
    return dec.decode_chunks(chunks), dec


def chunked(data: bytes, sizes: list[int]) -> list[bytes]:
    out, i = [], 0
    for size in sizes:
        out.append(data[i : i + size])
        i += size
    out.append(data[i:])
    return out


def merged(events: list[MarkerFrame | CorruptFrame]) -> list[object]:
    """Consecutive OVERFLOW reports as one: what every chunking agrees on."""
    out: list[object] = []
    for e in events:
        if isinstance(e, CorruptFrame) and e.reason is CorruptReason.OVERFLOW:
            if out and isinstance(out[-1], int):
                out[-1] += e.skipped_bytes
            else:
                out.append(e.skipped_bytes)
        elif isinstance(e, CorruptFrame):
            out.append((e.reason, e.skipped_bytes, e.detail))
        else:
            out.append((e.frame_number, e.device_time_us, e.marker_ids, encode_packet(e)))
    return out


def check_stream(chunks: list[bytes], cap: int = MAX_SERIAL_FRAME_SIZE) -> list:
    """decode_chunks agrees with events() on these chunks; returns the flat events."""
    want, where = by_events(chunks, cap)
    got, dec = by_batches(chunks, cap)
    flat = flatten(got)
    assert_same(flat, want)
    # payload_index: the chunk whose 0x00 completed the packet, i.e. the
    # chunk after which events() yielded the frame.
    frame_chunks = [j for e, j in zip(want, where, strict=True) if isinstance(e, MarkerFrame)]
    indices = [i for e in got if isinstance(e, FrameRun) for i in e.payload_index.tolist()]
    assert indices == frame_chunks
    assert dec.frames == len(frame_chunks)
    assert dec.corrupt == sum(isinstance(e, CorruptFrame) for e in want)
    assert dec.bytes_skipped == sum(e.skipped_bytes for e in want if isinstance(e, CorruptFrame))
    return flat


FEEDS = {
    "whole": lambda data: [data],
    "bytewise": lambda data: [data[i : i + 1] for i in range(len(data))],
    "chunks-of-300": lambda data: [data[i : i + 300] for i in range(0, len(data), 300)],
}


@pytest.mark.parametrize("feed", sorted(FEEDS))
@pytest.mark.parametrize("name", sorted(STREAMS))
def test_decode_chunks_matches_events(name: str, feed: str) -> None:
    flat = check_stream(FEEDS[feed](STREAMS[name]))
    assert merged(flat) == merged(check_stream([STREAMS[name]]))


@settings(max_examples=40, deadline=None)
@given(st.sampled_from(sorted(STREAMS)), st.lists(st.integers(0, 700), max_size=30))
def test_random_chunkings_agree(name: str, sizes: list[int]) -> None:
    flat = check_stream(chunked(STREAMS[name], sizes))
    # Across chunkings only the split of OVERFLOW reports may differ.
    assert merged(flat) == merged(flatten(by_batches([STREAMS[name]])[0]))


def test_overflow_is_reported_as_the_stream_decoder_does() -> None:
    head = _serial(FRAMES[0]) + encode_serial(FRAMES[1])[:77]
    chunks = [head + JUNK, b"\x07" * 77 + b"\x00" + _serial(*FRAMES[2:])]
    events = flatten(by_batches(chunks)[0])
    overflow = [e.skipped_bytes for e in events if isinstance(e, CorruptFrame)]
    assert overflow == [77 + 5000, 77]
    assert [e.frame_number for e in events if isinstance(e, MarkerFrame)] == [0, *range(2, 12)]


def test_batches_resume_after_an_overflow() -> None:
    # No fallback for good: after the overflow the frames come in one run again.
    dec = StreamDecoder()
    first = dec.decode_chunks([JUNK, b"\x00" + _serial(*FRAMES[:5])])
    assert [type(e) for e in first] == [CorruptFrame, FrameRun]
    again = dec.decode_chunks([_serial(*FRAMES[5:])])
    assert [type(e) for e in again] == [FrameRun] and again[0].n_frames == 7


def test_runs_split_where_the_marker_set_changes() -> None:
    got = by_batches([STREAMS["marker-sets-change"]])[0]
    assert [(e.marker_ids, e.n_frames) for e in got] == [
        (IDS_A, 3),
        (IDS_B, 3),
        (IDS_A, 2),
        ((1, 2), 2),
        ((), 1),
        (IDS_A, 7),
    ]
    assert got[3].positions_mm.shape == (2, 2, 3) and got[4].positions_mm.shape == (1, 0, 3)


def test_a_run_holds_the_decoded_packets_and_arrays() -> None:
    (run,) = by_batches([_serial(*FRAMES)])[0]
    assert run.packets == tuple(encode_packet(f) for f in FRAMES)
    assert run.frame_numbers.dtype == np.int64 and run.frame_numbers.tolist() == list(range(12))
    assert run.device_times_us.dtype == np.uint64
    assert run.device_times_us.tolist() == [i * 8333 for i in range(12)]
    assert run.positions_mm.dtype == np.float64 and run.positions_mm.shape == (12, 14, 3)
    np.testing.assert_array_equal(run.positions_mm[3], FRAMES[3].positions_array())
    assert run.payload_index.dtype == np.intp and run.payload_index.tolist() == [0] * 12


def test_earlier_feed_counts_as_the_first_chunk() -> None:
    data = _serial(*FRAMES[:3])
    dec = StreamDecoder()
    assert len(encode_serial(FRAMES[0])) < 250
    dec.feed(data[:250])  # frame 0 and a part of frame 1
    got = dec.decode_chunks([data[250:300], data[300:]])
    assert [i for e in got for i in e.payload_index.tolist()] == [0, 1, 1]


def test_one_packet_per_call_keeps_checking_ids() -> None:
    # A live source: one chunk per call. A packet with the run's length and
    # header but repeated ids must still be reported, with decode_packet's words.
    dec = StreamDecoder()
    bad = cobs_encode(_repeated_id_packet(FRAMES[2])) + b"\x00"
    got = [dec.decode_chunks([c]) for c in (_serial(FRAMES[0]), _serial(FRAMES[1]), bad)]
    assert [type(e[0]) for e in got] == [FrameRun, FrameRun, CorruptFrame]
    assert got[2][0].reason is CorruptReason.TYPE
    assert got[2][0].detail == "frame 2 repeats a marker id: " + str(sorted((30, 30, *IDS_A[2:])))
    assert dec.decode_chunks([_serial(FRAMES[3])])[0].frame_numbers.tolist() == [3]


def test_a_device_time_of_2_63_is_corrupt_on_every_path() -> None:
    # The packet has the run's length and header and a good CRC: the batch
    # decoders' shortcut must not let it through (the service's times are int64).
    late = _late_time_packet(FRAMES[1])
    detail = f"frame 1: device_time_us {2**63 + 8333} is not below 2**63"
    datagrams = [encode_packet(FRAMES[0]), late, encode_packet(FRAMES[2])]
    stream = b"".join(cobs_encode(d) + b"\x00" for d in datagrams)
    dec = StreamDecoder()
    live = [e for d in datagrams for e in dec.decode_chunks([cobs_encode(d) + b"\x00"])]
    for got in (decode_datagrams(datagrams), StreamDecoder().decode_chunks([stream]), live):
        assert [type(e) for e in got] == [FrameRun, CorruptFrame, FrameRun]
        assert got[1].reason is CorruptReason.TYPE and got[1].detail == detail
        assert [e.device_times_us.tolist() for e in (got[0], got[2])] == [[0], [16666]]
    assert decode_datagram(late).detail == detail
    dec = StreamDecoder()
    dec.feed(stream)
    assert [type(e) for e in dec.events()] == [MarkerFrame, CorruptFrame, MarkerFrame]


# ------------------------------------------------------------------ datagrams


DATAGRAMS = [
    *(encode_packet(f) for f in FRAMES[:3]),
    encode_packet(FRAMES[3])[:-1],  # LENGTH
    _bad_crc_packet(FRAMES[4]),  # CRC
    *(encode_packet(f) for f in FRAMES[5:7]),
    _repeated_id_packet(FRAMES[7]),  # TYPE, same length and header as the run
    *(encode_packet(f) for f in OTHER),
    *(encode_packet(f) for f in FRAMES[8:10]),
    b"\x02" + encode_packet(FRAMES[10])[1:],  # VERSION
    b"",
    *(encode_packet(f) for f in (*SHORT, EMPTY, FRAMES[11])),
]


def test_decode_datagrams_matches_decode_datagram() -> None:
    got = decode_datagrams(DATAGRAMS)
    assert_same(flatten(got), [decode_datagram(d) for d in DATAGRAMS])
    runs = [e for e in got if isinstance(e, FrameRun)]
    assert [e.payload_index.tolist() for e in runs] == [
        [0, 1, 2],
        [5, 6],
        [8, 9, 10],
        [11, 12],
        [15, 16],
        [17],
        [18],
    ]
    assert runs[0].packets == tuple(DATAGRAMS[:3])


def test_one_datagram_is_a_run_of_one() -> None:
    (run,) = decode_datagrams([encode_packet(FRAMES[0])])
    assert run.n_frames == 1 and run.payload_index.tolist() == [0]
    assert decode_datagrams([]) == []


KINDS = ("a", "b", "short", "empty", "repeat", "crc", "cut", "time")


def _datagram(kind: str, n: int) -> bytes:
    frame = _frame(n, IDS_A, random.Random(n))
    if kind == "b":
        frame = _frame(n, IDS_B, random.Random(n))
    elif kind == "short":
        frame = _frame(n, (5, 6, 7), random.Random(n))
    elif kind == "empty":
        frame = MarkerFrame(n, n, (), ())
    elif kind == "repeat":
        return _repeated_id_packet(frame)
    elif kind == "crc":
        return _bad_crc_packet(frame)
    elif kind == "time":
        return _late_time_packet(frame)
    elif kind == "cut":
        return encode_packet(frame)[: n % 40]
    return encode_packet(frame)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.sampled_from(KINDS), max_size=40), st.lists(st.integers(0, 9), max_size=8))
def test_mixed_packets_agree_on_both_framings(kinds: list[str], splits: list[int]) -> None:
    datagrams = [_datagram(kind, i) for i, kind in enumerate(kinds)]
    assert_same(flatten(decode_datagrams(datagrams)), [decode_datagram(d) for d in datagrams])
    stream = b"".join(cobs_encode(d) + b"\x00" for d in datagrams if d)
    sizes = [s * 97 for s in splits]
    check_stream(chunked(stream, sizes))
    check_stream([stream[i : i + 1] for i in range(len(stream))])


# ----------------------------------------------------------------------- fuzz


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.one_of(st.binary(max_size=400), st.sampled_from(sorted(STREAMS))), max_size=6),
    st.lists(st.integers(1, 900), max_size=12),
    st.sampled_from([MAX_SERIAL_FRAME_SIZE, 200, 1]),
)
def test_decode_chunks_never_raises_and_accounts_for_every_byte(parts, sizes, cap) -> None:
    data = b"".join(STREAMS[p][:1500] if isinstance(p, str) else p for p in parts)
    events, dec = by_batches(chunked(data, sizes), cap)
    frame_bytes = sum(
        len(cobs_encode(p)) for e in events if isinstance(e, FrameRun) for p in e.packets
    )
    skipped = sum(e.skipped_bytes for e in events if isinstance(e, CorruptFrame))
    assert dec.bytes_received == len(data)
    held = dec.buffered_bytes + dec.unreported_bytes
    assert frame_bytes + skipped + data.count(0) + held == len(data)
    assert dec.buffered_bytes <= cap + len(data)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.one_of(st.binary(max_size=80), st.sampled_from(DATAGRAMS)), max_size=20))
def test_decode_datagrams_never_raises_and_accounts_for_every_byte(payloads) -> None:
    events = decode_datagrams(payloads)
    frame_bytes = sum(len(p) for e in events if isinstance(e, FrameRun) for p in e.packets)
    skipped = sum(e.skipped_bytes for e in events if isinstance(e, CorruptFrame))
    assert frame_bytes + skipped == sum(map(len, payloads))
    assert sum(e.n_frames if isinstance(e, FrameRun) else 1 for e in events) == len(payloads)


# -------------------------------------------------------------------- FrameRun


def test_frame_run_checks_its_fields() -> None:
    n = np.arange(2, dtype=np.int64)
    t = np.zeros(2, dtype=np.uint64)
    pos = np.zeros((2, 1, 3))
    idx = np.arange(2, dtype=np.intp)
    run = FrameRun((4,), n, t, pos, idx, (b"", b""))
    assert run.n_frames == 2 and run.to_frames()[1].marker_ids == (4,)
    with pytest.raises(LocalProtocolError, match=r"positions_mm is float64\(2, 1, 3\), expected"):
        FrameRun((4, 5), n, t, pos, idx, (b"", b""))
    with pytest.raises(LocalProtocolError, match="device_times_us is int64"):
        FrameRun((4,), n, n, pos, idx, (b"", b""))
    with pytest.raises(LocalProtocolError, match="1 packets for 2 frames"):
        FrameRun((4,), n, t, pos, idx, (b"",))
    with pytest.raises(LocalProtocolError, match="repeat"):
        FrameRun((4, 4), n, t, np.zeros((2, 2, 3)), idx, (b"", b""))
