"""The replay-log format: header, records, and their encoders (``docs/protocol.md`` section 2).

:mod:`facestream.protocol.replay_log` is the front door and explains the
format; this module defines its constants, the :class:`LogHeader` metadata,
the events a reader produces and the byte encoders. The streaming reader is
:mod:`facestream.protocol.replay_log_reader`.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import math
import struct
import zlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from .errors import CorruptReason, LocalProtocolError, RemoteProtocolError

__all__ = [
    "ANNOTATION_SYNC",
    "FRAMINGS",
    "LOG_FORMAT_VERSION",
    "LOG_FORMAT_VERSIONS",
    "MAX_ANNOTATION_BYTES",
    "LOG_MAGIC",
    "MAX_HEADER_JSON_BYTES",
    "MAX_RECORD_PAYLOAD",
    "RECORD_OVERHEAD",
    "RECORD_SYNC",
    "CorruptRecord",
    "LogAnnotation",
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

LOG_MAGIC = b"\x89FSRL\r\n\x1a"
"""8 bytes; the high byte and CR LF catch text-mode transfers, as in PNG."""
LOG_FORMAT_VERSION = 1
"""The version written unless a header asks for 2 (a log without annotations
stays readable by every version-1 reader)."""
LOG_FORMAT_VERSIONS = (1, 2)
"""Versions a reader accepts; version 2 adds annotation records."""
RECORD_SYNC = b"\xa5\x5aRC"
ANNOTATION_SYNC = b"\xa5\x5aAN"
"""Sync marker of an annotation record (version 2): the data record's framing, UTF-8 text."""
MAX_ANNOTATION_BYTES = 4096
"""Longest annotation text, UTF-8 bytes (a trial label, an event name)."""
MAX_HEADER_JSON_BYTES = 1 << 20
MAX_RECORD_PAYLOAD = 1 << 16
"""65536 bytes: enough for any UDP datagram or serial read, small enough that
a corrupted length field delays resynchronisation by at most 64 KiB."""
FRAMINGS = ("serial", "udp", "osc")

_HEAD = struct.Struct("<8sHHI")  # magic, version, flags, json length
_REC = struct.Struct("<4sIQ")  # sync, payload length, receive_time_us
_CRC = struct.Struct("<I")
RECORD_OVERHEAD = _REC.size + _CRC.size
"""20 bytes of framing per record."""
_REJECT_WAIT_BYTES = MAX_RECORD_PAYLOAD + 2 * RECORD_OVERHEAD
_U64_MAX = (1 << 64) - 1
_crc32 = zlib.crc32
_HEADER_INCOMPLETE = "file ends inside the log header"


