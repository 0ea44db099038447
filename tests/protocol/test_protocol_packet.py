"""The version-1 marker packet: errors by reason, NaN rules, round trips, fuzzing."""

from __future__ import annotations

import math
import struct
import zlib

import pytest
from facestream.protocol.errors import CorruptReason, LocalProtocolError, RemoteProtocolError
from facestream.protocol.frames import MarkerFrame, frames_equal
from facestream.protocol.marker_packet import (
    MAX_PACKET_SIZE,
    MAX_SERIAL_FRAME_SIZE,
    decode_packet,
    decode_serial,
    encode_packet,
    encode_serial,
    packet_size,
)
from hypothesis import given, settings
from hypothesis import strategies as st

FRAME = MarkerFrame(5, 1000, (36, 40), ((0.5, -56.25, 103.125), (-0.25, -68.0, 101.5)))

f32 = st.floats(width=32, allow_infinity=False)
positions = st.tuples(f32, f32, f32)


@st.composite
def frames(draw: st.DrawFn, max_markers: int = 40) -> MarkerFrame:
    ids = draw(st.lists(st.integers(0, 0xFFFF), unique=True, max_size=max_markers))
    pos = draw(st.lists(positions, min_size=len(ids), max_size=len(ids)))
    return MarkerFrame(
        draw(st.integers(0, 2**32 - 1)), draw(st.integers(0, 2**63 - 1)), tuple(ids), tuple(pos)
    )


def _with_crc(body: bytes) -> bytes:
    return body + struct.pack("<I", zlib.crc32(body))


def test_sizes() -> None:
    assert packet_size(0) == 20 and packet_size(2) == 48
    assert MAX_PACKET_SIZE == 3590 and MAX_SERIAL_FRAME_SIZE == 3605
    assert len(encode_packet(FRAME)) == 48


def test_crc_residue() -> None:
    assert zlib.crc32(encode_packet(FRAME)) == 0x2144DF1C


@pytest.mark.parametrize(
    ("mutate", "reason", "match"),
    [
        (lambda p: p[:19], CorruptReason.LENGTH, "shorter than the 20-byte minimum"),
        (lambda p: p[:-1], CorruptReason.LENGTH, "packet of 47 bytes, but k=2 needs 48"),
        (lambda p: p + b"\x00", CorruptReason.LENGTH, "but k=2 needs 48"),
        (lambda p: _with_crc(b"\x02" + p[1:-4]), CorruptReason.VERSION, "version 2"),
        (lambda p: _with_crc(p[:1] + b"\x07" + p[2:-4]), CorruptReason.TYPE, "type 7"),
        (
            lambda p: _with_crc(p[:2] + struct.pack("<H", 256) + p[4:-4]),
            CorruptReason.TYPE,
            "k=256 exceeds 255",
        ),
        (lambda p: p[:-1] + bytes([p[-1] ^ 1]), CorruptReason.CRC, "CRC mismatch in frame 5"),
        (lambda p: p[:20] + bytes([p[20] ^ 4]) + p[21:], CorruptReason.CRC, "CRC mismatch"),
        (
            lambda p: _with_crc(p[:30] + p[16:18] + p[32:-4]),
            CorruptReason.TYPE,
            "repeats a marker id",
        ),
        (  # the device time's top bit: 2**63 + its own time
            lambda p: _with_crc(p[:15] + bytes([p[15] | 0x80]) + p[16:-4]),
            CorruptReason.TYPE,
            r"frame 5: device_time_us 9223372036854776808 is not below 2\*\*63",
        ),
    ],
)
def test_bad_packets_raise_remote_errors(mutate, reason: CorruptReason, match: str) -> None:
    with pytest.raises(RemoteProtocolError, match=match) as info:
        decode_packet(mutate(encode_packet(FRAME)))
    assert info.value.reason is reason


def test_encoder_canonicalises_every_nan() -> None:
    weird_nans = [
        struct.unpack("<d", struct.pack("<Q", bits))[0]
        for bits in (0xFFF8000000000000, 0x7FF0000000000001, 0x7FF80000DEADBEEF)
    ]
    frame = MarkerFrame(1, 0, (1,), (tuple(weird_nans),))
    packet = encode_packet(frame)
    assert packet[18:30] == b"\x00\x00\xc0\x7f" * 3


@pytest.mark.parametrize("nan_bits", [0x7FC00000, 0xFFC00000, 0x7F800001, 0x7FBFFFFF, 0xFFFFFFFF])
def test_decoder_accepts_any_nan(nan_bits: int) -> None:
    body = bytearray(encode_packet(FRAME)[:-4])
    body[18:22] = struct.pack("<I", nan_bits)
    frame = decode_packet(_with_crc(bytes(body)))
    assert math.isnan(frame.positions_mm[0][0])


def test_coordinate_too_large_for_f32_is_a_local_error() -> None:
    frame = MarkerFrame(9, 0, (1,), ((1e39, 0.0, 0.0),))
    with pytest.raises(LocalProtocolError, match="frame 9: a coordinate does not fit in f32"):
        encode_packet(frame)


def test_decode_accepts_bytearray_and_memoryview() -> None:
    packet = encode_packet(FRAME)
    assert frames_equal(decode_packet(bytearray(packet)), FRAME)
    assert frames_equal(decode_packet(memoryview(packet)), FRAME)


def test_decode_serial_with_or_without_delimiter() -> None:
    serial = encode_serial(FRAME)
    assert frames_equal(decode_serial(serial), FRAME)
    assert frames_equal(decode_serial(serial[:-1]), FRAME)
    with pytest.raises(RemoteProtocolError, match="COBS") as info:
        decode_serial(b"\x05\x01")
    assert info.value.reason is CorruptReason.COBS


def test_largest_frame_round_trips() -> None:
    frame = MarkerFrame(1, 2, tuple(range(1000, 1255)), ((1.5, 2.5, 3.5),) * 255)
    assert len(encode_packet(frame)) == MAX_PACKET_SIZE
    assert len(encode_serial(frame)) <= MAX_SERIAL_FRAME_SIZE + 1
    assert frames_equal(decode_serial(encode_serial(frame)), frame)


@given(frames())
def test_round_trip_udp_and_serial(frame: MarkerFrame) -> None:
    assert frames_equal(decode_packet(encode_packet(frame)), frame)
    assert frames_equal(decode_serial(encode_serial(frame)), frame)


@given(frames(max_markers=5))
def test_encoding_is_deterministic_and_exact_inverse(frame: MarkerFrame) -> None:
    packet = encode_packet(frame)
    assert encode_packet(decode_packet(packet)) == packet


@settings(max_examples=300)
@given(st.binary(max_size=200))
def test_random_bytes_raise_only_remote_errors(data: bytes) -> None:
    try:
        frame = decode_packet(data)
    except RemoteProtocolError:
        return
    assert zlib.crc32(data) == 0x2144DF1C  # only a CRC-valid packet gives a frame
    assert frames_equal(decode_packet(encode_packet(frame)), frame)


@given(st.binary(min_size=16, max_size=16), st.integers(0, 4), st.binary(max_size=80))
def test_random_packets_with_valid_crc_decode_or_raise(head: bytes, k: int, tail: bytes) -> None:
    # Valid version/type and CRC, arbitrary content: exercises the checks after the CRC.
    body = b"\x01\x01" + struct.pack("<H", k) + head[4:] + tail[: 14 * k]
    try:
        decode_packet(_with_crc(body))
    except RemoteProtocolError as exc:
        assert exc.reason in (CorruptReason.LENGTH, CorruptReason.TYPE)
