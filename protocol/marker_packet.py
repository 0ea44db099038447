"""The version-1 marker packet, and its serial (COBS) and UDP framings.

Byte layout (little-endian; ``docs/protocol.md`` section 1 is normative)::

    offset  size  field
    0       1     version = 1
    1       1     type = 1 (marker frame)
    2       2     k, marker count, u16, 0..255
    4       4     frame_number, u32
    8       8     device_time_us, u64 below 2**63
    16      14*k  k records: u16 marker_id, f32 x_mm, f32 y_mm, f32 z_mm
    16+14k  4     CRC-32 (ISO-HDLC, zlib.crc32) of bytes 0 .. 15+14k

UDP carries this packet as the whole datagram. Serial carries
``cobs_encode(packet) + b"\\x00"``.

The checks a received packet must pass exist once, in :func:`check_packet`,
in this order: length >= 20, version, type, k <= 255, length = 20 + 14k, CRC,
device time below 2**63, unique marker ids. :func:`decode_packet` (one :class:`MarkerFrame`) and the
batch decoders of :mod:`facestream.protocol.stream` (numpy runs) both call it;
the batch decoders call it for the first packet of a run and take a shortcut
for the packets that follow, which implies the same checks (same length and
first four bytes as a checked packet, CRC residue, a clear top bit in the
device time's last byte, same marker ids).

Speed matters: the service decodes every frame in Python and must keep up
with 20,000 frames/s. Checking is one ``Struct.unpack_from`` for the header,
one ``zlib.crc32`` over the whole packet (residue check) and one precompiled
per-k ``Struct`` for the ids; the records are unpacked by another per-k
``Struct`` (one frame) or by one ``np.frombuffer`` of :func:`packet_dtype`
over a run of joined packets. Encoders emit the canonical quiet NaN
0x7FC00000 for every occluded coordinate; decoders accept any NaN bit pattern.
"""

from __future__ import annotations

import functools
import math
import struct
import zlib

import numpy as np

from .cobs import cobs_decode, cobs_encode, max_encoded_length
from .errors import CorruptReason, LocalProtocolError, RemoteProtocolError
from .frames import MAX_DEVICE_TIME_US, MAX_MARKERS, MarkerFrame, Position

__all__ = [
    "CANONICAL_NAN_F32",
    "HEADER_SIZE",
    "MAX_PACKET_SIZE",
    "MAX_SERIAL_FRAME_SIZE",
    "PACKET_TYPE_MARKER_FRAME",
    "PACKET_VERSION",
    "RECORD_DTYPE",
    "RECORD_SIZE",
    "CRC_SIZE",
    "DEVICE_TIME_TOP_BYTE",
    "check_packet",
    "decode_packet",
    "decode_serial",
    "encode_packet",
    "encode_serial",
    "packet_dtype",
    "packet_size",
]

PACKET_VERSION = 1
PACKET_TYPE_MARKER_FRAME = 1
HEADER_SIZE = 16
RECORD_SIZE = 14
CRC_SIZE = 4
MAX_PACKET_SIZE = HEADER_SIZE + RECORD_SIZE * MAX_MARKERS + CRC_SIZE
"""3590 bytes: a decoded packet with k = 255."""
MAX_SERIAL_FRAME_SIZE = max_encoded_length(MAX_PACKET_SIZE)
"""3605 bytes: the longest COBS encoding of a legal packet, without the 0x00."""
CANONICAL_NAN_F32 = b"\x00\x00\xc0\x7f"
"""The little-endian bytes of the quiet NaN 0x7FC00000 that encoders emit."""

_HEADER = struct.Struct("<BBHIQ")  # version, type, k, frame_number, device_time_us
DEVICE_TIME_TOP_BYTE = 15
"""Offset of the device time's most significant byte: below 0x80 in a valid packet."""
_CRC = struct.Struct("<I")
RECORD_DTYPE = np.dtype([("id", "<u2"), ("xyz", "<f4", (3,))])
"""One wire record as a numpy dtype: u16 marker id, then x, y, z as f32 (14 bytes)."""
_NAN = math.nan
_crc32 = zlib.crc32
CRC_RESIDUE = 0x2144DF1C
"""CRC-32 of any packet followed by its own CRC: one ``zlib.crc32`` call checks a packet."""
_trusted = MarkerFrame._trusted


