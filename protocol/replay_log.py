"""Replay logs: received packets with their receive times, append-only.

A replay log is what the service received, byte for byte, so that replaying
it runs exactly the decoder that live input runs (``docs/protocol.md``,
section 2, is normative). The file is a header followed by records::

    header:  magic b"\\x89FSRL\\r\\n\\x1a" | u16 version=1|2 | u16 flags=0 |
             u32 L | L bytes UTF-8 JSON metadata | u32 CRC-32(all before)
    record:  sync b"\\xa5\\x5aRC" | u32 n | u64 receive_time_us |
             n bytes payload | u32 CRC-32(sync .. payload)
    annotation (version 2 only): sync b"\\xa5\\x5aAN" | u32 n | u64 time_us |
             n bytes UTF-8 text | u32 CRC-32(sync .. text)

All integers are little-endian. Version 2 differs from version 1 only in
that annotation records (experiment events: ``serve --lsl-markers``, OSC
``/face/in/event``) may occur between records; a reader accepts both
versions, and a writer writes version 2 only when asked to.
``receive_time_us`` counts microseconds since the header's ``start_unix_ns``,
so a log can be replayed at its original pace and also be placed on the wall
clock.

Why this shape:

* **Append-only.** The writer never seeks back; a header is written once
  (atomically, by the file wrapper in ``service/logfile.py``) and records are
  only appended. A crash loses at most the record being written.
* **Checked.** Every record carries its own CRC-32, so a flipped bit costs
  one record and never poisons the next.
* **Resynchronising.** After a bad record the reader scans for the next
  4-byte sync marker and carries on, reporting the bytes it skipped. A record
  cut short at the end of the file is reported as truncation, not as
  corruption.
* **No pickle.** Metadata is JSON; payloads are opaque bytes.

:class:`LogDecoder` is sans-IO like :class:`facestream.protocol.stream.StreamDecoder`:
``feed(bytes)``, then ``events()`` yields the :class:`LogHeader` once, then
:class:`LogRecord` and :class:`CorruptRecord` events. ``close()`` marks the
end of the file, resolves a trailing incomplete record and returns a
:class:`LogEnd` (truncation report); records it recovered while doing so are
yielded by the next ``events()``. A header that is not a valid version-1
header raises :class:`~facestream.protocol.errors.RemoteProtocolError`:
without it the file is not a facestream log. Damage after the header never
raises.

This module is the front door: the format (header, records, encoders) lives
in :mod:`facestream.protocol.replay_log_format`, the reader in
:mod:`facestream.protocol.replay_log_reader`; every name is importable from here.
"""

from __future__ import annotations

from .replay_log_format import (
    ANNOTATION_SYNC,
    FRAMINGS,
    LOG_FORMAT_VERSION,
    LOG_FORMAT_VERSIONS,
    LOG_MAGIC,
    MAX_ANNOTATION_BYTES,
    MAX_HEADER_JSON_BYTES,
    MAX_RECORD_PAYLOAD,
    RECORD_OVERHEAD,
    RECORD_SYNC,
    CorruptRecord,
    LogAnnotation,
    LogEnd,
    LogEvent,
    LogHeader,
    LogRecord,
    decode_header,
    encode_annotation,
    encode_header,
    encode_record,
    iso_utc_from_unix_ns,
)
from .replay_log_reader import LogDecoder

__all__ = [
    "ANNOTATION_SYNC",
    "FRAMINGS",
    "LOG_FORMAT_VERSION",
    "LOG_FORMAT_VERSIONS",
    "LOG_MAGIC",
    "MAX_ANNOTATION_BYTES",
    "MAX_HEADER_JSON_BYTES",
    "MAX_RECORD_PAYLOAD",
    "RECORD_OVERHEAD",
    "RECORD_SYNC",
    "CorruptRecord",
    "LogAnnotation",
    "LogDecoder",
    "LogEnd",
    "LogEvent",
    "LogHeader",
    "LogRecord",
    "decode_header",
    "encode_annotation",
    "encode_header",
    "encode_record",
    "iso_utc_from_unix_ns",
]
