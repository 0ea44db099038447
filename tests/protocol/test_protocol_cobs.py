"""COBS against the published examples, round trips and malformed input."""

from __future__ import annotations

import pytest
from facestream.protocol.cobs import cobs_decode, cobs_encode, max_encoded_length
from facestream.protocol.errors import CorruptReason, RemoteProtocolError
from hypothesis import given
from hypothesis import strategies as st

RUN_254 = bytes(range(1, 255))
# The examples of the COBS article (Wikipedia, "Consistent Overhead Byte Stuffing").
EXAMPLES = [
    (b"", b"\x01"),
    (b"\x00", b"\x01\x01"),
    (b"\x00\x00", b"\x01\x01\x01"),
    (b"\x00\x11\x00", b"\x01\x02\x11\x01"),
    (b"\x11\x22\x00\x33", b"\x03\x11\x22\x02\x33"),
    (b"\x11\x22\x33\x44", b"\x05\x11\x22\x33\x44"),
    (b"\x11\x00\x00\x00", b"\x02\x11\x01\x01\x01"),
    (RUN_254, b"\xff" + RUN_254),
    (b"\x00" + RUN_254, b"\x01\xff" + RUN_254),
    (RUN_254 + b"\xff", b"\xff" + RUN_254 + b"\x02\xff"),
    (bytes(range(2, 256)) + b"\x00", b"\xff" + bytes(range(2, 256)) + b"\x01\x01"),
    (bytes(range(3, 256)) + b"\x00\x01", b"\xfe" + bytes(range(3, 256)) + b"\x02\x01"),
]


@pytest.mark.parametrize(("raw", "encoded"), EXAMPLES, ids=range(len(EXAMPLES)))
def test_published_examples(raw: bytes, encoded: bytes) -> None:
    assert cobs_encode(raw) == encoded
    assert cobs_decode(encoded) == raw


def test_non_canonical_trailing_code_is_accepted() -> None:
    assert cobs_decode(b"\xff" + RUN_254 + b"\x01") == RUN_254


@given(st.binary(max_size=2000))
def test_round_trip(raw: bytes) -> None:
    enc = cobs_encode(raw)
    assert b"\x00" not in enc
    assert len(enc) <= max_encoded_length(len(raw))
    assert cobs_decode(enc) == raw


@given(st.lists(st.sampled_from([b"\x00", b"\x01" * 253, b"\x02" * 254, b"\x03" * 255, b"\x04"])))
def test_round_trip_around_block_boundaries(parts: list[bytes]) -> None:
    raw = b"".join(parts)
    assert cobs_decode(cobs_encode(raw)) == raw


@pytest.mark.parametrize(
    ("encoded", "match"),
    [
        (b"", "empty COBS frame"),
        (b"\x03\x01", "points 1 byte"),
        (b"\x02\x00\x01", "zero byte inside COBS frame at offset 1"),
        (b"\xff\x01", "points 253 byte"),
    ],
)
def test_malformed_frames(encoded: bytes, match: str) -> None:
    with pytest.raises(RemoteProtocolError, match=match) as info:
        cobs_decode(encoded)
    assert info.value.reason is CorruptReason.COBS


@given(st.binary(max_size=600))
def test_random_bytes_decode_or_raise_protocol_error(data: bytes) -> None:
    try:
        cobs_decode(data)
    except RemoteProtocolError as exc:
        assert exc.reason is CorruptReason.COBS
