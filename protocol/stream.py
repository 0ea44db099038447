"""Sans-IO decoding of received marker packets: one decoder, two framings, two shapes.

The serial line (or a replay log of it) delivers bytes in arbitrary chunks.
:class:`StreamDecoder` buffers them, cuts the buffer at each 0x00 delimiter,
COBS-decodes and checks each piece. UDP delivers one bare packet per datagram.
Either way every packet passes :func:`facestream.protocol.marker_packet.check_packet`,
and the result comes in one of two shapes:

* one event per packet: :class:`~facestream.protocol.frames.MarkerFrame`, or
  :class:`CorruptFrame` with the reason and the bytes thrown away
  (:meth:`StreamDecoder.events`, :func:`decode_datagram`);
* batches: :class:`~facestream.protocol.frames.FrameRun`, consecutive valid
  packets with one marker set as numpy arrays, with a :class:`CorruptFrame`
  in stream order for each bad piece (:meth:`StreamDecoder.decode_chunks`,
  :func:`decode_datagrams`). A run is unpacked by one ``np.frombuffer`` over
  its joined packets; a live packet is a run of one.

Both shapes share the framing below and the packet checks, so they report the
same frames and the same corrupt events (reason and ``skipped_bytes``).

Nothing here raises on peer input. Corruption costs at most the bytes up to the
next 0x00: that is the whole point of COBS. Empty pieces (two delimiters in a
row) are idle fill, not corruption, and are skipped silently; senders may send
a lone 0x00 before the first packet to flush a half-received one.

The buffer is capped: a legal serial frame is at most
:data:`~facestream.protocol.marker_packet.MAX_SERIAL_FRAME_SIZE` (3605) bytes, so
when more than that is buffered without a delimiter the decoder reports an
OVERFLOW, discards what it holds and drops bytes until the next 0x00 (reported
too, once the delimiter comes or whenever another cap's worth has gone). A
piece longer than the cap is an OVERFLOW too. Decoding resumes at the next
0x00 in every case. Between calls the decoder never holds more than the cap
plus the last chunk fed, so a hostile or broken peer cannot make memory grow.

The first piece after joining a live stream is usually the tail of a packet
and is reported as corrupt; callers that join mid-stream may ignore one
corrupt event at start-up (the counters tell them how many bytes it was).

Usage::

    dec = StreamDecoder()
    dec.feed(chunk)
    for event in dec.events():      # or: dec.decode_chunks([chunk, ...])
        ...

Frame-number continuity is a separate concern: feed the frame numbers to
:class:`facestream.protocol.sequence.FrameSequenceTracker`.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterator, Sequence
from typing import Literal

from .batch import BatchEvent, _RunBuilder, decode_datagrams
from .cobs import _decode_no_zeros
from .errors import CorruptReason, LocalProtocolError, RemoteProtocolError
from .frames import CorruptFrame, MarkerFrame
from .marker_packet import MAX_SERIAL_FRAME_SIZE, decode_packet

__all__ = [
    "BatchEvent",
    "CorruptFrame",
    "CorruptReason",
    "StreamDecoder",
    "StreamEvent",
    "decode_datagram",
    "decode_datagrams",
]

StreamEvent = MarkerFrame | CorruptFrame


def decode_datagram(data: bytes | bytearray | memoryview) -> StreamEvent:
    """Decode one UDP datagram (one unframed packet) without raising.

    Returns
    -------
    MarkerFrame or CorruptFrame
        The frame, or a report whose ``skipped_bytes`` is the datagram length.
    """
    try:
        return decode_packet(data)
    except RemoteProtocolError as exc:
        return CorruptFrame(exc.reason, len(data), str(exc))


class StreamDecoder:
    """Turn a serial byte stream into frames and corrupt-frame reports.

    Parameters
    ----------
    max_buffer_bytes : int, optional
        Cap on buffered bytes without a delimiter. Defaults to the longest legal
        serial frame (3605 bytes); a smaller cap is allowed for devices known to
        send fewer markers.

    Attributes
    ----------
    frames : int
        Valid frames decoded so far.
    corrupt : int
        Corrupt-frame events emitted so far.
    bytes_received : int
        Bytes passed to :meth:`feed` or :meth:`decode_chunks`.
    bytes_skipped : int
        Bytes discarded in corrupt events (delimiters excluded).
    """

    __slots__ = (
        "_buf",
        "_pending",
        "_dropping",
        "_dropped",
        "_max",
        "_runs",
        "bytes_received",
        "bytes_skipped",
        "corrupt",
        "frames",
    )

    def __init__(self, *, max_buffer_bytes: int = MAX_SERIAL_FRAME_SIZE) -> None:
        if max_buffer_bytes < 1:
            raise LocalProtocolError("max_buffer_bytes must be positive")
        self._max = max_buffer_bytes
        self._buf = bytearray()
        self._pending: deque[bytearray] = deque()  # complete pieces awaiting decoding
        self._dropping = False  # after an overflow: discard until the next 0x00
        self._dropped = 0
        self._runs = _RunBuilder(self._corrupt)
        self.frames = 0
        self.corrupt = 0
        self.bytes_received = 0
        self.bytes_skipped = 0

    @property
    def buffered_bytes(self) -> int:
        """Bytes held: pieces not yet decoded plus the tail awaiting a delimiter."""
        return len(self._buf) + sum(len(p) + 1 for p in self._pending)

    @property
    def unreported_bytes(self) -> int:
        """Bytes discarded after an overflow whose OVERFLOW report is still to come."""
        return self._dropped

    def feed(self, data: bytes | bytearray | memoryview) -> None:
        """Append received bytes. Never raises on their content; call :meth:`events` next."""
        self.bytes_received += len(data)
        self._buf += data

    def events(self) -> Iterator[StreamEvent]:
        """Yield every event the buffered bytes complete, in stream order.

        The iterator stops when more bytes are needed; call it again after the
        next :meth:`feed`. Bytes after the last delimiter stay buffered.
        """
        while True:
            ev = self.next_event()
            if ev is None:
                return
            yield ev

    def decode_all(self) -> list[StreamEvent]:
        """All events the buffered bytes complete, as a list (faster than iterating)."""
        out: list[StreamEvent] = []
        append = out.append
        while True:
            ev = self.next_event()
            if ev is None:
                return out
            append(ev)

    def next_event(self) -> StreamEvent | None:
        """The next event, or ``None`` when more bytes are needed."""
        item = self._next_packet()
        if item is None or isinstance(item, CorruptFrame):
            return item
        packet, n = item
        try:
            frame = decode_packet(packet)
        except RemoteProtocolError as exc:
            return self._corrupt(exc.reason, n, str(exc))
        self.frames += 1
        return frame

    def decode_chunks(self, chunks: Sequence[bytes]) -> list[BatchEvent]:
        """Feed the chunks in order; return everything they complete, as runs.

        The same as :meth:`feed` then :meth:`events` for each chunk, with the
        frames gathered into :class:`~facestream.protocol.frames.FrameRun`
        objects: consecutive valid packets with the same marker ids, even
        across chunks. Bytes fed earlier through :meth:`feed` count as the
        start of ``chunks[0]``.

        Parameters
        ----------
        chunks : sequence of bytes
            Received bytes, in order, in chunks of any size.

        Returns
        -------
        list of FrameRun and CorruptFrame
            In stream order. ``payload_index`` is the index of the chunk that
            delivered each packet's closing 0x00.
        """
        out: list[BatchEvent] = []
        runs = self._runs
        runs.out = out
        next_packet = self._next_packet
        # Packets since the last corrupt event: the builder's input, and where
        # each came from (chunk index, encoded length for a corrupt report).
        packets: list[bytes] = []
        index: list[int] = []
        skips: list[int] = []
        for j, chunk in enumerate(chunks):
            self.bytes_received += len(chunk)
            self._buf += chunk
            while True:
                item = next_packet()
                if item is None:
                    break
                if isinstance(item, CorruptFrame):
                    if packets:
                        runs.add(packets, index, skips)
                        packets, index, skips = [], [], []
                    out.append(item)
                else:
                    packets.append(item[0])
                    index.append(j)
                    skips.append(item[1])
        if packets:
            runs.add(packets, index, skips)
        runs.out = []
        self.frames += runs.frames
        runs.frames = 0
        return out

    def _next_packet(self) -> tuple[bytes, int] | CorruptFrame | None:
        """The next COBS-decoded piece and its encoded length, a report, or None."""
        pending = self._pending
        while True:
            if pending:
                piece = pending.popleft()
                n = len(piece)
                if n == 0:
                    continue  # idle fill between delimiters
                if n > self._max:
                    return self._corrupt(
                        CorruptReason.OVERFLOW,
                        n,
                        f"{n} bytes between delimiters exceed the {self._max}-byte cap",
                    )
                try:
                    return _decode_no_zeros(piece), n
                except RemoteProtocolError as exc:
                    return self._corrupt(exc.reason, n, str(exc))
            refill = self._refill()
            if refill is None or isinstance(refill, CorruptFrame):
                return refill

    def _refill(self) -> CorruptFrame | Literal[True] | None:
        """Split the buffer into pending pieces; an event, True (pieces added) or None."""
        buf = self._buf
        if not buf:
            return None  # nothing new (a drop count at the cap was reported when reached)
        if buf.find(0) < 0:
            if self._dropping:
                self._dropped += len(buf)
                buf.clear()
                if self._dropped >= self._max:
                    return self._overflow_report("still no delimiter")
                return None
            if len(buf) > self._max:
                n = len(buf)
                buf.clear()
                self._dropping = True
                return self._corrupt(
                    CorruptReason.OVERFLOW,
                    n,
                    f"{n} bytes without a 0x00 delimiter exceed the {self._max}-byte cap",
                )
            return None
        # One split per batch is much cheaper than find/slice/delete per frame.
        parts = buf.split(b"\x00")
        self._buf = parts.pop()
        if self._dropping:
            self._dropping = False
            self._dropped += len(parts[0])
            self._pending.extend(parts[1:])
            if self._dropped:
                return self._overflow_report("resynchronised at the next delimiter")
            return True
        self._pending.extend(parts)
        return True

    def _corrupt(self, reason: CorruptReason, n: int, detail: str) -> CorruptFrame:
        self.corrupt += 1
        self.bytes_skipped += n
        return CorruptFrame(reason, n, detail)

    def _overflow_report(self, why: str) -> CorruptFrame:
        n = self._dropped
        self._dropped = 0
        return self._corrupt(
            CorruptReason.OVERFLOW, n, f"discarded {n} more bytes after an overflow; {why}"
        )
