"""Batch decoding of marker packets: many packets in, stacked numpy arrays out.

At speed 0 (a replay as fast as possible), or whenever one transport callback
hands over several packets (a serial chunk holding a burst), the server works
on *batches*. Building one :class:`facestream.protocol.frames.MarkerFrame` per packet
(a ``Struct.unpack`` into 4k Python floats, then tuples of tuples) costs
about as much as the whole reconstruction; here a run of packets that carry
the same marker set becomes one ``np.frombuffer`` over their joined record
bytes, an (N, k, 3) float64 array.

Equivalence with :mod:`protocol`. The wire checks of
:func:`facestream.protocol.marker_packet.decode_packet` are repeated here in the same
order (length, version, type, marker count, length for k, CRC residue,
repeated ids), and *anything* that fails them is handed to the protocol's own
decoder (``decode_datagram`` for a datagram; a fresh ``StreamDecoder`` for a
serial piece), so every corrupt packet is reported with exactly the reason
and byte count the protocol gives. The serial framing (split on 0x00, skip
empty pieces, COBS-decode) is the protocol's too; when bytes without a
delimiter exceed the longest legal frame, the source is handed over to a
``StreamDecoder`` for good, which then runs its overflow and resync logic.
"""

from __future__ import annotations

import struct
import zlib
from typing import Any

import numpy as np
from facestream.protocol.cobs import cobs_decode
from facestream.protocol.errors import RemoteProtocolError
from facestream.protocol.frames import MarkerFrame
from facestream.protocol.marker_packet import (
    CRC_SIZE,
    HEADER_SIZE,
    MAX_SERIAL_FRAME_SIZE,
    PACKET_TYPE_MARKER_FRAME,
    PACKET_VERSION,
    RECORD_SIZE,
)
from facestream.protocol.stream import StreamDecoder, decode_datagram
from numpy.typing import NDArray

__all__ = ["PacketBatchDecoder", "RawPacket", "RECORD_DTYPE", "stack_run"]

_HEADER = struct.Struct("<BBHIQ")
# CRC-32 of any message followed by its own little-endian CRC is this constant.
_CRC_RESIDUE = zlib.crc32(b"x" + struct.pack("<I", zlib.crc32(b"x")))
_crc32 = zlib.crc32
_MAX_MARKERS = 255

RECORD_DTYPE = np.dtype([("id", "<u2"), ("xyz", "<f4", (3,))])
"""One wire record: u16 marker id, then x, y, z as little-endian f32 (14 bytes)."""
assert RECORD_DTYPE.itemsize == RECORD_SIZE


class RawPacket:
    """A packet that passed the wire checks, not yet unpacked.

    Attributes
    ----------
    frame_number : int
    device_time_us : int
    k : int
        Marker count.
    data : bytes
        The whole packet (header, records, CRC).
    receive_ns : int
        ``perf_counter_ns`` of the transport callback that completed it.
    """

    __slots__ = ("frame_number", "device_time_us", "k", "data", "receive_ns")

    def __init__(
        self, frame_number: int, device_time_us: int, k: int, data: bytes, receive_ns: int
    ) -> None:
        self.frame_number = frame_number
        self.device_time_us = device_time_us
        self.k = k
        self.data = data
        self.receive_ns = receive_ns


