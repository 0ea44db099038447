"""Batch decoding: runs of valid marker packets as numpy arrays.

A :class:`~facestream.protocol.frames.FrameRun` holds consecutive valid
packets that carry one marker set: the frame numbers, device times, an
(N, k, 3) array of positions, and where each packet came from. Building one
:class:`~facestream.protocol.frames.MarkerFrame` per packet (a ``Struct``
unpack into 4k Python floats, then tuples of tuples) costs about as much as a
reconstruction; a run is one ``np.frombuffer`` over its joined packets.

:func:`decode_datagrams` decodes UDP payloads (one bare packet each);
:meth:`facestream.protocol.stream.StreamDecoder.decode_chunks` decodes the
serial framing with the stream decoder's own delimiter and overflow logic.
Both hand each packet to :class:`_RunBuilder`, which checks it exactly as
:func:`~facestream.protocol.marker_packet.decode_packet` does, so every path
reports the same frames and the same corrupt events. A live packet is a run
of one.
"""

from __future__ import annotations

import zlib
from collections.abc import Callable, Sequence

import numpy as np
from numpy.typing import NDArray

from .errors import CorruptReason, RemoteProtocolError
from .frames import CorruptFrame, FrameRun
from .marker_packet import (
    CRC_RESIDUE,
    DEVICE_TIME_TOP_BYTE,
    HEADER_SIZE,
    RECORD_SIZE,
    check_packet,
    packet_dtype,
)

__all__ = ["BatchEvent", "FrameRun", "decode_datagrams"]

BatchEvent = FrameRun | CorruptFrame
_Report = Callable[[CorruptReason, int, str], CorruptFrame]
_crc32 = zlib.crc32
# payload_index of short runs as read-only slices of one constant: slicing is
# cheaper than building a small array (it matters for a live run of one).
_INDEX = np.arange(4096, dtype=np.intp)
_INDEX.flags.writeable = False
_new_run = FrameRun._trusted  # bound once: a method of an imported name loads slowly


def decode_datagrams(payloads: Sequence[bytes]) -> list[BatchEvent]:
    """Decode UDP datagrams (one bare packet each) into runs, without raising.

    Parameters
    ----------
    payloads : sequence of bytes, length n
        The datagrams, in arrival order.

    Returns
    -------
    list of FrameRun and CorruptFrame
        In stream order: a run for each stretch of consecutive valid packets
        with the same marker ids (``payload_index`` = index into ``payloads``),
        and a :class:`CorruptFrame` for each bad datagram, ``skipped_bytes``
        being its length.
    """
    runs = _RunBuilder(CorruptFrame)
    runs.add(payloads, None, None)
    return runs.out


def _ids_key(packet: bytes, end: int) -> bytes:
    # The marker ids' low bytes, then their high bytes: equal keys, equal ids.
    return packet[HEADER_SIZE:end:RECORD_SIZE] + packet[HEADER_SIZE + 1 : end : RECORD_SIZE]