def packet_size(k: int) -> int:
    """Length in bytes of a decoded packet with ``k`` markers (20 + 14k)."""
    return HEADER_SIZE + RECORD_SIZE * k + CRC_SIZE


@functools.lru_cache(maxsize=MAX_MARKERS + 1)
def packet_dtype(k: int) -> np.dtype[np.void]:
    """The numpy dtype of a whole packet with ``k`` markers (``20 + 14k`` bytes).

    Fields: ``head`` (u32: version, type and k, as :data:`_HEADER` reads them),
    ``frame_number`` (u32), ``device_time_us`` (u64), ``records``
    (:data:`RECORD_DTYPE`, shape (k,)), ``crc`` (u32).
    """
    return np.dtype(
        [
            ("head", "<u4"),
            ("frame_number", "<u4"),
            ("device_time_us", "<u8"),
            ("records", RECORD_DTYPE, (k,)),
            ("crc", "<u4"),
        ]
    )


assert RECORD_DTYPE.itemsize == RECORD_SIZE and packet_dtype(0).itemsize == packet_size(0)

# Per-k formats, built on first use (k <= 255, so the dicts stay small).
_IDS_STRUCTS: dict[int, struct.Struct] = {}
_POSITIONS_STRUCTS: dict[int, struct.Struct] = {}
_PACKET_STRUCTS: dict[int, struct.Struct] = {}


def _ids_struct(k: int) -> struct.Struct:
    s = _IDS_STRUCTS.get(k)
    if s is None:
        s = _IDS_STRUCTS[k] = struct.Struct("<" + "H12x" * k)
    return s


def _positions_struct(k: int) -> struct.Struct:
    s = _POSITIONS_STRUCTS.get(k)
    if s is None:
        s = _POSITIONS_STRUCTS[k] = struct.Struct("<" + "2xfff" * k)
    return s


def _packet_struct(k: int) -> struct.Struct:
    # Header and records in one format; the CRC is appended separately.
    s = _PACKET_STRUCTS.get(k)
    if s is None:
        s = _PACKET_STRUCTS[k] = struct.Struct(_HEADER.format + "Hfff" * k)
    return s


def encode_packet(frame: MarkerFrame) -> bytes:
    """Encode a frame as a version-1 packet (the UDP datagram).

    Parameters
    ----------
    frame : MarkerFrame
        The frame. Every NaN coordinate is written as 0x7FC00000.

    Returns
    -------
    bytes
        ``20 + 14k`` bytes, CRC included.

    Raises
    ------
    LocalProtocolError
        If a coordinate is finite but too large for f32 (|v| > 3.4e38).
    """
    ids = frame.marker_ids
    k = len(ids)
    flat: list[float | int] = [
        PACKET_VERSION,
        PACKET_TYPE_MARKER_FRAME,
        k,
        frame.frame_number,
        frame.device_time_us,
    ]
    for marker_id, (x, y, z) in zip(ids, frame.positions_mm, strict=True):
        # Canonicalise NaN: the sign and payload of a float64 NaN would
        # otherwise leak into the f32 bits and break byte-exact vectors.
        flat += (marker_id, _NAN if x != x else x, _NAN if y != y else y, _NAN if z != z else z)
    try:
        body = _packet_struct(k).pack(*flat)
    except (OverflowError, struct.error) as exc:
        raise LocalProtocolError(
            f"frame {frame.frame_number}: a coordinate does not fit in f32 ({exc})"
        ) from None
    return body + _CRC.pack(_crc32(body))


def encode_serial(frame: MarkerFrame) -> bytes:
    """Encode a frame for the serial framing: ``COBS(packet) + b"\\x00"``."""
    return cobs_encode(encode_packet(frame)) + b"\x00"