class PacketBatchDecoder:
    """Turn payloads of one source into ``RawPacket``, ``MarkerFrame`` and ``CorruptFrame`` items.

    Parameters
    ----------
    kind : {"serial", "udp"}
        ``serial``: a COBS byte stream in chunks of any size; ``udp``: one
        packet per payload.
    """

    def __init__(self, kind: str) -> None:
        if kind not in ("serial", "udp"):
            raise ValueError(f"PacketBatchDecoder: kind must be 'serial' or 'udp', not {kind!r}")
        self.kind = kind
        self._tail = b""
        self._delegate: StreamDecoder | None = None

    def decode(self, payloads: list[bytes], receive_ns: int | list[int]) -> list[Any]:
        """Items of these payloads in stream order.

        Parameters
        ----------
        payloads : list of bytes
        receive_ns : int or list of int
            One receive time for all, or one per payload (ns).
        """
        out: list[Any] = []
        append = out.append
        if self.kind == "udp":
            for j, payload in enumerate(payloads):
                rns = receive_ns if isinstance(receive_ns, int) else receive_ns[j]
                raw = self._check(payload, rns)
                append(raw if raw is not None else decode_datagram(payload))
            return out
        for j, payload in enumerate(payloads):
            rns = receive_ns if isinstance(receive_ns, int) else receive_ns[j]
            delegate = self._delegate
            if delegate is not None:
                delegate.feed(payload)
                out.extend(delegate.decode_all())
                continue
            data = self._tail + payload if self._tail else payload
            if data.find(0) < 0:
                if len(data) > MAX_SERIAL_FRAME_SIZE:
                    # No delimiter within the longest legal frame: the protocol's
                    # decoder owns overflow and resynchronisation from here on.
                    delegate = self._delegate = StreamDecoder()
                    delegate.feed(data)
                    self._tail = b""
                    out.extend(delegate.decode_all())
                else:
                    self._tail = bytes(data)
                continue
            parts = data.split(b"\x00")
            self._tail = parts.pop()
            for part in parts:
                if not part:
                    continue  # idle fill between delimiters
                raw = None
                if len(part) <= MAX_SERIAL_FRAME_SIZE:
                    try:
                        packet = cobs_decode(part)
                    except RemoteProtocolError:
                        packet = b""
                    if packet:
                        raw = self._check(packet, rns)
                if raw is not None:
                    append(raw)
                else:
                    ref = StreamDecoder()
                    ref.feed(part + b"\x00")
                    out.extend(ref.decode_all())
        return out

    @staticmethod
    def _check(data: bytes, receive_ns: int) -> RawPacket | None:
        n = len(data)
        if n < HEADER_SIZE + CRC_SIZE:
            return None
        version, ptype, k, frame_number, device_time_us = _HEADER.unpack_from(data)
        if (
            version != PACKET_VERSION
            or ptype != PACKET_TYPE_MARKER_FRAME
            or k > _MAX_MARKERS
            or n != HEADER_SIZE + RECORD_SIZE * k + CRC_SIZE
            or _crc32(data) != _CRC_RESIDUE
        ):
            return None
        return RawPacket(frame_number, device_time_us, k, data, receive_ns)


_ids_ok: dict[bytes, tuple[int, ...] | None] = {}


def stack_run(
    packets: list[RawPacket],
) -> list[tuple[tuple[int, ...], list[RawPacket], NDArray[np.float64]] | MarkerFrame | Any]:
    """Split consecutive packets into runs with one marker set; stack each run.

    Parameters
    ----------
    packets : list of RawPacket
        Consecutive valid packets of one source.

    Returns
    -------
    list
        In stream order: ``(marker_ids, packets, positions_mm (N, k, 3) float64)``
        per run, or the protocol's ``CorruptFrame`` for a packet that repeats
        a marker id.
    """
    out: list[Any] = []
    start = 0
    total = len(packets)
    while start < total:
        k = packets[start].k
        end = start + 1
        while end < total and packets[end].k == k:
            end += 1
        group = packets[start:end]
        body = b"".join([p.data[HEADER_SIZE : HEADER_SIZE + RECORD_SIZE * k] for p in group])
        records = np.frombuffer(body, dtype=RECORD_DTYPE).reshape(len(group), k)
        ids = records["id"]
        xyz = records["xyz"].astype(np.float64)
        if len(group) > 1:
            change = np.flatnonzero((ids[1:] != ids[:-1]).any(axis=1)) + 1
            bounds = [0, *change.tolist(), len(group)]
        else:
            bounds = [0, 1]
        for a, b in zip(bounds[:-1], bounds[1:], strict=True):
            key = ids[a].tobytes()
            marker_ids = _ids_ok.get(key, ())
            if marker_ids == ():
                as_tuple = tuple(ids[a].tolist())
                marker_ids = as_tuple if len(set(as_tuple)) == len(as_tuple) else None
                if len(_ids_ok) > 256:
                    _ids_ok.clear()
                _ids_ok[key] = marker_ids
            if marker_ids is None:  # a repeated id: the protocol's report, per packet
                out.extend(decode_datagram(p.data) for p in group[a:b])
            else:
                out.append((marker_ids, group[a:b], xyz[a:b]))
        start = end
    return out
