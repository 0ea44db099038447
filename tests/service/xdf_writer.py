"""A small XDF writer for the tests (pyxdf reads XDF but has no writer).

It follows the XDF 1.0 specification (https://github.com/sccn/xdf/wiki/Specifications):

    file  = b"XDF:" chunk*
    chunk = NumLengthBytes(u8: 1, 4 or 8) Length(that many bytes, LE) Tag(u16 LE) content

where Length counts the tag and the content. The chunks written here:

====  ==============  ==============================================================
tag   name            content
====  ==============  ==============================================================
1     FileHeader      XML ``<info><version>1.0</version></info>``
2     StreamHeader    u32 stream id, the stream's XML (``pylsl.StreamInfo.as_xml()``)
3     Samples         u32 stream id, varlen sample count, then per sample
                      TimeStampBytes (u8: 8), f64 time stamp, the values
                      (numeric: little-endian per channel; string: varlen
                      length and UTF-8 bytes)
4     ClockOffset     u32 stream id, f64 collection time, f64 offset value
6     StreamFooter    u32 stream id, XML with first/last time stamp and sample count
====  ==============  ==============================================================

A "varlen" integer is NumLengthBytes (u8) then that many bytes, little-endian.
Every sample carries its own time stamp (TimeStampBytes = 8), as LabRecorder
writes them when they are not deduced. This is what LabRecorder does with
what an inlet pulls, minus its periodic clock-offset probing: one
ClockOffset of 0 is written per stream (the outlets are on this machine).
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from xml.sax.saxutils import escape

__all__ = ["XdfStream", "write_xdf"]

_NUMERIC = {
    "float32": "f",
    "double64": "d",
    "int8": "b",
    "int16": "h",
    "int32": "i",
    "int64": "q",
}


@dataclass
class XdfStream:
    """One stream to write: its header XML, format, samples and time stamps."""

    header_xml: str
    channel_format: str  # as in the XML: float32, double64, string, int32, ...
    time_stamps: list[float] = field(default_factory=list)
    samples: list[Sequence[float] | Sequence[str]] = field(default_factory=list)


def _varlen(n: int) -> bytes:
    if n < 256:
        return struct.pack("<BB", 1, n)
    if n < 1 << 32:
        return struct.pack("<BI", 4, n)
    return struct.pack("<BQ", 8, n)


def _chunk(tag: int, content: bytes) -> bytes:
    length = len(content) + 2
    return _varlen(length) + struct.pack("<H", tag) + content


def _sample_values(fmt: str, values: Sequence[float] | Sequence[str]) -> bytes:
    if fmt == "string":
        out = b""
        for v in values:
            data = str(v).encode("utf-8")
            out += _varlen(len(data)) + data
        return out
    code = _NUMERIC[fmt]
    return struct.pack(f"<{len(values)}{code}", *values)


def write_xdf(path: Path, streams: Sequence[XdfStream], *, chunk_samples: int = 64) -> None:
    """Write ``streams`` to an XDF file at ``path`` (stream ids 1, 2, ...)."""
    out = bytearray(b"XDF:")
    out += _chunk(1, b'<?xml version="1.0"?><info><version>1.0</version></info>')
    for sid, s in enumerate(streams, start=1):
        out += _chunk(2, struct.pack("<I", sid) + s.header_xml.encode("utf-8"))
    for sid, s in enumerate(streams, start=1):
        for start in range(0, len(s.samples), chunk_samples):
            part = range(start, min(start + chunk_samples, len(s.samples)))
            body = bytearray(struct.pack("<I", sid) + _varlen(len(part)))
            for i in part:
                body += struct.pack("<Bd", 8, s.time_stamps[i])
                body += _sample_values(s.channel_format, s.samples[i])
            out += _chunk(3, bytes(body))
        if s.time_stamps:
            out += _chunk(4, struct.pack("<Idd", sid, s.time_stamps[-1], 0.0))
    for sid, s in enumerate(streams, start=1):
        first = s.time_stamps[0] if s.time_stamps else 0.0
        last = s.time_stamps[-1] if s.time_stamps else 0.0
        footer = (
            '<?xml version="1.0"?><info>'
            f"<first_timestamp>{first!r}</first_timestamp>"
            f"<last_timestamp>{last!r}</last_timestamp>"
            f"<sample_count>{len(s.samples)}</sample_count>"
            "<clock_offsets>"
            f"<offset><time>{escape(repr(last))}</time><value>0.0</value></offset>"
            "</clock_offsets></info>"
        )
        out += _chunk(6, struct.pack("<I", sid) + footer.encode("utf-8"))
    path.write_bytes(bytes(out))
