"""The sans-IO replay-log reader: file bytes in, header, records and damage reports out.

See :mod:`facestream.protocol.replay_log` for the format and how a reader
resynchronises after damage. In a version-2 log an annotation record (sync
``\xa5\x5aAN``) is framed like a data record and yields a
:class:`~facestream.protocol.replay_log_format.LogAnnotation`; resynchronising
looks for either sync marker. A version-1 log has data records only.
"""

from __future__ import annotations

import zlib
from collections import deque
from collections.abc import Iterator

from .errors import CorruptReason, LocalProtocolError, RemoteProtocolError
from .replay_log_format import (
    _CRC,
    _HEADER_INCOMPLETE,
    _REC,
    _REJECT_WAIT_BYTES,
    ANNOTATION_SYNC,
    MAX_ANNOTATION_BYTES,
    MAX_RECORD_PAYLOAD,
    RECORD_SYNC,
    CorruptRecord,
    LogAnnotation,
    LogEnd,
    LogEvent,
    LogHeader,
    _make_record,
    decode_header,
)

__all__ = ["LogDecoder"]

# Bound here: a method call on an imported name compiles to a slower
# attribute load + call (CPython takes such a name for a module).
_unpack_record_head = _REC.unpack_from
_unpack_crc = _CRC.unpack_from
_RECORD_HEAD_SIZE = _REC.size
_CRC_SIZE = _CRC.size
_crc32 = zlib.crc32