def check_packet(data: bytes | bytearray | memoryview) -> tuple[int, int, int, tuple[int, ...]]:
    """Check one version-1 packet without unpacking its coordinates.

    Every decoder runs these checks, in this order; the first that fails
    raises, so a packet is reported with the same reason and detail on every path.

    Parameters
    ----------
    data : bytes-like
        Exactly one packet, CRC included.

    Returns
    -------
    k : int
        Marker count.
    frame_number : int
        u32 frame counter.
    device_time_us : int
        Capture time on the device clock, microseconds, 0..2**63 - 1.
    marker_ids : tuple of int, length k
        The ids, unique.

    Raises
    ------
    RemoteProtocolError
        With ``reason`` LENGTH (too short, or not ``20 + 14k`` bytes), VERSION,
        TYPE (unknown type, k > 255, a device time of 2**63 or more, duplicate
        marker ids) or CRC.
    """
    n = len(data)
    if n < HEADER_SIZE + CRC_SIZE:
        raise RemoteProtocolError(
            f"packet of {n} bytes is shorter than the 20-byte minimum", CorruptReason.LENGTH
        )
    version, ptype, k, frame_number, device_time_us = _HEADER.unpack_from(data)
    if version != PACKET_VERSION:
        raise RemoteProtocolError(
            f"packet version {version} is not supported (expected {PACKET_VERSION})",
            CorruptReason.VERSION,
        )
    if ptype != PACKET_TYPE_MARKER_FRAME:
        raise RemoteProtocolError(
            f"packet type {ptype} is not a marker frame ({PACKET_TYPE_MARKER_FRAME})",
            CorruptReason.TYPE,
        )
    if k > MAX_MARKERS:
        raise RemoteProtocolError(f"marker count k={k} exceeds {MAX_MARKERS}", CorruptReason.TYPE)
    end = HEADER_SIZE + RECORD_SIZE * k
    if n != end + CRC_SIZE:
        raise RemoteProtocolError(
            f"packet of {n} bytes, but k={k} needs {end + CRC_SIZE}", CorruptReason.LENGTH
        )
    # CRC-32 over a message followed by its own little-endian CRC always
    # gives the residue 0x2144DF1C; checking that avoids slicing the packet.
    if _crc32(data) != CRC_RESIDUE:
        (crc,) = _CRC.unpack_from(data, end)
        computed = _crc32(memoryview(data)[:end])
        raise RemoteProtocolError(
            f"CRC mismatch in frame {frame_number}: packet says 0x{crc:08x}, "
            f"bytes give 0x{computed:08x}",
            CorruptReason.CRC,
        )
    if device_time_us > MAX_DEVICE_TIME_US:  # the service's int64 times would overflow
        raise RemoteProtocolError(
            f"frame {frame_number}: device_time_us {device_time_us} is not below 2**63",
            CorruptReason.TYPE,
        )
    ids: tuple[int, ...] = (_IDS_STRUCTS.get(k) or _ids_struct(k)).unpack_from(data, HEADER_SIZE)
    if len(set(ids)) != k:
        raise RemoteProtocolError(
            f"frame {frame_number} repeats a marker id: {sorted(ids)}", CorruptReason.TYPE
        )
    return k, frame_number, device_time_us, ids


def decode_packet(data: bytes | bytearray | memoryview) -> MarkerFrame:
    """Decode one version-1 packet (a UDP datagram, or a COBS-decoded serial frame).

    ``data`` is exactly one packet, CRC included; it is checked by
    :func:`check_packet`, whose :class:`RemoteProtocolError` propagates.
    """
    k, frame_number, device_time_us, ids = check_packet(data)
    flat = (_POSITIONS_STRUCTS.get(k) or _positions_struct(k)).unpack_from(data, HEADER_SIZE)
    positions: tuple[Position, ...] = tuple(zip(flat[0::3], flat[1::3], flat[2::3], strict=False))
    return _trusted(frame_number, device_time_us, ids, positions)


def decode_serial(frame_bytes: bytes | bytearray | memoryview) -> MarkerFrame:
    """Decode one serial frame: COBS bytes without the 0x00 (or with one trailing 0x00).

    Raises
    ------
    RemoteProtocolError
        As :func:`decode_packet`, or with reason COBS.
    """
    data = bytes(frame_bytes)
    if data.endswith(b"\x00"):
        data = data[:-1]
    return decode_packet(cobs_decode(data))