class _RunBuilder:
    """Turn stretches of packets into :class:`FrameRun` and :class:`CorruptFrame` events.

    The first packet of a run, and any packet that does not fit the run, goes
    through :func:`check_packet`. A packet with the length and the first four
    bytes (version, type, k) of the run's checked packet, a good CRC residue
    and a device time below 2**63 (its top byte below 0x80) has passed the
    same checks but the id check; that one is made per
    stretch of equal ids when the run is emitted, against the last checked
    marker set. This shortcut state outlives a call (a decoder fed one packet
    at a time keeps it), and holds only facts about checked bytes.

    Parameters
    ----------
    report : callable
        ``report(reason, skipped_bytes, detail)`` makes a corrupt event.
    """

    __slots__ = ("out", "frames", "_report", "_size", "_prefix", "_ids", "_checked", "_key")

    def __init__(self, report: _Report) -> None:
        self.out: list[BatchEvent] = []
        self.frames = 0  # frames emitted in runs
        self._report = report
        self._size = -1  # length of the last checked packet; -1: none yet
        self._prefix = b""  # its first four bytes
        self._ids: tuple[int, ...] = ()  # the last checked marker set ...
        self._checked = b""  # ... the packet that carried it ...
        self._key: bytes | None = None  # ... and its ids key, made when first needed

    def add(
        self,
        packets: Sequence[bytes],
        index: Sequence[int] | None,
        skips: Sequence[int] | None,
    ) -> None:
        """Append the events of consecutive packets to :attr:`out`.

        Parameters
        ----------
        packets : sequence of bytes, length n
            Decoded packets, in stream order, with nothing between them.
        index : sequence of int, length n, or None
            The payload each packet came in; ``None``: packet i came in payload i.
        skips : sequence of int, length n, or None
            Bytes a corrupt report of each packet names; ``None``: its length.
        """
        size, prefix = self._size, self._prefix
        start = 0  # the run being collected is packets[start:i]
        checked = False  # packets[start] went through check_packet
        top = DEVICE_TIME_TOP_BYTE
        for i, packet in enumerate(packets):
            if (
                len(packet) == size
                and packet.startswith(prefix)
                and packet[top] < 0x80
                and _crc32(packet) == CRC_RESIDUE
            ):
                continue
            if i > start:
                self._emit(packets, index, skips, start, i, checked)
            try:
                ids = check_packet(packet)[3]
            except RemoteProtocolError as exc:
                skipped = len(packet) if skips is None else skips[i]
                self.out.append(self._report(exc.reason, skipped, str(exc)))
                start, checked = i + 1, False
                continue
            size, prefix = len(packet), packet[:4]
            self._size, self._prefix, self._ids, self._checked, self._key = (
                size,
                prefix,
                ids,
                packet,
                None,
            )
            start, checked = i, True
        if len(packets) > start:
            self._emit(packets, index, skips, start, len(packets), checked)

    def _emit(
        self,
        packets: Sequence[bytes],
        index: Sequence[int] | None,
        skips: Sequence[int] | None,
        start: int,
        stop: int,
        checked: bool,
    ) -> None:
        """Emit ``packets[start:stop]`` (one length and header) as runs, split where ids change."""
        run = packets if start == 0 and stop == len(packets) else packets[start:stop]
        n = stop - start
        end = self._size - 4
        arr = np.frombuffer(b"".join(run), packet_dtype((end - HEADER_SIZE) // RECORD_SIZE))
        records = arr["records"]
        frame_numbers = arr["frame_number"].astype(np.int64)
        # Already u64 on the wire: a read-only view of the packet bytes, no copy.
        device_times: NDArray[np.uint64] = arr["device_time_us"]
        positions = records["xyz"].astype(np.float64)
        if index is None:  # datagrams: packet i came in payload i
            first = start
        elif n == 1:
            first = index[start]
        else:
            first = -1
        if first >= 0 and first + n <= _INDEX.shape[0]:
            payload_index = _INDEX[first : first + n]
        elif index is None:
            payload_index = np.arange(start, stop, dtype=np.intp)
        else:
            payload_index = np.array(index[start:stop], dtype=np.intp)
        if n > 1:
            ids_rows = records["id"]
            change = np.flatnonzero(ids_rows[1:] != ids_rows[:-1])
        if n == 1 or not change.size:
            # The common case: one marker set, no slicing.
            if checked or self._known_ids(run[0], end):
                self.out.append(
                    _new_run(
                        self._ids, frame_numbers, device_times, positions, payload_index, tuple(run)
                    )
                )
                self.frames += n
            else:
                self._repeated_ids(run, None if skips is None else skips[start:stop])
            return
        bounds = [0, *np.unique(change // ids_rows.shape[1] + 1).tolist(), n]
        for a, b in zip(bounds[:-1], bounds[1:], strict=True):
            if not (a == 0 and checked) and not self._known_ids(run[a], end):
                self._repeated_ids(
                    run[a:b], None if skips is None else skips[start + a : start + b]
                )
                continue
            self.out.append(
                _new_run(
                    self._ids,
                    frame_numbers[a:b],
                    device_times[a:b],
                    positions[a:b],
                    payload_index[a:b],
                    tuple(run[a:b]),
                )
            )
            self.frames += b - a

    def _known_ids(self, packet: bytes, end: int) -> bool:
        # A shortcut packet: its ids are the last checked set, or pass check_packet now.
        key = _ids_key(packet, end)
        if self._key is None:
            self._key = _ids_key(self._checked, len(self._checked) - 4)
        if key == self._key:
            return True
        try:
            self._ids = check_packet(packet)[3]
        except RemoteProtocolError:
            return False
        self._checked = packet
        self._key = key
        return True

    def _repeated_ids(self, packets: Sequence[bytes], skips: Sequence[int] | None) -> None:
        # Each packet gets check_packet's own report (its frame number differs).
        for i, packet in enumerate(packets):
            try:
                check_packet(packet)
            except RemoteProtocolError as exc:
                skipped = len(packet) if skips is None else skips[i]
                self.out.append(self._report(exc.reason, skipped, str(exc)))