class LogDecoder:
    """Sans-IO reader of a replay log.

    Feed the file's bytes in any chunks; iterate :meth:`events`; call
    :meth:`close` at end of file and iterate :meth:`events` once more.

    Attributes
    ----------
    header : LogHeader or None
        Set once the header is decoded.
    records, corrupt_records, bytes_skipped : int
        Running counts.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self._pos = 0  # index into _buf of the first unconsumed byte
        self._base = 0  # file offset of _buf[0]
        self._eof = False
        self._end: LogEnd | None = None
        self._queue: deque[LogEvent] = deque()
        self._reject: tuple[CorruptReason, str] | None = None  # a rejected record awaiting resync
        self._search_from = 0
        self.header: LogHeader | None = None
        self._annotated = False  # a version-2 log: annotation records may occur
        self.records = 0
        self.annotations = 0
        self.corrupt_records = 0
        self.bytes_skipped = 0

    def feed(self, data: bytes | bytearray | memoryview) -> None:
        """Append file bytes."""
        if self._eof:
            raise LocalProtocolError("feed() after close()")
        self._buf += data

    def events(self) -> Iterator[LogEvent]:
        """Yield the header, then records and corrupt-record reports, in file order.

        Raises
        ------
        RemoteProtocolError
            If the header is not a valid version-1 log header.
        """
        while True:
            if self._queue:
                yield self._queue.popleft()
                continue
            ev = self._step()
            if ev is None:
                self._compact()
                return
            yield ev

    def close(self) -> LogEnd:
        """Mark the end of the file and report whether its last record was cut short.

        Records recovered from the tail are yielded by the next :meth:`events`.
        """
        if self._end is not None:
            return self._end
        self._eof = True
        while True:
            ev = self._step()
            if ev is None:
                break
            self._queue.append(ev)
        if self._end is None:
            self._end = LogEnd(False, 0, self._base + len(self._buf), "complete")
        return self._end

    # -- internals -------------------------------------------------------

    def _compact(self) -> None:
        if self._pos:
            del self._buf[: self._pos]
            self._base += self._pos
            self._search_from = max(0, self._search_from - self._pos)  # an index into _buf
            self._pos = 0

    def _step(self) -> LogEvent | None:
        if self._end is not None:
            return None
        buf = self._buf
        pos = self._pos
        avail = len(buf) - pos
        if self.header is None:
            try:
                header, size = decode_header(memoryview(buf)[pos:])
            except RemoteProtocolError as exc:
                if not self._eof and str(exc) == _HEADER_INCOMPLETE:
                    return None
                raise
            self.header = header
            self._annotated = header.format_version >= 2
            self._pos = pos + size
            return header
        if avail == 0:
            return None
        if self._reject is not None:
            return self._skip_to_sync(*self._reject)
        if not buf.startswith(RECORD_SYNC, pos):
            if self._annotated and buf.startswith(ANNOTATION_SYNC, pos):
                return self._annotation(pos, avail)
            if avail < len(RECORD_SYNC) and (
                RECORD_SYNC.startswith(buf[pos:])
                or (self._annotated and ANNOTATION_SYNC.startswith(buf[pos:]))
            ):
                # The sync marker is still arriving, or a crash cut it short.
                return self._incomplete()
            return self._skip_to_sync(CorruptReason.SYNC, "no record sync marker here")
        if avail < _RECORD_HEAD_SIZE:
            return self._incomplete()
        _, n, time_us = _unpack_record_head(buf, pos)
        if n > MAX_RECORD_PAYLOAD:
            return self._skip_to_sync(
                CorruptReason.LENGTH, f"record length {n} exceeds {MAX_RECORD_PAYLOAD}"
            )
        end = pos + _RECORD_HEAD_SIZE + n
        if len(buf) < end + _CRC_SIZE:
            return self._incomplete()
        (crc,) = _unpack_crc(buf, end)
        if crc != _crc32(memoryview(buf)[pos:end]):
            return self._skip_to_sync(CorruptReason.CRC, f"record CRC mismatch (length {n})")
        self._pos = end + _CRC_SIZE
        self.records += 1
        return _make_record(time_us, bytes(buf[pos + _RECORD_HEAD_SIZE : end]))

    def _annotation(self, pos: int, avail: int) -> LogEvent | None:
        buf = self._buf
        if avail < _RECORD_HEAD_SIZE:
            return self._incomplete()
        _, n, time_us = _unpack_record_head(buf, pos)
        if n > MAX_ANNOTATION_BYTES:
            return self._skip_to_sync(
                CorruptReason.LENGTH, f"annotation length {n} exceeds {MAX_ANNOTATION_BYTES}"
            )
        end = pos + _RECORD_HEAD_SIZE + n
        if len(buf) < end + _CRC_SIZE:
            return self._incomplete()
        (crc,) = _unpack_crc(buf, end)
        if crc != _crc32(memoryview(buf)[pos:end]):
            return self._skip_to_sync(CorruptReason.CRC, f"annotation CRC mismatch (length {n})")
        try:
            text = bytes(buf[pos + _RECORD_HEAD_SIZE : end]).decode("utf-8")
        except UnicodeDecodeError:
            return self._skip_to_sync(CorruptReason.FORMAT, "annotation text is not UTF-8")
        if "\x00" in text:
            return self._skip_to_sync(CorruptReason.FORMAT, "annotation text holds a NUL")
        self._pos = end + _CRC_SIZE
        self.annotations += 1
        return LogAnnotation(time_us, text)

    def _find_sync(self, start: int) -> int:
        """The next record (or, in a version-2 log, annotation) sync marker from ``start``."""
        j = self._buf.find(RECORD_SYNC, start)
        if self._annotated:
            k = self._buf.find(ANNOTATION_SYNC, start)
            if k >= 0 and (j < 0 or k < j):
                return k
        return j

    def _incomplete(self) -> LogEvent | None:
        if not self._eof:
            return None
        # At EOF an incomplete record is either the one a crash cut short, or
        # a damaged length; a later sync marker that leads somewhere tells.
        buf = self._buf
        pos = self._pos
        if self._find_sync(pos + 1) >= 0:
            return self._skip_to_sync(
                CorruptReason.LENGTH, "record extends past the end of the file, but more follow"
            )
        n = len(buf) - pos
        self._end = LogEnd(
            True,
            n,
            self._base + pos,
            f"last record cut short: {n} byte(s) at offset {self._base + pos}",
        )
        self._pos = len(buf)
        return None

    def _skip_to_sync(self, reason: CorruptReason, detail: str) -> CorruptRecord | None:
        buf = self._buf
        pos = self._pos
        if self._reject is None:
            self._reject = (reason, detail)
            self._search_from = pos + 1
        j = self._find_sync(max(self._search_from, pos + 1))
        if j < 0:
            if self._eof:
                j = len(buf)
            else:
                # Keep a tail that could be the start of a sync marker still arriving,
                # and wait (up to one maximal record) so one damaged region gives one report.
                tail = max(pos + 1, len(buf) - (len(RECORD_SYNC) - 1))
                if len(buf) - pos <= _REJECT_WAIT_BYTES:
                    self._search_from = tail
                    return None
                j = tail
        reason, detail = self._reject
        self._reject = None
        n = j - pos
        self._pos = j
        self.corrupt_records += 1
        self.bytes_skipped += n
        return CorruptRecord(reason, self._base + pos, n, f"{detail}; skipped {n} byte(s)")