def iso_utc_from_unix_ns(unix_ns: int) -> str:
    """ISO-8601 UTC text (microsecond precision, ``Z`` suffix) of a unix time in ns."""
    seconds, ns = divmod(unix_ns, 1_000_000_000)
    t = _dt.datetime.fromtimestamp(seconds, tz=_dt.UTC).replace(microsecond=ns // 1000)
    return t.strftime("%Y-%m-%dT%H:%M:%S.%fZ")


@dataclass(frozen=True)
class LogHeader:
    """Metadata at the start of a replay log (the JSON object of the header).

    Parameters
    ----------
    layout_name : str
        Name of the marker layout the ids refer to (``"face57"``).
    rate_hz : float
        Nominal frame rate of the recorded stream, Hz.
    source : str
        Where the bytes came from: a device URL (``serial:///dev/ttyACM0``),
        ``udp://0.0.0.0:9100`` or the converter input (``c3d:data/synth/b``).
    framing : {"serial", "udp", "osc"}
        How payloads are framed: ``serial`` payloads are raw byte chunks of a
        COBS stream (feed them to ``StreamDecoder``); ``udp`` payloads are one
        marker packet each; ``osc`` payloads are one OSC datagram each.
    start_unix_ns : int
        Wall-clock start of the recording, ns since 1970-01-01 UTC. Record
        times count from it.
    model_id : str or None
        Id of the region model the marker selection came from, if any.
    layout_csv : str or None
        The layout table as CSV text, so a log is self-contained.
    layout_sha256 : str or None
        SHA-256 (hex) of the layout CSV text; computed from ``layout_csv``
        when that is given.
    start_time_utc : str
        ISO-8601 UTC of ``start_unix_ns``; derived when left empty.
    extra : mapping
        Further JSON-serialisable metadata (kept verbatim).
    format_version : int
        Replay-log format version: 1, or 2 for a log that may hold
        annotation records (:class:`LogAnnotation`).
    """

    layout_name: str
    rate_hz: float
    source: str
    framing: str
    start_unix_ns: int
    model_id: str | None = None
    layout_csv: str | None = None
    layout_sha256: str | None = None
    start_time_utc: str = ""
    extra: Mapping[str, Any] = field(default_factory=dict)
    format_version: int = LOG_FORMAT_VERSION

    def __post_init__(self) -> None:
        if self.framing not in FRAMINGS:
            raise LocalProtocolError(f"framing {self.framing!r} is not one of {FRAMINGS}")
        if not (
            isinstance(self.rate_hz, int | float)
            and math.isfinite(self.rate_hz)
            and self.rate_hz > 0
        ):
            raise LocalProtocolError(f"rate_hz must be a positive number, got {self.rate_hz!r}")
        if not isinstance(self.start_unix_ns, int) or self.start_unix_ns < 0:
            raise LocalProtocolError(
                f"start_unix_ns must be an int >= 0, got {self.start_unix_ns!r}"
            )
        if not isinstance(self.layout_name, str) or not isinstance(self.source, str):
            raise LocalProtocolError("layout_name and source must be strings")
        if self.model_id is not None and not isinstance(self.model_id, str):
            raise LocalProtocolError("model_id must be a string or None")
        if self.format_version not in LOG_FORMAT_VERSIONS:
            raise LocalProtocolError(f"format_version must be one of {LOG_FORMAT_VERSIONS}")
        if self.layout_csv is not None:
            digest = hashlib.sha256(self.layout_csv.encode("utf-8")).hexdigest()
            if self.layout_sha256 is None:
                object.__setattr__(self, "layout_sha256", digest)
            elif self.layout_sha256 != digest:
                raise LocalProtocolError("layout_sha256 does not match layout_csv")
        if not self.start_time_utc:
            object.__setattr__(self, "start_time_utc", iso_utc_from_unix_ns(self.start_unix_ns))
        object.__setattr__(self, "extra", dict(self.extra))

    def to_json_dict(self) -> dict[str, Any]:
        """The JSON object stored in the header (keys as in ``docs/protocol.md``)."""
        d: dict[str, Any] = dict(self.extra)
        d.update(
            layout_name=self.layout_name,
            layout_csv=self.layout_csv,
            layout_sha256=self.layout_sha256,
            rate_hz=float(self.rate_hz),
            source=self.source,
            framing=self.framing,
            model_id=self.model_id,
            start_time_utc=self.start_time_utc,
            start_unix_ns=self.start_unix_ns,
            time_base="receive_time_us counts microseconds since start_unix_ns",
        )
        return d


_KNOWN_KEYS = {
    "layout_name",
    "layout_csv",
    "layout_sha256",
    "rate_hz",
    "source",
    "framing",
    "model_id",
    "start_time_utc",
    "start_unix_ns",
    "time_base",
}


@dataclass(frozen=True, slots=True)
class LogRecord:
    """One received payload.

    Parameters
    ----------
    receive_time_us : int
        Microseconds since the header's ``start_unix_ns`` (u64).
    payload : bytes
        The bytes as received (at most 65536).
    """

    receive_time_us: int
    payload: bytes

    def __post_init__(self) -> None:
        if not isinstance(self.receive_time_us, int) or not 0 <= self.receive_time_us <= _U64_MAX:
            raise LocalProtocolError(f"receive_time_us {self.receive_time_us!r} is outside u64")
        if len(self.payload) > MAX_RECORD_PAYLOAD:
            raise LocalProtocolError(
                f"payload of {len(self.payload)} bytes exceeds {MAX_RECORD_PAYLOAD}"
            )


@dataclass(frozen=True, slots=True)
class LogAnnotation:
    """An experiment annotation (a trial label, an event), version 2 logs only.

    Parameters
    ----------
    time_us : int
        When it arrived, microseconds since the header's ``start_unix_ns``,
        on the same clock as the records' ``receive_time_us`` (u64).
    text : str
        The annotation, at most 4096 UTF-8 bytes, no NUL.
    """

    time_us: int
    text: str

    def __post_init__(self) -> None:
        if not isinstance(self.time_us, int) or not 0 <= self.time_us <= _U64_MAX:
            raise LocalProtocolError(f"annotation time_us {self.time_us!r} is outside u64")
        if not isinstance(self.text, str) or "\x00" in self.text:
            raise LocalProtocolError(f"annotation text must be a str without NUL: {self.text!r}")
        if len(self.text.encode("utf-8")) > MAX_ANNOTATION_BYTES:
            raise LocalProtocolError(
                f"annotation of {len(self.text.encode('utf-8'))} bytes exceeds "
                f"{MAX_ANNOTATION_BYTES}"
            )


@dataclass(frozen=True, slots=True)
class CorruptRecord:
    """Bytes after the header that were not a valid record and were skipped.

    Parameters
    ----------
    reason : CorruptReason
        SYNC (no sync marker here), LENGTH (impossible length) or CRC.
    offset : int
        File offset of the first skipped byte.
    skipped_bytes : int
        Bytes skipped before the next candidate record.
    detail : str
        Human-readable explanation.
    """

    reason: CorruptReason
    offset: int
    skipped_bytes: int
    detail: str


@dataclass(frozen=True, slots=True)
class LogEnd:
    """How the file ended (returned by :meth:`LogDecoder.close`).

    Parameters
    ----------
    truncated : bool
        True when the last record was cut short (a crash mid-write).
    trailing_bytes : int
        Bytes of that incomplete record (0 when not truncated).
    offset : int
        File offset where the incomplete record starts (file length if none).
    detail : str
        Human-readable explanation.
    """

    truncated: bool
    trailing_bytes: int
    offset: int
    detail: str


LogEvent = LogHeader | LogRecord | LogAnnotation | CorruptRecord


def encode_header(header: LogHeader) -> bytes:
    """The header bytes: magic, version, flags, JSON length, JSON, CRC-32."""
    text = json.dumps(header.to_json_dict(), sort_keys=True, ensure_ascii=False, allow_nan=False)
    body = text.encode("utf-8")
    if len(body) > MAX_HEADER_JSON_BYTES:
        raise LocalProtocolError(
            f"header JSON of {len(body)} bytes exceeds {MAX_HEADER_JSON_BYTES}"
        )
    head = _HEAD.pack(LOG_MAGIC, header.format_version, 0, len(body)) + body
    return head + _CRC.pack(_crc32(head))


def encode_record(record: LogRecord | int, payload: bytes | None = None) -> bytes:
    """The bytes of one record.

    Parameters
    ----------
    record : LogRecord or int
        The record, or its ``receive_time_us`` when ``payload`` is given.
    payload : bytes, optional
        The payload, when ``record`` is a time.
    """
    if not isinstance(record, LogRecord):
        if payload is None:
            raise LocalProtocolError(
                "encode_record needs a LogRecord or (receive_time_us, payload)"
            )
        record = LogRecord(record, bytes(payload))
    elif payload is not None:
        raise LocalProtocolError("give either a LogRecord or (receive_time_us, payload), not both")
    body = _REC.pack(RECORD_SYNC, len(record.payload), record.receive_time_us) + record.payload
    return body + _CRC.pack(_crc32(body))


def encode_annotation(annotation: LogAnnotation) -> bytes:
    """The bytes of one annotation record (version 2 logs): the record framing, UTF-8 text."""
    text = annotation.text.encode("utf-8")
    body = _REC.pack(ANNOTATION_SYNC, len(text), annotation.time_us) + text
    return body + _CRC.pack(_crc32(body))


def _header_from_json(obj: Any, version: int = LOG_FORMAT_VERSION) -> LogHeader:
    if not isinstance(obj, dict):
        raise RemoteProtocolError("header metadata is not a JSON object", CorruptReason.FORMAT)
    try:
        extra = {k: v for k, v in obj.items() if k not in _KNOWN_KEYS}
        return LogHeader(
            layout_name=obj["layout_name"],
            rate_hz=obj["rate_hz"],
            source=obj["source"],
            framing=obj["framing"],
            start_unix_ns=obj["start_unix_ns"],
            model_id=obj.get("model_id"),
            layout_csv=obj.get("layout_csv"),
            layout_sha256=obj.get("layout_sha256"),
            start_time_utc=obj.get("start_time_utc") or "",
            extra=extra,
            format_version=version,
        )
    except KeyError as exc:
        raise RemoteProtocolError(
            f"header metadata lacks key {exc}", CorruptReason.FORMAT
        ) from None
    except (LocalProtocolError, TypeError, ValueError) as exc:
        raise RemoteProtocolError(
            f"header metadata is invalid: {exc}", CorruptReason.FORMAT
        ) from None


def decode_header(data: bytes | bytearray | memoryview) -> tuple[LogHeader, int]:
    """Decode the header at the start of ``data``.

    Returns
    -------
    header : LogHeader
    size : int
        Header length in bytes (where the first record starts).

    Raises
    ------
    RemoteProtocolError
        Not a facestream log, unsupported version, incomplete or damaged header.
    """
    data = bytes(data)
    if not LOG_MAGIC.startswith(data[:8]) or (len(data) >= 8 and data[:8] != LOG_MAGIC):
        raise RemoteProtocolError(
            f"not a facestream replay log (magic {data[:8]!r}, expected {LOG_MAGIC!r})",
            CorruptReason.SYNC,
        )
    if len(data) < _HEAD.size:
        raise RemoteProtocolError(_HEADER_INCOMPLETE, CorruptReason.LENGTH)
    _, version, _flags, n = _HEAD.unpack_from(data)
    if version not in LOG_FORMAT_VERSIONS:
        raise RemoteProtocolError(
            f"replay log format version {version} is not supported "
            f"(expected one of {', '.join(map(str, LOG_FORMAT_VERSIONS))})",
            CorruptReason.VERSION,
        )
    if n > MAX_HEADER_JSON_BYTES:
        raise RemoteProtocolError(
            f"header JSON length {n} exceeds {MAX_HEADER_JSON_BYTES}", CorruptReason.LENGTH
        )
    end = _HEAD.size + n
    if len(data) < end + _CRC.size:
        raise RemoteProtocolError(_HEADER_INCOMPLETE, CorruptReason.LENGTH)
    (crc,) = _CRC.unpack_from(data, end)
    if crc != _crc32(data[:end]):
        raise RemoteProtocolError("log header CRC mismatch", CorruptReason.CRC)
    try:
        obj = json.loads(data[_HEAD.size : end].decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as exc:
        raise RemoteProtocolError(
            f"header metadata is not JSON: {exc}", CorruptReason.FORMAT
        ) from None
    return _header_from_json(obj, version), end + _CRC.size


def _make_record(receive_time_us: int, payload: bytes) -> LogRecord:
    # The decoder has already range-checked both fields on the wire.
    self = object.__new__(LogRecord)
    object.__setattr__(self, "receive_time_us", receive_time_us)
    object.__setattr__(self, "payload", payload)
    return self
